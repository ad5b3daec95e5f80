"""Pixel track files tracked at different image widths are not one dataset.

A recording resized to half its width has pixels twice as large: its positions, velocities and
contact radius are on another scale. ``dynamics.build_dataset`` (and ``deformjax build-dataset``
through it) refuses pixel tracks whose recorded frame widths (``extra["image_width_px"]``)
differ, naming each file and its size, before it compares their contact radii (which differ
with the pixel's size, and whose message would suggest taking the largest). Equal widths,
tracks that record no width (older files) and tracks in metres are built as before.

The tracks are made here: a row of nodes under a pusher coming down onto them
(``tests/_tracks2d.py``), the same press at full and at half scale, as one setup filmed at
1288x964 and its copy resized to 644x482 would give.
"""

import numpy as np
import pytest
from _tracks2d import chain_adjacency, pusher_tracks

from deformjax import cli, dynamics
from deformjax.dynamics import data as D
from deformjax.tracks import load_tracks, save_tracks

T, N = 12, 8  # frames (more than the Savitzky-Golay window of 9), nodes
FULL, HALF = (1288, 964), (644, 482)


def press(seed: int, size, *, scale: float = 1.0, contact_radius: float | None = None):
    """A press tracked on frames of ``size`` (W, H) px: N nodes in a row at y = 300 px pushed
    down by a ball that comes 20 px down onto them, every length times ``scale`` (the frames
    resized by it); ``size=None`` records no size (a file written before the keys existed)."""
    rng = np.random.default_rng(seed)
    x = 500.0 + 20.0 * np.arange(N) + rng.uniform(0, 5)
    t = np.arange(T)
    depth = 20.0 * np.sin(np.pi * t / (T - 1))  # [T] px
    pos = np.zeros((T, N, 2))
    pos[:, :, 0] = x
    pos[:, :, 1] = 300.0 + depth[:, None] * np.exp(-(((x - x.mean()) / 40.0) ** 2))
    pusher = np.stack([np.full(T, x.mean()), 270.0 + depth], axis=1)
    radius = 30.0 * scale if contact_radius is None else contact_radius
    tracks = pusher_tracks(
        scale * pos,
        np.ones((T, N), bool),
        chain_adjacency(T, N, N, closed=False),
        scale * pusher,
        dt=1 / 40,
        contact_radius=radius,
    )
    if size is not None:
        tracks.extra[D.IMAGE_WIDTH_KEY] = np.int32(size[0])
        tracks.extra[D.IMAGE_HEIGHT_KEY] = np.int32(size[1])
    return tracks


def _build(items, **kw):
    return dynamics.build_dataset(items, names=[f"t{i}.npz" for i in range(len(items))], **kw)


def test_different_widths_are_refused_naming_files_and_sizes():
    items = [press(0, FULL), press(1, FULL), press(2, HALF, scale=0.5)]
    with pytest.raises(ValueError) as err:
        _build(items)
    msg = str(err.value)
    assert "t0.npz 1288x964 px, t1.npz 1288x964 px; t2.npz 644x482 px" in msg
    assert "different widths" in msg and "contact radius" not in msg  # not the radius' message
    assert "transform_recording.py SRC DST --size W,H" in msg  # what to do
    assert "--allow-mixed-widths" in msg


def test_a_width_alone_is_named_too():
    items = [press(0, FULL), press(1, FULL), press(2, HALF)]
    del items[2].extra[D.IMAGE_HEIGHT_KEY]
    with pytest.raises(ValueError, match=r"t2\.npz 644 px wide"):
        _build(items)


def test_equal_widths_build_and_heights_alone_may_differ():
    # one width, two heights (a crop of the frames' bottom): one pixel size, one dataset
    ds = _build([press(0, FULL), press(1, FULL), press(2, (1288, 700))])
    assert len(ds.trajectories) == 3 and ds.layout.units == "px"
    assert ds.layout.contact_radius == 30.0


def test_allowed_mixed_widths_reach_the_radius_check():
    items = [press(0, FULL), press(1, FULL), press(2, HALF, contact_radius=30.0)]
    ds = _build(items, allow_mixed_widths=True)
    assert len(ds.trajectories) == 3
    # allowed, the half-scale press's own radius is compared as before
    with pytest.raises(ValueError, match="differ in contact radius"):
        _build([press(0, FULL), press(1, FULL), press(2, HALF, scale=0.5)], allow_mixed_widths=True)


def test_files_without_a_size_are_not_compared():
    # older files record no size: nothing to compare them by, built as before
    ds = _build([press(0, FULL), press(1, None), press(2, None)])
    assert len(ds.trajectories) == 3
    assert D.tracked_image_size(press(1, None)) is None
    assert D.tracked_image_size(press(0, HALF)) == HALF


def test_metre_tracks_are_untouched_by_image_sizes():
    # a 3-D cloud is lifted to metres: the camera's image size says nothing of its scale
    items = [D.demo_tracks(seed=i, frames=T) for i in range(3)]
    for t, w in zip(items, (1288, 644, 320), strict=True):
        t.extra[D.IMAGE_WIDTH_KEY] = np.int32(w)
    assert D.tracked_image_size(items[0]) is None
    ds = _build(items)
    assert ds.layout.units == "m" and len(ds.trajectories) == 3


def test_size_survives_a_track_file_and_a_frame_cut(tmp_path):
    save_tracks(tmp_path / "a.npz", press(0, HALF))
    t = load_tracks(tmp_path / "a.npz")
    assert D.tracked_image_size(t) == HALF
    # scalars: a cut keeps them whole, even for a track of two frames (a [2] array would be cut)
    two = t.frames(slice(0, 2), keep_extra=True)
    assert D.tracked_image_size(two.frames(slice(0, 1), keep_extra=True)) == HALF


def test_command_refuses_mixed_widths_and_builds_one_width(tmp_path, capsys):
    paths = []
    for i, (size, scale) in enumerate([(FULL, 1.0), (FULL, 1.0), (HALF, 0.5)]):
        paths.append(tmp_path / f"press_{i}.npz")
        save_tracks(paths[-1], press(i, size, scale=scale))
    out = tmp_path / "ds.npz"
    capsys.readouterr()
    assert cli.main(["build-dataset", *map(str, paths), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("build-dataset: the pixel track files were tracked on frames")
    assert f"{paths[2]} 644x482 px" in err and f"{paths[0]} 1288x964 px" in err
    assert "--contact-radius" not in err  # the radii differ only because the pixels do
    assert not out.exists()
    # the half-size press tracked at full width instead: one dataset
    save_tracks(paths[2], press(2, FULL))
    assert cli.main(["build-dataset", *map(str, paths), "-o", str(out)]) == 0
    assert out.exists()
    assert "contact radius 30 px" in capsys.readouterr().out

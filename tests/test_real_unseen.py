"""The real preset on recordings it has never seen: another frame size, a ball radius nobody
stated. Small real recordings cut from ``shared/real/plasticine_centre`` at test time (the full
width, a band of rows, three frames) and copied by ``experiments/transform_recording.py``.

A copy at half the size must be tracked in the very pixels the original is tracked in (the
preset resizes every recording at least as wide to one tracked width), and a recording whose
ball radius is not stated gets the radius measured from the ball's colour, not a guess in the
wrong pixels.
"""

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from deformjax.io import real
from deformjax.pipeline.real import recordings_metrics
from deformjax.pipeline.real_dynamics import held_out_dataset
from deformjax.pipeline.real_preset import KNOWN_ROIS, RealPreset
from deformjax.pipeline.real_recordings import UNLABELLED_NOTE, label_roi, mixed_widths_note
from deformjax.pipeline.real_scores import recording_preset
from deformjax.pipeline.real_stages import (
    first_frame_mask,
    frames_stage,
    track_stage,
    with_measured_radius,
)
from deformjax.pipeline.stages import Runner
from deformjax.tracks import load_tracks

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import transform_recording as X  # noqa: E402

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real"
needs_real = pytest.mark.skipif(
    not (REAL / "plasticine_centre").is_dir(), reason=f"real recordings not found at {REAL}"
)
FRAMES = (30, 32, 34)  # the ball entering the block
ROWS = (90, 474)  # a band of full-width rows: the block, the ball and the rod above it


def _fake(width):
    from types import SimpleNamespace

    return SimpleNamespace(frame_size=(width, 100))


def test_a_recording_is_resized_to_the_tracked_width_but_never_enlarged():
    """Wider recordings are tracked 644 px wide (the dataset's at 0.5x); a narrower one at its
    own width (scale 1): enlarging adds no detail."""
    preset = RealPreset()
    assert recording_preset(preset, _fake(1288)) is preset  # the dataset's: unchanged
    assert recording_preset(preset, _fake(644)).scale == 1.0  # half size: as it is
    assert recording_preset(preset, _fake(2576)).scale == 0.25
    assert recording_preset(preset, _fake(320)).scale == 1.0  # never enlarged
    assert recording_preset(RealPreset(scale=0.25), _fake(644)).scale == 0.5


def test_tracked_frames_map_back_with_one_scale_on_both_axes():
    """A 1920x1080 recording is tracked at 644x362: the tracked frames are resized by the one
    scale on both axes, so that ``to_full_px`` of a tracked pixel is the centre of the
    full-resolution span it averages, to the bottom and right edges. Checked on ramps (each
    pixel's value is its own coordinate): the area mean of a span is its centre. Tolerance:
    float32 area sums over about 9 pixels of values up to 1920, a few 1e-3 px; one scale on a
    frame resized to the rounded size instead is 0.74 px off at the bottom edge."""
    from deformjax.pipeline.real_scores import resize_to_tracked, to_full_px

    scale = recording_preset(RealPreset(), _fake(1920)).scale
    ys, xs = np.mgrid[0:1080, 0:1920].astype(np.float32)
    ry, rx = resize_to_tracked(ys, scale), resize_to_tracked(xs, scale)
    assert ry.shape == (362, 644)
    i, j = np.mgrid[0:362, 0:644]
    full = to_full_px(np.stack([j, i], axis=-1), scale)
    np.testing.assert_allclose(rx, full[..., 0], rtol=0, atol=0.01)
    np.testing.assert_allclose(ry, full[..., 1], rtol=0, atol=0.01)


def test_a_known_roi_holds_only_at_the_datasets_frame_size():
    """The preset's ROI of an unlabelled dataset recording, known by its folder's name, is in
    the dataset's 1288x964 pixels: a folder of that name resized (the dataset's aspect) gets it
    scaled with the frame, and one of another shape (cropped, or another camera) none, so that
    the error asks for roi.txt instead of placing the segmentation off the object."""
    from types import SimpleNamespace

    def rec(size):
        return SimpleNamespace(
            name="sponge_shortside", frame_size=size, roi_px=None, labels_px=None
        )

    x, y, w, h = KNOWN_ROIS["sponge_shortside"]
    assert label_roi(rec((1288, 964))) == (x, y, w, h)
    assert label_roi(rec((644, 482))) == (x // 2, y // 2, w // 2, h // 2)
    for size in ((1288, 500), (644, 644)):
        with pytest.raises(ValueError, match="roi.txt"):
            label_roi(rec(size))


@pytest.fixture(scope="module")
def band(tmp_path_factory):
    """``plasticine_band``: three full-width frames of plasticine_centre (1288x384), its finger
    rows and labels moved with the band, and the README's ball radius stated in the file."""
    rec = real.read_real(REAL / "plasticine_centre")
    folder = tmp_path_factory.mktemp("band") / "plasticine_band"
    (folder / "images").mkdir(parents=True)
    y0, y1 = ROWS
    for i, t in enumerate(FRAMES):
        rgb = next(real.iter_frames(rec, start=t, stop=t + 1))[y0:y1]
        cv2.imwrite(str(folder / "images" / f"frame{i}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    finger = np.loadtxt(REAL / "plasticine_centre" / "finger_position.txt")[list(FRAMES)]
    np.savetxt(folder / "finger_position.txt", finger - (0, y0), fmt="%d")
    np.save(folder / "fixed_control_points.npy", (rec.labels_px[list(FRAMES)] - (0, y0))[::-1])
    (folder / "finger_radius_px.txt").write_text("30\n")
    return folder


def _tracked(rec, root, preset=RealPreset(step=1)):
    """The preset's frame and track stages on ``rec`` (its own scale): (frames unit, Tracks)."""
    runner = Runner(root, log=lambda *a: None)
    rp = recording_preset(preset, rec)
    frames = frames_stage(runner, rec, rp)
    unit = track_stage(runner, rec, rp, frames, progress=False)
    return frames, load_tracks(unit.file("track.npz")), unit


@needs_real
@pytest.mark.slow
def test_a_half_size_copy_is_tracked_in_the_originals_pixels(band, tmp_path):
    """The copy at 644 px wide is tracked as it is and the original resized to it: the same
    frames (INTER_AREA both ways, so bit for bit), the same finger rows and ball radius (15 px
    from the stated 30 at half size), hence the same track, node for node; scored in its own
    pixels, half the original's."""
    X.transform_recording(band, tmp_path / "plasticine_bandsmall", size=(644, 192))
    a = real.read_real(band)
    s = real.read_real(tmp_path / "plasticine_bandsmall")
    assert s.finger_radius_source == "file" and s.finger_radius_px == 15.0
    fa, ta, ua = _tracked(a, tmp_path / "a")
    fs, ts, us = _tracked(s, tmp_path / "s")
    for i in range(len(FRAMES)):
        np.testing.assert_array_equal(
            cv2.imread(str(fs.file("frames") / f"frame{i}.png")),
            cv2.imread(str(fa.file("frames") / f"frame{i}.png")),
        )
    np.testing.assert_allclose(
        np.loadtxt(fs.file("finger_position.txt")), np.loadtxt(fa.file("finger_position.txt"))
    )
    assert float(ts.extra["pusher_radius_px"]) == float(ta.extra["pusher_radius_px"]) == 15.0
    np.testing.assert_array_equal(ts.node_mask, ta.node_mask)
    np.testing.assert_array_equal(ts.positions, ta.positions)  # the same code on the same arrays
    assert ts.contact_radius == ta.contact_radius
    # frame 0's mask of the scores is the same too
    np.testing.assert_array_equal(
        first_frame_mask(us.info["argv"]), first_frame_mask(ua.info["argv"])
    )


@needs_real
@pytest.mark.slow
def test_an_unstated_ball_radius_is_measured_from_its_colour(band, tmp_path):
    """Without finger_radius_px.txt and under a name the dataset's README does not give, the
    radius read is only assumed: the track stage measures the ball by colour instead (the
    dataset's ball: about 27 px of red pixels for its 30 px outline), and the scores take the
    measured radius in the recording's pixels."""
    X.transform_recording(band, tmp_path / "plasticine_bandsmall", size=(644, 192))
    (tmp_path / "plasticine_bandsmall" / "finger_radius_px.txt").unlink()
    s = real.read_real(tmp_path / "plasticine_bandsmall")
    assert s.finger_radius_source == "assumed"
    _, ts, unit = _tracked(s, tmp_path / "s")
    assert "--pusher-radius" not in unit.info["argv"]
    measured = float(ts.extra["pusher_radius_px"])
    assert 12.0 < measured < 15.0  # half of the 24-30 px the colour area gives at full size
    m = with_measured_radius(s, ts, recording_preset(RealPreset(), s).scale)
    assert m.finger_radius_source == "measured" and m.finger_radius_px == measured
    stated = real.read_real(band)  # a stated radius is kept as it is
    assert with_measured_radius(stated, ts, 1.0) is stated


def test_a_recording_folder_of_images_runs_at_the_datasets_rate(tmp_path):
    """``track-video`` on a recording folder that holds only ``images/`` (a copy written by
    ``transform_recording``, or frames without a video) takes the 40 fps the reader and the
    preset give it, so that its track joins the dataset's in one dataset (one frame period); a
    plain folder of images keeps 30, and ``--fps`` wins over both."""
    import argparse

    from deformjax import io
    from deformjax.commands.track_video import read_recording

    rec = tmp_path / "plasticine_copy"
    (rec / "images").mkdir(parents=True)
    for i in range(2):
        cv2.imwrite(str(rec / "images" / f"frame{i}.png"), np.zeros((8, 8, 3), np.uint8))

    def dt(path, fps=None):
        args = argparse.Namespace(path=str(path), fps=fps, on_bad_frame="error")
        return read_recording(args, io).dt

    assert dt(rec) == pytest.approx(1 / 40) and real.read_real(rec).fps == 40.0
    assert dt(rec / "images") == pytest.approx(1 / 30)
    assert dt(rec, fps=20.0) == pytest.approx(1 / 20)


def test_the_report_names_the_held_out_size_and_what_was_not_stated(tmp_path):
    """The report speaks of the held-out recording's own pixels (not the dataset's 1288x964),
    says when the recordings were tracked at different scales, and names a ball radius that was
    measured because none was stated."""
    from deformjax.pipeline import real_report as R

    recordings = {
        "plasticine_small": {
            "frame_size": [644, 482],
            "track_scale": 1.0,
            "finger_radius_px": 13.8,
            "finger_radius_source": "measured",
        },
        "plasticine_a": {
            "frame_size": [1288, 964],
            "track_scale": 0.5,
            "finger_radius_px": 30.0,
            "finger_radius_source": "readme",
        },
    }
    metrics = {
        "folder": str(tmp_path),
        "settings": RealPreset(step=3).to_dict(),
        "test_recording": "plasticine_small",
        "train_recordings": ["plasticine_a"],
        "prediction_note": "none",
        "scores": {},
        "unscored": {"plasticine_small": UNLABELLED_NOTE},
        "against_tracks": {"plasticine_small": {"nothing_moves": 1.0}},
        "recordings": recordings,
        "skipped": {},
        "figures": [],
        "wall_seconds": 3.0,
    }
    R.write_report(tmp_path / "report.md", metrics)
    text = (tmp_path / "report.md").read_text()
    assert "every 3rd video frame tracked at 1x" in text and "pixels (644x482)" in text
    assert "1288x964 at 0.5x" in text and "plasticine_small 644x482 at 1x" in text
    assert "plasticine_small 13.8 px, measured from the ball's colour" in text
    assert "No recording of this folder has contour labels." in text  # no empty table
    assert "| recording | tracked contour (px)" not in text
    assert "every recording tracked at the same width (644 px)" in text
    assert "Tracked widths differ" not in text
    recordings["plasticine_small"].update(frame_size=[320, 240])  # narrower: not enlarged
    R.write_report(tmp_path / "report.md", metrics)
    text = (tmp_path / "report.md").read_text()
    assert "Frame sizes differ" not in text and "Tracked widths differ" in text
    assert "plasticine_small 320x240 at 1x (320x240 px)" in text
    assert "plasticine_a 1288x964 at 0.5x (644x482 px)" in text
    recordings["plasticine_small"].update(
        frame_size=[1288, 964], track_scale=0.5, finger_radius_source="file"
    )
    R.write_report(tmp_path / "report.md", metrics)
    text = (tmp_path / "report.md").read_text()
    assert "Frame sizes differ" not in text and "Tracked widths differ" not in text
    assert "measured from" not in text


def _track(width, height):
    """A stand-in for a pixel track file that records the size of its frames."""
    from types import SimpleNamespace

    from deformjax.tracks import IMAGE_HEIGHT_KEY, IMAGE_WIDTH_KEY

    return SimpleNamespace(units="px", extra={IMAGE_WIDTH_KEY: width, IMAGE_HEIGHT_KEY: height})


def test_tracks_of_different_widths_make_no_prediction_and_the_report_says_why():
    """A training press narrower than 644 px (tracked as it is) beside the test press tracked
    at 644 px: no dataset is built, and the reason names each recording and its tracked size
    (not build_dataset's traceback); at one width nothing is said."""
    from types import SimpleNamespace

    preset = RealPreset()
    tracks = {"plasticine_a": (None, _track(644, 482)), "plasticine_tiny": (None, _track(320, 240))}
    held, train = SimpleNamespace(name="plasticine_a"), [SimpleNamespace(name="plasticine_tiny")]
    ds, why = held_out_dataset(preset, held, train, tracks)
    assert ds is None
    assert "plasticine_a 644x482 px, plasticine_tiny 320x240 px" in why
    assert "never enlarged" in why and "--size W,H" in why
    assert mixed_widths_note(preset, [("a", _track(644, 482)), ("b", _track(644, 300))]) is None


def test_only_tracked_recordings_are_listed_with_their_sizes():
    """metrics["recordings"] lists the recordings that were tracked, with their tracked size; a
    skipped one (no ROI) is not compared with them."""
    from types import SimpleNamespace

    def rec(name, size):
        return SimpleNamespace(
            name=name, frame_size=size, finger_radius_px=30.0, finger_radius_source="readme"
        )

    recs = [rec("plasticine_a", (1288, 964)), rec("plasticine_skipped", (640, 480))]
    out = recordings_metrics(RealPreset(), recs, {"plasticine_a": [644, 482]})
    assert list(out) == ["plasticine_a"]
    assert out["plasticine_a"]["tracked_size"] == [644, 482]
    assert out["plasticine_a"]["track_scale"] == 0.5


def test_the_mirror_check_takes_the_runs_own_stage_units(tmp_path):
    """Where several runs share one stage cache, the unit of a stage is the one the run's
    metrics.json names by key, not the oldest in the folder; a stage the run did not record is
    refused naming it."""
    import json
    import os

    import unseen_recordings as U

    run = tmp_path / "run"
    for key in ("0ld0ther", "th1srun0"):  # another run's unit, and this run's
        (run / "stages" / "track" / "plasticine_centre" / key).mkdir(parents=True)
    os.utime(run / "stages" / "track" / "plasticine_centre" / "0ld0ther", (1, 1))  # the oldest
    stages = [{"name": "track/plasticine_centre", "key": "th1srun0", "cached": True}]
    (run / "metrics.json").write_text(json.dumps({"stages": stages}))
    assert U.run_unit(run, "track/plasticine_centre").name == "th1srun0"
    with pytest.raises(ValueError, match="mask0/plasticine_centre"):
        U.run_unit(run, "mask0/plasticine_centre")

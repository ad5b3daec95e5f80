"""The real preset's figures of every tracked recording (:mod:`deformjax.pipeline.real_figures`)
on a tiny synthetic 2-D press (a grid graph translating with its block, 4 tracked frames): the
PNGs are written and not blank, the report embeds each with its caption, a recording without
labels still gets the graph, node-colour and contact figures, and what the figures draw (contact
edges, displacement, colours, the pusher's depth) against independent NumPy references."""

import colorsys
import dataclasses
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from test_real_end_to_end import _translated_press

from deformjax.gng.plot import start_colours
from deformjax.pipeline import real_figures as F
from deformjax.pipeline import real_report as R
from deformjax.pipeline.real_preset import RealPreset
from deformjax.pipeline.real_recordings import UNLABELLED_NOTE

# the block (and the graph) moves 2 px down per video frame, every 2nd frame tracked
SHIFT_PX = 2.0


def _history(epochs: int, rollout: bool = True) -> list[dict]:
    records = []
    for e in range(1, epochs + 1):
        r = {"epoch": e, "train_mse_phys": 10.0 / e, "val_mse_phys": 12.0 / e}
        if rollout:
            r["val_rollout_rmse_px"] = 2.0 + 0.1 * e
        records.append(r)
    return records


@pytest.fixture(scope="module")
def press(tmp_path_factory):
    """The labelled translated press, and a copy without labels whose pusher comes down into
    the grid (so that it has contact edges at its deepest press)."""
    root = tmp_path_factory.mktemp("press")
    rec, tracks, ids = _translated_press(root)
    finger = np.stack([np.full(rec.num_frames, 100.0), 12.0 * np.arange(rec.num_frames)], 1)
    unlabelled = dataclasses.replace(rec, name="sponge_test", labels_px=None, finger_xy_px=finger)
    return rec, unlabelled, tracks, ids


def _figure_is_drawn(path) -> None:
    img = cv2.imread(str(path))
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 100, path
    assert img.std() > 5.0, f"{path} is blank"  # axes, text and graph on a white page


def test_every_figure_is_written_and_the_report_embeds_it_with_its_caption(press, tmp_path):
    rec, unlabelled, tracks, _ = press
    preset = RealPreset()
    histories = {"seed 0": _history(4), "seed 1": _history(4)}
    paths = F.write_recording_figures(
        tmp_path / "figures",
        [rec],
        preset,
        {rec.name: (None, tracks)},
        rec,
        tracks.positions,
        histories,
    )
    names = [Path(p).name for p in paths]
    assert names == [
        "real_graphs.png",
        "real_nodes.png",
        "real_contact.png",
        "real_training.png",
        "real_displacement.png",
    ]
    for p in paths:
        _figure_is_drawn(p)
    metrics = {
        "folder": str(tmp_path),
        "settings": preset.to_dict(),
        "test_recording": rec.name,
        "train_recordings": ["a"],
        "prediction_note": "relational model",
        "scores": {},
        "unscored": {rec.name: UNLABELLED_NOTE},
        "skipped": {},
        "figures": paths,
        "seconds": {"figures": 1.5},
        "wall_seconds": 3.0,
    }
    R.write_report(tmp_path / "report.md", metrics)
    text = (tmp_path / "report.md").read_text()
    for name in names:
        stem = name.removesuffix(".png")
        assert f"![{stem}](figures/{name})\n\n{F.CAPTIONS[stem]}" in text
    assert "Drawn from the cached stages in 1.5 s." in text


def test_a_recording_without_labels_gets_graphs_nodes_and_contact(press, tmp_path):
    """Without labels, without a training history and not held out: (a)-(c) only, also for a
    recording without any pusher (no finger file, no contact node in its track)."""
    _, unlabelled, tracks, _ = press
    T = tracks.num_frames
    bare = dataclasses.replace(unlabelled, name="sponge_bare", finger_xy_px=None)
    no_pusher = dataclasses.replace(
        tracks,
        fingertips=np.zeros((T, 0, 2)),
        fingertip_valid=np.zeros((T, 0), bool),
        contact_radius=None,
    )
    paths = F.write_recording_figures(
        tmp_path,
        [unlabelled, bare],
        RealPreset(),
        {unlabelled.name: (None, tracks), bare.name: (None, no_pusher)},
        SimpleNamespace(name="plasticine_other"),
    )
    assert [Path(p).name for p in paths] == [
        "real_graphs.png",
        "real_nodes.png",
        "real_contact.png",
    ]
    for p in paths:
        _figure_is_drawn(p)


def test_the_view_is_in_full_resolution_pixels_with_the_dynamics_contact_edges(press):
    """The graph translates 2 px per video frame: its mean displacement is 2 px x the video
    frame; the deepest press is the last frame (the pusher only goes down); the contact edges
    are the object nodes within the contact radius of the pusher (NumPy), at the track file's
    radius in full-resolution pixels times the preset's factor."""
    _, unlabelled, tracks, ids = press
    preset = RealPreset(contact_radius_factor=1.5)
    view = F.recording_view(unlabelled, preset, tracks)
    assert view.picks == (0, len(ids) - 1, len(ids) - 1)
    np.testing.assert_array_equal(view.ids, ids)
    # float32 track positions, mapped to full resolution: a few 1e-5 px of round-off
    np.testing.assert_allclose(
        F.mean_displacement(view.positions, view.node_mask), SHIFT_PX * ids, atol=1e-4
    )
    assert view.contact_radius == pytest.approx(tracks.contact_radius / preset.scale * 1.5)
    for k in range(len(ids)):
        got = F.contact_edge_matrix(view, k)[0]
        d = np.linalg.norm(view.positions[k] - view.pusher[k], axis=-1)
        np.testing.assert_array_equal(got, (d < view.contact_radius) & view.node_mask[k])
    deepest = F.contact_edge_matrix(view, view.picks[1])[0]
    assert deepest.any() and not deepest.all()  # the pusher is in the grid, not over all of it
    np.testing.assert_array_equal(F.dent_nodes(view), deepest)
    assert not F.contact_edge_matrix(view, 0).any()  # above the block on frame 0
    # a node missing on frame 0 is left out of the displacement
    mask = view.node_mask.copy()
    mask[0, :5] = False
    moved = view.positions.copy()
    moved[:, :5] += 100.0
    np.testing.assert_allclose(F.mean_displacement(moved, mask), SHIFT_PX * ids, atol=1e-4)


def test_the_pusher_depth_is_the_ball_below_the_graph_top_under_it(press):
    _, unlabelled, tracks, ids = press
    view = F.recording_view(unlabelled, RealPreset(), tracks)
    nodes = view.positions[0][view.node_mask[0]]
    under = np.abs(nodes[:, 0] - view.pusher[0, 0]) < view.ball_radius
    top = nodes[under, 1].min()
    want = np.maximum(view.pusher[:, 1] + view.ball_radius - top, 0.0)
    np.testing.assert_allclose(F.pusher_depth(view), want, rtol=1e-12)
    assert want[0] == 0.0 and want[-1] > 0.0  # above the block, then in it
    assert F.pusher_depth(view._replace(pusher=None)) is None


def test_start_colours_follow_the_frame_0_place():
    """Hue from the angle about the frame-0 centroid, brightness from the distance (colorsys
    reference); a node absent on frame 0 is grey, whatever its position."""
    pos = np.array([[10.0, 0.0], [0.0, 10.0], [-10.0, 0.0], [0.0, -10.0], [0.0, 0.0], [99, 99]])
    mask = np.array([True, True, True, True, True, False])
    got = start_colours(pos, mask)
    for i, angle in enumerate([0.0, 0.25, 0.5, 0.75]):  # the rim: full brightness
        np.testing.assert_allclose(got[i], colorsys.hsv_to_rgb(angle, 0.9, 1.0), atol=1e-12)
    np.testing.assert_allclose(got[4], colorsys.hsv_to_rgb(0.0, 0.9, 0.45), atol=1e-12)
    np.testing.assert_array_equal(got[5], [0.6, 0.6, 0.6])
    np.testing.assert_array_equal(start_colours(pos, np.zeros(6, bool)), np.full((6, 3), 0.6))


def test_training_histories_take_each_seeds_records():
    """Physical-unit MSEs per split, the validation rollout where the trainer wrote it, a
    missing value as NaN."""
    records = _history(3)
    records[1]["val_mse_phys"] = None
    curves = F.training_histories({"seed 0": records, "seed 1": _history(2, rollout=False)})
    np.testing.assert_allclose(curves["seed 0"]["train"], [10.0, 5.0, 10.0 / 3])
    np.testing.assert_allclose(curves["seed 0"]["val"], [12.0, np.nan, 4.0])
    np.testing.assert_allclose(curves["seed 0"][F.ROLLOUT_PANEL], [2.1, 2.2, 2.3])
    assert F.ROLLOUT_PANEL not in curves["seed 1"]


def test_stage_histories_read_the_training_stages_this_run_used(tmp_path):
    f = tmp_path / "train_rollout" / "seed3" / "abc" / "history.json"
    f.parent.mkdir(parents=True)
    f.write_text('[{"epoch": 1, "train_mse_phys": 2.0, "val_mse_phys": 3.0}]')
    runner = SimpleNamespace(
        root=tmp_path,
        history=[
            {"name": "track/x", "key": "k"},
            {"name": "train_rollout/seed3", "key": "abc"},
            {"name": "train_rollout/seed4", "key": "missing"},  # a stage whose file is gone
        ],
    )
    assert F.stage_histories(runner) == {
        "seed 3": [{"epoch": 1, "train_mse_phys": 2.0, "val_mse_phys": 3.0}]
    }

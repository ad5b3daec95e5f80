"""Real recordings end to end: ``track-video`` writes the pusher beside the graph (on a small crop
of a real press, cut at test time), the track file's 2-D contract, and the real preset's split,
errors and scoring on arrays."""

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from deformjax.cli import main as cli
from deformjax.commands.track_video import CONTACT_MARGIN_X_QE, pusher_fields
from deformjax.perception.pusher import PusherTrack
from deformjax.pipeline import real as pipeline_real
from deformjax.pipeline import real_dynamics
from deformjax.pipeline import real_report as R
from deformjax.pipeline import real_scores as S
from deformjax.pipeline.real_dynamics import (
    VAL_FRACTION,
    constrained,
    frames_of,
    held_out_dataset,
    kinematic_prediction,
    predict,
    prediction_dataset,
    rest_without_contact,
    training_parts,
)
from deformjax.pipeline.real_preset import RealPreset
from deformjax.pipeline.real_recordings import (
    UNLABELLED_NOTE,
    choose_split,
    find_recordings,
    label_roi,
)
from deformjax.pipeline.real_stages import first_frame_mask
from deformjax.tracks import Tracks, load_tracks

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real"
needs_real = pytest.mark.skipif(
    not (REAL / "plasticine_centre").is_dir(), reason=f"real recordings not found at {REAL}"
)
FRAMES = (40, 44, 48, 52)  # into the deepest press of plasticine_centre (frames 48-54)
CROP = (560, 100, 880, 460)  # x0, y0, x1, y1 (full-resolution px): the block and the finger


@pytest.fixture(scope="module")
def crop(tmp_path_factory):
    """Four frames of plasticine_centre cut to the block and the finger, as PNG files, with the
    dataset's finger track for them in the crop's pixels."""
    from deformjax.io import real

    rec = real.read_real(REAL / "plasticine_centre")
    root = tmp_path_factory.mktemp("crop")
    (root / "frames").mkdir()
    x0, y0, x1, y1 = CROP
    for i, t in enumerate(FRAMES):
        rgb = next(real.iter_frames(rec, start=t, stop=t + 1))[y0:y1, x0:x1]
        cv2.imwrite(str(root / "frames" / f"frame{i}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    finger = rec.finger_xy_px[list(FRAMES)] - (x0, y0)
    np.savetxt(root / "finger_position.txt", finger, fmt="%.1f")
    roi = [int(v) for v in label_roi(rec)]
    roi = (roi[0] - x0, roi[1] - y0, roi[2], roi[3])
    return root, finger, roi, rec.finger_radius_px


def _track(root, roi, out, *extra):
    argv = [
        "track-video",
        str(root / "frames"),
        "--roi",
        ",".join(str(v) for v in roi),
        "--out",
        str(out),
        "--fps",
        "10",
        "--motion",
        "none",
        "--capacity",
        "64",
        "--max-points",
        "512",
        "--qe-max",
        "12",
        "--no-progress",
        *extra,
    ]
    return cli(argv)


@needs_real
@pytest.mark.slow
def test_track_video_writes_the_pusher_found_by_colour_and_read_from_file(crop, tmp_path):
    """By colour: the ball's centre within a few pixels of the dataset's track (the same limits as
    the pusher's own test, median 3 px, at most 6 px) and its radius near the README's 30 px; from
    the file: exactly the file's rows. Both say px and the contact radius they used."""
    root, finger, roi, radius = crop
    assert _track(root, roi, tmp_path / "colour.npz") == 0
    tr = load_tracks(tmp_path / "colour.npz")
    xy, valid, contact = S.contact_nodes(tr)
    assert tr.units == "px" and xy.shape == (len(FRAMES), 1, 2) and valid.all()
    err = np.linalg.norm(xy[:, 0] - finger, axis=1)
    assert np.median(err) < 3.0 and err.max() < 6.0, err.round(1)
    ball = float(tr.extra["pusher_radius_px"])
    assert 25.0 < ball < 31.0
    assert contact == pytest.approx(ball + CONTACT_MARGIN_X_QE * 12.0, rel=1e-6)

    out = tmp_path / "file.npz"
    rc = _track(root, roi, out, "--pusher-file", str(root / "finger_position.txt"))
    assert rc == 0
    xy_f, valid_f, contact_f = S.contact_nodes(load_tracks(out))
    np.testing.assert_allclose(xy_f[:, 0], finger, atol=1e-4)  # float32 of 0.1 px values
    assert valid_f.all()
    # the radius is measured by colour unless given
    assert contact_f == pytest.approx(contact, rel=1e-6)
    rc = _track(
        root, roi, out, "--pusher-file", str(root / "finger_position.txt"),
        "--pusher-radius", str(radius), "--force",
    )  # fmt: skip
    assert rc == 0
    assert S.contact_nodes(load_tracks(out))[2] == pytest.approx(radius + 2 * 12.0, rel=1e-6)


@needs_real
@pytest.mark.slow
def test_first_frame_mask_is_the_mask_the_track_started_from(crop, tmp_path):
    """The carried silhouette starts from the segmentation of the track's first frame: rebuilt
    from the same command line, it has exactly the pixel count the track file records."""
    root, _, roi, _ = crop
    argv = ["track-video", str(root / "frames"), "--roi", ",".join(str(v) for v in roi)]
    mask = first_frame_mask([*argv, "--out", str(tmp_path / "t.npz"), "--motion", "none"])
    assert mask.shape == (CROP[3] - CROP[1], CROP[2] - CROP[0])
    assert _track(root, roi, tmp_path / "t.npz", "--frames", "1") == 0
    assert int(mask.sum()) == int(load_tracks(tmp_path / "t.npz").extra["mask_pixels"][0])


@needs_real
def test_pusher_file_errors_are_clear(crop, tmp_path, capsys):
    root, _, roi, _ = crop
    rc = _track(root, roi, tmp_path / "a.npz", "--pusher-file", str(tmp_path / "missing.txt"))
    assert rc == 2 and "--pusher-file" in capsys.readouterr().err
    rc = _track(
        root, roi, tmp_path / "a.npz", "--pusher-file", str(root / "finger_position.txt"),
        "--pusher-color", "none",
    )  # fmt: skip
    assert rc == 2 and "--pusher-radius" in capsys.readouterr().err
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    rc = _track(root, roi, tmp_path / "a.npz", "--pusher-file", str(bad))
    assert rc != 0 and "x y" in capsys.readouterr().err
    assert not (tmp_path / "a.npz").exists()  # nothing written on bad input


def _tracks(T=5, M=6, pusher=None, qe=4.0):
    fields, extra = pusher_fields(T, pusher, qe)
    rng = np.random.default_rng(0)
    return Tracks(
        positions=rng.uniform(0, 50, (T, M, 2)),
        node_mask=np.ones((T, M), bool),
        adjacency=np.zeros((T, M, M), bool),
        qe=np.zeros(T),
        iterations=np.zeros(T, np.int32),
        dt=0.05,
        method="bcgng",
        extra=extra,
        **fields,
    )


def test_track_file_contract_round_trips(tmp_path):
    """``fingertips [T,C,2]``, ``fingertip_valid [T,C]``, ``units`` and ``contact_radius`` through
    save and load; without a pusher, C = 0 and no contact radius."""
    from deformjax.tracks import save_tracks

    T = 5
    xy = np.stack([np.full(T, 30.5), np.linspace(10, 20, T)], 1)
    valid = np.array([True, True, False, True, True])
    save_tracks(tmp_path / "a.npz", _tracks(T, pusher=PusherTrack(xy, valid, 7.5)))
    back = load_tracks(tmp_path / "a.npz")
    got_xy, got_valid, radius = S.contact_nodes(back)
    np.testing.assert_allclose(got_xy[:, 0], xy, rtol=1e-6)
    np.testing.assert_array_equal(got_valid[:, 0], valid)
    assert radius == pytest.approx(7.5 + CONTACT_MARGIN_X_QE * 4.0)
    assert back.units == "px"
    save_tracks(tmp_path / "b.npz", _tracks(T, pusher=None))
    none_xy, none_valid, _ = S.contact_nodes(load_tracks(tmp_path / "b.npz"))
    assert none_xy.shape == (T, 0, 2) and none_valid.shape == (T, 0)


def _fake_recording(root: Path, name: str, labels: bool):
    d = root / name
    (d / "images").mkdir(parents=True)
    cv2.imwrite(str(d / "images" / "frame0.jpg"), np.zeros((8, 8, 3), np.uint8))
    if labels:
        np.save(d / "fixed_control_points.npy", np.random.default_rng(0).uniform(0, 8, (1, 5, 2)))


def test_split_by_recording(tmp_path):
    for name, lab in [
        ("plasticine_a", True),
        ("plasticine_centre", True),
        ("plasticine_z", True),
        ("sponge_x", False),
    ]:
        _fake_recording(tmp_path, name, lab)
    recs = find_recordings(tmp_path)
    held, train = choose_split(recs, None)
    assert held.name == "plasticine_centre"
    assert [r.name for r in train] == ["plasticine_a", "plasticine_z"]  # not the sponge
    held, train = choose_split(recs, "plasticine_z")
    assert held.name == "plasticine_z" and {r.name for r in train} == {
        "plasticine_a",
        "plasticine_centre",
    }
    with pytest.raises(ValueError, match="not one of the recordings"):
        choose_split(recs, "towel")
    held, train = choose_split(recs, "sponge_x")  # unlabelled: tracked, predicted, unscored
    # no other sponge to train on: every other recording, the plasticine presses
    assert held.name == "sponge_x"
    assert [r.name for r in train] == ["plasticine_a", "plasticine_centre", "plasticine_z"]


def test_reproduce_real_refuses_bad_folders(tmp_path, capsys):
    rc = cli(["reproduce", "--preset", "real", str(tmp_path / "nope"), "--out", str(tmp_path)])
    assert rc == 2 and "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    rc = cli(["reproduce", "--preset", "real", str(tmp_path / "empty"), "--out", str(tmp_path)])
    assert rc == 2 and "no real recording" in capsys.readouterr().err
    rc = cli(["reproduce", "--preset", "quick", str(tmp_path)])
    assert rc == 2 and "--preset real" in capsys.readouterr().err
    rc = cli(["reproduce", "--preset", "quick", "--train-recordings", "plasticine_a"])
    assert rc == 2 and "--train-recordings" in capsys.readouterr().err
    for name, lab in [("plasticine_a", True), ("plasticine_centre", True)]:
        _fake_recording(tmp_path / "recs", name, lab)
    out = tmp_path / "out"
    rc = cli(["reproduce", "--preset", "real", str(tmp_path / "recs"), "--out", str(out),
              "--train-recordings", "plasticine_b", "--no-progress"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "--train-recordings plasticine_b: not among the recordings" in err
    assert not out.exists()  # refused before any work


def test_an_unlabelled_test_press_without_an_roi_is_refused_before_tracking(tmp_path, capsys):
    data = tmp_path / "data"
    _fake_recording(data, "plasticine_a", True)
    _fake_recording(data, "foam_x", False)
    out = tmp_path / "out"
    rc = cli(["reproduce", "--preset", "real", str(data), "--out", str(out),
              "--test-recording", "foam_x", "--no-progress"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "foam_x: no contour labels to place the segmentation's ROI" in err
    # the advice is one the preset can take: a rectangle in the recording's roi.txt
    assert "into foam_x/roi.txt" in err and not (out / "stages").exists()  # nothing tracked


@pytest.mark.parametrize(
    "flag",
    [["--lr", "0.1"], ["--min-iters", "0"], ["--videos"], ["--objects", "ball"], ["--jobs", "2"]],
)
def test_reproduce_real_refuses_options_it_would_ignore(tmp_path, capsys, flag):
    (tmp_path / "empty").mkdir()
    rc = cli(["reproduce", "--preset", "real", str(tmp_path / "empty"), *flag])
    err = capsys.readouterr().err
    assert rc == 2 and flag[0] in err and "synthetic presets" in err


@needs_real
@pytest.mark.slow
def test_two_d_dataset_and_rollout_on_a_real_crop(tmp_path):
    """Two short crops of the approach and first press (every 2nd frame from 0 and from 1, 12
    frames each) tracked with the pusher from the file; a 2-D dataset from them (one trains, one
    validates) has contact edges from the pusher once its contact radius (in the tracks' pixels)
    reaches the block and none while it is farther; a small model's free-running 2-D rollout
    starts on the observed frame 0 and stays finite."""
    from deformjax import dynamics
    from deformjax.io import real

    rec = real.read_real(REAL / "plasticine_centre")
    x0, y0, x1, y1 = CROP
    roi = [int(v) for v in label_roi(rec)]
    roi = (roi[0] - x0, roi[1] - y0, roi[2], roi[3])
    paths = []
    for start in (0, 1):
        root = tmp_path / f"from{start}"
        (root / "frames").mkdir(parents=True)
        frames = list(range(start, start + 24, 2))
        for i, t in enumerate(frames):
            rgb = next(real.iter_frames(rec, start=t, stop=t + 1))[y0:y1, x0:x1]
            cv2.imwrite(
                str(root / "frames" / f"frame{i}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
            )
        np.savetxt(root / "finger.txt", rec.finger_xy_px[frames] - (x0, y0), fmt="%.1f")
        out = root / "track.npz"
        rc = _track(
            root, roi, out, "--pusher-file", str(root / "finger.txt"), "--pusher-radius", "30"
        )
        assert rc == 0
        paths.append(out)
    ds = dynamics.build_dataset(
        [str(p) for p in paths], split={"train": [0], "val": [1], "test": []}
    )
    assert ds.layout.dim == 2 and ds.layout.num_contact == 1 and ds.layout.units == "px"
    M = ds.layout.num_object
    assert ds.layout.contact_radius == pytest.approx(30 + CONTACT_MARGIN_X_QE * 12.0)
    contact = ((ds.senders == M) & ds.edge_mask).sum(axis=1)  # edges sent by the pusher
    first = ds.trajectory == 0
    top = real.label_polygon(rec, 0)[:, 1].min() - y0  # the block's top edge in the crop
    finger_y = rec.finger_xy_px[0:24:2][:-1, 1] - y0  # at each sample of the first crop
    far = finger_y + ds.layout.contact_radius < top
    near = finger_y + 30 > top + 15  # the ball itself 15 px into the block
    assert far.sum() >= 2 and near.sum() >= 2  # the crop holds both
    assert contact[first][far].sum() == 0
    assert contact[first][near].min() > 0
    cfg = dynamics.ModelConfig.small("in").fitted_to(ds.layout)
    dynamics.train(ds, cfg, dynamics.TrainConfig(epochs=1), str(tmp_path / "model"))
    model = dynamics.load_model(str(tmp_path / "model"))
    traj = load_tracks(paths[0])
    r = dynamics.rollout(
        model.model_cfg, model.params, model.normalisation, traj, T=10**6,
        graph_cfg=model.graph_cfg,
    )  # fmt: skip
    assert r.positions.shape[0] == traj.num_frames and r.positions.shape[2] == 2
    on = traj.node_mask[0, : r.positions.shape[1]]
    np.testing.assert_array_equal(r.positions[0][on], traj.positions[0, : r.positions.shape[1]][on])
    assert np.isfinite(r.positions[:, on]).all()


def _translated_press(tmp_path, T=8, shift_px=2.0):
    """A labelled "press" whose block translates down by ``shift_px`` per video frame, a graph
    on a grid inside it that moves with it (tracked at half resolution, every 2nd frame), and
    blank frames for the figures."""
    from scipy.spatial import Delaunay

    from deformjax.io.real import RealRecording

    W, H = 200, 180
    edge = np.linspace(0, 1, 6, endpoint=False)
    corners = np.array([[40.3, 60.2], [160.3, 60.2], [160.3, 120.2], [40.3, 120.2]])
    rect = np.concatenate([c + edge[:, None] * (np.roll(corners, -1, 0)[i] - c)
                           for i, c in enumerate(corners)])  # fmt: skip
    down = np.array([0.0, 1.0])
    labels = np.stack([rect + shift_px * t * down for t in range(T)])
    finger = np.stack([np.array([100.0, 20.0]) + shift_px * t * down for t in range(T)])
    paths = []
    (tmp_path / "images").mkdir()
    for t in range(T):
        paths.append(tmp_path / "images" / f"frame{t}.png")
        cv2.imwrite(str(paths[-1]), np.zeros((H, W, 3), np.uint8))
    rec = RealRecording("plasticine_test", tmp_path, T, (W, H), 40.0, finger, 10.0, labels,
                        None, tuple(paths))  # fmt: skip
    gx, gy = np.meshgrid(np.linspace(50, 150, 9), np.linspace(68, 112, 5))
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    adj = np.zeros((len(grid), len(grid)), bool)
    for tri in Delaunay(grid).simplices:
        for i in range(3):
            a, b = tri[i], tri[(i + 1) % 3]
            adj[a, b] = adj[b, a] = True
    ids = np.arange(0, T, 2)
    pos = np.stack([(grid + shift_px * t * down) * 0.5 for t in ids])
    tracks = Tracks(
        positions=pos,
        node_mask=np.ones(pos.shape[:2], bool),
        adjacency=np.repeat(adj[None], len(ids), 0),
        qe=np.zeros(len(ids)),
        iterations=np.zeros(len(ids), np.int32),
        fingertips=finger[ids, None] * 0.5,
        fingertip_valid=np.ones((len(ids), 1), bool),
        dt=0.05,
        method="bcgng",
        units="px",
        contact_radius=20.0,
        extra={"qe_max": np.float64(4.0)},
    )
    return rec, tracks, ids


def test_scores_of_a_translated_press(tmp_path):
    """A graph that moves with the block carries the labels exactly (per point 0 px, through the
    half-resolution scaling), keeps its contour distance and its carried silhouette's IoU, and a
    prediction equal to it scores the same; "nothing moves" is off by the translation itself;
    the report and figures are written."""
    rec, tracks, ids = _translated_press(tmp_path)
    preset = RealPreset()
    flow = rec.labels_px.copy()  # a perfect flow floor
    mask0 = np.zeros((90, 100), bool)  # frame 0's segmentation at half resolution: the block
    mask0[30:60, 20:80] = True
    s = S.score_recording(rec, preset, tracks, flow, predicted=tracks.positions, mask0=mask0)
    series = s["series"]
    # the block and the pusher move 4 px down per tracked frame, the carried mask with them
    shape_iou = np.array(series["tracked"]["shape_iou"])
    np.testing.assert_allclose(shape_iou, shape_iou[0], rtol=1e-12)
    assert 0.95 < shape_iou[0] < 1.0  # the half-resolution mask's pixel rim against the polygon
    held_iou = np.array(series["nothing_moves"]["shape_iou"])
    assert held_iou[0] == shape_iou[0] and (np.diff(held_iou) < 0).all()
    np.testing.assert_allclose(series["tracked"]["per_point_px"], 0.0, atol=1e-9)
    np.testing.assert_allclose(series["nothing_moves"]["per_point_px"], 2.0 * ids, atol=1e-9)
    np.testing.assert_allclose(series["flow_floor"]["contour_px"], 0.0, atol=1e-9)
    tracked = np.array(series["tracked"]["contour_px"])
    # the outline moves with the block by whole pixels: the same distance on every frame, to
    # within OpenCV's rasterisation of the discs at another place (0.01 px)
    np.testing.assert_allclose(tracked, tracked[0], atol=0.01)
    held = np.array(series["nothing_moves"]["contour_px"])
    assert held[0] == tracked[0] and (np.diff(held) > 0).all()
    assert series["predicted"] == series["tracked"]  # the same arrays through the same code
    assert s["deepest_frame"] == ids[-1]
    metrics = {
        "folder": str(tmp_path),
        "settings": preset.to_dict(),
        "test_recording": rec.name,
        "train_recordings": ["a", "b"],
        "prediction_note": "in model",
        "scores": {rec.name: s},
        "skipped": {},
        "wall_seconds": 12.0,
    }
    metrics["figures"] = R.write_figures(
        tmp_path / "fig", rec, preset, tracks, s, predicted=tracks.positions, mask0=mask0
    )
    assert all(Path(f).stat().st_size > 1000 for f in metrics["figures"])
    R.write_report(tmp_path / "report.md", metrics)
    text = (tmp_path / "report.md").read_text()
    assert (
        "IoU >= 0.9 at the deepest press (carried shape)" in text
        and "whole preset <= 10 min: 12 s: met (0 of 0 stages" in text
        and "silhouette IoU, carried shape" in text
    )
    assert "Split:" not in text  # trained on the press's own object: nothing to say
    R.write_report(tmp_path / "report.md", {**metrics, "split_note": "trained on others"})
    assert "\nSplit: trained on others.\n" in (tmp_path / "report.md").read_text()
    assert R._strict_json({"a": [float("nan"), 1.0]}) == {"a": [None, 1.0]}
    # the block moved 2 px x 6 video frames between the first and the last tracked frame
    assert S.loop_closure_px(tracks, preset) == pytest.approx(12.0, rel=1e-6)


def test_training_parts_cut_presses_to_one_shape_and_mirror_them(tmp_path):
    """Presses of 12 and 10 tracked frames give training parts of one shape (the shortest
    press's first three quarters) and validation parts right after them; the mirror images join
    the training split only, and are the augmentation module's mirror of the same frames."""
    from deformjax.dynamics import augment

    _, tracks, _ = _translated_press(tmp_path, T=24)  # 12 tracked frames
    short = frames_of(tracks, 0, 10)
    named = [("a", tracks), ("b", short)]
    parts, names, split = training_parts(RealPreset(mirror=False, train_whole=False), named)
    n = int(round(10 * (1 - VAL_FRACTION)))
    assert [parts[i].num_frames for i in split["train"]] == [n, n]
    assert [parts[i].num_frames for i in split["val"]] == [10 - n, 10 - n]
    np.testing.assert_array_equal(parts[split["val"][0]].positions, tracks.positions[n:10])
    parts, names, split = training_parts(RealPreset(mirror=True, train_whole=False), named)
    assert len(split["train"]) == 4 and len(split["val"]) == 2
    mirrored = parts[split["train"][1]]
    assert names[split["train"][1]] == f"a[:{n}] mirrored"
    np.testing.assert_array_equal(
        mirrored.positions, augment.mirrored(frames_of(tracks, 0, n)).positions
    )
    with pytest.raises(ValueError, match="at least 2"):
        training_parts(RealPreset(), [("c", frames_of(tracks, 0, 3))])


def test_training_on_whole_presses_keeps_the_validation_quarter(tmp_path):
    _, tracks, _ = _translated_press(tmp_path, T=24)  # 12 tracked frames
    parts, names, split = training_parts(RealPreset(mirror=True, train_whole=True), [("a", tracks)])
    n = int(round(12 * (1 - VAL_FRACTION)))
    assert [parts[i].num_frames for i in split["train"]] == [12, 12]
    np.testing.assert_array_equal(parts[split["train"][0]].positions, tracks.positions)
    assert names[split["val"][0]] == f"a[{n}:12]" and parts[split["val"][0]].num_frames == 12 - n


def test_rotated_and_scaled_training_copies_keep_the_geometry_about_the_pusher(tmp_path):
    """With rotate_deg and scale_by each training view (the press and its mirror image) is
    joined by copies rotated by +/- the angle and scaled by 1 +/- the fraction about the
    pusher's frame-0 position: a rotation keeps every distance to that point, a scale multiplies
    it, and validation stays the recorded press."""
    _, tracks, _ = _translated_press(tmp_path, T=24)  # 12 tracked frames
    preset = RealPreset(mirror=True, train_whole=True, rotate_deg=5.0, scale_by=0.1)
    parts, names, split = training_parts(preset, [("a", tracks)])
    assert len(split["train"]) == 2 * (1 + 2 + 2) and len(split["val"]) == 1
    origin = tracks.fingertips[0, 0, :2].astype(np.float64)
    nm = np.asarray(tracks.node_mask)

    def dist(tr):
        return np.linalg.norm(np.asarray(tr.positions, np.float64) - origin, axis=-1)[nm]

    by_name = {names[i]: parts[i] for i in split["train"]}
    base = dist(tracks)
    # float32 positions: a relative error of about 1e-7 of ~100 px coordinates
    for name in ("a[:12] rotated 5", "a[:12] rotated -5", "a[:12] mirrored rotated 5"):
        np.testing.assert_allclose(dist(by_name[name]), base, rtol=1e-5)
    np.testing.assert_allclose(dist(by_name["a[:12] scaled 1.1"]), 1.1 * base, rtol=1e-5)
    np.testing.assert_allclose(dist(by_name["a[:12] mirrored scaled 0.9"]), 0.9 * base, rtol=1e-5)
    rotated = np.asarray(by_name["a[:12] rotated 5"].positions, np.float64)
    assert np.abs(rotated - tracks.positions).max() > 1.0  # it did turn
    np.testing.assert_array_equal(parts[split["val"][0]].positions, tracks.positions[9:12])


def test_rest_without_contact_moves_nodes_only_while_the_pusher_touches():
    """Two nodes, a rollout stepping +1 px in x per frame; the pusher touches node 0 on frames
    2-3 only (within the radius of the constrained positions), so only steps 2->3 and 3->4 are
    taken; an unobserved pusher touches nothing."""
    T = 7
    pos = np.zeros((T, 2, 2))
    pos[:, :, 0] = np.arange(T)[:, None] + np.array([0.0, 50.0])
    far, near = np.array([0.0, 100.0]), np.array([0.0, 3.0])
    pusher = np.stack([near if t in (2, 3) else far for t in range(T)])
    out = rest_without_contact(pos, pusher, np.ones(T, bool), radius=5.0)
    np.testing.assert_array_equal(out[:, 0, 0], [0, 0, 0, 1, 2, 2, 2])
    np.testing.assert_array_equal(out[:, 1, 0], 50 + out[:, 0, 0])
    np.testing.assert_array_equal(out[:, :, 1], 0.0)
    unseen = rest_without_contact(pos, pusher, np.zeros(T, bool), radius=5.0)
    np.testing.assert_array_equal(unseen, np.repeat(pos[:1], T, axis=0))
    with pytest.raises(ValueError, match="pusher must be"):
        rest_without_contact(pos, pusher[:3], np.ones(3, bool), 5.0)


def test_above_table_and_the_presets_constraints(tmp_path):
    _, tracks, _ = _translated_press(tmp_path)  # the block moves down: through its table
    table = float(tracks.positions[0, :, 1].max())
    out = constrained(RealPreset(table="output", pusher_ball="off"), tracks.positions, tracks, 20.0)
    assert out[..., 1].max() == table
    np.testing.assert_array_equal(out[..., 0], tracks.positions[..., 0])
    moved = tracks.positions[..., 1] <= table
    np.testing.assert_array_equal(out[..., 1][moved], tracks.positions[..., 1][moved])
    same = constrained(RealPreset(table=False, pusher_ball=False), tracks.positions, tracks, 20.0)
    np.testing.assert_array_equal(same, tracks.positions)
    both = constrained(
        RealPreset(table=True, pusher_ball=False, rest_without_contact=True),
        tracks.positions,
        tracks,
        20.0,
    )
    # the pusher (y 10 + 2 t at half resolution) never comes within 20 px of the block (y 34+)
    np.testing.assert_array_equal(both, np.repeat(tracks.positions[:1], len(both), axis=0))


def test_prediction_dataset_holds_the_test_press_and_the_history(tmp_path):
    _, tracks, _ = _translated_press(tmp_path, T=24)
    preset = RealPreset(history=2)
    ds = prediction_dataset(preset, [("a", tracks), ("b", frames_of(tracks, 1, 12))], ("t", tracks))
    assert ds.layout.history == 2 and ds.layout.dim == 2
    assert ds.split["test"] == [len(ds.sources) - 1] and ds.sources[-1] == "t"
    assert ds.layout.contact_radius == pytest.approx(tracks.contact_radius)


def test_an_unlabelled_test_press_is_reported_with_what_cannot_be_scored(tmp_path):
    """Without labels: the report says which scores are missing and why, and gives the label-free
    comparison with the tracked outline (a prediction equal to the tracking is 0 px from it,
    "nothing moves" is not)."""
    rec, tracks, _ = _translated_press(tmp_path)
    preset = RealPreset()
    vs = S.contour_against_tracks(tracks, preset, predicted=tracks.positions)
    # identical outlines: 0 up to float64 round-off in the point-to-segment distances
    assert vs["predicted"] == pytest.approx(0.0, abs=1e-9) and vs["nothing_moves"] > 1.0
    # the series behind the means: frame 0 is the same graph for both; the block moves away
    # from frame 0's place, so "nothing moves" strays further with every frame
    series = S.against_tracks_series(tracks, preset, predicted=tracks.positions)
    held = series["nothing_moves"]
    assert held[0] == pytest.approx(0.0, abs=1e-9) and (np.diff(held) > 0).all()
    assert vs["nothing_moves"] == pytest.approx(np.mean(held[1:]), rel=1e-12)
    figures = R.write_unlabelled_figures(
        tmp_path / "fig", dataclasses.replace(rec, labels_px=None), preset, tracks,
        predicted=tracks.positions,
    )  # fmt: skip
    assert [Path(f).name for f in figures] == ["outlines.png", "contour_error.png"]
    assert all(Path(f).stat().st_size > 1000 for f in figures)
    metrics = {
        "folder": str(tmp_path),
        "settings": preset.to_dict(),
        "test_recording": "sponge_x",
        "train_recordings": [],
        "prediction_note": "no other recording to train on (the folder holds sponge_x alone)",
        "scores": {},
        "unscored": {"sponge_x": UNLABELLED_NOTE},
        "against_tracks": {"sponge_x": vs},
        "skipped": {},
        "figures": [],
        "wall_seconds": 3.0,
    }
    R.write_report(tmp_path / "report.md", metrics)
    text = (tmp_path / "report.md").read_text()
    assert "sponge_x: no contour labels" in text and "cannot be scored" in text
    assert "| predicted (free-running) | 0.0 |" in text and "not measured on sponge_x" in text
    R.write_report(tmp_path / "report.md", {**metrics, "figures": figures, "prediction": "x"})
    text = (tmp_path / "report.md").read_text()
    assert R.UNLABELLED_CAPTIONS["outlines"] in text and R.HELD_CAPTIONS["outlines"] not in text
    # no prediction: the tracked row alone, and captions that speak of no red curve
    alone = R.write_unlabelled_figures(
        tmp_path / "fig_none", dataclasses.replace(rec, labels_px=None), preset, tracks
    )
    R.write_report(tmp_path / "report.md", {**metrics, "figures": alone, "prediction": None})
    text = (tmp_path / "report.md").read_text()
    assert R.NO_PREDICTION_CAPTIONS["contour_error"] in text and "red curve" not in text


def test_the_prediction_is_the_mean_of_the_ensembles_rollouts(tmp_path, monkeypatch):
    """``predict`` trains ``ensemble`` models with consecutive seeds, one cached stage each, and
    returns the mean of their rollouts (training replaced by a stand-in whose rollout is its
    seed, so the mean is known)."""
    from types import SimpleNamespace

    from deformjax.pipeline.stages import Runner

    _, tracks, _ = _translated_press(tmp_path, T=24)
    M = tracks.positions.shape[1]

    def fake(ds, model_cfg, train_cfg, out, constrain=None):
        assert model_cfg.contact_motion == "next" and ds.split["test"] == [len(ds.sources) - 1]
        assert model_cfg.contact_radius_factor == 1.5  # the preset's reach reaches the model
        return np.full((tracks.num_frames, M, 2), float(train_cfg.seed))

    monkeypatch.setattr(real_dynamics, "train_and_roll_out", fake)
    by_name = {n: (None, tracks if n != "b" else frames_of(tracks, 1, 12)) for n in "abt"}
    recs = [SimpleNamespace(name=n) for n in "ab"]
    runner = Runner(tmp_path / "stages", log=lambda *a: None)
    preset = RealPreset(seed=4, ensemble=3, contact_radius_factor=1.5)
    pred, note, each = predict(runner, preset, SimpleNamespace(name="t"), recs, by_name, False)
    np.testing.assert_array_equal(pred, 5.0)  # the mean of seeds 4, 5, 6
    assert [float(np.unique(r)[0]) for r in each] == [4.0, 5.0, 6.0]  # each seed's, in order
    assert "mean of 3 seeds' rollouts" in note
    assert [h["name"] for h in runner.history] == [f"train_rollout/seed{s}" for s in (4, 5, 6)]


def test_substeps_roll_out_the_slowed_press_and_keep_its_tracked_frames(tmp_path, monkeypatch):
    """With ``substeps = 2`` the model is rolled out on the held-out press slowed down (twice
    the frames less one, the pusher between its tracked places) and the prediction is every
    2nd frame of that rollout: the tracked frames. The stand-in training's rollout is its test
    trajectory's own pusher track, so what reached it is seen."""
    from types import SimpleNamespace

    from deformjax.pipeline.stages import Runner

    _, tracks, _ = _translated_press(tmp_path, T=24)
    T, M = tracks.num_frames, tracks.positions.shape[1]
    seen = []

    def fake(ds, model_cfg, train_cfg, out, constrain=None):
        test = ds.trajectories[ds.split["test"][0]]
        seen.append(test.num_frames)
        finger = np.asarray(test.positions)[:, M:, :2]  # the contact node after the object's
        return np.repeat(finger[:, :1], M, axis=1)

    monkeypatch.setattr(real_dynamics, "train_and_roll_out", fake)
    by_name = {n: (None, tracks if n != "b" else frames_of(tracks, 1, 12)) for n in "abt"}
    recs = [SimpleNamespace(name=n) for n in "ab"]
    runner = Runner(tmp_path / "stages", log=lambda *a: None)
    preset = RealPreset(ensemble=1, substeps=2, table="off", pusher_ball="off")
    pred, note, _ = predict(runner, preset, SimpleNamespace(name="t"), recs, by_name, False)
    assert seen == [2 * T - 1] and pred.shape == (T, M, 2)
    finger = tracks.fingertips[:, 0, :2]
    np.testing.assert_allclose(pred, np.repeat(finger[:, None], M, 1), rtol=0, atol=1e-5)
    assert "2 model steps per tracked frame" in note


def test_the_kinematic_baseline_is_frame_0_pushed_out_of_the_ball(tmp_path):
    """The baseline without learning: with no constraint it is "nothing moves" (frame 0's graph
    on every frame); with the pusher's ball in the step no node is left inside the ball, the
    nodes it pushes stay pushed (plastic), and the nodes it never reaches do not move."""
    from types import SimpleNamespace

    _, tracks, _ = _translated_press(tmp_path, T=24)
    r = 8.0  # the ball's radius (tracked px): it reaches the graph's top row as it descends
    tracks = dataclasses.replace(tracks, extra={**tracks.extra, "pusher_radius_px": r})
    by_name = {n: (None, tracks if n != "b" else frames_of(tracks, 1, 12)) for n in "abt"}
    recs, held = [SimpleNamespace(name=n) for n in "ab"], SimpleNamespace(name="t")
    x0 = tracks.positions[:1]
    off = kinematic_prediction(RealPreset(pusher_ball="off"), held, recs, by_name)
    # the rollout runs in float32: frame 0's positions come back to float32 rounding
    np.testing.assert_allclose(off, np.repeat(x0, len(off), 0), rtol=0, atol=1e-5)
    on = kinematic_prediction(RealPreset(), held, recs, by_name)
    finger = tracks.fingertips[:, 0, :2]
    assert np.linalg.norm(on[1:] - finger[1:, None], axis=-1).min() >= r - 1e-3
    moved = np.linalg.norm(on - x0, axis=-1) > 1e-3
    assert moved[-1].sum() >= 1 and (moved[-1] >= moved[-2]).all()  # pushed nodes stay pushed
    reached = (np.linalg.norm(x0 - finger[:, None], axis=-1) < r + 1.0).any(axis=0)
    assert not moved[:, ~reached].any()


def test_the_kinematic_baseline_shares_the_predictions_dataset(tmp_path, monkeypatch):
    """Given the dataset :func:`held_out_dataset` built for the prediction, the kinematic
    baseline builds none of its own and scores the very same rollout (the same code path on
    the same arrays: exact)."""
    from types import SimpleNamespace

    _, tracks, _ = _translated_press(tmp_path, T=24)
    tracks = dataclasses.replace(tracks, extra={**tracks.extra, "pusher_radius_px": 8.0})
    by_name = {n: (None, tracks if n != "b" else frames_of(tracks, 1, 12)) for n in "abt"}
    recs, held = [SimpleNamespace(name=n) for n in "ab"], SimpleNamespace(name="t")
    built = kinematic_prediction(RealPreset(), held, recs, by_name)
    ds, why = held_out_dataset(RealPreset(), held, recs, by_name)
    assert why is None and ds.split["test"] == [len(ds.sources) - 1]
    calls = []
    monkeypatch.setattr(real_dynamics, "prediction_dataset", lambda *a: calls.append(a))
    shared = kinematic_prediction(RealPreset(), held, recs, by_name, ds)
    assert calls == []  # nothing built again
    np.testing.assert_array_equal(shared, built)
    # a dataset that cannot be built: the reason, and no baseline
    short = {n: (None, frames_of(tracks, 0, 3)) for n in "abt"}
    monkeypatch.undo()
    ds, why = held_out_dataset(RealPreset(), held, recs, short)
    assert ds is None and "at least 2 each" in why
    assert kinematic_prediction(RealPreset(), held, recs, short) is None


def test_a_failed_prediction_is_reported_and_fails_the_command(tmp_path, monkeypatch, capsys):
    """A training or rollout stage that fails leaves the report standing (its note says why) and
    makes ``reproduce --preset real`` exit 1 naming it, as the synthetic presets do."""
    data = tmp_path / "data"
    _fake_recording(data, "plasticine_a", True)

    def failed(folder, out, preset, force=(), progress=True):
        return {"failures": {"prediction": "stage train_rollout/seed0 failed"}, "figures": [],
                "wall_seconds": 1.0}  # fmt: skip

    monkeypatch.setattr(pipeline_real, "reproduce_real", failed)
    rc = cli(["reproduce", "--preset", "real", str(data), "--out", str(tmp_path / "out")])
    assert rc == 1 and "FAILED prediction: stage train_rollout/seed0" in capsys.readouterr().err
    monkeypatch.setattr(
        pipeline_real, "reproduce_real", lambda *a, **k: {**failed(*a), "failures": {}}
    )
    assert cli(["reproduce", "--preset", "real", str(data), "--out", str(tmp_path / "out")]) == 0


def test_pixel_maps_between_scales_keep_pixel_centres():
    from deformjax.pipeline.real_scores import to_full_px, to_tracked_px

    # at half scale the tracked pixel 0 covers full pixels 0 and 1: its centre is 0.5
    np.testing.assert_allclose(to_full_px([[0.0, 3.0]], 0.5), [[0.5, 6.5]])
    xy = np.random.default_rng(0).uniform(0, 1288, (20, 2))
    np.testing.assert_allclose(to_full_px(to_tracked_px(xy, 0.5), 0.5), xy, atol=1e-9)
    # the block mean a resize to half scale takes (INTER_AREA) is centred where the map says
    img = np.zeros((8, 8), np.float32)
    img[4:6, 2:4] = 1.0  # full-res blob centred at (x, y) = (2.5, 4.5)
    small = cv2.resize(img, (4, 4), interpolation=cv2.INTER_AREA)
    ys, xs = np.nonzero(small > 0.5)
    np.testing.assert_allclose(to_full_px([[xs.mean(), ys.mean()]], 0.5), [[2.5, 4.5]])


def test_seed_spread_names_the_seed_that_strays_from_the_tracking(tmp_path):
    """Two seeds' free runs on the tracked graph and one that sinks 20 tracked px (40 full-
    resolution px) by the last frame: the sinking seed's RMS distance from the tracked nodes is
    what it sank (per frame), over twice the median, its outline farther from the tracked one,
    and it is named, in the metrics and in the report; the tracked block's last-frame
    displacement is its translation (2 px x 6 video frames)."""
    from deformjax.pipeline import real_report
    from deformjax.pipeline.real_scores import STRAY_FACTOR, seed_spread

    _, tracks, _ = _translated_press(tmp_path, T=8)
    preset = RealPreset()  # scale 0.5: the tracks' pixels are half the full resolution's
    good = np.asarray(tracks.positions, np.float64)
    sink = good + np.linspace(0, 20, len(good))[:, None, None] * np.array([0.0, 1.0])
    spread = seed_spread(tracks, preset, [good, sink, good], [0, 1, 2])
    d = [row["rmse_to_tracked_px"] for row in spread["seeds"]]
    assert d[0] == 0.0 and d[2] == 0.0 and d[1] > 0  # the tracked graph itself: no distance
    # the sinking seed: 40 full-resolution px at the last of 4 tracked frames, linearly
    assert d[1] == pytest.approx(np.mean([40 / 3, 80 / 3, 40]), rel=1e-6)
    c = [row["contour_to_tracked_px"] for row in spread["seeds"]]
    assert c[0] == c[2] and c[1] > c[0]
    assert spread["strays"] == [1] and d[1] > STRAY_FACTOR * spread["median_rmse_to_tracked_px"]
    assert spread["tracked_last_frame_displacement_px"] == pytest.approx(12.0, rel=1e-6)
    moved = [row["last_frame_displacement_px"] for row in spread["seeds"]]
    assert moved[0] == pytest.approx(12.0, rel=1e-6) and moved[1] == pytest.approx(52.0, rel=1e-6)
    lines = "\n".join(real_report._seed_section(spread))
    assert "**Seed 1 strays**" in lines and lines.count("\n| ") == 4  # header and three seeds
    calm = seed_spread(tracks, preset, [good, good + 0.1, good + 0.15], [0, 1, 2])
    assert calm["strays"] == [] and "strays" not in "\n".join(real_report._seed_section(calm))
    two = seed_spread(tracks, preset, [good, sink], [0, 1])  # a median between two: no flag
    assert two["strays"] is None and "no seed is named" in "\n".join(real_report._seed_section(two))
    # a node gone at the last frame (its slot at the origin) does not count in the displacement
    nm = np.asarray(tracks.node_mask).copy()
    nm[-1, 0] = False
    pos = np.asarray(tracks.positions).copy()
    pos[-1, 0] = 0.0
    gone = dataclasses.replace(tracks, node_mask=nm, positions=pos)
    alive = seed_spread(gone, preset, [good, good, good], [0, 1, 2])
    assert alive["tracked_last_frame_displacement_px"] == pytest.approx(12.0, rel=1e-6)


def test_a_slowed_press_keeps_every_tracked_frame_and_interpolates_between_them():
    """``slowed`` against a loop written out here: frame k*K is tracked frame k, bit for bit;
    between them nodes and the pusher observed at both ends move on the straight line, the
    others keep the earlier frame; ``tracked_frames`` cuts a rollout back to the tracked frames."""
    from deformjax.pipeline.real_dynamics import slowed, tracked_frames

    rng = np.random.default_rng(3)
    T, N, K = 5, 6, 3
    tr = _tracks(T, N, pusher=PusherTrack(rng.uniform(0, 50, (T, 2)), np.ones(T, bool), 7.5))
    tr.adjacency[:] = rng.random(tr.adjacency.shape) < 0.5
    tr.node_mask[2, 4] = False  # a node lost for one frame, its position not a number
    tr.positions[2, 4] = np.nan
    tr.fingertip_valid[3, 0] = False
    tr.extra["qe_px"] = np.arange(T, dtype=float)
    assert slowed(tr, 1) is tr
    s = slowed(tr, K)
    assert s.num_frames == (T - 1) * K + 1 and s.dt == tr.dt and s.units == tr.units
    assert s.extra == {"pusher_radius_px": 7.5}  # the per-frame entry left out
    np.testing.assert_array_equal(tracked_frames(s.positions, RealPreset(substeps=K)), tr.positions)
    np.testing.assert_array_equal(s.node_mask[::K], tr.node_mask)
    np.testing.assert_array_equal(s.fingertips[::K], tr.fingertips)
    for t in range(T - 1):
        for j in range(1, K):
            a, w = t * K + j, j / K
            np.testing.assert_array_equal(s.adjacency[a], tr.adjacency[t])
            np.testing.assert_array_equal(s.node_mask[a], tr.node_mask[t])
            for n in range(tr.positions.shape[1]):
                both = tr.node_mask[t, n] and tr.node_mask[t + 1, n]
                want = (
                    (1 - w) * tr.positions[t, n] + w * tr.positions[t + 1, n]
                    if both
                    else tr.positions[t, n]
                )
                # the interpolation's rounding in the tracks' float type: a few ulps of 50 px
                np.testing.assert_allclose(s.positions[a, n], want, rtol=0, atol=1e-4)
            both = tr.fingertip_valid[t, 0] and tr.fingertip_valid[t + 1, 0]
            want = (1 - w) * tr.fingertips[t, 0] + w * tr.fingertips[t + 1, 0]
            np.testing.assert_allclose(
                s.fingertips[a, 0], want if both else tr.fingertips[t, 0], rtol=0, atol=1e-4
            )
    with pytest.raises(ValueError, match="whole number"):
        slowed(tr, 0)
    with pytest.raises(ValueError, match="substeps"):
        RealPreset(substeps=1.5)

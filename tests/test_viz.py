"""`deformjax view` and overlay videos: the .rrd read back with Rerun's own reader (its chunk
store and dataframe API), the video read back with OpenCV, the message without the extra, and
the drawing/projection helpers against independent references (cv2.projectPoints, brute force).

All inputs are tiny hand-built files (a synthetic trajectory of 6 frames at 64x48 px, its track,
a fake run folder, a fake real side-view folder), so nothing here simulates or tracks.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from deformjax import cli
from deformjax.tracks import Tracks, save_tracks
from deformjax.viz import palette, rerun_log, scene, video

T, H, W, M, P, N = 6, 48, 64, 8, 40, 30
K = np.array([[60.0, 0, (W - 1) / 2], [0, 60.0, (H - 1) / 2], [0, 0, 1]])  # pixel centres


def _track_arrays(rng, D=3):
    if D == 3:
        pos = np.array([0.0, 0.0, 0.5]) + 0.02 * rng.standard_normal((T, M, 3))
    else:
        pos = np.array([W / 2, H / 2]) + 5.0 * rng.standard_normal((T, M, 2))
    node_mask = np.ones((T, M), bool)
    node_mask[:, -1] = False  # one empty slot: it must never be drawn or logged
    adj = np.zeros((T, M, M), bool)
    for i in range(M - 2):
        adj[:, i, i + 1] = adj[:, i + 1, i] = True
    tips = np.zeros((T, 3, 7), np.float32)
    tips[..., :3] = pos[:, :3, :].mean(1, keepdims=True) if D == 3 else 0.0
    tips[..., 3] = 1.0
    return Tracks(
        positions=pos.astype(np.float32),
        node_mask=node_mask,
        adjacency=adj,
        qe=np.full(T, 0.004, np.float32),
        iterations=np.full(T, 10, np.int32),
        fingertips=tips,
        fingertip_valid=np.ones((T, 3), bool) if D == 3 else np.zeros((T, 3), bool),
        dt=1 / 30,
        method="bcgng",
    )


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A synthetic trajectory file with every frame stored, and its track file."""
    from deformjax.sim.store import save_trajectory
    from deformjax.sim.world import Trajectory

    d = tmp_path_factory.mktemp("viz")
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (T, H, W, 3), dtype=np.uint8)
    depth = np.full((T, H, W), 500, np.uint16)
    mask = np.zeros((T, H, W), bool)
    mask[:, 10:30, 20:40] = True
    tips = np.zeros((T, 3, 7), np.float32)
    tips[..., 2], tips[..., 3] = 0.5, 1.0
    traj = Trajectory(
        object_name="small_sponge",
        seed=0,
        dt=1 / 30,
        depth_scale=0.001,
        intrinsics=K,
        particles=(0.01 * rng.standard_normal((T, P, 3)) + [0, 0, 0.5]).astype(np.float32),
        fingertips=tips,
        contact=np.zeros((T, 3), bool),
        joints=np.zeros((T, 4), np.float32),
        frame_ids=np.arange(T, dtype=np.int32),
        cloud=(0.01 * rng.standard_normal((T, N, 3)) + [0, 0, 0.5]).astype(np.float32),
        cloud_mask=np.ones((T, N), bool),
        object_mask=mask,
        rgb=rgb,
        depth=depth,
    )
    traj_path = save_trajectory(d / "traj.npz", traj, images=True)
    tracks = _track_arrays(rng)
    track_path = d / "tracks.npz"
    save_tracks(track_path, tracks)
    return d, traj_path, track_path, tracks


def _run_view(*argv) -> int:
    return cli.main(["view", *map(str, argv), "--no-progress"])


@pytest.fixture(scope="module")
def rrd(files):
    pytest.importorskip("rerun")
    d, traj_path, track_path, _ = files
    out = d / "view.rrd"
    assert _run_view(traj_path, "--track", track_path, "--out", out, "--video", d / "v.mp4") == 0
    return out


def _store(path):
    import rerun as rr

    return rr.chunk.RrdReader(path).store()


def _entities(path) -> set[str]:
    return {c.entity_path for c in _store(path).schema().component_columns()}


def _frames_of(path, entity: str) -> list[int]:
    """The ``frame`` values at which ``entity`` holds data, through the dataframe API."""
    pytest.importorskip("datafusion")
    table = _store(path).stream().collect().reader("frame", contents=entity).to_arrow_table()
    return sorted(table.column("frame").to_pylist())


def test_rrd_holds_the_expected_entities(rrd):
    expected = {
        "/world/camera",
        "/world/camera/image",
        "/world/depth_camera/depth",
        "/world/camera/mask",
        "/world/cloud",
        "/world/material",
        "/world/graph/bcgng/nodes",
        "/world/graph/bcgng/edges",
        "/world/camera/image/graph/bcgng/nodes",
        "/world/fingertips/1",
        "/world/fingertips/contact_region",
        "/world/contacts/bcgng",
        "/metrics/qe/bcgng",
    }
    assert expected <= _entities(rrd)


@pytest.mark.parametrize(
    "entity", ["/world/camera/image", "/world/graph/bcgng/nodes", "/world/cloud"]
)
def test_rrd_has_one_row_per_frame(rrd, entity):
    assert _frames_of(rrd, entity) == list(range(T))


def test_rrd_nodes_are_the_track_with_slot_ids(rrd, files):
    """Frame 3's logged nodes are the track's present nodes (same float32 values, one copy
    chain) with their slot ids as class ids; the empty slot is left out."""
    import pyarrow as pa

    pytest.importorskip("datafusion")
    tracks = files[3]
    table = (
        _store(rrd)
        .stream()
        .collect()
        .reader("frame", contents="/world/graph/bcgng/nodes")
        .to_arrow_table()
    )
    row = table.column("frame").to_pylist().index(3)

    def cell(suffix):
        (name,) = [c for c in table.column_names if c.endswith(suffix)]
        value = table.column(name)[row]
        return pa.array(value.values).to_numpy(zero_copy_only=False)

    pos = np.stack(cell("Points3D:positions"))
    ids = cell("Points3D:class_ids")
    present = np.flatnonzero(tracks.node_mask[3])
    np.testing.assert_array_equal(ids, present)
    np.testing.assert_array_equal(pos.astype(np.float32), tracks.positions[3][present])


def test_video_reads_back_with_frame_count_and_size(rrd, files):
    cap = cv2.VideoCapture(str(files[0] / "v.mp4"))
    assert cap.isOpened()
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        assert frame.shape == (H, W, 3)
        n += 1
    cap.release()
    assert n == T


def test_view_without_rerun_says_what_to_install(files, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` now raises ImportError
    d, traj_path, track_path, _ = files
    out = d / "missing.rrd"
    assert _run_view(traj_path, "--track", track_path, "--out", out) == 1
    err = capsys.readouterr().err
    assert 'pip install -e ".[viz]"' in err and "Traceback" not in err
    assert not out.exists()


def test_video_only_works_without_rerun(files, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "rerun", None)
    _, traj_path, track_path, _ = files
    assert (
        _run_view(traj_path, "--track", track_path, "--no-rrd", "--video", tmp_path / "a.mp4") == 0
    )
    cap = cv2.VideoCapture(str(tmp_path / "a.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == T


def test_bad_inputs_give_clear_errors(files, tmp_path, capsys):
    """A missing input is exit 1 with its name; a wrong output name or an output that would
    replace an input is a usage error (exit 2) before any work; nothing is written."""
    d, traj_path, track_path, _ = files
    assert _run_view(tmp_path / "nope.npz", "--no-rrd", "--video", tmp_path / "x.mp4") == 1
    assert "does not exist" in capsys.readouterr().err
    assert _run_view(traj_path, "--no-rrd", "--video", tmp_path / "x.avi") == 2
    assert ".mp4" in capsys.readouterr().err
    existing = tmp_path / "old.rrd"
    existing.write_bytes(b"keep")
    assert _run_view(traj_path, "--track", track_path, "--out", existing) == 2
    assert "--force" in capsys.readouterr().err and existing.read_bytes() == b"keep"
    assert not (tmp_path / "x.mp4").exists()


def test_a_damaged_input_file_is_named_without_a_traceback(files, tmp_path, capsys):
    """A cut .npz (not a zip any more) as PATH or as --track: exit 1, one message naming it."""
    _, traj_path, track_path, _ = files
    for name, src in (("cut_traj.npz", traj_path), ("cut_tracks.npz", track_path)):
        data = src.read_bytes()
        (tmp_path / name).write_bytes(data[: len(data) // 2])
    video = tmp_path / "x.mp4"
    assert _run_view(tmp_path / "cut_traj.npz", "--no-rrd", "--video", video) == 1
    err = capsys.readouterr().err
    assert "cut_traj.npz" in err and "Traceback" not in err
    cut = tmp_path / "cut_tracks.npz"
    assert _run_view(traj_path, "--track", cut, "--no-rrd", "--video", video) == 1
    err = capsys.readouterr().err
    assert "cut_tracks.npz" in err and "Traceback" not in err
    assert not video.exists()


@pytest.mark.parametrize("output", ["rrd", "video"])
def test_a_failed_write_leaves_no_half_written_output(files, tmp_path, capsys, monkeypatch, output):
    """A write that fails part way (the disk full) leaves neither the output nor a partial file:
    each is written under a temporary name and renamed once whole."""
    _, traj_path, track_path, _ = files

    def fail(scene, path, **_):
        Path(path).write_bytes(b"half")
        raise OSError(28, "No space left on device")

    if output == "rrd":
        pytest.importorskip("rerun")
        monkeypatch.setattr(rerun_log, "log_scene", fail)
        args = ["--out", tmp_path / "v.rrd"]
    else:
        monkeypatch.setattr(video, "write_overlay_video", fail)
        args = ["--no-rrd", "--video", tmp_path / "v.mp4"]
    assert _run_view(traj_path, "--track", track_path, *args) == 1
    err = capsys.readouterr().err
    assert "No space left" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_a_folder_tracked_skipping_a_damaged_frame_is_drawn(tmp_path):
    """A track made with ``--on-bad-frame skip`` (its ``stamp_s`` leaves frame 2 out) is drawn
    on the frames it was made from: the damaged file is skipped again, the rows stay matched."""
    for t in range(4):
        cv2.imwrite(str(tmp_path / f"f{t}.png"), np.full((H, W, 3), 40 * t, np.uint8))
    data = (tmp_path / "f2.png").read_bytes()
    (tmp_path / "f2.png").write_bytes(data[: len(data) // 2])
    tr = _track_arrays(np.random.default_rng(1), D=2)
    stamps = np.array([0, 1, 3]) * tr.dt
    tr = scene._cut_tracks(dataclasses.replace(tr, extra={"stamp_s": stamps}), 3)
    save_tracks(tmp_path.parent / f"{tmp_path.name}_tracks.npz", tr)
    sc = scene.load_scene(tmp_path, tmp_path.parent / f"{tmp_path.name}_tracks.npz")
    with pytest.warns(UserWarning, match="f2.png"):
        shown = [(t, int(rgb[0, 0, 0])) for t, rgb, _ in sc.frames()]
    assert shown == [(0, 0), (1, 40), (2, 120)]


def test_a_folder_of_one_trajectory_is_streamed_like_the_file(files, tmp_path, monkeypatch):
    """A folder holding one trajectory file is that file's scene, read frame by frame (never
    through the whole-file recording reader)."""
    from deformjax import io

    _, traj_path, _, _ = files
    (tmp_path / "traj.npz").write_bytes(traj_path.read_bytes())
    monkeypatch.setattr(io, "open_recording", lambda *a, **k: pytest.fail("loaded whole"))
    a, b = scene.load_scene(tmp_path), scene.load_scene(traj_path)
    assert a.num_frames == b.num_frames == T
    for (ta, ra, da), (tb, rb, db) in zip(a.frames(), b.frames(), strict=True):
        assert ta == tb
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(da, db)


def test_prefetch_stops_its_thread_when_the_consumer_stops_early():
    """A consumer that stops after two frames (an error while logging, --frames) ends the
    read-ahead thread, which closes its source, instead of leaving it blocked on a full queue."""
    import threading

    closed = threading.Event()

    def source():
        try:
            yield from range(1000)
        finally:
            closed.set()

    it = scene._prefetch(source(), depth=2)
    assert [next(it), next(it)] == [0, 1]
    it.close()
    assert closed.wait(timeout=5.0)  # the thread polls its stop flag every 0.1 s


def test_palette_is_stable_and_distinct():
    """A slot's colour does not depend on the capacity M, and the first 64 slots differ."""
    np.testing.assert_array_equal(palette.slot_colors(64)[:16], palette.slot_colors(16))
    np.testing.assert_array_equal(palette.slot_colors([5, 2]), palette.slot_colors(6)[[5, 2]])
    assert len({tuple(c) for c in palette.slot_colors(64)}) == 64


def test_projection_matches_opencv():
    rng = np.random.default_rng(2)
    pts = rng.uniform([-0.1, -0.1, 0.3], [0.1, 0.1, 0.8], (50, 3))
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, None)
    px, front = rerun_log.project(pts, K)
    assert front.all()
    # float64 throughout; 1e-9 px covers the two evaluation orders
    np.testing.assert_allclose(px, ref[:, 0], atol=1e-9)
    assert not rerun_log.project(np.array([[0.0, 0.0, -0.1]]), K)[1][0]


def test_contact_pairs_against_brute_force():
    rng = np.random.default_rng(3)
    tips = np.zeros((3, 7))
    tips[:, :3] = rng.uniform(-0.03, 0.03, (3, 3))
    nodes = rng.uniform(-0.05, 0.05, (40, 3))
    mask = rng.random(40) < 0.8
    valid = np.array([True, False, True])
    got = {tuple(p) for p in rerun_log.contact_pairs(tips, valid, nodes, mask, 0.023)}
    want = {
        (k, i)
        for k in range(3)
        for i in range(40)
        if valid[k] and mask[i] and np.sqrt(((tips[k, :3] - nodes[i]) ** 2).sum()) < 0.023
    }
    assert got == want and want  # the draw has contacts to check


def test_draw_overlay_colours_nodes_by_slot():
    img = np.zeros((H, W, 3), np.uint8)
    pos = np.array([[10.0, 10.0], [40.0, 30.0], [50.0, 10.0]])
    out = video.draw_overlay(img, pos, np.array([True, True, False]), None)
    colors = palette.slot_colors(3)
    np.testing.assert_array_equal(out[10, 10], colors[0])
    np.testing.assert_array_equal(out[30, 40], colors[1])
    np.testing.assert_array_equal(out[10, 50], 0)  # the empty slot is not drawn
    assert img.max() == 0  # the input is never drawn on


def _fake_run(root, tracks):
    """The stage layout of a `reproduce` run: one observation and one BC-GNG track unit."""
    obs = root / "stages/observe/small_sponge/000/k1"
    trk = root / "stages/track/small_sponge/000/bcgng-qe0.005/k2"
    for d in (obs, trk):
        d.mkdir(parents=True)
        (d / "manifest.json").write_text(json.dumps({"key": d.name}))
    rng = np.random.default_rng(4)
    np.savez(
        obs / "observation.npz",
        points=(0.01 * rng.standard_normal((T, N, 3)) + [0, 0, 0.5]).astype(np.float32),
        points_mask=np.ones((T, N), bool),
        particles=np.zeros((T, P, 3), np.float32),
        fingertips=tracks.fingertips,
        fingertips_gt=tracks.fingertips,
        fingertip_valid=np.ones((T, 3), bool),
        contact=np.zeros((T, 3), bool),
        dt=np.float64(1 / 30),
        iou=np.ones(T, np.float32),
        intrinsics=K,
        depth_scale=np.float64(0.001),
    )
    save_tracks(trk / "tracks.npz", tracks)


def test_run_folder(files, tmp_path):
    pytest.importorskip("rerun")
    _fake_run(tmp_path / "run", files[3])
    s = scene.load_scene(tmp_path / "run")
    assert s.name.endswith("small_sponge/000") and list(s.tracks) == ["bcgng-qe0.005"]
    out = tmp_path / "run.rrd"
    assert _run_view(tmp_path / "run", "--out", out, "--video", tmp_path / "run.mp4") == 0
    assert {"/world/cloud", "/world/graph/bcgng-qe0.005/nodes"} <= _entities(out)
    cap = cv2.VideoCapture(str(tmp_path / "run.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == T
    assert (
        _run_view(
            tmp_path / "run", "--trajectory", "ball/001", "--no-rrd", "--video", tmp_path / "x.mp4"
        )
        == 1
    )


def test_run_folder_reads_its_dataset_once(files, tmp_path, monkeypatch):
    """The test split decides the default trajectory and its rollout errors: one dataset read."""
    from types import SimpleNamespace

    from deformjax.dynamics import data

    _fake_run(tmp_path / "run", files[3])
    unit = tmp_path / "run/stages/dataset/small_sponge/k3"
    unit.mkdir(parents=True)
    (unit / "manifest.json").write_text(json.dumps({"key": unit.name}))
    (unit / "dataset.npz").write_bytes(b"")
    reads = []
    source = "run/stages/track/small_sponge/000/bcgng-qe0.005/k2/tracks.npz"

    def load_dataset(path):
        reads.append(path)
        return SimpleNamespace(split={"test": [0]}, sources=[source])

    monkeypatch.setattr(data, "load_dataset", load_dataset)
    s = scene.load_scene(tmp_path / "run")
    assert s.name.endswith("small_sponge/000") and reads == [unit / "dataset.npz"]


@pytest.mark.parametrize(
    "unit_dir", ["dataset/small_sponge/k3", "dataset/small_sponge/bcgng_flow/k3"]
)
def test_run_folder_finds_the_test_split_in_any_dataset(files, tmp_path, monkeypatch, unit_dir):
    """A run whose models all learn from another method's tracks has its dataset under
    ``dataset/OBJECT/METHOD``: the default trajectory is still the first test trajectory."""
    from types import SimpleNamespace

    from deformjax.dynamics import data

    _fake_run(tmp_path / "run", files[3])
    # a second observed trajectory, the test one, so the default differs from the first observed
    first = tmp_path / "run/stages/observe/small_sponge/000"
    second = first.parent / "001"
    shutil.copytree(first, second)
    unit = tmp_path / "run/stages" / unit_dir
    unit.mkdir(parents=True)
    (unit / "manifest.json").write_text(json.dumps({"key": unit.name}))
    (unit / "dataset.npz").write_bytes(b"")
    source = "run/stages/track/small_sponge/001/bcgng-qe0.005/k2/tracks.npz"
    monkeypatch.setattr(
        data, "load_dataset", lambda path: SimpleNamespace(split={"test": [0]}, sources=[source])
    )
    assert scene.load_scene(tmp_path / "run").name.endswith("small_sponge/001")


def test_real_folder_with_2d_track(tmp_path):
    """A side-view folder (video + finger track) with a 2-D track: nodes drawn over the image
    in pixels, the finger's ball marked; the video has the recording's frame rate."""
    pytest.importorskip("rerun")
    folder = tmp_path / "press"
    folder.mkdir()
    writer = cv2.VideoWriter(
        str(folder / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 40.0, (W, H)
    )
    for t in range(T):
        writer.write(np.full((H, W, 3), 40 * t, np.uint8))
    writer.release()
    np.savetxt(folder / "finger_position.txt", np.tile([[32, 5]], (T, 1)), fmt="%d")
    save_tracks(tmp_path / "t.npz", _track_arrays(np.random.default_rng(5), D=2))
    inside = folder / "overlay.mp4"  # a folder reader would take it for input next time
    assert _run_view(folder, "--track", tmp_path / "t.npz", "--no-rrd", "--video", inside) == 2
    assert not inside.exists()
    out = tmp_path / "press.rrd"
    vid = tmp_path / "press.mp4"
    assert _run_view(folder, "--track", tmp_path / "t.npz", "--out", out, "--video", vid) == 0
    ents = _entities(out)
    assert {
        "/world/camera/image",
        "/world/camera/image/graph/bcgng/nodes",
        "/world/camera/image/finger",
    } <= ents
    assert "/world/graph/bcgng/nodes" not in ents  # a 2-D track has no 3-D graph
    cap = cv2.VideoCapture(str(vid))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == T and cap.get(cv2.CAP_PROP_FPS) == 40.0


def test_2d_rollout_is_drawn_in_the_image_with_its_error_in_pixels(tmp_path):
    """A 2-D track's rollout (a real recording's prediction) is drawn over the image, in the
    image's pixels, and its RMSE curve is in pixels, not scaled as metres to millimetres."""
    pytest.importorskip("rerun")
    tracks = dataclasses.replace(_track_arrays(np.random.default_rng(6), D=2), units="px")
    s = scene.Scene(name="press", num_frames=T, dt=1 / 30, image_size=(W, H))
    s.add_tracks(tracks, "bcgng")
    rmse = np.linspace(0.0, 3.0, T)
    s.rollouts.append(scene.Rollout("rel", 5, rmse, tracks.positions + 1.0, "bcgng"))
    out = tmp_path / "r.rrd"
    rerun_log.log_scene(s, out, progress=False)
    ents = _entities(out)
    assert {
        "/world/camera/image/rollout/rel/T5/nodes",
        "/world/camera/image/rollout/rel/T5/edges",
    } <= ents
    assert not any(e.startswith("/world/rollout") for e in ents)  # no 3-D entity for 2-D
    assert "/metrics/rollout_rmse_px/rel/T5" in ents
    assert "/metrics/rollout_rmse_mm/rel/T5" not in ents


def test_rollout_video_has_one_panel_per_period(tmp_path):
    rng = np.random.default_rng(6)
    obs = 0.02 * rng.standard_normal((T, M, 3)) + [0, 0, 0.5]
    pred = {"in T=1": obs + 0.001, "in T=6": obs + 0.004}
    path = video.write_rollout_video(tmp_path / "r.mp4", obs, pred, 1 / 30, progress=False)
    cap = cv2.VideoCapture(str(path))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == T
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (960, 480)


def test_run_videos_show_the_first_seconds(files, tmp_path):
    _fake_run(tmp_path / "run", files[3])
    paths = video.write_run_videos(tmp_path / "run", tmp_path / "v", seconds=0.1, progress=False)
    assert [p.name for p in paths] == ["sequences.mp4"]  # no trained model: no rollout video
    cap = cv2.VideoCapture(str(paths[0]))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 3  # 0.1 s at 30 Hz
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (W, H)


@pytest.mark.slow  # tracks (compiles BC-GNG): ~25 s on 2 cores
def test_track_video_writes_the_overlay(tmp_path):
    """`track-video --video`: a green square on grey, tracked in 2-D; the overlay has every
    frame at the video's rate and the frame size."""
    from deformjax.io import write_video

    frames = np.full((T, 96, 128, 3), 90, np.uint8)
    for t in range(T):
        frames[t, 30:70, 40 + t : 80 + t] = (40, 200, 40)
    write_video(tmp_path / "in.avi", frames, fps=20.0)
    code = cli.main(
        [
            "track-video",
            str(tmp_path / "in.avi"),
            "--roi",
            "50,40,20,20",
            "--capacity",
            "16",
            "--max-points",
            "256",
            "--out",
            str(tmp_path / "t.npz"),
            "--video",
            str(tmp_path / "o.mp4"),
            "--no-progress",
        ]
    )
    assert code == 0
    cap = cv2.VideoCapture(str(tmp_path / "o.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == T and cap.get(cv2.CAP_PROP_FPS) == 20.0
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (128, 96)


def test_trajectory_scene_matches_the_store_reader(files):
    """The lazily read frames, masks and small arrays equal what `load_trajectory` reads whole
    (same bytes, same decoding): exact equality."""
    from deformjax.sim.store import load_trajectory

    _, traj_path, _, _ = files
    ref = load_trajectory(traj_path)
    s = scene.from_trajectory(traj_path)
    got = list(s.frames())
    assert [t for t, _, _ in got] == list(range(T))
    for t, rgb, depth in got:
        np.testing.assert_array_equal(rgb, ref.rgb[t])
        np.testing.assert_array_equal(depth, ref.depth[t])
        np.testing.assert_array_equal(s.object_mask(t), ref.object_mask[t])
    np.testing.assert_array_equal(s.cloud, ref.cloud)
    np.testing.assert_array_equal(s.particles, ref.particles)
    assert s.image_size == (W, H) and s.dt == ref.dt


def test_rgbd_folder_with_3d_track(files, tmp_path):
    """An RGB-D folder (streamed by its reader) with a 3-D track: colour and depth frames under
    the pinhole model, the graph in 3-D and projected into the image, one row per frame."""
    pytest.importorskip("rerun")
    from deformjax.io import write_rgbd_folder

    d, _, track_path, tracks = files
    rng = np.random.default_rng(7)
    rgb = rng.integers(0, 255, (T, H, W, 3), dtype=np.uint8)
    write_rgbd_folder(tmp_path / "rec", rgb, np.full((T, H, W), 500, np.uint16), K, 0.001)
    out = tmp_path / "rec.rrd"
    assert _run_view(tmp_path / "rec", "--track", track_path, "--out", out) == 0
    assert {
        "/world/camera",
        "/world/camera/image",
        "/world/depth_camera/depth",
        "/world/graph/bcgng/nodes",
        "/world/camera/image/graph/bcgng/nodes",
    } <= _entities(out)
    assert _frames_of(out, "/world/depth_camera/depth") == list(range(T))


FLOW = "bcgng_flow-qe0.005"  # the relational model's tracks in the thesis preset


def _fake_two_track_run(root, tracks, monkeypatch) -> dict[str, np.ndarray]:
    """A thesis-preset run folder: IN learns from the BC-GNG tracks (dataset ``dataset/OBJ``),
    the relational model from the flow-guided ones (``dataset/OBJ/bcgng_flow``); each has its
    train unit (``model/config.json`` naming its sources) and its rollout unit (its manifest
    naming the dataset it read). Returns ``variant -> the track's frame-0 nodes``."""
    from types import SimpleNamespace

    from deformjax.dynamics import data

    _fake_run(root, tracks)
    flow = dataclasses.replace(tracks, positions=tracks.positions + np.float32(0.01))
    flow_unit = root / f"stages/track/small_sponge/000/{FLOW}/k4"
    flow_unit.mkdir(parents=True)
    (flow_unit / "manifest.json").write_text(json.dumps({"key": flow_unit.name}))
    save_tracks(flow_unit / "tracks.npz", flow)
    datasets = {
        "in": ("dataset/small_sponge", "k3"),
        "relational": ("dataset/small_sponge/bcgng_flow", "k6"),
    }
    variants = {"in": "bcgng-qe0.005", "relational": FLOW}
    loaded = {}
    for i, (model, (name, key)) in enumerate(datasets.items()):
        source = str(root / f"stages/track/small_sponge/000/{variants[model]}/k/tracks.npz")
        units = {
            "dataset": root / "stages" / name / key,
            "train": root / f"stages/train/small_sponge/{model}/t{i}",
            "rollout": root / f"stages/rollout/small_sponge/{model}/r{i}",
        }
        for stage, unit in units.items():
            (unit / "model" if stage == "train" else unit).mkdir(parents=True)
            inputs = [{"name": name, "key": key}] if stage != "dataset" else []
            (unit / "manifest.json").write_text(json.dumps({"key": unit.name, "inputs": inputs}))
        (units["dataset"] / "dataset.npz").write_bytes(b"")
        loaded[units["dataset"] / "dataset.npz"] = SimpleNamespace(
            split={"test": [0]}, sources=[source]
        )
        (units["train"] / "model/config.json").write_text(json.dumps({"sources": [source]}))
        np.savez(
            units["rollout"] / "rmse.npz",
            rmse_m=np.full((1, 1, T), 1e-3 * (i + 1)),
            periods=np.array([T]),
        )
    monkeypatch.setattr(data, "load_dataset", lambda path: loaded[Path(path)])
    return {"bcgng-qe0.005": tracks.positions[0], FLOW: flow.positions[0]}


@pytest.fixture
def cheating_rollout(monkeypatch):
    """``deformjax.dynamics``' model loader and rollout replaced by a model that returns the
    observation it is rolled out on; returns ``model name (of its train unit) -> the frame-0
    nodes of the track it was rolled out on``."""
    from types import SimpleNamespace

    import deformjax.dynamics as dyn

    seen = {}

    def rollout(model_cfg, params, normalisation, tracks, T, graph_cfg):
        seen[model_cfg] = np.asarray(tracks.positions[0])
        return SimpleNamespace(rmse_m=np.zeros(tracks.num_frames), positions=tracks.positions)

    monkeypatch.setattr(
        dyn,
        "load_model",
        lambda folder: SimpleNamespace(
            model_cfg=Path(folder).parent.parent.name,
            params=None,
            normalisation=None,
            graph_cfg=None,
        ),
    )
    monkeypatch.setattr(dyn, "rollout", rollout)
    return seen


def test_run_folder_rollouts_use_each_models_own_tracks(files, tmp_path, monkeypatch):
    """The stored rollout errors of each model are tagged with the tracks of the dataset its
    rollout unit read: the relational model's with the flow-guided tracks, IN's with BC-GNG's."""
    _fake_two_track_run(tmp_path / "run", files[3], monkeypatch)
    s = scene.load_scene(tmp_path / "run")
    assert set(s.tracks) == {"bcgng-qe0.005", FLOW}
    got = {(r.model, r.source, float(r.rmse_m[0])) for r in s.rollouts}
    assert got == {("in", "bcgng-qe0.005", 1e-3), ("relational", FLOW, 2e-3)}


def test_view_rolls_each_run_model_out_on_its_own_tracks(
    files, tmp_path, monkeypatch, cheating_rollout
):
    """``view RUN -T ...`` re-runs each trained model on the tracks it learned from (its
    ``config.json`` sources), not on the first BC-GNG track of the folder."""
    pytest.importorskip("rerun")
    first = _fake_two_track_run(tmp_path / "run", files[3], monkeypatch)
    assert _run_view(tmp_path / "run", "-T", "2", "--out", tmp_path / "r.rrd") == 0
    assert set(cheating_rollout) == {"in", "relational"}
    np.testing.assert_array_equal(cheating_rollout["in"], first["bcgng-qe0.005"])
    np.testing.assert_array_equal(cheating_rollout["relational"], first[FLOW])


def test_run_videos_roll_each_model_out_on_its_own_tracks(
    files, tmp_path, monkeypatch, cheating_rollout
):
    """The rollout video of a run folder rolls each model out on its own tracks."""
    first = _fake_two_track_run(tmp_path / "run", files[3], monkeypatch)
    paths = video.write_run_videos(tmp_path / "run", tmp_path / "v", seconds=0.1, progress=False)
    assert [p.name for p in paths] == ["sequences.mp4", "rollout.mp4"]
    np.testing.assert_array_equal(cheating_rollout["in"], first["bcgng-qe0.005"])
    np.testing.assert_array_equal(cheating_rollout["relational"], first[FLOW])


def test_view_refuses_a_model_whose_tracks_the_run_folder_lacks(
    files, tmp_path, monkeypatch, cheating_rollout, capsys
):
    """A model that learned from tracks the run folder does not hold for the trajectory is
    refused by name, never rolled out on another method's tracks."""
    _fake_two_track_run(tmp_path / "run", files[3], monkeypatch)
    shutil.rmtree(tmp_path / f"run/stages/track/small_sponge/000/{FLOW}")
    video_out = tmp_path / "x.mp4"
    assert _run_view(tmp_path / "run", "-T", "2", "--no-rrd", "--video", video_out) == 1
    err = capsys.readouterr().err
    assert "relational" in err and FLOW in err and "Traceback" not in err
    assert "relational" not in cheating_rollout and not video_out.exists()

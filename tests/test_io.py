"""Readers: RGB-D folders, image folders (natural sort), video, dispatch, bad input."""

import json

import cv2
import numpy as np
import pytest

from deformjax import io

K = np.array([[600.0, 0, 320], [0, 601, 240], [0, 0, 1]])


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (4, 48, 64, 3), dtype=np.uint8)
    depth = rng.integers(0, 65535, (4, 48, 64), dtype=np.uint16)
    return rgb, depth


def test_rgbd_folder_round_trip(tmp_path, frames):
    rgb, depth = frames
    io.write_rgbd_folder(
        tmp_path / "rec", rgb, depth, K, 0.00025, fps=15, meta={"roi": [1, 2, 3, 4]}
    )
    rec = io.open_recording(tmp_path / "rec")
    assert rec.num_frames == 4 and rec.depth_scale == 0.00025 and rec.dt == pytest.approx(1 / 15)
    np.testing.assert_array_equal(rec.intrinsics, K)
    assert rec.meta["roi"] == [1, 2, 3, 4]
    r, d = rec.load()
    np.testing.assert_array_equal(r, rgb)
    np.testing.assert_array_equal(d, depth)


def test_rgbd_folder_bad_input(tmp_path, frames):
    rgb, depth = frames
    io.write_rgbd_folder(tmp_path / "rec", rgb, depth, K, 0.001)
    # Depth of another size than color: named as such when the frame is read.
    cv2.imwrite(str(tmp_path / "rec" / "depth" / "000002.png"), depth[2, :24, :32])
    with pytest.raises(ValueError, match="frame 2 has color 64x48 but depth 32x24"):
        io.open_recording(tmp_path / "rec").load()
    # An unreadable file is named.
    (tmp_path / "rec" / "color" / "000001.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="000001.png"):
        io.open_recording(tmp_path / "rec").load()
    # An 8-bit depth image is refused with what to do.
    cv2.imwrite(str(tmp_path / "rec" / "depth" / "000000.png"), rgb[0])
    with pytest.raises(ValueError, match="16-bit"):
        next(io.read_rgbd_folder(tmp_path / "rec").frames())
    (tmp_path / "rec" / "intrinsics.json").write_text(json.dumps({"fx": 1}))
    with pytest.raises(ValueError, match="depth_scale"):
        io.read_rgbd_folder(tmp_path / "rec")


def test_image_folder_natural_sort(tmp_path, frames):
    rgb, _ = frames
    names = ["frame10.png", "frame2.png", "frame1.png", "frame9.png"]
    order = [3, 1, 0, 2]  # frame1 holds rgb[0], frame2 rgb[1], frame9 rgb[2], frame10 rgb[3]
    for name, k in zip(names, order):
        cv2.imwrite(str(tmp_path / name), cv2.cvtColor(rgb[k], cv2.COLOR_RGB2BGR))
    assert io.natural_sort(names) == ["frame1.png", "frame2.png", "frame9.png", "frame10.png"]
    rec = io.open_recording(tmp_path)
    assert not rec.has_depth
    r, d = rec.load()
    assert d is None
    np.testing.assert_array_equal(r, rgb[[0, 1, 2, 3]])


def test_video_reads_back_frame_for_frame(tmp_path, frames):
    rgb, _ = frames
    path = tmp_path / "clip.avi"
    io.write_video(path, rgb, fps=25)
    rec = io.open_recording(path)
    assert rec.num_frames == 4 and rec.dt == pytest.approx(1 / 25)
    r, _ = rec.load()
    np.testing.assert_array_equal(r, rgb)


def test_unreadable_files_are_named(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(ValueError, match="broken.mp4"):
        io.read_video(bad)
    with pytest.raises(FileNotFoundError, match="nothing.bag"):
        io.open_recording(tmp_path / "nothing.bag")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="junk.bag"):
        io.open_recording(junk)


def test_realsense_without_pyrealsense2_says_what_to_install(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_rs(name, *a, **k):
        if name == "pyrealsense2":
            raise ImportError("No module named 'pyrealsense2'")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_rs)
    path = tmp_path / "rec.bag"
    path.write_bytes(b"x")
    with pytest.raises(ImportError, match=r"deformjax\[realsense\]"):
        io.read_realsense(path)


def test_color_only_recording_refuses_3d():
    rec = io.from_arrays(np.zeros((2, 8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="track-video"):
        rec.require_depth("tracking in 3-D")


def test_open_recording_folder_of_trajectories_asks_for_one(tmp_path):
    for name in ("traj_000.npz", "traj_001.npz"):
        np.savez(tmp_path / name, x=np.zeros(1))
    with pytest.raises(ValueError, match="2 trajectory files, give one of them"):
        io.open_recording(tmp_path)
    with pytest.raises(ValueError, match="not a deformjax trajectory file"):
        io.open_recording(tmp_path / "traj_000.npz")

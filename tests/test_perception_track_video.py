"""``deformjax track-video``: the 2-D path on a side-view video with a finger of another color."""

import cv2
import numpy as np
import pytest

from deformjax import io, perception
from deformjax.cli import main as cli
from deformjax.tracks import load_tracks

T, H, W = 5, 240, 320
FINGER_RGB = (40, 60, 200)
OBJECT_RGB = (220, 40, 30)


def side_view_video(seed=0):
    """A red ellipse squeezed from above by a blue finger, seen from the side, on a textured
    wall."""
    rng = np.random.default_rng(seed)
    frames, truths, fingers = [], [], []
    for t in range(T):
        img = np.clip(rng.normal(110, 8, (H, W, 3)), 0, 255).astype(np.uint8)
        cv2.rectangle(img, (0, 200), (W, H), (90, 80, 70), -1)  # the table's edge
        squeeze = 1.0 - 0.3 * t / (T - 1)
        obj = np.zeros((H, W), np.uint8)
        cv2.ellipse(obj, (160, 160), (int(70 / squeeze**0.5), int(40 * squeeze)), 0, 0, 360, 1, -1)
        shade = rng.normal(1.0, 0.04, (H, W, 1))
        img = np.where(
            obj[..., None] > 0, np.clip(np.asarray(OBJECT_RGB) * shade, 0, 255), img
        ).astype(np.uint8)
        finger = np.zeros((H, W), np.uint8)
        cv2.rectangle(
            finger, (140, int(160 - 40 * squeeze) - 60), (180, int(160 - 40 * squeeze) + 5), 1, -1
        )
        img[finger > 0] = FINGER_RGB
        frames.append(img)
        truths.append((obj > 0) & (finger == 0))
        fingers.append(finger > 0)
    return np.stack(frames), np.stack(truths), np.stack(fingers)


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    root = tmp_path_factory.mktemp("video")
    rgb, truth, finger = side_view_video()
    io.write_video(root / "side.avi", rgb, fps=30)
    out = root / "out.npz"
    rc = cli(
        [
            "track-video",
            str(root / "side.avi"),
            "--roi",
            "150,165,20,15",
            "--qe-max",
            "3",
            "--out",
            str(out),
            "--max-points",
            "1024",
            "--capacity",
            "64",
            "--no-progress",
        ]
    )
    return rc, out, rgb, truth, finger


def test_track_video_outputs(tracked):
    rc, out, rgb, truth, finger = tracked
    assert rc == 0
    tr = load_tracks(out)
    assert (
        tr.positions.shape == (T, 64, 2)
        and tr.node_mask.shape == (T, 64)
        and tr.adjacency.shape == (T, 64, 64)
    )
    assert tr.qe.shape == (T,) and np.isfinite(tr.qe).all()
    assert out.with_suffix(".png").exists()
    # The tracked frames' size, which build_dataset compares across pixel track files.
    assert (int(tr.extra["image_width_px"]), int(tr.extra["image_height_px"])) == (
        rgb.shape[2],
        rgb.shape[1],
    )
    # The masks' pixel counts match the drawn silhouettes (finger excluded).
    np.testing.assert_allclose(tr.extra["mask_pixels"], truth.sum((1, 2)), rtol=0.05)
    # Every node lies on the object (within 3 px of its silhouette), none on the finger.
    for t in range(T):
        near = cv2.dilate(truth[t].astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        uv = np.round(tr.positions[t][tr.node_mask[t]]).astype(int)
        assert near[uv[:, 1], uv[:, 0]].all()
        assert not (finger[t] & ~near)[uv[:, 1], uv[:, 0]].any()
    # The squeeze shows: the graph gets flatter (height of the nodes' extent shrinks).
    height = [np.ptp(tr.positions[t][tr.node_mask[t], 1]) for t in (0, T - 1)]
    assert height[1] < 0.85 * height[0]


def test_color_segmentation_of_the_video(tracked):
    _, out, rgb, truth, _ = tracked
    rec = io.read_video(out.parent / "side.avi")
    seg = perception.Segmenter.from_roi(next(rec.frames()).rgb, roi=(150, 165, 20, 15))
    for t, frame in enumerate(rec.frames()):
        assert perception.iou(seg(frame.rgb), truth[t]) >= 0.95


def test_image_folder_gives_the_same_tracks(tracked, tmp_path):
    """The same frames as a folder of PNGs (natural sort: frame2 before frame10) track
    identically."""
    _, out, rgb, _, _ = tracked
    (tmp_path / "frames").mkdir()
    for t in range(T):
        cv2.imwrite(
            str(tmp_path / "frames" / f"frame{2 * t + 2}.png"),
            cv2.cvtColor(rgb[t], cv2.COLOR_RGB2BGR),
        )
    rc = cli(
        [
            "track-video",
            str(tmp_path / "frames"),
            "--roi",
            "150,165,20,15",
            "--qe-max",
            "3",
            "--out",
            str(tmp_path / "folder.npz"),
            "--max-points",
            "1024",
            "--capacity",
            "64",
            "--no-progress",
        ]
    )
    assert rc == 0
    a, b = load_tracks(out), load_tracks(tmp_path / "folder.npz")
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.extra["mask_pixels"], b.extra["mask_pixels"])


def test_track_video_bad_roi(tracked, capsys):
    _, out, *_ = tracked
    rc = cli(
        [
            "track-video",
            str(out.parent / "side.avi"),
            "--roi",
            "300,200,100,100",
            "--out",
            str(out.parent / "bad.npz"),
            "--no-progress",
        ]
    )
    assert rc == 1
    assert "roi" in capsys.readouterr().err


def _recording_folder(folder, rgb):
    """``folder`` laid out like ``shared/real/<name>/``: ``images/frameN.png`` and a
    ``roi.txt`` inside the fixture's object."""
    (folder / "images").mkdir(parents=True)
    for t in range(len(rgb)):
        bgr = cv2.cvtColor(rgb[t], cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(folder / "images" / f"frame{t}.png"), bgr)
    (folder / "roi.txt").write_text("150 165 20 15\n")
    return folder


def test_a_recording_folder_gives_its_pusher_track_unless_a_pusher_option_is_given(
    tracked, tmp_path, capsys
):
    """A recording folder's finger_position.txt is the pusher's track when neither --pusher-file
    nor --pusher-color is given (said on stdout, as the ROI is); a --pusher-color given (here
    ``none``) is not replaced by the file, and a plain folder of images gives no file of its
    own."""
    _, _, rgb, _, _ = tracked
    rec = _recording_folder(tmp_path / "press", rgb)
    xy = np.stack([np.full(T, 160.0), 100.0 + 5.0 * np.arange(T)], axis=1)
    np.savetxt(rec / "finger_position.txt", xy, fmt="%.1f")
    (rec / "finger_radius_px.txt").write_text("6\n")
    argv = ["--qe-max", "3", "--max-points", "1024", "--capacity", "64", "--no-progress"]
    capsys.readouterr()
    assert cli(["track-video", str(rec), *argv, "--out", str(tmp_path / "file.npz")]) == 0
    said = capsys.readouterr().out
    assert f"--pusher-file {rec / 'finger_position.txt'}, the folder's pusher track" in said
    tracks = load_tracks(tmp_path / "file.npz")
    # the file's one-decimal pixel rows, stored as float32
    np.testing.assert_allclose(tracks.fingertips[:, 0], xy, atol=1e-4)
    assert float(tracks.extra["pusher_radius_px"]) == 6.0
    out = str(tmp_path / "colour.npz")
    assert cli(["track-video", str(rec), *argv, "--pusher-color", "none", "--out", out]) == 0
    assert "--pusher-file" not in capsys.readouterr().out
    assert load_tracks(out).fingertips.shape[1] == 0  # no pusher: none was asked for
    plain = str(rec / "images")
    np.savetxt(rec / "images" / "finger_position.txt", xy, fmt="%.1f")
    out = str(tmp_path / "plain.npz")
    assert cli(["track-video", plain, *argv, "--roi", "150,165,20,15", "--out", out]) == 0
    assert "--pusher-file" not in capsys.readouterr().out


def test_a_skipped_frame_leaves_its_pusher_file_row_out(tracked, tmp_path, capsys):
    """With ``--on-bad-frame skip`` the pusher file's rows stay with their frames: frame 2 of
    the folder is damaged and skipped, so the track's pusher rows are the file's rows 0, 1, 3, 4
    (a row per frame of the recording), not its first four."""
    _, _, rgb, _, _ = tracked
    rec = _recording_folder(tmp_path / "press", rgb)
    (rec / "images" / "frame2.png").write_bytes(b"not a png")
    xy = np.stack([np.full(T, 160.0), 100.0 + 5.0 * np.arange(T)], axis=1)
    np.savetxt(rec / "finger_position.txt", xy, fmt="%.1f")
    (rec / "finger_radius_px.txt").write_text("6\n")
    out = tmp_path / "skip.npz"
    argv = ["--qe-max", "3", "--max-points", "1024", "--capacity", "64", "--no-progress"]
    rc = cli(["track-video", str(rec), *argv, "--on-bad-frame", "skip", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    tracks = load_tracks(out)
    assert tracks.fingertips.shape[0] == T - 1
    np.testing.assert_allclose(tracks.fingertips[:, 0], xy[[0, 1, 3, 4]], atol=1e-4)


def test_track_requires_recording_or_demo(capsys):
    with pytest.raises(SystemExit):
        cli(["track"])  # --out is required
    assert cli(["track", "--out", "x.npz"]) == 2


def test_a_recording_folder_gives_its_roi_and_ball_radius(tracked, tmp_path, capsys):
    """A recording folder (``images/`` inside, ``roi.txt`` beside it) needs no --roi: the same
    tracks as with --roi given; without a roi.txt --roi is a usage error; its
    finger_radius_px.txt sets --pusher-radius where it is left out."""
    import argparse

    from deformjax.commands._safety import UsageError
    from deformjax.commands.track_video import recording_defaults

    _, out, rgb, _, _ = tracked
    rec = tmp_path / "press"
    (rec / "images").mkdir(parents=True)
    for t in range(T):
        cv2.imwrite(str(rec / "images" / f"frame{t}.png"), cv2.cvtColor(rgb[t], cv2.COLOR_RGB2BGR))
    argv = ["track-video", str(rec), "--qe-max", "3", "--max-points", "1024", "--capacity", "64"]
    argv += ["--no-progress", "--out"]
    assert cli([*argv, str(tmp_path / "none.npz")]) == 2
    assert "--roi X,Y,W,H is needed" in capsys.readouterr().err
    (rec / "roi.txt").write_text("150 165 20 15\n")
    assert cli([*argv, str(tmp_path / "roi.npz")]) == 0
    assert "--roi 150,165,20,15 from" in capsys.readouterr().out
    a, b = load_tracks(out), load_tracks(tmp_path / "roi.npz")
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.extra["mask_pixels"], b.extra["mask_pixels"])
    (rec / "finger_radius_px.txt").write_text("12.5\n")
    no_pusher = {"pusher_file": None, "pusher_color_given": True}  # finger_position.txt not taken
    args = argparse.Namespace(path=str(rec), roi=(1, 2, 3, 4), pusher_radius=None, **no_pusher)
    assert len(recording_defaults(args)) == 1 and args.pusher_radius == 12.5
    assert args.roi == (1, 2, 3, 4)  # what is given stays
    (rec / "finger_radius_px.txt").write_text("a lot\n")
    with pytest.raises(UsageError, match="one positive number"):
        recording_defaults(
            argparse.Namespace(path=str(rec), roi=(1, 2, 3, 4), pusher_radius=None, **no_pusher)
        )
    # each file is read only for the option it gives: a bad radius file does not block the ROI
    (rec / "finger_position.txt").write_text("oops\n")
    given = argparse.Namespace(path=str(rec), roi=None, pusher_radius=7.0, **no_pusher)
    assert len(recording_defaults(given)) == 1 and given.roi == (150, 165, 20, 15)
    (rec / "roi.txt").write_text("150 165 twenty 15\n")
    with pytest.raises(UsageError, match="four integers"):
        recording_defaults(
            argparse.Namespace(path=str(rec), roi=None, pusher_radius=7.0, **no_pusher)
        )

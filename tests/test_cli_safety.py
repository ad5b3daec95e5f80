"""Bad input never loses data and never ends in a traceback: each command probed with a user's
mistakes (an output over an input or over an existing file, outputs among the inputs, damaged or
odd-sized frames, a missed QE target, the same trajectory twice, empty splits, bad numbers).

A user's mistake in the arguments exits with code 2 and one message on stderr; data that cannot be
processed exits with 1. Fixtures are tiny (6 frames of 320x240, trajectories of 24 frames); one
run tracks frames, none trains (the resume probes are in test_cli.py, beside its training run).
"""

import warnings
import zipfile
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from synthetic_files import cloud_only_trajectory
from test_perception_track_video import OBJECT_RGB, side_view_video

from deformjax import io
from deformjax.cli import main as cli
from deformjax.commands._safety import gng_warnings
from deformjax.dynamics import data as D
from deformjax.tracks import load_tracks, save_tracks

VIDEO_ARGS = [
    "--roi",
    "150,165,20,15",
    "--qe-max",
    "3",
    "--max-points",
    "1024",
    "--capacity",
    "64",
    "--segmentation",
    "hsv",
    "--motion",
    "none",
    "--no-progress",
]  # the thesis' segmentation and tracking, at the shapes of test_perception_track_video's run


def _err(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def _synthetic_file(path: Path, T: int = 3, N: int = 64) -> Path:
    """A synthetic trajectory saved without images (only its stored surface cloud)."""
    return cloud_only_trajectory(path, "small_sponge", T, N)


def _write_frames(folder: Path, ext: str = ".jpg") -> np.ndarray:
    """The side-view video's 5 frames and its last again as 6 images; frame 2 shows no object (a
    bare wall)."""
    rgb, _, _ = side_view_video()
    rgb = np.concatenate([rgb, rgb[-1:]])
    rgb[2] = 110
    folder.mkdir(parents=True, exist_ok=True)
    for t, img in enumerate(rgb):
        cv2.imwrite(str(folder / f"frame{t}{ext}"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return rgb


def _truncate(path: Path, keep: float = 0.6) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.fixture(scope="module")
def track_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("tracks")
    paths = []
    for s in range(3):
        p = root / f"t{s}.npz"
        save_tracks(p, D.demo_tracks(seed=s, frames=24, num_nodes=6, capacity=8))
        paths.append(p)
    return paths


# --- outputs never replace inputs or existing files -------------------------------------------


def test_track_refuses_to_write_over_its_recording(tmp_path, capsys):
    rec = _synthetic_file(tmp_path / "X.npz")
    before = rec.read_bytes()
    assert cli(["track", str(rec), "--out", str(rec), "--no-progress"]) == 2
    assert "is an input" in _err(capsys)
    assert rec.read_bytes() == before
    # also through another spelling of the same path, and with --force
    other = tmp_path / "sub" / ".." / "X.npz"
    assert cli(["track", str(rec), "--out", str(other), "--force", "--no-progress"]) == 2
    assert rec.read_bytes() == before


def test_build_dataset_refuses_to_write_over_an_input(track_files, capsys):
    a = track_files[0]
    before = a.read_bytes()
    args = ["build-dataset", *map(str, track_files), "-o", str(a)]
    assert cli(args) == 2
    assert "is an input" in _err(capsys)
    assert cli([*args, "--force"]) == 2
    assert a.read_bytes() == before
    # a dataset inside a folder of track files would be read as one by the next run
    folder = a.parent
    assert cli(["build-dataset", str(folder), "-o", str(folder / "ds.npz")]) == 2
    assert "inside the input folder" in _err(capsys)
    assert not (folder / "ds.npz").exists()


@pytest.mark.parametrize("existing", ["X.npz", "X.png"])
def test_an_existing_output_or_the_png_beside_it_needs_force(tmp_path, capsys, existing):
    import argparse

    from deformjax.commands import track

    (tmp_path / existing).write_bytes(b"the user's own file")
    out = str(tmp_path / "X.npz")
    assert cli(["track", "--demo", "--out", out, "--no-progress"]) == 2
    err = _err(capsys)
    assert existing in err and "--force" in err
    assert (tmp_path / existing).read_bytes() == b"the user's own file"
    forced = argparse.Namespace(out=out, force=True)  # --force passes the check
    assert track.prepare_outputs(forced, []) == (tmp_path / "X.npz", tmp_path / "X.png")


def test_build_dataset_replaces_its_own_output_with_force(tmp_path, track_files, capsys):
    out = tmp_path / "d.npz"
    args = ["build-dataset", *map(str, track_files), "-o", str(out)]
    assert cli(args) == 0
    out.write_bytes(b"marked")
    assert cli(args) == 2
    assert "already exists" in _err(capsys) and out.read_bytes() == b"marked"
    assert cli([*args, "--force"]) == 0
    assert D.load_dataset(out).num_samples == 3 * 23


def test_a_folder_named_tilde_is_the_path_the_writers_open(tmp_path, monkeypatch):
    """The shell expands ``~``, the writers (``open``, ``np.savez``) do not: ``~/x.npz`` is the
    file ``x.npz`` in a folder named ``~``, and the check must guard that file, not one in HOME."""
    from deformjax.commands._safety import UsageError, check_outputs

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    (tmp_path / "home").mkdir()
    (tmp_path / "~").mkdir()
    (tmp_path / "~" / "x.npz").write_bytes(b"the user's own file")
    with pytest.raises(UsageError, match="already exists"):
        check_outputs(["~/x.npz"], [])
    with pytest.raises(UsageError, match="is an input"):
        check_outputs(["~/x.npz"], ["./~/x.npz"], force=True)
    check_outputs(["~/y.npz"], [str(tmp_path / "home" / "y.npz")])  # another file: no clash


def test_out_naming_an_existing_file_that_is_not_npz_is_refused(tmp_path, capsys):
    notes = tmp_path / "notes.txt"
    notes.write_text("keep me")
    assert cli(["track", "--demo", "--out", str(notes), "--no-progress"]) == 2
    assert "notes.txt" in _err(capsys)
    assert notes.read_text() == "keep me"


def test_track_video_never_writes_into_its_input_folder(tmp_path, capsys):
    imgs = tmp_path / "imgs"
    _write_frames(imgs)
    listing = sorted(p.name for p in imgs.iterdir())
    for out in (imgs, imgs / "run.npz", imgs / "sub" / "run.npz"):
        assert cli(["track-video", str(imgs), "--out", str(out), *VIDEO_ARGS]) == 2
        assert "inside the input folder" in _err(capsys)
    assert sorted(p.name for p in imgs.iterdir()) == listing


# --- folders of frames: the project's outputs, sizes, damaged files ---------------------------


def test_folder_reader_leaves_out_the_track_plot_beside_a_track_file(tmp_path, track_files):
    _write_frames(tmp_path, ".png")
    strip = np.zeros((240, 5 * 320, 3), np.uint8)
    cv2.imwrite(str(tmp_path / "run.png"), strip)
    with pytest.warns(io.images.FrameSkippedWarning, match="run.png"):
        assert len(io.images.list_images(tmp_path)) == 7  # a plain PNG is a frame...
        (tmp_path / "run.npz").write_bytes(track_files[0].read_bytes())
        assert [p.name for p in io.images.list_images(tmp_path)] == [  # ...a track plot is not
            f"frame{t}.png" for t in range(6)
        ]


def test_frames_of_another_size_are_refused_naming_the_frame(tmp_path):
    _write_frames(tmp_path, ".png")
    cv2.imwrite(str(tmp_path / "frame3.png"), np.zeros((240, 640, 3), np.uint8))
    rec = io.read_image_folder(tmp_path)
    with pytest.raises(ValueError, match=r"frame3\.png.*640x240.*frame0\.png.*320x240"):
        rec.load()


@pytest.mark.parametrize("ext", [".jpg", ".png"])
def test_a_truncated_image_is_named(tmp_path, ext):
    _write_frames(tmp_path, ext)
    _truncate(tmp_path / f"frame3{ext}")
    with pytest.raises(io.images.DamagedImageError, match=f"frame3{ext}.*truncated"):
        io.read_image_folder(tmp_path).load()
    with pytest.warns(io.images.FrameSkippedWarning, match=f"frame 3 skipped.*frame3{ext}"):
        rgb, _ = io.read_image_folder(tmp_path, on_bad_frame="skip").load()
    assert rgb.shape[0] == 5
    # the end-marker check is what finds it: OpenCV decodes the truncated JPEG "successfully"
    if ext == ".jpg":
        assert cv2.imread(str(tmp_path / "frame3.jpg")) is not None


@pytest.mark.parametrize("ext", [".jpg", ".png"])
def test_every_cut_of_an_image_file_is_found_truncated(ext):
    """Exhaustive over the cuts of one encoded frame: each proper prefix (from the signature on)
    is truncated, the whole file is not."""
    ok, buf = cv2.imencode(ext, side_view_video()[0][0])
    data = buf.tobytes()
    assert ok and io.images.truncation(data) is None
    start = 2 if ext == ".jpg" else 8  # the format's signature, which says what to check
    whole = [n for n in range(start, len(data)) if io.images.truncation(data[:n]) is None]
    assert whole == []


def _app1(payload: bytes) -> bytes:
    return b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload


@pytest.mark.parametrize(
    "trailer",
    [b"\r\n", b"\xff" * 16, b"\x00\x00\x00\x18ftypmp42" + b"x" * 100, b"garbage"],
    ids=["crlf", "ff-fill", "motion-photo", "garbage"],
)
@pytest.mark.parametrize("ext", [".jpg", ".png"])
def test_bytes_after_the_end_marker_are_not_a_truncation(tmp_path, ext, trailer):
    """A whole file with bytes after its end (a CRLF, 0xFF fill, a phone's motion-photo video
    appended to the JPEG, anything after PNG's IEND) is a valid image: OpenCV decodes it, and it
    is read as a frame."""
    ok, buf = cv2.imencode(ext, side_view_video()[0][0])
    data = buf.tobytes() + trailer
    assert ok and cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) is not None
    assert io.images.truncation(data) is None
    (tmp_path / f"frame0{ext}").write_bytes(data)
    (tmp_path / f"plain{ext}").write_bytes(buf.tobytes())
    read = io.images.imread_rgb(tmp_path / f"frame0{ext}")
    np.testing.assert_array_equal(read, io.images.imread_rgb(tmp_path / f"plain{ext}"))


def test_a_thumbnail_end_marker_does_not_hide_a_truncated_jpeg():
    """An EXIF-style thumbnail (a JPEG inside an APP1 segment) ends with its own EOI: a file cut
    right after it is still truncated, and the whole file with it is not."""
    ok, buf = cv2.imencode(".jpg", side_view_video()[0][0])
    ok2, thumb = cv2.imencode(".jpg", side_view_video()[0][0][:8, :8])
    data, app1 = buf.tobytes(), _app1(thumb.tobytes())
    assert ok and ok2
    assert io.images.truncation(data[:2] + app1 + data[2:]) is None
    assert "truncated" in (io.images.truncation(data[:2] + app1) or "")
    assert "truncated" in (io.images.truncation(data[:2] + app1 + data[2 : len(data) // 2]) or "")


def test_a_video_cut_short_is_said(tmp_path):
    rgb, _, _ = side_view_video()
    io.write_video(tmp_path / "whole.avi", rgb)
    data = (tmp_path / "whole.avi").read_bytes()
    (tmp_path / "cut.avi").write_bytes(data[: int(len(data) * 0.7)])
    with pytest.warns(io.images.FrameSkippedWarning, match=r"cut.avi.*of the 5 frames"):
        assert io.read_video(tmp_path / "cut.avi").load()[0].shape[0] < 5
    with warnings.catch_warnings():
        warnings.simplefilter("error", io.images.FrameSkippedWarning)
        assert io.read_video(tmp_path / "whole.avi").load()[0].shape[0] == 5


def test_a_jpeg_with_zero_padding_after_its_end_marker_is_whole(tmp_path):
    _write_frames(tmp_path)
    p = tmp_path / "frame1.jpg"
    p.write_bytes(p.read_bytes() + b"\x00" * 16)
    assert io.read_image_folder(tmp_path).load()[0].shape[0] == 6


@pytest.fixture(scope="module")
def damaged_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("damaged")
    _write_frames(root / "imgs")
    _truncate(root / "imgs" / "frame3.jpg")
    return root


def test_track_video_refuses_a_damaged_frame_by_default(damaged_run, capsys):
    out = damaged_run / "refused.npz"
    assert cli(["track-video", str(damaged_run / "imgs"), "--out", str(out), *VIDEO_ARGS]) == 1
    err = _err(capsys)
    assert "frame3.jpg" in err and "--on-bad-frame skip" in err
    assert not out.exists()


def test_track_video_skips_a_damaged_frame_and_says_what_the_summary_must(damaged_run, capsys):
    """--on-bad-frame skip: the damaged frame is named, the empty frame (2) is said, and a
    64-node graph at QE_max 3 px is at capacity and misses its target (about 4.3 px)."""
    out = damaged_run / "skipped.npz"
    args = ["track-video", str(damaged_run / "imgs"), "--out", str(out), *VIDEO_ARGS]
    assert cli([*args, "--on-bad-frame", "skip"]) == 0
    err = _err(capsys)
    said = [line for line in err.splitlines() if "warning:" in line]
    assert any("frame 3 skipped" in w and "frame3.jpg" in w for w in said), err
    assert any("frames hold no object points (frames 2)" in w for w in said), err
    assert any("QE_max target 3 px is missed" in w for w in said), err
    assert any("all 64 node slots are in use" in w for w in said), err
    tr = load_tracks(out)
    assert tr.positions.shape[0] == 5
    np.testing.assert_allclose(tr.extra["stamp_s"], np.array([0, 1, 2, 4, 5]) / 30.0, rtol=1e-12)
    assert tr.extra["empty"].tolist() == [False, False, True, False, False]


def test_gng_warnings_count_what_happened():
    infos = SimpleNamespace(
        qe=np.array([2.0, 4.0, np.nan, 5.0]),
        converged=np.array([True, False, False, False]),
        saturated=np.array([False, False, False, True]),
        empty=np.array([False, False, True, False]),
    )
    missed, full, empty = gng_warnings(infos, 3.0, 16, "px", "bcgng")
    assert "missed on 2 of 4 frames (up to 5 px)" in missed and "--capacity" in missed
    assert "all 16 node slots are in use on 1 of 4 frames" in full
    assert "1 of 4 frames hold no object points (frames 2)" in empty
    # not at capacity: BC-GNG grew too few nodes on frame 1; GNG hit its iteration cap
    unsaturated = SimpleNamespace(**{**vars(infos), "saturated": np.zeros(4, bool)})
    (missed, _) = gng_warnings(unsaturated, 3.0, 16, "px", "bcgng")
    assert "first frame only" in missed and "--capacity" not in missed
    (missed, _) = gng_warnings(unsaturated, 3.0, 16, "px", "gng")
    assert "iteration cap" in missed
    fine = SimpleNamespace(
        qe=np.array([2.0, 1.0]),
        converged=np.array([True, True]),
        saturated=np.array([False, False]),
        empty=np.array([False, False]),
    )
    assert gng_warnings(fine, 3.0, 16, "px", "bcgng") == []


# --- arguments validated before any work -------------------------------------------------------


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "three"])
def test_qe_max_must_be_a_positive_distance(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as exit_info:
        cli(["track-video", str(tmp_path), "--out", "o.npz", "--roi", "1,1,2,2", "--qe-max", value])
    assert exit_info.value.code == 2
    err = _err(capsys)
    assert "--qe-max" in err and "(px)" in err
    with pytest.raises(SystemExit) as exit_info:
        cli(["track", "--demo", "--out", "o.npz", "--qe-max", value])
    assert exit_info.value.code == 2
    assert "(m)" in _err(capsys)


def test_capacity_is_checked_before_any_frame_is_read(tmp_path, capsys, monkeypatch):
    def never(*a, **k):
        raise AssertionError("a frame was read")

    monkeypatch.setattr(io, "read_image_folder", never)
    with pytest.raises(SystemExit) as exit_info:
        cli(["track-video", str(tmp_path), "--out", "o.npz", "--roi", "1,1,2,2", "--capacity", "1"])
    assert exit_info.value.code == 2
    assert "--capacity" in (err := _err(capsys)) and "node slots" in err


def test_a_damaged_or_keyless_trajectory_file_is_a_message(tmp_path, capsys):
    good = _synthetic_file(tmp_path / "good.npz")
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[:300])
    keyless = tmp_path / "keyless.npz"
    with zipfile.ZipFile(good) as z, zipfile.ZipFile(keyless, "w") as w:
        for name in z.namelist():
            if name != "meta_json.npy":
                w.writestr(name, z.read(name))
    text = tmp_path / "text.npz"
    text.write_text("not a zip")
    for bad in (truncated, keyless, text):
        assert cli(["track", str(bad), "--out", str(tmp_path / "o.npz"), "--no-progress"]) == 1
        assert bad.name in _err(capsys)
        with pytest.raises(ValueError, match=bad.name):
            io.load_synthetic(bad)


def test_track_roi_on_a_file_without_images_is_refused(tmp_path, capsys):
    rec = _synthetic_file(tmp_path / "cloud_only.npz")
    args = ["track", str(rec), "--out", str(tmp_path / "o.npz"), "--no-progress"]
    assert cli([*args, "--roi", "5000,5000,10,10"]) == 2
    assert "--roi" in (err := _err(capsys)) and "no rendered images" in err
    assert not (tmp_path / "o.npz").exists()


def test_build_dataset_paths_are_checked_before_the_work(
    tmp_path, track_files, capsys, monkeypatch
):
    import deformjax.dynamics as dynamics

    def never(*a, **k):
        raise AssertionError("the dataset was built")

    monkeypatch.setattr(dynamics, "build_dataset", never)
    files = list(map(str, track_files))
    (tmp_path / "empty").mkdir()
    assert cli(["build-dataset", str(tmp_path / "empty"), "-o", str(tmp_path / "d.npz")]) == 2
    assert "holds no .npz" in _err(capsys)
    assert cli(["build-dataset", *files, str(tmp_path / "gone.npz"), "-o", "d.npz"]) == 2
    assert "gone.npz" in _err(capsys)
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert cli(["build-dataset", *files, "-o", str(blocker / "d.npz")]) == 2
    assert "not a writable folder" in _err(capsys)


def test_build_dataset_into_a_new_folder_creates_it(tmp_path, track_files, capsys):
    out = tmp_path / "new" / "sub" / "d.npz"
    assert cli(["build-dataset", *map(str, track_files), "-o", str(out)]) == 0
    assert D.load_dataset(out).num_samples == 3 * 23


# --- datasets: duplicates and empty splits -----------------------------------------------------


def test_build_dataset_refuses_the_same_trajectory_twice(tmp_path, track_files, capsys):
    t0, t1, t2 = map(str, track_files)
    copy = tmp_path / "copy.npz"
    copy.write_bytes(Path(t0).read_bytes())
    out = str(tmp_path / "d.npz")
    assert cli(["build-dataset", t0, str(copy), t0, "-o", out]) == 2  # a file given twice
    assert "given twice" in _err(capsys)
    assert cli(["build-dataset", t0, str(copy), t1, "-o", out]) == 1  # a copy under another name
    assert "same trajectory" in (err := _err(capsys)) and "copy.npz" in err
    assert not Path(out).exists()
    with pytest.raises(ValueError, match="same trajectory"):
        D.build_dataset([load_tracks(t0), load_tracks(t2), load_tracks(copy)])


def test_build_dataset_from_too_few_files_is_explained(tmp_path, track_files, capsys):
    out = tmp_path / "d.npz"
    assert cli(["build-dataset", str(track_files[0]), "-o", str(out)]) == 2
    assert "at least 3" in _err(capsys)
    assert not out.exists()


def test_a_dataset_or_a_trajectory_given_as_a_track_file_is_named_for_what_it_is(
    tmp_path, track_files, capsys
):
    """The project's other .npz files given where track files go say what they are and which
    command reads or turns them into tracks, rather than listing the keys they lack."""
    ds = tmp_path / "ds.npz"
    D.save_dataset(ds, D.build_dataset(track_files, split={"train": [0], "val": [1], "test": [2]}))
    traj = _synthetic_file(tmp_path / "traj.npz")
    others = [str(p) for p in track_files[1:]]
    out = tmp_path / "d.npz"
    assert cli(["build-dataset", str(ds), *others, "-o", str(out)]) == 1
    err = _err(capsys)
    assert "is a graph dataset" in err and "rollout --dataset" in err and "lacks" not in err
    assert cli(["build-dataset", str(traj), *others, "-o", str(out)]) == 1
    err = _err(capsys)
    assert "is a synthetic trajectory" in err and f"deformjax track {traj}" in err
    assert not out.exists()


def test_build_dataset_split_by_name(tmp_path, track_files, capsys):
    """``--val`` / ``--test`` put exactly the named trajectories in those splits, the rest train;
    the dataset's sources say which file each split holds."""
    t0, t1, t2 = map(str, track_files)
    out = tmp_path / "d.npz"
    # t1 is among TRACKS and named by --test: it is tested, not trained on
    assert cli(["build-dataset", t0, t1, "--val", t2, "--test", t1, "-o", str(out)]) == 0
    ds = D.load_dataset(out)
    by_split = {k: [ds.sources[i] for i in v] for k, v in ds.split.items()}
    assert by_split == {"train": [t0], "val": [t2], "test": [t1]}
    out2 = tmp_path / "d2.npz"
    assert cli(["build-dataset", t0, "--val", t1, "-o", str(out2)]) == 0  # two files suffice
    assert {k: len(v) for k, v in D.load_dataset(out2).split.items()} == {
        "train": 1,
        "val": 1,
        "test": 0,
    }
    capsys.readouterr()
    bad = tmp_path / "bad.npz"
    for args, message in [
        ([t0, "--val", t1, "--test", t1], "both --val and --test"),
        ([t0, "--test", t1], "name at least one with --val"),
        (["--val", t1, "--test", t2], "no training trajectories"),
        ([t0, t1, "--val", str(tmp_path / "gone.npz")], "does not exist"),
    ]:
        assert cli(["build-dataset", *args, "-o", str(bad)]) == 2, args
        assert message in _err(capsys)
    assert not bad.exists()


def test_train_refuses_an_empty_validation_split(tmp_path, track_files, capsys):
    ds = tmp_path / "noval.npz"
    D.save_dataset(
        ds, D.build_dataset(track_files, split={"train": [0, 1], "val": [], "test": [2]})
    )
    run = tmp_path / "run"
    assert cli(["train", str(ds), "-o", str(run), "--small", "--epochs", "1", "--no-progress"]) == 1
    assert "validation split is empty" in _err(capsys)
    assert not (run / "checkpoints").exists() and not (run / "history.json").exists()


def test_rollout_of_an_empty_split_exits_nonzero(tmp_path, track_files, capsys):
    ds = tmp_path / "notest.npz"
    D.save_dataset(
        ds, D.build_dataset(track_files, split={"train": [0, 1], "val": [2], "test": []})
    )
    assert cli(["rollout", str(tmp_path / "no_model"), "--dataset", str(ds)]) == 1
    assert "test split" in (err := _err(capsys)) and "is empty" in err


def test_train_output_that_is_a_file_and_bad_numbers_are_refused(tmp_path, capsys):
    ds = tmp_path / "ds.npz"
    ds.write_bytes(b"never read")
    f = tmp_path / "out.txt"
    f.write_text("keep")
    assert cli(["train", str(ds), "-o", str(f), "--no-progress"]) == 2
    assert "existing file" in _err(capsys)
    assert f.read_text() == "keep"
    for bad in (["--epochs", "0"], ["--lr", "nan"], ["--velocity-noise", "-1"]):
        with pytest.raises(SystemExit) as exit_info:
            cli(["train", str(ds), "-o", str(tmp_path / "r"), *bad])
        assert exit_info.value.code == 2
        assert bad[0] in _err(capsys)


def test_the_object_color_fixture_is_what_the_roi_selects():
    """The ROI of VIDEO_ARGS lies inside the object of the frames written here (else every test
    above would pass on an empty track)."""
    rgb, truth, _ = side_view_video()
    x, y, w, h = 150, 165, 20, 15
    assert truth[0, y : y + h, x : x + w].all()
    assert np.abs(rgb[0, y + h // 2, x + w // 2].astype(int) - OBJECT_RGB).max() < 40


@pytest.mark.slow
def test_the_default_qe_max_in_pixels_is_reached_by_the_default_capacity(tmp_path, capsys):
    """Without --qe-max, track-video sets QE_max from the first frame's silhouette area; with the
    default 128 node slots the graph meets it on every frame without filling its slots (the
    silhouette is about 9,000 px here, 30,000-100,000 px on the 1288x964 real recordings)."""
    from deformjax.commands.track_video import auto_qe_max

    rgb, truth, _ = side_view_video()
    io.write_video(tmp_path / "side.avi", rgb, fps=30)
    out = tmp_path / "auto.npz"
    args = ["track-video", str(tmp_path / "side.avi"), "--roi", "150,165,20,15", "--out", str(out)]
    assert cli([*args, "--segmentation", "hsv", "--motion", "none", "--no-progress"]) == 0
    assert "warning" not in _err(capsys)
    tr = load_tracks(out)
    # the segmented area is within 5 % of the drawn one (test_perception_track_video), its root
    # within 2.5 %
    np.testing.assert_allclose(tr.extra["qe_max"], auto_qe_max(truth[0].sum()), rtol=0.03)
    assert (tr.qe <= tr.extra["qe_max"]).all() and tr.node_mask.sum(1).max() < 128

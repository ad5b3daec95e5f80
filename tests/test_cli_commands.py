"""What a new user meets on the command line: `track-video` reads a recording folder laid out
like shared/real, `build-dataset` says which radius to give recordings whose measured contact
radii differ and names the files of each split, `rollout` scores beside "nothing moves", and
`simulate` replaces no trajectory without --force. Nothing here tracks or trains."""

import argparse
import json

import cv2
import numpy as np
import pytest

from deformjax import cli
from deformjax.tracks import Tracks, save_tracks


def pressed_disc(seed: int, contact_radius: float = 25.0, T: int = 30, M: int = 10) -> Tracks:
    """A pixel track: a ring of M contour nodes (radius 60 px) whose top nodes a pusher coming
    down from above pushes in by up to 20 px and lets go, with ring edges."""
    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, M, endpoint=False) + rng.uniform(0, 0.2)
    rest = np.stack([320 + 60 * np.cos(ang), 240 - 60 * np.sin(ang)], axis=1)
    depth = 20.0 * np.sin(np.pi * np.arange(T) / (T - 1)) ** 2  # [T] px
    pusher = np.stack([np.full(T, 320.0), 150.0 + depth], axis=1)
    near = np.exp(-np.sum((rest - [320.0, 180.0]) ** 2, axis=1) / (2 * 30.0**2))
    pos = rest[None] + depth[:, None, None] * near[None, :, None] * np.array([0.0, 1.0])
    adj = np.zeros((T, M, M), bool)
    i = np.arange(M)
    adj[:, i, (i + 1) % M] = adj[:, (i + 1) % M, i] = True
    return Tracks(
        positions=pos.astype(np.float32),
        node_mask=np.ones((T, M), bool),
        adjacency=adj,
        qe=np.zeros(T),
        iterations=np.zeros(T, np.int32),
        fingertips=pusher[:, None].astype(np.float32),
        fingertip_valid=np.ones((T, 1), bool),
        dt=1 / 30,
        method="bcgng",
        units="px",
        contact_radius=contact_radius,
    )


def _frames(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(n)]


def _read(path):
    from deformjax import io
    from deformjax.commands import track_video

    args = argparse.Namespace(path=str(path), fps=None, on_bad_frame="error")
    return track_video.read_recording(args, io)


def test_track_video_reads_a_real_recording_folder(tmp_path):
    """A folder laid out like shared/real/<name>/ (no images of its own) is read through its
    video.mp4, the frames the labels and finger track index, even beside an images/ folder;
    without a video, through images/; a folder of images as it is."""
    real = tmp_path / "press"
    (real / "images").mkdir(parents=True)
    writer = cv2.VideoWriter(str(real / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 40, (64, 48))
    for f in _frames(5):
        writer.write(f)
    writer.release()
    for i, f in enumerate(_frames(3)):
        cv2.imwrite(str(real / "images" / f"frame{i}.png"), f)
    rec = _read(real)
    assert rec.source.endswith("video.mp4") and sum(1 for _ in rec.frames()) == 5
    (real / "video.mp4").unlink()
    rec = _read(real)
    assert sum(1 for _ in rec.frames()) == 3 and rec.source.endswith("images")
    assert sum(1 for _ in _read(real / "images").frames()) == 3
    with pytest.raises(ValueError, match="holds no images"):
        (tmp_path / "empty").mkdir()
        _read(tmp_path / "empty")


@pytest.fixture
def px_tracks(tmp_path):
    """Three pixel track files whose contact radii differ by a fraction of a pixel, as three
    recordings of one setup measured by track-video."""
    paths = []
    for seed, radius in enumerate((40.0, 40.26, 40.1)):
        path = tmp_path / f"press_{seed}.npz"
        save_tracks(path, pressed_disc(seed, contact_radius=radius))
        paths.append(path)
    return paths


def test_build_dataset_says_which_contact_radius_to_give(px_tracks, tmp_path, capsys):
    """Exit 2 naming each file's radius and the flag to give (the largest rounded up); with it
    the dataset is written, and its summary names the files of each split."""
    out = tmp_path / "ds.npz"
    capsys.readouterr()
    assert cli.main(["build-dataset", *map(str, px_tracks), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "press_0.npz 40, press_1.npz 40.26, press_2.npz 40.1" in err
    assert "--contact-radius 40.26" in err and not out.exists()
    code = cli.main(
        ["build-dataset", *map(str, px_tracks), "-o", str(out), "--contact-radius", "40.26"]
    )
    assert code == 0
    printed = capsys.readouterr().out
    from deformjax.dynamics import load_dataset

    ds = load_dataset(out)
    for split, idx in ds.split.items():
        assert f"{split}: press_{idx[0]}.npz" in printed
    assert ds.layout.contact_radius == pytest.approx(40.26)


def test_the_radius_suggested_for_metre_tracks_is_rounded_to_a_tenth_of_a_millimetre(tmp_path):
    """Metre track files get a suggestion in metres, rounded up to 0.1 mm (not to 1 cm), with
    no word of pixels."""
    import dataclasses

    from deformjax.commands import build_dataset
    from deformjax.commands._safety import UsageError

    paths = []
    for seed, radius in enumerate((0.0115, 0.012, 0.01204)):
        path = tmp_path / f"m_{seed}.npz"
        save_tracks(path, dataclasses.replace(pressed_disc(seed), units="m", contact_radius=radius))
        paths.append(str(path))
    with pytest.raises(UsageError) as err:
        build_dataset._check_radii(paths)
    assert "in m)" in str(err.value) and "--contact-radius 0.0121" in str(err.value)
    assert "pixel" not in str(err.value)


def _v0_reference(positions, mask, period):
    """NumPy: RMSE per frame of every node held at its last observation (frames kT)."""
    T = len(positions)
    out = np.zeros(T)
    for t in range(1, T):
        s = (t - 1) // period * period
        present = mask[s] & mask[t]
        d2 = np.sum((positions[s] - positions[t]) ** 2, axis=-1)[present]
        out[t] = np.sqrt(d2.mean())
    return out


@pytest.mark.parametrize("period", [1, 7, 100])
def test_rollout_scores_beside_nothing_moves(period):
    """The baseline's mean RMSE and horizon against a NumPy reference; a model that returns the
    observation has skill 1 in both phases."""
    from deformjax.commands import rollout as rollout_cmd
    from deformjax.dynamics import graph as G
    from deformjax.dynamics.rollouts import RolloutResult

    tracks = pressed_disc(0)
    traj = G.trajectory_from_tracks(tracks, G.GraphConfig())
    M = traj.layout.num_object
    obs = np.asarray(traj.positions[:, :M], np.float64)
    mask = np.asarray(traj.node_mask[:, :M])
    cheat = RolloutResult(obs, obs, np.zeros(len(obs)), None, period, 1.0, "px")
    got = rollout_cmd.nothing_moves(cheat, tracks, G.GraphConfig())
    ref = _v0_reference(obs, mask, period)
    # float64 on both sides, the same sums in another order
    assert got["rmse_mean_v0_px"] == pytest.approx(ref[1:].mean(), rel=1e-9)
    over = np.flatnonzero(ref > 1.0)
    assert got["horizon_frames_v0"] == (int(over[0]) if len(over) else None)
    assert got["skill_contact"] == pytest.approx(1.0)
    assert got["skill_rest"] is None or got["skill_rest"] == pytest.approx(1.0)


def _simulate(tmp_path, *extra) -> list[str]:
    argv = ["simulate", "--object", "small_sponge", "--trajectories", "2", "--frames", "10"]
    return [*argv, "--seed", "3", "--out", str(tmp_path), "--no-render", *extra]


def test_simulate_replaces_no_trajectory_without_force(tmp_path, capsys, monkeypatch):
    """An existing trajectory file is refused (exit 2) before anything is simulated, and left as
    it was; a folder of another object's trajectories too, naming its settings."""
    from deformjax import sim

    def reached(*a, **k):
        raise AssertionError("simulated before the outputs were checked")

    monkeypatch.setattr(sim, "stream", reached)
    kept = tmp_path / "small_sponge_seed0004.npz"
    kept.write_bytes(b"kept")
    capsys.readouterr()
    assert cli.main(_simulate(tmp_path)) == 2
    assert "small_sponge_seed0004.npz' already exists; pass --force" in capsys.readouterr().err
    assert kept.read_bytes() == b"kept"
    kept.unlink()
    manifest = {"object": "towel", "frames": 10, "images": False, "seeds": [0], "files": ["x"]}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    assert cli.main(_simulate(tmp_path)) == 2
    assert "other settings (object towel" in capsys.readouterr().err


def test_simulate_adds_its_trajectories_to_the_folders_manifest(tmp_path):
    """A run with other seeds of the same settings keeps the earlier run's files in the
    manifest (its own seeds replacing theirs), in seed order."""
    from deformjax.commands import simulate

    old = {
        "object": "small_sponge",
        "frames": 10,
        "images": False,
        "seeds": [0, 4],
        "files": ["small_sponge_seed0000.npz", "small_sponge_seed0004.npz"],
    }
    (tmp_path / "manifest.json").write_text(json.dumps(old))
    args = cli.build_parser().parse_args(_simulate(tmp_path))
    files = ["small_sponge_seed0003.npz", "small_sponge_seed0004.npz"]
    got = simulate._manifest(args, files)
    assert got["seeds"] == [0, 3, 4]
    assert got["files"] == ["small_sponge_seed0000.npz", *files]
    args.object = "towel"  # other settings: this run's files only
    assert simulate._manifest(args, files)["seeds"] == [3, 4]
    args.object = "small_sponge"  # physics only is another kind of file than rendered
    (tmp_path / "manifest.json").write_text(json.dumps({**old, "render": True}))
    assert simulate._manifest(args, files)["seeds"] == [3, 4]


def test_simulate_refuses_an_unreadable_manifest_and_a_physics_only_run_into_a_rendered_folder(
    tmp_path, capsys
):
    """A manifest that is not JSON is named (no traceback); a --no-render run into a folder of
    rendered trajectories is refused as other settings."""
    (tmp_path / "manifest.json").write_text("{not json")
    capsys.readouterr()
    assert cli.main(_simulate(tmp_path)) == 2
    err = capsys.readouterr().err
    assert "cannot be read as a manifest" in err and "Traceback" not in err
    old = {"object": "small_sponge", "frames": 10, "images": False, "render": True}
    (tmp_path / "manifest.json").write_text(json.dumps({**old, "seeds": [0], "files": ["x"]}))
    assert cli.main(_simulate(tmp_path)) == 2  # _simulate's runs are --no-render
    err = capsys.readouterr().err
    assert "other settings" in err and "render True" in err


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["track", "--demo", "--out", "o.npz", "--settle-iters", "-3"], "--settle-iters"),
        (["track", "--demo", "--out", "o.npz", "--plot-frames", "0"], "--plot-frames"),
        (["simulate", "--object", "towel", "--out", "d", "--chunk", "0"], "--chunk"),
        (["simulate", "--object", "towel", "--out", "d", "--frames", "9"], "--frames"),
        (["view", "t.npz", "--model", "m", "-T", "0"], "-T/--period"),
    ],
)
def test_counts_out_of_range_are_usage_errors(argv, flag, capsys):
    """argparse's one-line usage error naming the flag (exit 2), before anything runs."""
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 2
    assert f"argument {flag}: must be an integer >= " in capsys.readouterr().err


@pytest.mark.parametrize("seed", ["-1", str(2**32)])
@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "--object", "towel", "--out", "d"],
        ["track", "--demo", "--out", "o.npz"],
        ["build-dataset", "t.npz", "-o", "d.npz"],
        ["train", "d.npz", "-o", "run"],
        ["view", "t.npz"],
    ],
    ids=lambda a: a[0],
)
def test_a_seed_outside_numpys_and_jaxs_range_is_a_usage_error(argv, seed, capsys):
    """A seed is an integer in 0..2**32 - 1 (NumPy refuses a negative one, JAX's key overflows
    above): argparse's one-line usage error naming --seed (exit 2), before anything runs."""
    with pytest.raises(SystemExit) as exit_info:
        cli.main([*argv, "--seed", seed])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "argument --seed: a seed must be an integer in 0..4294967295" in err
    assert "Traceback" not in err


def test_simulate_refuses_trajectory_seeds_past_the_largest(tmp_path, capsys, monkeypatch):
    """Trajectory i takes seed --seed + i: the last one must be a seed too, checked before
    anything is simulated; the largest seed alone is accepted by the check."""
    from deformjax import sim
    from deformjax.commands import simulate

    def reached(*a, **k):
        raise AssertionError("simulated before the seeds were checked")

    monkeypatch.setattr(sim, "stream", reached)
    argv = ["simulate", "--object", "towel", "--frames", "10", "--no-render", "--no-progress"]
    argv += ["--out", str(tmp_path), "--seed", str(2**32 - 1)]
    capsys.readouterr()
    assert cli.main([*argv, "--trajectories", "2"]) == 2
    assert "reaches seed 4294967296, above the largest seed" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
    simulate._check(cli.build_parser().parse_args([*argv, "--trajectories", "1"]))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--roi", "1,2,3,4", "--color", "200,40,40"], "give --roi or --color"),
        (["--demo", "--roi", "1,2,3,4"], "--roi: the demo has no frames to segment"),
        (["--demo", "--depth-range", "0.1,0.5"], "--depth-range: the demo has no frames"),
    ],
)
def test_track_refuses_segmentation_flags_it_would_ignore(tmp_path, argv, message, capsys):
    """--color beside --roi, and --roi / --color / --depth-range on the demo (point clouds, no
    frames), would be ignored without a word: refused (exit 2) before anything is read."""
    rec = [] if "--demo" in argv else [str(tmp_path / "missing.npz")]
    capsys.readouterr()
    out = tmp_path / "o.npz"
    assert cli.main(["track", *rec, *argv, "--out", str(out), "--no-progress"]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.fixture
def reproduce_stubbed(monkeypatch):
    """The pipeline stubbed: a check that lets the run start fails the test at once."""
    from deformjax.pipeline import run

    def reached(*a, **k):
        raise AssertionError("the pipeline ran")

    monkeypatch.setattr(run, "reproduce", reached)


def test_reproduce_refuses_a_force_prefix_that_names_no_stage(tmp_path, capsys, reproduce_stubbed):
    """`--force foo` would rebuild nothing and run on from the cache as if it had: refused (exit
    2) naming the stages; a stage's prefix or a path below one is accepted."""
    from deformjax.commands import reproduce

    argv = ["reproduce", "--preset", "tiny", "--out", str(tmp_path / "run"), "--no-progress"]
    capsys.readouterr()
    assert cli.main([*argv, "--force", "train", "foo"]) == 2
    err = capsys.readouterr().err
    assert "--force foo: names no stage" in err and "observe, track, dataset" in err
    reproduce.check_force(["tr", "train/small_sponge", "rollout", "observe/"])


def test_reproduce_out_never_replaces_a_file_or_another_folders_files(
    tmp_path, capsys, reproduce_stubbed
):
    """--out naming a file, or a folder that is no run's (no preset.json) holding a name the run
    writes (report.md here), is refused with exit 2 and left as it was; a run's own folder and a
    folder of other names pass the check."""
    from deformjax.commands import reproduce

    argv = ["reproduce", "--preset", "tiny", "--no-progress", "--out"]
    notes = tmp_path / "notes.npz"
    notes.write_bytes(b"the user's own file")
    capsys.readouterr()
    assert cli.main([*argv, str(notes)]) == 2
    assert "is a file; --out names the run's folder" in capsys.readouterr().err
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "report.md").write_text("my report")
    assert cli.main([*argv, str(folder)]) == 2
    err = capsys.readouterr().err
    assert "no preset.json" in err and "report.md" in err and "Traceback" not in err
    assert notes.read_bytes() == b"the user's own file"
    assert (folder / "report.md").read_text() == "my report"
    assert sorted(p.name for p in folder.iterdir()) == ["report.md"]
    (folder / "preset.json").write_text("{}")  # a run's folder: its report is the run's
    reproduce.check_out_folder(str(folder))
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("kept")
    reproduce.check_out_folder(str(other))


@pytest.mark.parametrize(
    "argv, flag",
    [(["--settle-iters", "-1"], "--settle-iters"), (["--lr", "0"], "--lr")],
)
def test_reproduce_numbers_out_of_range_are_usage_errors(argv, flag, capsys):
    """A negative --settle-iters (gng.Config refuses it, deep in the pipeline) and a learning
    rate <= 0 (which would train nothing) are argparse's usage errors, as `train` has them."""
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["reproduce", "--preset", "tiny", *argv])
    assert exit_info.value.code == 2
    assert f"argument {flag}: must be" in capsys.readouterr().err


@pytest.mark.parametrize("port", ["-1", "0", "70000"])
def test_view_web_port_out_of_range_is_a_usage_error(port, capsys):
    """A port outside 1..65535 would reach Rerun's server as an OverflowError traceback: it is
    argparse's usage error naming --web-port (exit 2), before anything is read."""
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["view", "t.npz", "--serve", "--web-port", port])
    assert exit_info.value.code == 2
    assert "argument --web-port: a port must be an integer in 1..65535" in capsys.readouterr().err


def test_reproduce_real_checks_out_and_force_before_any_work(tmp_path, capsys):
    """The real preset refuses, with exit 2 and before reading a recording, --out naming a file
    or a folder of other files it would replace, and a --force prefix that names none of its
    stages; its own folder (metrics.json naming a test recording, or stages/ of its stages only)
    passes the check."""
    from deformjax.commands import reproduce
    from deformjax.pipeline import real

    argv = ["reproduce", "--preset", "real", str(tmp_path / "no_recordings"), "--no-progress"]
    notes = tmp_path / "notes.npz"
    notes.write_bytes(b"the user's own file")
    assert cli.main([*argv, "--out", str(notes)]) == 2
    assert "is a file" in capsys.readouterr().err
    mine = tmp_path / "mine"
    (mine / "figures").mkdir(parents=True)
    (mine / "report.md").write_text("my report")
    assert cli.main([*argv, "--out", str(mine)]) == 2
    err = capsys.readouterr().err
    assert "report.md, figures" in err and "Traceback" not in err
    assert (mine / "report.md").read_text() == "my report"
    assert cli.main([*argv, "--out", str(tmp_path / "new"), "--force", "observe"]) == 2
    err = capsys.readouterr().err
    assert "--force observe: names no stage" in err and "train_rollout" in err
    assert not (tmp_path / "new").exists()
    check = lambda p: reproduce.check_out_folder(  # noqa: E731
        str(p), real.REAL_RUN_FILES, real.is_real_run, real.REAL_RUN_MARK
    )
    reproduce.check_force(["track/plasticine_centre", "train"], real.REAL_STAGES)
    own = tmp_path / "own"
    (own / "stages" / "track").mkdir(parents=True)
    (own / "report.md").write_text("a run's report")
    check(own)  # an unfinished run: its stages only
    (own / "stages" / "observe").mkdir()
    with pytest.raises(reproduce.UsageError, match="no real run's metrics.json"):
        check(own)
    (own / "metrics.json").write_text(json.dumps({"test_recording": "plasticine_centre"}))
    check(own)
    (own / "metrics.json").write_text(json.dumps("test_recording"))  # no run's metrics
    with pytest.raises(reproduce.UsageError):
        check(own)

"""A trained run whose files are damaged, and a run rolled out on data it does not fit: clear
messages, no traceback, nothing moved.

One tiny run is trained once (module fixture); each test damages a copy of it. A reader
(``rollout``, ``train --init-from``) refuses a damaged checkpoint naming its folder and what to do
and changes no file; only ``train --resume``, which writes the run, sets its own damaged
checkpoint aside and says so, naming both folders. Exit codes as every command's
(``deformjax.commands._safety``): 1 for a damaged file, 2 for a usage error.
"""

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path

import pytest

from deformjax import cli
from deformjax.dynamics import data as D

EPOCHS = 2


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(dataset, run folder): a small PropNet trained EPOCHS epochs on three 24-frame
    trajectories, one checkpoint per epoch."""
    tmp = tmp_path_factory.mktemp("damaged_runs")
    ds = tmp / "ds.npz"
    D.save_dataset(
        ds,
        D.build_dataset(
            [D.demo_tracks(seed=s, frames=24, num_nodes=6, capacity=8) for s in range(4)],
            split={"train": [0, 1], "val": [2], "test": [3]},
        ),
    )
    out = tmp / "run"
    argv = ["train", str(ds), "-o", str(out), "--small", "--epochs", str(EPOCHS)]
    assert cli.main([*argv, "--batch-size", "4", "--no-progress"]) == 0
    return ds, out


def _files(folder: Path) -> dict[str, str]:
    """Every file under ``folder``: its path relative to it -> the sha256 of its bytes."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _halve(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _state_files(step: Path) -> list[Path]:
    return [p for p in (step / "state").rglob("*") if p.is_file() and p.parent.name == "d"]


DAMAGE = {
    # the arrays cut to half their bytes: orbax raises a bare Exception from tensorstore's read
    "state cut short": lambda step: [_halve(p) for p in _state_files(step)],
    "every file garbage": lambda step: [
        p.write_bytes(b"\x00garbage") for p in step.rglob("*") if p.is_file()
    ],
    "state manifest deleted": lambda step: (step / "state" / "manifest.ocdbt").unlink(),
    "meta cut short": lambda step: _halve(step / "meta" / "metadata"),
    "meta not an object": lambda step: (step / "meta" / "metadata").write_text("[1, 2]"),
}


@pytest.fixture
def damaged(run, tmp_path, request):
    """A copy of the run whose newest checkpoint has the damage ``request.param``."""
    _, out = run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    DAMAGE[request.param](copy / "checkpoints" / str(EPOCHS))
    return copy


@pytest.mark.parametrize("damaged", sorted(DAMAGE), indirect=True)
def test_rollout_names_a_damaged_checkpoint_and_moves_nothing(run, damaged, tmp_path, capfd):
    ds, _ = run
    before = _files(damaged)
    roll = tmp_path / "roll"
    capfd.readouterr()
    assert cli.main(["rollout", str(damaged), "--dataset", str(ds), "-o", str(roll)]) == 1
    err = capfd.readouterr().err
    step = damaged / "checkpoints" / str(EPOCHS)
    assert f"the checkpoint of epoch {EPOCHS} at {step} is damaged" in err
    assert f"delete that folder to use the previous checkpoint (epoch {EPOCHS - 1})" in err
    assert f"-o {damaged} --resume" in err
    assert "Traceback" not in err and "absl" not in err
    assert err.count("\n") == 1  # one paragraph, none of orbax's own logging
    assert _files(damaged) == before  # nothing moved, nothing written into the run
    assert not (damaged / "corrupt_checkpoints").exists() and not roll.exists()


@pytest.mark.parametrize("damaged", ["state cut short"], indirect=True)
def test_init_from_a_damaged_run_leaves_it_alone(run, damaged, tmp_path, capfd):
    """Fine-tuning reads another run: a damaged checkpoint there is named, and that run keeps
    every file where it was."""
    ds, _ = run
    before = _files(damaged)
    new = tmp_path / "new"
    argv = ["train", str(ds), "-o", str(new), "--init-from", str(damaged), "--no-progress"]
    capfd.readouterr()
    assert cli.main([*argv, "--small", "--epochs", "1"]) == 1
    err = capfd.readouterr().err
    assert f"{damaged / 'checkpoints' / str(EPOCHS)} is damaged" in err
    assert "Traceback" not in err
    assert _files(damaged) == before


@pytest.mark.parametrize("damaged", ["state cut short"], indirect=True)
def test_train_resume_sets_its_own_damaged_checkpoint_aside_and_says_where(run, damaged, capfd):
    """The run's own writer sets the damaged epoch aside (its files unchanged, under
    corrupt_checkpoints/), names both folders and trains the epoch again."""
    ds, _ = run
    step = damaged / "checkpoints" / str(EPOCHS)
    damaged_files = _files(step)
    capfd.readouterr()
    argv = ["train", str(ds), "-o", str(damaged), "--resume", "--no-progress"]
    assert cli.main([*argv, "--epochs", str(EPOCHS + 1)]) == 0
    err = capfd.readouterr().err
    aside = damaged / "corrupt_checkpoints" / str(EPOCHS)
    assert f"the checkpoint of epoch {EPOCHS} at {step} is damaged" in err
    assert f"set it aside as {aside}" in err
    assert f"trying the previous checkpoint (epoch {EPOCHS - 1})" in err
    assert "Traceback" not in err
    assert _files(aside) == damaged_files
    history = json.loads((damaged / "history.json").read_text())
    assert [h["epoch"] for h in history] == list(range(1, EPOCHS + 2))
    assert (damaged / "checkpoints" / str(EPOCHS + 1)).is_dir()


def test_a_deleted_newest_checkpoint_leaves_the_previous_one(run, tmp_path):
    """A step folder removed (by hand: the user's choice, as the damaged-checkpoint message
    suggests) is no damage: the run's newest remaining checkpoint is its model."""
    from deformjax.dynamics import load_model

    _, out = run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    shutil.rmtree(copy / "checkpoints" / str(EPOCHS))
    before = _files(copy)
    assert load_model(copy, which="last").epoch == EPOCHS - 1
    assert _files(copy) == before


@pytest.mark.parametrize("config", ["deleted", "cut short"])
def test_train_resume_without_a_readable_config_says_to_copy_it_back(run, tmp_path, config, capsys):
    ds, out = run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    if config == "deleted":
        (copy / "config.json").unlink()
    else:
        _halve(copy / "config.json")
    before = _files(copy)
    capsys.readouterr()
    for resume in (["--resume"], []):
        assert cli.main(["train", str(ds), "-o", str(copy), "--no-progress", *resume]) == 2
        err = capsys.readouterr().err
        assert "checkpoints" in err and "copy the run's config.json back" in err
        assert "another output folder" in err and "Traceback" not in err
    assert _files(copy) == before


def _flat(tracks, units: str, contact_radius: float):
    """The tracks seen from the side: 2-D positions and fingertips in ``units``."""
    return dataclasses.replace(
        tracks,
        positions=tracks.positions[..., :2],
        fingertips=tracks.fingertips[..., :2],
        units=units,
        contact_radius=contact_radius,
    )


@pytest.mark.parametrize("units, radius", [("px", 40.0), ("m", 0.023)])
def test_rollout_of_data_of_another_dimension_or_unit_names_both_and_what_differs(
    run, tmp_path, units, radius, capsys
):
    """The 3-D metre model on 2-D tracks (in pixels, or in metres): a usage error before any
    rollout that names the data, the model and their dimensions and units."""
    from deformjax.tracks import save_tracks

    _, out = run
    flat = [_flat(D.demo_tracks(seed=s, frames=24, num_nodes=6), units, radius) for s in range(4)]
    ds = tmp_path / "flat.npz"
    D.save_dataset(ds, D.build_dataset(flat, split={"train": [0, 1], "val": [2], "test": [3]}))
    track = tmp_path / "flat_track.npz"
    save_tracks(track, flat[3])
    roll = tmp_path / "roll"
    capsys.readouterr()
    for data in (["--dataset", str(ds)], ["--tracks", str(track)]):
        assert cli.main(["rollout", str(out), *data, "-o", str(roll)]) == 2
        err = capsys.readouterr().err
        named = f"--dataset {ds}" if data[0] == "--dataset" else str(track)
        assert f"{named} does not fit the model in {out}" in err
        assert f"its positions are 2-D in {units!r}, the model's training data's 3-D in 'm'" in err
        assert "Traceback" not in err and err.count("\n") == 1
    assert not roll.exists()


def test_rollout_on_other_node_counts_says_so_and_rolls_out(run, tmp_path, capsys, monkeypatch):
    """More object slots and one contact node instead of three: a graph network takes them, so
    the rollout goes on (stubbed here) after a note naming both counts."""
    import deformjax.dynamics as dynamics

    _, out = run
    one_tip = [
        dataclasses.replace(
            t, fingertips=t.fingertips[:, :1], fingertip_valid=t.fingertip_valid[:, :1]
        )
        for t in (D.demo_tracks(seed=s, frames=24, num_nodes=10, capacity=12) for s in range(4))
    ]
    ds = tmp_path / "other_counts.npz"
    D.save_dataset(ds, D.build_dataset(one_tip, split={"train": [0, 1], "val": [2], "test": [3]}))

    def stub(*a, **k):
        raise ValueError("the rollout was reached")

    monkeypatch.setattr(dynamics, "rollout", stub)
    capsys.readouterr()
    assert cli.main(["rollout", str(out), "--dataset", str(ds), "-o", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err
    trained = json.loads((out / "config.json").read_text())["layout"]
    assert (
        f"has 12 object slots and 1 contact node(s) where the model's training data has "
        f"{trained['num_object']} and {trained['num_contact']}"
    ) in err
    assert "the rollout was reached" in err

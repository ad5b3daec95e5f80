"""`deformjax train`'s model flags: every ModelConfig field a user chooses is reachable, a model
refuses the flags it does not read, and `--resume` keeps the run's own model and start (a flag
that disagrees is named, never dropped). Training is stubbed where the wiring is what is tested,
so nothing here compiles a model."""

import dataclasses
import json
import types

import pytest

from deformjax import cli
from deformjax.commands import _train_model


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from deformjax.dynamics import data as D

    path = tmp_path_factory.mktemp("train_flags") / "ds.npz"
    D.save_dataset(
        path,
        D.build_dataset(
            [D.demo_tracks(seed=s, frames=12, num_nodes=5, capacity=6) for s in range(3)],
            split={"train": [0, 1], "val": [2], "test": []},
        ),
    )
    return path


@pytest.fixture
def reached(monkeypatch):
    """Training stubbed: what it was called with, and an error saying it was reached."""
    import deformjax.dynamics as dynamics

    seen = {}

    def stub(dataset, model_cfg, train_cfg, out_dir, **kw):
        seen.update(model=model_cfg, train=train_cfg, init_from=kw.get("init_from"))
        raise ValueError("training was reached")

    monkeypatch.setattr(dynamics, "train", stub)
    return seen


def _train(capsys, *argv) -> tuple[int, str]:
    capsys.readouterr()
    code = cli.main(["train", *map(str, argv), "--no-progress"])
    return code, capsys.readouterr().err


def test_every_model_option_has_a_train_flag():
    """Each ModelConfig field is set by one `deformjax train` flag, except the two sized for the
    dataset's graphs; every flag left out is None (the recipe's value, or the resumed run's)."""
    from deformjax.dynamics import ModelConfig

    fields = sorted(f.name for f in dataclasses.fields(ModelConfig))
    assert sorted([*_train_model.FIELDS.values(), *_train_model.FROM_DATASET]) == fields
    args = cli.build_parser().parse_args(["train", "ds.npz", "-o", "out"])
    assert all(getattr(args, dest) is None for dest in _train_model.FIELDS)


# one setting of each ModelConfig field other than its recipe's, as flags
RELATIONAL_FLAGS = {
    "node_encoder": ["--node-encoder", "16,24"],
    "relation_encoder": ["--relation-encoder", "20,24"],
    "effect": ["--effect", "24"],
    "decoder_hidden": ["--decoder-hidden", "12,8"],
    "propagation_steps": ["--message-steps", "2"],
    "target": ["--target", "acceleration"],
    "contact_motion": ["--contact-motion", "past"],
    "contact_radius_factor": ["--contact-radius-factor", "1.5"],
    "contact_orientation": ["--contact-orientation"],
    "rest_displacement": ["--rest-displacement"],
    "rest_strain": ["--rest-strain"],
    "rest_calibration": ["--rest-calibration"],
}
THESIS_FLAGS = {
    "node_encoder": ["--node-encoder", "40"],
    "relation_encoder": ["--relation-encoder", "30,20"],
    "effect": ["--effect", "24"],
    "decoder_hidden": ["--decoder-hidden", "16"],
    "propagation_steps": ["--message-steps", "3"],
    "matmul_dtype": ["--matmul-dtype", "bfloat16"],
}


@pytest.mark.parametrize(
    "kind, flags",
    [("relational", RELATIONAL_FLAGS), ("propnet", THESIS_FLAGS)],
)
def test_model_flags_reach_the_model_config(dataset, tmp_path, capsys, reached, kind, flags):
    """Each flag replaces its field in the model's recipe, the others keep the recipe's values,
    and the input / output sizes are the dataset's."""
    from deformjax.dynamics import ModelConfig, load_dataset

    argv = [dataset, "-o", tmp_path / "run", "--model", kind]
    code, err = _train(capsys, *argv, *[a for f in flags.values() for a in f])
    assert code == 1 and "training was reached" in err
    layout = load_dataset(dataset).layout
    recipe = ModelConfig.relational() if kind == "relational" else ModelConfig.thesis(kind)
    got = reached["model"]
    assert (got.node_features, got.out_features) == (layout.num_features, layout.dim)
    for field in dataclasses.fields(ModelConfig):
        if field.name in _train_model.FROM_DATASET:
            continue
        value, default = getattr(got, field.name), getattr(recipe, field.name)
        assert (value != default) == (field.name in flags), field.name
    assert got.node_encoder == tuple(int(s) for s in flags["node_encoder"][1].split(","))
    assert got.propagation_steps == int(flags["propagation_steps"][1])


def test_rest_geometry_and_no_factorised_reach_the_model_config(dataset, tmp_path, capsys, reached):
    """The two fields the test above cannot set beside the others (rest_geometry excludes
    rest_strain; --no-factorised excludes bfloat16)."""
    argv = [dataset, "-o", tmp_path / "run"]
    assert _train(capsys, *argv, "--model", "relational", "--rest-geometry")[0] == 1
    assert reached["model"].rest_geometry and not reached["model"].rest_strain
    assert _train(capsys, *argv, "--model", "in", "--no-factorised")[0] == 1
    assert reached["model"].factorised is False and reached["model"].propagation_steps == 1


def test_the_quick_presets_relational_recipe_is_one_train_command(
    dataset, tmp_path, capsys, reached
):
    """The command the README gives for the quick preset's relational model on one's own dataset
    trains the model and settings `deformjax reproduce --preset quick` trains it with."""
    from deformjax.dynamics import load_dataset
    from deformjax.pipeline import train as pipeline_train
    from deformjax.pipeline.presets import PRESETS

    command = "--model relational --rest-displacement --rest-strain --rest-calibration --epochs 30 "
    command += "--batch-size 8 "
    command += "--lr 0.002 --lr-schedule cosine --warmup-steps 100 --velocity-noise 0.001"
    assert _train(capsys, dataset, "-o", tmp_path / "run", *command.split())[0] == 1
    ctx = types.SimpleNamespace(preset=PRESETS["quick"])
    layout = load_dataset(dataset).layout
    assert reached["model"] == pipeline_train.model_config(ctx, "relational").fitted_to(layout)
    assert reached["train"] == pipeline_train.train_config(ctx, "relational")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--model", "in", "--message-steps", "2"], "the Interaction Network is PropNet with one"),
        (["--rest-strain", "--target", "acceleration"], "--model propnet does not read "),
        (["--model", "relational", "--matmul-dtype", "bfloat16"], "plain float32"),
        (["--model", "relational", "--no-factorised"], "--model relational does not read"),
        (["--model", "relational", "--effect", "32"], "must end in its latent size --effect"),
    ],
)
def test_a_model_refuses_the_flags_it_does_not_read(dataset, tmp_path, capsys, argv, message):
    """Exit 2 with one line naming the flag, before anything is written."""
    out = tmp_path / "run"
    code, err = _train(capsys, dataset, "-o", out, *argv)
    assert code == 2 and message in err and "Traceback" not in err
    assert err.startswith("train: ") and len(err.strip().splitlines()) == 1
    assert flag_named(argv, err)
    assert not out.exists()


def flag_named(argv, err) -> bool:
    return any(a in err for a in argv if a.startswith("--") and a != "--model")


def test_a_model_flag_at_the_models_own_value_is_accepted(dataset, tmp_path, capsys, reached):
    """A relational option at the value IN / PropNet run with is not refused."""
    argv = [dataset, "-o", tmp_path / "run", "--model", "in", "--target", "velocity"]
    assert _train(capsys, *argv, "--no-rest-strain", "--message-steps", "1")[0] == 1
    assert reached["model"].kind == "in"


@pytest.fixture
def saved_run(tmp_path):
    """A relational run's output folder as `train` leaves it before its first checkpoint: its
    config.json (acceleration targets, 2 message steps, lr 5e-4, fine-tuned from nothing)."""
    from deformjax.dynamics import ModelConfig, TrainConfig

    out = tmp_path / "run"
    out.mkdir()
    model = ModelConfig.relational(target="acceleration", propagation_steps=2)
    meta = {
        "model_cfg": model.to_dict(),
        "train_cfg": TrainConfig(learning_rate=5e-4, epochs=2).to_dict(),
        "init_from": None,
    }
    (out / "config.json").write_text(json.dumps(meta))
    return out, model


def test_resume_keeps_the_runs_model_and_names_the_flags_that_disagree(
    dataset, saved_run, capsys, reached
):
    """`--resume --target velocity --message-steps 5` on a run of acceleration targets and 2
    steps is refused naming both flags and the run's values (it was silently dropped); the same
    flags at the run's values are accepted; config.json stays as it was."""
    out, model = saved_run
    config = (out / "config.json").read_bytes()
    argv = [dataset, "-o", out, "--resume"]
    code, err = _train(capsys, *argv, "--target", "velocity", "--message-steps", "5")
    assert code == 2 and "Traceback" not in err
    assert "--target velocity (the run's: --target acceleration)" in err
    assert "--message-steps 5 (the run's: --message-steps 2)" in err
    assert (out / "config.json").read_bytes() == config
    code, err = _train(capsys, *argv, "--target", "acceleration", "--model", "relational")
    assert code == 1 and "training was reached" in err
    assert reached["model"] == model and reached["train"].learning_rate == 5e-4
    assert reached["train"].epochs == 2
    code, err = _train(capsys, *argv, "--epochs", "3", "--keep-checkpoints", "1")
    assert (reached["train"].epochs, reached["train"].keep_checkpoints) == (3, 1)


@pytest.mark.parametrize(
    "argv, named",
    [
        (["--small"], "--small (widths 32)"),
        (["--model", "propnet"], "--model propnet (the run's: --model relational)"),
        (["--rest-strain"], "--rest-strain (the run's: --no-rest-strain)"),
        (["--effect", "32"], "--effect 32 (the run's: --effect 64)"),
        (["--matmul-dtype", "bfloat16"], "--matmul-dtype bfloat16"),
    ],
)
def test_resume_refuses_each_model_flag_that_disagrees(dataset, saved_run, capsys, argv, named):
    out, _ = saved_run
    code, err = _train(capsys, dataset, "-o", out, "--resume", *argv)
    assert code == 2 and named in err and "another output folder" in err


def test_resume_refuses_training_flags_that_disagree_before_any_checkpoint(
    dataset, saved_run, capsys, reached
):
    """With only a config.json (no checkpoint yet, so the library has nothing to compare), a
    training flag that disagrees with the run's is refused naming the flag and the run's value
    (it used to replace the run's setting); at the run's value, or a flag that may change
    (--epochs), it is accepted."""
    out, _ = saved_run
    config = (out / "config.json").read_bytes()
    argv = [dataset, "-o", out, "--resume"]
    code, err = _train(capsys, *argv, "--lr", "0.01", "--seed", "3")
    assert code == 2 and "Traceback" not in err
    assert "--lr 0.01 (the run's: --lr 0.0005)" in err and "--seed 3 (the run's: --seed 0)" in err
    assert (out / "config.json").read_bytes() == config
    code, err = _train(capsys, *argv, "--lr", "5e-4", "--epochs", "4")
    assert code == 1 and "training was reached" in err
    assert (reached["train"].learning_rate, reached["train"].epochs) == (5e-4, 4)


def test_resume_keeps_the_runs_start(dataset, saved_run, tmp_path, capsys, reached):
    """`--init-from` on resume must name the run it was fine-tuned from: a run that was not is
    refused (the flag was silently dropped); `--resume` in a folder with no run says it starts
    a new one."""
    out, _ = saved_run
    other = tmp_path / "other"
    code, err = _train(capsys, dataset, "-o", out, "--resume", "--init-from", other)
    assert code == 2 and "was not fine-tuned" in err and "--init-from" in err
    code, err = _train(capsys, dataset, "-o", tmp_path / "new", "--resume", "--small")
    assert code == 1 and "holds no run to resume" in err and "training was reached" in err
    assert reached["model"].effect == 32


def test_resume_of_a_fine_tuned_run_keeps_its_start(dataset, tmp_path, capsys, reached):
    """A run fine-tuned from A and resumed before its first checkpoint starts from A again with
    --init-from left out (--small agreeing with the run's widths); --init-from naming another
    run is refused."""
    from deformjax.dynamics import ModelConfig, TrainConfig

    out, first = tmp_path / "run", tmp_path / "first"
    out.mkdir()
    meta = {
        "model_cfg": ModelConfig.small("propnet").to_dict(),
        "train_cfg": TrainConfig().to_dict(),
        "init_from": {"out_dir": str(first), "train_cfg": TrainConfig().to_dict()},
    }
    (out / "config.json").write_text(json.dumps(meta))
    code, err = _train(capsys, dataset, "-o", out, "--resume", "--small")
    assert code == 1 and f"model folder {first} does not exist" in err  # it loads A's model
    code, err = _train(capsys, dataset, "-o", out, "--resume", "--init-from", tmp_path / "b")
    assert code == 2 and f"was fine-tuned from {str(first)!r}" in err


def test_resume_refuses_another_datasets_trajectories(dataset, saved_run, capsys, reached):
    """A run resumes on the trajectories it was trained on (by content, as config.json records
    them): another dataset's are refused naming both, the run's own accepted."""
    from deformjax.dynamics import load_dataset
    from deformjax.dynamics.data import trajectory_digest

    out, _ = saved_run
    meta = json.loads((out / "config.json").read_text())
    own = [trajectory_digest(t) for t in load_dataset(dataset).trajectories]
    (out / "config.json").write_text(json.dumps({**meta, "trajectory_digests": own[::-1]}))
    code, err = _train(capsys, dataset, "-o", out, "--resume")
    assert code == 2 and "was trained on other trajectories" in err and "ds.npz" in err
    (out / "config.json").write_text(json.dumps({**meta, "trajectory_digests": own}))
    code, err = _train(capsys, dataset, "-o", out, "--resume")
    assert code == 1 and "training was reached" in err


@pytest.mark.parametrize(
    "key, other, named",
    [
        (
            "graph_cfg",
            lambda ds: {**ds.graph_cfg.to_dict(), "contact_radius": 0.05},
            ["other graph settings", "contact_radius: the run's 0.05", "--contact-radius 0.05"],
        ),
        (
            "graph_cfg",
            lambda ds: {**ds.graph_cfg.to_dict(), "savgol_window": 7, "history": 3},
            ["savgol_window: the run's 7, now 9", "--savgol-window 7 --history 3"],
        ),
        (
            "split",
            lambda ds: {"train": [0], "val": [1, 2], "test": []},
            ["another split", "the run's {'train': [0], 'val': [1, 2], 'test': []}"],
        ),
    ],
)
def test_resume_refuses_another_datasets_graph_or_split_before_any_checkpoint(
    dataset, saved_run, capsys, reached, key, other, named
):
    """With only a config.json (no checkpoint yet), a dataset built with other graph settings
    (the same tracks, other contact edges or velocities) or split otherwise is refused as the
    library refuses it once a checkpoint exists: one `train:` line naming what differs, the run's
    value and the dataset, config.json untouched; the dataset's own values are accepted."""
    from deformjax.dynamics import load_dataset

    out, _ = saved_run
    ds = load_dataset(dataset)
    meta = json.loads((out / "config.json").read_text())
    (out / "config.json").write_text(json.dumps({**meta, key: other(ds)}))
    config = (out / "config.json").read_bytes()
    code, err = _train(capsys, dataset, "-o", out, "--resume")
    assert code == 2 and "Traceback" not in err and str(dataset) in err
    assert err.startswith("train: ") and len(err.strip().splitlines()) == 1
    assert all(n in err for n in named), err
    assert (out / "config.json").read_bytes() == config
    own = ds.graph_cfg.to_dict() if key == "graph_cfg" else ds.split
    (out / "config.json").write_text(json.dumps({**meta, key: own}))
    code, err = _train(capsys, dataset, "-o", out, "--resume")
    assert code == 1 and "training was reached" in err


def test_rigid_noise_share_reaches_the_train_config(dataset, tmp_path, capsys, reached):
    """`--rigid-noise-share` sets its TrainConfig field, 0 and 1 included; outside [0, 1] it is
    argparse's usage error naming the interval."""
    argv = [dataset, "-o", tmp_path / "run", "--model", "relational", "--velocity-noise-rel", "0.1"]
    for share in ("0", "0.5", "1"):
        code, err = _train(capsys, *argv, "--rigid-noise-share", share)
        assert code == 1 and "training was reached" in err
        assert reached["train"].rigid_noise_share == float(share)
    with pytest.raises(SystemExit) as exit_:
        _train(capsys, *argv, "--rigid-noise-share", "1.5")
    assert exit_.value.code == 2 and "must lie in [0, 1]" in capsys.readouterr().err


@pytest.mark.parametrize(
    "name, text, message",
    [
        ("config.json", '{"my": "settings"}', "config.json is not the settings of a"),
        ("config.json", "[1, 2]", "config.json is not the settings of a"),
        ("config.json", '{"cut', "config.json is not readable JSON"),
        ("history.png", "my plot", "holds history.png but no run's config.json"),
    ],
)
@pytest.mark.parametrize("resume", [False, True])
def test_train_replaces_no_file_of_a_folder_that_holds_no_run(
    dataset, tmp_path, capsys, reached, name, text, message, resume
):
    """-o naming a folder of the user's own files: a config.json that is not a run's (or a
    history file beside no run's config.json) would be replaced by the run's, so training is
    refused (exit 2) with the file as it was, --resume or not; no traceback."""
    out = tmp_path / "mine"
    out.mkdir()
    (out / name).write_text(text)
    code, err = _train(capsys, dataset, "-o", out, "--small", *(["--resume"] if resume else []))
    assert code == 2 and message in err and "choose another output folder" in err
    assert "Traceback" not in err
    assert (out / name).read_text() == text and not reached
    assert sorted(p.name for p in out.iterdir()) == [name]


def test_fine_tuning_another_model_names_only_the_settings_that_differ():
    """`train --init-from` of a run of another model: the refusal lists the settings that differ,
    each beside this run's, not two whole configurations."""
    from deformjax.dynamics import ModelConfig, TrainConfig, train_start

    src = types.SimpleNamespace(model_cfg=ModelConfig.small("propnet"))
    with pytest.raises(ValueError, match="init_from is a model") as err:
        train_start.fine_tuned(src, ModelConfig.small("in"), TrainConfig())
    message = str(err.value)
    assert "kind 'propnet' (this run: 'in')" in message
    assert "propagation_steps 2 (this run: 1)" in message
    assert "node_encoder" not in message and "decoder_hidden" not in message

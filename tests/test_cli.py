import json

import pytest

from deformjax import cli


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main([command, "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: deformjax {command}")


def test_top_level_help_lists_commands(capsys):
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    for command in cli.COMMANDS:
        assert command in out


def test_unknown_command_is_an_error(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["no-such-command"])
    assert exit_info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_reproduce_stabiliser_flags_reach_the_gng_and_training_configs():
    import argparse

    from deformjax import gng
    from deformjax.commands import reproduce
    from deformjax.dynamics import TrainConfig

    parser = argparse.ArgumentParser()
    reproduce.add_arguments(parser)
    plain = reproduce.preset_from_args(parser.parse_args(["--preset", "tiny"]))
    assert (
        plain.gng_overrides == () and plain.train_overrides == ()
    )  # the thesis' settings by default
    p = reproduce.preset_from_args(
        parser.parse_args(
            [
                "--preset",
                "tiny",
                "--settle-iters",
                "100",
                "--normalisation",
                "standard",
                "--velocity-noise",
                "1e-3",
                "--multi-step",
                "4",
                "--lr",
                "1e-4",
                "--select-by",
                "val_horizon",
            ]
        )
    )
    assert gng.Config.thesis("bcgng", **dict(p.gng_overrides)).settle_iters == 100
    cfg = TrainConfig(**dict(p.train_overrides))
    assert (
        cfg.normalisation,
        cfg.velocity_noise_mps,
        cfg.multi_step,
        cfg.learning_rate,
        cfg.select_by,
    ) == ("standard", 1e-3, 4, 1e-4, "val_horizon")
    assert p.to_dict()["train_overrides"] == {
        "learning_rate": 1e-4,
        "multi_step": 4,
        "normalisation": "standard",
        "select_by": "val_horizon",
        "velocity_noise_mps": 1e-3,
    }


def test_reproduce_velocity_noise_replaces_a_presets_relative_noise(monkeypatch):
    """``reproduce --velocity-noise`` sets the noise in m/s for every model: a preset's relative
    noise (``velocity_noise_rel``) goes, else the two would clash in ``TrainConfig``."""
    import argparse
    import dataclasses

    from deformjax.commands import reproduce
    from deformjax.dynamics import TrainConfig
    from deformjax.pipeline import presets

    rel = (("relational", (("velocity_noise_rel", 0.1), ("epochs", 3))),)
    tiny = dataclasses.replace(  # the relational model alone: IN / PropNet refuse a relative noise
        presets.PRESETS["tiny"],
        models=("relational",),
        train_by_model=rel,
        train_overrides=(("velocity_noise_rel", 0.2),),
    )
    monkeypatch.setitem(presets.PRESETS, "tiny", tiny)
    parser = argparse.ArgumentParser()
    reproduce.add_arguments(parser)
    kept = reproduce.preset_from_args(parser.parse_args(["--preset", "tiny"]))
    assert dict(kept.train_by_model)["relational"] == rel[0][1]
    assert kept.train_overrides == (("velocity_noise_rel", 0.2),)
    p = reproduce.preset_from_args(
        parser.parse_args(["--preset", "tiny", "--velocity-noise", "1e-3"])
    )
    fields = {**dict(p.train_overrides), **dict(dict(p.train_by_model)["relational"])}
    assert fields == {"velocity_noise_mps": 1e-3, "epochs": 3}
    assert TrainConfig(**fields).velocity_noise_rel == 0.0


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A small model trained 1 epoch, then resumed to 2 with only the dataset, -o and --resume."""
    from deformjax.dynamics import data as D

    tmp_path = tmp_path_factory.mktemp("train")
    ds = tmp_path / "ds.npz"
    D.save_dataset(
        ds,
        D.build_dataset(
            [D.demo_tracks(seed=s, frames=24, num_nodes=6, capacity=8) for s in range(3)],
            split={"train": [0, 1], "val": [2], "test": []},
        ),
    )
    out = tmp_path / "run"
    common = [str(ds), "-o", str(out), "--no-progress"]
    assert (
        cli.main(
            ["train", *common, "--small", "--epochs", "1", "--lr", "5e-4", "--batch-size", "4"]
        )
        == 0
    )
    assert cli.main(["train", *common, "--resume", "--epochs", "2"]) == 0
    return ds, out


def test_train_resume_takes_the_runs_own_settings(trained_run, capsys):
    """`train --resume` needs only the dataset and -o: the flags left out are the run's own (here a
    small model, lr 5e-4, batch 4); a flag that disagrees with the run is refused, naming it."""
    ds, out = trained_run
    common = [str(ds), "-o", str(out), "--no-progress"]
    config = json.loads((out / "config.json").read_text())
    assert config["train_cfg"]["learning_rate"] == 5e-4 and config["train_cfg"]["batch_size"] == 4
    assert config["model_cfg"]["effect"] == 32  # the small model's sizes
    assert [h["epoch"] for h in json.loads((out / "history.json").read_text())] == [1, 2]
    capsys.readouterr()
    assert cli.main(["train", *common, "--resume", "--epochs", "3", "--lr", "1e-2"]) == 2
    assert "--lr 0.01 (the run's: --lr 0.0005)" in capsys.readouterr().err


def test_train_resume_never_shortens_a_run_and_says_when_it_has_nothing_to_do(trained_run, capsys):
    """`--resume --epochs 1` on a 2-epoch run is refused with config.json untouched; `--resume`
    on a finished run trains nothing and says so."""
    ds, out = trained_run
    common = ["train", str(ds), "-o", str(out), "--no-progress", "--resume"]
    config = (out / "config.json").read_bytes()
    capsys.readouterr()
    assert cli.main([*common, "--epochs", "1"]) == 1
    assert "has trained 2 epochs" in capsys.readouterr().err
    assert (out / "config.json").read_bytes() == config
    assert cli.main(common) == 0
    assert "nothing to do" in capsys.readouterr().err
    assert (out / "config.json").read_bytes() == config
    # the same folder without --resume: a usage error before any work, the run untouched
    assert cli.main(common[:-1]) == 2
    assert "already holds a run's checkpoints: pass --resume" in capsys.readouterr().err
    assert (out / "config.json").read_bytes() == config
    assert [h["epoch"] for h in json.loads((out / "history.json").read_text())] == [1, 2]


def test_rollout_needs_force_to_replace_its_results(trained_run, capsys, monkeypatch):
    """A second rollout into the same folder is refused (the first's rollout.json stays); with
    --force it goes on to the rollouts (stubbed here: the check is what is tested)."""
    import deformjax.dynamics as dynamics

    ds, run = trained_run
    out = run / "roll"
    out.mkdir()
    (out / "rollout.json").write_text("[]")
    args = ["rollout", str(run), "--dataset", str(ds), "--split", "val", "-o", str(out)]
    assert cli.main(args) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "rollout.json").read_text() == "[]"

    def stub(*a, **k):
        raise ValueError("the rollout was reached")

    monkeypatch.setattr(dynamics, "rollout", stub)
    assert cli.main([*args, "--force"]) == 1
    assert "the rollout was reached" in capsys.readouterr().err


def test_rollout_rest_calibration_reaches_the_model_and_the_thesis_models_refuse_it(
    trained_run, capsys, monkeypatch
):
    """On a relational model saved calibrated, `--no-rest-calibration` hands the rollout its
    config with the field off and no flag keeps it on (the rollout stubbed: what reaches it is
    what is tested); `--rest-calibration` on the run's PropNet is a usage error naming the flag.
    """
    import dataclasses

    import deformjax.dynamics as dynamics
    from deformjax.dynamics import ModelConfig

    ds, run = trained_run
    seen = {}

    def stub(model_cfg, *a, **k):
        seen["cfg"] = model_cfg
        raise ValueError("the rollout was reached")

    monkeypatch.setattr(dynamics, "rollout", stub)
    out = ["-o", str(run.parent / "roll_cal"), "--force"]
    args = ["rollout", str(run), "--dataset", str(ds), "--split", "val", *out]
    capsys.readouterr()
    assert cli.main([*args, "--rest-calibration"]) == 2
    err = capsys.readouterr().err
    assert "--rest-calibration" in err and "propnet" in err and "Traceback" not in err
    assert not seen
    real_load = dynamics.load_model

    def relational(*a, **k):  # the run's model, its config the relational model's, calibrated
        model = real_load(*a, **k)
        cfg = ModelConfig.small("relational", rest_calibration=True)
        return dataclasses.replace(model, model_cfg=cfg)

    monkeypatch.setattr(dynamics, "load_model", relational)
    assert cli.main([*args, "--no-rest-calibration"]) == 1
    assert seen.pop("cfg").rest_calibration is False
    assert cli.main(args) == 1
    assert seen.pop("cfg").rest_calibration is True


def test_rollout_knows_a_training_trajectory_under_another_name(trained_run, capsys, monkeypatch):
    """The run records each trajectory's content digest: a track file holding a training
    trajectory is named as one whatever the file is called; another trajectory is not."""
    import deformjax.dynamics as dynamics
    from deformjax.dynamics import data as D
    from deformjax.tracks import save_tracks

    ds, run = trained_run
    renamed, unseen = run.parent / "renamed.npz", run.parent / "unseen.npz"
    save_tracks(renamed, D.demo_tracks(seed=0, frames=24, num_nodes=6, capacity=8))  # train [0]
    save_tracks(unseen, D.demo_tracks(seed=7, frames=24, num_nodes=6, capacity=8))

    def stub(*a, **k):
        raise ValueError("the rollout was reached")

    monkeypatch.setattr(dynamics, "rollout", stub)
    capsys.readouterr()
    out = ["-o", str(run.parent / "roll_tracks"), "--force"]
    assert cli.main(["rollout", str(run), "--tracks", str(renamed), str(unseen), *out]) == 1
    notes = [line for line in capsys.readouterr().err.splitlines() if "note:" in line]
    assert len(notes) == 1 and "renamed.npz was a training/validation trajectory" in notes[0]
    # the same file twice (here once through another path) would be scored twice: refused
    again = str(run.parent / ".." / run.parent.name / "unseen.npz")
    assert cli.main(["rollout", str(run), "--tracks", str(unseen), again, *out]) == 2
    assert "more than once" in capsys.readouterr().err


def test_train_schedule_flags_reach_the_config_and_the_thesis_models_refuse_them(
    trained_run, tmp_path, capsys
):
    """`--lr-schedule / --warmup-steps / --final-lr-fraction / --weight-decay` set the TrainConfig
    fields of the same names; IN / PropNet (constant rate + plateau, the thesis') refuse a
    schedule with a message and write nothing."""
    from deformjax.commands import train as train_cmd
    from deformjax.dynamics import TrainConfig

    ds, _ = trained_run
    out = tmp_path / "run"
    flags = ["--lr-schedule", "cosine", "--warmup-steps", "5", "--final-lr-fraction", "0.1"]
    flags += ["--weight-decay", "1e-4"]
    args = cli.build_parser().parse_args(["train", str(ds), "-o", str(out), *flags])
    cfg = TrainConfig(**train_cmd._train_fields(args, None, TrainConfig))
    assert (cfg.lr_schedule, cfg.warmup_steps, cfg.final_lr_fraction, cfg.weight_decay) == (
        "cosine",
        5,
        0.1,
        1e-4,
    )
    capsys.readouterr()
    assert cli.main(["train", str(ds), "-o", str(out), "--no-progress", "--small", *flags]) == 1
    assert "is for the relational model" in capsys.readouterr().err
    assert not out.exists() or not (out / "config.json").exists()


# the relational model's training options, one non-default setting of each (as flags)
RELATIONAL_OPTION_FLAGS = {
    "velocity_noise_rel": ["--velocity-noise-rel", "0.1"],
    "rigid_noise_share": ["--velocity-noise", "0.001", "--rigid-noise-share", "0.5"],
    "lr_schedule": ["--lr-schedule", "exponential"],
    "warmup_steps": ["--warmup-steps", "10"],
    "final_lr_fraction": ["--final-lr-fraction", "0.5"],
    "contact_fraction": ["--contact-fraction", "0.5"],
    "contact_rule": ["--contact-rule", "touching"],
    "multi_step_epochs": ["--multi-step", "2", "--multi-step-epochs", "1"],
    "rotation_augment_deg": ["--rotation-augment-deg", "10"],
    "mirror_augment": ["--mirror-augment"],
    "rotation_scale": ["--rotation-scale", "data"],
}


def test_every_training_option_has_a_train_flag():
    """Each TrainConfig field is set by one `deformjax train` flag (none is out of the CLI's
    reach), and the relational model's options are the ones IN / PropNet refuse."""
    import dataclasses

    from deformjax.commands import train as train_cmd
    from deformjax.dynamics import TrainConfig
    from deformjax.dynamics.train_config import RELATIONAL_ONLY

    fields = sorted(f.name for f in dataclasses.fields(TrainConfig))
    assert sorted(train_cmd._FIELDS.values()) == fields
    args = cli.build_parser().parse_args(["train", "ds.npz", "-o", "out"])
    assert all(getattr(args, flag) is None for flag in train_cmd._FIELDS)  # left out: None
    assert sorted(RELATIONAL_OPTION_FLAGS) == sorted(RELATIONAL_ONLY)


def test_train_flags_reach_the_relational_models_config(trained_run, tmp_path, capsys, monkeypatch):
    """Every flag the earlier tests leave out lands in the TrainConfig field it names (training
    stubbed: the wiring is what is tested); a value out of range is argparse's usage error."""
    import deformjax.dynamics as dynamics

    ds, _ = trained_run
    seen = {}

    def stub(dataset, model_cfg, train_cfg, out_dir, **kw):
        seen["model"], seen["train"] = model_cfg, train_cfg
        raise ValueError("training was reached")

    monkeypatch.setattr(dynamics, "train", stub)
    flags = ["--contact-fraction", "0.4", "--contact-rule", "touching", "--multi-step", "3"]
    flags += ["--multi-step-epochs", "2", "--epochs", "4", "--rotation-augment-deg", "30"]
    flags += ["--mirror-augment", "--rotation-scale", "data", "--adam-b1", "0.8"]
    flags += ["--adam-b2", "0.99", "--plateau-factor", "0.5", "--plateau-patience", "2"]
    flags += ["--plateau-threshold", "0.01", "--steps-per-call", "8", "--eval-batch-size", "16"]
    flags += ["--data-parallel", "1", "--keep-checkpoints", "2"]
    out = ["train", str(ds), "-o", str(tmp_path / "run"), "--model", "relational", "--small"]
    capsys.readouterr()
    assert cli.main([*out, *flags]) == 1
    assert "training was reached" in capsys.readouterr().err
    cfg = seen["train"]
    assert seen["model"].kind == "relational"
    assert (
        cfg.contact_fraction, cfg.contact_rule, cfg.multi_step, cfg.multi_step_epochs, cfg.epochs,
        cfg.rotation_augment_deg, cfg.mirror_augment, cfg.rotation_scale,
    ) == (0.4, "touching", 3, 2, 4, 30.0, True, "data")  # fmt: skip
    assert (cfg.adam_b1, cfg.adam_b2, cfg.plateau_factor, cfg.plateau_patience) == (
        0.8, 0.99, 0.5, 2,
    )  # fmt: skip
    assert (
        cfg.plateau_threshold, cfg.steps_per_call, cfg.eval_batch_size, cfg.data_parallel,
        cfg.keep_checkpoints,
    ) == (0.01, 8, 16, 1, 2)  # fmt: skip
    with pytest.raises(SystemExit) as exit_info:
        cli.main([*out, "--contact-fraction", "1.5"])
    assert exit_info.value.code == 2
    assert "--contact-fraction: must lie in (0, 1)" in capsys.readouterr().err


@pytest.mark.parametrize("field", sorted(RELATIONAL_OPTION_FLAGS))
def test_train_thesis_models_refuse_the_relational_options(trained_run, tmp_path, capsys, field):
    """IN refuses each relational option with the library's message (exit 1, no traceback) and
    writes nothing."""
    ds, _ = trained_run
    out = tmp_path / "run"
    args = ["train", str(ds), "-o", str(out), "--no-progress", "--small", "--model", "in"]
    capsys.readouterr()
    assert cli.main([*args, *RELATIONAL_OPTION_FLAGS[field]]) == 1
    err = capsys.readouterr().err
    assert err.startswith("train: ") and "for the relational model" in err and field in err
    assert "Traceback" not in err
    assert not (out / "config.json").exists()


def test_reproduce_models_and_methods_select_what_runs(capsys):
    import argparse

    from deformjax.commands import reproduce

    parser = argparse.ArgumentParser()
    reproduce.add_arguments(parser)
    plain = reproduce.preset_from_args(parser.parse_args(["--preset", "quick"]))
    assert plain.models == ("in", "propnet", "relational")
    assert plain.methods == ("gng", "cgng", "bcgng")
    p = reproduce.preset_from_args(
        parser.parse_args(
            ["--preset", "thesis", "--models", "relational", "--methods", "bcgng", "cgng"]
        )
    )
    assert p.models == ("relational",) and p.methods == ("bcgng", "cgng")
    with pytest.raises(SystemExit) as exit_info:
        parser.parse_args(["--models", "gns"])
    assert exit_info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_rollout_names_a_missing_model_folder_and_a_damaged_config(trained_run, tmp_path, capsys):
    """A model folder that does not exist is said to be missing (not "no checkpoints/"); a run's
    config.json cut short or gone is named with what to do, exit 1 and no traceback."""
    import shutil

    ds, run = trained_run
    args = ["--dataset", str(ds), "--split", "val", "-o", str(tmp_path / "roll")]
    capsys.readouterr()
    assert cli.main(["rollout", str(tmp_path / "nomodel"), *args]) == 1
    assert f"model folder {tmp_path / 'nomodel'} does not exist" in capsys.readouterr().err
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    config = (copy / "config.json").read_text()
    for damage in (config[: len(config) // 2], "[]", None):
        if damage is None:
            (copy / "config.json").unlink()
        else:
            (copy / "config.json").write_text(damage)
        assert cli.main(["rollout", str(copy), *args]) == 1
        err = capsys.readouterr().err
        assert f"{copy / 'config.json'} is not a readable run config" in err
        assert "Traceback" not in err
    assert not (tmp_path / "roll").exists()


def test_rollout_says_when_the_dataset_was_built_with_other_graph_settings(
    trained_run, tmp_path, capsys, monkeypatch
):
    """A dataset whose graph settings differ from the model's (here the contact radius) is rolled
    out with the model's, and the command says which differ."""
    import dataclasses

    import deformjax.dynamics as dynamics

    ds_path, run = trained_run
    ds = dynamics.load_dataset(ds_path)
    cfg = ds.graph_cfg
    other = dataclasses.replace(ds, graph_cfg=dataclasses.replace(cfg, contact_radius=0.05))
    moved = tmp_path / "other_radius.npz"
    dynamics.save_dataset(moved, other)

    def stub(*a, **k):
        raise ValueError("the rollout was reached")

    monkeypatch.setattr(dynamics, "rollout", stub)
    capsys.readouterr()
    argv = ["rollout", str(run), "--dataset", str(moved), "--split", "train"]
    argv += ["-o", str(tmp_path / "ro")]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert f"contact_radius {cfg.contact_radius} (dataset 0.05)" in err
    assert "the rollout was reached" in err

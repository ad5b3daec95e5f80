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


def test_train_resume_takes_the_runs_own_settings(tmp_path, capsys):
    """`train --resume` needs only the dataset and -o: the flags left out are the run's own (here a
    small model, lr 5e-4, batch 4); a flag that disagrees with the run is refused, naming it."""
    from deformjax.dynamics import data as D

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
    config = json.loads((out / "config.json").read_text())
    assert config["train_cfg"]["learning_rate"] == 5e-4 and config["train_cfg"]["batch_size"] == 4
    assert config["model_cfg"]["effect"] == 32  # the small model's sizes
    assert [h["epoch"] for h in json.loads((out / "history.json").read_text())] == [1, 2]
    capsys.readouterr()
    assert cli.main(["train", *common, "--resume", "--epochs", "3", "--lr", "1e-2"]) == 1
    assert "learning_rate: 0.0005 -> 0.01" in capsys.readouterr().err

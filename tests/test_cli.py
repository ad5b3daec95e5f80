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
    assert plain.gng_overrides == () and plain.train_overrides == ()      # the thesis' settings by default
    p = reproduce.preset_from_args(parser.parse_args(
        ["--preset", "tiny", "--settle-iters", "100", "--normalisation", "standard", "--velocity-noise", "1e-3",
         "--multi-step", "4", "--lr", "1e-4", "--select-by", "val_horizon"]))
    assert gng.Config.thesis("bcgng", **dict(p.gng_overrides)).settle_iters == 100
    cfg = TrainConfig(**dict(p.train_overrides))
    assert (cfg.normalisation, cfg.velocity_noise_mps, cfg.multi_step, cfg.learning_rate, cfg.select_by) == (
        "standard", 1e-3, 4, 1e-4, "val_horizon")
    assert p.to_dict()["train_overrides"] == {"learning_rate": 1e-4, "multi_step": 4, "normalisation": "standard",
                                              "select_by": "val_horizon", "velocity_noise_mps": 1e-3}

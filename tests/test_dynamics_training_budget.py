"""A training budget per model: the learning-rate schedule beyond the thesis
(``train_config.lr_multipliers``), the presets' per-model training fields
(``Preset.train_by_model``) and the loss-curve figure drawn once per run."""

import json

import numpy as np
import pytest

from deformjax import dynamics
from deformjax.dynamics import checkpoints
from deformjax.dynamics.train_config import TrainConfig, lr_multipliers
from deformjax.pipeline.presets import PRESETS, get_preset

# float32 multipliers from optax against a float64 formula: a few float32 ulps of 1
TOL = 1e-6


def _cosine_reference(total, warmup, final):
    """Linear warm-up from 0 over ``warmup`` steps, then half a cosine from 1 down to ``final``
    at the last step, written out (Loshchilov & Hutter's SGDR shape, one cycle)."""
    t = np.arange(total, dtype=np.float64)
    decay = total - 1 - warmup
    cos = final + (1 - final) * 0.5 * (1 + np.cos(np.pi * (t - warmup) / decay))
    return np.where(t < warmup, t / max(warmup, 1), cos)


def _exponential_reference(total, warmup, final):
    t = np.arange(total, dtype=np.float64)
    decay = total - 1 - warmup
    return np.where(t < warmup, t / max(warmup, 1), final ** ((t - warmup) / decay))


@pytest.mark.parametrize("total,warmup", [(200, 0), (200, 20), (37, 5)])
def test_schedules_match_their_formulas(total, warmup):
    for kind, reference in (("cosine", _cosine_reference), ("exponential", _exponential_reference)):
        cfg = TrainConfig(lr_schedule=kind, warmup_steps=warmup, final_lr_fraction=0.02)
        m = lr_multipliers(cfg, total)
        assert m.shape == (total,) and m.dtype == np.float32
        np.testing.assert_allclose(m, reference(total, warmup, 0.02), rtol=0, atol=TOL)
        assert m.max() == pytest.approx(1.0, abs=TOL)
        assert m[-1] == pytest.approx(0.02, abs=TOL)
        assert np.all(np.diff(m[warmup:]) <= TOL)  # never rises after the warm-up
    np.testing.assert_array_equal(lr_multipliers(TrainConfig(), total), np.ones(total))


def test_schedule_settings_are_checked():
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(lr_schedule="linear")
    with pytest.raises(ValueError, match="final_lr_fraction"):
        TrainConfig(lr_schedule="cosine", final_lr_fraction=0.0)
    with pytest.raises(ValueError, match="warmup_steps"):
        TrainConfig(warmup_steps=-1)
    cfg = TrainConfig(lr_schedule="exponential", warmup_steps=7, final_lr_fraction=0.1)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    old = {k: v for k, v in cfg.to_dict().items() if k not in ("lr_schedule", "warmup_steps")}
    assert TrainConfig.from_dict(old).lr_schedule == "constant"  # a run saved before the field


def test_thesis_models_refuse_a_schedule(tmp_path):
    ds = dynamics.build_dataset(
        [dynamics.demo_tracks(seed=s, frames=12, num_nodes=8, capacity=10) for s in range(3)],
        split={"train": [0], "val": [1], "test": [2]},
    )
    with pytest.raises(ValueError, match="relational model"):
        dynamics.train(
            ds,
            dynamics.ModelConfig.small("propnet"),
            TrainConfig(epochs=1, lr_schedule="cosine"),
            tmp_path / "run",
            progress=False,
        )
    assert not (tmp_path / "run").exists()


def test_per_model_training_fields():
    quick = PRESETS["quick"]
    rel, thesis_models = quick.train_fields("relational"), quick.train_fields("propnet")
    # the thesis' models keep the preset's epochs and the thesis' constant rate
    assert thesis_models["epochs"] == quick.epochs and "lr_schedule" not in thesis_models
    assert quick.train_fields("in") == thesis_models
    assert rel["epochs"] > quick.epochs and rel["lr_schedule"] != "constant"
    TrainConfig(**rel), TrainConfig(**thesis_models)  # both are valid configurations
    tiny = PRESETS["tiny"]
    assert tiny.train_by_model == ()
    assert tiny.train_fields("relational") == tiny.train_fields("propnet")
    # the thesis preset: IN / PropNet at Section 4.4's settings, the relational model its recipe
    thesis = PRESETS["thesis"]
    for model in ("in", "propnet"):
        fields = thesis.train_fields(model)
        assert (fields["epochs"], fields["batch_size"]) == (20, 1) and "lr_schedule" not in fields
    rel_thesis = thesis.train_fields("relational")
    assert rel_thesis["lr_schedule"] == "cosine" and rel_thesis["batch_size"] == 8
    # slower trajectories than the quick preset's: the noise relative to the data's motion
    assert "velocity_noise_mps" not in rel_thesis and 0 < rel_thesis["velocity_noise_rel"] < 1
    TrainConfig(**rel_thesis)
    # a noise given for every model, in either unit, is replaced by the model's own
    over = get_preset("thesis", train_overrides=(("velocity_noise_mps", 0.002),))
    assert over.train_fields("relational")["velocity_noise_rel"] == rel_thesis["velocity_noise_rel"]
    assert "velocity_noise_mps" not in over.train_fields("relational")
    assert over.train_fields("in")["velocity_noise_mps"] == 0.002
    TrainConfig(**over.train_fields("relational"))
    # the command line's overrides reach every model; the per-model fields win for their model
    over = get_preset("quick", epochs=2, train_overrides=(("velocity_noise_mps", 0.005),))
    assert over.train_fields("in")["epochs"] == 2
    assert over.train_fields("in")["velocity_noise_mps"] == 0.005
    assert over.train_fields("relational")["epochs"] == rel["epochs"]
    # a run's preset.json reads back as the same preset
    settings = json.loads(json.dumps(quick.to_dict()))
    again = get_preset(**settings)
    assert again.train_fields("relational") == rel
    with pytest.raises(ValueError, match="train_by_model"):
        get_preset("quick", train_by_model=(("gnn", (("epochs", 3),)),))


def test_reproduce_flags_set_every_models_training():
    import argparse

    from deformjax.commands import reproduce

    parser = argparse.ArgumentParser()
    reproduce.add_arguments(parser)
    rel = PRESETS["quick"].train_fields("relational")
    same = reproduce.preset_from_args(parser.parse_args(["--preset", "quick"]))
    assert same.train_fields("relational") == rel
    given = parser.parse_args(["--preset", "quick", "--epochs", "3", "--velocity-noise", "0.002"])
    p = reproduce.preset_from_args(given)
    for model in ("in", "propnet", "relational"):
        assert p.train_fields(model)["epochs"] == 3
        assert p.train_fields(model)["velocity_noise_mps"] == 0.002
    # the relational model keeps the budget fields the command line did not set
    assert p.train_fields("relational")["lr_schedule"] == rel["lr_schedule"]


def test_history_figure_only_when_asked(tmp_path):
    record = {"train_mse": 1.0, "val_mse": 2.0, "train_mse_phys": 1e-6, "val_mse_phys": 2e-6}
    checkpoints.write_history(str(tmp_path), [record], figure=False)
    assert json.loads((tmp_path / "history.json").read_text()) == [record]
    assert not (tmp_path / "history.png").exists()
    checkpoints.write_history(str(tmp_path), [record, record])
    assert (tmp_path / "history.png").stat().st_size > 0


def test_command_line_epochs_cap_a_presets_unrolled_epochs(monkeypatch):
    """The thesis preset's relational model trains its last 5 epochs on 3-step unrolls: `--epochs
    2` makes that its last 2 (not a TrainConfig error after the tracking), `--multi-step`
    unrolls every epoch, and a setting no model can train with is refused before any work."""
    import argparse

    from deformjax.commands import reproduce

    parser = argparse.ArgumentParser()
    reproduce.add_arguments(parser)
    thesis = PRESETS["thesis"].train_fields("relational")
    assert (thesis["multi_step"], thesis["multi_step_epochs"], thesis["epochs"]) == (3, 5, 30)

    def fields(*argv):
        p = reproduce.preset_from_args(parser.parse_args(["--preset", "thesis", *argv]))
        return p.train_fields("relational")

    short = fields("--epochs", "2")
    assert (short["epochs"], short["multi_step"], short["multi_step_epochs"]) == (2, 3, 2)
    long = fields("--epochs", "40")
    assert (long["epochs"], long["multi_step_epochs"]) == (40, 5)
    every = fields("--multi-step", "2")
    assert every["multi_step"] == 2 and "multi_step_epochs" not in every
    assert "multi_step_epochs" not in fields("--multi-step", "1")
    with pytest.raises(SystemExit):  # argparse: a usage error before any preset is built
        fields("--epochs", "0")
    # a preset whose settings no model can train with is refused before any work, naming it
    import dataclasses

    from deformjax.pipeline import presets

    bad = dataclasses.replace(presets.PRESETS["thesis"], train_overrides=(("multi_step", 0),))
    monkeypatch.setitem(presets.PRESETS, "thesis", bad)
    with pytest.raises(ValueError, match="the in model's training settings: TrainConfig"):
        fields()

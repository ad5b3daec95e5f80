"""``RealPreset.model_options``: ModelConfig fields the real preset leaves open, reaching the
model it trains (and the study's ``--variant``), refused where the preset sets the field."""

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from deformjax.dynamics.layout import GraphLayout
from deformjax.pipeline.real_dynamics import model_config, roll_out, train_config
from deformjax.pipeline.real_preset import RealPreset

LAYOUT = GraphLayout(20, 1, 2, 5, 29.0)  # 2-D, one pusher, the preset's history


def test_model_options_reach_the_model_as_a_replaced_field_would():
    preset = RealPreset(model_options=(("rest_strain", True), ("rest_displacement", True)))
    got = model_config(preset, LAYOUT)
    base = model_config(RealPreset(), LAYOUT)
    assert not base.rest_strain and not base.rest_displacement
    # what experiments/real_model_fields.py did: the preset's model with the fields replaced
    assert got == dataclasses.replace(base, rest_strain=True, rest_displacement=True)
    assert preset.to_dict()["model_options"] == (("rest_strain", True), ("rest_displacement", True))


@pytest.mark.parametrize(
    "options, match",
    [
        ((("effect", 64),), r"'effect' is set by the preset \(set RealPreset.latent\)"),
        ((("node_features", 9),), "comes from the dataset's layout"),
        ((("rest_stiffness", 1.0),), "'rest_stiffness' is not a ModelConfig field"),
        ((("rest_strain", True), ("rest_strain", False)), "names a field twice"),
    ],
)
def test_model_options_refused_clearly(options, match):
    with pytest.raises(ValueError, match=match):
        RealPreset(model_options=options)


def test_the_studys_variant_reaches_model_options():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import real_prediction_study as study

    name, fields = study.parse_variant("strain:rest_strain=true,scale_by=0.1,table=step")
    assert name == "strain"
    assert fields == {"scale_by": 0.1, "table": "step", "model_options": (("rest_strain", True),)}
    assert model_config(RealPreset(**fields), LAYOUT).rest_strain
    with pytest.raises(SystemExit, match="neither a RealPreset field"):
        study.parse_variant("bad:propagation_steps=4")
    # the folds' split is one for every variant: its own options, not a variant's field
    with pytest.raises(SystemExit, match="give it as --train-recordings"):
        study.parse_variant("split:train_recordings=plasticine_longside")
    assert study.parse_variant("slow:substeps=2")[1] == {"substeps": 2}


def test_a_rollout_only_calibration_trains_as_the_preset_and_rolls_out_calibrated(monkeypatch):
    """``rollout_rest_calibration=true`` is no preset field (the model trains as without it) and
    reaches ``roll_out``, which rolls the loaded model out with the field set (load and rollout
    stubbed: what reaches them is what is tested)."""
    import types

    from deformjax import dynamics

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import real_prediction_study as study

    _, fields = study.parse_variant("cal:rollout_rest_calibration=true,table=step")
    assert fields == {"rollout_rest_calibration": True, "table": "step"}
    assert set(study.ROLLOUT_ONLY).isdisjoint(f.name for f in dataclasses.fields(RealPreset))
    cfg = model_config(RealPreset(), LAYOUT)
    model = types.SimpleNamespace(model_cfg=cfg, params=None, normalisation=None, graph_cfg=None)
    seen = []

    def rollout(model_cfg, *a, **k):
        seen.append(model_cfg.rest_calibration)
        return types.SimpleNamespace(positions=np.zeros((2, 3, 2)))

    monkeypatch.setattr(dynamics, "load_model", lambda out: model)
    monkeypatch.setattr(dynamics, "rollout", rollout)
    ds = types.SimpleNamespace(trajectories=[None], split={"test": [0]})
    for override in (None, True, False):
        roll_out(ds, "unused", rest_calibration=override)
    assert seen == [cfg.rest_calibration, True, False]


def test_real_model_fields_appends_its_fields_to_every_variant():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import real_model_fields

    argv = ["--folds", "lopo", "--variant", "a:", "--variant=b:scale_by=0.1", "--seeds", "0"]
    assert real_model_fields.with_fields(argv, ["rest_strain=True"]) == [
        "--folds", "lopo", "--variant", "a:rest_strain=True",
        "--variant", "b:scale_by=0.1,rest_strain=True", "--seeds", "0",
    ]  # fmt: skip
    assert real_model_fields.with_fields([], ["rest_geometry=True"]) == [
        "--variant",
        "preset:rest_geometry=True",
    ]


def test_the_presets_training_takes_its_unrolls_and_is_unchanged_without():
    from deformjax import dynamics

    cfg = train_config(RealPreset(multi_step=3, multi_step_epochs=2, epochs=7), 5)
    assert (cfg.multi_step, cfg.multi_step_epochs, cfg.seed, cfg.epochs) == (3, 2, 5, 7)
    assert train_config(RealPreset(multi_step=2), 0).multi_step_epochs is None  # every epoch
    # the default trains exactly as before the fields existed (the cached stages' keys hold it)
    assert train_config(RealPreset(), 1) == dynamics.TrainConfig(
        epochs=10, seed=1, velocity_noise_mps=0.0
    )
    for bad in ({"multi_step": 0}, {"multi_step_epochs": -1}, {"multi_step": 2.5}):
        with pytest.raises(ValueError, match="RealPreset.multi_step"):
            RealPreset(**bad)

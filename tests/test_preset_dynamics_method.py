"""The tracks each model's graph dataset is built from.

A preset's dataset can be built from the flow-guided BC-GNG's tracks
(``dynamics_method="bcgng_flow"``): the ``track`` stage makes them for every trajectory, the
dataset's key changes with them, and the observations are reused. A model can learn from its own
tracks (``dynamics_method_by_model``: the thesis preset's relational model on the flow-guided
tracks, IN and PropNet on the thesis' BC-GNG ones): each model's train and rollout units read the
dataset of its own tracks, models whose methods agree share one, and no trajectory is tracked
twice. The keys come from :func:`deformjax.pipeline.run.plan` (the real stage functions over a
planning runner, which builds nothing); which dataset a unit reads, from a planning runner that
also records each unit's inputs.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses

import numpy as np
import pytest

from deformjax.pipeline import report
from deformjax.pipeline import run as pipeline_run
from deformjax.pipeline import train as pipeline_train
from deformjax.pipeline.context import Context
from deformjax.pipeline.experiments import dynamics as exp_dynamics
from deformjax.pipeline.presets import DYNAMICS_METHODS, MODELS, get_preset
from deformjax.pipeline.stages import Runner, StageResult, save_npz_atomic

BASE = get_preset("tiny", trajectories=4, split=(2, 1, 1))
OBJ = BASE.figure_object
FLOW_PROPNET = dataclasses.replace(BASE, dynamics_method_by_model=(("propnet", "bcgng_flow"),))


class InputsRunner(Runner):
    """A planning runner that also records the input unit names of every unit it plans."""

    inputs: dict[str, list[str]] = {}

    def run(self, name, settings, build, inputs=(), validate=None, resumable=False):
        InputsRunner.inputs[name] = [r.name for r in inputs]
        return super().run(name, settings, build, inputs, validate, resumable)


def plan_with_inputs(preset, monkeypatch) -> tuple[dict[str, str], dict[str, list[str]]]:
    """(``run.plan(preset)``, {unit name: the names of its inputs})."""
    InputsRunner.inputs = {}
    monkeypatch.setattr(pipeline_run, "Runner", InputsRunner)
    return pipeline_run.plan(preset), dict(InputsRunner.inputs)


@pytest.fixture(scope="module")
def base_plan():
    return pipeline_run.plan(BASE)


def test_flow_guided_tracks_feed_the_dataset_and_change_its_key(base_plan):
    base = base_plan
    flow = pipeline_run.plan(dataclasses.replace(BASE, dynamics_method="bcgng_flow"))
    want = {f"track/{OBJ}/{s:03d}/bcgng_flow-qe{BASE.qe_max:g}" for s in BASE.seeds}
    assert want <= flow.keys()  # every trajectory tracked with the flow, not only the evaluated
    # the thesis' BC-GNG tracks of the trajectories not evaluated are not needed
    thesis_only = {f"track/{OBJ}/{s:03d}/bcgng-qe{BASE.qe_max:g}" for s in BASE.seeds[1:]}
    assert thesis_only <= base.keys() and not thesis_only & flow.keys()
    # the flow-guided dataset has its own unit; the thesis' one is not built when no model reads it
    assert f"dataset/{OBJ}/bcgng_flow" in flow and f"dataset/{OBJ}" not in flow
    assert f"dataset/{OBJ}" in base and f"dataset/{OBJ}/bcgng_flow" not in base
    observed = [n for n in base if n.startswith("observe/")]
    assert observed and all(flow[n] == base[n] for n in observed)  # the same trajectories
    for unit in ("train", "rollout"):  # every model reads the other dataset
        assert all(flow[f"{unit}/{OBJ}/{m}"] != base[f"{unit}/{OBJ}/{m}"] for m in BASE.models)


def test_each_model_reads_the_dataset_of_its_own_tracks(base_plan, monkeypatch):
    units, inputs = plan_with_inputs(FLOW_PROPNET, monkeypatch)
    datasets = sorted(n for n in units if n.startswith("dataset/"))
    assert datasets == [f"dataset/{OBJ}", f"dataset/{OBJ}/bcgng_flow"]  # one per method
    assert inputs[f"train/{OBJ}/in"] == [f"dataset/{OBJ}"]
    assert inputs[f"train/{OBJ}/propnet"] == [f"dataset/{OBJ}/bcgng_flow"]
    assert inputs[f"rollout/{OBJ}/propnet"][:2] == [
        f"dataset/{OBJ}/bcgng_flow",
        f"train/{OBJ}/propnet",
    ]
    flow_tracks = inputs[f"dataset/{OBJ}/bcgng_flow"]
    assert flow_tracks == [f"track/{OBJ}/{s:03d}/bcgng_flow-qe0.005" for s in BASE.seeds]
    assert inputs[f"dataset/{OBJ}"] == [f"track/{OBJ}/{s:03d}/bcgng-qe0.005" for s in BASE.seeds]
    # IN keeps its dataset, training and rollout exactly; PropNet's follow its tracks
    for name in (f"dataset/{OBJ}", f"train/{OBJ}/in", f"rollout/{OBJ}/in"):
        assert units[name] == base_plan[name], name
    assert units[f"train/{OBJ}/propnet"] != base_plan[f"train/{OBJ}/propnet"]
    # the flow-guided dataset is the one every model would read with dynamics_method=bcgng_flow:
    # its name and key do not depend on which preset field chose the tracks
    all_flow = pipeline_run.plan(dataclasses.replace(BASE, dynamics_method="bcgng_flow"))
    assert units[f"dataset/{OBJ}/bcgng_flow"] == all_flow[f"dataset/{OBJ}/bcgng_flow"]
    assert units[f"train/{OBJ}/propnet"] == all_flow[f"train/{OBJ}/propnet"]


def test_models_whose_methods_agree_share_one_dataset(base_plan):
    same = dataclasses.replace(BASE, dynamics_method_by_model=(("propnet", "bcgng"),))
    assert same.dynamics_methods == ("bcgng",)
    assert pipeline_run.plan(same) == base_plan  # naming the default method changes no key


def test_the_thesis_preset_trains_the_relational_model_on_flow_guided_tracks(monkeypatch):
    thesis = get_preset("thesis")
    assert {m: thesis.dynamics_method_for(m) for m in MODELS} == {
        "in": "bcgng",
        "propnet": "bcgng",
        "relational": "bcgng_flow",
    }
    assert thesis.dynamics_methods == ("bcgng", "bcgng_flow")
    # its noise is relative to the flow-guided tracks' velocity rms (3.43 mm/s): about 0.5 mm/s,
    # the noise measured best there, stable free-running with its rollouts calibrated at rest
    rel = thesis.train_fields("relational")
    assert rel["velocity_noise_rel"] * 3.43e-3 == pytest.approx(5e-4, rel=0.05)
    assert thesis.model_fields("relational")["rest_calibration"] is True
    assert (rel["multi_step"], rel["multi_step_epochs"]) == (3, 5)  # the last 5 epochs unrolled
    assert "rest_calibration" not in thesis.model_fields("propnet")
    # every quick-preset model stays on the thesis' tracks
    quick = get_preset("quick")
    assert {quick.dynamics_method_for(m) for m in MODELS} == {"bcgng"}
    small = get_preset("thesis", objects=("small_sponge",), trajectories=4, split=(2, 1, 1))
    units, inputs = plan_with_inputs(small, monkeypatch)
    assert inputs["train/small_sponge/relational"] == ["dataset/small_sponge/bcgng_flow"]
    assert inputs["train/small_sponge/in"] == inputs["train/small_sponge/propnet"]
    assert inputs["train/small_sponge/in"] == ["dataset/small_sponge"]
    assert units["train/small_sponge/relational"] != units["train/small_sponge/in"]
    # no trajectory is tracked twice by one method: every track unit is planned once
    tracks = collections.Counter(n for n in units if n.startswith("track/"))
    assert tracks and max(tracks.values()) == 1


@pytest.mark.parametrize("method", ["gng_flow", "bcgng_flows", "propnet"])
def test_an_unknown_dynamics_method_is_refused_by_name(method):
    with pytest.raises(ValueError, match=f"dynamics_method '{method}'.*choose from"):
        dataclasses.replace(BASE, dynamics_method=method)
    with pytest.raises(ValueError, match=f"unknown method.*'{method}'.*choose from"):
        dataclasses.replace(BASE, dynamics_method_by_model=(("in", method),))
    assert method not in DYNAMICS_METHODS


def test_per_model_methods_refuse_unknown_models_and_malformed_pairs():
    with pytest.raises(ValueError, match=r"unknown model\(s\) \['gns'\]; choose from"):
        dataclasses.replace(BASE, dynamics_method_by_model=(("gns", "bcgng_flow"),))
    with pytest.raises(ValueError, match="must be \\(model, method\\) pairs"):
        dataclasses.replace(BASE, dynamics_method_by_model=("relational",))
    with pytest.raises(ValueError, match="unknown model 'gns'"):
        BASE.dynamics_method_for("gns")


def test_preset_json_reads_back_with_its_per_model_methods():
    import json

    thesis = get_preset("thesis")
    again = get_preset(**json.loads(json.dumps(thesis.to_dict())))
    assert again.to_dict()["dynamics_method_by_model"] == {"relational": "bcgng_flow"}
    assert again.dynamics_method_for("relational") == "bcgng_flow"


def _reproduce_parser():
    from deformjax.commands import reproduce

    parser = argparse.ArgumentParser()
    reproduce.add_arguments(parser)
    return parser, reproduce


def test_reproduce_flag_sets_every_models_tracks_and_the_real_preset_refuses_it(capsys):
    from deformjax import cli

    parser, reproduce = _reproduce_parser()
    plain = reproduce.preset_from_args(parser.parse_args(["--preset", "thesis"]))
    assert plain.dynamics_method == "bcgng"  # Chapter 4's tracks unless asked
    assert plain.dynamics_method_for("relational") == "bcgng_flow"  # the preset's per-model one
    for method in ("bcgng", "bcgng_flow"):
        args = parser.parse_args(["--preset", "thesis", "--dynamics-method", method])
        given = reproduce.preset_from_args(args)
        assert given.dynamics_method_by_model == ()  # the flag replaces the per-model methods
        assert {given.dynamics_method_for(m) for m in MODELS} == {method}
    flag = next(a for a in parser._actions if a.dest == "dynamics_method")
    assert "Replaces the preset's per-model tracks" in flag.help  # --help says so
    assert cli.main(["reproduce", "--preset", "real", "--dynamics-method", "bcgng_flow"]) == 2
    assert "--dynamics-method: options of the synthetic presets" in capsys.readouterr().err


# -- the metrics and the report say which tracks each model learned from -----------------------

PERIODS = (1, 16)
TRAIN_INFO = {
    "train_mse": [2e-6, 1e-6],
    "val_mse": [3e-6, 2e-6],
    "val_mse_normalised": [0.3, 0.2],
    "params": 100,
    "best_epoch": 1,
    "train_seconds": 1.0,
    "val_velocity_rms_mps": 3e-3,
}


def _phase(skill, skill_material):
    return {
        "frames": 10,
        "horizon_1mm_frames": 8.0,
        "horizon_1mm_frames_v0": 4.0,
        "rmse_m": 1e-3 * (1 - skill),
        "rmse_v0_m": 1e-3,
        "skill": skill,
        "rmse_material_m": 1e-3 * (1 - skill_material),
        "rmse_material_v0_m": 1e-3,
        "skill_material": skill_material,
        "horizon_material_1mm_frames": 7.0,
        "horizon_material_1mm_frames_v0": 3.0,
    }


def test_metrics_and_report_name_each_models_tracks(tmp_path, monkeypatch):
    """The experiments over planned datasets and stand-in train / rollout stages (each records
    the dataset it was handed): ``dynamics.<model>.tracks``, one v = 0 panel per kind of track in
    Figure 4.9, the tracks column of the training table."""
    preset = dataclasses.replace(
        BASE,
        models=("in", "relational"),
        dynamics_method_by_model=(("relational", "bcgng_flow"),),
        rollout_T=PERIODS,
    )
    handed: dict[str, str] = {}

    def fake_train(ctx, ds, obj, model):
        handed[f"train/{model}"] = ds.name
        return StageResult(f"train/{obj}/{model}", "k", tmp_path, False, 0.0, dict(TRAIN_INFO))

    def fake_rollout(ctx, ds, trained, obj, model):
        handed[f"rollout/{model}"] = ds.name
        unit = tmp_path / "rollout" / model
        unit.mkdir(parents=True, exist_ok=True)
        n = preset.frames
        base = 1e-4 if model == "in" else 2e-4  # v = 0 differs between the two kinds of track
        save_npz_atomic(
            unit / "rmse.npz",
            rmse_m=np.full((len(PERIODS), 1, n), base / 2),
            rmse_v0_m=np.full((len(PERIODS), 1, n), base),
            periods=np.asarray(PERIODS),
        )
        info = {
            "single_step_rmse_m": 1e-5,
            "horizon_1mm_frames": n,
            "horizon_1mm_frames_per_trajectory": [n],
            "horizon_1mm_frames_v0": n,
            "rmse_by_T": {"1": 1e-5, "16": 1e-4},
            "score_period": 16,
            # own-node skill says IN, the material says relational
            "contact": _phase(0.5, 0.1) if model == "in" else _phase(0.4, 0.6),
            "rest": _phase(0.1, 0.1),
        }
        return StageResult(f"rollout/{obj}/{model}", "k", unit, False, 0.0, info)

    monkeypatch.setattr(pipeline_train, "train", fake_train)  # what train_models calls
    monkeypatch.setattr(exp_dynamics, "rollout", fake_rollout)
    ctx = Context(preset, tmp_path, Runner(tmp_path / "stages", plan=True), progress=False)
    results = {"training": exp_dynamics.exp_training(ctx), "rollout": exp_dynamics.exp_rollout(ctx)}
    assert handed == {
        "train/in": f"dataset/{OBJ}",
        "rollout/in": f"dataset/{OBJ}",
        "train/relational": f"dataset/{OBJ}/bcgng_flow",
        "rollout/relational": f"dataset/{OBJ}/bcgng_flow",
    }
    for name, result in results.items():  # either experiment alone says which tracks
        assert result.metrics["dynamics"]["in"]["tracks"] == "bcgng", name
        assert result.metrics["dynamics"]["relational"]["tracks"] == "bcgng_flow", name
    assert set(results["training"].metrics["dynamics"]["datasets"]) == {"bcgng", "bcgng_flow"}
    curves = results["rollout"].record["figure_trajectory_rmse_m"]
    assert set(curves) == {"in", "relational", "v0", "v0_bcgng_flow"}
    assert curves["v0"]["16"][1] == pytest.approx(1e-4) and curves["v0_bcgng_flow"]["16"][1] > 1e-4

    metrics = pipeline_run.assemble_metrics(ctx, results, {}, 1.0)
    text = report.write_report(tmp_path, metrics)
    md = open(text).read()
    assert "| relational | BC-GNG + flow |" in md and "| IN | BC-GNG |" in md
    assert "`tracks.relational=bcgng_flow`" in md
    squeeze = next(s for s in report.reading(metrics) if "Predicting the squeeze" in s)
    assert "against the material" in squeeze and "relational predicts the contact" in squeeze


def _squeeze(dy):
    return next(s for s in report.reading({"dynamics": dy}) if "Predicting the squeeze" in s)


def test_the_reading_compares_models_on_different_tracks_against_the_material():
    dy = {
        "in": {"tracks": "bcgng", "contact": _phase(0.5, 0.1)},
        "relational": {"tracks": "bcgng_flow", "contact": _phase(0.4, 0.6)},
    }
    mixed = _squeeze(dy)
    assert "relational predicts the contact frames best" in mixed
    assert "skill 0.6 against the material" in mixed and "IN from BC-GNG" in mixed
    # on the same tracks the own nodes are one reference: the best own-node skill leads
    same = _squeeze({m: {**d, "tracks": "bcgng"} for m, d in dy.items()})
    assert "IN predicts the contact frames best" in same and "different tracks" not in same
    # different tracks and no material scores: said, not hidden
    bare = {
        m: {**d, "contact": {k: v for k, v in d["contact"].items() if "material" not in k}}
        for m, d in dy.items()
    }
    assert "not on one reference" in _squeeze(bare)

"""``experiments/relational_sweep.py --score-on``: which trajectories score the variants (the
validation ones, so that a recipe is chosen without looking at the test ones)."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

PATH = Path(__file__).resolve().parents[1] / "experiments" / "relational_sweep.py"


@pytest.fixture(scope="module")
def sweep():
    spec = importlib.util.spec_from_file_location("relational_sweep", PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _row(seed, skill, val_skill=None):
    """A run's row as run_variant writes it, with made-up scores."""

    def scores(s):
        return {"contact": {"skill": s, "skill_material": s / 2}, "rest": {"skill": 1 - s}}

    row = {"seed": seed, "train_seconds": 1.0 + seed, "best_epoch": 3 + seed}
    for pre, s in (("", skill), ("val_", val_skill)):
        if s is not None:
            row[f"{pre}T50"], row[f"{pre}free"] = scores(s), scores(s / 4)
            row[f"{pre}free_horizon_1mm_frames"] = [10 * (seed + 1), 20]
    return row


def test_scored_splits_and_the_summary_of_each(sweep):
    assert sweep.scored_splits("test") == ("test",)
    assert sweep.scored_splits("validation") == ("val",)
    assert sweep.scored_splits("both") == ("val", "test")
    rows = [_row(0, 0.4, 0.6), _row(1, 0.5, 0.2)]
    both = sweep.summary(rows, 50, ("val", "test"))
    assert both["contact_skill"] == pytest.approx({"mean": 0.45, "min": 0.4, "max": 0.5})
    assert both["val_contact_skill"] == pytest.approx({"mean": 0.4, "min": 0.2, "max": 0.6})
    assert both["val_free_contact_skill"]["mean"] == pytest.approx(0.1)
    assert both["val_free_horizon_1mm_frames"] == pytest.approx(
        {"mean": 17.5, "min": 15, "max": 20}
    )
    assert both["best_epoch"]["max"] == 4 and both["seeds"] == [0, 1]
    val = sweep.summary([_row(0, None, 0.6)], 50, ("val",))
    assert "contact_skill" not in val and val["val_contact_skill"]["mean"] == 0.6
    assert sweep.summary(rows, 50) == sweep.summary(rows, 50, ("test",))  # the default: test


@pytest.mark.slow  # one 1-epoch training of the relational model and its rollouts: ~40 s
def test_score_on_both_scores_the_validation_trajectories(sweep, tmp_path, capsys):
    from deformjax import dynamics
    from deformjax.dynamics import data as D
    from deformjax.dynamics import scoring

    ds = D.build_dataset(
        [D.demo_tracks(seed=s, frames=24, num_nodes=8, capacity=10) for s in range(3)],
        split={"train": [0], "val": [1], "test": [2]},
    )
    path = tmp_path / "ds.npz"
    D.save_dataset(path, ds)
    args = [str(path), "--out", str(tmp_path / "sweep"), "--epochs", "1", "--period", "8"]
    assert sweep.main([*args, "--score-on", "both"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["score_on"] == "both"
    (run,) = out["variants"][0]["runs"]
    ds = dynamics.load_dataset(path)
    model = dynamics.load_model(tmp_path / "sweep" / "base_seed0")
    for split, pre in (("val", "val_"), ("test", "")):
        trajs = [ds.trajectories[i] for i in ds.split[split]]
        res = dynamics.rollout_dataset(
            model.model_cfg, model.params, model.normalisation, ds, split, 8
        )
        want = scoring.score_rollouts(res, trajs, 8, ds.graph_cfg)
        # the same code path on the same arrays (through JSON: floats round-trip exactly)
        assert run[f"{pre}T8"] == json.loads(json.dumps(want))
    assert run["val_T8"] != run["T8"]  # another trajectory, other scores
    assert np.isfinite(out["variants"][0]["summary"]["val_contact_skill"]["mean"])

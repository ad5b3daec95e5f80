"""``experiments/material_vs_tracks.py``: the all-frames score against the material on
trajectories whose answer is known by construction (a rigidly translated particle cloud under
nodes that never move), and the markdown table of a hand-made result."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import material_vs_tracks as mvt  # noqa: E402

T, M, P = 5, 3, 24  # frames, nodes, particles (more than the k = 8 of the anchors)


def translated(step_m: np.ndarray, seed: int):
    """Particles translated by ``t * step_m`` at frame t; the nodes sit on three of them at
    frame 0 and never move (a tracker that never follows)."""
    cloud = np.random.default_rng(seed).uniform(-0.02, 0.02, (P, 3))
    particles = cloud[None] + np.arange(T)[:, None, None] * step_m
    nodes = np.broadcast_to(cloud[:M], (T, M, 3)).copy()
    traj = SimpleNamespace(num_object=M, positions=nodes, node_mask=np.ones((T, M), bool))
    return traj, particles


def test_free_running_scores_against_the_material_are_the_known_displacements():
    steps = [np.array([1e-3, 0.0, 0.0]), np.array([0.0, 0.0, -2e-3])]
    trajs, parts = zip(*(translated(s, seed) for seed, s in enumerate(steps)), strict=True)
    # the model that moves each node with the material is exact; v = 0 is off by t * |step|
    exact = [t.positions + np.arange(T)[:, None, None] * s for t, s in zip(trajs, steps)]
    out = mvt.all_frames(exact, list(trajs), list(parts), period=T)
    # frames 1..4 of both trajectories: mean of t * 1 mm and t * 2 mm
    want_v0 = np.mean([t * n for n in (1e-3, 2e-3) for t in range(1, T)])
    assert out["rmse_material_m"] == pytest.approx(0.0, abs=1e-12)  # float64 sums of mm steps
    assert out["rmse_material_v0_m"] == pytest.approx(want_v0, rel=1e-9)
    assert out["finite"] is True
    # a model that stands still scores as v = 0 (the same code path)
    still = mvt.all_frames([t.positions for t in trajs], list(trajs), list(parts), period=T)
    assert still["rmse_material_m"] == still["rmse_material_v0_m"]


def test_a_non_finite_prediction_is_reported():
    traj, parts = translated(np.array([1e-3, 0.0, 0.0]), 0)
    pred = traj.positions.copy()
    pred[3, 1] = np.nan
    assert mvt.all_frames([pred], [traj], [parts], period=T)["finite"] is False


def _scores(skill: float) -> dict:
    phase = {
        "skill": skill,
        "rmse_m": 4e-4,
        "rmse_v0_m": 1e-3,
        "skill_material": skill / 2,
        "horizon_1mm_frames": 40.0,
        "horizon_1mm_frames_v0": 20.0,
        "rmse_material_m": 1e-3,
        "rmse_material_v0_m": 2e-3,
    }
    return {"contact": phase, "all": {"rmse_material_m": 5e-4, "rmse_material_v0_m": 1e-3}}


def test_the_table_has_one_row_per_source_and_marks_a_failed_one(tmp_path, capsys):
    row = {"best_epoch": 7, "100": _scores(0.6), "800": _scores(0.3)}
    row["800"]["all"]["finite"] = False
    row["val"] = {"best_epoch": 7, "100": _scores(0.5), "800": _scores(0.2)}
    row["val"]["800"]["all"]["finite"] = True
    result = {"trained_on": {"bcgng_flow": row, "bcgng": {"error": "StageError: no frames"}}}
    test, val = mvt.markdown(result), mvt.markdown(result, "val")
    assert len(test) == 4 and test[2].startswith(
        "| bcgng_flow | 0.600 (0.40 / 1.00) | 0.300 (1.00 / 2.00) | 40.0 (20.0)"
    )
    assert "| 0.50 (1.00) | 1.00 (2.00) | **no** | 7 |" in test[2]
    assert "StageError: no frames" in test[3]
    assert val[2].startswith("| bcgng_flow | 0.500 (") and "| yes |" in val[2]
    path = tmp_path / "out.json"
    path.write_text(json.dumps(result))
    assert mvt.main(["--table", str(path)]) == 0
    assert "| bcgng_flow | 0.600 (" in capsys.readouterr().out


def test_training_without_its_folders_is_refused_plainly(capsys):
    with pytest.raises(SystemExit):
        mvt.main(["--epochs", "1"])
    assert "--stages and --out are required" in capsys.readouterr().err

"""``experiments/rest_calibration.py``: the free run's scores against the material on
trajectories whose answer is known by construction (a rigidly translated particle cloud), the
markdown table of a hand-made result, and its refusals of bad arguments (no model is run)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import rest_calibration as rc  # noqa: E402

T, M, P = 6, 3, 24  # frames, nodes, particles (more than the k = 8 of the anchors)


def translated(step_m: np.ndarray, seed: int):
    """Particles translated by ``t * step_m`` at frame t; the nodes sit on three of them at
    frame 0 and never move."""
    cloud = np.random.default_rng(seed).uniform(-0.02, 0.02, (P, 3))
    particles = cloud[None] + np.arange(T)[:, None, None] * step_m
    nodes = np.broadcast_to(cloud[:M], (T, M, 3)).copy()
    traj = SimpleNamespace(num_object=M, positions=nodes, node_mask=np.ones((T, M), bool))
    return traj, particles


def test_free_run_against_the_material_is_the_known_displacement():
    steps = [np.array([4e-4, 0.0, 0.0]), np.array([0.0, 0.0, -3e-4])]  # per frame
    trajs, parts = map(list, zip(*(translated(s, i) for i, s in enumerate(steps)), strict=True))
    exact = [t.positions + np.arange(T)[:, None, None] * s for t, s in zip(trajs, steps)]
    out = rc.free_run_material(exact, trajs, parts)
    # the model that moves with the material never leaves it; v = 0 is off by t * |step|
    assert out["free_rmse_material_mm"] == pytest.approx(0.0, abs=1e-9)  # float64 mm steps
    assert out["free_leave_1mm_material"] == [None, None]
    want_v0 = np.mean([[t * n for t in range(1, T)] for n in (0.4, 0.3)])
    assert out["free_rmse_material_v0_mm"] == pytest.approx(want_v0, rel=1e-9)
    # 0.4 mm/frame passes 1 mm at frame 3, 0.3 mm/frame at frame 4
    assert out["free_leave_1mm_material_v0"] == [3, 4]


def test_without_particles_the_material_scores_are_none():
    traj, _ = translated(np.zeros(3), 0)
    out = rc.free_run_material([traj.positions], [traj], None)
    assert set(out.values()) == {None}


def test_the_leave_frame_counts_nan_as_leaving():
    from deformjax.dynamics.rollouts import horizon  # what the script's leave frames are

    assert horizon(np.array([0.0, 5e-4, np.nan, 2e-3])) == 2
    assert horizon(np.array([0.0, 5e-4, 1e-3])) is None  # 1 mm itself is within


def _row(skill, skill_mat, rmse, leave):
    phase = {"skill": skill, "skill_material": skill_mat}
    phase.update(horizon_1mm_frames=30.26, horizon_1mm_frames_v0=11.0)
    return {
        "contact_period": {"contact": phase, "rest": {"skill": 0.25}},
        "free": {"contact": phase},
        "free_finite": True,
        "free_rmse_material_mm": rmse,
        "free_rmse_material_v0_mm": 2.0,
        "free_leave_1mm_material": leave,
        "free_leave_1mm_material_v0": [59],
    }


def test_table_prints_a_row_per_model_and_rollout(tmp_path, capsys):
    bias = [
        {"bias_mmps": 0.1, "bias_rigid_mmps": 0.02},
        {"bias_mmps": 0.3, "bias_rigid_mmps": 0.04},
    ]
    split = {
        "trajectories": [3, 4],
        "bias": bias,
        "base": _row(0.5, None, 5.6548e11, None),  # a diverged free run
        "calibrated": _row(0.61234, 0.5, 1.2346, [58]),
    }
    result = {"period": 50, "models": {"seed0": {"splits": {"val": split}}}}
    path = tmp_path / "out.json"
    path.write_text(json.dumps(result))
    assert rc.main(["--table", str(path)]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| seed0")]
    assert rows[0].startswith("| seed0 | base | 0.5000 (-) | 30.3 (11.0) | 0.2500 |")
    assert "| 5.65e+11 (2.000) | None ([59]) |" in rows[0]
    # the bias is the mean over the split's trajectories
    assert "| 0.6123 (0.5000) |" in rows[1] and "| 1.235 (2.000) | [58] ([59]) |" in rows[1]
    assert "| 0.200 (0.030) | yes |" in rows[1]


@pytest.mark.parametrize(
    "argv, says",
    [
        ([], "give one of --dataset"),
        (["--dataset", "a.npz", "--stages", "s"], "give one of --dataset"),
        (["--dataset", "a.npz"], "at least one --trained"),
        (["--dataset", "a.npz", "--trained", "nodir"], "expected NAME=DIR"),
        (["--dataset", "a.npz", "--trained", "a=/nonexistent"], "not a finished"),
    ],
)
def test_bad_arguments_are_refused_with_what_to_give(argv, says, capsys):
    with pytest.raises(SystemExit) as exit_:
        rc.main(argv)
    assert exit_.value.code == 2
    assert says in capsys.readouterr().err


def test_table_of_another_file_is_refused(tmp_path, capsys):
    path = tmp_path / "other.json"
    path.write_text(json.dumps({"rows": []}))
    with pytest.raises(SystemExit):
        rc.main(["--table", str(path)])
    assert "not this script's JSON output" in capsys.readouterr().err

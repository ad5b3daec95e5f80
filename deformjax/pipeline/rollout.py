"""Stage ``rollout``: one trained model on an object's test trajectories, for every observation
interval T (Figure 4.9).

:func:`rollout` writes ``rmse.npz`` under ``OUT/stages/rollout/<object>/<model>/<key>/`` and
scores each T by contact / rest phase beside v = 0 (nothing moves), against the tracked nodes and
the material (``deformjax.dynamics.scoring``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deformjax.pipeline import metrics as M
from deformjax.pipeline.context import Context, progress, require
from deformjax.pipeline.dataset import load_dataset
from deformjax.pipeline.observe import load_observation, observe
from deformjax.pipeline.stages import StageResult, code_hash, load_npz, save_npz_atomic

ROLLOUT_VERSION = 2


def rollout(
    ctx: Context, ds_result: StageResult, model_result: StageResult, obj: str, model: str
) -> StageResult:
    """Roll the trained ``model`` (its best-validation checkpoint) out on every test trajectory of
    ``obj`` with a fresh observation every T frames, for each T of the preset (Figure 4.9), and
    score each T by contact / rest phase beside v = 0, against the tracked nodes and the material
    (``deformjax.dynamics.scoring``; the headline ``contact`` / ``rest`` scores are those of the
    longest T shorter than the trajectory). Writes ``rmse.npz``: ``rmse_m`` and the v = 0
    ``rmse_v0_m`` ``[len(T), n_test, frames]``, ``periods [len(T)]``."""
    p = ctx.preset
    periods = sorted({min(int(T), p.frames) for T in p.rollout_T})
    # the test split's particles
    observations = [observe(ctx, obj, s) for s in p.split_seeds()["test"]]
    settings = {
        "version": ROLLOUT_VERSION,
        "periods": periods,
        "threshold_m": 1e-3,
        "correspondence_k": p.correspondence_k,  # of the material scores
        "code": code_hash(
            "deformjax.dynamics.training",
            "deformjax.dynamics.rollouts",
            "deformjax.dynamics.scoring",
            "deformjax.pipeline.metrics",
            rollout,
            load_dataset,
            load_observation,
        ),
    }

    def build(out: Path):
        tr = require("deformjax.dynamics.training", "rollout", "dynamics")
        ro = require("deformjax.dynamics.rollouts", "rollout", "dynamics")
        sc = require("deformjax.dynamics.scoring", "rollout", "dynamics scoring")
        ds = load_dataset(ds_result)
        trained = tr.load_model(model_result.path / "model", "best")
        test = [ds.trajectories[i] for i in ds.split["test"]]
        particles = [load_observation(o)["particles"] for o in observations]
        rmse, rmse_v0, scores = [], [], {}
        for T in progress(periods, ctx, desc=f"rollout {obj} {model}", unit="T", leave=False):
            res = ro.rollout_dataset(
                trained.model_cfg, trained.params, trained.normalisation, ds, "test", T
            )
            rmse.append(np.stack([r.rmse_m for r in res]))
            rmse_v0.append(np.stack([sc.rmse_v0(tj, T) for tj in test]))
            scores[str(T)] = sc.score_rollouts(
                res, test, T, ds.graph_cfg, particles, p.correspondence_k
            )
        rmse = np.stack(rmse).astype(np.float64)
        save_npz_atomic(
            out / "rmse.npz", rmse_m=rmse, rmse_v0_m=np.stack(rmse_v0), periods=np.asarray(periods)
        )
        free = rmse[-1]
        headline = str(max([T for T in periods if T < p.frames] or periods))
        return {
            "best_epoch": int(trained.best_epoch),
            "single_step_rmse_m": float(np.mean(rmse[0][:, 1:])) if periods[0] == 1 else None,
            "horizon_1mm_frames": int(np.median([M.horizon_frames(r) for r in free])),
            "horizon_1mm_frames_per_trajectory": [M.horizon_frames(r) for r in free],
            "horizon_1mm_frames_v0": int(np.median([M.horizon_frames(r) for r in rmse_v0[-1]])),
            "rmse_by_T": {str(T): float(np.mean(rmse[i][:, 1:])) for i, T in enumerate(periods)},
            "contact": scores[headline]["contact"],
            "rest": scores[headline]["rest"],
            "score_period": int(headline),
            "scores_by_T": scores,
        }

    def validate(path: Path):
        d = load_npz(path / "rmse.npz", ["rmse_m", "periods"])
        if d["rmse_m"].ndim != 3 or list(d["periods"]) != periods:
            raise ValueError("rmse.npz does not match the requested periods")

    return ctx.runner.run(
        f"rollout/{obj}/{model}",
        settings,
        build,
        inputs=[ds_result, model_result, *observations],
        validate=validate,
    )

"""A seed ensemble of relational models: the members' next-frame velocities averaged in every
step of the rollout, scored as ``relational_sweep.py`` scores one model (prints JSON).

    nice -n 10 python experiments/relational_ensemble.py DATASET.npz MODEL_DIR MODEL_DIR ... \\
        [--observations runs/quick/stages/observe/small_sponge] [--period 50]

Each ``MODEL_DIR`` is a trained run of the same ``ModelConfig`` (``relational_sweep.py``'s
``--seeds`` writes one per seed). The ensemble's v(t+1) is the mean of the members' v(t+1), each
member with its own normalisation, so the rollout feeds back one shared state (an average of
velocities, not of finished rollouts). Every member alone is scored beside it, and v = 0 on the
same frames (:mod:`deformjax.dynamics.scoring`), on the dataset's test split, with a fresh
observation every ``--period`` frames and free-running.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import numpy as np


@dataclasses.dataclass(frozen=True)
class EnsembleVelocity:
    """v(t+1) [N, D]: the mean of the members' ``ModelVelocity``; args = ((params, norm), ...)."""

    model_cfg: object

    def __call__(self, args, graph, t):
        from deformjax.dynamics.rollouts import ModelVelocity

        member = ModelVelocity(self.model_cfg)
        return sum(member(a, graph, t) for a in args) / len(args)


def ensemble_rollouts(model_cfg, members, dataset, period: int):
    """The ensemble's :class:`~deformjax.dynamics.rollouts.RolloutResult` on every test
    trajectory (the bookkeeping of ``rollouts.rollout``)."""
    import jax.numpy as jnp

    from deformjax.dynamics import graph as G
    from deformjax.dynamics import rollouts

    args = tuple(
        (m.params, G.Normalisation(*[jnp.asarray(x) for x in m.normalisation])) for m in members
    )
    out = []
    for i in dataset.split["test"]:
        traj = rollouts.model_trajectory(model_cfg, dataset.trajectories[i])
        M = traj.layout.num_object
        pos, rmse = rollouts.rollout_trajectory(
            EnsembleVelocity(model_cfg), args, traj, int(period)
        )
        rmse = np.asarray(rmse)
        threshold = rollouts.THRESHOLDS[traj.layout.units]
        out.append(
            rollouts.RolloutResult(
                np.asarray(pos),
                np.asarray(traj.positions[:, :M]),
                rmse,
                rollouts.horizon(rmse, threshold),
                int(period),
                threshold,
                traj.layout.units,
            )
        )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("models", nargs="+", help="trained runs of one ModelConfig")
    ap.add_argument("--observations", default=None)
    ap.add_argument("--period", type=int, default=50)
    ap.add_argument("--k", type=int, default=8, help="particles per material anchor")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from relational_sweep import particles_of

    from deformjax import dynamics
    from deformjax.dynamics import scoring

    ds = dynamics.load_dataset(args.dataset)
    particles = particles_of(args.observations, ds.sources)
    test = [ds.trajectories[i] for i in ds.split["test"]]
    parts = None if particles is None else [particles[i] for i in ds.split["test"]]
    members = [dynamics.load_model(d) for d in args.models]
    cfg = members[0].model_cfg
    if any(m.model_cfg != cfg for m in members):
        raise ValueError("the ensemble's members must share one ModelConfig")
    T = test[0].positions.shape[0]
    rows = {}
    for name, group in [("ensemble", members)] + [(d, [m]) for d, m in zip(args.models, members)]:
        row = {"best_epoch": [int(m.best_epoch) for m in group]}
        for period in (args.period, T):
            res = ensemble_rollouts(cfg, group, ds, period)
            key = "free" if period == T else f"T{period}"
            row[key] = scoring.score_rollouts(res, test, period, ds.graph_cfg, parts, args.k)
            row[f"{key}_horizon_1mm_frames"] = [r.horizon_frames for r in res]
        rows[name] = row
        print(json.dumps({name: row}), file=sys.stderr, flush=True)
    print(json.dumps({"dataset": args.dataset, "models": args.models, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

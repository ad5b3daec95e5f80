"""Benchmark: the relational model's training step and 150-frame scan rollout with the rest
shape's inputs (``ModelConfig.rest_geometry`` / ``rest_displacement`` / ``rest_strain``) against
the default relational model, measured interleaved in one process (JSON on stdout).

Each configuration trains as ``relational_training`` runs it (K noisy samples of batch 8 built
inside one jitted ``lax.scan``) on a dataset's training trajectories; the medians after a
warm-up call, and each variant's ratio to the default measured in the same rounds.

    nice -n 10 python experiments/bench_rest_geometry.py DATASET.npz [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

VARIANTS = {
    "default": {},
    "rest_geometry+rest_displacement": {"rest_geometry": True, "rest_displacement": True},
    "rest_strain+rest_displacement": {"rest_strain": True, "rest_displacement": True},
}


def main(argv=None) -> int:
    from deformjax import dynamics
    from deformjax.dynamics import models, relational, relational_training, rollouts
    from deformjax.dynamics import training as T

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dataset")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--steps", type=int, default=16, help="optimizer steps per timed chunk")
    args = p.parse_args(argv)
    ds = dynamics.load_dataset(args.dataset)
    K, B = args.steps, 8
    runs = {}
    for name, fields in VARIANTS.items():
        cfg = models.ModelConfig.relational(**fields).fitted_to(ds.layout)
        trajs = relational_training._stack(ds, "train", cfg)
        norm = relational.fit_normalisation(trajs, cfg.target, cfg.rest_strain)
        tcfg = T.TrainConfig(batch_size=B, velocity_noise_mps=1e-3)
        state = T.init_state(cfg, tcfg)
        chunk = relational_training._make_chunk(cfg, relational_training._step_key(tcfg))
        rng = np.random.default_rng(0)
        ii = rng.integers(0, trajs.positions.shape[0], (K, B))
        tt = rng.integers(0, trajs.positions.shape[1] - 1, (K, B))
        step_args = (state, np.ones(K, np.float32), norm, trajs, ii, tt, np.ones(K, bool))
        step_args += (np.int32(0), np.int32(1), np.int32(0))
        test = rollouts.model_trajectory(cfg, ds.trajectories[ds.split["test"][0]])
        vel = rollouts.ModelVelocity(cfg)

        def train(c=chunk, a=step_args):
            return c(*a)[1]

        def roll(v=vel, s=state, n=norm, tr=test):
            return rollouts.rollout_trajectory(v, (s.params, n), tr, 50)[1]

        for f in (train, roll):  # warm-up: compile
            jax.block_until_ready(f())
        runs[name] = {"train": train, "rollout": roll, "train_ms": [], "rollout_ms": []}
    for _ in range(args.repeats):  # interleaved, so load changes hit every variant alike
        for run in runs.values():
            for what in ("train", "rollout"):
                t0 = time.perf_counter()
                jax.block_until_ready(run[what]())
                run[f"{what}_ms"].append((time.perf_counter() - t0) * 1e3)
    out = {"dataset": args.dataset, "repeats": args.repeats, "batch_size": B, "steps": K}
    base = runs["default"]
    for name, run in runs.items():
        step = float(np.median(run["train_ms"])) / K
        roll = float(np.median(run["rollout_ms"]))
        out[name] = {
            "train_step_ms_b8": step,
            "rollout_150_scan_ms": roll,
            "train_step_over_default": step / (float(np.median(base["train_ms"])) / K),
            "rollout_over_default": roll / float(np.median(base["rollout_ms"])),
        }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

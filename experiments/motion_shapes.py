"""Experiment: saturation and predicted motion on the squeezed cuboid with known material motion
(``deformjax.gng.shapes``; JSON on stdout).

BC-GNG (thesis settings, QE_max 5 mm) tracks ``shapes.squeezed_cuboid`` and is scored by
``shapes.node_drift`` (RMS over nodes of the distance from the material each node sat on in frame
1; mean over frames and at the deepest squeeze), beside a frozen graph (frame 1's graph held),
for:

* ``thesis_no_converge_tol`` -- the ADAPTATION loop stopped only by QE_max or ``max_iters``
  (``converge_tol=0``);
* ``thesis`` -- the default ``converge_tol`` (stops once the update has converged);
* ``oracle_motion`` -- ``track(predicted=...)`` with the true material motion as the prediction
  (each node moved by the mean displacement of its 8 nearest material points between the two
  frames): what flow-guided tracking gives with a perfect flow, and a check of the prediction
  path without images.

    python experiments/motion_shapes.py     # capacity 48 (saturated: QE_max needs ~94) and 128
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

from deformjax import gng
from deformjax.gng import shapes


def oracle(seq, k: int = 8):
    """``predicted(t, state)``: each node moved by the true motion of its k nearest material
    points from frame t - 1 to frame t."""
    material = np.asarray(seq.material_positions, np.float64)

    def predicted(t, state):
        x = np.asarray(state.positions, np.float64)
        d = np.linalg.norm(x[:, None, :] - material[t - 1][None], axis=-1)
        near = np.argpartition(d, k, axis=1)[:, :k]
        return (x + (material[t][near] - material[t - 1][near]).mean(axis=1)).astype(np.float32)

    return predicted


def score(states, seq, deepest):
    drift = shapes.node_drift(
        np.asarray(states.positions), np.asarray(states.node_mask), seq.material_positions
    )
    rms = np.sqrt(np.nanmean(drift**2, axis=1)) * 1e3
    return {"drift_mean_mm": float(np.mean(rms[1:])), "drift_deepest_mm": float(rms[deepest])}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--points", type=int, default=2000)
    p.add_argument("--capacity", type=int, nargs="*", default=[48, 128])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--converge-tol", type=float, default=None, help="Config.converge_tol (default: its)"
    )
    args = p.parse_args(argv)
    seq = shapes.squeezed_cuboid(frames=args.frames, n_points=args.points, seed=args.seed)
    deepest = int(np.argmax(seq.squeeze))
    key = jax.random.key(args.seed)
    out = {"experiment": "motion_shapes", "frames": args.frames, "qe_max_m": 0.005, "runs": {}}
    out["converge_tol"] = args.converge_tol
    for capacity in args.capacity:
        cfg = gng.Config.thesis("bcgng", qe_max=0.005, capacity=capacity, growth="batch")
        if args.converge_tol is not None:
            cfg = cfg.replace(converge_tol=args.converge_tol)
        runs = {}
        for name, c, pred in (
            ("thesis_no_converge_tol", cfg.replace(converge_tol=0.0), None),
            ("thesis", cfg, None),
            ("oracle_motion", cfg, oracle(seq)),
        ):
            states, infos = gng.track(seq.frames, seq.masks, c, key, predicted=pred)
            runs[name] = score(states, seq, deepest) | {
                "iterations_per_frame": float(np.mean(np.asarray(infos.iterations)[1:])),
                "saturated_frames": int(np.asarray(infos.saturated).sum()),
                "nodes": int(np.asarray(infos.n_nodes)[-1]),
            }
        frozen = jax.tree_util.tree_map(lambda a: np.broadcast_to(a[:1], a.shape), states)
        runs["frozen"] = score(frozen, seq, deepest)
        out["runs"][f"capacity_{capacity}"] = runs
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

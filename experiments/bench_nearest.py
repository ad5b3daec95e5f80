"""Benchmark of the two-nearest search (:mod:`deformjax.gng.nearest`); prints one JSON object.

Three ways to find each point's closest and second-closest active node, on the squeezed cuboid's
first frame with M = 128 slots of which ``--active`` hold nodes:

* ``packed``: ``nearest_two`` (the packed-key running top-2, what BC-GNG runs);
* ``exact``: ``nearest_two(exact=True)`` (the exact (value, index) running top-2);
* ``argmin2``: the ``[N, M]`` matrix of direct squared differences and two ``argmin`` passes (the
  second with the winner masked out), the straightforward form the other two replace.

Each is jitted; times are medians of ``--repeats`` calls after a warm-up (compilation) call, with
the fastest repeat beside them (the machine is shared). ``ratio_to_packed`` divides each median by
the packed search's, measured in the same run. ``agree`` checks that the three return the same
winners (the packed keys may break near-ties differently: that fraction is reported, not hidden).
Run: ``python experiments/bench_nearest.py [--points 10000] [--repeats 30]``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from deformjax.gng import nearest, shapes


def argmin2(points, positions, node_mask):
    """s1, s2 by two argmin passes over the [N, M] matrix of direct squared differences (summed
    one coordinate at a time, so nothing of size [N, M, D] is built)."""
    d2 = sum((points[:, d, None] - positions[None, :, d]) ** 2 for d in range(points.shape[1]))
    d2 = jnp.where(node_mask[None, :], d2, jnp.inf)
    s1 = jnp.argmin(d2, axis=1)
    d2 = jnp.where(jnp.arange(d2.shape[1])[None, :] == s1[:, None], jnp.inf, d2)
    return s1.astype(jnp.int32), jnp.argmin(d2, axis=1).astype(jnp.int32)


def timed(fn, repeats):
    jax.block_until_ready(fn())  # warm-up: compilation
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return float(np.median(times)), float(np.min(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=10_000, help="N, points per frame")
    ap.add_argument("--capacity", type=int, default=128, help="M, node slots")
    ap.add_argument("--active", type=int, default=100, help="active nodes among the M slots")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if not 2 <= args.active <= args.capacity:
        ap.error(f"--active must be in [2, --capacity={args.capacity}], got {args.active}")

    seq = shapes.squeezed_cuboid(frames=1, n_points=args.points, seed=args.seed)
    points = jnp.asarray(seq.frames[0])
    rng = np.random.default_rng(args.seed)
    slots = np.zeros((args.capacity, 3), np.float32)
    slots[: args.active] = seq.frames[0][rng.choice(args.points, args.active, replace=False)]
    positions = jnp.asarray(slots)
    node_mask = jnp.asarray(np.arange(args.capacity) < args.active)

    packed = jax.jit(lambda p, x, m: nearest.nearest_two(p, x, m, exact=False))
    exact = jax.jit(lambda p, x, m: nearest.nearest_two(p, x, m, exact=True))
    plain = jax.jit(argmin2)
    runs = {
        "packed": lambda: packed(points, positions, node_mask),
        "exact": lambda: exact(points, positions, node_mask),
        "argmin2": lambda: plain(points, positions, node_mask),
    }
    out = {
        "N": args.points,
        "M": args.capacity,
        "active": args.active,
        "repeats": args.repeats,
        "device": str(jax.devices()[0]),
        "load_average": list(os.getloadavg()),
    }
    for name, fn in runs.items():
        median, best = timed(fn, args.repeats)
        out[f"{name}_ms"] = 1e3 * median
        out[f"{name}_best_ms"] = 1e3 * best
    for name in runs:
        out[f"{name}_ratio_to_packed"] = out[f"{name}_ms"] / out["packed_ms"]
    w_packed, w_exact = runs["packed"](), runs["exact"]()
    s1, s2 = (np.asarray(a) for a in runs["argmin2"]())
    out["agree"] = {
        "exact_vs_argmin2": bool(
            (np.asarray(w_exact.s1) == s1).all() and (np.asarray(w_exact.s2) == s2).all()
        ),
        "packed_s1_same_fraction": float(np.mean(np.asarray(w_packed.s1) == s1)),
        "packed_s2_same_fraction": float(np.mean(np.asarray(w_packed.s2) == s2)),
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

"""QE against node count while growing frame 1: thesis GROWING (Alg. 1-3) vs batched GROWING.

On a 10 000-point small-sponge cloud (top face + four sides of a 0.07 x 0.07 x 0.04 m box) both
growth phases run from the same two-node start, one iteration at a time through the library's own
iteration functions (``online.growth_iteration``: lambda samples then one new node;
``batch.batch_growth_iteration``: one batch update then several new nodes), recording the
quantization error (Eq. 3.1) and node count after each iteration. ``fit`` is then timed to each
QE_max of the thesis (0.007, 0.005, 0.003 m). Writes ``qe_vs_nodes.png`` and ``qe_vs_nodes.json``.

Run: ``python experiments/growth_qe_vs_nodes.py --out runs/gng_growth``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from deformjax import gng
from deformjax.gng import batch, nearest, online, shapes
from deformjax.gng.api import compact, sanitize
from deformjax.gng.state import init_graph


def curve(cfg, points, mask, key, qe_floor):
    points, mask = sanitize(jnp.asarray(points), jnp.asarray(mask))
    compact_points, n_valid = compact(points, mask)
    k_init, k_loop = jax.random.split(key)
    state = init_graph(compact_points, n_valid, k_init, cfg)
    qe_of = jax.jit(lambda s: gng.quantization_error(s.positions, s.node_mask, points, mask))
    if cfg.growth == "thesis":
        it_fn = jax.jit(lambda s, k: online.growth_iteration(s, compact_points, n_valid, k, cfg))
    else:

        def it_fn(s, k, _f=jax.jit(lambda s: _batch_it(s, points, mask, n_valid, cfg))):
            return _f(s)

    rows, qe, it = [], float(qe_of(state)), 0
    rows.append((int(state.node_mask.sum()), qe, 0))
    while qe > qe_floor and it < 5000:
        state, saturated = it_fn(state, jax.random.fold_in(k_loop, it))
        qe, it = float(qe_of(state)), it + 1
        rows.append((int(state.node_mask.sum()), qe, it))
        if bool(saturated):
            break
    return rows


def _batch_it(state, points, mask, n_valid, cfg):
    w = nearest.nearest_two(points, state.positions, state.node_mask)
    qe = nearest.masked_mean(w.d1, mask)
    return batch.batch_growth_iteration(
        state, w, qe, points, mask, n_valid.astype(jnp.float32), cfg
    )


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/gng_growth")
    parser.add_argument("--points", type=int, default=10000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    points = shapes.box_surface(args.points, seed=args.seed)
    mask = np.ones(len(points), bool)
    key = jax.random.key(args.seed)

    result = {
        "cloud": "small sponge top + sides, 0.07 x 0.07 x 0.04 m",
        "n_points": len(points),
        "curves": {},
        "fit": {},
        "loadavg": os.getloadavg(),
    }
    for growth in ("thesis", "batch"):
        cfg = gng.Config.thesis("bcgng", growth=growth, capacity=320, qe_max=0.003)
        rows = curve(cfg, points, mask, key, qe_floor=0.003)
        result["curves"][growth] = {
            "n_nodes": [r[0] for r in rows],
            "qe_m": [r[1] for r in rows],
            "iteration": [r[2] for r in rows],
        }
        for qe_max, capacity in ((0.007, 128), (0.005, 128), (0.003, 320)):
            c = gng.Config.thesis("bcgng", growth=growth, capacity=capacity, qe_max=qe_max)
            gng.fit(points, mask, c, key)[0].positions.block_until_ready()  # compile
            times = []
            for r in range(3):
                t = time.perf_counter()
                state, info = gng.fit(points, mask, c, jax.random.fold_in(key, r))
                state.positions.block_until_ready()
                times.append(time.perf_counter() - t)
            result["fit"].setdefault(growth, {})[str(qe_max)] = {
                "ms": 1e3 * float(np.median(times)),
                "n_nodes": int(info.n_nodes),
                "qe_m": float(info.qe),
                "iterations": int(info.iterations),
                "capacity": capacity,
            }

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax_it) = plt.subplots(1, 2, figsize=(11, 4))
    for growth, style in (("thesis", "-"), ("batch", "o-")):
        c = result["curves"][growth]
        label = {"thesis": "thesis GROWING (1 node / lambda samples)", "batch": "batched GROWING"}[
            growth
        ]
        ax.plot(c["n_nodes"], np.asarray(c["qe_m"]) * 1e3, style, ms=3, label=label)
        ax_it.plot(
            np.maximum(c["iteration"], 1), np.asarray(c["qe_m"]) * 1e3, style, ms=3, label=label
        )
    for a in (ax, ax_it):
        for qe_max in (7, 5, 3):
            a.axhline(qe_max, color="grey", lw=0.6, ls=":")
        a.set_ylabel("quantization error QE (mm)")
        a.set_yscale("log")
        a.legend(fontsize=8)
    ax.set_xlabel("nodes")
    ax.set_title(f"QE vs nodes, {len(points)}-point small-sponge cloud", fontsize=10)
    ax_it.set_xscale("log")
    ax_it.set_xlabel("growth iterations")
    ax_it.set_title(
        "QE vs iterations (thesis: 100 samples + 1 node; batch: 1 update + k nodes)", fontsize=9
    )
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "qe_vs_nodes.png"), dpi=120)
    with open(os.path.join(args.out, "qe_vs_nodes.json"), "w") as f:
        json.dump(result, f, indent=1)
    print(json.dumps(result["fit"], indent=1))


if __name__ == "__main__":
    main()

"""Benchmark of deformjax.gng on the squeezed-cuboid sequence; prints one JSON object.

For N in {2 000, 10 000} points and M = 128 node slots:

* BC-GNG: ms per ADAPTATION iteration (one two-nearest pass + one Eq. 3.5-3.7 update), ms per
  tracked frame (``track`` over frames 2..T with ``init`` = frame 1's graph, divided by T - 1),
  iterations per frame, and the same BC-GNG frame loop in vectorised NumPy (below) timed
  in the same run, with the ratio;
* first-frame time and node count for thesis GROWING and batched GROWING (``fit``);
* C-GNG and GNG ms per frame (``track`` over frames 2-6 from frame 1's graph; GNG refits each);
* ``qe_sweep``: the wall time of a QE_max sweep from a cold start (BC-GNG ``track`` at 7, 5 and
  3 mm, compilation included: the runtime study of Figures 3.13-3.14), where QE_max is traced and
  one program serves the sweep, beside the same sweep with QE_max compiled into each program
  (``api._track`` jitted with the whole Config static), measured first in the same run; the
  tracks of both are compared (equal node masks, largest position difference).

Times are medians of repeats after a warm-up (compilation) call; the fastest repeat is reported
too, because the machine is shared and contention inflates medians (the load average is recorded).
Run: ``python experiments/bench_gng.py [--quick]``.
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
from deformjax.gng import batch, nearest, shapes
from deformjax.gng.api import sanitize

BEST = {}  # label -> fastest repeat (s): under contention the minimum is the steadier number


def timed(fn, repeats, label=None):
    """Median wall time (s) of ``repeats`` calls after one warm-up call, and the last output."""
    out = fn()
    jax.block_until_ready(out)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t)
    if label:
        BEST[label] = float(np.min(times))
    return float(np.median(times)), out


# ----------------------------------------------------------------------------- NumPy BC-GNG
def _numpy_sq_distances(x, node_mask, points):
    """[N, M] squared distances, BLAS expansion with in-place adds (inactive nodes at inf)."""
    d2 = points @ (-2.0 * x.T)
    d2 += ((x * x).sum(1) + np.where(node_mask, 0.0, np.inf).astype(np.float32))[None]
    d2 += (points * points).sum(1)[:, None]
    return d2


def numpy_bcgng_iteration(x, node_mask, adj, ages, points, cfg):
    """The BC-GNG update of deformjax.gng.batch in vectorised NumPy (float32, BLAS distances)."""
    m = len(x)
    d2 = _numpy_sq_distances(x, node_mask, points)
    s1 = np.argmin(d2, axis=1)
    rows = np.arange(len(points))
    d2[rows, s1] = np.inf
    s2 = np.argmin(d2, axis=1)
    d1 = np.linalg.norm(points - x[s1], axis=1)
    mu = d1 - cfg.qe_max
    sigma = cfg.sigma * cfg.qe_max
    w = np.where(mu < 0, 1.0, np.exp(-mu * mu / (2 * sigma * sigma))).astype(np.float32)
    counts = np.bincount(s1, minlength=m).astype(np.float32)
    wsum = np.bincount(s1, weights=w, minlength=m)
    wx = np.stack(
        [np.bincount(s1, weights=w * points[:, d], minlength=m) for d in range(x.shape[1])], 1
    )
    px = np.stack(
        [np.bincount(s1, weights=points[:, d], minlength=m) for d in range(x.shape[1])], 1
    )
    won = counts > 0
    safe = np.maximum(counts, 1)[:, None]
    closest = np.where(won[:, None], (wx - wsum[:, None] * x) / safe, 0)
    linked = (adj & won[None]).astype(np.float32)
    degree = linked.sum(1)
    neighbour = np.where(
        (degree > 0)[:, None], linked @ (px / safe) / np.maximum(degree, 1)[:, None] - x, 0
    )
    x = np.where(node_mask[:, None], x + cfg.eps_b * closest + cfg.eps_n * neighbour, x).astype(
        np.float32
    )
    n = counts.astype(np.int64)
    ages = np.where(adj, ages + n[:, None] + n[None], 0)
    pair = s1[s1 != s2] * m + s2[s1 != s2]
    pairs = np.bincount(pair, minlength=m * m).reshape(m, m) > 0
    pairs |= pairs.T
    ages[pairs] = 0
    adj = (adj | pairs) & (ages <= cfg.max_age)
    ages = np.where(adj, ages, 0)
    return x, adj, ages


def numpy_qe(x, node_mask, points):
    d2 = _numpy_sq_distances(x, node_mask, points)
    return float(np.sqrt(np.maximum(d2.min(1), 0)).mean())


def numpy_bcgng_frame(x, node_mask, adj, ages, points, cfg):
    """Alg. 5 lines 6-8 in NumPy: at least min_iters updates, then while QE > QE_max."""
    qe, it = numpy_qe(x, node_mask, points), 0
    while it < cfg.min_iters or (qe > cfg.qe_max and it < cfg.max_iters):
        x, adj, ages = numpy_bcgng_iteration(x, node_mask, adj, ages, points, cfg)
        qe, it = numpy_qe(x, node_mask, points), it + 1
    return x, adj, ages, it


# ----------------------------------------------------------------------------- benchmark
def bench_n(n, frames, repeats, key):
    out = {}
    seq = shapes.squeezed_cuboid(frames=frames, n_points=n, seed=0)
    bc = gng.Config.thesis("bcgng", growth="batch")
    frames_j, masks_j = jnp.asarray(seq.frames), jnp.asarray(seq.masks)

    # BC-GNG: frame 1 grown by fit, then frames 2..T tracked from it (track with init=)
    s0, _ = gng.fit(frames_j[0], masks_j[0], bc, key)
    t_track, (states, infos) = timed(
        lambda: gng.track(frames_j[1:], masks_j[1:], bc, key, init=s0), repeats, "track"
    )
    iters = np.asarray(infos.iterations)
    out["bcgng"] = {
        "ms_per_tracked_frame": 1e3 * t_track / (frames - 1),
        "iterations_per_frame_mean": float(iters.mean()),
        "iterations_per_frame_median": float(np.median(iters)),
        "frames_with_one_iteration": float(np.mean(iters == 1)),
        "qe_mean_m": float(np.nanmean(np.asarray(infos.qe))),
        "n_nodes": int(infos.n_nodes[0]),
    }
    # one ADAPTATION iteration on frame 2 from frame 1's graph
    pts, msk = sanitize(frames_j[1], masks_j[1])
    tx = bc.optimizer_transform()

    @jax.jit
    def one_iteration(state, points, mask):
        w = nearest.nearest_two(points, state.positions, state.node_mask)
        new, _ = batch.batch_update(
            state,
            points,
            mask,
            w,
            eps_b=bc.eps_b,
            eps_n=bc.eps_n,
            max_age=bc.max_age,
            qe_max=bc.qe_max,
            sigma_m=bc.sigma * bc.qe_max,
            remove_isolated=False,
            tx=tx,
        )
        return new

    @jax.jit
    def nearest_only(state, points):
        return nearest.nearest_two(points, state.positions, state.node_mask)

    t_iter, _ = timed(lambda: one_iteration(s0, pts, msk), 5 * repeats, "iteration")
    t_near, _ = timed(lambda: nearest_only(s0, pts), 5 * repeats, "nearest")
    out["bcgng"]["ms_per_adaptation_iteration"] = 1e3 * t_iter
    out["bcgng"]["ms_two_nearest_search"] = 1e3 * t_near
    out["bcgng"]["fastest_repeat"] = {
        "ms_per_tracked_frame": 1e3 * BEST["track"] / (frames - 1),
        "ms_per_adaptation_iteration": 1e3 * BEST["iteration"],
        "ms_two_nearest_search": 1e3 * BEST["nearest"],
    }

    # NumPy: the same frame loop on the same graphs, every frame after the first
    x0 = np.asarray(s0.positions)
    nm, adj0, ages0 = (
        np.asarray(s0.node_mask),
        np.asarray(s0.adjacency),
        np.asarray(s0.ages).astype(np.int64),
    )
    np_frames = [seq.frames[t][seq.masks[t]] for t in range(frames)]
    t_np_iter, _ = timed(
        lambda: numpy_bcgng_iteration(x0, nm, adj0, ages0, np_frames[1], bc),
        3 * repeats,
        "numpy_iteration",
    )

    def numpy_track():
        x, adj, ages, its = x0, adj0, ages0, []
        for t in range(1, frames):
            x, adj, ages, it = numpy_bcgng_frame(x, nm, adj, ages, np_frames[t], bc)
            its.append(it)
        return its

    t_np_track, np_iters = timed(numpy_track, max(1, repeats // 2), "numpy_track")
    x_np = numpy_bcgng_iteration(x0, nm, adj0, ages0, np_frames[1], bc)[0]
    x_jax = np.asarray(one_iteration(s0, pts, msk).positions)
    out["numpy_bcgng"] = {
        "ms_per_tracked_frame": 1e3 * t_np_track / (frames - 1),
        "ms_per_adaptation_iteration": 1e3 * t_np_iter,
        "iterations_per_frame_mean": float(np.mean(np_iters)),
        "max_abs_difference_to_jax_after_one_iteration_m": float(np.abs(x_np - x_jax)[nm].max()),
        "fastest_repeat": {
            "ms_per_tracked_frame": 1e3 * BEST["numpy_track"] / (frames - 1),
            "ms_per_adaptation_iteration": 1e3 * BEST["numpy_iteration"],
        },
    }
    out["speedup_vs_numpy_per_frame"] = (
        out["numpy_bcgng"]["ms_per_tracked_frame"] / out["bcgng"]["ms_per_tracked_frame"]
    )
    out["speedup_vs_numpy_per_iteration"] = (
        out["numpy_bcgng"]["ms_per_adaptation_iteration"]
        / out["bcgng"]["ms_per_adaptation_iteration"]
    )

    # first frame: thesis vs batch GROWING (BC-GNG settings)
    out["first_frame"] = {}
    for growth in ("thesis", "batch"):
        cfg = gng.Config.thesis("bcgng", growth=growth)
        t, (_, info) = timed(lambda: gng.fit(frames_j[0], masks_j[0], cfg, key), repeats)
        out["first_frame"][growth] = {
            "ms": 1e3 * t,
            "n_nodes": int(info.n_nodes),
            "qe_m": float(info.qe),
            "iterations": int(info.iterations),
        }

    # C-GNG and GNG per frame (a few frames; C-GNG excludes its first, grown frame)
    few = min(frames, 6)
    for method in ("cgng", "gng"):
        cfg = gng.Config.thesis(method, growth="thesis")
        first, _ = gng.fit(frames_j[0], masks_j[0], cfg, key)
        t_all, (_, inf) = timed(
            lambda: gng.track(frames_j[1:few], masks_j[1:few], cfg, key, init=first),
            max(1, repeats // 2),
        )
        out[method] = {
            "ms_per_frame": 1e3 * t_all / (few - 1),
            "qe_mean_m": float(np.nanmean(np.asarray(inf.qe))),
            "iterations_mean": float(np.mean(np.asarray(inf.iterations))),
            "n_nodes_mean": float(np.mean(np.asarray(inf.n_nodes))),
        }
    return out


def qe_sweep(n, frames, key, qes=(0.007, 0.005, 0.003)):
    """Cold-start wall time (s) of BC-GNG tracks at every QE_max of ``qes``: compiled once
    (``gng.track``, QE_max traced) against once per QE_max (the static-Config reference); a
    capacity no other part of this run uses (96) keeps both caches cold."""
    from deformjax.gng import api

    seq = shapes.squeezed_cuboid(frames=frames, n_points=n, seed=0)
    base = gng.Config.thesis("bcgng", growth="batch", capacity=96)

    def sweep(run):
        t = time.perf_counter()
        out = [jax.block_until_ready(run(base.replace(qe_max=q))) for q in qes]
        return time.perf_counter() - t, out

    static = jax.jit(api._track, static_argnames="cfg")
    t_ref, ref = sweep(lambda c: static(seq.frames, seq.masks, key, None, cfg=c))
    t_new, new = sweep(lambda c: gng.track(seq.frames, seq.masks, c, key))
    masks_equal = all(
        np.array_equal(np.asarray(a[0].node_mask), np.asarray(b[0].node_mask))
        for a, b in zip(ref, new, strict=True)
    )
    diff = max(
        float(np.max(np.abs(np.asarray(a[0].positions) - np.asarray(b[0].positions))))
        for a, b in zip(ref, new, strict=True)
    )
    return {
        "qe_max_m": list(qes),
        "points": n,
        "frames": frames,
        "sweep_s_compiled_once": t_new,
        "sweep_s_compiled_per_qe_max": t_ref,
        "ratio_to_compiled_per_qe_max": t_new / t_ref,
        "node_masks_equal": masks_equal,
        "max_position_difference_m": diff,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames and repeats")
    parser.add_argument("--sizes", type=int, nargs="+", default=[2000, 10000])
    args = parser.parse_args()
    frames, repeats = (12, 3) if args.quick else (40, 5)
    key = jax.random.key(0)
    result = {
        "machine": {
            "cpus": os.cpu_count(),
            "loadavg_start": os.getloadavg(),
            "jax": jax.__version__,
            "backend": jax.default_backend(),
        },
        "capacity": 128,
        "frames": frames,
        "repeats": repeats,
        "qe_max_m": 0.005,
    }
    result["qe_sweep"] = qe_sweep(2000, frames, key)  # first: its compiles must be cold
    for n in args.sizes:
        result[f"N={n}"] = bench_n(n, frames, repeats, key)
    result["machine"]["loadavg_end"] = os.getloadavg()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()

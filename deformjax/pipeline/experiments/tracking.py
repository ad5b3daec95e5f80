"""The Chapter 3 experiments: each draws one thesis figure group from the cached stages, writes
its JSON record and fills its slice of ``metrics.json`` (:mod:`deformjax.pipeline.schema`).

* :func:`exp_sequences` -- Figures 3.10-3.12 (and 4.6, drawn by
  :func:`~deformjax.pipeline.experiments.dynamics.augmented_graph_figure`) and the perception
  scores.
* :func:`exp_runtime` -- Figures 3.13-3.14: per-frame runtime at every QE_max of the sweep.
* :func:`exp_displacement` -- Figure 3.15 and the smoothness numbers.
* :func:`exp_correspondence` -- Figures 3.16-3.18, the region-correspondence error and the drift
  from the material beside the frozen graph's (beyond the thesis, which judged it by eye).
"""

from __future__ import annotations

import numpy as np

from deformjax.gng.plot import THESIS_VIEW, plot_graph_sequence
from deformjax.pipeline import figures
from deformjax.pipeline import metrics as M
from deformjax.pipeline.context import Context
from deformjax.pipeline.experiments.dynamics import augmented_graph_figure
from deformjax.pipeline.observe import load_observation, observe
from deformjax.pipeline.presets import flow_methods
from deformjax.pipeline.schema import (
    ExperimentResult,
    RuntimeStats,
    TrackingQuality,
    pick,
)
from deformjax.pipeline.stages import StageError
from deformjax.pipeline.track import load_track, track

LOCAL_NODES = 6  # Figures 3.16-3.18 show nodes 1-6
THESIS_METHODS = (("gng", "10", "16"), ("cgng", "11", "17"), ("bcgng", "12", "18"))
"""Each thesis method with its graph-sequence (3.10-3.12) and local-node figure (3.16-3.18)."""


def exp_runtime(ctx: Context) -> ExperimentResult:
    """Figures 3.13-3.14: per-frame runtime of each method at each QE_max on the first trajectory
    of the figure object."""
    p, obj = ctx.preset, ctx.preset.figure_object
    seed = p.seeds[0]
    obs = observe(ctx, obj, seed)
    seconds, means, table = {}, {}, {}
    for qe in p.qe_sweep:
        seconds[qe], means[qe] = {}, {}
        for method in p.methods:
            r = track(ctx, obs, obj, seed, method, qe)
            s = load_track(r).extra["seconds_per_frame"]
            seconds[qe][method] = s
            means[qe][method] = r.info["ms_per_frame"] / 1e3
            table.setdefault(method, {})[f"{qe:g}"] = r.info
    figs = {
        "fig3_13_runtime_sequence": figures.plot_runtime_sequence(
            ctx.figure("fig3_13_runtime_sequence"), seconds
        ),
        "fig3_14_runtime_mean": figures.plot_runtime_mean(
            ctx.figure("fig3_14_runtime_mean"), means
        ),
    }
    record = {
        "object": obj,
        "seed": seed,
        "by_method": table,
        "seconds_per_frame": {
            f"{q:g}": {m: s.tolist() for m, s in v.items()} for q, v in seconds.items()
        },
    }
    ctx.write_json("runtime", record)
    by_qe = {
        m: {"by_qe": {q: pick(RuntimeStats, info) for q, info in v.items()}}
        for m, v in table.items()
    }
    return ExperimentResult(record, figs, {"tracking": by_qe})


def tracking_quality(ctx: Context, obj: str, seeds) -> dict:
    """Correspondence, drift from the material (beside the frozen graph's) and smoothness of each
    method at QE_max on ``seeds`` of ``obj`` (means over trajectories, :class:`TrackingQuality`;
    the flow-guided methods of the preset's ``motion`` too), plus the arrays of the first
    trajectory for the figures."""
    p = ctx.preset
    out, arrays = {}, {}
    for method in p.methods + flow_methods(p):
        per = []
        for i, seed in enumerate(seeds):
            obs = observe(ctx, obj, seed)
            r = track(ctx, obs, obj, seed, method, p.qe_max)
            tr, d = load_track(r), load_observation(obs)
            per.append(
                {
                    "correspondence_mm": M.correspondence_mm(
                        tr.positions, tr.node_mask, d["particles"], k=p.correspondence_k
                    ),
                    **M.drift_mm(tr.positions, tr.node_mask, d["particles"], p.correspondence_k),
                    "smoothness": M.smoothness_mm(tr.positions, tr.node_mask),
                    "smoothness_global": M.smoothness_mm(
                        M.global_displacement(tr.positions, tr.node_mask)[:, None],
                        np.ones((tr.num_frames, 1), bool),
                    ),
                    **pick(RuntimeStats, r.info),
                }
            )
            if i == 0:
                arrays[method] = (tr, d)
        means = {k: float(np.mean([q[k] for q in per])) for k in per[0]}
        out[method] = pick(TrackingQuality, {**means, "trajectories": len(per)})
    return {"summary": out, "arrays": arrays}


def exp_displacement(ctx: Context) -> ExperimentResult:
    """Figure 3.15: global (centroid) and local (node 1) displacement of GNG, C-GNG and BC-GNG on
    the figure object, with the smoothness number (RMS second difference, mm) of each."""
    p, obj = ctx.preset, ctx.preset.figure_object
    q = tracking_quality(ctx, obj, p.seeds[: p.eval_trajectories])
    summary, arrays = q["summary"], q["arrays"]
    glob = {m: M.global_displacement(tr.positions, tr.node_mask) for m, (tr, _) in arrays.items()}
    loc = {
        m: M.local_displacement(tr.positions, tr.node_mask, [0])[:, 0]
        for m, (tr, _) in arrays.items()
    }
    figs = {
        "fig3_15_displacement": figures.plot_displacement(
            ctx.figure("fig3_15_displacement"),
            glob,
            loc,
            smoothness={m: summary[m]["smoothness"] for m in summary},
        )
    }
    record = {
        "object": obj,
        "methods": {
            m: {k: summary[m][k] for k in ("smoothness", "smoothness_global")} for m in summary
        },
        "global_displacement_m": {m: v.tolist() for m, v in glob.items()},
        "local_displacement_node1_m": {
            m: np.nan_to_num(v, nan=0.0).tolist() for m, v in loc.items()
        },
    }
    ctx.write_json("displacement", record)
    return ExperimentResult(record, figs, {})  # its numbers are the correspondence study's


def exp_correspondence(ctx: Context) -> ExperimentResult:
    """Figures 3.16-3.18: local displacement of nodes 1-6 of each method, with the nodes'
    ground-truth material anchors, and the region-correspondence error and the drift from the
    material beside the frozen graph's (mm) of all three variants and the flow-guided BC-GNG of
    ``motion="flow"`` (on every object of the preset; the figures show the figure object)."""
    p, obj = ctx.preset, ctx.preset.figure_object
    q = tracking_quality(ctx, obj, p.seeds[: p.eval_trajectories])
    summary, arrays = q["summary"], q["arrays"]
    figs, per_frame = {}, {}
    for method, _, num in THESIS_METHODS:
        if method not in arrays:
            continue
        tr, d = arrays[method]
        nodes = list(range(min(LOCAL_NODES, tr.positions.shape[1])))
        local = M.local_displacement(tr.positions, tr.node_mask, nodes)
        anchors = M.material_anchors(
            tr.positions, tr.node_mask, d["particles"], k=p.correspondence_k
        )
        # the anchors relative to their own centroid, as the nodes are relative to theirs
        ref = anchors[:, nodes] - np.nanmean(anchors, axis=1)[:, None, :]
        name = f"fig3_{num}_{method}_nodes"
        figs[name] = figures.plot_local_nodes(
            ctx.figure(name),
            local,
            method,
            reference=ref,
            correspondence=summary[method]["correspondence_mm"],
            figure_number=f"3.{num}",
        )
        per_frame[method] = M.correspondence_per_frame_mm(
            tr.positions, tr.node_mask, d["particles"], k=p.correspondence_k
        )
    for method in flow_methods(p):
        tr, d = arrays[method]
        per_frame[method] = M.correspondence_per_frame_mm(
            tr.positions, tr.node_mask, d["particles"], k=p.correspondence_k
        )
    figs["correspondence"] = figures.plot_correspondence(
        ctx.figure("correspondence"),
        per_frame,
        {m: summary[m]["correspondence_mm"] for m in per_frame},
    )
    by_object = {
        other: tracking_quality(ctx, other, p.seeds[: p.eval_trajectories])["summary"]
        for other in p.objects
        if other != obj
    }
    record = {
        "object": obj,
        "k": p.correspondence_k,
        "methods": summary,
        "by_object": by_object,
        "correspondence_per_frame_mm": {
            m: np.nan_to_num(v, nan=0.0).tolist() for m, v in per_frame.items()
        },
    }
    ctx.write_json("correspondence", record)
    tracking = {**summary, "k": p.correspondence_k}
    if by_object:
        tracking["by_object"] = by_object
    return ExperimentResult(record, figs, {"tracking": tracking})


def exp_sequences(ctx: Context) -> ExperimentResult:
    """Figures 3.10-3.12: point cloud and graph of each method at a few frames (3-D), the
    augmented graph of Figure 4.6, and the perception scores of the first trajectory."""
    p, obj = ctx.preset, ctx.preset.figure_object
    seed = p.seeds[0]
    obs = observe(ctx, obj, seed)
    d = load_observation(obs)
    T = d["points"].shape[0]
    frame_ids = np.linspace(0, T - 1, p.figure_frames).round().astype(int)
    figs, record = {}, {"object": obj, "seed": seed, "frames": frame_ids.tolist()}
    for method, num, _ in THESIS_METHODS:
        if method not in p.methods:
            continue
        tr = load_track(track(ctx, obs, obj, seed, method, p.qe_max))
        name = f"fig3_{num}_{method}_sequence"
        figs[name] = plot_graph_sequence(
            ctx.figure(name),
            tr.positions,
            tr.node_mask,
            tr.adjacency,
            frame_ids,
            points=d["points"],
            points_mask=d["points_mask"],
            title=f"{figures.METHOD_LABELS[method]}: {obj}, QE_max {p.qe_max:g} m (Fig. 3.{num})",
            view=THESIS_VIEW,
        )
        record[method] = {"nodes": tr.node_mask[frame_ids].sum(1).tolist()}
    record["perception"] = obs.info
    failures = {}
    try:
        f46, record["fig4_6"] = augmented_graph_figure(ctx, obj, frame_ids)
        figs.update(f46)
    except StageError as err:
        failures["sequences (Fig. 4.6)"] = str(err)
    ctx.write_json("sequences", record)
    return ExperimentResult(record, figs, {"perception": obs.info}, failures)

"""The Chapter 4 experiments: each draws one thesis figure group from the cached stages, writes
its JSON record and fills its slice of ``metrics.json`` (:mod:`deformjax.pipeline.schema`).

* :func:`augmented_graph_figure` -- Figure 4.6: the tracked graph with its contact nodes and
  contact edges (drawn with the graph sequences of Figures 3.10-3.12).
* :func:`exp_training` -- Figures 4.7-4.8: training and validation loss of IN and PropNet.
* :func:`exp_rollout` -- Figure 4.9: rollout error per frame for each observation interval T,
  beside v = 0 (nothing moves).
"""

from __future__ import annotations

import numpy as np

from deformjax.gng.plot import THESIS_VIEW, plot_graph_sequence
from deformjax.pipeline import figures
from deformjax.pipeline import metrics as M
from deformjax.pipeline.context import Context, require
from deformjax.pipeline.dataset import dataset, load_dataset
from deformjax.pipeline.rollout import rollout
from deformjax.pipeline.schema import (
    ExperimentResult,
    RolloutMetrics,
    RolloutPhaseMetrics,
    TrainingMetrics,
    pick,
)
from deformjax.pipeline.stages import load_npz
from deformjax.pipeline.train import train


def augmented_graph_figure(ctx: Context, obj: str, frame_ids) -> tuple[dict, dict]:
    """Figure 4.6: the graph of trajectory 1 with its contact nodes and contact edges (Sec. 4.1)."""
    G = require("deformjax.dynamics.graph", "dataset", "dynamics")
    ds = load_dataset(dataset(ctx, obj))
    traj = ds.trajectories[0]
    layout = traj.layout
    Mo, C = int(layout.num_object), int(layout.num_contact)
    pos, mask = np.asarray(traj.positions), np.asarray(traj.node_mask)
    T = pos.shape[0]
    adj = np.zeros((T, Mo, Mo), bool)
    cedges = np.zeros((T, C, Mo), bool)
    for t in frame_ids:
        s, r, e = (
            np.asarray(x)[t]
            for x in (traj.object_senders, traj.object_receivers, traj.object_edge_mask)
        )
        adj[t, s[e], r[e]] = True
        cs, cr, cm = (
            np.asarray(x) for x in G.contact_edges(pos[t, : Mo + C], mask[t, : Mo + C], layout)
        )
        cedges[t, cs[cm] - Mo, cr[cm]] = True
    path = plot_graph_sequence(
        ctx.figure("fig4_6_augmented_graph"),
        pos[:, :Mo],
        mask[:, :Mo],
        adj,
        frame_ids,
        contacts=pos[:, Mo : Mo + C],
        contact_edges=cedges,
        title=f"Augmented graph: {obj} + contact nodes (red), contact radius "
        f"{layout.contact_radius * 100:g} cm (Fig. 4.6)",
        view=THESIS_VIEW,
    )
    counts = cedges[np.asarray(frame_ids)].sum(axis=(1, 2)).tolist()
    return {"fig4_6_augmented_graph": path}, {"contact_edges": counts}


def exp_training(ctx: Context) -> ExperimentResult:
    """Figures 4.7-4.8: training and validation velocity MSE (m^2/s^2) of IN and PropNet per epoch
    on the figure object (every object of the preset is trained; the others go in ``by_object``)."""
    p = ctx.preset
    per_object = {}
    for obj in p.objects:
        ds = dataset(ctx, obj)
        per_object[obj] = {m: train(ctx, ds, obj, m).info for m in p.models}
        per_object[obj]["dataset"] = ds.info
    obj = p.figure_object
    hist = {
        m: {"train": per_object[obj][m]["train_mse"], "val": per_object[obj][m]["val_mse"]}
        for m in p.models
    }
    figs = {
        "fig4_7_training": figures.plot_loss_curves(
            ctx.figure("fig4_7_training"), hist, panels="model"
        ),
        "fig4_8_in_vs_propnet": figures.plot_loss_curves(
            ctx.figure("fig4_8_in_vs_propnet"), hist, panels="split"
        ),
    }
    record = {
        "object": obj,
        "models": per_object[obj],
        "by_object": {o: v for o, v in per_object.items() if o != obj},
    }
    ctx.write_json("training", record)
    dynamics = {m: pick(TrainingMetrics, per_object[obj][m]) for m in p.models}
    dynamics["dataset"] = per_object[obj]["dataset"]
    if record["by_object"]:
        dynamics["by_object"] = record["by_object"]
    return ExperimentResult(record, figs, {"dynamics": dynamics})


def exp_rollout(ctx: Context) -> ExperimentResult:
    """Figure 4.9: node position RMSE per frame of IN and PropNet rollouts that get a fresh observed
    graph every T frames, on a test trajectory of the figure object, with the 1 mm line and the
    free-running horizon; numbers over every test trajectory of every object."""
    p = ctx.preset
    per_object, curves = {}, {}
    for obj in p.objects:
        ds = dataset(ctx, obj)
        per_object[obj] = {}
        for m in p.models:
            r = rollout(ctx, ds, train(ctx, ds, obj, m), obj, m)
            per_object[obj][m] = r.info
            if obj == p.figure_object:
                d = load_npz(r.file("rmse.npz"))
                curves[m] = {int(T): d["rmse_m"][i, 0] for i, T in enumerate(d["periods"])}
                # v = 0 (nothing moves) on the same trajectory and periods, beside the models
                curves["v0"] = {int(T): d["rmse_v0_m"][i, 0] for i, T in enumerate(d["periods"])}
    obj = p.figure_object
    horizons = {m: {max(curves[m]): M.horizon_frames(curves[m][max(curves[m])])} for m in curves}
    figs = {
        "fig4_9_rollout_rmse": figures.plot_rollout_rmse(
            ctx.figure("fig4_9_rollout_rmse"), curves, horizons=horizons
        )
    }
    record = {
        "object": obj,
        "models": per_object[obj],
        "by_object": {o: v for o, v in per_object.items() if o != obj},
        "figure_trajectory_rmse_m": {
            m: {str(T): v.tolist() for T, v in c.items()} for m, c in curves.items()
        },
    }
    ctx.write_json("rollout", record)
    dynamics = {
        m: {**pick(RolloutMetrics, v), **pick(RolloutPhaseMetrics, v)}
        for m, v in per_object[obj].items()
    }
    if record["by_object"]:
        dynamics["rollout_by_object"] = record["by_object"]
    return ExperimentResult(record, figs, {"dynamics": dynamics})

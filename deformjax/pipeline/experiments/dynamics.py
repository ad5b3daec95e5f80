"""The Chapter 4 experiments: each draws one thesis figure group from the cached stages, writes
its JSON record and fills its slice of ``metrics.json`` (:mod:`deformjax.pipeline.schema`).

* :func:`augmented_graph_figure` -- Figure 4.6: the tracked graph with its contact nodes and
  contact edges (drawn with the graph sequences of Figures 3.10-3.12).
* :func:`exp_training` -- Figures 4.7-4.8: training and validation loss of IN and PropNet.
* :func:`exp_rollout` -- Figure 4.9: rollout error per frame for each observation interval T,
  beside v = 0 (nothing moves).

Each model learns from, and is rolled out on, the dataset of its own tracks
(:func:`~deformjax.pipeline.dataset.model_dataset`); ``dynamics.<model>.tracks`` says which.
Where the models' tracks differ, v = 0 is drawn once per kind of track (each model's error is
against its own tracked nodes), and the material scores are the common reference.
"""

from __future__ import annotations

import numpy as np

from deformjax.gng.plot import THESIS_VIEW, plot_graph_sequence
from deformjax.pipeline import figures
from deformjax.pipeline import metrics as M
from deformjax.pipeline.context import Context, require
from deformjax.pipeline.dataset import dataset, load_dataset, model_dataset
from deformjax.pipeline.rollout import rollout
from deformjax.pipeline.schema import (
    ExperimentResult,
    ModelTracks,
    RolloutMetrics,
    RolloutPhaseMetrics,
    TrainingMetrics,
    pick,
)
from deformjax.pipeline.stages import load_npz
from deformjax.pipeline.train import train_models


def augmented_graph_figure(ctx: Context, obj: str, frame_ids) -> tuple[dict, dict]:
    """Figure 4.6: the graph of trajectory 1 with its contact nodes and contact edges (Sec. 4.1),
    from the first of the preset's :attr:`~deformjax.pipeline.presets.Preset.dynamics_methods`
    (its ``dynamics_method`` when a model learns from it: the thesis' BC-GNG tracks)."""
    G = require("deformjax.dynamics.graph", "dataset", "dynamics")
    ds = load_dataset(dataset(ctx, obj, ctx.preset.dynamics_methods[0]))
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


def v0_panel(preset, model: str) -> str:
    """The Figure 4.9 panel of v = 0 beside ``model``: ``"v0"`` on the preset's first tracks
    (:attr:`~deformjax.pipeline.presets.Preset.dynamics_methods`), ``"v0_<method>"`` on
    another model's."""
    method = preset.dynamics_method_for(model)
    return "v0" if method == preset.dynamics_methods[0] else f"v0_{method}"


def exp_training(ctx: Context) -> ExperimentResult:
    """Figures 4.7-4.8: training and validation velocity MSE (m^2/s^2) of IN and PropNet per epoch
    on the figure object (every object of the preset is trained; the others go in ``by_object``)."""
    p = ctx.preset
    datasets = {
        obj: {method: dataset(ctx, obj, method) for method in p.dynamics_methods}
        for obj in p.objects
    }
    items = [
        (obj, m, datasets[obj][p.dynamics_method_for(m)]) for obj in p.objects for m in p.models
    ]
    trained = dict(zip(((obj, m) for obj, m, _ in items), train_models(ctx, items), strict=True))
    per_object = {}
    for obj in p.objects:
        per_object[obj] = {
            m: {**trained[obj, m].info, "tracks": p.dynamics_method_for(m)} for m in p.models
        }
        # the first of Preset.dynamics_methods' datasets (the preset's own tracks when a model
        # learns from them), and every dataset by its tracks
        per_object[obj]["dataset"] = next(iter(datasets[obj].values())).info
        per_object[obj]["datasets"] = {method: r.info for method, r in datasets[obj].items()}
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
    dynamics = {
        m: {**pick(TrainingMetrics, per_object[obj][m]), **pick(ModelTracks, per_object[obj][m])}
        for m in p.models
    }
    dynamics["dataset"] = per_object[obj]["dataset"]
    dynamics["datasets"] = per_object[obj]["datasets"]
    if record["by_object"]:
        dynamics["by_object"] = record["by_object"]
    return ExperimentResult(record, figs, {"dynamics": dynamics})


def exp_rollout(ctx: Context) -> ExperimentResult:
    """Figure 4.9: node position RMSE per frame of IN and PropNet rollouts that get a fresh observed
    graph every T frames, on a test trajectory of the figure object, with the 1 mm line and the
    free-running horizon; numbers over every test trajectory of every object."""
    p = ctx.preset
    several = len(p.dynamics_methods) > 1
    per_object, curves, panel_tracks = {}, {}, {}
    items = [(obj, m, model_dataset(ctx, obj, m)) for obj in p.objects for m in p.models]
    datasets = {(obj, m): ds for obj, m, ds in items}
    trained = dict(zip(datasets, train_models(ctx, items), strict=True))
    for obj in p.objects:
        per_object[obj] = {}
        for m in p.models:
            r = rollout(ctx, datasets[obj, m], trained[obj, m], obj, m)
            per_object[obj][m] = {**r.info, "tracks": p.dynamics_method_for(m)}
            if obj == p.figure_object:
                d = load_npz(r.file("rmse.npz"))
                curves[m] = {int(T): d["rmse_m"][i, 0] for i, T in enumerate(d["periods"])}
                # v = 0 (nothing moves) on the same trajectory and periods, beside the models:
                # one panel per kind of track, since each model is scored on its own nodes
                v0 = v0_panel(p, m)
                curves[v0] = {int(T): d["rmse_v0_m"][i, 0] for i, T in enumerate(d["periods"])}
                panel_tracks[m] = panel_tracks[v0] = p.dynamics_method_for(m)
    obj = p.figure_object
    horizons = {m: {max(curves[m]): M.horizon_frames(curves[m][max(curves[m])])} for m in curves}
    figs = {
        "fig4_9_rollout_rmse": figures.plot_rollout_rmse(
            ctx.figure("fig4_9_rollout_rmse"),
            curves,
            horizons=horizons,
            tracks=panel_tracks if several else None,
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
        m: {**pick(RolloutMetrics, v), **pick(RolloutPhaseMetrics, v), **pick(ModelTracks, v)}
        for m, v in per_object[obj].items()
    }
    if record["by_object"]:
        dynamics["rollout_by_object"] = record["by_object"]
    return ExperimentResult(record, figs, {"dynamics": dynamics})

"""Deformation dynamics (thesis Chapter 4): graph state, IN / PropNet, training, rollouts.

The modules are named ``training`` and ``rollouts`` so the package's functions ``train`` and
``rollout`` do not shadow them.

Files follow the data's path: ``layout.py`` (the settings, :class:`GraphConfig`, and the static
:class:`GraphLayout`: M object slots, C contact nodes, point dimension D, history, contact radius,
units), ``trajectory.py`` (Section 4.1: track files to per-frame arrays, Savitzky-Golay
velocities), ``graph.py`` (Section 4.1: contact edges, node features, the graph of a frame),
``normalisation.py`` (Section 4.4: min-max, or the z-score), ``models.py`` (Section 4.2:
Algorithms 6-7 as segment-sum message passing in Flax linen), ``data.py`` (Section 4.3: datasets
from track files, split 16/2/2), training (Section 4.4) in ``train_config.py`` (every default),
``objectives.py`` (Eq. 4.1), ``batches.py``, ``train_step.py`` (:class:`TrainState`, the jitted
step), ``train_start.py`` (fresh, fine-tuned or resumed), ``checkpoints.py`` (orbax, the resume
rules, the epoch kept, the per-epoch record, :func:`load_model`) and ``training.py`` (the loop),
``rollouts.py`` (Section 4.4.1: Eq. 4.2 rollouts as one ``lax.scan``, RMSE per frame and the
1 mm horizon; an optional per-step constraint hook, with the table and the pusher's ball in
``constraints.py``). Beyond the thesis: ``scoring.py`` (rollouts scored by contact / rest
phase beside v = 0, against the tracked nodes and the material), ``relational.py`` and
``relational_training.py`` (the relative-geometry learned simulator,
``ModelConfig.relational()``, trained by the same :func:`train`). Any D (3 for RGB-D clouds, 2
for image contours) and any number of contact nodes (3 fingertips, 1 pusher); lengths are in
the track files' units (m or px).

Library use (what ``deformjax reproduce`` calls)::

    from deformjax import dynamics
    ds = dynamics.build_dataset(["a.npz", "b.npz", ...], seed=0)        # Tracks or track files
    dynamics.save_dataset("ds.npz", ds); ds = dynamics.load_dataset("ds.npz")
    ds.layout                 # GraphLayout: M, C contact nodes, D, history, radius, units
    model_cfg = dynamics.ModelConfig.thesis("propnet")                 # or "in"; 491,003 parameters
    model_cfg = model_cfg.fitted_to(ds.layout)     # 2-D tracks: 16 features, 2-D velocities
    # or dynamics.ModelConfig.relational(): the relative-geometry simulator (beyond the thesis)
    result = dynamics.train(ds, model_cfg, dynamics.TrainConfig(), "runs/propnet", resume=True)
    result.history            # per epoch: train_mse, val_mse (normalised), *_phys (m^2/s^2)
    model = dynamics.load_model("runs/propnet")                       # best validation epoch
    r = dynamics.rollout(model.model_cfg, model.params, model.normalisation, tracks, T=800,
                         graph_cfg=model.graph_cfg)
    r.rmse_m, r.horizon_frames                                        # per-frame RMSE, 1 mm horizon
    dynamics.score_rollouts([r], [traj], T)["contact"]["skill"]       # 1 - RMSE / RMSE(v = 0)
"""

from deformjax.dynamics.data import (
    Dataset,
    build_dataset,
    demo_tracks,
    load_dataset,
    save_dataset,
    split_trajectories,
)
from deformjax.dynamics.graph import (
    Graph,
    GraphConfig,
    Normalisation,
    Trajectory,
    concatenate_graphs,
    contact_edges,
    denormalise_features,
    denormalise_targets,
    fit_normalisation,
    node_features,
    normalise_features,
    normalise_graph,
    normalise_targets,
    observed_graph,
    savgol_velocities,
    trajectory_from_tracks,
)
from deformjax.dynamics.layout import GraphLayout
from deformjax.dynamics.models import ModelConfig, PropNet, apply, init_params, num_params
from deformjax.dynamics.rollouts import RolloutResult, rollout, rollout_dataset
from deformjax.dynamics.scoring import score_rollouts
from deformjax.dynamics.training import (
    TrainConfig,
    TrainedModel,
    TrainResult,
    TrainState,
    evaluate,
    load_model,
    train,
)

__all__ = [
    "Graph",
    "GraphConfig",
    "GraphLayout",
    "Normalisation",
    "Trajectory",
    "concatenate_graphs",
    "contact_edges",
    "denormalise_features",
    "denormalise_targets",
    "fit_normalisation",
    "node_features",
    "normalise_features",
    "normalise_graph",
    "normalise_targets",
    "observed_graph",
    "savgol_velocities",
    "trajectory_from_tracks",
    "ModelConfig",
    "PropNet",
    "apply",
    "init_params",
    "num_params",
    "Dataset",
    "build_dataset",
    "demo_tracks",
    "load_dataset",
    "save_dataset",
    "split_trajectories",
    "TrainConfig",
    "TrainResult",
    "TrainState",
    "TrainedModel",
    "evaluate",
    "load_model",
    "train",
    "RolloutResult",
    "rollout",
    "rollout_dataset",
    "score_rollouts",
]

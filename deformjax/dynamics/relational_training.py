"""Training of the relational model (:mod:`deformjax.dynamics.relational`), beyond the thesis.

``training.train`` hands a ``ModelConfig(kind="relational")`` here. What differs from IN /
PropNet's training, and why:

* samples are built inside the jitted step from the dataset's trajectories with finite-difference
  velocities (:func:`relational.noisy_sample`), not read from the dataset's precomputed
  Savitzky-Golay graphs, so every step draws fresh random-walk noise on the positions;
* the features and the target are z-scored on the training trajectories
  (:func:`relational.fit_normalisation`) whatever ``TrainConfig.normalisation`` says: the
  normalisation is part of the model;
* the epoch kept is the one whose validation rollouts (a fresh observation every
  ``VAL_PERIOD_FRAMES`` frames, the rollout of :func:`deformjax.dynamics.rollout`) have the
  lowest mean RMSE; ``TrainConfig.select_by`` does not apply. The plateau is fed the single-step
  validation MSE, as in the thesis.

* beyond the thesis' plateau, an optional learning-rate schedule over the whole run
  (``TrainConfig.lr_schedule``: warm-up, then cosine or exponential decay, as GNS trains; see
  ``train_config.lr_multipliers``), handed to the step as a multiplier per step beside the
  plateau's scale;
* optionally a fixed share of contact windows in every epoch (``TrainConfig.contact_fraction``,
  :func:`contact_windows`, ``batches.drawn_windows``): the same number of steps, the contact
  windows drawn more often than once;
* ``TrainConfig.multi_step`` k > 1 trains (the last ``multi_step_epochs`` epochs, or all) on
  k-step unrolls of the model's own predictions (:func:`_unrolled_loss`), where the thesis'
  path unrolls its Savitzky-Golay graphs (``objectives``): each step's velocities are finite
  differences of the model's own positions, as in a rollout;
* optionally more samples from a symmetry (``TrainConfig.rotation_augment_deg``,
  ``mirror_augment``): an isotropic material on a horizontal table under gravity moves the same
  when the whole scene is turned about the vertical, or mirrored through a vertical plane, and
  the overhead camera's z axis is the vertical (``deformjax.sim.camera``), so its tracking errors
  turn nearly with the scene (the turn is about its optical axis). The relational model's edges
  carry camera-frame displacements, translation- but not rotation-invariant, so each sample is
  turned by its own draw (:func:`symmetry_matrices`, :func:`transformed_sample`: nodes and
  fingertips, velocity history and target alike) from a key folded from the step's, inside the
  jitted step: no extra steps per epoch, the same seed the same draws, and the noise the
  unaugmented run draws. The per-axis z-score's deviations in the x-y plane are those of the
  augmented samples (:func:`augmented_normalisation`; ``TrainConfig.rotation_scale``). Departure:
  the validation rollouts and every score stay on the unturned trajectories.

The rest is shared with ``training``: Adam with the plateau scale, a ``lax.scan`` over a chunk of
steps per call, orbax checkpoints after every epoch in the layout ``training.load_model`` reads
(so ``deformjax rollout`` and the pipeline load a relational run like any other), ``resume``.

Cost: the compiled step, the validation MSE and the validation rollout are cached per model
configuration (and the step's few training fields, :func:`_step_key`), with the seed, the epoch,
the schedule and the plateau's scale as arguments, so the runs of one process (seeds, schedules,
lengths) compile once; the loss-curve figure is drawn once, after the last epoch
(``history.json`` is written after every one).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from deformjax.dynamics import graph as G
from deformjax.dynamics import models, relational, rollouts, scoring
from deformjax.dynamics import training as TR
from deformjax.dynamics.batches import drawn_windows
from deformjax.dynamics.checkpoints import (
    check_resumable,
    manager,
    restore_latest,
    save_checkpoint,
    write_history,
)
from deformjax.dynamics.train_config import adam, lr_multipliers, step_settings
from deformjax.dynamics.train_step import TrainState, init_state, plateau_update

VAL_PERIOD_FRAMES = 50  # frames between fresh observations in the validation rollouts


def _stack(dataset, split: str, model_cfg: models.ModelConfig) -> G.Trajectory:
    """The split's trajectories as the model sees them (:func:`relational.model_view`: finite
    differences, its contact radius), stacked [B, T, N, ...]."""
    trajs = [dataset.trajectories[i] for i in dataset.split[split]]
    shapes = {tuple(a.shape for a in tr.arrays().values()) for tr in trajs}
    if len(shapes) != 1:
        raise ValueError(
            f"the relational model trains on trajectories of one shape; the {split} split has "
            f"{len(shapes)} different ones (frames, node slots or edge capacity differ)"
        )
    return relational.model_view(G.stack_trajectories(trajs), model_cfg)


# ----------------------------------------------------------------------------------------------
# Rotations and mirror images about the vertical


class Augmentation(NamedTuple):
    """The symmetry draw of a training step (static: a compiled step depends on it).

    max_angle_rad: the largest rotation about the camera's z axis (0: none); mirror: whether
    each sample is mirrored (x -> -x) with probability 1/2."""

    max_angle_rad: float = 0.0
    mirror: bool = False

    @property
    def active(self) -> bool:
        return self.max_angle_rad > 0.0 or self.mirror


def augmentation(train_cfg: TR.TrainConfig) -> Augmentation:
    """``TrainConfig.rotation_augment_deg`` / ``mirror_augment`` as an :class:`Augmentation`."""
    return Augmentation(math.radians(train_cfg.rotation_augment_deg), train_cfg.mirror_augment)


def _augment_key(key):
    """The key of a step's symmetry draw, apart from its noise key (which stays the one an
    unaugmented step uses, so an augmented run draws the same noise)."""
    return jax.random.fold_in(key, 0x5EED)


def symmetry_matrices(key, n: int, aug: Augmentation, dim: int) -> jax.Array:
    """[n, D, D] orthogonal matrices, one per sample: a mirror ``x -> -x`` with probability 1/2
    (``aug.mirror``), then a rotation by a uniform angle in ``[-max, max]`` about the camera's
    z axis (axes 0 and 1 turn, the rest stay). A row vector v maps to ``v @ A.T``."""
    k_rot, k_mir = jax.random.split(key)
    A = jnp.broadcast_to(jnp.eye(dim, dtype=jnp.float32), (n, dim, dim))
    if aug.mirror:
        flip = jax.random.bernoulli(k_mir, 0.5, (n,))
        A = A.at[:, 0, 0].set(jnp.where(flip, -1.0, 1.0))
    if aug.max_angle_rad > 0.0:
        th = jax.random.uniform(k_rot, (n,), jnp.float32, -aug.max_angle_rad, aug.max_angle_rad)
        c, s = jnp.cos(th), jnp.sin(th)
        R = jnp.broadcast_to(jnp.eye(dim, dtype=jnp.float32), (n, dim, dim))
        R = R.at[:, 0, 0].set(c).at[:, 0, 1].set(-s).at[:, 1, 0].set(s).at[:, 1, 1].set(c)
        A = R @ A
    return A


def transformed_sample(graph: G.Graph, y: jax.Array, A: jax.Array, layout):
    """A raw sample (graph, target [N, D]) of the scene mapped by the orthogonal ``A`` [D, D]
    about the camera frame's origin: the positions, every velocity of the history, the
    fingertips' pressing directions, the displacements from rest and the target, as row
    vectors ``v @ A.T``. The edges stay: an object edge is the tracker's, and a contact edge
    depends only on a distance, which ``A`` keeps (:func:`G.contact_edges`)."""
    N, D = graph.nodes.shape[0], layout.dim
    V = D * (layout.history + 2)  # the position and the H+1 velocities, D columns each
    vectors = (graph.nodes[:, :V].reshape(N, -1, D) @ A.T).reshape(N, V)
    turn = lambda a: None if a is None else a @ A.T  # noqa: E731
    graph = graph._replace(
        nodes=jnp.concatenate([vectors, graph.nodes[:, V:]], axis=-1),
        orientations=turn(graph.orientations),
        rest_offsets=turn(graph.rest_offsets),
    )
    return graph, y @ A.T


def augmented_normalisation(norm: G.Normalisation, layout, aug: Augmentation):
    """``norm`` (the z-score of the training trajectories) with the deviations of the vector
    features and the target in the x-y plane replaced by those of the augmented samples.

    A rotation by theta mixes the axes: ``x' = x cos - y sin`` has the variance
    ``E[cos^2] var_x + E[sin^2] var_y`` (the cross term has the factor ``E[cos sin] = 0`` for an
    angle symmetric about 0, with or without the mirror), where for theta uniform in [-a, a]
    ``E[cos^2] = 1/2 + sin(2a) / (4a)`` (1/2 at a = 180 deg: both axes get the mean of the two
    variances); the mirror changes no variance. The means stay: the positions' cancels in every
    edge displacement, and the velocities' and the target's are a hundredth of their deviations
    on the tracks measured. Applied to the positions, each velocity slot, the rest offsets'
    own scale (``ModelConfig.rest_strain``) and the target; the one-hot kind is no vector."""
    if aug.max_angle_rad == 0.0:  # no rotation (a mirror changes no variance)
        return norm
    a = aug.max_angle_rad
    c2 = 0.5 + math.sin(2 * a) / (4 * a)
    D = layout.dim
    V = D * (layout.history + 2)
    lo_f, hi_f, lo_y, hi_y = (np.asarray(x, np.float64) for x in norm)

    def mixed(lo, hi, starts):
        hi = hi.copy()
        for k in starts:
            var = (hi[k : k + 2] - lo[k : k + 2]) ** 2
            sd = np.sqrt([c2 * var[0] + (1 - c2) * var[1], (1 - c2) * var[0] + c2 * var[1]])
            hi[k : k + 2] = lo[k : k + 2] + sd
        return hi

    F = layout.num_features
    starts = list(range(0, V, D)) + ([F] if len(lo_f) >= F + D else [])
    return G.Normalisation(
        lo_f.astype(np.float32),
        mixed(lo_f, hi_f, starts).astype(np.float32),
        lo_y.astype(np.float32),
        mixed(lo_y, hi_y, [0]).astype(np.float32),
    )


def _samples_of(model_cfg, noise_mps, trajs, ii, tt, key, aug: Augmentation):
    """Raw noisy samples (graphs, targets, label masks) [B, ...] of (ii, tt), each turned by
    its own draw of ``aug`` (:func:`symmetry_matrices`; none where ``aug`` is inactive), and the
    matrices [B, D, D] (``None`` where inactive)."""
    keys = jax.random.split(key, ii.shape[0])

    def sample(i, t, k):
        return relational.noisy_sample(trajs, i, t, k, noise_mps, model_cfg.target)

    graphs, y, m = jax.vmap(sample)(ii, tt, keys)
    if not aug.active:
        return graphs, y, m, None
    layout = trajs.layout
    A = symmetry_matrices(_augment_key(key), ii.shape[0], aug, layout.dim)
    graphs, y = jax.vmap(lambda g, yy, a: transformed_sample(g, yy, a, layout))(graphs, y, A)
    return graphs, y, m, A


# ----------------------------------------------------------------------------------------------
# Losses


def _batch_loss(model_cfg, noise_mps, params, norm, trajs, ii, tt, key, aug=Augmentation()):
    """(normalised MSE, MSE in target units^2, label count) of samples (ii, tt) [B], each
    turned by its own draw of ``aug`` (:func:`_samples_of`)."""
    graphs, y, m, _ = _samples_of(model_cfg, noise_mps, trajs, ii, tt, key, aug)
    pred = models.apply(model_cfg, params, G.normalise_graph(norm, G.concatenate_graphs(graphs)))
    D = y.shape[-1]
    w = m.reshape(-1, 1).astype(jnp.float32)
    err = (pred - G.normalise_targets(norm, y.reshape(-1, D))) * w
    phys = err * G.target_scale(norm)
    n = jnp.maximum(jnp.sum(w) * D, 1.0)
    return jnp.sum(err * err) / n, jnp.sum(phys * phys) / n, jnp.sum(w) * D


def _unrolled_sample(trajs: G.Trajectory, target: str, i, t0, tj, pos, hist):
    """Raw graph, target [N, D] and label mask [N] of frame ``tj`` of a window of stacked
    trajectory ``i`` observed at ``t0``, the object rows from the model's own state (positions
    ``pos`` [N, D], finite-difference velocity history ``hist`` [N, H+1, D]) as a rollout builds
    them (``rollouts._observe``): object presence and edges of frame t0, fingertips observed at
    tj, contact edges from these positions. The target is the velocity that lands on the true
    position at tj+1, ``(x(tj+1) - pos) / dt`` (its error: the position error at tj+1 over dt);
    for a velocity-change target less the model's own newest velocity."""
    layout = trajs.layout
    is_obj = jnp.arange(pos.shape[0]) < layout.num_object
    x = jnp.where(is_obj[:, None], pos, trajs.positions[i, tj])
    observed = G.history_at(trajs.velocities[i], tj, layout.history)
    h = jnp.where(is_obj[:, None, None], hist, observed)
    mask = jnp.where(is_obj, trajs.node_mask[i, t0], trajs.node_mask[i, tj])
    graph = G.assemble_graph(
        x,
        h,
        mask,
        trajs.object_senders[i, t0],
        trajs.object_receivers[i, t0],
        trajs.object_edge_mask[i, t0],
        layout,
        None if trajs.contact_normals is None else trajs.contact_normals[i, tj],
        None  # the rest shape of the observation, as the rollout holds it
        if trajs.rest_frames is None
        else trajs.positions[i, trajs.rest_frames[i, t0], jnp.arange(pos.shape[0])],
    )
    y = (trajs.positions[i, tj + 1] - x) / trajs.dt_s[i]
    if target == "acceleration":
        y = y - h[:, 0]
    return graph, y, mask & trajs.node_mask[i, tj + 1] & is_obj


def _unrolled_loss(model_cfg, noise_mps, k, params, norm, trajs, ii, tt, key, aug=Augmentation()):
    """:func:`_batch_loss` over k-step unrolls from samples (ii, tt) [B]: step 0 is the noisy
    sample of :func:`_batch_loss`; at step j >= 1 the model sees its own positions and
    velocities (Eq. 4.2 on its prediction of step j - 1, the prediction written into the
    velocity history as a rollout writes it) and is scored against the velocity that lands on
    the true position (:func:`_unrolled_sample`). The gradient runs through the whole unroll
    (DPI-Net's multi-step training, Li et al. 2019). Steps past a trajectory's last label are
    masked, so every window of the single-step epochs is a window here too. The MSE averages
    over the labels of all k steps. With ``aug`` the whole window is turned by its sample's
    draw: the model's own state is turned back to build step j's sample from the trajectory,
    and the sample turned again."""
    layout = trajs.layout
    D, H1 = layout.dim, layout.history + 1
    T = trajs.positions.shape[1]
    graphs, y, m, A = _samples_of(model_cfg, noise_mps, trajs, ii, tt, key, aug)
    B, N = graphs.nodes.shape[:2]
    pos = graphs.nodes[..., layout.position]
    hist = graphs.nodes[..., layout.velocities].reshape(B, N, H1, D)
    is_obj = (jnp.arange(N) < layout.num_object)[None, :, None]
    dt = trajs.dt_s[ii][:, None, None]
    sse = sse_p = cnt = 0.0
    for j in range(k):
        if j > 0:
            tj = jnp.minimum(tt + j, T - 2)
            if A is None:
                graphs, y, m = jax.vmap(
                    lambda i, t0, t, x, h: _unrolled_sample(trajs, model_cfg.target, i, t0, t, x, h)
                )(ii, tt, tj, pos, hist)
            else:  # v' = v A^T, so v = v' A

                def turned(i, t0, t, x, h, a):
                    g, yy, mm = _unrolled_sample(trajs, model_cfg.target, i, t0, t, x @ a, h @ a)
                    return (*transformed_sample(g, yy, a, layout), mm)

                graphs, y, m = jax.vmap(turned)(ii, tt, tj, pos, hist, A)
            m = m & (tt + j <= T - 2)[:, None]
        pred = models.apply(
            model_cfg, params, G.normalise_graph(norm, G.concatenate_graphs(graphs))
        )
        w = m.reshape(-1, 1).astype(jnp.float32)
        err = (pred - G.normalise_targets(norm, y.reshape(-1, D))) * w
        phys = err * G.target_scale(norm)
        sse, sse_p, cnt = sse + jnp.sum(err * err), sse_p + jnp.sum(phys * phys), cnt + jnp.sum(w)
        if j + 1 < k:
            v = G.denormalise_targets(norm, pred).reshape(B, N, D)
            if model_cfg.target == "acceleration":
                v = v + hist[:, :, 0]
            pos = jnp.where(is_obj, pos + dt * v, pos)
            hist = jnp.concatenate([v[:, :, None], hist[:, :, :-1]], axis=2)
    n = jnp.maximum(cnt * D, 1.0)
    return sse / n, sse_p / n, cnt * D


def _step_key(train_cfg: TR.TrainConfig) -> TR.TrainConfig:
    """The training fields the compiled step depends on: :func:`step_settings` without the seed
    and the learning-rate schedule (arguments of the step), so every seed, schedule and length
    of a run shares one compiled function in a process."""
    return dataclasses.replace(
        step_settings(train_cfg),
        seed=0,
        lr_schedule="constant",
        warmup_steps=0,
        final_lr_fraction=TR.TrainConfig.final_lr_fraction,
        contact_rule=TR.TrainConfig.contact_rule,
        rotation_scale=TR.TrainConfig.rotation_scale,
    )


@functools.lru_cache(maxsize=8)
def _make_chunk(model_cfg, train_cfg):
    """Jitted ``chunk(state, scale, norm, trajs, ii, tt, active, seed, epoch, first_step) ->
    (state, losses [K], phys [K])``: K optimizer steps as one ``lax.scan`` (inactive steps change
    nothing), step k's Adam update multiplied by ``scale[k]`` (the plateau's scale times the
    learning-rate schedule); noise keys from (seed, epoch, step), so a resumed run draws the
    same noise. ``train_cfg``: :func:`_step_key`'s fields (cached on them); its ``multi_step``
    k > 1 trains on k-step unrolls (:func:`_unrolled_loss`)."""
    opt = adam(train_cfg)
    noise = float(train_cfg.velocity_noise_mps)
    k = train_cfg.multi_step
    aug = augmentation(train_cfg)

    def step(carry, xs):
        state, norm, trajs = carry
        ii, tt, key, active, scale = xs

        def loss(p):
            if k > 1:
                mse, mse_p, _ = _unrolled_loss(
                    model_cfg, noise, k, p, norm, trajs, ii, tt, key, aug
                )
            else:
                mse, mse_p, _ = _batch_loss(model_cfg, noise, p, norm, trajs, ii, tt, key, aug)
            return mse, mse_p

        (mse, mse_p), grads = jax.value_and_grad(loss, has_aux=True)(state.params)

        def update(state):
            updates, opt_state = opt.update(grads, state.opt_state, state.params)
            updates = jax.tree.map(lambda u: scale * u, updates)
            return state._replace(
                params=optax.apply_updates(state.params, updates), opt_state=opt_state
            )

        state = jax.lax.cond(active, update, lambda s: s, state)
        return (state, norm, trajs), (mse, mse_p)

    @jax.jit
    def chunk(state, scale, norm, trajs, ii, tt, active, seed, epoch, first_step):
        base = jax.random.fold_in(jax.random.key(seed), epoch)
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(first_step + jnp.arange(len(active)))
        (state, *_), (losses, phys) = jax.lax.scan(
            step, (state, norm, trajs), (ii, tt, keys, active, scale)
        )
        return state, losses, phys

    return chunk


@functools.lru_cache(maxsize=8)
def _make_evaluate(model_cfg):
    """Jitted ``evaluate(params, norm, trajs, ii, tt)``: :func:`_batch_loss` without noise."""
    return jax.jit(
        lambda p, n, tr, ii, tt: _batch_loss(model_cfg, 0.0, p, n, tr, ii, tt, jax.random.key(0))
    )


def _samples(trajs: G.Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """(trajectory, frame) of every sample: frames 0..T-2 of each stacked trajectory."""
    B, T = trajs.positions.shape[:2]
    ii, tt = np.meshgrid(np.arange(B), np.arange(T - 1), indexing="ij")
    return ii.ravel(), tt.ravel()


def contact_windows(dataset, split: str, model_cfg: models.ModelConfig, rule: str) -> np.ndarray:
    """[n] bool in :func:`_samples`' order: whether the frame window t predicts (t+1) of each of
    the split's trajectories is a contact frame by ``rule`` (``TrainConfig.contact_rule``):
    ``"scoring"``, :func:`scoring.contact_frames` with the dataset's radius (the phases the
    scores use); ``"touching"``, a fingertip within the model's contact radius
    (:func:`relational.model_view`) of a present object node, moving or not."""
    flags = []
    for i in dataset.split[split]:
        traj = dataset.trajectories[i]
        if rule == "touching":
            view = relational.model_view(traj, model_cfg)
            cfg = dataclasses.replace(dataset.graph_cfg, contact_radius=None)
            frames = scoring.contact_frames(view, cfg, moving_mps=math.inf)
        else:
            frames = scoring.contact_frames(traj, dataset.graph_cfg)
        flags.append(frames[1:])
    return np.concatenate(flags)


def _validation(model_cfg, params, norm, trajs, evaluate) -> tuple[dict, float]:
    """Single-step validation MSE (no noise) and the mean RMSE (m) of validation rollouts with a
    fresh observation every ``VAL_PERIOD_FRAMES`` frames."""
    ii, tt = _samples(trajs)
    mse, mse_p, _ = evaluate(params, norm, trajs, jnp.asarray(ii), jnp.asarray(tt))
    T = trajs.positions.shape[1]
    period = min(VAL_PERIOD_FRAMES, T - 1)
    rmse = [  # one trajectory at a time: the compiled rollout is the one rollout() uses later
        rollouts.rollout_trajectory(
            rollouts.ModelVelocity(model_cfg),
            (params, norm),
            jax.tree.map(lambda a, i=i: a[i], trajs),
            period,
        )[1]
        for i in range(trajs.positions.shape[0])
    ]
    return {"mse": float(mse), "mse_phys": float(mse_p)}, float(np.mean(np.asarray(rmse)[:, 1:]))


def _length(value: float, units: str) -> str:
    """A length for the progress line: mm for metre tracks, px for pixel tracks."""
    return f"{value * 1e3:.3g} mm" if units == "m" else f"{value:.3g} {units}"


def _check(model_cfg: models.ModelConfig, train_cfg: TR.TrainConfig, dataset) -> None:
    if model_cfg.contact_orientation:
        bare = [
            src
            for tr, src in zip(dataset.trajectories, dataset.sources)
            if tr.contact_normals is None
        ]
        if bare:
            raise ValueError(
                f"ModelConfig.contact_orientation needs fingertip orientations, and "
                f"{len(bare)} trajectories have none (first: {bare[0]}); build the dataset "
                f"from track files with 3-D fingertip poses [T, C, 7] (a 2-D pusher has no "
                f"orientation) or train with contact_orientation=False"
            )
    if train_cfg.rotation_augment_deg > 0 and dataset.layout.dim != 3:
        raise ValueError(
            f"TrainConfig.rotation_augment_deg turns the samples about the camera's z axis, "
            f"the vertical of an overhead camera; these tracks have {dataset.layout.dim}-D "
            f"points (a side view: its vertical lies in the image, so no rotation in the "
            f"image keeps gravity); train with rotation_augment_deg=0 (mirror_augment=True "
            f"mirrors x -> -x, valid in a side view too)"
        )
    for split in ("train", "val"):
        if not dataset.split.get(split):
            raise ValueError(
                f"the relational model needs {split} trajectories (the split is empty)"
            )


def train(
    dataset,
    model_cfg: models.ModelConfig,
    train_cfg: TR.TrainConfig,
    out_dir,
    *,
    resume: bool = False,
    progress: bool = True,
    on_epoch_end=None,
) -> TR.TrainResult:
    """Train the relational model on ``dataset``'s training trajectories (see the module
    docstring); same outputs under ``out_dir`` and same return value as ``training.train``."""
    _check(model_cfg, train_cfg, dataset)
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    ckpt_dir = os.path.join(out_dir, "checkpoints")
    TR.check_fits(model_cfg, dataset.layout)
    gcfg = dataset.graph_cfg
    num_object = dataset.layout.num_object
    train_trajs, val_trajs = (_stack(dataset, split, model_cfg) for split in ("train", "val"))
    norm = relational.fit_normalisation(train_trajs, model_cfg.target, model_cfg.rest_strain)
    if train_cfg.rotation_scale == "augmented":
        norm = augmented_normalisation(norm, train_trajs.layout, augmentation(train_cfg))
    state = init_state(model_cfg, train_cfg)
    history, start, best_epoch, best_score = [], 0, 0, (math.inf, math.inf)

    existing = os.path.isdir(ckpt_dir) and any(n.isdigit() for n in os.listdir(ckpt_dir))
    if existing and not resume:
        raise ValueError(
            f"{out_dir} already holds checkpoints; pass resume=True (--resume) to continue "
            f"them or choose another output directory"
        )
    restored = (
        restore_latest(ckpt_dir, train_cfg.keep_checkpoints, state._asdict(), model_cfg)
        if existing
        else None
    )
    if restored is not None:
        start, saved, meta = restored
        check_resumable(ckpt_dir, meta, train_cfg, dataset)
        if train_cfg.lr_schedule != "constant" and meta["train_cfg"]["epochs"] != train_cfg.epochs:
            raise ValueError(
                f"the checkpoints in {ckpt_dir} follow a {train_cfg.lr_schedule} learning-rate "
                f"schedule laid over {meta['train_cfg']['epochs']} epochs; resume with "
                f"epochs={meta['train_cfg']['epochs']} or train into another output directory"
            )
        state = TrainState(**saved)
        history, best_epoch = list(meta["history"]), meta["best_epoch"]
        best_score = tuple(meta["best_score"])
        norm = G.Normalisation.from_dict(meta["normalisation"])
    norm = G.Normalisation(*[jnp.asarray(x) for x in norm])
    meta_base = {
        "model_cfg": model_cfg.to_dict(),
        "train_cfg": train_cfg.to_dict(),
        "graph_cfg": gcfg.to_dict(),
        "normalisation": G.Normalisation(*map(np.asarray, norm)).to_dict(),
        "dt_s": float(dataset.dt_s),
        "num_object": num_object,
        "layout": dataset.layout.to_dict(),
        "units": dataset.units,
        "sources": dataset.sources,
        "split": dataset.split,
        "init_from": None,
        "selected_by": f"validation rollout RMSE, fresh observation every {VAL_PERIOD_FRAMES}",
    }
    with open(os.path.join(out_dir, "config.json"), "w") as f:
        json.dump(meta_base, f, indent=1)

    ii_all, tt_all = _samples(train_trajs)
    is_contact = (
        contact_windows(dataset, "train", model_cfg, train_cfg.contact_rule)
        if train_cfg.contact_fraction is not None
        else np.zeros(len(ii_all), bool)
    )
    if train_cfg.max_train_samples is not None and len(ii_all) > train_cfg.max_train_samples:
        sub = np.sort(
            np.random.default_rng([train_cfg.seed, 7]).choice(
                len(ii_all), train_cfg.max_train_samples, replace=False
            )
        )
        ii_all, tt_all, is_contact = ii_all[sub], tt_all[sub], is_contact[sub]
    B = train_cfg.batch_size
    steps = math.ceil(len(ii_all) / B)
    K = min(train_cfg.steps_per_call, steps)
    step_key = _step_key(train_cfg)
    single = _make_chunk(model_cfg, dataclasses.replace(step_key, multi_step=1))
    unrolled = _make_chunk(model_cfg, step_key) if train_cfg.multi_step > 1 else single
    first_unrolled = train_cfg.epochs + 1 - (train_cfg.multi_step_epochs or train_cfg.epochs)
    evaluate = _make_evaluate(model_cfg)
    schedule = lr_multipliers(train_cfg, train_cfg.epochs * steps)
    step_cfg = step_settings(train_cfg)
    mngr = manager(ckpt_dir, train_cfg.keep_checkpoints)
    for epoch in range(start + 1, train_cfg.epochs + 1):
        t0 = time.perf_counter()
        chunk = unrolled if epoch >= first_unrolled else single
        order = drawn_windows(is_contact, train_cfg.contact_fraction, train_cfg.seed, epoch)
        pad = steps * B - len(order)
        order = np.concatenate([order, order[:pad]])  # the last batch is filled up with repeats
        ii, tt = ii_all[order].reshape(steps, B), tt_all[order].reshape(steps, B)
        scale = np.float32(state.plateau.scale)
        losses, phys = [], []
        for c0 in range(0, steps, K):
            n = min(K, steps - c0)
            ii_k, tt_k = (
                np.concatenate([a[c0 : c0 + n], np.zeros((K - n, B), a.dtype)]) for a in (ii, tt)
            )
            at = (epoch - 1) * steps + c0
            lr_k = np.concatenate([schedule[at : at + n], np.zeros(K - n, np.float32)])
            state, l, p = chunk(
                state,
                scale * lr_k,
                norm,
                train_trajs,
                ii_k,
                tt_k,
                np.arange(K) < n,
                np.int32(train_cfg.seed),
                np.int32(epoch),
                np.int32(c0),
            )
            losses.append(np.asarray(l)[:n])
            phys.append(np.asarray(p)[:n])
        train_mse = float(np.mean(np.concatenate(losses)))
        if not math.isfinite(train_mse):
            raise FloatingPointError(
                f"training loss became non-finite in epoch {epoch}; lower the learning rate"
            )
        t1 = time.perf_counter()
        val, val_rmse = _validation(model_cfg, state.params, norm, val_trajs, evaluate)
        plateau = plateau_update(step_cfg, state.plateau, np.float32(val["mse"]))
        state = state._replace(plateau=plateau)
        score = (val_rmse if math.isfinite(val_rmse) else math.inf, val["mse"])
        if score < best_score:
            best_score, best_epoch = score, epoch
            state = state._replace(best_params=state.params)
        record = {
            "epoch": epoch,
            "multi_step": train_cfg.multi_step if chunk is unrolled else 1,
            "train_mse": train_mse,
            "val_mse": val["mse"],
            "train_mse_phys": float(np.mean(np.concatenate(phys))),
            "val_mse_phys": val["mse_phys"],
            "lr_scale": float(scale),
            "lr_schedule": [
                float(schedule[(epoch - 1) * steps]),
                float(schedule[epoch * steps - 1]),
            ],
            "next_lr_scale": float(plateau.scale),
            f"val_rollout_rmse_{dataset.units}": val_rmse,
            "seconds": round(time.perf_counter() - t0, 2),
            "seconds_steps": round(t1 - t0, 2),  # the first epoch's include the compilation
        }
        history.append(record)
        meta = dict(
            meta_base,
            history=history,
            best_epoch=best_epoch,
            best_val=best_score[1],
            best_score=list(best_score),
            epoch=epoch,
        )
        save_checkpoint(mngr, epoch, state, meta)
        write_history(out_dir, history, dataset.units, figure=epoch == train_cfg.epochs)
        if progress:
            print(
                f"epoch {epoch}: train MSE {train_mse:.4g}, validation MSE {val['mse']:.4g}, "
                f"validation rollout RMSE {_length(val_rmse, dataset.units)}, "
                f"lr x{float(scale):.3g}",
                file=sys.stderr,
            )
        if on_epoch_end is not None:
            on_epoch_end(record)
    mngr.close()
    params, best_params = jax.tree.map(np.asarray, (state.params, state.best_params))
    return TR.TrainResult(
        params,
        best_params,
        best_epoch,
        history,
        G.Normalisation(*[np.asarray(x) for x in norm]),
        model_cfg,
        train_cfg,
        gcfg,
        out_dir,
    )

"""The relational model's training samples and losses (:mod:`deformjax.dynamics.relational_training`
runs them inside its jitted step).

* :func:`samples_of` -- a batch of noisy samples from the stacked trajectories
  (:func:`deformjax.dynamics.relational.noisy_sample`: finite-difference velocities, random-walk
  noise), each optionally turned by its own symmetry draw;
* the symmetry draw (``TrainConfig.rotation_augment_deg``, ``mirror_augment``): an isotropic
  material on a horizontal table under gravity moves the same when the whole scene is turned
  about the vertical or mirrored through a vertical plane, and the overhead camera's z axis is
  the vertical (:mod:`deformjax.sim.camera`). :func:`symmetry_matrices` draws one orthogonal
  matrix per sample, :func:`transformed_sample` turns a sample's vectors (positions, velocity
  history, pressing directions, rest offsets, target; edges depend only on distances and stay),
  :func:`augmented_normalisation` gives the per-axis z-score of the turned samples;
* :func:`batch_loss` -- the single-step loss; :func:`unrolled_loss` -- the k-step loss over the
  model's own predictions (DPI-Net's multi-step training), whose step j >= 1 samples
  :func:`unrolled_sample` builds as a rollout would.

Departure: the validation rollouts and every score stay on the unturned trajectories.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from deformjax.dynamics import graph as G
from deformjax.dynamics import models, relational
from deformjax.dynamics import training as TR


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


def augment_key(key):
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


def samples_of(model_cfg, noise_mps, trajs, ii, tt, key, aug: Augmentation, rigid_share=0.0):
    """Raw noisy samples (graphs, targets, label masks) [B, ...] of (ii, tt), each turned by
    its own draw of ``aug`` (:func:`symmetry_matrices`; none where ``aug`` is inactive), and the
    matrices [B, D, D] (``None`` where inactive). ``rigid_share``: the share of the noise
    common to a sample's object nodes (:func:`deformjax.dynamics.relational.noisy_sample`)."""
    keys = jax.random.split(key, ii.shape[0])

    def sample(i, t, k):
        return relational.noisy_sample(trajs, i, t, k, noise_mps, model_cfg.target, rigid_share)

    graphs, y, m = jax.vmap(sample)(ii, tt, keys)
    if not aug.active:
        return graphs, y, m, None
    layout = trajs.layout
    A = symmetry_matrices(augment_key(key), ii.shape[0], aug, layout.dim)
    graphs, y = jax.vmap(lambda g, yy, a: transformed_sample(g, yy, a, layout))(graphs, y, A)
    return graphs, y, m, A


# ----------------------------------------------------------------------------------------------
# Losses


def batch_loss(
    model_cfg,
    noise_mps,
    params,
    norm,
    trajs,
    ii,
    tt,
    key,
    aug=Augmentation(),
    rigid_share=0.0,
):
    """(normalised MSE, MSE in target units^2, label count) of samples (ii, tt) [B], each
    turned by its own draw of ``aug`` (:func:`samples_of`, as is ``rigid_share``)."""
    graphs, y, m, _ = samples_of(model_cfg, noise_mps, trajs, ii, tt, key, aug, rigid_share)
    pred = models.apply(model_cfg, params, G.normalise_graph(norm, G.concatenate_graphs(graphs)))
    D = y.shape[-1]
    w = m.reshape(-1, 1).astype(jnp.float32)
    err = (pred - G.normalise_targets(norm, y.reshape(-1, D))) * w
    phys = err * G.target_scale(norm)
    n = jnp.maximum(jnp.sum(w) * D, 1.0)
    return jnp.sum(err * err) / n, jnp.sum(phys * phys) / n, jnp.sum(w) * D


def unrolled_sample(trajs: G.Trajectory, target: str, i, t0, tj, pos, hist):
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
        G.rest_positions_at(trajs, t0, i),  # the observation's rest shape, as a rollout holds it
    )
    y = (trajs.positions[i, tj + 1] - x) / trajs.dt_s[i]
    if target == "acceleration":
        y = y - h[:, 0]
    return graph, y, mask & trajs.node_mask[i, tj + 1] & is_obj


def unrolled_loss(
    model_cfg,
    noise_mps,
    k,
    params,
    norm,
    trajs,
    ii,
    tt,
    key,
    aug=Augmentation(),
    rigid_share=0.0,
):
    """:func:`batch_loss` over k-step unrolls from samples (ii, tt) [B]: step 0 is the noisy
    sample of :func:`batch_loss`; at step j >= 1 the model sees its own positions and
    velocities (Eq. 4.2 on its prediction of step j - 1, the prediction written into the
    velocity history as a rollout writes it) and is scored against the velocity that lands on
    the true position (:func:`unrolled_sample`). The gradient runs through the whole unroll
    (DPI-Net's multi-step training, Li et al. 2019). Steps past a trajectory's last label are
    masked, so every window of the single-step epochs is a window here too. The MSE averages
    over the labels of all k steps. With ``aug`` the whole window is turned by its sample's
    draw: the model's own state is turned back to build step j's sample from the trajectory,
    and the sample turned again. ``rigid_share``: step 0's noise, as in :func:`samples_of`."""
    layout = trajs.layout
    D, H1 = layout.dim, layout.history + 1
    T = trajs.positions.shape[1]
    graphs, y, m, A = samples_of(model_cfg, noise_mps, trajs, ii, tt, key, aug, rigid_share)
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
                    lambda i, t0, t, x, h: unrolled_sample(trajs, model_cfg.target, i, t0, t, x, h)
                )(ii, tt, tj, pos, hist)
            else:  # v' = v A^T, so v = v' A

                def turned(i, t0, t, x, h, a):
                    g, yy, mm = unrolled_sample(trajs, model_cfg.target, i, t0, t, x @ a, h @ a)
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

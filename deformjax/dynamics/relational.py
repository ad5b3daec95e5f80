"""A relational learned simulator beyond the thesis: relative geometry on the edges.

The thesis' IN and PropNet (``models.py``) see absolute camera-frame positions in every node and
edge code, Savitzky-Golay velocities that look 4 frames ahead in training but their own outputs in
a rollout, and min-max scaled labels. This model is built from the same blocks (``Linear``
layers, a segment sum over incoming edges) the way learned particle simulators are (Sanchez-
Gonzalez et al., "Learning to Simulate Complex Physics with Graph Networks", ICML 2020, "GNS";
Battaglia et al. arXiv:1806.01261, Algorithm 1, for the edge / node updates):

* inputs that do not change when the scene is translated: a node sees its velocity history and
  its one-hot kind (object, fingertip), never its position; an edge k from sender u to receiver v
  sees the displacement ``x_u - x_v``, its length and the relative velocity ``v_u(t) - v_v(t)``
  (on a contact edge: the fingertip's motion against the node it presses), plus the sender's kind;
* with ``ModelConfig.contact_orientation`` a contact edge also sees the fingertip's pressing
  direction n_u (the pad's unit normal in the camera frame, rotated with the hand, so not
  rotation invariant, like the displacement) and the receiver's signed distance along it,
  ``(x_v - x_u) . n_u`` (zero on object edges): the marker sits ~2 cm behind the pressing face, so
  its position alone does not say which side of the fingertip a node is on; the face's offset is
  a constant the edge encoder's bias absorbs. Off by default: on the quick preset it did not
  raise the contact skill (docs/dynamics_scoring.md);
* with ``ModelConfig.rest_geometry`` every edge also sees its rest-space displacement
  ``x_u^0 - x_v^0`` and its length, beside the world-space ones (MeshGraphNets: Pfaff et al.,
  "Learning Mesh-Based Simulation with Graph Networks", ICLR 2021, whose edges carry the
  mesh-space u_ij, |u_ij| and the world-space x_ij, |x_ij|): the current geometry alone does not
  say how far the object already is from its rest shape, which an elastic object pushes back
  towards and a plastic one forgets. The rest shape x^0 of a node is its position at the first
  frame of its presence (:func:`deformjax.dynamics.trajectory.rest_frames`: frame 0 for a node
  tracked from the start); a contact node is a control with no rest shape of its own, so on a
  contact edge x_u^0 is the fingertip's current position and the feature is the fingertip's
  offset from the node's rest place. The strain (world minus rest displacement, and the
  lengths' difference) is a linear function of these inputs, which the edge encoder's first
  layer represents exactly. With ``ModelConfig.rest_displacement`` every object node also sees
  its displacement from rest ``x_v - x_v^0`` (zero on contact nodes): translation invariant,
  but it reads a rigid slide of the whole object as deformation;
* velocities are backward finite differences of positions, ``v(t) = (x(t) - x(t-1)) / dt``
  (:func:`with_finite_differences`), in training and in a rollout alike, so the model's own
  Eq. 4.2 step writes exactly the velocity it would have been given;
* the fingertips are the controls: with ``ModelConfig.contact_motion="next"`` a contact node's
  newest velocity is its motion into the predicted frame, ``(x(t+1) - x(t)) / dt`` (observed in a
  rollout as in training), so a contact edge carries the push that moves the object at t+1; its
  own past (the ``"past"`` form) does not tell it, because the hand moves in waypoint slots of
  moving and dwelling and a fingertip's speed changes several-fold between frames;
* the contact edges reach ``ModelConfig.contact_radius_factor`` times the dataset's contact radius
  (:func:`model_view`): the thesis' 2.3 cm sphere sits on the marker, on the back of the distal
  link, and misses most of the nodes its inner face pushes; the edges' relative displacement lets
  the model tell a touched node from a near one;
* features and targets are z-scored on the training split (:func:`fit_normalisation`);
* encode-process-decode: node and edge encoders, ``propagation_steps`` message-passing steps with
  their own weights (GNS), each ``e_k += phi_e([e_k, h_v, h_u])``, ``h_i += phi_o([h_i,
  sum_{k -> i} e_k])``, then a decoder to the target: the next velocity v(t+1) or the velocity
  change v(t+1) - v(t) (``ModelConfig.target``; :func:`velocity_from_prediction` turns either into
  v(t+1));
* training noise as in GNS: a random walk on the velocity history of the object nodes (its newest
  slot has std ``TrainConfig.velocity_noise_mps``, or ``velocity_noise_rel`` times the training
  trajectories' velocity rms, :func:`velocity_rms`) with the positions integrated from it
  (:func:`noisy_sample`); the velocity target stays the true v(t+1), so a velocity-change target
  is corrected for the noise in v(t).

Departures from GNS: with ``TrainConfig.rigid_noise_share`` a share of the walk is one draw
common to all the sample's object nodes (a rigid motion no edge sees; GNS draws every particle's
walk on its own); no LayerNorm (the graphs are small and the latent stays bounded in the
measured runs); the edge displacement is in units of the z-score's per-axis standard deviation
of the node positions (the mean cancels in a difference, so it stays translation invariant);
the signed distance is taken on that displacement, so it is in the same units (exact up to
the ratio of the axes' deviations); the rest displacements and the displacement from rest are in
those units too (:func:`~deformjax.dynamics.normalisation.normalise_graph`), not z-scored on
their own; in a rollout a node's rest shape is its position at the first *observation* of its
presence (``rollouts._observed_rest``), the same as in training for every node present at
frame 0, and for a node that appears between two observations the position it had when next
observed (the rollout never saw the frame it appeared); the first layer of the edge update is
applied as per-block products (``e W_e + (h W_v)[v] + (h W_u)[u]``, the receiver / sender
products on the N nodes instead of the E edges), the same function as the concatenation; the
fingertips (kinematic particles in GNS) are given by their motion into the predicted frame
rather than by their next position, the same information in the model's translation-invariant
terms. Training (:mod:`deformjax.dynamics.relational_training`) keeps the epoch whose
validation rollouts have the lowest RMSE.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from deformjax.dynamics import graph as G
from deformjax.dynamics.models import ModelConfig, _mlp_layers
from deformjax.dynamics.trajectory import rest_frames


def edge_inputs(
    dim: int,
    contact_orientation: bool = False,
    rest_geometry: bool = False,
    rest_strain: bool = False,
) -> int:
    """Edge features in D dimensions: displacement D, distance 1, relative velocity D, sender's
    one-hot 2 (9 for D = 3); with ``contact_orientation`` also the sender's pressing direction D
    and the signed distance along it 1 (+4 for D = 3); with ``rest_geometry`` also the rest
    displacement D and its length 1, with ``rest_strain`` the strain D and its length 1 (+4
    each for D = 3)."""
    extra = sum(dim + 1 for on in (contact_orientation, rest_geometry, rest_strain) if on)
    return dim + 1 + dim + 2 + extra


def node_inputs(cfg: ModelConfig) -> int:
    """The node encoder's inputs: the velocity history and the one-hot kind (the features
    without the position), plus the displacement from rest D with ``rest_displacement``."""
    D = cfg.out_features
    return cfg.node_features - D + (D if cfg.rest_displacement else 0)


EDGE_INPUTS = edge_inputs(3)
_TINY = 1e-12  # inside the distance's square root: a zero-length (padded) edge has a gradient


def with_finite_differences(traj: G.Trajectory, contact_motion: str = "past") -> G.Trajectory:
    """``traj`` with its velocities replaced by backward finite differences of its positions.

    ``v(t) = (x(t) - x(t-1)) / dt`` where the node is present at t and t-1, else 0 (a slot that
    appears at t has no past; frame 0 has none either). Then ``x(t+1) = x(t) + dt v(t+1)``
    (Eq. 4.2) holds exactly for every label, and a rollout's history holds the same kind of
    velocity as the training samples. Works on one trajectory [T, N, D] or a stack [B, T, N, D].

    ``contact_motion="next"`` (``ModelConfig.contact_motion``): the contact nodes' rows hold the
    forward difference instead, ``(x(t+1) - x(t)) / dt`` (the last frame keeps its backward
    one), so the newest slot of a fingertip's history at frame t is its motion into the frame
    being predicted and its older slots are v(t), v(t-1), .... The object moves at t+1 with the
    fingertip's motion from t to t+1, which its past does not tell: the hand moves in waypoint
    slots of moving and dwelling, so a fingertip's speed changes several-fold from one frame to
    the next. A rollout observes the fingertips in every frame (Section 4.4.1), so the motion is
    known there as in training.
    """
    if contact_motion not in ("past", "next"):
        raise ValueError(f"contact_motion must be 'past' or 'next', got {contact_motion!r}")
    pos = np.asarray(traj.positions, np.float64)
    mask = np.asarray(traj.node_mask, bool)
    vel = np.zeros_like(pos)
    dt_s = np.asarray(traj.dt_s, np.float64)
    vel[..., 1:, :, :] = np.diff(pos, axis=-3) / dt_s.reshape(dt_s.shape + (1, 1, 1))
    ok = np.zeros_like(mask)
    ok[..., 1:, :] = mask[..., 1:, :] & mask[..., :-1, :]
    vel = np.where(ok[..., None], vel, 0.0)
    if contact_motion == "next" and pos.shape[-3] > 1:
        tips = slice(traj.layout.num_object, None)
        vel[..., :-1, tips, :] = vel[..., 1:, tips, :]
    return traj.replace(velocities=vel.astype(np.float32))


def model_view(traj: G.Trajectory, model_cfg: ModelConfig) -> G.Trajectory:
    """``traj`` as the relational model ``model_cfg`` sees it, in training and in a rollout alike:
    finite-difference velocities (the contact nodes' as ``model_cfg.contact_motion`` says) and
    the contact radius of the layout times ``model_cfg.contact_radius_factor``. Positions and
    masks are unchanged, so every score is computed on the same frames. A model that reads the
    rest shape (``ModelConfig.uses_rest_shape``) also gets the rest frames
    (:attr:`~deformjax.dynamics.trajectory.Trajectory.rest_frames`)."""
    fd = with_finite_differences(traj, model_cfg.contact_motion)
    if model_cfg.uses_rest_shape:
        fd = fd.replace(rest_frames=rest_frames(traj.node_mask))
    if model_cfg.contact_radius_factor == 1.0:
        return fd
    radius = traj.layout.contact_radius * model_cfg.contact_radius_factor
    return fd.replace(layout=dataclasses.replace(traj.layout, contact_radius=radius))


def split_features(nodes: jax.Array, dim: int = 3) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Node features [N, F] (Section 4.1's layout, points of dimension ``dim``) -> positions
    [N, D], velocity history [N, D (H+1)] (newest first) and the one-hot kind [N, 2]."""
    return nodes[:, :dim], nodes[:, dim:-2], nodes[:, -2:]


def _relu_mlp(layers, x):
    """ReLU between the layers, none after the last."""
    for layer in layers[:-1]:
        x = nn.relu(layer(x))
    return layers[-1](x)


class RelationalSimulator(nn.Module):
    """The relational model on a :class:`~deformjax.dynamics.graph.Graph` with normalised
    features (module docstring); returns the normalised target [N, D] (padded nodes: 0). The
    point dimension D is ``cfg.out_features``: the model predicts one velocity component per
    coordinate."""

    cfg: ModelConfig

    def setup(self):
        c = self.cfg
        L = c.effect
        D = c.out_features
        self.node_encoder = _mlp_layers(c.node_encoder, node_inputs(c), "node_encoder")
        self.edge_encoder = _mlp_layers(
            c.relation_encoder,
            edge_inputs(D, c.contact_orientation, c.rest_geometry, c.rest_strain),
            "edge_encoder",
        )
        steps = range(c.propagation_steps)
        self.edge_updates = [_mlp_layers((L, L), 3 * L, f"edge_update{k}") for k in steps]
        self.node_updates = [_mlp_layers((L, L), 2 * L, f"node_update{k}") for k in steps]
        self.decoder = _mlp_layers(c.decoder_hidden + (c.out_features,), L, "decoder")

    def __call__(self, graph: G.Graph) -> jax.Array:
        L, D = self.cfg.effect, self.cfg.out_features
        s, r = graph.senders, graph.receivers
        N = graph.nodes.shape[0]
        r_sum = jnp.where(graph.edge_mask, r, N)  # masked edges: dropped by the segment sum
        pos, vel, kind = split_features(graph.nodes, D)
        if self.cfg.uses_rest_shape and graph.rest_offsets is None:
            raise ValueError(
                "ModelConfig.rest_geometry / rest_displacement need the nodes' rest shape, and "
                "this graph has none; build graphs from a trajectory through "
                "relational.model_view (it adds the rest frames) or train without the options"
            )
        node = [vel, kind] + ([graph.rest_offsets] if self.cfg.rest_displacement else [])
        h = _relu_mlp(self.node_encoder, jnp.concatenate(node, axis=-1))
        d = pos[s] - pos[r]
        dist = jnp.sqrt(jnp.sum(d * d, axis=-1, keepdims=True) + _TINY)
        edge = [d, dist, vel[s, :D] - vel[r, :D], kind[s]]
        if self.cfg.rest_geometry:  # x_u^0 - x_v^0 = (x_u - x_v) - (off_u - off_v)
            d0 = d - (graph.rest_offsets[s] - graph.rest_offsets[r])
            edge += [d0, jnp.sqrt(jnp.sum(d0 * d0, axis=-1, keepdims=True) + _TINY)]
        if self.cfg.rest_strain:  # (x_u - x_u^0) - (x_v - x_v^0), offsets z-scored on their own
            strain = graph.rest_offsets[s] - graph.rest_offsets[r]
            edge += [strain, jnp.sqrt(jnp.sum(strain * strain, axis=-1, keepdims=True) + _TINY)]
        if self.cfg.contact_orientation:
            if graph.orientations is None:
                raise ValueError(
                    "ModelConfig.contact_orientation needs the fingertips' orientations, and "
                    "this graph has none (a 2-D pusher or fingertip positions without "
                    "quaternions); build the dataset from 3-D fingertip poses [T, C, 7] or "
                    "train with contact_orientation=False"
                )
            n = graph.orientations[s]  # object senders: 0
            edge += [n, -jnp.sum(d * n, axis=-1, keepdims=True)]  # (x_v - x_u) . n_u
        e = _relu_mlp(self.edge_encoder, jnp.concatenate(edge, -1))
        for (e1, e2), (n1, n2) in zip(self.edge_updates, self.node_updates, strict=True):
            pre = e1.block(e, 0, L, bias=True) + e1.block(h, L, 2 * L)[r]
            e = e + e2(nn.relu(pre + e1.block(h, 2 * L, 3 * L)[s]))
            agg = jax.ops.segment_sum(e, r_sum, num_segments=N)
            h = h + n2(nn.relu(n1.block(h, 0, L, bias=True) + n1.block(agg, L, 2 * L)))
        y = _relu_mlp(self.decoder, h)
        return y * graph.node_mask[:, None].astype(y.dtype)


def velocity_from_prediction(
    model_cfg: ModelConfig, norm: G.Normalisation, raw_graph: G.Graph, prediction: jax.Array
) -> jax.Array:
    """v(t+1) [N, D] (units/s) from a model's normalised output on ``raw_graph`` (raw features):
    the denormalised target, plus v(t) for a velocity-change target."""
    target = G.denormalise_targets(norm, prediction)
    if model_cfg.target == "acceleration":
        D = model_cfg.out_features
        return target + split_features(raw_graph.nodes, D)[1][:, :D]
    return target


# ----------------------------------------------------------------------------------------------
# Samples, noise and normalisation


def noisy_sample(
    trajs: G.Trajectory,
    i,
    t,
    key,
    noise_mps: float,
    target: str,
    rigid_share: float = 0.0,
):
    """Raw graph of frame ``t`` of stacked trajectory ``i`` with GNS's random-walk noise on the
    object nodes, and its target [N, D] and label mask [N] (in the trajectories' layout).

    trajs: stacked finite-difference trajectories [B, T, N, ...]. The noise on the H+1 history
    velocities is a random walk from the oldest slot to the newest (steps of std
    ``noise_mps / sqrt(H+1)``); the position at t moves by ``dt`` times its sum, as if the noisy
    velocities had been integrated. The target is the true v(t+1) (``"velocity"``), or
    ``v(t+1) - noisy v(t)`` (``"acceleration"``): the change that lands on the true next
    velocity.

    ``rigid_share`` (``TrainConfig.rigid_noise_share``, in [0, 1]; a departure from GNS, whose
    walk is independent per particle): that share of each step's variance is one draw common to
    all the sample's object nodes, the rest independent per node, so every node's noise has the
    same std as with 0 and the nodes' walks have correlation ``rigid_share``. A per-node walk
    shows on the edges as relative velocity, which the relational model learns to discount; a
    common one is a rigid motion of the whole object that no edge sees, the error a free run
    accumulates where nothing pushes the object. 0 (default) draws exactly GNS's noise."""
    layout = trajs.layout
    num_object = layout.num_object
    H1 = layout.history + 1
    pos, mask = trajs.positions[i, t], trajs.node_mask[i, t]
    hist = G.history_at(trajs.velocities[i], t, layout.history)
    N = pos.shape[0]
    noisy = ((jnp.arange(N) < num_object) & mask).astype(pos.dtype)[:, None, None]
    steps = noise_mps / np.sqrt(H1) * jax.random.normal(key, hist.shape, hist.dtype)
    if rigid_share > 0.0:  # a Python float: the default's draws stay exactly GNS's
        common = jax.random.normal(jax.random.fold_in(key, 1), (1,) + hist.shape[1:], hist.dtype)
        common = noise_mps / np.sqrt(H1) * common
        steps = np.sqrt(1.0 - rigid_share) * steps + np.sqrt(rigid_share) * common
    walk = jnp.cumsum(steps[:, ::-1], axis=1)[:, ::-1] * noisy  # newest slot: the whole walk
    hist = hist + walk
    pos = pos + trajs.dt_s[i] * jnp.sum(walk, axis=1)
    graph = G.assemble_graph(
        pos,
        hist,
        mask,
        trajs.object_senders[i, t],
        trajs.object_receivers[i, t],
        trajs.object_edge_mask[i, t],
        layout,
        None if trajs.contact_normals is None else trajs.contact_normals[i, t],
        G.rest_positions_at(trajs, t, i),  # the rest shape is observed, never noised
    )
    y = trajs.velocities[i, t + 1]
    if target == "acceleration":
        y = y - hist[:, 0]
    label_mask = mask & trajs.node_mask[i, t + 1] & (jnp.arange(N) < num_object)
    return graph, y, label_mask


@functools.partial(jax.jit, static_argnames=("target",))
def _all_samples(trajs: G.Trajectory, target: str):
    """Noise-free samples of every frame 0..T-2 of every stacked trajectory: graphs [B, T-1,...]."""
    B, T = trajs.positions.shape[:2]
    key = jax.random.key(0)  # unused: zero noise

    def one(i, t):
        return noisy_sample(trajs, i, t, key, 0.0, target)

    ii, tt = jnp.meshgrid(jnp.arange(B), jnp.arange(T - 1), indexing="ij")
    return jax.vmap(jax.vmap(one))(ii, tt)


def fit_normalisation(
    trajs: G.Trajectory, target: str, rest_scale: bool = False
) -> G.Normalisation:
    """The z-score of the node features and of the target over every frame of the stacked
    (training) finite-difference trajectories ``trajs`` (``graph.fit_normalisation``).

    ``rest_scale`` (``ModelConfig.rest_strain``; ``trajs`` with rest frames): the features'
    ``feature_min`` / ``feature_max`` get D more entries, 0 and the per-axis root mean square of
    the present object nodes' displacements from rest, so
    :func:`~deformjax.dynamics.normalisation.normalise_graph` z-scores those on their own (no
    mean taken out: a displacement from rest has its zero)."""
    graphs, y, m = _all_samples(trajs, target)
    nodes, node_mask, y, m = (
        np.asarray(a).reshape(-1, *a.shape[3:]) for a in (graphs.nodes, graphs.node_mask, y, m)
    )
    norm = G.fit_normalisation(nodes, node_mask, y, m, kind="standard")
    if not rest_scale:
        return norm
    if graphs.rest_offsets is None:
        raise ValueError("rest_scale needs trajectories with rest frames (relational.model_view)")
    D = y.shape[-1]
    off = np.asarray(graphs.rest_offsets, np.float64).reshape(-1, D)
    N = graphs.nodes.shape[2]
    is_object = np.broadcast_to(np.arange(N) < trajs.layout.num_object, graphs.node_mask.shape)
    off = off[(np.asarray(graphs.node_mask) & is_object).reshape(-1)]
    rms = np.sqrt(np.mean(off * off, axis=0)) if len(off) else np.ones(D)
    return norm._replace(
        feature_min=np.r_[norm.feature_min, np.zeros(D)].astype(np.float32),
        feature_max=np.r_[norm.feature_max, rms].astype(np.float32),
    )


def velocity_rms(trajs: G.Trajectory) -> float:
    """The velocity scale of ``TrainConfig.velocity_noise_rel`` (units/s): the root mean square,
    over every frame t >= 1 of the stacked finite-difference trajectories ``trajs`` ([B, T, ...],
    :func:`model_view`) and every object node present at t and t-1, of the velocity's
    components, all D axes pooled.

    One number for all axes, so the noise stays isotropic as GNS's is (a symmetry augmentation
    turns it with the sample; per-axis noise would not be a property of the material but of the
    camera's axes). The fingertips are left out (their motion is the control, not noised), and so
    are the frames without a past (a node's first frame has velocity 0 by
    :func:`with_finite_differences`, not a measured one). Computed from the trajectories rather
    than taken from the z-score: the features' velocity statistics pool object nodes and
    fingertips, and the target's are velocity changes for ``target="acceleration"``."""
    vel = np.asarray(trajs.velocities, np.float64)
    mask = np.asarray(trajs.node_mask, bool)
    M = trajs.layout.num_object
    ok = mask[:, 1:, :M] & mask[:, :-1, :M]
    v = vel[:, 1:, :M][ok]
    if not len(v):
        raise ValueError(
            "TrainConfig.velocity_noise_rel needs the velocity scale of the training "
            "trajectories, and no object node is present in two successive frames; give the "
            "noise in the data's units instead (velocity_noise_mps)"
        )
    return float(np.sqrt(np.mean(v * v)))

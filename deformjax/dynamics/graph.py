"""Graph state of the object and the hand (thesis Section 4.1).

How the file is organised:

* :class:`GraphConfig` -- the few settings of the state (contact radius, Savitzky-Golay window,
  history length), all defaults in one place.
* :class:`Graph` -- the jraph-style NamedTuple every model takes (``nodes``, ``senders``,
  ``receivers``, ``node_mask``, ``edge_mask``). A batch is several graphs concatenated with node
  offsets (:func:`concatenate_graphs`), padded to fixed totals, so shapes never change.
* :class:`Trajectory` and :func:`trajectory_from_tracks` -- a ``Tracks`` file turned into per-frame
  arrays (NumPy): node positions and Savitzky-Golay velocities of the M object slots plus the 3
  fingertip contact nodes, and the object edges of each frame padded to a fixed count.
* JAX functions shared by dataset building and rollouts (so both build exactly the same graph):
  :func:`contact_edges` (the static candidate set fingertip -> object node, masked by the
  2.3 cm sphere), :func:`node_features` (Section 4.1's [position, velocity, 5 past velocities] plus
  the one-hot [object, fingertip] attribute: 3 + 3 + 15 + 2 = 23 inputs) and
  :func:`observed_graph` (the raw graph of frame t).
* :class:`Normalisation` -- min-max scaling to [0, 1] (Section 4.4; or the z-score, beyond the
  thesis) fitted on the training split;
  the model maps normalised features to normalised velocities and the helpers convert both ways.

Node layout of every graph of a trajectory with M object slots: rows ``0..M-1`` are the tracker's
slots (masked by its ``node_mask``), rows ``M..M+2`` the three fingertips, padded rows after that.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal

NUM_FINGERTIPS = 3


@dataclasses.dataclass(frozen=True)
class GraphConfig:
    """Settings of the graph state (thesis Section 4.1 and 4.3).

    contact_radius_m: radius of the contact sphere around each fingertip marker (thesis: 2.3 cm).
    savgol_window / savgol_order: Savitzky-Golay window (frames) and polynomial order used to
      differentiate positions over time. The thesis names the filter but not its settings: 9 frames
      (0.3 s at 30 Hz) with a quadratic fit smooths the tracker's frame-to-frame jitter while
      keeping the squeeze's onset (the fingers ramp over ~50 waypoints).
    history: number of past velocities in the node state (thesis: 5).
    """

    contact_radius_m: float = 0.023
    savgol_window: int = 9
    savgol_order: int = 2
    history: int = 5

    @property
    def num_features(self) -> int:
        """3 position + 3 velocity + 3 x history + 2 one-hot = 23 for the thesis settings."""
        return 3 + 3 + 3 * self.history + 2

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GraphConfig:
        return cls(**d)


class Graph(NamedTuple):
    """A directed graph (or a batch of them concatenated), jraph style.

    nodes: [N, F] node features. senders, receivers: [E] int32 node indices (edge k carries a
    message from ``senders[k]`` to ``receivers[k]``). node_mask: [N] bool, edge_mask: [E] bool
    (padding is False; padded edges may point anywhere and never contribute).
    """

    nodes: jax.Array
    senders: jax.Array
    receivers: jax.Array
    node_mask: jax.Array
    edge_mask: jax.Array


def concatenate_graphs(graphs: Graph) -> Graph:
    """Concatenate a stack of equally padded graphs (leading axis B) into one graph.

    Node indices of graph b are offset by ``b * N``; the result has ``B*N`` nodes and ``B*E`` edges.
    """
    B, N = graphs.nodes.shape[:2]
    offsets = (jnp.arange(B, dtype=jnp.int32) * N)[:, None]
    return Graph(
        nodes=graphs.nodes.reshape(B * N, -1),
        senders=(graphs.senders + offsets).reshape(-1),
        receivers=(graphs.receivers + offsets).reshape(-1),
        node_mask=graphs.node_mask.reshape(-1),
        edge_mask=graphs.edge_mask.reshape(-1),
    )


# ----------------------------------------------------------------------------------------------
# Trajectory arrays (NumPy)


class Trajectory(NamedTuple):
    """Per-frame arrays of one trajectory, all in the camera frame, SI units.

    positions: [T, N, 3] m, object slots then the 3 fingertips (N = M + 3).
    velocities: [T, N, 3] m/s, Savitzky-Golay derivative over time of ``positions``.
    node_mask: [T, N] bool (fingertips always True: gaps in the markers are already filled).
    object_senders, object_receivers: [T, E_obj] int32, object edges (GNG adjacency, both
    directions).
    object_edge_mask: [T, E_obj] bool.
    num_object: () int32, M.
    dt_s: () float32, frame period.
    """

    positions: np.ndarray
    velocities: np.ndarray
    node_mask: np.ndarray
    object_senders: np.ndarray
    object_receivers: np.ndarray
    object_edge_mask: np.ndarray
    num_object: np.ndarray
    dt_s: np.ndarray

    @property
    def num_frames(self) -> int:
        return self.positions.shape[0]


def savgol_velocities(positions: np.ndarray, dt_s: float, cfg: GraphConfig) -> np.ndarray:
    """Velocities [T, ..., 3] of positions [T, ..., 3] by a Savitzky-Golay derivative over time.

    Differentiates along axis 0 (time) with ``delta=dt_s``, so the result is in m/s; SciPy's
    defaults (``axis=-1, delta=1``) would differentiate across x/y/z within a frame instead. Near
    the ends the filter fits a polynomial to the first/last window (``mode='interp'``). A trajectory
    shorter than the window uses the longest odd window that fits (at least order + 2 frames).
    """
    T = positions.shape[0]
    window = cfg.savgol_window
    if T < window:
        window = T if T % 2 == 1 else T - 1
    if window <= cfg.savgol_order:
        need = (
            cfg.savgol_order + 1 + cfg.savgol_order % 2
        )  # the smallest odd window above the order
        raise ValueError(
            f"trajectory has {T} frames; the Savitzky-Golay velocity needs at least "
            f"{need} (savgol_order={cfg.savgol_order})"
        )
    return scipy.signal.savgol_filter(
        positions.astype(np.float64), window, cfg.savgol_order, deriv=1, delta=dt_s, axis=0
    ).astype(np.float32)


def _fill_gaps(positions: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Hold each slot's position over the frames where it is masked (nearest valid frame), so the
    time filter never sees the garbage a tracker leaves in empty slots."""
    T, M, _ = positions.shape
    out = positions.copy()
    idx = np.arange(T)
    for m in range(M):
        valid = mask[:, m]
        if valid.all() or not valid.any():
            if not valid.any():
                out[:, m] = 0.0
            continue
        vidx = idx[valid]
        nearest = vidx[np.clip(np.searchsorted(vidx, idx), 0, len(vidx) - 1)]
        prev = vidx[np.clip(np.searchsorted(vidx, idx) - 1, 0, len(vidx) - 1)]
        choose_prev = np.abs(prev - idx) < np.abs(nearest - idx)
        src = np.where(valid, idx, np.where(choose_prev, prev, nearest))
        out[:, m] = positions[src, m]
    return out


def _presence_runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of consecutive True frames in valid [T]."""
    edges = np.diff(np.concatenate([[0], valid.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def _object_velocities(
    positions: np.ndarray, mask: np.ndarray, dt_s: float, cfg: GraphConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Savitzky-Golay velocities [T, M, 3] of the object slots, filtered per run of presence.

    A tracker slot that is empty for a while and then filled again may hold another node: a filter
    window reaching across the gap would see a jump of centimetres and give velocities (features and
    labels) tens of times the real ones. So each run of consecutive present frames of a slot is
    differentiated on its own (:func:`savgol_velocities`, whose windows shrink at the run's ends
    like at the trajectory's). A frame of an empty slot takes the first velocity of the run after
    it (v(a) for a node that reappears at frame a, as frames before the first one repeat frame 0
    in :func:`history_at`); history frames before the gap still hold the slot's earlier run: real
    velocities of a neighbouring surface point, not the filter's jumps. Runs shorter than the
    filter's minimum (savgol_order + 1 frames, odd) have no velocity: those frames are dropped from
    the slot's presence, returned as the second value (the mask actually used)."""
    T, M, _ = positions.shape
    vel = np.zeros((T, M, 3), np.float32)
    mask = mask.copy()
    full = mask.all(axis=0)
    if full.any():  # the common case: slots present throughout, one filter call
        vel[:, full] = savgol_velocities(positions[:, full], dt_s, cfg)
    need = cfg.savgol_order + 1 + cfg.savgol_order % 2
    for m in np.flatnonzero(~full):
        next_start = T
        for a, b in reversed(_presence_runs(mask[:, m])):
            if b - a < need:
                mask[a:b, m] = False
                vel[a:next_start, m] = vel[next_start, m] if next_start < T else 0.0
                continue
            vel[a:b, m] = savgol_velocities(positions[a:b, m], dt_s, cfg)
            vel[b:next_start, m] = vel[next_start, m] if next_start < T else vel[b - 1, m]
            next_start = a
        vel[:next_start, m] = vel[next_start, m] if next_start < T else 0.0
    return vel, mask


def object_edge_capacity(adjacency: np.ndarray) -> int:
    """Most directed object edges in any frame of ``adjacency`` [T, M, M]."""
    return int(np.asarray(adjacency).reshape(adjacency.shape[0], -1).sum(axis=1).max(initial=0))


def trajectory_from_tracks(
    tracks,
    cfg: GraphConfig = GraphConfig(),
    *,
    num_object: int | None = None,
    object_edge_capacity_: int | None = None,
    name: str = "tracks",
) -> Trajectory:
    """Turn a :class:`deformjax.tracks.Tracks` into the per-frame arrays of the graph state.

    ``num_object`` pads the object slots to a larger M (so trajectories of different trackers
    stack); ``object_edge_capacity_`` pads the object edges to a fixed count (default: this
    trajectory's most). Non-finite positions of present nodes or fingertips raise ``ValueError``
    naming ``name``, the frame and the node/fingertip.
    """
    positions = np.asarray(tracks.positions, np.float32)
    T, M, D = positions.shape
    if D != 3:
        raise ValueError(
            f"{name}: dynamics needs 3-D node positions (got D={D}); 2-D contour tracks "
            f"(track-video) have no fingertip contacts to learn from"
        )
    node_mask = np.asarray(tracks.node_mask, bool)
    adjacency = np.asarray(tracks.adjacency, bool) & node_mask[:, :, None] & node_mask[:, None, :]
    fingertips = np.asarray(tracks.fingertips, np.float32)[:, :, :3]
    dt_s = float(tracks.dt)
    if not np.isfinite(dt_s) or dt_s <= 0:
        raise ValueError(f"{name}: dt must be a positive frame period in seconds, got {tracks.dt}")
    bad = ~np.isfinite(positions).all(axis=2) & node_mask
    if bad.any():
        t, m = np.argwhere(bad)[0]
        raise ValueError(
            f"{name}: frame {t} has a non-finite position at node slot {m} "
            f"({positions[t, m].tolist()}); fix or drop that frame before building a dataset"
        )
    bad_f = ~np.isfinite(fingertips).all(axis=2)
    if bad_f.any():
        t, f = np.argwhere(bad_f)[0]
        raise ValueError(
            f"{name}: frame {t} has a non-finite pose for fingertip {f} "
            f"({fingertips[t, f].tolist()}); fill the gap (perception.fingertip_poses does)"
        )
    M_pad = M if num_object is None else int(num_object)
    if M_pad < M:
        raise ValueError(f"{name}: num_object={M_pad} is smaller than the tracks' {M} node slots")

    try:
        tip_vel = savgol_velocities(fingertips, dt_s, cfg)
        obj_vel, node_mask = _object_velocities(positions, node_mask, dt_s, cfg)
    except ValueError as err:
        raise ValueError(f"{name}: {err}") from None
    adjacency &= (
        node_mask[:, :, None] & node_mask[:, None, :]
    )  # runs too short for a velocity dropped
    obj = _fill_gaps(positions, node_mask)
    N = M_pad + NUM_FINGERTIPS
    pos = np.zeros((T, N, 3), np.float32)
    vel = np.zeros((T, N, 3), np.float32)
    mask = np.zeros((T, N), bool)
    pos[:, :M], vel[:, :M], mask[:, :M] = obj, obj_vel, node_mask
    pos[:, M_pad:], vel[:, M_pad:], mask[:, M_pad:] = fingertips, tip_vel, True

    cap = (
        object_edge_capacity(adjacency)
        if object_edge_capacity_ is None
        else int(object_edge_capacity_)
    )
    cap = max(cap, 1)
    senders = np.zeros((T, cap), np.int32)
    receivers = np.zeros((T, cap), np.int32)
    emask = np.zeros((T, cap), bool)
    for t in range(T):
        r, s = np.nonzero(adjacency[t])  # adjacency is symmetric: both directions appear
        if len(s) > cap:
            raise ValueError(
                f"{name}: frame {t} has {len(s)} object edges, more than the capacity {cap}"
            )
        senders[t, : len(s)], receivers[t, : len(s)], emask[t, : len(s)] = s, r, True
    return Trajectory(pos, vel, mask, senders, receivers, emask, np.int32(M_pad), np.float32(dt_s))


def stack_trajectories(trajectories: list[Trajectory]) -> Trajectory:
    """Stack trajectories of equal shapes along a new leading axis (for ``jax.vmap``)."""
    return Trajectory(*[np.stack(x) for x in zip(*trajectories)])


# ----------------------------------------------------------------------------------------------
# Graph construction (JAX; shared by datasets and rollouts)


def contact_candidates(num_object: int) -> tuple[np.ndarray, np.ndarray]:
    """The static candidate set of contact edges: every fingertip -> every object slot.

    Returns senders, receivers [3 * num_object] (fingertip f is node ``num_object + f``).
    """
    f, i = np.meshgrid(np.arange(NUM_FINGERTIPS), np.arange(num_object), indexing="ij")
    return (num_object + f).reshape(-1).astype(np.int32), i.reshape(-1).astype(np.int32)


def contact_edges(positions: jax.Array, node_mask: jax.Array, num_object: int, radius_m: float):
    """Directed contact edges fingertip -> object node inside the fingertip's contact sphere.

    Section 4.1/4.3: an edge from contact node f to object node i exists when i lies within
    ``radius_m`` of fingertip f. Taken from the static candidate set :func:`contact_candidates` and
    masked, so shapes never change. positions [N, 3], node_mask [N]; returns senders, receivers,
    edge_mask, each [3 * num_object].
    """
    senders, receivers = contact_candidates(num_object)
    d = positions[senders] - positions[receivers]
    inside = jnp.sum(d * d, axis=-1) < radius_m * radius_m
    return jnp.asarray(senders), jnp.asarray(receivers), inside & node_mask[receivers]


def node_features(positions: jax.Array, velocity_history: jax.Array, num_object: int) -> jax.Array:
    """Node state of Section 4.1: [x(t), v(t), v(t-1), ..., v(t-H), one-hot(object, fingertip)].

    positions [N, 3], velocity_history [N, H+1, 3] (newest first); returns [N, 3 + 3(H+1) + 2].
    Rows ``>= num_object`` are the contact nodes (one-hot [0, 1]).
    """
    N = positions.shape[0]
    is_object = (jnp.arange(N) < num_object).astype(positions.dtype)
    onehot = jnp.stack([is_object, 1.0 - is_object], axis=-1)
    return jnp.concatenate([positions, velocity_history.reshape(N, -1), onehot], axis=-1)


def history_at(velocities: jax.Array, t, history: int) -> jax.Array:
    """Velocities [N, H+1, 3] of frames t, t-1, ..., t-H from velocities [T, N, 3].

    Frames before the first one repeat frame 0 (the thesis drops nothing: every frame is a sample).
    """
    idx = jnp.maximum(t - jnp.arange(history + 1), 0)
    return jnp.swapaxes(velocities[idx], 0, 1)


def assemble_graph(
    positions,
    velocity_history,
    node_mask,
    object_senders,
    object_receivers,
    object_edge_mask,
    num_object: int,
    radius_m: float,
) -> Graph:
    """Raw (unnormalised) graph from a node state: object edges followed by the contact
    candidates."""
    cs, cr, cm = contact_edges(positions, node_mask, num_object, radius_m)
    return Graph(
        nodes=node_features(positions, velocity_history, num_object),
        senders=jnp.concatenate([object_senders, cs]),
        receivers=jnp.concatenate([object_receivers, cr]),
        node_mask=node_mask,
        edge_mask=jnp.concatenate([object_edge_mask, cm]),
    )


def observed_graph(traj: Trajectory, t, cfg: GraphConfig) -> Graph:
    """The raw graph of frame ``t`` of a trajectory (features in SI units, not normalised).

    ``traj.num_object`` must be a Python int here (it fixes the node layout)."""
    num_object = int(traj.num_object)
    return assemble_graph(
        traj.positions[t],
        history_at(traj.velocities, t, cfg.history),
        traj.node_mask[t],
        traj.object_senders[t],
        traj.object_receivers[t],
        traj.object_edge_mask[t],
        num_object,
        cfg.contact_radius_m,
    )


def labels_at(traj: Trajectory, t):
    """Label of frame t (Section 4.4.1): the next frame's velocity of each object node.

    Returns velocities [N, 3] (m/s) and a mask [N]: object slots present at t and t+1.
    """
    num_object = int(traj.num_object)
    N = traj.positions.shape[1]
    mask = traj.node_mask[t] & traj.node_mask[t + 1] & (jnp.arange(N) < num_object)
    return traj.velocities[t + 1], mask


# ----------------------------------------------------------------------------------------------
# Normalisation


NORMALISATIONS = ("minmax", "standard")


class Normalisation(NamedTuple):
    """Per-feature affine scaling ``(x - min) / (max - min)`` of the features and the labels.

    feature_min/feature_max: [F]; target_min/target_max: [3] (m/s): the values mapped to 0 and 1.
    A constant feature keeps scale 1. :func:`fit_normalisation` fits either kind:

    * ``"minmax"`` (the thesis, Section 4.4): the training split's min and max, so everything lies
      in [0, 1];
    * ``"standard"`` (beyond the thesis): min = mean and max = mean + std, i.e. the z-score. The
      tracker's rare jumps set the min-max range of the velocities (+-15-20 mm/s against a
      standard deviation of 1-1.7 mm/s), so min-max squeezes the velocities a model must resolve
      into a few hundredths of [0, 1], below the jitter of Adam's fixed-size steps.
    """

    feature_min: jax.Array
    feature_max: jax.Array
    target_min: jax.Array
    target_max: jax.Array

    def to_dict(self) -> dict:
        return {k: np.asarray(v).tolist() for k, v in self._asdict().items()}

    @classmethod
    def from_dict(cls, d: dict) -> Normalisation:
        return cls(**{k: np.asarray(d[k], np.float32) for k in cls._fields})


MIN_SPAN = (
    1e-9  # a feature spanning less than this (m, m/s) is constant: scale 1, not noise / 1e-15
)


def _scale(lo, hi):
    span = hi - lo
    return jnp.where(span > MIN_SPAN, span, 1.0)


def normalise_features(norm: Normalisation, nodes):
    return (nodes - norm.feature_min) / _scale(norm.feature_min, norm.feature_max)


def denormalise_features(norm: Normalisation, nodes):
    return nodes * _scale(norm.feature_min, norm.feature_max) + norm.feature_min


def normalise_targets(norm: Normalisation, velocities):
    return (velocities - norm.target_min) / _scale(norm.target_min, norm.target_max)


def denormalise_targets(norm: Normalisation, velocities):
    """Normalised model output -> velocities in m/s."""
    return velocities * _scale(norm.target_min, norm.target_max) + norm.target_min


def target_scale(norm: Normalisation):
    """[3] factor from normalised velocity error to m/s (squared: normalised MSE -> m^2/s^2)."""
    return _scale(norm.target_min, norm.target_max)


def normalise_graph(norm: Normalisation, graph: Graph) -> Graph:
    """Normalised features; padded nodes stay exactly zero."""
    nodes = normalise_features(norm, graph.nodes) * graph.node_mask[:, None]
    return graph._replace(nodes=nodes)


def fit_normalisation(
    nodes: np.ndarray,
    node_mask: np.ndarray,
    targets: np.ndarray,
    target_mask: np.ndarray,
    kind: str = "minmax",
) -> Normalisation:
    """Fit :class:`Normalisation` over the present nodes / labelled object nodes (call it on the
    training split). ``kind``: ``"minmax"`` (thesis) or ``"standard"`` (mean and standard
    deviation)."""
    if kind not in NORMALISATIONS:
        raise ValueError(f"unknown normalisation {kind!r}; choose from {NORMALISATIONS}")
    x = np.asarray(nodes)[np.asarray(node_mask, bool)]
    y = np.asarray(targets)[np.asarray(target_mask, bool)]
    if len(x) == 0 or len(y) == 0:
        raise ValueError("cannot fit the normalisation: the training split has no labelled nodes")
    if kind == "minmax":
        lo_x, hi_x, lo_y, hi_y = x.min(0), x.max(0), y.min(0), y.max(0)
    else:  # float64 sums: 10^5-10^6 rows
        mx, my = x.mean(0, dtype=np.float64), y.mean(0, dtype=np.float64)
        lo_x, hi_x = mx, mx + x.std(0, dtype=np.float64)
        lo_y, hi_y = my, my + y.std(0, dtype=np.float64)
    return Normalisation(*[np.asarray(a, np.float32) for a in (lo_x, hi_x, lo_y, hi_y)])

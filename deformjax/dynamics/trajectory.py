"""Trajectories: a track file turned into the per-frame arrays of the graph state (Section 4.1).

How the file is organised:

* :class:`Trajectory` -- per-frame node positions and Savitzky-Golay velocities of the M object
  slots followed by the C contact nodes, and the object edges of each frame padded to a fixed
  count. A pytree (``flax.struct``) whose arrays are leaves and whose
  :class:`~deformjax.dynamics.layout.GraphLayout` is static metadata, so a jitted function that
  takes a trajectory specialises on its layout without being told it twice.
* :func:`savgol_velocities`, :func:`trajectory_from_tracks` -- the time derivative (per run of
  presence of each slot, so a slot that empties and refills never gives a jump) and the building
  of a trajectory from :class:`deformjax.tracks.Tracks` in any point dimension D (3 for RGB-D
  clouds, 2 for image contours) with any number of contact nodes C (the thesis' 3 fingertips, one
  pusher); :func:`pressing_directions`, the fingertip pads' normals of 3-D poses;
  :func:`rest_frames`, the frame that holds each node's rest shape (the first of its presence).
* :func:`stack_trajectories` -- equal-shaped trajectories stacked for ``jax.vmap``.
"""

from __future__ import annotations

import jax
import numpy as np
import scipy.signal
from flax import struct

from deformjax.dynamics.layout import GraphConfig, GraphLayout


@struct.dataclass
class Trajectory:
    """Per-frame arrays of one trajectory in the track file's frame and units (m or px).

    positions: [T, N, D], object slots then the C contact nodes (N = M + C).
    velocities: [T, N, D] per second, Savitzky-Golay derivative over time of ``positions``.
    node_mask: [T, N] bool (contact nodes always True: gaps in their track are already filled).
    object_senders, object_receivers: [T, E_obj] int32, object edges (GNG adjacency, both
    directions). object_edge_mask: [T, E_obj] bool.
    dt_s: () float32, frame period.
    layout: the static :class:`GraphLayout` (M, C, D, history, contact radius); not a leaf.
    contact_normals: [T, C, D] float32 or ``None``: each contact node's pressing direction (the
    unit normal of the fingertip pad's face, :func:`pressing_directions`) where the track has
    fingertip orientations (3-D poses [T, C, 7]); ``None`` for a pusher without orientation
    (2-D tracks, 3-D positions [T, C, 3]).
    rest_frames: [T, N] int32 or ``None``: the frame whose position is each node's rest shape at
    frame t (:func:`rest_frames`), set by the relational model's view of a trajectory when its
    ``ModelConfig`` asks for the rest geometry; derived from ``node_mask``, never stored in a
    dataset file.
    """

    positions: np.ndarray
    velocities: np.ndarray
    node_mask: np.ndarray
    object_senders: np.ndarray
    object_receivers: np.ndarray
    object_edge_mask: np.ndarray
    dt_s: np.ndarray
    layout: GraphLayout = struct.field(pytree_node=False)
    contact_normals: np.ndarray | None = None
    rest_frames: np.ndarray | None = None

    ARRAYS = (
        "positions",
        "velocities",
        "node_mask",
        "object_senders",
        "object_receivers",
        "object_edge_mask",
        "dt_s",
    )

    @property
    def num_frames(self) -> int:
        return self.positions.shape[-3]

    @property
    def num_object(self) -> int:
        """M, the object slots (rows 0..M-1)."""
        return self.layout.num_object

    def arrays(self) -> dict[str, np.ndarray]:
        """The array fields by name (what a dataset file stores beside the layout), with
        ``contact_normals`` where the trajectory has them."""
        out = {k: getattr(self, k) for k in self.ARRAYS}
        if self.contact_normals is not None:
            out["contact_normals"] = self.contact_normals
        return out


def savgol_velocities(positions: np.ndarray, dt_s: float, cfg: GraphConfig) -> np.ndarray:
    """Velocities [T, ..., D] of positions [T, ..., D] by a Savitzky-Golay derivative over time.

    Differentiates along axis 0 (time) with ``delta=dt_s``, so the result is per second; SciPy's
    defaults (``axis=-1, delta=1``) would differentiate across the coordinates of a frame instead.
    Near the ends the filter fits a polynomial to the first/last window (``mode='interp'``). A
    trajectory shorter than the window uses the longest odd window that fits (at least order + 2
    frames).
    """
    T = positions.shape[0]
    window = cfg.savgol_window
    if T < window:
        window = T if T % 2 == 1 else T - 1
    if window <= cfg.savgol_order:
        need = cfg.savgol_order + 1 + cfg.savgol_order % 2  # the smallest odd window above it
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
    """Savitzky-Golay velocities [T, M, D] of the object slots, filtered per run of presence.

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
    T, M, D = positions.shape
    vel = np.zeros((T, M, D), np.float32)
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


def resolved_radius(tracks, cfg: GraphConfig, name: str = "tracks") -> float:
    """The contact radius of ``tracks`` in its units: ``cfg.contact_radius`` where set, else the
    file's ``contact_radius``, else the thesis' 2.3 cm for metre tracks; a pixel track without
    one is refused (a radius in metres means nothing in an image)."""
    if cfg.contact_radius is not None:
        return float(cfg.contact_radius)
    if tracks.contact_radius is not None:
        return float(tracks.contact_radius)
    if tracks.units == "m":
        return cfg.contact_radius_m  # the thesis' 2.3 cm
    raise ValueError(
        f"{name}: a track in {tracks.units!r} needs a contact radius in those units: the file has "
        f"no 'contact_radius' (the pusher's radius plus a margin); write it into the track file "
        f"or give one (build-dataset --contact-radius, GraphConfig(contact_radius=...))"
    )


def contact_positions(tracks, name: str = "tracks") -> np.ndarray:
    """Positions [T, C, D] of the contact nodes in the frame and units of the object nodes: the
    fingertip markers' positions (poses [T, C, 7] of 3-D tracks) or a 2-D track's contact points
    [T, C, 2]. Refuses a track without them (a contour track written with placeholder 3-D poses)."""
    tips = np.asarray(tracks.fingertips, np.float32)
    D = tracks.dim
    if tips.shape[-1] == D:
        return tips
    if tips.shape[-1] == 7 and D == 3:
        return tips[..., :3]
    raise ValueError(
        f"{name}: its nodes are {D}-D but its fingertips are [T, C, {tips.shape[-1]}] "
        f"({'3-D poses' if tips.shape[-1] == 7 else 'another dimension'}), so the dynamics have "
        f"no contact node positions; a {D}-D track stores the pusher's position per frame as "
        f"fingertips [T, C, {D}] (deformjax.tracks)"
    )


def pressing_directions(poses: np.ndarray) -> np.ndarray | None:
    """Unit pressing directions [T, C, 3] of fingertip poses [T, C, 7] (position + quaternion
    w, x, y, z; :mod:`deformjax.geometry`), in the poses' (camera) frame; ``None`` where a
    quaternion is not finite or has zero norm (a placeholder pose carries no orientation).

    The marker sits on the back of the distal link with its z axis out of the marker (the
    link's outer normal, :func:`deformjax.sim.hand.marker_poses_world`; OpenCV's marker frame
    on real recordings), so the pad's face, ~2 cm in front, presses along ``-z``: minus the
    third column of the marker's rotation, ``-R(q) e_z``. Gap-filled poses (linearly
    interpolated quaternions) are normalised first.
    """
    q = np.asarray(poses, np.float64)[..., 3:7]
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if not (np.isfinite(q).all() and (norm > 1e-6).all()):
        return None
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    e_z = np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], -1)
    return (-e_z).astype(np.float32)


def rest_frames(node_mask: np.ndarray) -> np.ndarray:
    """The rest frame of every node and frame: [T, N] int32 from node_mask [T, N] (or a stack
    [B, T, N] -> [B, T, N]).

    A node's rest shape is its position at the first frame of the run of presence that holds
    frame t (frame 0 for a node tracked from the start; for a slot that empties and refills, the
    frame it refilled: a refilled slot is a new node). An absent node's entry is t itself.
    """
    mask = np.asarray(node_mask, bool)
    T = mask.shape[-2]
    t = np.arange(T, dtype=np.int32).reshape((T, 1))
    # the last frame <= t where a run began (present at t, absent at t - 1 or t = 0)
    began = mask.copy()
    began[..., 1:, :] &= ~mask[..., :-1, :]
    start = np.maximum.accumulate(np.where(began, t, 0), axis=-2)
    return np.where(mask, start, t).astype(np.int32)


def trajectory_from_tracks(
    tracks,
    cfg: GraphConfig = GraphConfig(),
    *,
    num_object: int | None = None,
    object_edge_capacity_: int | None = None,
    name: str = "tracks",
) -> Trajectory:
    """Turn a :class:`deformjax.tracks.Tracks` into the per-frame arrays of the graph state.

    Any point dimension D and any number C of contact nodes (the track's fingertips or pusher
    points, :func:`contact_positions`); the layout's contact radius is :func:`resolved_radius`.
    ``num_object`` pads the object slots to a larger M (so trajectories of different trackers
    stack); ``object_edge_capacity_`` pads the object edges to a fixed count (default: this
    trajectory's most). The pressing directions of 3-D fingertip poses become
    ``contact_normals`` (:func:`pressing_directions`). Non-finite positions of present nodes or
    contact nodes raise ``ValueError`` naming ``name``, the frame and the node.
    """
    positions = np.asarray(tracks.positions, np.float32)
    T, M, D = positions.shape
    if tracks.units is None:
        raise ValueError(
            f"{name}: its {D}-D positions are in no stated unit (pixels or metres cannot be "
            f"guessed); give the track its units ('px' or 'm': the track file's 'units' key, "
            f"deformjax.tracks.Tracks(units=...))"
        )
    node_mask = np.asarray(tracks.node_mask, bool)
    adjacency = np.asarray(tracks.adjacency, bool) & node_mask[:, :, None] & node_mask[:, None, :]
    contacts = contact_positions(tracks, name)
    C = contacts.shape[1]
    radius = resolved_radius(tracks, cfg, name)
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
    bad_f = ~np.isfinite(contacts).all(axis=2)
    if bad_f.any():
        t, f = np.argwhere(bad_f)[0]
        raise ValueError(
            f"{name}: frame {t} has a non-finite position for fingertip {f} (contact node {f}) "
            f"({contacts[t, f].tolist()}); fill the gap (perception.fingertip_poses does)"
        )
    M_pad = M if num_object is None else int(num_object)
    if M_pad < M:
        raise ValueError(f"{name}: num_object={M_pad} is smaller than the tracks' {M} node slots")

    try:
        tip_vel = savgol_velocities(contacts, dt_s, cfg)
        obj_vel, node_mask = _object_velocities(positions, node_mask, dt_s, cfg)
    except ValueError as err:
        raise ValueError(f"{name}: {err}") from None
    # runs too short for a velocity are dropped from the edges too
    adjacency &= node_mask[:, :, None] & node_mask[:, None, :]
    obj = _fill_gaps(positions, node_mask)
    N = M_pad + C
    pos = np.zeros((T, N, D), np.float32)
    vel = np.zeros((T, N, D), np.float32)
    mask = np.zeros((T, N), bool)
    pos[:, :M], vel[:, :M], mask[:, :M] = obj, obj_vel, node_mask
    pos[:, M_pad:], vel[:, M_pad:], mask[:, M_pad:] = contacts, tip_vel, True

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
    layout = GraphLayout(M_pad, C, D, cfg.history, radius, tracks.units)
    tips = np.asarray(tracks.fingertips)
    normals = pressing_directions(tips) if tips.shape[-1] == 7 and D == 3 else None
    return Trajectory(pos, vel, mask, senders, receivers, emask, np.float32(dt_s), layout, normals)


def stack_trajectories(trajectories: list[Trajectory]) -> Trajectory:
    """Stack trajectories of one layout and equal shapes along a new leading axis (for
    ``jax.vmap``)."""
    layouts = {tr.layout for tr in trajectories}
    if len(layouts) != 1:
        raise ValueError(f"stack_trajectories: the trajectories have {len(layouts)} layouts")
    return jax.tree.map(lambda *xs: np.stack(xs), *trajectories)

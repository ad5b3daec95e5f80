"""Contact with the pusher: predicted node positions kept out of the pusher and near the object.

Beyond the thesis. Flow-guided tracking (:class:`~deformjax.perception.flow.FlowPredictor`)
carries the nodes with the image motion; where the pusher covers the material there is no motion
to see, and the nodes there move with their neighbours, some into the pusher's ball or the rod's
column above it; where the surface moves and the flow does not follow, nodes are left in the
air. ADAPTATION cannot bring them back: the silhouette cloud has no points inside the pusher (it
is cut out of the mask), so a node there wins nothing and stays. :class:`PusherContact` wraps
any ``predicted(t, state)`` callback of :func:`deformjax.gng.track` with two constraints:

* :func:`push_out_of_pusher` -- the material cannot be inside the pusher: a node inside the
  ball's disc (centre and radius from :func:`~deformjax.perception.pusher.track_pusher` or
  :func:`~deformjax.perception.pusher.read_pusher`) moves radially out to its boundary, and a
  node in the rod's column above the ball's centre moves sideways out of the column. The node
  lands where the pusher's surface is, which is where its material was pushed to; with masks it
  then moves on to the nearest object pixel (the segmentation cuts a little more than the ball).
* :func:`snap_far_from_mask` -- a tolerant snap: only a node farther than ``tolerance_px`` from
  the frame's object mask moves to the nearest object pixel. A node just outside the mask (the
  silhouette's own noise, a node on the rim) keeps the flow's position, so the material
  correspondence that the flow gives survives; snapping every off-mask node (the flow's
  ``snap=True``) moves those rim nodes too, and they do not return with the material on
  release.

The constraints move the graph that ADAPTATION sees, not the wrapped predictor's own track:
the predictor keeps carrying each node from where it would be without them (its unconstrained
position plus ADAPTATION's corrections), and the constraints are applied again on every frame.
A node the pusher pressed into therefore moves with its neighbours under the ball as the flow
alone moves it, and comes back with the material on release (ADAPTATION's correction of a
pushed node is not carried on either: it was made where the push put the node, on the dent's
rim or a slit's wall, and says nothing about the covered material); applied to the
predictor's track itself, the push leaves the node on the dent's rim, where the flow (next to
the pusher's flattened pixels) barely follows the surface back, and on the real sponge press
the loop closure is lost.

Departures: the thesis has no such constraint (its graph follows the cloud only, and the
cloud has no points where the pusher is). Both constraints are 2-D (pixel graphs, side-view
colour recordings); a 3-D graph is passed through unchanged.
"""

from __future__ import annotations

import numpy as np

ROD_DIRECTIONS = {"up": (0.0, -1.0), "down": (0.0, 1.0), "left": (-1.0, 0.0), "right": (1.0, 0.0)}
"""Unit vector (image x right, y down) in which the rod holding the ball leaves it, by the name
``track-video --pusher-rod`` takes."""


def push_out_of_pusher(
    uv: np.ndarray,
    node_mask: np.ndarray,
    centre_xy_px: np.ndarray,
    radius_px: float,
    rod_half_width_px: float | None = None,
    rod: str = "up",
) -> tuple[np.ndarray, np.ndarray]:
    """``(uv', moved)``: ``uv [M, 2]`` with every active node strictly inside the disc of
    ``radius_px`` around ``centre_xy_px`` moved radially onto the circle, and (with
    ``rod_half_width_px``) every active node beyond the centre in the ``rod`` direction
    (:data:`ROD_DIRECTIONS`; ``"up"``: image y smaller) within that half-width of the rod's axis
    moved across to the column's nearer side. A node exactly at the centre goes away from the
    rod. ``moved [M]`` says which nodes moved."""
    if rod not in ROD_DIRECTIONS:
        raise ValueError(f"rod must be one of {sorted(ROD_DIRECTIONS)}, got {rod!r}")
    along_rod = np.array(ROD_DIRECTIONS[rod])
    across_rod = np.array([-along_rod[1], along_rod[0]])
    uv = np.array(uv, np.float64)
    node_mask = np.asarray(node_mask, bool)
    c = np.asarray(centre_xy_px, np.float64).reshape(2)
    moved = np.zeros(uv.shape[0], bool)
    if not np.all(np.isfinite(c)) or not radius_px > 0:
        return uv, moved
    finite = node_mask & np.all(np.isfinite(uv), axis=1)
    d = uv - c
    r = np.hypot(d[:, 0], d[:, 1])
    inside = finite & (r < radius_px)
    if inside.any():
        direction = np.where(
            (r[inside] > 0)[:, None],
            d[inside] / np.maximum(r[inside], 1e-12)[:, None],
            -along_rod,
        )
        uv[inside] = c + radius_px * direction
        moved |= inside
    if rod_half_width_px:
        along, across = (uv - c) @ along_rod, (uv - c) @ across_rod
        column = finite & (along > 0) & (np.abs(across) < rod_half_width_px)
        side = np.where(across[column] < 0, -1.0, 1.0)
        uv[column] += ((side * rod_half_width_px - across[column])[:, None]) * across_rod
        moved |= column
    return uv, moved


def snap_far_from_mask(
    uv: np.ndarray,
    node_mask: np.ndarray,
    mask: np.ndarray,
    tolerance_px: float,
    margin_px: float = 8.0,
    always: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``(uv', moved)``: ``uv [M, 2]`` with every active node whose pixel is farther than
    ``tolerance_px`` from ``mask [H, W]`` (exact Euclidean distance from the node's rounded pixel
    to the nearest mask pixel, ``scipy.ndimage.distance_transform_edt`` on the nodes' bounding
    box plus ``margin_px``, clipped to the frame) moved to that nearest mask pixel. Nodes within
    the tolerance, and all nodes when the box holds no mask pixel, stay; ``always [M]`` marks nodes
    that move onto the mask at any distance off it (the nodes pressed out of the pusher: their
    material is on the object's surface along it)."""
    from scipy import ndimage

    from deformjax.perception.flow_field import box_around

    uv = np.array(uv, np.float64)
    mask = np.asarray(mask, bool)
    node_mask = np.asarray(node_mask, bool) & np.all(np.isfinite(uv), axis=1)
    moved = np.zeros(uv.shape[0], bool)
    if not node_mask.any():
        return uv, moved
    x0, y0, x1, y1 = box_around(uv[node_mask], mask.shape, margin_px)
    crop = mask[y0:y1, x0:x1]
    if not crop.any():
        return uv, moved
    dist, (rows, cols) = ndimage.distance_transform_edt(~crop, return_indices=True)
    ij = np.rint(uv[node_mask]).astype(int)
    c = np.clip(ij[:, 0] - x0, 0, crop.shape[1] - 1)
    r = np.clip(ij[:, 1] - y0, 0, crop.shape[0] - 1)
    # a node beyond the frame or the box is at least as far as its clipped pixel
    off = dist[r, c] + np.hypot(ij[:, 0] - x0 - c, ij[:, 1] - y0 - r)
    far = off > tolerance_px
    if always is not None:
        far |= np.asarray(always, bool)[node_mask] & (off > 0)
    idx = np.flatnonzero(node_mask)[far]
    uv[idx] = np.column_stack([cols[r[far], c[far]] + x0, rows[r[far], c[far]] + y0])
    moved[idx] = True
    return uv, moved


def _at(frames, t: int, name: str):
    try:
        return frames[t] if hasattr(frames, "__getitem__") else frames(t)
    except IndexError:
        raise ValueError(
            f"PusherContact has no {name} for track frame {t} (it has {len(frames)}); give one "
            f"per tracked frame"
        ) from None


class PusherContact:
    """``predicted(t, state)`` for :func:`deformjax.gng.track`: ``predictor``'s positions (any
    such callback, e.g. :class:`~deformjax.perception.flow.FlowPredictor`) with the pusher's
    contact constraint and the tolerant snap applied (see the module docstring).

    Args:
      predictor: the wrapped ``predicted(t, state) -> [M, D] | None`` callback.
      pusher_xy_px: the pusher ball's centre per track frame, ``[T, 2]`` px (a
        :class:`~deformjax.perception.pusher.PusherTrack`'s ``xy_px``, indexed as ``track``'s
        frames); a NaN row means no pusher in that frame.
      radius_px: the ball's radius (px).
      margin_px: the disc and the rod's column are widened by this much, so a pushed-out node
        sits on the object side of the ball's outline, not on it.
      rod_half_width_px: the half-width of the rod's column above the ball (px); default the
        ball's radius (a rod never wider than its ball). ``0`` turns the column off.
      rod: the direction in which the rod leaves the ball (:data:`ROD_DIRECTIONS`).
      masks: the object masks per track frame (a sequence, a
        :class:`~deformjax.perception.flow.MaskLog`, or a callable ``t -> mask``), for the
        tolerant snap; ``None`` turns the snap off.
      snap_tolerance_px: a node farther than this from frame t's mask moves to the nearest
        object pixel (``track-video`` gives 0.25 QE_max); a node pushed out of the pusher
        moves there at any distance (the mask's cut around the pusher is wider than the ball).
      pushed_keep_adaptation: whether a node pushed out of the pusher on the last frame keeps
        ADAPTATION's correction on its way back to the wrapped predictor's track. ``False``
        (default): it is released to where the predictor alone carried it; ADAPTATION
        corrected it where the push had put it (on the dent's rim, a slit's wall), which says
        nothing about where its covered material went. ``True``: it keeps the correction, as
        every node not pushed does.

    ``pushed`` and ``snapped`` map each predicted frame to the number of nodes moved.

    Departure from a plain wrapper: the wrapped predictor is called with the graph moved back
    to its unconstrained track (see the module docstring): a node keeps, from frame to frame,
    ADAPTATION's correction but not the constraint's offset (a node the pusher pushed keeps
    neither, unless ``pushed_keep_adaptation``). A correction longer than
    ``reuse_gate_px`` (default 2 ball radii) is a slot ADAPTATION reused for a new node, which
    starts a new track where it is.
    """

    def __init__(
        self,
        predictor,
        pusher_xy_px,
        radius_px: float,
        *,
        margin_px: float = 1.0,
        rod_half_width_px: float | None = None,
        masks=None,
        snap_tolerance_px: float = 2.0,
        rod: str = "up",
        reuse_gate_px: float | None = None,
        pushed_keep_adaptation: bool = False,
    ):
        if rod not in ROD_DIRECTIONS:
            raise ValueError(f"rod must be one of {sorted(ROD_DIRECTIONS)}, got {rod!r}")
        self.rod = rod
        xy = np.asarray(pusher_xy_px, np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(
                f"pusher_xy_px must be [T, 2] (the ball's centre per frame, px), got {xy.shape}"
            )
        if not np.isfinite(radius_px) or radius_px <= 0:
            raise ValueError(
                f"the pusher's radius must be a positive number of px, got {radius_px}"
            )
        if margin_px < 0 or snap_tolerance_px < 0:
            raise ValueError(
                f"margin_px and snap_tolerance_px must be >= 0, got {margin_px}, "
                f"{snap_tolerance_px}"
            )
        if rod_half_width_px is not None and rod_half_width_px < 0:
            raise ValueError(f"rod_half_width_px must be >= 0, got {rod_half_width_px}")
        if masks is not None and not (hasattr(masks, "__getitem__") or callable(masks)):
            raise TypeError(
                f"masks must be a sequence of [H, W] masks or a callable t -> mask, got "
                f"{type(masks).__name__}"
            )
        self.predictor = predictor
        self.pusher_xy_px = xy
        self.radius_px = float(radius_px)
        self.margin_px = float(margin_px)
        half = self.radius_px if rod_half_width_px is None else float(rod_half_width_px)
        self.rod_half_width_px = half + self.margin_px if half > 0 else 0.0
        self.masks = masks
        self.snap_tolerance_px = float(snap_tolerance_px)
        self.reuse_gate_px = 2.0 * self.radius_px if reuse_gate_px is None else reuse_gate_px
        self.pushed_keep_adaptation = bool(pushed_keep_adaptation)
        self.pushed: dict[int, int] = {}
        self.snapped: dict[int, int] = {}
        # (t, the positions returned for t, the predictor's own positions for t, pushed [M])
        self._last: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None

    def __getattr__(self, name):
        # the wrapped predictor's records (e.g. FlowPredictor.reliable_fraction) stay reachable
        if name == "predictor":
            raise AttributeError(name)
        return getattr(self.predictor, name)

    def _unconstrained(self, t: int, state):
        """``state`` with each node that this wrapper placed on frame t - 1 moved by the
        constraint's offset back onto the wrapped predictor's track."""
        if self._last is None or self._last[0] != t - 1 or not hasattr(state, "_replace"):
            return state
        _, placed, own, pushed = self._last
        positions = np.asarray(state.positions, np.float64)
        if positions.shape != placed.shape:
            return state
        with np.errstate(invalid="ignore"):
            correction = np.linalg.norm(positions - placed, axis=1)
            keep = np.asarray(state.node_mask, bool) & (correction <= self.reuse_gate_px)
        keep &= np.all(np.isfinite(own), axis=1)
        if not keep.any():
            return state
        shifted = positions.copy()
        shifted[keep] += own[keep] - placed[keep]
        if not self.pushed_keep_adaptation:
            released = keep & pushed
            shifted[released] = own[released]
        return state._replace(positions=shifted.astype(np.asarray(state.positions).dtype))

    def __call__(self, t: int, state) -> np.ndarray | None:
        predicted = self.predictor(t, self._unconstrained(t, state))
        if predicted is None or np.shape(predicted)[-1] != 2:
            self._last = None
            return predicted
        if t >= len(self.pusher_xy_px):
            raise ValueError(
                f"PusherContact has the pusher's position for {len(self.pusher_xy_px)} frames "
                f"but track asks for frame {t}; give one row per tracked frame"
            )
        node_mask = np.asarray(state.node_mask, bool)
        uv, pushed = push_out_of_pusher(
            predicted,
            node_mask,
            self.pusher_xy_px[t],
            self.radius_px + self.margin_px,
            self.rod_half_width_px,
            self.rod,
        )
        self.pushed[t] = int(pushed.sum())
        if self.masks is not None:
            mask = _at(self.masks, t, "mask")
            if mask is not None:
                uv, snapped = snap_far_from_mask(
                    uv, node_mask, mask, self.snap_tolerance_px, always=pushed
                )
                self.snapped[t] = int(snapped.sum())
        own = np.where(node_mask[:, None], np.asarray(predicted, np.float64), np.nan)
        self._last = (t, np.where(node_mask[:, None], uv, np.nan), own, pushed)
        return uv

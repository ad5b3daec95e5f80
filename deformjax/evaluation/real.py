"""Scores of a predicted (or tracked) 2-D graph against a real recording's contour labels, beside
the baselines that say what a score is worth. Arrays in, numbers out (NumPy, SciPy's k-d tree,
OpenCV's rasteriser and optical flow); no pipeline state.

The thesis scores its rollouts against the tracked graph (Section 4.4.1). A real recording has
contour labels instead (``deformjax.io.real``: a polygon per frame whose points slide along the
contour), so a prediction is scored against those:

* :func:`contour_distance` -- the symmetric mean distance between two closed contours (px): each
  contour is sampled along its arc length at least every :data:`SAMPLE_SPACING_PX`, every sample's
  exact distance to the other contour's segments is taken, and the two directed means are
  averaged. The mean (not the Hausdorff maximum) because one bad spot, such as the slit of a deep
  press, would otherwise decide the whole frame; symmetric because a one-sided mean forgives a
  prediction that grows parts the object does not have (or, the other way, loses some).
* :func:`graph_outline` -- the outline of a graph's silhouette
  (:func:`~deformjax.evaluation.tracking.graph_silhouette`: filled triangles, edges and a disc of
  ``radius_px`` around every node): the outer boundary pixels of each connected part, as closed
  polygons of pixel centres (:func:`mask_outline`).
* :func:`carry` -- the nodes' displacement since frame 0, interpolated at points given on
  frame 0, by the scheme a :class:`Carry` names: a thin-plate spline through the nodes'
  displacements (:func:`thin_plate_points`) or inverse-distance weights over the ``k`` nearest
  frame-0 nodes (:func:`carry_points`). The label points carried by the graph's motion are
  compared with the labels at frame t in px per point (:func:`per_point_error`).
* :func:`carried_silhouette_scores` -- the shape a graph's motion predicts: the outline of frame
  0's observed object mask, carried by the nodes' displacements (:func:`carry_contours`) and
  filled again (:func:`contours_pixels`). The graph's own silhouette is only as fine as its node
  spacing (the tracked graph's IoU stays below the segmentation's); this shape keeps the
  observed rim and is what the silhouette IoU of a prediction is judged on.
  :func:`carried_shape` is one frame's shape and :func:`shape_outline` its outline.
* :func:`flow_carried_points` -- the flow floor: the frame-0 points carried frame to frame by
  Farneback optical flow (:func:`~deformjax.perception.flow.optical_flow`, sampled bilinearly at
  each point). That is tracking with every frame seen, not prediction: a prediction learned from
  tracks can hardly do better.
* :func:`graph_scores`, :func:`points_scores` -- the per-frame series (contour distance, IoU of
  the silhouette against the scored label mask, and per point) of a graph or of carried label
  points; :func:`summarise` -- mean over frames 1..T-1 and at the deepest press.

The baseline "nothing moves" is frame 0's graph held still
(:func:`~deformjax.evaluation.tracking.frozen_graph`) or frame 0's labels held still.

Departure from the thesis: it has no labels and scores rollouts against the tracked graph only;
here both the tracked and the predicted graph are scored against the labels.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import NamedTuple

import cv2
import numpy as np
from scipy.spatial import cKDTree

from deformjax.evaluation.tracking import graph_silhouette

SAMPLE_SPACING_PX = 0.5
"""Largest arc-length spacing (px) of the samples :func:`contour_distance` averages over; the
mean over samples is then the arc-length mean to well under 0.1 px on contours of pixel scale."""

DEFAULT_CARRY_K = 4
"""k of :func:`carry_points`: the nodes nearest a label point on frame 0 whose displacements are
blended. Label points lie on the contour, outside the graph's nodes; 4 neighbours span one cell of
the graph's mesh around the point (the nearest node alone jumps from node to node along it)."""


class Carry(NamedTuple):
    """How points given on frame 0 are carried by a graph's motion (:func:`carry`).

    ``scheme``: ``"idw"`` -- each point takes the inverse-distance weighted displacement of its
    ``k`` nearest frame-0 nodes (:func:`carry_points`); ``"thin_plate"`` -- the thin-plate
    spline through all the nodes' displacements, with ``smoothing_px2`` (px squared, in the
    positions' pixels) trading the fit at the nodes for a smoother field
    (:func:`thin_plate_points`). The default is the inverse-distance scheme, which needs no
    scale; the real preset carries by the thin-plate spline
    (:data:`deformjax.pipeline.real_scores.CARRY_SMOOTHING_X_QE2`)."""

    scheme: str = "idw"
    k: int = DEFAULT_CARRY_K
    smoothing_px2: float = 0.0


def _closed(poly) -> np.ndarray:
    p = np.asarray(poly, np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 2:
        raise ValueError(f"a contour must be [K >= 2, 2] (x, y) points, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("a contour holds NaN or infinite points")
    return p


def _contours(contours) -> list[np.ndarray]:
    """One ``[K,2]`` contour or a sequence of them -> a list of closed contours."""
    if isinstance(contours, np.ndarray) and contours.ndim == 2:
        return [_closed(contours)]
    out = [_closed(c) for c in contours]
    if not out:
        raise ValueError("no contour given")
    return out


def _segments(contours: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Start and end points ``[S,2]`` of every edge of the closed contours."""
    a = np.concatenate(contours)
    b = np.concatenate([np.roll(c, -1, axis=0) for c in contours])
    return a, b


def sample_contour(contours, spacing_px: float = SAMPLE_SPACING_PX) -> np.ndarray:
    """Points ``[n,2]`` along closed contours, at most ``spacing_px`` apart along each edge and
    evenly spaced on it (the vertices included), so a mean over them is an arc-length mean."""
    a, b = _segments(_contours(contours))
    length = np.linalg.norm(b - a, axis=1)
    pieces = np.maximum(1, np.ceil(length / spacing_px)).astype(int)
    edge = np.repeat(np.arange(len(a)), pieces)
    start = np.repeat(np.cumsum(pieces) - pieces, pieces)
    frac = (np.arange(edge.size) - start) / pieces[edge]
    return a[edge] + frac[:, None] * (b[edge] - a[edge])


def _segment_distance(p, a, b) -> np.ndarray:
    """Distance from points ``p [...,2]`` to segments ``a -> b [...,2]`` (broadcast)."""
    ab = b - a
    denom = np.maximum((ab**2).sum(-1), 1e-300)
    s = np.clip(((p - a) * ab).sum(-1) / denom, 0.0, 1.0)
    return np.sqrt(((a + s[..., None] * ab - p) ** 2).sum(-1))


def distance_to_contour(points, contours, piece_px: float = 2.0, k: int = 8) -> np.ndarray:
    """``[n]`` exact distance (px) from each of ``points [n,2]`` to the nearest edge of the closed
    ``contours`` (one ``[K,2]`` polygon or a sequence of them).

    The edges are cut into pieces of at most ``piece_px`` (the same polyline, so the same
    distances); a point's distance is the least over the pieces with the ``k`` nearest midpoints
    (a k-d tree). That is exact wherever the k-th midpoint is farther than the best distance plus
    half a piece (no other piece can be closer); the points where it is not are measured against
    the pieces whose midpoints lie within that bound.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    pieces = sample_contour(contours, piece_px)  # vertices of the cut polyline, in order
    cs = _contours(contours)
    ends = np.cumsum([0] + [len(sample_contour(c, piece_px)) for c in cs])
    nxt = np.arange(len(pieces)) + 1
    for lo, hi in zip(ends[:-1], ends[1:], strict=True):
        nxt[hi - 1] = lo  # each contour closes on itself
    a, b = pieces, pieces[nxt]
    half = 0.5 * float(np.linalg.norm(b - a, axis=1).max())
    k = min(int(k), len(a))
    tree = cKDTree(0.5 * (a + b))
    dm, idx = tree.query(pts, k=k)
    dm, idx = dm.reshape(len(pts), k), np.asarray(idx).reshape(len(pts), k)
    out = _segment_distance(pts[:, None, :], a[idx], b[idx]).min(axis=1)
    unsure = np.flatnonzero(dm[:, -1] < out + half) if k < len(a) else np.zeros(0, int)
    if unsure.size:  # every piece that could be closer has its midpoint within out + half
        near = tree.query_ball_point(pts[unsure], r=out[unsure] + half)
        counts = np.fromiter(map(len, near), np.int64, len(near))
        owner = np.repeat(unsure, counts)
        cand = np.fromiter(itertools.chain.from_iterable(near), np.int64, int(counts.sum()))
        d = _segment_distance(pts[owner], a[cand], b[cand])
        np.minimum.at(out, owner, d)
    return out


def contour_distance(a, b, spacing_px: float = SAMPLE_SPACING_PX) -> float:
    """Symmetric mean distance (px) between the closed contours ``a`` and ``b`` (each one
    ``[K,2]`` polygon or a sequence of them): the mean over ``a`` of the distance to ``b`` and the
    mean over ``b`` of the distance to ``a``, averaged (see the module docstring for why)."""
    da = distance_to_contour(sample_contour(a, spacing_px), b)
    db = distance_to_contour(sample_contour(b, spacing_px), a)
    return float(0.5 * (da.mean() + db.mean()))


def mask_outline(mask) -> list[np.ndarray]:
    """The outer boundary of each connected part of ``mask [H,W]``: closed polygons ``[K,2]``
    of boundary pixel centres ``(x, y)`` (``cv2.findContours``, external only: holes are not
    outline). Empty list for an empty mask."""
    m = np.ascontiguousarray(np.asarray(mask, np.uint8))
    if m.ndim != 2:
        raise ValueError(f"mask must be [H,W], got shape {m.shape}")
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = [c.reshape(-1, 2).astype(np.float64) for c in contours]
    return [c if len(c) >= 2 else np.repeat(c, 2, axis=0) for c in out]


def mask_edge_outline(mask, shape=None, upsample: int = 2) -> list[np.ndarray]:
    """The outer outline of ``mask [h,w]`` along its pixels' edges rather than through its
    boundary pixels' centres, in the pixel coordinates of an image of ``shape`` (default the
    mask's own; another shape resizes it, pixel centres aligned as ``cv2.resize`` aligns them).

    The mask is resized bilinearly to ``upsample`` x ``shape`` and thresholded at one half (an
    edge between an object pixel and a background one falls halfway between their centres), its
    :func:`mask_outline` taken there and mapped back: the outline runs ``0.5 / upsample`` px
    outside the boundary pixels' centres, so filling it (:func:`contours_pixels`) gives back the
    mask's pixels. An outline through the centres themselves cuts the boundary pixels in half
    and loses a pixel row on two sides when filled.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must be [H,W], got shape {m.shape}")
    H, W = m.shape if shape is None else (int(shape[0]), int(shape[1]))
    f = int(upsample)
    if f < 1:
        raise ValueError(f"upsample must be at least 1, got {upsample}")
    up = cv2.resize(m.astype(np.float32), (W * f, H * f), interpolation=cv2.INTER_LINEAR)
    return [(c + 0.5) / f - 0.5 for c in mask_outline(up >= 0.5)]


def graph_outline(positions, node_mask, adjacency, shape, radius_px: float) -> list[np.ndarray]:
    """The outline of one frame's 2-D graph (``positions [M,2]`` px, ``node_mask [M]``,
    ``adjacency [M,M]``): :func:`mask_outline` of its
    :func:`~deformjax.evaluation.tracking.graph_silhouette` in an image of ``shape``."""
    return mask_outline(graph_silhouette(positions, node_mask, adjacency, shape, radius_px))


def carry_points(positions, node_mask, points0, k: int = DEFAULT_CARRY_K) -> np.ndarray:
    """The points ``points0 [P,2]`` (given on frame 0) carried by the graph's motion:
    ``[T,P,2]``, frame 0 equal to ``points0``.

    Each point takes the inverse-distance weighted mean displacement ``x_i(t) - x_i(0)`` of its
    ``k`` nearest nodes on frame 0 (weights ``1 / d_i``; a point on a node takes that node's). A
    node missing at frame t (mask off, non-finite) drops out of that frame's mean; a point whose
    ``k`` nodes are all missing keeps its place.
    """
    positions, node_mask, p0 = _carry_inputs(positions, node_mask, points0)
    active = np.flatnonzero(node_mask[0])
    k = min(int(k), active.size)
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    dist, idx = cKDTree(positions[0, active]).query(p0, k=k)
    dist, idx = dist.reshape(len(p0), k), active[np.asarray(idx).reshape(len(p0), k)]
    on_node = dist <= 1e-9
    w = np.where(on_node.any(axis=1, keepdims=True), on_node, 1.0 / np.maximum(dist, 1e-9))
    disp = positions[:, idx] - positions[:1, idx]  # [T,P,k,2]
    present = node_mask[:, idx] & node_mask[:1, idx]  # [T,P,k]
    wt = np.where(present, w[None], 0.0)
    total = wt.sum(axis=-1, keepdims=True)
    moved = (np.where(present[..., None], disp, 0.0) * wt[..., None]).sum(axis=2)
    moved = np.where(total > 0, moved / np.maximum(total, 1e-300), 0.0)
    return p0[None] + moved


def _carry_inputs(positions, node_mask, points0):
    positions = np.asarray(positions, np.float64)
    if positions.ndim != 3 or positions.shape[2] != 2:
        raise ValueError(f"positions must be [T,M,2] px, got shape {positions.shape}")
    node_mask = np.asarray(node_mask, bool) & np.isfinite(positions).all(-1)
    p0 = np.asarray(points0, np.float64)
    if p0.ndim != 2 or p0.shape[1] != 2:
        raise ValueError(f"points0 must be [P,2] px, got shape {p0.shape}")
    if not node_mask[0].any():
        raise ValueError("frame 0 has no active node to carry the points with")
    return positions, node_mask, p0


def thin_plate_points(positions, node_mask, points0, smoothing_px2: float = 0.0) -> np.ndarray:
    """The points ``points0 [P,2]`` (given on frame 0) carried by the graph's motion along the
    thin-plate spline of the nodes' displacements: ``[T,P,2]``, frame 0 equal to ``points0``.

    On each frame t the displacement field ``u(x)`` is the 2-D thin-plate spline (kernel
    ``r^2 log r`` plus an affine part; :class:`scipy.interpolate.RBFInterpolator`) with
    ``u(x_i(0)) ~ x_i(t) - x_i(0)`` at the nodes present on frames 0 and t; ``smoothing_px2``
    (px squared, in the positions' pixels: it scales with the square of the image scale) lets
    the field pass off the nodes for less bending (0: exactly through them). The spline is the
    smoothest field through the nodes (least bending energy), it reproduces an affine motion of
    the nodes exactly, and outside the nodes' hull, where a contour point lies (the rim nodes
    sit about a quantisation distance inside the silhouette), it continues the affine part
    instead of freezing onto the nearest nodes as inverse-distance weights do. A frame with
    fewer than 3 nodes present, or whose system is singular (nodes on one line, or two nodes on
    one spot with ``smoothing_px2 = 0``), carries every point by their mean displacement (none
    present: the points keep their place).
    """
    from scipy.interpolate import RBFInterpolator

    positions, node_mask, p0 = _carry_inputs(positions, node_mask, points0)
    if smoothing_px2 < 0 or not np.isfinite(smoothing_px2):
        raise ValueError(f"smoothing_px2 must be finite and >= 0, got {smoothing_px2}")
    out = np.repeat(p0[None], len(positions), axis=0)
    for t in range(1, len(positions)):
        ok = node_mask[0] & node_mask[t]
        if not ok.any():
            continue
        x0, disp = positions[0, ok], positions[t, ok] - positions[0, ok]
        if not disp.any():  # frame 0's graph held still
            continue
        try:
            if ok.sum() < 3:
                raise np.linalg.LinAlgError("fewer than 3 nodes")
            field = RBFInterpolator(
                x0, disp, kernel="thin_plate_spline", smoothing=float(smoothing_px2)
            )
            out[t] = p0 + field(p0)
        except (np.linalg.LinAlgError, ValueError):  # too few nodes, or all on one line
            out[t] = p0 + disp.mean(axis=0)
    return out


def carry(positions, node_mask, points0, how: Carry = Carry()) -> np.ndarray:
    """``points0 [P,2]`` carried by the graph's motion ``[T,P,2]`` by the scheme ``how``
    (:class:`Carry`: :func:`thin_plate_points` or :func:`carry_points`)."""
    if how.scheme == "thin_plate":
        return thin_plate_points(positions, node_mask, points0, how.smoothing_px2)
    if how.scheme == "idw":
        return carry_points(positions, node_mask, points0, how.k)
    raise ValueError(f"Carry.scheme must be 'thin_plate' or 'idw', got {how.scheme!r}")


def carry_contours(positions, node_mask, contours0, how: Carry = Carry()) -> list:
    """The closed ``contours0`` (a sequence of ``[K,2]`` polygons given on frame 0, e.g. the
    :func:`mask_outline` of frame 0's segmentation mask) carried by the graph's motion
    (:func:`carry` on all their vertices at once, by the scheme ``how``): ``[T]`` lists of
    contours."""
    cs = _contours(contours0)
    ends = np.cumsum([0] + [len(c) for c in cs])
    moved = carry(positions, node_mask, np.concatenate(cs), how)
    return [[m[lo:hi] for lo, hi in zip(ends[:-1], ends[1:], strict=True)] for m in moved]


def carried_silhouette_scores(
    positions,
    node_mask,
    outline0,
    label_polygons,
    label_masks: Sequence[np.ndarray | None],
    shape,
    exclude=None,
    how: Carry = Carry(),
) -> dict[str, np.ndarray]:
    """Per-frame scores ``[T]`` of the shape a graph's motion predicts from frame 0's
    observation: ``outline0`` (the outline of frame 0's object mask, :func:`mask_edge_outline`)
    carried by the graph's node displacements (:func:`carry_contours` by the scheme ``how``)
    and filled again
    (:func:`contours_pixels`), minus ``exclude(t)`` (``bool [H,W]`` or ``None``: the pixels the
    object cannot occupy at frame t, the pusher's ball and rod; the scored label mask has the
    ball removed).

    ``contour_px``: :func:`contour_distance` between the scored shape's outline and
    ``label_polygons[t]`` (with ``exclude``, the outline of the carried shape minus those pixels,
    along its pixel edges, :func:`mask_edge_outline`: the outline of the very shape the IoU
    judges; without it, the carried outline itself); ``iou``: the filled carried outline (minus
    ``exclude(t)``) against ``label_masks[t]`` (NaN where that is ``None``). Give ``outline0``
    along the mask's pixel edges (:func:`mask_edge_outline`), so that frame 0's carried shape
    fills the mask itself.

    The graph's own silhouette
    (:func:`~deformjax.evaluation.tracking.graph_silhouette`) is the union of triangles, edges
    and discs around its nodes, so its rim is as coarse as the node spacing; this shape keeps
    the observed mask's rim and moves it as the graph moves (frame 0's graph held still gives
    frame 0's mask held still).
    """
    T = np.asarray(positions).shape[0]
    if len(label_polygons) != T or len(label_masks) != T:
        raise ValueError(
            f"need one label polygon and one label mask per frame ({T}), got "
            f"{len(label_polygons)} and {len(label_masks)}"
        )
    carried = carry_contours(positions, node_mask, outline0, how)
    contour, iou = np.full(T, np.nan), np.full(T, np.nan)
    for t in range(T):
        cut = None if exclude is None else exclude(t)
        if cut is None and label_masks[t] is None:
            contour[t] = contour_distance(carried[t], label_polygons[t])
            continue
        filled = carried_shape(carried[t], shape, cut)
        if cut is not None:  # the scored shape's own outline, along its pixel edges
            outline = shape_outline(filled)
            contour[t] = contour_distance(outline, label_polygons[t]) if outline else np.nan
        else:
            contour[t] = contour_distance(carried[t], label_polygons[t])
        if label_masks[t] is not None:
            iou[t] = _iou(filled, label_masks[t])
    return {"contour_px": contour, "iou": iou}


def carried_shape(contours, shape, cut=None) -> np.ndarray:
    """``bool [H,W]`` the shape one frame's carried outline predicts (:func:`carry_contours`):
    the pixels inside ``contours`` (:func:`contours_pixels`) minus ``cut`` (``bool [H,W]`` or
    ``None``: the pixels the object cannot occupy, the pusher's)."""
    filled = contours_pixels(contours, shape)
    return filled if cut is None else filled & ~np.asarray(cut, bool)


def shape_outline(mask, pad: int = 2) -> list[np.ndarray]:
    """:func:`mask_edge_outline` of ``mask [H,W]`` (the outline along its pixel edges),
    computed on its bounding box (plus ``pad`` pixels) and placed back in the mask's
    coordinates: the same outline for a fraction of the pixels."""
    ys, xs = np.nonzero(mask)
    if ys.size == 0:
        return []
    y0, x0 = max(0, ys.min() - pad), max(0, xs.min() - pad)
    y1, x1 = min(mask.shape[0], ys.max() + pad + 1), min(mask.shape[1], xs.max() + pad + 1)
    return [c + (x0, y0) for c in mask_edge_outline(mask[y0:y1, x0:x1])]


def pusher_pixels(shape, disc, rod_width_px: float = 0.0) -> np.ndarray:
    """``bool [H,W]`` the pusher's pixels: the disc ``(cx, cy, r)`` of its ball and, for
    ``rod_width_px > 0``, the rod above it (a strip that wide from the ball's centre to the
    image's top edge: a finger pressing from above, as the segmentation's default cuts it)."""
    H, W = int(shape[0]), int(shape[1])
    cx, cy, r = (float(v) for v in disc)
    ys, xs = np.arange(H, dtype=np.float64)[:, None], np.arange(W, dtype=np.float64)[None, :]
    out = (xs - cx) ** 2 + (ys - cy) ** 2 <= r * r
    if rod_width_px > 0:
        out |= (np.abs(xs - cx) <= rod_width_px / 2) & (ys <= cy)
    return out


def flow_carried_points(frames: Sequence[np.ndarray], points0, margin_px: int = 40) -> np.ndarray:
    """The flow floor: ``points0 [P,2]`` (on ``frames[0]``) carried from frame to frame by
    Farneback optical flow sampled bilinearly at each point, ``[T,P,2]``.

    The flow is computed on the points' bounding box plus ``margin_px`` (enough for the pyramid's
    reach at the motion of one frame). A point that leaves the frame keeps its last place.
    """
    from deformjax.perception.flow_field import box_around, optical_flow

    p = np.asarray(points0, np.float64).copy()
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points0 must be [P,2] px, got shape {p.shape}")
    out = [p.copy()]
    for prev, cur in zip(frames[:-1], frames[1:], strict=True):
        box = box_around(p, np.asarray(prev).shape[:2], margin_px)
        flow, inside = optical_flow(prev, cur, box).sample(p)
        p = p + np.where(inside[:, None], flow, 0.0)
        out.append(p.copy())
    return np.stack(out)


def contours_pixels(contours, shape, exclude_disc=None) -> np.ndarray:
    """``bool [H,W]`` the pixels whose centre (integer ``x, y``) lies inside the closed
    ``contours`` (one ``[P,2]`` polygon or a sequence of them) by the even-odd rule over all
    their edges together, minus the disc ``exclude_disc = (cx, cy, r)`` (the fingertip).

    Scanlines: on each pixel row every edge with one end at or above the row's centre and the
    other below it is crossed at some x; a pixel centre is inside where an odd number of
    crossings lies strictly left of it. Each crossing toggles the pixels right of it, so a
    cumulative sum of toggles along the row gives the parity: one pass over the crossings and
    one over the pixels, for polygons of thousands of vertices (a carried outline). Separate
    parts' outlines fill as their union; where one carried outline crosses itself, the piece
    covered twice counts as outside (the even-odd rule).
    """
    cs = [np.asarray(c, np.float64) for c in _contours_of(contours)]
    H, W = int(shape[0]), int(shape[1])
    mask = np.zeros((H, W), bool)
    a = np.concatenate(cs)
    b = np.concatenate([np.roll(c, -1, axis=0) for c in cs])
    y0, y1 = max(0, int(np.ceil(a[:, 1].min()))), min(H - 1, int(np.floor(a[:, 1].max())))
    x0, x1 = max(0, int(np.ceil(a[:, 0].min()))), min(W - 1, int(np.floor(a[:, 0].max())))
    if y0 > y1 or x0 > x1:
        return mask
    ys = np.arange(y0, y1 + 1, dtype=np.float64)[:, None]
    crosses = ((a[:, 1] <= ys) & (b[:, 1] > ys)) | ((b[:, 1] <= ys) & (a[:, 1] > ys))  # [R,E]
    row, edge = np.nonzero(crosses)
    ya, yb = a[edge, 1], b[edge, 1]
    x = a[edge, 0] + (ys[row, 0] - ya) * (b[edge, 0] - a[edge, 0]) / (yb - ya)
    C = x1 - x0 + 1
    # x < column x0 + j  <=>  j >= floor(x) + 1 - x0: the first column the crossing toggles
    first = np.clip(np.floor(x).astype(np.int64) + 1 - x0, 0, C)
    toggles = np.zeros((y1 - y0 + 1, C + 1), np.int64)
    np.add.at(toggles, (row, first), 1)
    inside = (np.cumsum(toggles[:, :C], axis=1) % 2) == 1
    if exclude_disc is not None:
        cx, cy, r = (float(v) for v in exclude_disc)
        xs = np.arange(x0, x1 + 1, dtype=np.float64)
        inside &= (xs[None, :] - cx) ** 2 + (ys - cy) ** 2 > r * r
    mask[y0 : y1 + 1, x0 : x1 + 1] = inside
    return mask


def _contours_of(contours) -> list[np.ndarray]:
    """:func:`_contours` for polygons to fill: each needs at least 3 vertices."""
    cs = _contours(contours)
    for c in cs:
        if len(c) < 3:
            raise ValueError(f"polygon must be [P >= 3, 2] (x, y) points, got shape {c.shape}")
    return cs


def polygon_pixels(poly, shape, exclude_disc=None) -> np.ndarray:
    """``bool [H,W]`` the pixels whose centre (integer ``x, y``) lies inside the closed polygon
    ``poly [P,2]``, minus the disc ``exclude_disc = (cx, cy, r)`` (the fingertip).

    The set :func:`deformjax.io.real.polygon_mask` gives (the even-odd rule of
    :func:`contours_pixels`; the same set for a simple polygon, which is all the label masks are
    scored on), computed by scanlines, which matters when every frame of every series is scored.
    """
    poly = np.asarray(poly, np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
        raise ValueError(f"polygon must be [P >= 3, 2] (x, y) points, got shape {poly.shape}")
    return contours_pixels(poly, shape, exclude_disc)


def scored_mask(poly, shape, exclude_disc=None) -> np.ndarray | None:
    """The scored label mask of one frame (:func:`deformjax.io.real.scored_label_mask`'s rule):
    :func:`polygon_pixels` minus the fingertip disc, ``None`` where the polygon self-crosses."""
    from deformjax.io.real import polygon_is_simple

    if not polygon_is_simple(poly):
        return None
    return polygon_pixels(poly, shape, exclude_disc)


def per_point_error(points, labels) -> np.ndarray:
    """``[T]`` mean distance (px) between ``points [T,P,2]`` and ``labels [T,P,2]``, point by
    point (index i against index i)."""
    points, labels = np.asarray(points, np.float64), np.asarray(labels, np.float64)
    if points.shape != labels.shape or points.ndim != 3:
        raise ValueError(
            f"points and labels must both be [T,P,2], got {points.shape}, {labels.shape}"
        )
    return np.linalg.norm(points - labels, axis=-1).mean(axis=1)


def _iou(a, b) -> float:
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def graph_scores(
    positions,
    node_mask,
    adjacency,
    label_polygons,
    label_masks: Sequence[np.ndarray | None],
    shape,
    radius_px: float,
    labels=None,
    how: Carry = Carry(),
) -> dict[str, np.ndarray]:
    """Per-frame scores ``[T]`` of a 2-D graph sequence against the labels.

    ``contour_px``: :func:`contour_distance` between the graph's outline (:func:`graph_outline`
    with ``radius_px``) and ``label_polygons[t] [P,2]``; ``iou``: its silhouette against
    ``label_masks[t]`` (NaN where that is ``None``, a self-crossing polygon); ``per_point_px``
    (when ``labels [T,P,2]`` are given): the frame-0 labels carried by the graph
    (:func:`carry` by the scheme ``how``) against ``labels``. NaN where the graph has no outline.
    """
    positions = np.asarray(positions, np.float64)
    node_mask = np.asarray(node_mask, bool)
    adjacency = np.asarray(adjacency, bool)
    T = positions.shape[0]
    if len(label_polygons) != T or len(label_masks) != T:
        raise ValueError(
            f"need one label polygon and one label mask per frame ({T}), got "
            f"{len(label_polygons)} and {len(label_masks)}"
        )
    contour, iou = np.full(T, np.nan), np.full(T, np.nan)
    for t in range(T):
        sil = graph_silhouette(positions[t], node_mask[t], adjacency[t], shape, radius_px)
        outline = mask_outline(sil)
        if outline:
            contour[t] = contour_distance(outline, label_polygons[t])
        if label_masks[t] is not None:
            iou[t] = _iou(sil, label_masks[t])
    out = {"contour_px": contour, "iou": iou}
    if labels is not None:
        labels = np.asarray(labels, np.float64)
        out["per_point_px"] = per_point_error(carry(positions, node_mask, labels[0], how), labels)
    return out


def points_scores(
    points,
    labels,
    order,
    label_masks: Sequence[np.ndarray | None],
    shape,
    exclude_discs=None,
) -> dict[str, np.ndarray]:
    """Per-frame scores ``[T]`` of carried label points ``points [T,P,2]`` against
    ``labels [T,P,2]``: ``contour_px`` between the polygons both make in ``order`` (the label
    polygon's vertex order, :func:`deformjax.io.real.label_polygon`), ``iou`` of the carried
    polygon's mask (minus ``exclude_discs[t] = (cx, cy, r)``, the fingertip, as the scored label
    mask has it removed) against ``label_masks[t]``, and ``per_point_px``."""
    points, labels = np.asarray(points, np.float64), np.asarray(labels, np.float64)
    T = labels.shape[0]
    order = np.asarray(order)
    contour, iou = np.full(T, np.nan), np.full(T, np.nan)
    for t in range(T):
        contour[t] = contour_distance(points[t][order], labels[t][order])
        if label_masks[t] is not None:
            disc = None if exclude_discs is None else exclude_discs[t]
            iou[t] = _iou(polygon_pixels(points[t][order], shape, disc), label_masks[t])
    return {"contour_px": contour, "iou": iou, "per_point_px": per_point_error(points, labels)}


def deepest_frame(pusher_xy) -> int:
    """The deepest press: the frame where the pusher ``[T,2]`` is farthest from its frame-0
    place (the first such frame)."""
    xy = np.asarray(pusher_xy, np.float64)
    return int(np.argmax(np.linalg.norm(xy - xy[:1], axis=-1)))


def summarise(series: dict[str, np.ndarray], deepest: int) -> dict[str, float]:
    """``<score>_mean`` (over frames 1..T-1, NaN frames left out) and ``<score>_deepest`` of each
    per-frame series."""
    out = {}
    for name, s in series.items():
        s = np.asarray(s, np.float64)
        later = s[1:] if s.size > 1 else s
        out[f"{name}_mean"] = float(np.nanmean(later)) if np.isfinite(later).any() else np.nan
        out[f"{name}_deepest"] = float(s[deepest])
    return out

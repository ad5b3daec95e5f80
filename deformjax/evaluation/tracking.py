"""Scores of a tracked graph: does each node follow its material, and does the graph cover the
object? Arrays in, numbers out (NumPy, SciPy's k-d tree, OpenCV's rasteriser); no pipeline state.

The thesis judges region correspondence by eye (Section 3.3.3, Figures 3.16-3.18) and itself notes
that the graph "is not entirely capturing the long-term deformation dynamics" (Section 4.5). These
functions turn that into numbers, in two families:

* with ground truth (synthetic world: material particles) -- :func:`material_anchors` and
  :func:`material_drift`: each node is anchored on frame 0 to the mean of its ``k`` nearest
  particles; its drift at frame t is how far it has moved away from that anchor, relative to their
  frame-0 offset. The same numbers for :func:`frozen_graph` (frame 0's graph held still) are the
  baseline: a tracker that does not beat it has learnt nothing about the motion.
* label-free (real recordings) -- :func:`rms_displacement` (loop closure: material back at rest
  brings a node that follows it back to where it started; cycle consistency: track forward, then
  backward from the last state, and compare the end with the start), :func:`graph_silhouette` +
  :func:`~deformjax.perception.segmentation.iou` (silhouette IoU against a label polygon),
  :func:`coverage` (mean distance from object pixels to the nearest node) and
  :func:`on_object_fraction` (nodes and edge midpoints inside the object: edges must not bridge
  the background).

Units are the caller's: metres for clouds, pixels for silhouettes; nothing here converts.
Positions follow the tracker's layout: ``positions [T,M,D]``, ``node_mask [T,M]``, a node counts
only where its mask is set and its position is finite.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np
from scipy.spatial import cKDTree

DEFAULT_K = 8
"""k of :func:`material_anchors`. The synthetic objects carry a few thousand particles, a few
millimetres apart; the 8 nearest particles of a node span about one particle spacing around it,
small beside a node's region at QE_max = 5 mm (so the anchor stays local), yet they average out
the jitter of any single particle."""


def _tracks(positions, node_mask) -> tuple[np.ndarray, np.ndarray]:
    positions = np.asarray(positions, np.float64)
    node_mask = np.asarray(node_mask, bool)
    if positions.ndim != 3:
        raise ValueError(f"positions must be [T,M,D], got shape {positions.shape}")
    if node_mask.shape != positions.shape[:2]:
        raise ValueError(f"node_mask must be [T,M]={positions.shape[:2]}, got {node_mask.shape}")
    return positions, node_mask & np.all(np.isfinite(positions), axis=-1)


def _rms_rows(sq: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per row, the root mean of ``sq`` over the entries where ``valid``; NaN for an empty row."""
    n = valid.sum(axis=-1)
    total = np.where(valid, sq, 0.0).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.sqrt(total / np.maximum(n, 1)), np.nan)


# ------------------------------------------------------------------------------ with ground truth


def material_anchors(
    positions, node_mask, particles, k: int = DEFAULT_K, frame: int = 0
) -> np.ndarray:
    """Ground-truth anchors of the nodes: for every node active at ``frame``, the mean current
    position, at every frame, of the ``k`` particles nearest to it at ``frame``.

    ``particles [T,P,D]`` are the material points in the same units as ``positions``. Returns
    ``[T,M,D]`` (NaN for nodes inactive at ``frame``).
    """
    positions, node_mask = _tracks(positions, node_mask)
    particles = np.asarray(particles, np.float64)
    T, M, D = positions.shape
    if particles.ndim != 3 or particles.shape[0] != T or particles.shape[2] != D:
        raise ValueError(f"particles must be [T={T},P,{D}], got shape {particles.shape}")
    P = particles.shape[1]
    if not 1 <= k <= P:
        raise ValueError(f"k must be in 1..{P} (the number of particles), got {k}")
    anchors = np.full((T, M, D), np.nan)
    active = np.flatnonzero(node_mask[frame])
    if active.size == 0:
        return anchors
    d2 = ((positions[frame, active, None, :] - particles[frame, None, :, :]) ** 2).sum(-1)
    nearest = np.argpartition(d2, k - 1, axis=1)[:, :k]  # [A,k] particle ids
    anchors[:, active] = particles[:, nearest].mean(axis=2)  # [T,A,D]
    return anchors


def frozen_graph(positions, node_mask) -> tuple[np.ndarray, np.ndarray]:
    """The baseline "a graph that never moves": frame 0's nodes held still on every frame
    (``[T,M,D]`` positions and ``[T,M]`` mask)."""
    positions, node_mask = _tracks(positions, node_mask)
    T = positions.shape[0]
    return np.repeat(positions[:1], T, axis=0), np.repeat(node_mask[:1], T, axis=0)


def drift_per_frame(positions, node_mask, anchors) -> np.ndarray:
    """Per frame, the RMS over nodes of the drift from the material,
    ``|(x_t - a_t) - (x_0 - a_0)|`` for node position ``x`` and its anchor ``a``
    (:func:`material_anchors`). A node counts at frame t when it is active at frame 0 and at t.
    Returns ``[T]``, NaN where no node counts; frame 0 is 0 by construction."""
    positions, node_mask = _tracks(positions, node_mask)
    anchors = np.asarray(anchors, np.float64)
    if anchors.shape != positions.shape:
        raise ValueError(f"anchors must be [T,M,D]={positions.shape}, got {anchors.shape}")
    rel = (positions - anchors) - (positions[:1] - anchors[:1])
    valid = node_mask & node_mask[:1] & np.all(np.isfinite(anchors), axis=-1)
    sq = (np.where(valid[..., None], rel, 0.0) ** 2).sum(-1)
    return _rms_rows(sq, valid)


class Drift(NamedTuple):
    """Drift from the material of a tracked graph and of its frozen baseline.

    ``tracked`` and ``frozen`` are ``[T]`` (RMS over nodes per frame, the input's units);
    ``deepest`` is the frame index the ``*_deepest`` summaries use.
    """

    tracked: np.ndarray
    frozen: np.ndarray
    deepest: int

    def summary(self) -> dict[str, float]:
        """``mean`` (over frames 1..T-1), ``deepest`` and ``end`` (last frame), for the tracked
        graph and (``frozen_*``) the frozen one, plus ``ratio_mean`` = tracked / frozen mean."""
        out: dict[str, float | int] = {"deepest_frame": int(self.deepest)}
        for prefix, series in (("", self.tracked), ("frozen_", self.frozen)):
            later = series[1:] if series.size > 1 else series
            out[f"{prefix}mean"] = float(np.nanmean(later)) if np.isfinite(later).any() else np.nan
            out[f"{prefix}deepest"] = float(series[self.deepest])
            out[f"{prefix}end"] = float(series[-1])
        frozen = out["frozen_mean"]
        out["ratio_mean"] = float(out["mean"] / frozen) if frozen > 0 else float("nan")
        return out


def material_drift(
    positions, node_mask, particles, k: int = DEFAULT_K, deepest: int | None = None
) -> Drift:
    """Drift from the material (:func:`drift_per_frame`) of a tracked graph beside the frozen
    graph's (:func:`frozen_graph`), both anchored on the same frame-0 particles.

    The frozen graph's drift is the RMS material displacement under frame 0's nodes. ``deepest``
    is the frame of the deepest squeeze; by default the frame where that displacement is largest
    (the frame the material is furthest from its rest shape), which needs no hand trajectory.
    """
    positions, node_mask = _tracks(positions, node_mask)
    anchors = material_anchors(positions, node_mask, particles, k=k)
    tracked = drift_per_frame(positions, node_mask, anchors)
    frozen = drift_per_frame(*frozen_graph(positions, node_mask), anchors)
    if deepest is None:
        deepest = int(np.nanargmax(frozen)) if np.isfinite(frozen).any() else 0
    T = positions.shape[0]
    if not -T <= deepest < T:
        raise ValueError(f"deepest must be a frame index in 0..{T - 1}, got {deepest}")
    return Drift(tracked, frozen, int(deepest) % T)


# --------------------------------------------------------------------------------- label-free


def rms_displacement(a, b, mask_a, mask_b=None) -> float:
    """RMS over nodes of ``|a_i - b_i|`` for the nodes active (and finite) in both ``a [M,D]`` and
    ``b [M,D]``: loop closure with the first and the last frame of one track, cycle consistency
    with the start of the forward track and the end of the backward one. NaN if no node counts."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim != 2 or a.shape != b.shape:
        raise ValueError(f"a and b must both be [M,D] of one shape, got {a.shape} and {b.shape}")
    mask_a = np.asarray(mask_a, bool)
    mask_b = mask_a if mask_b is None else np.asarray(mask_b, bool)
    if mask_a.shape != a.shape[:1] or mask_b.shape != a.shape[:1]:
        raise ValueError(f"masks must be [M]={a.shape[:1]}, got {mask_a.shape}, {mask_b.shape}")
    valid = mask_a & mask_b & np.isfinite(a).all(-1) & np.isfinite(b).all(-1)
    return float(_rms_rows(((a - b) ** 2).sum(-1), valid))


def _graph_2d(positions, node_mask, adjacency=None):
    positions = np.asarray(positions, np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise ValueError(
            f"positions must be one frame's [M,2] pixels (u, v), got {positions.shape}"
        )
    M = positions.shape[0]
    mask = np.asarray(node_mask, bool)
    if mask.shape != (M,):
        raise ValueError(f"node_mask must be [M]=({M},), got {mask.shape}")
    mask = mask & np.isfinite(positions).all(-1)
    if adjacency is None:
        return positions, mask, None
    adj = np.asarray(adjacency, bool)
    if adj.shape != (M, M):
        raise ValueError(f"adjacency must be [M,M]=({M},{M}), got {adj.shape}")
    adj = adj & adj.T & mask[:, None] & mask[None, :]
    np.fill_diagonal(adj, False)
    return positions, mask, adj


def _shape_hw(shape) -> tuple[int, int]:
    if len(shape) < 2 or min(shape[:2]) < 1:
        raise ValueError(f"shape must be an image size (H, W), got {tuple(shape)}")
    return int(shape[0]), int(shape[1])


def graph_triangles(adjacency) -> np.ndarray:
    """The 3-cliques ``[n,3]`` (ids ``i < j < k``) of a symmetric boolean ``adjacency [M,M]``:
    the triangles of the graph (competitive Hebbian learning builds a subgraph of the Delaunay
    triangulation, so on a 2-D silhouette these are the cells of the graph's mesh)."""
    adj = np.asarray(adjacency, bool)
    upper = np.triu(adj, 1)
    i, j = np.nonzero(upper)
    if i.size == 0:
        return np.zeros((0, 3), int)
    common = upper[i] & upper[j]  # [E,M]: k adjacent to both, k > i and k > j
    e, k = np.nonzero(common)
    return np.stack([i[e], j[e], k], axis=1)


def graph_silhouette(positions, node_mask, adjacency, shape, radius_px: float) -> np.ndarray:
    """The region a 2-D graph covers, ``[H,W] bool``: its filled triangles, its edges drawn
    ``2 * radius_px`` wide and a disc of ``radius_px`` around every active node.

    This is the silhouette the graph claims; compared with a label polygon by IoU it fails both a
    graph that leaves part of the object bare and one whose triangles bridge the background (the
    dent around a pressing finger). The rasterisation is OpenCV's (``fillConvexPoly``, ``line``,
    ``circle`` with 1/16 px sub-pixel precision), so a boundary pixel can go either way.
    """
    positions, mask, adj = _graph_2d(positions, node_mask, adjacency)
    H, W = _shape_hw(shape)
    if not radius_px >= 0:
        raise ValueError(f"radius_px must be >= 0, got {radius_px}")
    canvas = np.zeros((H, W), np.uint8)
    shift = 4
    fixed = np.round(positions * (1 << shift)).astype(np.int64)
    fixed[~mask] = 0
    tris = graph_triangles(adj)
    for tri in fixed[tris].astype(np.int32):  # one call each: fillPoly's even-odd rule would
        cv2.fillConvexPoly(canvas, tri, 1, cv2.LINE_8, shift)  # cancel overlapping triangles
    r = int(round(radius_px * (1 << shift)))
    width = max(1, int(round(2 * radius_px)))
    for a, b in zip(*np.nonzero(np.triu(adj, 1)), strict=True):
        cv2.line(canvas, tuple(fixed[a].tolist()), tuple(fixed[b].tolist()), 1, width, 8, shift)
    for n in np.flatnonzero(mask):
        cv2.circle(canvas, tuple(fixed[n].tolist()), r, 1, -1, cv2.LINE_8, shift)
    return canvas.astype(bool)


def coverage(object_mask, positions, node_mask) -> float:
    """Mean distance (px) from the object's pixels to the nearest active node: how well the graph
    covers the object (the QE of Eq. 3.1 with every object pixel as a sample). A graph that misses
    a part of the object (a shaded third, say) scores far above its QE_max. Pixel centres are the
    integer coordinates ``(u, v) = (column, row)``. NaN if the mask is empty or no node is
    active."""
    obj = np.asarray(object_mask, bool)
    if obj.ndim != 2:
        raise ValueError(f"object_mask must be [H,W] bool, got shape {obj.shape}")
    positions, mask, _ = _graph_2d(positions, node_mask)
    v, u = np.nonzero(obj)
    if u.size == 0 or not mask.any():
        return float("nan")
    dist, _ = cKDTree(positions[mask]).query(np.stack([u, v], axis=1).astype(np.float64))
    return float(dist.mean())


def _inside(object_mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Whether the pixels nearest to points ``uv [n,2]`` are object pixels (off the image: no)."""
    H, W = object_mask.shape
    col, row = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    out = np.zeros(uv.shape[0], bool)
    out[ok] = object_mask[row[ok], col[ok]]
    return out


def on_object_fraction(object_mask, positions, node_mask, adjacency) -> tuple[float, float]:
    """``(nodes, edge midpoints)``: the fraction of active nodes, and of edge midpoints, whose
    nearest pixel is an object pixel. An edge that bridges the background (around a pressing
    finger) puts its midpoint off the object. NaN for a part with nothing to count."""
    obj = np.asarray(object_mask, bool)
    if obj.ndim != 2:
        raise ValueError(f"object_mask must be [H,W] bool, got shape {obj.shape}")
    positions, mask, adj = _graph_2d(positions, node_mask, adjacency)
    nodes = _inside(obj, positions[mask])
    a, b = np.nonzero(np.triu(adj, 1))
    mids = _inside(obj, 0.5 * (positions[a] + positions[b]))
    frac = lambda x: float(x.mean()) if x.size else float("nan")  # noqa: E731
    return frac(nodes), frac(mids)

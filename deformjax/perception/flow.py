"""Image motion for flow-guided tracking: where did each node's material go between two frames?

Beyond the thesis (Section 4.5: its graphs follow the silhouette, not the material). Before each
continual frame's ADAPTATION, ``gng.track(..., predicted=FlowPredictor(...))`` moves every node
by the dense optical flow between the previous and the new frame, sampled at the node's pixel;
ADAPTATION then corrects the nodes onto the new cloud. ``deformjax.gng`` stays arrays only: this
module turns images into the predicted node positions ``[M, D]`` it takes.

How the file is organised:

* :class:`FlowField` / :func:`optical_flow` -- dense flow (OpenCV Farneback, or DIS) on a crop
  of the frames (the nodes' bounding box plus a margin: flow is only needed where nodes are, and
  its cost grows with the area), sampled bilinearly at sub-pixel positions.
* :func:`object_flow` -- with the object's mask, the flow averaged over the object's pixels
  near each pixel, so a node on the silhouette moves with the material, not the background.
* :func:`flow_reliable` -- the forward-backward check: a pixel carried forward and back must
  return to itself (|f + b|^2 <= 0.01 (|f|^2 + |b|^2) + 0.5 px^2, the occlusion test of
  Sundaram, Brox & Keutzer, ECCV 2010), so pixels the finger covers or uncovers are rejected.
* :func:`fill_from_neighbours` -- nodes with no reliable motion of their own (failed check, off
  the new mask, no depth) take the mean displacement of their graph neighbours that have one,
  repeated hop by hop, so a covered region moves with the material around it; a component with
  no reliable node keeps its place (the thesis' step).
* :func:`snap_to_mask` -- optionally, a node still off the new frame's mask moves to the nearest
  object pixel (2-D), so the graph keeps no node on the finger or the background.
* :func:`object_frame` -- with the object's mask, the frame the flow sees: everything off the
  object flattened to the object's median grey, so a moving finger's texture cannot drag the
  object's flow along (Farneback's windows otherwise blend it in, consistently forwards and
  backwards, so the forward-backward check keeps it).
* :func:`surface_depth` -- the object surface's depth at a sub-pixel point: a plane fitted to
  the object's depth pixels around it (mask, gate around their median), so neither one pixel's
  sensor noise nor a depth edge (finger in front, background behind a silhouette) enters the
  node's 3-D motion.
* :func:`view_cosine` and :func:`fingertip_motion` -- two optional rules for nodes whose own
  flow is doubtful, both off by default because neither helped on the synthetic world
  (``docs/flow_tracking.md``): a node whose surface is seen edge-on moves with its neighbours;
  a covered node near a fingertip moves with the fingertip.
* :func:`carry_pixels` (D=2, pixels) and :func:`carry_points` (D=3, camera-frame metres: the
  node's pixel is carried by the flow and moved by the surface's 3-D displacement between the
  two pixels, the node keeping its offset from the surface) -- one frame's prediction from
  arrays.
* :class:`FlowPredictor` -- the ``predicted(t, state)`` callback of ``gng.track`` over a
  recording's frames (and masks, depths), with the reliable fraction of every frame recorded;
  :class:`MaskLog` keeps a segmenter's masks for it. Its motion is measured against a
  keyframe: each node's anchor (where it was on the keyframe) carried by the flow from the
  keyframe to the new frame, when that flow passes the same checks and has moved the node at
  most ``KEYFRAME_MAX_PX``; the chained flow (previous frame to new frame) for the others. A
  new keyframe is taken when fewer than ``KEYFRAME_MIN_RELIABLE`` of the nodes pass.

Choices: Farneback at full resolution, because on the real sponge press points it carries
through the press and the release come back far closer to where they started than with DIS,
sparse Lucas-Kanade or Farneback at half resolution (``docs/flow_tracking.md``); its parameters
are OpenCV's tutorial values (pyramid scale 0.5, 3 levels, 15 px window, 3 iterations, poly_n 5,
sigma 1.2). Node positions are never rounded: the flow is sampled bilinearly, the depth read
from a plane at the sub-pixel point. Departures from the plain carry ("flow at the node's pixel,
depth at the new pixel"), both measured on the synthetic world with
ground-truth material motion (``experiments/flow_attribution.py``, ``docs/flow_tracking.md``):
the flow is computed on object-only frames, and the depth is read from the fitted surface at
both ends of the motion rather than from single pixels.

Two more departures for 3-D graphs (:data:`DEFAULT_KEYFRAMES`, :data:`DEFAULT_ADAPTATION_KEPT`;
options for 2-D ones), for material that is still or comes back (same measurements): the motion
is measured against a keyframe rather than only chained frame to frame, so a node the finger
covered while its material moved and came back returns onto it once seen again (chained, the
motion it missed is lost for good), and a 3-D prediction keeps none of ADAPTATION
(``adaptation_kept="none"``, :data:`DEFAULT_ADAPTATION_KEPT`): ADAPTATION corrects the graph
``track`` returns for each frame, while the flow alone says where each node's material went.
Per-frame flow noise on still material does not random-walk the nodes either way on the
synthetic world (its drift stays flat between the touches); what accumulated were the
touches' errors.

A third, for the graph each frame returns (:data:`DEFAULT_TRUSTED_CORRECTION`): a 3-D node whose
own flow was trusted keeps none of ADAPTATION's correction (optionally its part along the
surface normal; the answer is a :class:`deformjax.gng.Prediction`, applied by
:mod:`deformjax.gng.guided`): ADAPTATION's pull towards each Voronoi centroid slides trusted
nodes along the surface as much as it corrects them across it, the slide was most of what
separated the returned graph from the flow's own track, and the depth lift has already put a
trusted node on the new frame's surface. Nodes the flow did not measure (covered) are
corrected as the thesis corrects them.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

FLOW_METHODS = ("farneback", "dis")
FARNEBACK_PARAMS = dict(
    pyr_scale=0.5, levels=3, winsize=15, iterations=3, poly_n=5, poly_sigma=1.2, flags=0
)


@dataclasses.dataclass(frozen=True)
class FlowField:
    """Dense optical flow on a crop of a frame.

    Attributes:
      origin: ``(x0, y0)`` pixel of the crop's top-left corner in the full frame.
      flow: ``[h, w, 2] float32`` px, the displacement ``(du, dv)`` of the pixel at
        ``(x0 + j, y0 + i)`` from the first frame to the second.
    """

    origin: tuple[int, int]
    flow: np.ndarray

    def sample(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear flow at ``uv [K, 2]`` (full-frame pixels, x right, y down) -> ``(flow [K, 2],
        inside [K] bool)``; outside the crop the flow is 0 and ``inside`` False."""
        uv = np.asarray(uv, np.float64)
        h, w = self.flow.shape[:2]
        x = uv[:, 0] - self.origin[0]
        y = uv[:, 1] - self.origin[1]
        inside = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (y >= 0) & (x <= w - 1)
        inside &= y <= h - 1
        x = np.clip(np.nan_to_num(x), 0, w - 1)
        y = np.clip(np.nan_to_num(y), 0, h - 1)
        x0 = np.minimum(np.floor(x).astype(int), max(w - 2, 0))
        y0 = np.minimum(np.floor(y).astype(int), max(h - 2, 0))
        x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        f = self.flow
        out = (
            f[y0, x0] * (1 - fx) * (1 - fy)
            + f[y0, x1] * fx * (1 - fy)
            + f[y1, x0] * (1 - fx) * fy
            + f[y1, x1] * fx * fy
        )
        return np.where(inside[:, None], out, 0.0).astype(np.float32), inside


def _gray(rgb: np.ndarray, name: str) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim == 2:
        img = rgb
    elif rgb.ndim == 3 and rgb.shape[2] == 3:
        img = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    else:
        raise ValueError(f"{name} must be an RGB image [H,W,3] or grey [H,W], got {rgb.shape}")
    if img.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8 (0..255), got {img.dtype}")
    return img


def object_frame(rgb: np.ndarray, mask: np.ndarray, name: str = "frame") -> np.ndarray:
    """The grey frame the flow sees when the object's mask is known: the object's pixels as
    they are, every other pixel set to the object's median grey.

    Dense flow estimates each pixel's motion from a window around it, so near a moving finger
    the object's flow takes on the finger's motion (and near the static background, none): the
    contamination the forward-backward check does not catch, because it is consistent in both
    directions. With the finger and the background flattened to one grey there is no texture
    outside the object to follow. An empty mask leaves the frame as it is.
    """
    grey = _gray(rgb, name)
    mask = np.asarray(mask, bool)
    if mask.shape != grey.shape:
        raise ValueError(f"{name}'s mask is {mask.shape}, the frame {grey.shape}: they must match")
    # np.median(grey[mask]) as uint8, from the grey histogram of the object's pixels (no copy)
    counts = cv2.calcHist([grey], [0], mask.view(np.uint8), [256], [0, 256]).ravel()
    cum = np.cumsum(counts.astype(np.int64))
    n = int(cum[-1])
    if n == 0:
        return grey
    middle = np.searchsorted(cum, [(n - 1) // 2, n // 2], side="right")  # the two middle values
    out = np.full_like(grey, np.uint8(middle.sum() / 2))
    np.copyto(out, grey, where=mask)
    return out


def box_around(uv: np.ndarray, shape: tuple[int, int], margin_px: float) -> tuple[int, ...]:
    """``(x0, y0, x1, y1)`` (x1, y1 exclusive): the bounding box of ``uv [K, 2]`` plus
    ``margin_px`` on every side, clipped to an image of ``shape (H, W)``."""
    h, w = shape
    uv = np.asarray(uv, np.float64)
    uv = uv[np.all(np.isfinite(uv), axis=1)]
    if uv.size == 0:
        return 0, 0, w, h
    lo = np.floor(uv.min(0) - margin_px).astype(int)
    hi = np.ceil(uv.max(0) + margin_px).astype(int) + 1
    x0, y0 = max(0, lo[0]), max(0, lo[1])
    x1, y1 = min(w, max(hi[0], x0 + 2)), min(h, max(hi[1], y0 + 2))
    return int(x0), int(y0), int(x1), int(y1)


def optical_flow(
    first: np.ndarray,
    second: np.ndarray,
    box: Sequence[int] | None = None,
    method: str = "farneback",
    scale: float = 1.0,
    levels: int = FARNEBACK_PARAMS["levels"],
    winsize: int = FARNEBACK_PARAMS["winsize"],
) -> FlowField:
    """Dense optical flow from ``first`` to ``second`` (RGB or grey ``uint8``, same size) on the
    crop ``box = (x0, y0, x1, y1)`` (default: the whole frame).

    ``method``: ``"farneback"`` (``cv2.calcOpticalFlowFarneback``, :data:`FARNEBACK_PARAMS`) or
    ``"dis"`` (``cv2.DISOpticalFlow``, medium preset; faster, worse at carrying points).
    ``scale < 1`` computes the flow on the crop resized by ``scale`` (a quarter of the pixels at
    0.5) and resizes it back, in full-resolution pixels. ``levels`` and ``winsize`` replace
    Farneback's pyramid depth and averaging window (the largest motion it follows grows with
    both).
    """
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"flow scale must be in (0, 1], got {scale!r}")
    if method not in FLOW_METHODS:
        raise ValueError(f"flow method must be one of {FLOW_METHODS}, got {method!r}")
    a, b = _gray(first, "first"), _gray(second, "second")
    if a.shape != b.shape:
        raise ValueError(f"the two frames differ in size: {a.shape} and {b.shape}")
    h, w = a.shape
    x0, y0, x1, y1 = (0, 0, w, h) if box is None else (int(v) for v in box)
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
    if x1 - x0 < 2 or y1 - y0 < 2:
        raise ValueError(f"flow box {tuple(box)} holds no pixels of a {w}x{h} frame")
    a = np.ascontiguousarray(a[y0:y1, x0:x1])
    b = np.ascontiguousarray(b[y0:y1, x0:x1])
    size = (x1 - x0, y1 - y0)
    if scale < 1.0:
        small = (max(2, round(size[0] * scale)), max(2, round(size[1] * scale)))
        a = cv2.resize(a, small, interpolation=cv2.INTER_AREA)
        b = cv2.resize(b, small, interpolation=cv2.INTER_AREA)
    if method == "farneback":
        params = {**FARNEBACK_PARAMS, "levels": int(levels), "winsize": int(winsize)}
        flow = cv2.calcOpticalFlowFarneback(a, b, None, **params)
    else:
        flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(a, b, None)
    if scale < 1.0:
        gain = np.array([size[0] / a.shape[1], size[1] / a.shape[0]], np.float32)
        # per-channel float32 products (OpenCV: NumPy's broadcasting over the last axis of
        # size 2 costs several times more for the same bits)
        flow = cv2.resize(flow, size, interpolation=cv2.INTER_LINEAR)
        flow = cv2.multiply(flow, (float(gain[0]), float(gain[1]), 0.0, 0.0))
    return FlowField((x0, y0), np.asarray(flow, np.float32))


def object_flow(field: FlowField, mask: np.ndarray, window_px: int = 31) -> FlowField:
    """The flow of the object alone: at every pixel, the mean flow of the object's pixels
    (``mask [H, W]`` of the first frame) within a ``window_px`` square; 0 where none is.

    A node on the silhouette sits half on the background, whose flow (static, or the finger's)
    Farneback's windows blend into the object's; this masked average keeps only the material's.
    """
    x0, y0 = field.origin
    h, w = field.flow.shape[:2]
    m = np.asarray(mask, bool)[y0 : y0 + h, x0 : x0 + w].astype(np.float32)
    k = (int(window_px), int(window_px))
    weight = cv2.boxFilter(m, -1, k, normalize=False)  # pixel counts: exact in float32
    # Two-channel products and quotients with OpenCV, in place: NumPy's broadcasting over the
    # last axis of size 2, and fresh temporaries, cost several times more; IEEE multiplication
    # and division give the same bits either way.
    both = cv2.merge([m, m])
    cv2.multiply(np.asarray(field.flow, np.float32), both, dst=both)
    flow = cv2.boxFilter(both, -1, k, normalize=False)
    none = weight == 0
    np.maximum(weight, 1.0, out=weight)
    cv2.divide(flow, cv2.merge([weight, weight], dst=both), dst=flow)
    flow[none] = 0.0
    return FlowField(field.origin, flow)


def flow_reliable(forward: np.ndarray, backward: np.ndarray) -> np.ndarray:
    """The forward-backward check of Sundaram et al. (2010): ``[K] bool`` where the forward flow
    ``[K, 2]`` and the backward flow at the carried pixel ``[K, 2]`` cancel,
    ``|f + b|^2 <= 0.01 (|f|^2 + |b|^2) + 0.5`` (px^2)."""
    f, b = np.asarray(forward, np.float64), np.asarray(backward, np.float64)
    lhs = np.sum((f + b) ** 2, axis=-1)
    return lhs <= 0.01 * (np.sum(f * f, axis=-1) + np.sum(b * b, axis=-1)) + 0.5


def fill_from_neighbours(
    displacement: np.ndarray,
    reliable: np.ndarray,
    node_mask: np.ndarray,
    adjacency: np.ndarray,
) -> np.ndarray:
    """``[M, D]`` displacements where every active node without a reliable one takes the mean of
    its graph neighbours' that have one, hop by hop (a node filled at hop k is a source at hop
    k + 1); a node no reliable node reaches gets 0 (it keeps its place).
    """
    disp = np.where(reliable[:, None], np.asarray(displacement, np.float64), 0.0)
    known = np.asarray(reliable, bool) & np.asarray(node_mask, bool)
    adj = np.asarray(adjacency, bool) & node_mask[None, :] & node_mask[:, None]
    todo = node_mask & ~known
    while todo.any():
        counts = adj[todo] @ known.astype(np.float64)
        ready = counts > 0
        if not ready.any():
            break
        sums = adj[todo][ready].astype(np.float64) @ np.where(known[:, None], disp, 0.0)
        idx = np.flatnonzero(todo)[ready]
        disp[idx] = sums / counts[ready][:, None]
        known[idx] = True
        todo[idx] = False
    return np.where(node_mask[:, None], disp, 0.0).astype(np.float32)


def _on_mask(mask: np.ndarray | None, uv: np.ndarray) -> np.ndarray:
    if mask is None:
        return np.ones(uv.shape[0], bool)
    h, w = mask.shape
    ij = np.rint(np.nan_to_num(uv, nan=-1.0)).astype(int)
    inside = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < w) & (ij[:, 1] < h)
    out = np.zeros(uv.shape[0], bool)
    out[inside] = mask[ij[inside, 1], ij[inside, 0]]
    return out


def _pixel_motion(uv, node_mask, forward, backward, next_mask):
    """Flow at the nodes' pixels and whether to trust it (in the crop, forward-backward, mask)."""
    disp, reliable = forward.sample(uv)
    if backward is not None:
        back, back_inside = backward.sample(uv + disp)
        reliable &= back_inside & flow_reliable(disp, back)
    reliable &= _on_mask(next_mask, uv + disp)
    return disp, reliable & node_mask


def snap_to_mask(uv: np.ndarray, node_mask: np.ndarray, mask: np.ndarray, margin_px: float = 8.0):
    """``uv [M, 2]`` with every active node whose pixel is off ``mask [H, W]`` moved to the
    nearest mask pixel (exact Euclidean, ``scipy.ndimage.distance_transform_edt``, on the nodes'
    bounding box plus ``margin_px``); nodes with no mask pixel in that box stay."""
    from scipy import ndimage

    uv = np.array(uv, np.float64)
    off = node_mask & ~_on_mask(mask, uv)
    if not off.any():
        return uv
    x0, y0, x1, y1 = box_around(uv[node_mask], mask.shape, margin_px)
    crop = np.asarray(mask, bool)[y0:y1, x0:x1]
    if not crop.any():
        return uv
    _, (rows, cols) = ndimage.distance_transform_edt(~crop, return_indices=True)
    ij = np.rint(uv[off]).astype(int)
    c = np.clip(ij[:, 0] - x0, 0, crop.shape[1] - 1)
    r = np.clip(ij[:, 1] - y0, 0, crop.shape[0] - 1)
    uv[off] = np.column_stack([cols[r, c] + x0, rows[r, c] + y0])
    return uv


def carry_pixels(
    uv: np.ndarray,
    node_mask: np.ndarray,
    adjacency: np.ndarray,
    forward: FlowField,
    backward: FlowField | None = None,
    next_mask: np.ndarray | None = None,
    snap: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """One frame's prediction for a 2-D graph in pixels -> ``(predicted [M, 2], reliable [M])``.

    ``uv [M, 2]`` node pixels on the first frame, ``forward`` the flow first -> second,
    ``backward`` second -> first (``None`` skips the forward-backward check), ``next_mask`` the
    object mask ``[H, W]`` of the second frame (``None`` skips the check that the carried pixel
    lands on the object). Unreliable nodes move with their neighbours
    (:func:`fill_from_neighbours`). ``snap`` (needs ``next_mask``): a node that still ends off
    the object moves to its nearest object pixel (:func:`snap_to_mask`), so no node is left on
    the background or the finger for ADAPTATION, which may not run when QE is within QE_max.
    """
    uv = np.asarray(uv, np.float64)
    node_mask = np.asarray(node_mask, bool)
    disp, reliable = _pixel_motion(uv, node_mask, forward, backward, next_mask)
    return _fill_pixels(uv, node_mask, adjacency, disp, reliable, next_mask, snap), reliable


def _fill_pixels(uv, node_mask, adjacency, disp, reliable, next_mask, snap):
    """The 2-D prediction from the nodes' own displacements ``disp [M, 2]`` where ``reliable``:
    the rest filled from their neighbours, then (``snap``) moved onto ``next_mask``."""
    disp = fill_from_neighbours(disp, reliable, node_mask, adjacency)
    predicted = uv + disp
    if snap and next_mask is not None:
        predicted = snap_to_mask(predicted, node_mask, next_mask)
    return predicted.astype(np.float32)


def project(xyz: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera-frame points ``[K, 3]`` (m, z forward) to pixels ``[K, 2]``."""
    k = np.asarray(intrinsics, np.float64)
    z = np.where(xyz[:, 2] > 0, xyz[:, 2], np.nan)
    return np.stack([k[0, 0] * xyz[:, 0] / z + k[0, 2], k[1, 1] * xyz[:, 1] / z + k[1, 2]], axis=1)


KEYFRAME_MIN_RELIABLE = 0.5
"""A new keyframe is taken when fewer than this fraction of the active nodes pass the checks
against the current one (:class:`FlowPredictor`)."""

KEYFRAME_MAX_PX = 6.0
"""A node whose image motion since the keyframe is larger than this (px) moves by the chained
flow instead: Farneback (3 levels, 15 px window) on a smooth texture starts returning wrong
flows that pass the forward-backward check from about 7 px of motion on."""

ADAPTATION_KEPT = ("normal", "all", "none", "unreliable")
"""What of the last ADAPTATION a prediction starts from (:class:`FlowPredictor`)."""

DEFAULT_ADAPTATION_KEPT = {2: "all", 3: "none"}
DEFAULT_KEYFRAMES = {2: False, 3: True}
""":class:`FlowPredictor`'s ``adaptation_kept`` and ``keyframes`` by the graph's dimension D,
where none is given (``docs/flow_tracking.md``): on the synthetic RGB-D world the keyframe with
none of ADAPTATION kept follows the material better on every object; on the real side-view
recordings (2-D) it closes the loops and cycles better on every recording but leaves more nodes
off the object at the deepest press, so 2-D graphs keep the chained flow and all of
ADAPTATION unless asked."""

TRUSTED_CORRECTIONS = ("normal", "none", "full")
"""What ADAPTATION may change of a node whose own flow was trusted (:class:`FlowPredictor`):
``"normal"``, the component of its correction along the surface normal only (the normals are
handed to ``gng.track`` in a :class:`deformjax.gng.Prediction`); ``"none"``, nothing (the node
stays where the flow put it; zero normals); ``"full"``, all of it (the thesis' update)."""

DEFAULT_TRUSTED_CORRECTION = {2: "full", 3: "none"}
""":class:`FlowPredictor`'s ``trusted_correction`` by the graph's dimension D, where none is
given (``docs/flow_tracking.md``): on the synthetic RGB-D world a trusted node kept where the
flow put it follows the material better than with the normal part of the correction, and that
better than with all of it, on every object; the graph's fit to the cloud (QE) barely differs
between the first two, since the depth lift already puts a trusted node on the new frame's
surface. A side-view silhouette graph fills an area, whose inner nodes have no surface normal,
so 2-D graphs keep all of ADAPTATION."""

LIFTS = ("surface", "pixel")
"""How :func:`carry_points` reads the surface's depth at a pixel: ``"surface"`` (default) fits a
plane to the object's depth around it (:func:`surface_depth`); ``"pixel"`` reads the one nearest
depth pixel, noise, dropouts, the finger and the background behind a silhouette included."""

SURFACE_WINDOW_PX = 7
SURFACE_GATE_M = 0.01
SURFACE_MIN_PIXELS = 6


def _pixel_depth(uv, depth, depth_scale):
    """Depth (m) of the pixel nearest to each of ``uv [K, 2]``; NaN off the image or missing."""
    h, w = depth.shape
    ij = np.rint(np.nan_to_num(uv, nan=-1.0)).astype(int)
    inside = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < w) & (ij[:, 1] < h)
    z = np.full(uv.shape[0], np.nan)
    z[inside] = depth[ij[inside, 1], ij[inside, 0]].astype(np.float64) * depth_scale
    z[z <= 0] = np.nan
    return z


def surface_depth(
    uv: np.ndarray,
    depth: np.ndarray,
    depth_scale: float,
    mask: np.ndarray | None = None,
    window_px: int = SURFACE_WINDOW_PX,
    gate_m: float = SURFACE_GATE_M,
    min_pixels: int = SURFACE_MIN_PIXELS,
    slope: bool = False,
) -> np.ndarray:
    """The object surface's depth (m) at sub-pixel points ``uv [K, 2]`` -> ``[K]`` (NaN: none);
    with ``slope``, ``[K, 3]``: the depth and its slopes ``dz/du, dz/dv`` (m per px).

    In the ``window_px`` square around each point, the depth pixels that are valid (non-zero),
    on the object (``mask [H, W]``, when given) and within ``gate_m`` of their median (so a
    finger in front of the surface or the background behind a silhouette is left out) are
    fitted with a plane ``z = a + b du + c dv`` by least squares, evaluated at the point itself;
    with fewer than ``min_pixels`` such pixels there is no depth. A single depth pixel would put
    its sensor noise, its rounding to the pixel grid and every depth edge into the motion; the
    plane averages the noise over the window and follows the surface's slope to the sub-pixel.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be one frame [H, W], got shape {depth.shape}")
    if mask is not None and np.shape(mask) != depth.shape:
        raise ValueError(
            f"the object mask is {np.shape(mask)} but the depth frame {depth.shape}: pass the "
            "mask of the same (aligned) frame"
        )
    h, w = depth.shape
    uv = np.asarray(uv, np.float64)
    r = int(window_px) // 2
    off = np.arange(-r, r + 1)
    dv, du = (g.ravel() for g in np.meshgrid(off, off, indexing="ij"))  # [W2]
    centre = np.rint(np.nan_to_num(uv, nan=-1e6, posinf=-1e6, neginf=-1e6)).astype(np.int64)
    cols, rows = centre[:, :1] + du[None], centre[:, 1:] + dv[None]  # [K, W2]
    ok = (cols >= 0) & (rows >= 0) & (cols < w) & (rows < h)
    ok &= np.all(np.isfinite(uv), axis=1)[:, None]
    cc, rr = np.clip(cols, 0, w - 1), np.clip(rows, 0, h - 1)
    z = depth[rr, cc].astype(np.float64) * depth_scale
    ok &= z > 0
    if mask is not None:
        ok &= np.asarray(mask, bool)[rr, cc]
    with warnings.catch_warnings():  # a window with no object depth: NaN, no depth
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(np.where(ok, z, np.nan), axis=1)
    with np.errstate(invalid="ignore"):
        ok &= np.abs(z - med[:, None]) <= gate_m
    # weighted least squares of the plane, in coordinates centred on the point itself
    x = np.where(ok, cols - np.nan_to_num(uv[:, :1]), 0.0)
    y = np.where(ok, rows - np.nan_to_num(uv[:, 1:]), 0.0)
    wgt = ok.astype(np.float64)
    basis = np.stack([np.ones_like(x), x, y], axis=-1)  # [K, W2, 3]
    ata = np.einsum("kni,kn,knj->kij", basis, wgt, basis)
    atb = np.einsum("kni,kn,kn->ki", basis, wgt, np.where(ok, z, 0.0))
    count = ok.sum(axis=1)
    solvable = (count >= min_pixels) & (np.abs(np.linalg.det(ata)) > 1e-9)
    out = np.full((uv.shape[0], 3), np.nan)  # z, dz/du, dz/dv
    if solvable.any():
        out[solvable] = np.linalg.solve(ata[solvable], atb[solvable][..., None])[..., 0]
    # a window whose pixels lie on one line (a one-pixel-wide sliver) has no plane: its mean
    flat = (count >= min_pixels) & ~solvable
    out[flat, 0] = np.where(ok[flat], z[flat], 0.0).sum(1) / count[flat]
    return out if slope else out[:, 0]


def surface_normals(uv, plane, intrinsics) -> np.ndarray:
    """Unit normals ``[K, 3]`` (camera frame) of the surface planes ``plane [K, 3]`` (``z, dz/du,
    dz/dv`` from :func:`surface_depth` with ``slope=True``) at pixels ``uv [K, 2]``: the cross
    product of the lifted surface's tangents along u and v. NaN where there is no plane."""
    k = np.asarray(intrinsics, np.float64)
    z, bu, bv = plane[:, 0], plane[:, 1], plane[:, 2]
    xu, yv = (uv[:, 0] - k[0, 2]) / k[0, 0], (uv[:, 1] - k[1, 2]) / k[1, 1]
    tu = np.stack([z / k[0, 0] + xu * bu, yv * bu, bu], axis=1)
    tv = np.stack([xu * bv, z / k[1, 1] + yv * bv, bv], axis=1)
    n = np.cross(tu, tv)
    with np.errstate(invalid="ignore", divide="ignore"):
        return n / np.linalg.norm(n, axis=1, keepdims=True)


def view_cosine(uv, plane, intrinsics) -> np.ndarray:
    """``[K]`` |cos| of the angle between the surface normal (:func:`surface_normals` of
    ``plane``) and the view ray through each pixel of ``uv [K, 2]``: 1 facing the camera, 0
    edge-on (a silhouette); NaN where there is no plane."""
    k = np.asarray(intrinsics, np.float64)
    ray = np.stack(
        [(uv[:, 0] - k[0, 2]) / k[0, 0], (uv[:, 1] - k[1, 2]) / k[1, 1], np.ones(len(uv))], 1
    )
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    return np.abs(np.sum(surface_normals(uv, plane, intrinsics) * ray, axis=1))


def _lift(uv, z, intrinsics):
    """Camera-frame points ``[K, 3]`` at pixels ``uv [K, 2]`` with depths ``z [K]`` (m)."""
    k = np.asarray(intrinsics, np.float64)
    x = (uv[:, 0] - k[0, 2]) * z / k[0, 0]
    y = (uv[:, 1] - k[1, 2]) * z / k[1, 1]
    return np.stack([x, y, z], axis=1)


FINGERTIP_RADIUS_M = 0.03
"""How far from a fingertip (its marker's centre, on the back of the fingertip) a covered node
still moves with it: the fingertips are about 2 cm thick, and the material they press lies
against their front."""


def fingertip_motion(xyz, motion, candidates, first, second, radius_m=FINGERTIP_RADIUS_M):
    """``(motion [M, 3], pressed [M] bool)``: every ``candidates`` node within ``radius_m`` of
    a fingertip ``first [F, 3]`` (camera frame, m) takes the nearest fingertip's displacement
    ``second - first``; other rows unchanged. Fingertips with a non-finite position are
    ignored (a marker not seen)."""
    first, second = np.asarray(first, np.float64), np.asarray(second, np.float64)
    if first.shape != second.shape or first.ndim != 2 or first.shape[1] != 3:
        raise ValueError(
            f"fingertips must be two [F, 3] arrays (camera frame, m), got {first.shape} and "
            f"{second.shape}"
        )
    motion = np.array(motion, np.float64)
    seen = np.all(np.isfinite(first), 1) & np.all(np.isfinite(second), 1)
    pressed = np.zeros(len(xyz), bool)
    if not seen.any() or not np.any(candidates):
        return motion, pressed
    d = np.linalg.norm(np.asarray(xyz, np.float64)[:, None] - first[seen][None], axis=-1)
    near = np.argmin(d, axis=1)
    pressed = np.asarray(candidates, bool) & (d[np.arange(len(xyz)), near] <= radius_m)
    motion[pressed] = (second[seen] - first[seen])[near[pressed]]
    return motion, pressed


def carry_points(
    xyz: np.ndarray,
    node_mask: np.ndarray,
    adjacency: np.ndarray,
    forward: FlowField,
    backward: FlowField | None,
    depth_first: np.ndarray,
    depth_second: np.ndarray,
    intrinsics: np.ndarray,
    depth_scale: float,
    next_mask: np.ndarray | None = None,
    first_mask: np.ndarray | None = None,
    lift: str = "surface",
    grazing_cos: float = 0.0,
    fingertips: tuple[np.ndarray, np.ndarray] | None = None,
    fingertip_radius_m: float = FINGERTIP_RADIUS_M,
) -> tuple[np.ndarray, np.ndarray]:
    """One frame's prediction for a 3-D graph (camera frame, m) -> ``(predicted [M, 3],
    reliable [M])``.

    Each node is projected to its pixel ``uv``, carried by the flow to ``uv'``, and moved by the
    3-D displacement of the surface between the two pixels, ``lift(uv', z_second) - lift(uv,
    z_first)`` (so a node keeps its offset from the surface). ``lift="surface"`` (default) reads
    ``z`` as a plane fitted to the object's depth around the pixel (:func:`surface_depth`, on
    ``first_mask`` / ``next_mask`` when given); ``"pixel"`` from the one nearest depth pixel at
    each end, which lets every frame's sensor noise and every depth edge (a finger in front, the
    background behind a silhouette) into the motion. A node without depth at either end, or
    whose surface moves more than ``SURFACE_GATE_M`` in depth between the frames, is
    unreliable and moves with its neighbours, like one that fails the flow checks.

    ``grazing_cos > 0`` (surface lift only): a node whose surface, seen at its first pixel, is
    nearly edge-on (the cosine between the fitted plane's normal and the view ray below
    ``grazing_cos``) is unreliable too and moves with its neighbours: near a silhouette the image
    motion is the contour's, foreshortened, not the material's.

    ``fingertips = (first [F, 3], second [F, 3])``: the manipulator's fingertip positions
    (camera frame, m) on the two frames. A node without reliable motion of its own within
    ``fingertip_radius_m`` of a fingertip on the first frame moves with that fingertip's
    displacement (the fingertip presses the material under it, which the finger covers from the
    camera) before the rest are filled from their neighbours, which do not dent with it.
    """
    xyz = np.asarray(xyz, np.float64)
    node_mask = np.asarray(node_mask, bool)
    motion, reliable = _surface_motion(
        xyz, node_mask, forward, backward, depth_first, depth_second, intrinsics, depth_scale,
        next_mask, first_mask, lift, grazing_cos,
    )  # fmt: skip
    return _fill_points(
        xyz, node_mask, adjacency, motion, reliable, fingertips, fingertip_radius_m
    ), reliable


def _surface_motion(
    xyz, node_mask, forward, backward, depth_first, depth_second, intrinsics, depth_scale,
    next_mask, first_mask, lift, grazing_cos,
):  # fmt: skip
    """Each node's own 3-D motion ``[M, 3]`` and whether to trust it (:func:`carry_points`)."""
    if lift not in LIFTS:
        raise ValueError(f"lift must be one of {LIFTS}, got {lift!r}")
    uv = project(xyz, intrinsics)
    disp_px, reliable = _pixel_motion(uv, node_mask, forward, backward, next_mask)
    if lift == "pixel":
        z0 = _pixel_depth(uv, np.asarray(depth_first), depth_scale)
        z1 = _pixel_depth(uv + disp_px, np.asarray(depth_second), depth_scale)
    else:
        plane = surface_depth(uv, depth_first, depth_scale, first_mask, slope=True)
        z0 = plane[:, 0]
        z1 = surface_depth(uv + disp_px, depth_second, depth_scale, next_mask)
        if grazing_cos > 0:
            reliable &= ~(view_cosine(uv, plane, intrinsics) < grazing_cos)
        with np.errstate(invalid="ignore"):
            reliable &= np.abs(z1 - z0) <= SURFACE_GATE_M
    motion = _lift(uv + disp_px, z1, intrinsics) - _lift(uv, z0, intrinsics)
    reliable &= np.all(np.isfinite(motion), axis=1)
    return motion, reliable


def _fill_points(xyz, node_mask, adjacency, motion, reliable, fingertips, fingertip_radius_m):
    """The 3-D prediction from the nodes' own motion ``[M, 3]`` where ``reliable``: covered nodes
    near a fingertip moved with it (``fingertips``), the rest filled from their neighbours."""
    known = reliable
    if fingertips is not None:
        motion, pressed = fingertip_motion(
            xyz, motion, node_mask & ~reliable, *fingertips, radius_m=fingertip_radius_m
        )
        known = reliable | pressed
    motion = fill_from_neighbours(np.nan_to_num(motion), known, node_mask, adjacency)
    return (xyz + motion).astype(np.float32)


class MaskLog:
    """A segmenter that remembers: wraps ``segmenter(rgb, depth) -> mask`` and keeps every mask it
    returns, bit-packed (1 bit a pixel), so that after a one-pass perception (a propagated graph
    cut cannot be asked again out of order) ``log[t]`` is frame t's mask for :class:`FlowPredictor`.
    Other attributes are the wrapped segmenter's."""

    def __init__(self, segmenter):
        self.segmenter = segmenter
        self._packed: list[tuple[np.ndarray, tuple[int, int]]] = []

    def __call__(self, *args, **kwargs):
        mask = np.asarray(self.segmenter(*args, **kwargs), bool)
        self._packed.append((np.packbits(mask), mask.shape))
        return mask

    def __len__(self) -> int:
        return len(self._packed)

    def __getitem__(self, t: int) -> np.ndarray:
        bits, shape = self._packed[t]
        return np.unpackbits(bits, count=shape[0] * shape[1]).reshape(shape).astype(bool)

    def __getattr__(self, name):
        return getattr(self.__dict__["segmenter"], name)


FlowSource = Callable[[int, int], "tuple[FlowField, FlowField | None]"]
"""``flow(t_first, t_second) -> (forward, backward or None)``: a replacement for OpenCV (e.g. the
projected ground-truth motion of a synthetic scene, an "oracle flow")."""


class InOrder:
    """Frame t of a sequence, a callable, or an iterator read in order (the last two kept):
    ``InOrder(rec.frames())(t)``. One reader can feed several callables (colour and depth)."""

    def __init__(self, frames, name: str = "frames"):
        self.name = name
        self.cache: dict[int, np.ndarray] = {}
        self.pinned: set[int] = set()  # frames kept whatever is read later (keyframes)
        if frames is None or callable(frames) or hasattr(frames, "__getitem__"):
            self.get, self.iterator = frames, None
        elif isinstance(frames, Iterable):
            self.get, self.iterator, self.next_t = None, iter(frames), 0
        else:
            raise TypeError(
                f"{name} must be a sequence of images, a callable t -> image or an iterator, "
                f"got {type(frames).__name__}"
            )

    def __call__(self, t: int):
        if self.get is None and self.iterator is None:
            return None
        if t in self.pinned:
            return self.cache[t]
        if self.iterator is None:
            # indexing first: a MaskLog is both indexable (its masks) and callable (a segmenter)
            return self.get[t] if hasattr(self.get, "__getitem__") else self.get(t)
        while self.next_t <= t:
            try:
                self.cache[self.next_t] = next(self.iterator)
            except StopIteration:
                raise ValueError(f"{self.name} ended before frame {t}") from None
            if self.next_t - 2 not in self.pinned:
                self.cache.pop(self.next_t - 2, None)
            self.next_t += 1
        if t not in self.cache:
            raise ValueError(
                f"{self.name} is an iterator, read in order: frame {t} was already dropped; "
                f"pass a sequence (e.g. a list) to predict frames out of order"
            )
        return self.cache[t]

    def pin(self, t: int, keep: bool = True) -> None:
        """Keep frame t (read now) readable whatever is read later, e.g. from a source that
        drops old frames (``keep=False``: let it go)."""
        if keep:
            if t not in self.pinned:
                self.cache[t] = self(t)
                self.pinned.add(t)
            return
        if t in self.pinned:
            self.pinned.discard(t)
            if self.iterator is None or t < self.next_t - 2:
                self.cache.pop(t, None)


class FlowPredictor:
    """``predicted(t, state)`` for ``gng.track``: the nodes of frame t - 1 carried by the image
    motion from frame t - 1 to frame t (see the module docstring).

    Args:
      frames: RGB ``uint8 [H, W, 3]`` frames, as a sequence, a callable ``t -> rgb`` or an
        iterator read in order (``track`` asks for t = 1, 2, ...). Index t is ``track``'s frame t.
      masks: the object masks ``[H, W] bool`` the same way, or ``None``: a node whose carried
        pixel leaves the new frame's mask moves with its neighbours instead.
      depths, intrinsics, depth_scale: for 3-D graphs (RGB-D, camera-frame metres): aligned
        ``uint16`` depth frames, the 3x3 camera matrix and metres per depth unit.
      method: ``"farneback"`` (default) or ``"dis"``.
      margin_px: the flow is computed on the nodes' bounding box plus this margin.
      backward_check: run the backward flow too, for the forward-backward check (twice the
        cost; without it only the crop and the mask decide which flow to trust).
      object_window_px: with masks, the flow is averaged over the object's pixels in a window
        of this size (:func:`object_flow`), so silhouette nodes move with the material and not
        with the background beside them; 1 turns it off.
      scale: compute the flow on the crop resized by this factor (0.5: a quarter of the cost).
      masked_frames: with masks, the flow is computed on :func:`object_frame` (everything off
        the object flattened to one grey), so the finger's motion does not leak into the
        object's flow; ``False`` computes it on the frames as they are.
      lift: for 3-D graphs, how the depth at a pixel is read (:data:`LIFTS`; default
        ``"surface"``, a plane fitted to the object's depth around the pixel).
      adaptation_kept: which part of the last frame's ADAPTATION the prediction starts from
        (:data:`ADAPTATION_KEPT`; default by dimension, :data:`DEFAULT_ADAPTATION_KEPT`).
        ``"none"`` (3-D default): the nodes where this predictor placed them, so ADAPTATION
        corrects each frame's returned graph onto the cloud and the flow alone carries the
        nodes on (a BC-GNG iteration pulls every node towards the centroid of its Voronoi cell,
        a slide that has nothing to do with the material); nodes it did not place (new, or a
        slot reused: a correction beyond ``SURFACE_GATE_M``, in 2-D beyond ``margin_px``) start
        from their adapted position. ``"all"`` (2-D default): the adapted nodes, as ``track``
        returns them. ``"unreliable"``: ADAPTATION kept only for the nodes whose own flow was
        not trusted on the last frame. ``"normal"`` (3-D graphs; 2-D ones then keep ``"all"``):
        the node as placed plus the component of ADAPTATION's correction along the surface
        normal. With keyframes, the part kept is added to the node's anchor too.
      snap: with masks, a 2-D node still off the new mask after the neighbour fill moves to the
        nearest object pixel (:func:`snap_to_mask`). Off by default: on the real sponge press it
        brings every node onto the object at the deepest press, but the snapped nodes leave
        their material and do not come back with it on release (loop closure is lost; see
        ``docs/flow_tracking.md``).
      grazing_cos: 3-D graphs: a node whose surface is seen nearly edge-on (cosine between the
        fitted plane's normal and the view ray below this) moves with its neighbours instead of
        by its own flow (:func:`carry_points`). 0 (default) turns it off: on the synthetic ball
        the neighbours' mean moves such nodes worse than their own flow does
        (``docs/flow_tracking.md``).
      fingertips, fingertip_radius_m: 3-D graphs: the manipulator's fingertip positions per
        frame (``[F, 3]`` or ``[F, >=3]`` camera frame, m, the first three columns read; NaN
        rows for a fingertip not seen or not in contact), the same way as ``frames``; a covered
        node near a fingertip moves with it (:func:`fingertip_motion`). Off by default: on the
        synthetic sponges the covered nodes do not move with the fingertip's centre.
      levels, winsize: Farneback's pyramid depth and window (:data:`FARNEBACK_PARAMS`).
      flow: a :data:`FlowSource` to use instead of OpenCV (then ``frames`` may be ``None``); it
        is asked for the flow from the keyframe to frame t too.
      keyframes: measure each node's motion against the keyframe where its flow from there
        passes the checks (the module docstring); ``False``: the flow chained frame to frame
        only; default by dimension (:data:`DEFAULT_KEYFRAMES`: on for 3-D graphs, off for 2-D).
        The keyframe's frame (and mask, depth) is kept, whatever the source.
      keyframe_min_reliable: a new keyframe (the last frame) is taken when fewer than this
        fraction of the active nodes passed the checks against the current one.
      keyframe_max_px: a node whose image motion since the keyframe exceeds this (px) takes the
        chained flow (:data:`KEYFRAME_MAX_PX`).
      trusted_correction: what the frame's ADAPTATION may change, in the graph ``track``
        returns, of a node whose own flow was trusted (:data:`TRUSTED_CORRECTIONS`; default by
        dimension, :data:`DEFAULT_TRUSTED_CORRECTION`). For 3-D graphs the call then returns a
        :class:`deformjax.gng.Prediction` ``(positions, normals)``, with NaN normals for the
        nodes that moved with their neighbours (their correction is kept whole: the thesis'
        update). ``"none"`` (3-D default): zero normals, the trusted node stays where the flow
        and the depth lift put it, on the new frame's surface. ``"normal"``: the component of
        its correction along the normal of the surface plane at its predicted pixel on the new
        frame (:func:`surface_normals`), so ADAPTATION corrects its shape but not its slide.
        ADAPTATION's slide of a trusted node along the surface (towards its Voronoi centroid)
        is not the material's motion. ``"full"``: an ``[M, D]`` array (2-D graphs always:
        their inner nodes have no surface normal).

    ``reliable_fraction`` maps each predicted frame t to the fraction of active nodes whose own
    flow was trusted (chained or from the keyframe; the rest moved with their neighbours);
    ``reliable_nodes`` each frame's ``[M] bool`` of which; ``keyframe_at`` each frame's keyframe
    and ``keyframe_fraction`` the fraction of active nodes carried from it; ``flow_pairs`` how
    many flows (each forward and, with the check, backward) frame t cost: 1 chained, or 1 from
    the keyframe when it carried every node, else 2.
    """

    def __init__(
        self,
        frames=None,
        *,
        masks=None,
        depths=None,
        intrinsics: np.ndarray | None = None,
        depth_scale: float | None = None,
        method: str = "farneback",
        margin_px: float = 24.0,
        backward_check: bool = True,
        object_window_px: int = 31,
        scale: float = 1.0,
        snap: bool = False,
        masked_frames: bool = True,
        lift: str = "surface",
        adaptation_kept: str | None = None,
        grazing_cos: float = 0.0,
        fingertips=None,
        fingertip_radius_m: float = FINGERTIP_RADIUS_M,
        levels: int = FARNEBACK_PARAMS["levels"],
        winsize: int = FARNEBACK_PARAMS["winsize"],
        flow: FlowSource | None = None,
        keyframes: bool | None = None,
        keyframe_min_reliable: float = KEYFRAME_MIN_RELIABLE,
        keyframe_max_px: float = KEYFRAME_MAX_PX,
        trusted_correction: str | None = None,
    ):
        if method not in FLOW_METHODS:
            raise ValueError(f"flow method must be one of {FLOW_METHODS}, got {method!r}")
        if frames is None and flow is None:
            raise ValueError("FlowPredictor needs the colour frames (frames=) or a flow source")
        if depths is not None and (intrinsics is None or not depth_scale):
            raise ValueError(
                "3-D flow needs the camera: pass intrinsics= (3x3) and depth_scale= (m per unit) "
                "with depths="
            )
        self.frames = InOrder(frames, "frames")
        self.masks = InOrder(masks, "masks")
        self.depths = InOrder(depths, "depths")
        self.intrinsics = None if intrinsics is None else np.asarray(intrinsics, np.float64)
        self.depth_scale = depth_scale
        self.method, self.margin_px, self.backward_check = method, margin_px, backward_check
        self.object_window_px = int(object_window_px)
        if not 0.0 < scale <= 1.0:
            raise ValueError(f"FlowPredictor scale must be in (0, 1], got {scale!r}")
        self.scale = float(scale)
        self.snap = bool(snap)
        self.masked_frames = bool(masked_frames)
        if lift not in LIFTS:
            raise ValueError(f"FlowPredictor lift must be one of {LIFTS}, got {lift!r}")
        self.lift = lift
        if adaptation_kept is not None and adaptation_kept not in ADAPTATION_KEPT:
            raise ValueError(
                f"FlowPredictor adaptation_kept must be one of {ADAPTATION_KEPT}, "
                f"got {adaptation_kept!r}"
            )
        self.adaptation_kept = adaptation_kept
        if not 0.0 <= grazing_cos < 1.0:
            raise ValueError(f"FlowPredictor grazing_cos must be in [0, 1), got {grazing_cos!r}")
        self.grazing_cos = float(grazing_cos)
        if int(levels) < 1 or int(winsize) < 3:
            raise ValueError(
                f"FlowPredictor needs levels >= 1 and winsize >= 3 (px), got {levels}, {winsize}"
            )
        self.levels, self.winsize = int(levels), int(winsize)
        self.fingertips = InOrder(fingertips, "fingertips")
        self.fingertip_radius_m = float(fingertip_radius_m)
        self.flow = flow
        self.keyframes = None if keyframes is None else bool(keyframes)
        if not 0.0 <= keyframe_min_reliable <= 1.0:
            raise ValueError(
                f"FlowPredictor keyframe_min_reliable must be in [0, 1], got "
                f"{keyframe_min_reliable!r}"
            )
        self.keyframe_min_reliable = float(keyframe_min_reliable)
        if not keyframe_max_px > 0:
            raise ValueError(f"FlowPredictor keyframe_max_px must be > 0, got {keyframe_max_px!r}")
        self.keyframe_max_px = float(keyframe_max_px)
        if trusted_correction is not None and trusted_correction not in TRUSTED_CORRECTIONS:
            raise ValueError(
                f"FlowPredictor trusted_correction must be one of {TRUSTED_CORRECTIONS}, "
                f"got {trusted_correction!r}"
            )
        self.trusted_correction = trusted_correction
        self.reliable_fraction: dict[int, float] = {}
        self.reliable_nodes: dict[int, np.ndarray] = {}
        self.keyframe_fraction: dict[int, float] = {}
        self.keyframe_at: dict[int, int] = {}
        self.flow_pairs: dict[int, int] = {}
        self._last: tuple[int, np.ndarray] | None = None  # (t, the positions predicted for t)
        # (keyframe, anchors [M, D] with NaN for none, the kept ADAPTATION offsets [M, D])
        self._key: tuple[int, np.ndarray, np.ndarray] | None = None
        self._refresh = False

    def _flows(self, t0, t1, uv):
        if self.flow is not None:
            return self.flow(t0, t1)
        first, second = self.frames(t0), self.frames(t1)
        mask_first, mask_second = self.masks(t0), self.masks(t1)
        x0, y0, x1, y1 = box_around(uv, np.shape(first)[:2], self.margin_px)
        crop = (slice(y0, y1), slice(x0, x1))  # flow is needed on the nodes' box only
        a, b = np.asarray(first)[crop], np.asarray(second)[crop]
        if self.masked_frames and mask_first is not None and mask_second is not None:
            a = object_frame(a, np.asarray(mask_first)[crop], f"frame {t0}")
            b = object_frame(b, np.asarray(mask_second)[crop], f"frame {t1}")
        else:  # grey once, not once per direction
            a, b = _gray(a, f"frame {t0}"), _gray(b, f"frame {t1}")
        averaged = mask_first is not None and self.object_window_px > 1

        def flow(p, q, mask):
            field = optical_flow(p, q, None, self.method, self.scale, self.levels, self.winsize)
            field = FlowField((x0, y0), field.flow)
            return object_flow(field, mask, self.object_window_px) if averaged else field

        if not self.backward_check:
            return flow(a, b, mask_first), None
        # The two directions are independent and OpenCV releases the GIL while it computes
        # (its Farneback runs on one core), so the backward flow runs in a second thread.
        with ThreadPoolExecutor(max_workers=1) as pool:
            backward = pool.submit(flow, b, a, mask_second)
            forward = flow(a, b, mask_first)
            return forward, backward.result()

    def __call__(self, t: int, state) -> np.ndarray | None:
        if t < 1:
            return None  # no previous frame to measure motion from
        positions = np.asarray(state.positions, np.float64)
        node_mask = np.asarray(state.node_mask, bool)
        adjacency = np.asarray(state.adjacency, bool)
        dim = positions.shape[1]
        if dim == 3 and (self.depths.get is None and self.depths.iterator is None):
            raise ValueError(
                "the graph is 3-D (camera-frame metres) but FlowPredictor has no depths=, "
                "intrinsics= and depth_scale= to project it; pass them, or track in pixels"
            )
        if dim not in (2, 3):
            raise ValueError(f"FlowPredictor carries 2-D (px) or 3-D (m) graphs, got D={dim}")
        first_mask = self.masks(t - 1)
        first_mask = None if first_mask is None else np.asarray(first_mask, bool)
        kept = self.adaptation_kept or DEFAULT_ADAPTATION_KEPT[dim]
        keyframes = DEFAULT_KEYFRAMES[dim] if self.keyframes is None else self.keyframes
        if dim == 3 and kept == "normal":
            positions = self._normal_adaptation(t, positions, node_mask, first_mask)
        elif kept in ("none", "unreliable"):
            positions = self._placed(t, positions, node_mask, kept == "none")
        if keyframes:
            self._carry_anchors(t, positions, node_mask)
        uv = positions if dim == 2 else project(positions, self.intrinsics)
        carried, anchored = None, np.zeros_like(node_mask)
        if keyframes:
            carried, anchored = self._keyframe_motion(t, positions, node_mask)
        motion, reliable = np.zeros_like(positions), np.zeros_like(node_mask)
        if (node_mask & ~anchored).any():
            # the chained flow, for the nodes the keyframe does not carry; on the crop of all the
            # nodes, so what it gives a node does not depend on which others it is needed for
            forward, backward = self._flows(t - 1, t, uv[node_mask])
            motion, reliable = self._own_motion(t - 1, t, positions, node_mask, forward, backward)
            self.flow_pairs[t] = self.flow_pairs.get(t, 0) + 1
        if carried is not None:
            motion = np.where(anchored[:, None], carried - positions, motion)
            reliable = reliable | anchored
        if keyframes:  # too few nodes carried from the keyframe: the next one is frame t
            carried_ones = reliable if carried is None else anchored
            self.keyframe_fraction[t] = float(carried_ones.sum() / max(node_mask.sum(), 1))
            self._refresh = self.keyframe_fraction[t] < self.keyframe_min_reliable
        next_mask = self.masks(t)
        next_mask = None if next_mask is None else np.asarray(next_mask, bool)
        if dim == 2:
            predicted = _fill_pixels(
                positions, node_mask, adjacency, motion, reliable, next_mask, self.snap
            )
        else:
            predicted = _fill_points(
                positions, node_mask, adjacency, motion, reliable,
                self._fingertips(t), self.fingertip_radius_m,
            )  # fmt: skip
        self.reliable_fraction[t] = float(reliable.sum() / max(node_mask.sum(), 1))
        self.reliable_nodes[t] = np.asarray(reliable, bool)
        self._last = (t, np.where(node_mask[:, None], predicted, np.nan))
        correction = self.trusted_correction or DEFAULT_TRUSTED_CORRECTION[dim]
        if dim == 3 and correction != "full":
            from deformjax.gng import Prediction

            trusted = node_mask & reliable
            if correction == "none":  # a zero normal: none of the correction
                zero = np.zeros_like(predicted)
                return Prediction(predicted, np.where(trusted[:, None], zero, np.nan))
            return Prediction(predicted, self._trusted_normals(t, predicted, trusted))
        return predicted

    def _own_motion(self, t0, t1, positions, node_mask, forward, backward):
        """Each node's own motion from frame t0 to t1 (``[M, D]``, px or m) and whether to trust
        it (flow checks, mask, depth), before any neighbour fill."""
        masks = [self.masks(t) for t in (t0, t1)]
        first_mask, next_mask = (None if m is None else np.asarray(m, bool) for m in masks)
        if positions.shape[1] == 2:
            return _pixel_motion(positions, node_mask, forward, backward, next_mask)
        return _surface_motion(
            positions, node_mask, forward, backward, self.depths(t0), self.depths(t1),
            self.intrinsics, self.depth_scale, next_mask, first_mask, self.lift,
            self.grazing_cos,
        )  # fmt: skip

    def _trusted_normals(self, t, predicted, trusted):
        """``[M, 3]`` unit normals of the object surface at the predicted pixels of the
        ``trusted`` nodes on frame t (the plane of :func:`surface_depth` on frame t's depth and
        mask); NaN for the other nodes and where the surface has no plane."""
        normals = np.full(predicted.shape, np.nan)
        if not trusted.any():
            return normals
        mask = self.masks(t)
        mask = None if mask is None else np.asarray(mask, bool)
        uv = project(np.asarray(predicted, np.float64)[trusted], self.intrinsics)
        plane = surface_depth(uv, self.depths(t), self.depth_scale, mask, slope=True)
        normals[trusted] = surface_normals(uv, plane, self.intrinsics)
        return normals

    def _keyframe_motion(self, t, positions, node_mask):
        """Motion measured against the keyframe k -> ``(carried [M, D] or None, anchored [M])``:
        every node anchored on the keyframe whose flow from frame k to frame t passes the checks
        (and moved it at most ``keyframe_max_px``) goes to its anchor carried by that flow,
        whatever the chained flow and ADAPTATION did to it in between. Frame t - 1 becomes the
        keyframe (its nodes the anchors) first when the last frame asked for it; ``None`` when
        the keyframe is frame t - 1 (the chained flow is the keyframe's)."""
        if self._key is None or self._refresh:
            self._set_keyframe(t - 1, positions, node_mask)
        k, anchors, offsets = self._key
        self.keyframe_at[t] = k
        if k == t - 1:
            return None, np.zeros_like(node_mask)
        valid = node_mask & np.all(np.isfinite(anchors), axis=1)
        uv = anchors if anchors.shape[1] == 2 else project(anchors, self.intrinsics)
        forward, backward = self._flows(k, t, uv[valid])
        self.flow_pairs[t] = self.flow_pairs.get(t, 0) + 1
        key_motion, anchored = self._own_motion(k, t, anchors, valid, forward, backward)
        moved = anchors + key_motion
        if anchors.shape[1] == 3:
            uv, moved = project(anchors, self.intrinsics), project(moved, self.intrinsics)
        with np.errstate(invalid="ignore"):  # far from the keyframe, its flow is not trusted
            anchored &= np.linalg.norm(moved - uv, axis=1) <= self.keyframe_max_px
        return anchors + key_motion + offsets, anchored

    def _set_keyframe(self, k, positions, node_mask):
        if self._key is not None and self._key[0] != k:
            for src in (self.frames, self.masks, self.depths):
                src.pin(self._key[0], keep=False)
        for src in (self.frames, self.masks, self.depths):
            src.pin(k)
        anchors = np.where(node_mask[:, None], positions, np.nan)
        self._key = (k, anchors, np.zeros_like(anchors))
        self._refresh = False

    def _carry_anchors(self, t, positions, node_mask):
        """What the prediction keeps of ADAPTATION on frame t - 1 (``positions`` less where this
        predictor placed the nodes) is added to each anchor's offset, so a node carried from the
        keyframe keeps it too; a slot freed, or reused (3-D: a correction beyond
        ``SURFACE_GATE_M``), since the keyframe loses its anchor."""
        if self._key is None:
            return
        anchors, offsets = self._key[1], self._key[2]
        anchors[~node_mask] = np.nan
        if self._last is None or self._last[0] != t - 1:
            return
        kept = positions - self._last[1]
        placed = node_mask & np.all(np.isfinite(kept), axis=1)
        if positions.shape[1] == 3:
            reused = placed & (np.linalg.norm(np.nan_to_num(kept), axis=1) > SURFACE_GATE_M)
            anchors[reused] = np.nan
            placed &= ~reused
        offsets[placed] += kept[placed]

    def _fingertips(self, t):
        if self.fingertips.get is None and self.fingertips.iterator is None:
            return None
        first, second = self.fingertips(t - 1), self.fingertips(t)
        if first is None or second is None:
            return None
        return np.asarray(first, np.float64)[..., :3], np.asarray(second, np.float64)[..., :3]

    def _placed(self, t, adapted, node_mask, every=True):
        """The nodes where this predictor placed them on frame t - 1 (none of ADAPTATION kept;
        ``every=False``: only the nodes it moved by their own flow there); nodes it did not
        place (new, or a slot reused: for 3-D graphs a correction beyond ``SURFACE_GATE_M``, for
        2-D beyond ``margin_px``) keep their adapted position."""
        if self._last is None or self._last[0] != t - 1:
            return adapted
        placed = self._last[1]
        gate = SURFACE_GATE_M if adapted.shape[1] == 3 else self.margin_px
        with np.errstate(invalid="ignore"):
            ok = node_mask & (np.linalg.norm(adapted - placed, axis=1) <= gate)
        if not every:
            ok &= self.reliable_nodes.get(t - 1, np.zeros_like(node_mask))
        return np.where(ok[:, None], placed, adapted)

    def _normal_adaptation(self, t, adapted, node_mask, mask):
        """The nodes this predictor placed on frame t - 1 plus the normal part of ADAPTATION's
        correction there; nodes it did not place (new, or a slot reused: a correction beyond
        ``SURFACE_GATE_M``) and nodes with no surface plane keep their adapted position."""
        if self._last is None or self._last[0] != t - 1:
            return adapted
        placed = self._last[1]
        correction = adapted - placed
        ok = node_mask & np.all(np.isfinite(placed), axis=1)
        with np.errstate(invalid="ignore"):
            ok &= np.linalg.norm(correction, axis=1) <= SURFACE_GATE_M
        if not ok.any():
            return adapted
        uv = project(placed[ok], self.intrinsics)
        plane = surface_depth(uv, self.depths(t - 1), self.depth_scale, mask, slope=True)
        normal = surface_normals(uv, plane, self.intrinsics)
        along = np.sum(correction[ok] * normal, axis=1, keepdims=True) * normal
        kept = np.where(np.isfinite(along).all(1, keepdims=True), placed[ok] + along, adapted[ok])
        out = adapted.copy()
        out[ok] = kept
        return out

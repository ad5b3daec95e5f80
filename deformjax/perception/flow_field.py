"""The dense optical flow on the object between two frames, for flow-guided tracking.

Beyond the thesis (its graphs follow the silhouette, not the material): the image motion that
:mod:`deformjax.perception.carry` moves the nodes by and :class:`~deformjax.perception.flow.
FlowPredictor` feeds to ``gng.track``. How the file is organised:

* :class:`FlowField` / :func:`optical_flow` -- dense flow (OpenCV Farneback, or DIS) on a crop
  of the frames (the nodes' bounding box plus a margin, :func:`box_around`: flow is only needed
  where nodes are, and its cost grows with the area), sampled bilinearly at sub-pixel positions.
* :func:`object_frame` -- with the object's mask, the frame the flow sees: everything off the
  object flattened to the object's median grey, so a moving finger's texture cannot drag the
  object's flow along (Farneback's windows otherwise blend it in, consistently forwards and
  backwards, so the forward-backward check keeps it).
* :func:`object_flow` -- with the object's mask, the flow averaged over the object's pixels
  near each pixel, so a node on the silhouette moves with the material, not the background.
* :func:`flow_reliable` -- the forward-backward check: a pixel carried forward and back must
  return to itself (|f + b|^2 <= 0.01 (|f|^2 + |b|^2) + 0.5 px^2, the occlusion test of
  Sundaram, Brox & Keutzer, ECCV 2010), so pixels the finger covers or uncovers are rejected.

Choices: Farneback at full resolution, because on the real sponge press points it carries
through the press and the release come back far closer to where they started than with DIS,
sparse Lucas-Kanade or Farneback at half resolution (``docs/flow_tracking.md``); its parameters
are OpenCV's tutorial values (pyramid scale 0.5, 3 levels, 15 px window, 3 iterations, poly_n 5,
sigma 1.2). The flow is sampled bilinearly, never at a rounded pixel.

Departure from the plain carry ("flow at the node's pixel, depth at the new pixel"), measured
on the synthetic world with ground-truth material motion (``experiments/flow_attribution.py``,
``docs/flow_tracking.md``): the flow is computed on object-only frames (:func:`object_frame`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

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

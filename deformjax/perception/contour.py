"""Contour points moved onto the image's edges: a reference outline that follows the image.

Beyond the thesis. The real recordings' contour labels (``shared/real``) come from an automatic
contour tracker whose points lie systematically inside the object's visible edge (along the top
of the plasticine block 7-8 px: the points follow the front face, while the top face, seen from
slightly above, is object too). Scored against them, a silhouette that follows the image's
edges loses IoU, and a node on the visible object counts as off it. Moving each label point to
the strongest colour edge along the contour's normal keeps the labels' count and order (and the
chords between them) and takes out their placement bias, independently of any segmentation:

* :func:`edge_strength` -- colour gradient magnitude (Sobel of each channel of the image
  blurred with sigma 1 px, summed in quadrature);
* :func:`outward_normals` -- unit normals of a closed polygon at its vertices, pointing out;
* :func:`snap_contour_to_edges` -- each vertex moved along its normal, within a reach, to the
  strongest edge (a one-dimensional search per point, as in the normal-direction search of
  active shape models, Cootes et al. 1995), located to a fraction of the search step, points
  near a given disc (the pusher, whose own edge is stronger than the object's) kept in place.

The snap is a reference for scoring, not a segmentation: it trusts the labels' topology and
moves each point on its own (no smoothness between neighbours), so a point whose strongest edge
within reach is another object's (the rod, a shadow line) goes there.
"""

from __future__ import annotations

import cv2
import numpy as np


def edge_strength(rgb: np.ndarray, sigma_px: float = 1.0) -> np.ndarray:
    """``float32 [H, W]``: colour gradient magnitude of ``rgb [H, W, 3]`` (Sobel on each channel
    of the image blurred with ``sigma_px``, summed in quadrature)."""
    f = cv2.GaussianBlur(np.asarray(rgb).astype(np.float32), (0, 0), sigma_px)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3)
    return np.sqrt((gx * gx + gy * gy).sum(axis=-1))


def outward_normals(poly: np.ndarray) -> np.ndarray:
    """``[P, 2]`` unit normals of the closed polygon ``poly [P, 2]`` (x, y) at its vertices
    (central differences of the neighbouring vertices), each pointing out of the polygon (a
    point 2 px along it is outside)."""
    poly = np.asarray(poly, np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
        raise ValueError(f"polygon must be [P >= 3, 2] (x, y) points, got shape {poly.shape}")
    tangent = np.roll(poly, -1, axis=0) - np.roll(poly, 1, axis=0)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
    contour = poly.astype(np.float32).reshape(-1, 1, 2)
    inward = np.array(
        [
            cv2.pointPolygonTest(contour, (float(x), float(y)), False) >= 0
            for x, y in poly + 2.0 * normal
        ]
    )
    normal[inward] *= -1.0
    return normal


def _peak(strength: np.ndarray, offsets: np.ndarray) -> float:
    """The offset of the maximum of ``strength`` sampled at ``offsets`` (evenly spaced), to a
    fraction of a step: the middle of a run of equal maxima (the magnitude is known on the pixel
    grid and interpolated linearly, so a sharp step between two pixels gives a flat top between
    their centres, whose middle is the step), else the vertex of the parabola through the
    maximum and its two neighbours."""
    i = int(np.argmax(strength))
    top = strength[i]
    flat = strength >= top - 1e-6 * max(abs(float(top)), 1e-12)
    lo, hi = i, i
    while lo > 0 and flat[lo - 1]:
        lo -= 1
    while hi < len(strength) - 1 and flat[hi + 1]:
        hi += 1
    if hi > lo or i == 0 or i == len(strength) - 1:
        return float(0.5 * (offsets[lo] + offsets[hi]))
    a, b, c = (float(v) for v in strength[i - 1 : i + 2])
    curvature = a - 2.0 * b + c
    shift = 0.0 if curvature >= 0 else float(np.clip(0.5 * (a - c) / curvature, -0.5, 0.5))
    return float(offsets[i] + shift * (offsets[1] - offsets[0]))


def snap_contour_to_edges(
    poly: np.ndarray,
    rgb: np.ndarray,
    reach_px: float = 12.0,
    step_px: float = 0.5,
    keep_disc: tuple[float, float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(snapped [P, 2], offset_px [P], moved [P] bool)``: each vertex of the closed polygon
    ``poly [P, 2]`` moved along its outward normal (:func:`outward_normals`), within
    ``reach_px`` either way in steps of ``step_px``, to the strongest colour edge of ``rgb``
    (:func:`edge_strength`, sampled bilinearly; the maximum located to a fraction of a step
    by :func:`_peak`). ``offset_px`` is the move (positive: the edge
    lies outside the point). Vertices within ``r + reach_px`` of ``keep_disc = (cx, cy, r)``
    keep their place (``moved`` False, offset 0)."""
    poly = np.asarray(poly, np.float64)
    if not reach_px > 0 or not step_px > 0:
        raise ValueError(f"reach_px and step_px must be > 0, got {reach_px}, {step_px}")
    normal = outward_normals(poly)
    offsets = np.arange(-reach_px, reach_px + 1e-9, step_px)
    along = poly[:, None, :] + offsets[None, :, None] * normal[:, None, :]
    strength = cv2.remap(
        edge_strength(rgb),
        along[..., 0].astype(np.float32),
        along[..., 1].astype(np.float32),
        cv2.INTER_LINEAR,
    )
    best = np.array([_peak(s, offsets) for s in strength])
    moved = np.ones(len(poly), bool)
    if keep_disc is not None:
        cx, cy, r = (float(v) for v in keep_disc)
        moved &= np.hypot(poly[:, 0] - cx, poly[:, 1] - cy) >= r + reach_px
    best = np.where(moved, best, 0.0)
    return poly + best[:, None] * normal, best, moved

"""Numbers the report puts beside the thesis' own: correspondence, smoothness, runtime, horizons.

Plain NumPy on arrays (no JAX: these run once per trajectory on small arrays, and a reader should
be able to check them by eye). Organised as

* tracking quality  -- :func:`correspondence_mm` (region correspondence against ground-truth
  material tracks, beyond the thesis, which could only look at Figures 3.16-3.18),
  :func:`drift_mm` (drift from the material beside a frozen graph's, from
  :mod:`deformjax.evaluation.tracking`, where the anchors are defined),
  :func:`smoothness_mm` (Section 3.3.2 as a number), :func:`global_displacement` and
  :func:`local_displacement` (the signals of Figures 3.15-3.18);
* runtime           -- :func:`runtime_stats` (Figures 3.13-3.14);
* dynamics          -- :func:`horizon_frames` (the 1 mm criterion of Section 4.4.1, Figure 4.9).

Positions are metres in, millimetres out where the name says ``_mm``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# material_anchors is re-exported: the pipeline's figures draw the anchors
from deformjax.evaluation.tracking import (  # noqa: F401
    DEFAULT_K,
    material_anchors,
    material_drift,
)


def _check_tracks(positions: np.ndarray, node_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    positions = np.asarray(positions, np.float64)
    node_mask = np.asarray(node_mask, bool)
    if positions.ndim != 3:
        raise ValueError(f"positions must be [T,M,D], got shape {positions.shape}")
    if node_mask.shape != positions.shape[:2]:
        raise ValueError(f"node_mask must be [T,M]={positions.shape[:2]}, got {node_mask.shape}")
    return positions, node_mask & np.all(np.isfinite(positions), axis=-1)


def drift_mm(positions, node_mask, particles, k: int = DEFAULT_K) -> dict[str, float]:
    """Drift from the material (mm, :func:`deformjax.evaluation.tracking.material_drift`): the
    RMS over nodes, per frame, of how far a node has moved away from the particles it sat on at
    frame 0, as the mean over frames t > 1 (``drift_mm``), at the deepest squeeze (the frame the
    material is furthest from rest, ``drift_deepest_mm``) and at the last frame
    (``drift_end_mm``); the same for the frozen graph (frame 0's nodes held still,
    ``frozen_drift_*``). ``reproduce`` reports the k it used in ``metrics.json``."""
    s = material_drift(positions, node_mask, particles, k=k).summary()
    out: dict[str, float] = {}
    for prefix in ("", "frozen_"):
        out[f"{prefix}drift_mm"] = s[f"{prefix}mean"] * 1e3
        out[f"{prefix}drift_deepest_mm"] = s[f"{prefix}deepest"] * 1e3
        out[f"{prefix}drift_end_mm"] = s[f"{prefix}end"] * 1e3
    return out


def correspondence_errors_m(
    positions: np.ndarray,
    node_mask: np.ndarray,
    particles: np.ndarray,
    k: int = DEFAULT_K,
    relative: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Per node and frame, the distance (m) between a node and its material anchor
    (:func:`material_anchors`), and the mask of entries that count (node active at frame 0 and
    at that frame). ``relative=True`` subtracts each node's frame-0 offset from its anchor first,
    so it measures drift away from the material rather than the node's distance to it."""
    positions, node_mask = _check_tracks(positions, node_mask)
    anchors = material_anchors(positions, node_mask, particles, k=k)
    target = anchors
    if relative:
        target = anchors + (positions[0] - anchors[0])[None]
    err = np.linalg.norm(positions - target, axis=-1)
    valid = node_mask & node_mask[0][None, :]
    return np.where(valid, err, 0.0), valid


def correspondence_mm(
    positions: np.ndarray,
    node_mask: np.ndarray,
    particles: np.ndarray,
    k: int = DEFAULT_K,
    relative: bool = False,
) -> float:
    """Region-correspondence error (mm): RMS over nodes and frames of the distance between a node
    and the mean current position of the ground-truth particles that were its ``k`` nearest at the
    first frame.

    A tracker whose node ids keep their place on the material (C-GNG, BC-GNG) scores about its
    quantization error; one that regrows its graph every frame (GNG, whose node i is a new node
    each frame) scores about the object's size. Nodes absent at frame 0 have no anchor and do not
    count; a node counts at frame t only while it is active. ``relative=True`` gives the drift
    version (anchor offset at frame 0 removed). NaN if no node ever counts.
    """
    err, valid = correspondence_errors_m(positions, node_mask, particles, k=k, relative=relative)
    if not valid.any():
        return float("nan")
    return float(np.sqrt((err[valid] ** 2).mean()) * 1e3)


def correspondence_per_frame_mm(positions, node_mask, particles, k: int = DEFAULT_K) -> np.ndarray:
    """RMS correspondence error over nodes, per frame (mm); NaN where no node counts."""
    err, valid = correspondence_errors_m(positions, node_mask, particles, k=k)
    n = valid.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.sqrt((err**2).sum(axis=1) / np.maximum(n, 1)) * 1e3, np.nan)


def smoothness_mm(positions: np.ndarray, node_mask: np.ndarray) -> float:
    """Smoothness of the node trajectories (mm, lower is smoother): the RMS over nodes and frames of
    the second difference ``x[t+1] - 2 x[t] + x[t-1]`` of each node's position, counting a node at t
    only when it is active at t-1, t and t+1 (the "mean squared jerk" idea of Section 3.3.2 at the
    frame rate). A node standing still or moving at constant velocity scores 0. NaN if T < 3."""
    positions, node_mask = _check_tracks(positions, node_mask)
    if positions.shape[0] < 3:
        return float("nan")
    acc = positions[2:] - 2.0 * positions[1:-1] + positions[:-2]
    valid = node_mask[2:] & node_mask[1:-1] & node_mask[:-2]
    if not valid.any():
        return float("nan")
    return float(np.sqrt((acc[valid] ** 2).sum(-1).mean()) * 1e3)


def global_displacement(positions: np.ndarray, node_mask: np.ndarray) -> np.ndarray:
    """The centroid of the active nodes per frame, ``[T,D]`` (Section 3.3.2's global
    displacement)."""
    positions, node_mask = _check_tracks(positions, node_mask)
    w = node_mask[..., None].astype(np.float64)
    n = w.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (np.where(w > 0, positions, 0.0)).sum(axis=1) / n, np.nan)


def local_displacement(positions: np.ndarray, node_mask: np.ndarray, nodes) -> np.ndarray:
    """Positions of ``nodes`` (ids) relative to the centroid, ``[T,len(nodes),D]``, NaN where a node
    is inactive (Section 3.3.2's local displacement; Figures 3.16-3.18 use ids 1-6, i.e. 0-5
    here)."""
    positions, node_mask = _check_tracks(positions, node_mask)
    nodes = np.atleast_1d(np.asarray(nodes, int))
    centroid = global_displacement(positions, node_mask)
    local = positions[:, nodes] - centroid[:, None, :]
    return np.where(node_mask[:, nodes, None], local, np.nan)


def runtime_stats(seconds_per_frame) -> dict[str, Any]:
    """Runtime of a tracked sequence: ``ms_per_frame`` is the mean over frames after the first
    (the thesis' sequential average, t > 1, since frame 1 runs GROWING); the first frame
    separately."""
    s = np.asarray(seconds_per_frame, np.float64).ravel()
    if s.size == 0:
        raise ValueError("runtime_stats needs at least one frame time")
    rest = s[1:] if s.size > 1 else s
    return {
        "ms_per_frame": float(rest.mean() * 1e3),
        "median_ms": float(np.median(rest) * 1e3),
        "p90_ms": float(np.percentile(rest, 90) * 1e3),
        "max_ms": float(rest.max() * 1e3),
        "first_frame_ms": float(s[0] * 1e3),
        "frames": int(s.size),
    }


def horizon_frames(rmse_m, threshold_m: float = 1e-3) -> int:
    """The index of the first frame whose error exceeds ``threshold_m`` (Section 4.4.1's 1 mm
    criterion): with ``rmse_m[0]`` the observed frame, the number of frames since the observation
    at which the rollout leaves 1 mm, as ``dynamics.rollout`` counts it. ``len(rmse_m)`` if it never
    does; a NaN counts as exceeding."""
    r = np.asarray(rmse_m, np.float64).ravel()
    bad = ~(r <= threshold_m)
    return int(np.argmax(bad)) if bad.any() else int(r.size)

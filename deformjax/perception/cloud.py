"""Deprojection of the segmented depth image to point clouds (thesis Section 3.2.2: "the segmented
image is then deprojected to convert the 2D pixels to 3D organized point clouds").

* :func:`organized_cloud` -- ``[H,W,3]`` float32 metres, NaN where the mask is off or depth is 0.
* :func:`point_cloud`     -- the padded ``[N_max,3]`` cloud plus a ``[N_max]`` mask that GNG reads.
* :func:`subsample_indices` -- the deterministic cap on the number of points.
* :func:`silhouette_points` -- the 2-D path's points: mask pixels as (u, v) pixel coordinates.

Deprojection is ``cv2.depthTo3d`` (pinhole, x right, y down, z forward, camera frame). It reads
``uint16`` depth as millimetres, so depth is first converted to float metres with the sensor's
``depth_scale``; pixels with depth 0 (no measurement) are masked out (as float, OpenCV would
return them as points at the camera centre).

Subsampling, when the mask holds more than ``max_points`` pixels, keeps the pixels at evenly spaced
positions ``floor(i * n / max_points)`` of the raster-ordered list: deterministic (no seed), the
same for the same frame, and spatially even over the object (every k-th pixel, the phase moving
from row to row). The kept points are packed at the front of the array; the rest is zero-padded.
"""

from __future__ import annotations

import cv2
import numpy as np

from deformjax.perception.segmentation import check_intrinsics


def _prepare(depth: np.ndarray, mask: np.ndarray | None, depth_scale: float):
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a single-channel image [H,W], got shape {depth.shape}")
    if not depth_scale or depth_scale <= 0:
        raise ValueError(
            f"depth_scale must be the metres per depth unit (> 0), got {depth_scale!r}"
        )
    valid = depth > 0
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != depth.shape:
            raise ValueError(
                f"mask {mask.shape} and depth {depth.shape} differ in size; the mask must "
                f"come from color aligned to depth"
            )
        valid &= mask
    depth_m = depth.astype(np.float32) * np.float32(depth_scale)
    return depth_m, valid


def organized_cloud(
    depth: np.ndarray, mask: np.ndarray | None, intrinsics: np.ndarray, depth_scale: float
) -> np.ndarray:
    """Organized cloud ``[H,W,3]`` float32 (metres, camera frame); NaN outside ``mask`` and where
    depth is 0."""
    depth_m, valid = _prepare(depth, mask, depth_scale)
    xyz = cv2.depthTo3d(depth_m, check_intrinsics(intrinsics))[..., :3]
    xyz[~valid] = np.nan
    return xyz


def subsample_indices(n: int, max_points: int) -> np.ndarray:
    """Indices of at most ``max_points`` of ``n`` items, evenly spaced (see module docstring)."""
    if n <= max_points:
        return np.arange(n)
    return (np.arange(max_points, dtype=np.int64) * n) // max_points


def point_cloud(
    depth: np.ndarray,
    mask: np.ndarray | None,
    intrinsics: np.ndarray,
    depth_scale: float,
    max_points: int = 4096,
) -> tuple[np.ndarray, np.ndarray]:
    """Padded cloud of the masked depth: ``points [max_points,3]`` float32 metres and
    ``valid [max_points]`` bool. An empty mask (object not in view) or all-zero depth gives an
    all-False ``valid``, never an error; callers read ``valid.any()`` as the "object seen" flag."""
    if max_points <= 0:
        raise ValueError(f"max_points must be positive, got {max_points}")
    depth_m, valid = _prepare(depth, mask, depth_scale)
    points = np.zeros((max_points, 3), np.float32)
    ok = np.zeros(max_points, bool)
    n = int(valid.sum())
    if n == 0:
        return points, ok
    xyz = cv2.depthTo3d(depth_m, check_intrinsics(intrinsics), mask=valid.view(np.uint8))
    xyz = xyz.reshape(-1, 4)[:, :3]  # masked pixels, raster order
    keep = subsample_indices(n, max_points)
    points[: keep.size] = xyz[keep]
    ok[: keep.size] = True
    return points, ok


def silhouette_points(mask: np.ndarray, max_points: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """The 2-D path's cloud: the mask's pixels as ``(u, v)`` pixel coordinates (x right, y down),
    ``[max_points,2]`` float32 plus ``[max_points]`` bool, subsampled as :func:`point_cloud`."""
    mask = np.asarray(mask, bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be [H,W], got shape {mask.shape}")
    v, u = np.nonzero(mask)
    points = np.zeros((max_points, 2), np.float32)
    ok = np.zeros(max_points, bool)
    keep = subsample_indices(u.size, max_points)
    points[: keep.size, 0] = u[keep]
    points[: keep.size, 1] = v[keep]
    ok[: keep.size] = True
    return points, ok

"""Fingertip poses from square fiducial markers (thesis Section 4.3.1, "Fingertips Pose
Estimation").

The thesis detects ARTag-style markers (1.8 cm, 1-bit border, 5x5-bit pattern) with
ar_track_alvar: a square blob detector finds candidates, the pattern is decoded, the four corners
give the orientation, and a plane fitted to the aligned depth inside the marker refines the pose.
Here the same steps are OpenCV's:

1. :func:`detect_markers` -- ``cv2.aruco.ArucoDetector`` (default dictionary ``DICT_5X5_50``,
   sub-pixel corners) -> ``{marker_id: corners [4,2]}`` (top-left, top-right, bottom-right,
   bottom-left, pixels).
2. :func:`pnp_pose` -- ``cv2.solvePnP(..., SOLVEPNP_IPPE_SQUARE)`` -> marker centre and rotation.
3. :func:`refine_with_depth` -- the plane refinement: a plane is fitted (SVD, one round of outlier
   rejection) to the deprojected depth pixels inside the marker, less those farther from their
   median depth than the marker's side (they cannot be on it); the centre becomes the
   intersection of the ray through the marker's image centre with that plane, the z axis the plane
   normal (towards the camera), and the x/y axes the directions of the marker's edges after
   intersecting the corner rays with the plane. If too few depth pixels are valid, or the plane
   disagrees with the marker's known size (edge lengths off by more than 30 %), the PnP pose is
   kept.
4. :func:`detect_fingertips` / :func:`fingertip_poses` -- one frame / a sequence, marker ids
   mapped to fingers (ids 0, 1, 2 = fingers 1, 2, 3 by default), then the gaps filled
   (:mod:`deformjax.perception.gaps`).

Poses are ``[7]`` = position (m, camera frame: x right, y down, z forward) + quaternion
``(w, x, y, z)`` of the marker frame in the camera frame. The marker frame is OpenCV's: origin at
the marker centre, x towards the marker's right edge, y towards its top edge, z out of the printed
face (towards the camera when the marker is seen).

Other marker families: ArUco's codes are not ARTag's, so :class:`MarkerConfig` takes any
``cv2.aruco.Dictionary`` (see :func:`custom_dictionary` for one built from bit patterns) and the
border width in bits.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import cv2
import numpy as np

from deformjax.geometry import rotation_to_quaternion
from deformjax.perception.segmentation import check_intrinsics

FINGER_NAMES = ("finger 1", "finger 2", "finger 3")


@dataclasses.dataclass(frozen=True, eq=False)
class MarkerConfig:
    """Marker family, size and the finger each marker id belongs to.

    ``dictionary``: a ``cv2.aruco.DICT_*`` id or a ``cv2.aruco.Dictionary``; ``border_bits``: the
    black border's width in bits (1 in the thesis); ``marker_length_m``: the printed black square's
    side (1.8 cm); ``finger_ids``: the marker id on fingers 1, 2, 3; ``refine_with_depth``: use the
    depth plane (Section 4.3.1); ``min_depth_pixels``: fewer valid depth pixels inside a marker keep
    the PnP pose."""

    dictionary: int | cv2.aruco.Dictionary = cv2.aruco.DICT_5X5_50
    marker_length_m: float = 0.018
    finger_ids: tuple[int, ...] = (0, 1, 2)
    border_bits: int = 1
    refine_with_depth: bool = True
    min_depth_pixels: int = 12

    def get_dictionary(self) -> cv2.aruco.Dictionary:
        if isinstance(self.dictionary, cv2.aruco.Dictionary):
            return self.dictionary
        return cv2.aruco.getPredefinedDictionary(int(self.dictionary))

    def detector(self) -> cv2.aruco.ArucoDetector:
        params = cv2.aruco.DetectorParameters()
        params.markerBorderBits = int(self.border_bits)
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementWinSize = 3
        return cv2.aruco.ArucoDetector(self.get_dictionary(), params)


def custom_dictionary(bits: np.ndarray, max_correction_bits: int = 0) -> cv2.aruco.Dictionary:
    """A ``cv2.aruco.Dictionary`` from marker bit patterns ``bits [K,n,n]`` (1 = white cell, row
    major, inner pattern without the border), e.g. to decode ARTag/Alvar codes; marker id k is
    ``bits[k]``."""
    bits = np.asarray(bits)
    if bits.ndim != 3 or bits.shape[1] != bits.shape[2]:
        raise ValueError(f"bits must be [K,n,n] marker patterns, got shape {bits.shape}")
    n = bits.shape[1]
    rows = [cv2.aruco.Dictionary.getByteListFromBits(b.astype(np.uint8)) for b in bits]
    return cv2.aruco.Dictionary(np.concatenate(rows, axis=0), n, int(max_correction_bits))


def detect_markers(rgb: np.ndarray, detector: cv2.aruco.ArucoDetector) -> dict[int, np.ndarray]:
    """``{marker_id: corners [4,2] float64}`` of the markers found in ``rgb`` (RGB uint8 or
    gray)."""
    img = np.ascontiguousarray(rgb)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    corners, ids, _ = detector.detectMarkers(gray)
    if ids is None:
        return {}
    found: dict[int, np.ndarray] = {}
    for c, i in zip(corners, ids.reshape(-1)):
        found.setdefault(int(i), np.asarray(c, np.float64).reshape(4, 2))  # first of duplicates
    return found


def marker_object_points(length_m: float) -> np.ndarray:
    """The marker's corners in its own frame (OpenCV's IPPE_SQUARE order), ``[4,3]`` metres."""
    h = length_m / 2.0
    return np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], np.float64)


def pnp_pose(
    corners: np.ndarray,
    intrinsics: np.ndarray,
    length_m: float,
    distortion: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Marker centre ``[3]`` (m) and rotation ``[3,3]`` (marker -> camera) by
    ``cv2.solvePnP(SOLVEPNP_IPPE_SQUARE)``."""
    ok, rvec, tvec = cv2.solvePnP(
        marker_object_points(length_m),
        np.asarray(corners, np.float64),
        check_intrinsics(intrinsics),
        distortion,
        flags=cv2.SOLVEPNP_IPPE_SQUARE,
    )
    if not ok:
        raise RuntimeError("solvePnP failed on a detected marker")
    R, _ = cv2.Rodrigues(rvec)
    return tvec.reshape(3), R


def _ray(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    uv = np.atleast_2d(uv)
    return np.stack(
        [(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], axis=1
    )


def image_centre(corners: np.ndarray) -> np.ndarray:
    """The projected marker centre: the intersection of the image diagonals (exact under
    perspective)."""
    p0, p1, p2, p3 = (np.append(c, 1.0) for c in corners)
    x = np.cross(np.cross(p0, p2), np.cross(p1, p3))
    return x[:2] / x[2]


def fit_plane(points: np.ndarray, inlier_m: float = 0.003) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares plane ``(centroid [3], unit normal [3])`` by SVD, refitted once on the points
    within ``max(inlier_m, 3 x median residual)`` of the first fit."""
    c = points.mean(axis=0)
    n = np.linalg.svd(points - c, full_matrices=False)[2][-1]
    r = np.abs((points - c) @ n)
    inl = r <= max(inlier_m, 3.0 * float(np.median(r)))
    if 3 <= inl.sum() < len(points):
        c = points[inl].mean(axis=0)
        n = np.linalg.svd(points[inl] - c, full_matrices=False)[2][-1]
    return c, n


def refine_with_depth(
    corners: np.ndarray,
    position: np.ndarray,
    rotation: np.ndarray,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    depth_scale: float,
    length_m: float,
    min_depth_pixels: int = 12,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Plane refinement of a marker pose (see the module docstring); returns
    ``(position, rotation, refined)``."""
    K = check_intrinsics(intrinsics)
    H, W = depth.shape
    # Pixels inside the marker, shrunk by 15 % towards the centre (edge pixels mix with the
    # background).
    centre = image_centre(corners)
    inner = centre + 0.85 * (corners - centre)
    x0, y0 = np.floor(inner.min(axis=0)).astype(int)
    x1, y1 = np.ceil(inner.max(axis=0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if x1 <= x0 or y1 <= y0:
        return position, rotation, False
    poly = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.fillConvexPoly(poly, np.round((inner - [x0, y0]) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    d = depth[y0:y1, x0:x1]
    vs, us = np.nonzero((poly > 0) & (d > 0))
    if us.size < min_depth_pixels:
        return position, rotation, False
    z = d[vs, us].astype(np.float64) * depth_scale
    # The marker spans less than its side in depth: pixels farther than that from the median depth
    # (a fingertip's edge, flying pixels) lie on something else, and would pull the SVD fit's
    # normal towards the viewing ray, beyond what the refit in fit_plane can recover.
    near = np.abs(z - np.median(z)) <= length_m
    if near.sum() < min_depth_pixels:
        return position, rotation, False
    us, vs, z = us[near], vs[near], z[near]
    pts = _ray(np.stack([us + x0, vs + y0], axis=1).astype(np.float64), K) * z[:, None]
    c, n = fit_plane(pts)
    if n @ c > 0:  # normal towards the camera (the camera is at the origin)
        n = -n
    rays = _ray(np.vstack([centre, corners]), K)
    denom = rays @ n
    if np.any(np.abs(denom) < 1e-6):
        return position, rotation, False
    hits = rays * ((c @ n) / denom)[:, None]
    p_centre, P = hits[0], hits[1:]
    edges = np.linalg.norm(P - np.roll(P, -1, axis=0), axis=1)
    if np.any(np.abs(edges / length_m - 1.0) > 0.3):
        return position, rotation, False
    x_axis = (P[1] - P[0]) + (P[2] - P[3])
    x_axis -= (x_axis @ n) * n
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(n, x_axis)
    return p_centre, np.stack([x_axis, y_axis, n], axis=1), True


def detect_fingertips(
    rgb: np.ndarray,
    depth: np.ndarray | None,
    intrinsics: np.ndarray,
    depth_scale: float | None,
    config: MarkerConfig = MarkerConfig(),
    detector: cv2.aruco.ArucoDetector | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One frame: ``poses [F,7]`` (F = len(config.finger_ids)) and ``seen [F]``; unseen rows are
    0."""
    detector = detector or config.detector()
    K = check_intrinsics(intrinsics)
    found = detect_markers(rgb, detector)
    F = len(config.finger_ids)
    poses = np.zeros((F, 7), np.float64)
    seen = np.zeros(F, bool)
    use_depth = config.refine_with_depth and depth is not None
    if use_depth:
        depth = np.asarray(depth)
        if depth.shape[:2] != np.asarray(rgb).shape[:2]:
            raise ValueError(
                f"color {np.asarray(rgb).shape[:2]} and depth {depth.shape} differ in size; "
                f"the plane refinement needs depth aligned to color"
            )
        if not depth_scale or depth_scale <= 0:
            raise ValueError(
                f"depth_scale must be the metres per depth unit (> 0), got {depth_scale!r}"
            )
    for f, marker_id in enumerate(config.finger_ids):
        corners = found.get(int(marker_id))
        if corners is None:
            continue
        p, R = pnp_pose(corners, K, config.marker_length_m)
        if use_depth:
            p, R, _ = refine_with_depth(
                corners,
                p,
                R,
                depth,
                K,
                depth_scale,
                config.marker_length_m,
                config.min_depth_pixels,
            )
        poses[f, :3] = p
        poses[f, 3:] = rotation_to_quaternion(R)
        seen[f] = True
    return poses, seen


def fingertip_poses(
    rgb_frames: Iterable[np.ndarray],
    depth_frames: Iterable[np.ndarray] | None,
    intrinsics: np.ndarray,
    depth_scale: float | None,
    config: MarkerConfig = MarkerConfig(),
    on_missing: str = "raise",
    progress: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Fingertip marker poses over a sequence, gaps filled (Section 4.3.1).

    Returns ``poses [T,F,7]`` float32 (position m + quaternion w,x,y,z; F = 3 fingers by default)
    and ``valid [T,F]`` (where the marker was actually seen). Missing frames: position linearly
    interpolated, orientation the last one seen, ends held
    (:func:`~deformjax.perception.gaps.fill_gaps`). A finger whose marker is never seen raises
    ``ValueError`` naming it (``on_missing="raise"``) or
    gets position 0 and the identity quaternion with ``valid`` False (``on_missing="zeros"``)."""
    from deformjax.perception.gaps import fill_gaps

    detector = config.detector()
    rgb_iter = iter(rgb_frames)
    depth_iter = iter(depth_frames) if depth_frames is not None else None
    poses, seen = [], []
    if progress:
        from tqdm import tqdm

        rgb_iter = tqdm(rgb_iter, desc="markers", unit="frame")
    for t, rgb in enumerate(rgb_iter):
        depth = next(depth_iter, None) if depth_iter is not None else None
        if depth_iter is not None and depth is None:
            raise ValueError(
                f"depth_frames ran out at frame {t}: give one depth frame per color frame"
            )
        p, s = detect_fingertips(rgb, depth, intrinsics, depth_scale, config, detector)
        poses.append(p)
        seen.append(s)
    if not poses:
        raise ValueError("rgb_frames is empty: no frames to detect markers in")
    poses, seen = np.stack(poses), np.stack(seen)
    names = [
        f"{FINGER_NAMES[f] if f < 3 else f'finger {f + 1}'} (marker id {i})"
        for f, i in enumerate(config.finger_ids)
    ]
    return fill_gaps(poses, seen, names=names, on_missing=on_missing).astype(np.float32), seen


def rotation_angle_deg(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """Angle (degrees) of the rotation between two ``(w,x,y,z)`` quaternions (``[...,4]``)."""
    dot = np.abs(np.sum(np.asarray(q_a, np.float64) * np.asarray(q_b, np.float64), axis=-1))
    return np.degrees(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)))

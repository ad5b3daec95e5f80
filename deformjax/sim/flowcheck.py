"""Optical flow on rendered frames, scored against the material's projected motion.

The synthetic world knows where every surface particle goes, so the image motion that optical
flow should find is known at each visible particle: its projection in frame t+1 minus its
projection in frame t. :func:`flow_errors` runs OpenCV's Farneback flow (the method the
flow-guided tracking uses) between consecutive frames on the object's bounding box and compares
it there. A particle is scored when it is visible in both frames: it projects inside the object
mask eroded by 3 px (no silhouette pixels, where flow mixes object and background) and the depth
reading there is within 3 mm of the particle's own depth (not hidden by a finger or by the
object's own dent wall). Frame pairs where the median scored particle moves less than
``min_motion_px`` are skipped (a frame pair with no motion scores any flow well).
"""

from __future__ import annotations

import numpy as np

FARNEBACK = dict(pyr_scale=0.5, levels=3, winsize=15, iterations=3, poly_n=5, poly_sigma=1.2)
VISIBLE_DEPTH_M = 0.003
ERODE_PX = 3
BOX_MARGIN_PX = 20


def _project(points: np.ndarray, k: np.ndarray) -> np.ndarray:
    return points[:, :2] / points[:, 2:] * [k[0, 0], k[1, 1]] + [k[0, 2], k[1, 2]]


def flow_errors(
    rgb: np.ndarray,
    depth: np.ndarray,
    object_mask: np.ndarray,
    particles: np.ndarray,
    intrinsics: np.ndarray,
    depth_scale: float,
    min_motion_px: float = 0.3,
) -> tuple[np.ndarray, np.ndarray]:
    """Farneback flow error (px) at the visible particles of consecutive frame pairs.

    rgb [T, H, W, 3] uint8, depth [T, H, W] uint16 (``depth_scale`` m per unit), object_mask
    [T, H, W] bool, particles [T, P, 3] (camera frame, m: pass the surface particles),
    intrinsics [3, 3]. Returns (errors [N], true motions [N]) in px, over all scored particles
    of all kept frame pairs (empty when none is kept).
    """
    import cv2

    t_len, h, w = object_mask.shape
    kernel = np.ones((2 * ERODE_PX + 1, 2 * ERODE_PX + 1), np.uint8)
    errors, motions = [], []
    for t in range(t_len - 1):
        uv = [_project(particles[t + i], intrinsics) for i in (0, 1)]
        ok = np.ones(len(uv[0]), bool)
        for i in (0, 1):
            px = np.round(uv[i]).astype(int)
            ok &= (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
            px = np.clip(px, 0, [w - 1, h - 1])
            inner = cv2.erode(object_mask[t + i].astype(np.uint8), kernel) > 0
            reading = depth[t + i][px[:, 1], px[:, 0]] * depth_scale
            ok &= inner[px[:, 1], px[:, 0]]
            ok &= np.abs(reading - particles[t + i][:, 2]) < VISIBLE_DEPTH_M
        motion = np.linalg.norm(uv[1] - uv[0], axis=1)
        if ok.sum() < 10 or np.median(motion[ok]) < min_motion_px:
            continue
        ys, xs = np.nonzero(object_mask[t])
        x0, y0 = max(xs.min() - BOX_MARGIN_PX, 0), max(ys.min() - BOX_MARGIN_PX, 0)
        x1, y1 = min(xs.max() + BOX_MARGIN_PX + 1, w), min(ys.max() + BOX_MARGIN_PX + 1, h)
        gray = [cv2.cvtColor(rgb[t + i], cv2.COLOR_RGB2GRAY)[y0:y1, x0:x1] for i in (0, 1)]
        flow = cv2.calcOpticalFlowFarneback(gray[0], gray[1], None, flags=0, **FARNEBACK)
        mx = (uv[0][ok, 0] - x0).astype(np.float32)[None]
        my = (uv[0][ok, 1] - y0).astype(np.float32)[None]
        fx = cv2.remap(flow[..., 0], mx, my, cv2.INTER_LINEAR)[0]
        fy = cv2.remap(flow[..., 1], mx, my, cv2.INTER_LINEAR)[0]
        true = uv[1][ok] - uv[0][ok]
        errors.append(np.hypot(fx - true[:, 0], fy - true[:, 1]))
        motions.append(motion[ok])
    if not errors:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(errors), np.concatenate(motions)


def trajectory_flow_errors(traj, min_motion_px: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """:func:`flow_errors` on a rendered :class:`~deformjax.sim.world.Trajectory`, scored at
    its lattice's surface particles."""
    from deformjax.sim.objects import get_spec, surface_particle_mask

    surface = surface_particle_mask(get_spec(traj.object_name).lattice)
    return flow_errors(
        traj.rgb,
        traj.depth,
        traj.object_mask,
        traj.particles[:, surface],
        traj.intrinsics,
        traj.depth_scale,
        min_motion_px,
    )

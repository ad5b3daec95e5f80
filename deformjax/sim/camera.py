"""The overhead RGB-D camera: an SR305-like pinhole at 640x480, OpenCV camera frame.

Intrinsics: fx = fy = 475 px, (cx, cy) = (319.5, 239.5) (the SR305's depth stream at 640x480
has a ~69 x 54 deg field of view, i.e. f ~ 470-476 px), no distortion (the SR305 delivers
rectified depth; color is aligned to depth, so one set of intrinsics serves both). Depth is
``uint16`` in 0.125 mm units (the SR305's depth unit), 0 = no measurement.

Extrinsics: the camera looks straight down at the palm from 0.32 m above it (the thesis moved
its sensor close so the 1.8 cm markers are resolved: a marker here spans ~30 px). World (palm
centre, z up) to camera: x_cam = x_world, y_cam = -y_world, z_cam = 0.32 m - z_world, so the
palm plane is at constant depth 0.32 m and a depth crop separates it from the object.

Clipping: the renderer draws object surface between ``near_m`` (0.05 m) and ``far_m`` (0.6 m);
its z-buffer resolves depth to (far - near) / 2^(31 - ceil(log2 triangles)) (see
:func:`deformjax.sim.raster.rasterize`), so a camera set far away should set ``far_m`` with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WIDTH, HEIGHT = 640, 480
DEPTH_SCALE_M = 0.000125  # metres per depth unit (SR305: 0.125 mm)
# The scene's one white directional light, fixed in the camera frame (from the upper left): the
# renderer's object shading and the fingers' boxes are lit by it.
LIGHT_CAM = np.array([-0.3, -0.45, -1.0]) / np.linalg.norm([-0.3, -0.45, -1.0])


@dataclass(frozen=True)
class Camera:
    fx: float = 475.0
    fy: float = 475.0
    cx: float = 319.5
    cy: float = 239.5
    height_m: float = 0.32  # above the palm surface
    width: int = WIDTH
    height: int = HEIGHT
    near_m: float = 0.05  # the renderer draws object surface with near_m < depth < far_m
    far_m: float = 0.6

    def __post_init__(self):
        if not 0.0 < self.near_m < self.far_m:
            raise ValueError(
                f"Camera near_m={self.near_m}, far_m={self.far_m}: need 0 < near_m < far_m (m)"
            )

    @property
    def intrinsics(self) -> np.ndarray:
        """K [3, 3] (pixels)."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    @property
    def rotation_world_to_camera(self) -> np.ndarray:
        return np.diag([1.0, -1.0, -1.0])

    @property
    def position_world(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.height_m])

    def world_to_camera(self, points_world):
        """Points [..., 3] world frame -> camera frame (m). Works on NumPy and JAX arrays."""
        return (points_world - self.position_world) * np.array([1.0, -1.0, -1.0], np.float32)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points [..., 3] -> pixel coordinates [..., 2] (u right, v down)."""
        z = points_cam[..., 2]
        return np.stack(
            [
                self.fx * points_cam[..., 0] / z + self.cx,
                self.fy * points_cam[..., 1] / z + self.cy,
            ],
            -1,
        )


CAMERA = Camera()

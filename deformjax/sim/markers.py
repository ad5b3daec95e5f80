"""ArUco fingertip markers: DICT_5X5_50 (5x5 bits, 1-bit black border), 1.8 cm, ids 0, 1, 2.

Textures come from ``cv2.aruco.generateImageMarker`` (OpenCV 5's API), so what the renderer
paints is bit-for-bit what ``cv2.aruco.ArucoDetector`` looks for. Marker id ``f`` belongs to
finger ``f + 1`` (finger 3, the fixed one, carries id 2).
"""

from __future__ import annotations

import cv2
import numpy as np

ARUCO_DICTIONARY = cv2.aruco.DICT_5X5_50
MARKER_IDS = (0, 1, 2)
MARKER_SIDE_M = 0.018
MARKER_CELLS = 7  # 5 data bits + 1-bit border on each side


def dictionary():
    return cv2.aruco.getPredefinedDictionary(ARUCO_DICTIONARY)


def marker_textures(cells_px: int = 1) -> np.ndarray:
    """Marker images [3, 7c, 7c] float32 in [0, 1] (1 = white) for ids 0, 1, 2."""
    d = dictionary()
    side = MARKER_CELLS * cells_px
    return np.stack(
        [
            cv2.aruco.generateImageMarker(d, i, side, borderBits=1).astype(np.float32) / 255.0
            for i in MARKER_IDS
        ]
    )


def detector() -> cv2.aruco.ArucoDetector:
    """An ArucoDetector for the fingertip dictionary with subpixel corner refinement."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(dictionary(), params)


def object_points(side_m: float = MARKER_SIDE_M) -> np.ndarray:
    """Marker corners [4, 3] in the marker frame, in ArUco's order (for SOLVEPNP_IPPE_SQUARE)."""
    h = side_m / 2
    return np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], np.float32)

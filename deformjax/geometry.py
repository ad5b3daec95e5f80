"""Rotations as unit quaternions ``(w, x, y, z)``: the one converter the project uses.

Fingertip poses (``[..., 7]`` = position + quaternion) are written by the synthetic world
(:mod:`deformjax.sim.world`) and by marker detection (:mod:`deformjax.perception.markers`), and
read by the dynamics' contact nodes; both writers go through these two functions, so a pose means
the same thing wherever it comes from. SciPy's :class:`~scipy.spatial.transform.Rotation` does the
conversion (it stores ``x, y, z, w``; here the scalar comes first, as in ROS' geometry_msgs and
the thesis' pose vectors). Of the two quaternions of a rotation, the one with ``w >= 0`` is
returned, so equal rotations give equal arrays.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` -> unit quaternions ``[..., 4]`` (w, x, y, z), w >= 0."""
    r = np.asarray(rotation, np.float64)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"rotation has shape {r.shape}; expected [..., 3, 3] matrices")
    q = Rotation.from_matrix(r.reshape(-1, 3, 3)).as_quat().reshape(*r.shape[:-2], 4)
    q = np.concatenate([q[..., 3:], q[..., :3]], axis=-1)
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_rotation(quaternion: np.ndarray) -> np.ndarray:
    """Quaternions ``[..., 4]`` (w, x, y, z; normalised) -> rotation matrices ``[..., 3, 3]``."""
    q = np.asarray(quaternion, np.float64)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternion has shape {q.shape}; expected [..., 4] (w, x, y, z)")
    xyzw = np.concatenate([q[..., 1:], q[..., :1]], axis=-1).reshape(-1, 4)
    return Rotation.from_quat(xyzw).as_matrix().reshape(*q.shape[:-1], 3, 3)

"""Small synthetic trajectory files for command tests (shared by several test modules)."""

from pathlib import Path

import numpy as np


def cloud_only_trajectory(path: Path, object_name: str = "small_sponge", T: int = 3, N: int = 64):
    """A synthetic trajectory of ``object_name`` saved without images: only its stored surface
    cloud (a Gaussian blob 0.45 m in front of the camera), resting fingertips, no contact."""
    from deformjax import sim

    rng = np.random.default_rng(0)
    cloud = rng.normal([0.0, 0.0, 0.45], 0.02, (T, N, 3)).astype(np.float32)
    tips = np.zeros((T, 3, 7), np.float32)
    tips[..., 3] = 1.0
    traj = sim.Trajectory(
        object_name=object_name,
        seed=0,
        dt=1 / 30,
        depth_scale=0.001,
        intrinsics=np.eye(3),
        particles=cloud,
        fingertips=tips,
        contact=np.zeros((T, 3), bool),
        joints=np.zeros((T, 4), np.float32),
        frame_ids=np.arange(T, dtype=np.int32),
        cloud=cloud,
        cloud_mask=np.ones((T, N), bool),
    )
    return sim.save_trajectory(path, traj, previews=0)

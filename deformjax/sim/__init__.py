"""The synthetic manipulation world (thesis Sections 3.2 and 4.3, simulated).

Soft bodies (the five objects of Table 3.1) resting on the palm of a simplified BH8-280 hand,
squeezed and released along Section 3.2.2 trajectories, seen by an SR305-like overhead RGB-D
camera, with ArUco fingertip markers and full ground truth. Files:

* :mod:`~deformjax.sim.objects`  -- the objects (particle lattices) and their materials.
* :mod:`~deformjax.sim.softbody` -- the XPBD + shape-matching solver (JAX, ``lax.scan``).
* :mod:`~deformjax.sim.hand`     -- hand kinematics, marker poses, trajectory generation.
* :mod:`~deformjax.sim.camera`   -- intrinsics and the world-to-camera transform.
* :mod:`~deformjax.sim.markers`  -- ArUco marker textures and the matching detector.
* :mod:`~deformjax.sim.texture`  -- surface textures fixed to the material (texture atlas).
* :mod:`~deformjax.sim.render`   -- the z-buffered RGB-D renderer, lighting and sensor noise.
* :mod:`~deformjax.sim.raster`   -- the object mesh's z-buffer (sub-tiled triangle raster).
* :mod:`~deformjax.sim.fingers`  -- the finger boxes and their markers, ray-cast into the frame.
* :mod:`~deformjax.sim.flowcheck` -- optical flow on rendered frames scored against the particles.
* :mod:`~deformjax.sim.world`    -- ``simulate`` / ``stream`` and the :class:`Trajectory` record.
* :mod:`~deformjax.sim.store`    -- ``save_trajectory`` / ``load_trajectory`` (npz).
"""

from deformjax.sim.objects import OBJECTS, SPECS, get_spec
from deformjax.sim.store import load_trajectory, save_trajectory
from deformjax.sim.world import Trajectory, scene_metadata, simulate, stream

__all__ = [
    "OBJECTS",
    "SPECS",
    "get_spec",
    "Trajectory",
    "simulate",
    "stream",
    "scene_metadata",
    "save_trajectory",
    "load_trajectory",
]

"""deformjax: measure and learn the shape deformation of objects squeezed by a robot hand.

The package follows the data's path (see ``../shared/DESIGN.md`` in the project):

* :mod:`deformjax.sim`         -- the synthetic manipulation world (soft bodies, hand, RGB-D
  renderer).
* :mod:`deformjax.perception`  -- RGB-D frames to object point clouds and fingertip poses (OpenCV).
* :mod:`deformjax.io`          -- readers for synthetic data, ROS bags, image folders and video.
* :mod:`deformjax.gng`         -- GNG, C-GNG and BC-GNG over fixed-capacity masked arrays (thesis
  Ch. 3).
* :mod:`deformjax.dynamics`    -- graph state, Interaction Network and PropNet (thesis Ch. 4).
* :mod:`deformjax.pipeline`    -- ``deformjax reproduce``: every stage wired together, with caching.

Subpackages are imported on demand (``from deformjax import gng``) so that importing the package
itself stays cheap.
"""

__version__ = "0.1.0"

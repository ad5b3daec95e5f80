"""GNG, C-GNG and BC-GNG (thesis Chapter 3, Algorithms 1-5) over fixed-capacity masked arrays.

Where each piece lives (one idea per file):

* ``config``   -- :class:`Config`, every setting, ``Config.thesis(method)`` (Section 3.3; the
  per-method and per-object values follow ``method`` and ``object_name``);
* ``state``    -- :class:`GNGState` / :class:`GNGInfo` pytrees and the two-node start (Alg. 1 line
  1);
* ``nearest``  -- the two nearest nodes of every point (the hot path) and ``quantization_error``
  (Eq. 3.1);
* ``online``   -- Algorithm 2 per sample, GNG (Alg. 1) and C-GNG (Alg. 4, Eq. 3.2-3.4);
* ``growing``  -- GROWING (Alg. 3) and batched GROWING;
* ``batch``    -- BC-GNG (Alg. 5, Eq. 3.5-3.7) through optax, and the batched-GROWING loop;
* ``guided``   -- beyond the thesis: :class:`Prediction` (predicted positions and normals) and
  what a trusted node keeps of ADAPTATION's correction (its part along a normal, or none);
* ``api``      -- ``fit``, ``step``, ``track``, ``drop_edges`` and their input checks;
* ``shapes``   -- a built-in squeezed-cuboid sequence with material ground truth;
* ``plot``     -- ``plot_graph_sequence`` (PNG).

Usage::

    from deformjax import gng
    cfg = gng.Config.thesis("bcgng")
    state, info = gng.fit(points, mask, cfg, jax.random.key(0))
    states, infos = gng.track(frames, masks, cfg, jax.random.key(0))
"""

from .api import drop_edges, fit, step, track
from .config import Config
from .guided import Prediction
from .nearest import nearest_two, quantization_error
from .state import GNGInfo, GNGState, empty_state

__all__ = [
    "Config",
    "drop_edges",
    "GNGInfo",
    "GNGState",
    "Prediction",
    "empty_state",
    "fit",
    "step",
    "track",
    "nearest_two",
    "quantization_error",
]

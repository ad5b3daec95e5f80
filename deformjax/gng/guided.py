"""Beyond the thesis: a continual frame guided by predicted node positions and surface normals.

A flow-guided frame moves the nodes to ``Prediction.positions`` before ADAPTATION (Alg. 4/5 from
line 6, unchanged). For a node whose predicted position is trusted (its material's motion was
measured), ``Prediction.normals`` says what the frame keeps of ADAPTATION's correction of it:
its component along the given normal of the surface it lies on (ADAPTATION corrects the shape,
a node off the new surface goes back onto it, but not the slide along the surface), or, for a
zero normal, none of it (the node stays where predicted; what
:class:`~deformjax.perception.flow.FlowPredictor` passes for 3-D graphs by default, whose
prediction already reads the new surface's depth). A BC-GNG iteration pulls every node towards
the centroid of its Voronoi cell (Eq. 3.5), which moves a node along the surface by as much as
across it, whatever the material did; the tangential position is what the prediction measured.

Departure worth knowing: the projection applies to the frame's whole correction, after the
ADAPTATION loop, not to each iteration. The loop itself (its winners, edges, QE test and
stopping) is the method's, on every node, so nodes whose motion was not measured (covered by a
finger) are corrected as the thesis corrects them. Projecting each iteration's update instead
leaves the QE above QE_max for longer, the loop then runs more iterations, and the nodes left
free take the whole cloud's pull (``docs/flow_tracking.md``). The returned graph's QE is
measured again after the projection, so ``info.qe`` and ``info.converged`` describe the graph
returned (it may exceed QE_max a little where the material stretched).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class Prediction(NamedTuple):
    """Where a continual frame's nodes go before ADAPTATION, and what ADAPTATION may change.

    Attributes:
      positions: ``[M, D]`` predicted node positions (rows of free slots ignored; a non-finite
        row leaves its node where it was).
      normals: ``[M, D]`` or ``None``: the surface normal at each node whose predicted position
        is trusted (any non-zero length; it is normalised); that node keeps only the
        component of ADAPTATION's correction along it. A zero row keeps none of the
        correction (the node stays where predicted). A NaN row (or ``None``): the node keeps
        all of ADAPTATION's correction (the thesis' update).
    """

    positions: Any
    normals: Any = None


def keep_normal_correction(
    adapted: jax.Array, predicted: jax.Array, normals: jax.Array, moved: jax.Array
) -> jax.Array:
    """``adapted [M, D]`` with each node of ``moved [M]`` that has a finite normal (``normals
    [M, D]``) put back at ``predicted [M, D]`` plus the component of its correction ``adapted -
    predicted`` along the normal (none of it for a zero normal); every other node as adapted."""
    finite = jnp.all(jnp.isfinite(normals), axis=-1)
    n = jnp.where(finite[:, None], normals, 0.0)
    length = jnp.sqrt(jnp.sum(n * n, axis=-1))
    has = moved & finite
    unit = n / jnp.where(length > 0, length, 1.0)[:, None]
    correction = adapted - predicted
    along = jnp.sum(correction * unit, axis=-1, keepdims=True) * unit
    return jnp.where(has[:, None], predicted + along, adapted)

"""The two nearest nodes of every point (Alg. 2 step I, batched) and the quantization error (Eq.
3.1).

This is the hot path of BC-GNG and of every QE evaluation, so it is written for XLA on CPU:

* Distances are direct differences ``sum_d (w_md - x_dn)^2`` (no ``|x|^2 - 2 x.w + |w|^2``
  expansion, whose cancellation costs precision near QE_max = 5 mm), computed node by node in a
  ``fori_loop`` over the slots up to the last active one, on the transposed points ``[D, N]``, so
  each step is one vectorised pass over N points and nothing of size ``[N, M]`` is materialised.
* The running top-2 is kept as *packed keys*: the float32 bits of a non-negative squared distance
  order like int32, so ``(bits & ~(2^b - 1)) | node_index`` (b = bits for M indices) gives min and
  argmin in one integer ``minimum``; the second nearest is ``min(m2, max(m1, k))``: on CPU one
  such pass is faster than two ``argmin`` passes over an ``[N, M]`` matrix and than the exact
  (value, index) top-2 loop (``experiments/bench_nearest.py`` times the three).
* Departure: packing drops the b lowest mantissa bits of d^2, so two nodes whose squared distances
  differ by less than ~2^(b-23) relative (1.5e-5 for M=128) tie and the lower index wins. The
  returned distance of the winner is recomputed exactly. ``exact=True`` runs the exact
  (value, index) loop instead, with ``np.argmin``'s first-index tie rule.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

_BIG = jnp.iinfo(jnp.int32).max


class Winners(NamedTuple):
    """s1, s2 [N] i32: closest and second-closest active node; d1 [N] f32: ||x_s1 - xi|| (exact).

    With a single active node, s2 == s1.
    """

    s1: jax.Array
    s2: jax.Array
    d1: jax.Array


def _active_range(node_mask: jax.Array) -> jax.Array:
    """1 + the highest active slot: the loops below skip the free slots at the end."""
    capacity = node_mask.shape[0]
    return jnp.where(jnp.any(node_mask), capacity - jnp.argmax(node_mask[::-1]), 0)


def _sq_dist_to_node(positions_m: jax.Array, points_t: jax.Array) -> jax.Array:
    return sum((positions_m[d] - points_t[d]) ** 2 for d in range(points_t.shape[0]))


def _packed_top2(points_t, positions, node_mask):
    capacity = positions.shape[0]
    bits = max(1, (capacity - 1).bit_length())
    low = (1 << bits) - 1

    def body(m, carry):
        m1, m2 = carry
        d2 = jnp.minimum(_sq_dist_to_node(positions[m], points_t), 3.0e38)
        key = (jax.lax.bitcast_convert_type(d2, jnp.int32) & ~low) | m
        key = jnp.where(node_mask[m], key, _BIG)
        return jnp.minimum(m1, key), jnp.minimum(m2, jnp.maximum(m1, key))

    init = jnp.full(points_t.shape[1], _BIG, jnp.int32)
    m1, m2 = jax.lax.fori_loop(0, _active_range(node_mask), body, (init, init))
    s1 = m1 & low
    s2 = jnp.where(m2 == _BIG, s1, m2 & low)
    return s1, s2


def _exact_top2(points_t, positions, node_mask):
    def body(m, carry):
        d1, i1, d2, i2 = carry
        k = jnp.where(node_mask[m], _sq_dist_to_node(positions[m], points_t), jnp.inf)
        lt1, lt2 = k < d1, k < d2
        d2n = jnp.where(lt1, d1, jnp.where(lt2, k, d2))
        i2n = jnp.where(lt1, i1, jnp.where(lt2, m, i2))
        return jnp.where(lt1, k, d1), jnp.where(lt1, m, i1), d2n, i2n

    n = points_t.shape[1]
    inf = jnp.full(n, jnp.inf, jnp.float32)
    zero = jnp.zeros(n, jnp.int32)
    _, s1, d2, s2 = jax.lax.fori_loop(0, _active_range(node_mask), body, (inf, zero, inf, zero))
    return s1, jnp.where(jnp.isinf(d2), s1, s2)


def nearest_two(
    points: jax.Array,
    positions: jax.Array,
    node_mask: jax.Array,
    exact: bool = False,
    points_t: jax.Array | None = None,
) -> Winners:
    """Closest and second-closest active node of each of ``points [N, D]`` (Alg. 2 step I).

    Needs at least one active node. Rows of masked points get valid but meaningless winners;
    callers mask them. ``points_t`` may pass ``points.T`` already made (a loop over one frame
    transposes once).
    """
    points_t = points.T if points_t is None else points_t
    top2 = _exact_top2 if exact else _packed_top2
    s1, s2 = top2(points_t, positions, node_mask)
    d1 = jnp.sqrt(sum((positions[:, d][s1] - points_t[d]) ** 2 for d in range(points_t.shape[0])))
    return Winners(s1.astype(jnp.int32), s2.astype(jnp.int32), d1)


def nearest_distance(points: jax.Array, positions: jax.Array, node_mask: jax.Array) -> jax.Array:
    """[N] exact distance from each point to its closest active node (inf if there is none)."""
    points_t = points.T

    def body(m, best):
        d2 = jnp.where(node_mask[m], _sq_dist_to_node(positions[m], points_t), jnp.inf)
        return jnp.minimum(best, d2)

    best = jax.lax.fori_loop(
        0, _active_range(node_mask), body, jnp.full(points.shape[0], jnp.inf, jnp.float32)
    )
    return jnp.sqrt(best)


def masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of ``values`` over ``mask`` (NaN when nothing is valid)."""
    count = jnp.sum(mask)
    total = jnp.sum(jnp.where(mask, values, 0.0))
    return jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan).astype(jnp.float32)


def quantization_error(
    positions: jax.Array, node_mask: jax.Array, points: jax.Array, mask: jax.Array
) -> jax.Array:
    """Eq. 3.1: QE = (1/N) sum over valid points of ||x_s1 - xi||, the mean distance to the closest
    node.

    ``positions [M, D]``, ``node_mask [M]``, ``points [N, D]``, ``mask [N]``; non-finite points
    count as masked. NaN when no point is valid. Works under ``jit``.
    """
    points = jnp.asarray(points, jnp.float32)
    mask = jnp.asarray(mask, bool) & jnp.all(jnp.isfinite(points), axis=-1)
    points = jnp.where(mask[:, None], points, 0.0)
    return masked_mean(
        nearest_distance(points, jnp.asarray(positions, jnp.float32), jnp.asarray(node_mask, bool)),
        mask,
    )

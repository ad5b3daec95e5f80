"""GROWING: Algorithm 3 (one node per call) and batched GROWING (several nodes per call).

``grow_one`` is Algorithm 3 as written: f1 is the active node with the largest error,
f2 its neighbour with the largest error (the removed edge f1-f2 implies they are neighbours), the
new node p sits at their midpoint with error 0 (Alg. 3 II), edges f1-p and f2-p replace f1-f2,
and the errors of f1 and f2 are scaled by alpha (Fritzke's GNG; the thesis' settings list alpha).

``grow_batch`` (beyond the thesis, which names a faster GROWING as its main open problem) applies
the same insertion to the k highest-error nodes at once. k is chosen so that the expected QE gain
covers the excess over QE_max: splitting a node's cell of a surface in two shrinks its mean
distance by about 1 - 1/sqrt(2) (~29 %), so k is the smallest count with
``0.29 * sum(top-k distance sums) >= (QE - QE_max) * N``, capped at ``grow_fraction`` of the
active nodes and at the free slots. This keeps the last iterations fine-grained, so the node
count QE_max asks for is not overshot. Mutual picks (f1=a, f2=b and f1=b, f2=a) insert one node.

Both stop at capacity: they return ``saturated=True`` instead of writing outside the M slots.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .state import GNGState

SPLIT_GAIN = 1.0 - 2.0**-0.5


def grow_one(state: GNGState, alpha: float) -> tuple[GNGState, jax.Array]:
    """Algorithm 3. Returns (state, saturated); saturated means no free slot was left."""
    errors = jnp.where(state.node_mask, state.errors, -jnp.inf)
    f1 = jnp.argmax(errors)
    neighbours = state.adjacency[f1]
    f2 = jnp.argmax(jnp.where(neighbours, state.errors, -jnp.inf))
    free = ~state.node_mask
    p = jnp.argmax(free)
    saturated = ~jnp.any(free)
    do_insert = jnp.any(neighbours) & ~saturated

    def insert(s: GNGState) -> GNGState:
        positions = s.positions.at[p].set(0.5 * (s.positions[f1] + s.positions[f2]))
        errors = s.errors.at[f1].multiply(alpha).at[f2].multiply(alpha).at[p].set(0.0)
        adjacency = (
            s.adjacency.at[f1, f2]
            .set(False)
            .at[f2, f1]
            .set(False)
            .at[f1, p]
            .set(True)
            .at[p, f1]
            .set(True)
            .at[f2, p]
            .set(True)
            .at[p, f2]
            .set(True)
        )
        ages = (
            s.ages.at[f1, f2]
            .set(0)
            .at[f2, f1]
            .set(0)
            .at[f1, p]
            .set(0)
            .at[p, f1]
            .set(0)
            .at[f2, p]
            .set(0)
            .at[p, f2]
            .set(0)
        )
        return s._replace(
            positions=positions,
            errors=errors,
            node_mask=s.node_mask.at[p].set(True),
            adjacency=adjacency,
            ages=ages,
        )

    return jax.lax.cond(do_insert, insert, lambda s: s, state), saturated


def grow_batch(
    state: GNGState,
    distance_sums: jax.Array,
    qe: jax.Array,
    n_valid: jax.Array,
    qe_max: float,
    alpha: float,
    grow_fraction: float,
) -> tuple[GNGState, jax.Array]:
    """Batched GROWING: Algorithm 3 at the k highest-error nodes at once (see the module docstring).

    ``distance_sums [M]``: per node, the sum of distances of the points it won (its share of
    N * QE). Returns (state, saturated).
    """
    capacity = state.node_mask.shape[0]
    active = state.node_mask
    n_active = jnp.sum(active)
    n_free = capacity - n_active
    order = jnp.argsort(jnp.where(active, -state.errors, jnp.inf))  # highest error first
    gain = SPLIT_GAIN * jnp.cumsum(jnp.where(active[order], distance_sums[order], 0.0))
    excess = jnp.maximum(qe - qe_max, 0.0) * n_valid
    k_needed = jnp.where(excess > 0, jnp.sum(gain < excess) + 1, 0)
    k_cap = jnp.maximum(jnp.ceil(grow_fraction * n_active), 1).astype(jnp.int32)
    k = jnp.minimum(jnp.minimum(k_needed, k_cap), n_free)
    saturated = (n_free == 0) & (k_needed > 0)  # growth wants a node but every slot is taken

    rank = jnp.arange(capacity)
    f1 = order
    f2 = jnp.argmax(jnp.where(state.adjacency[f1], state.errors[None, :], -jnp.inf), axis=1)
    picked = (rank < k) & active[f1] & jnp.any(state.adjacency[f1], axis=1)
    rank_of = jnp.zeros(capacity, jnp.int32).at[f1].set(rank)  # node -> its rank
    picked_node = jnp.zeros(capacity, bool).at[f1].set(picked)  # node -> picked as f1
    f2_of_node = jnp.zeros(capacity, jnp.int32).at[f1].set(f2)
    mutual_earlier = picked_node[f2] & (f2_of_node[f2] == f1) & (rank_of[f2] < rank)
    picked = picked & ~mutual_earlier

    free_slots = jnp.argsort(active, stable=True)  # free slots first
    slot = free_slots[jnp.cumsum(picked) - 1]
    p = jnp.where(picked, slot, capacity)  # capacity = dropped
    a = jnp.where(picked, f1, capacity)
    b = jnp.where(picked, f2, capacity)

    positions = state.positions.at[p].set(
        0.5 * (state.positions[f1] + state.positions[f2]), mode="drop"
    )
    scale = jnp.zeros(capacity, bool).at[a].set(True, mode="drop").at[b].set(True, mode="drop")
    errors = jnp.where(scale, alpha * state.errors, state.errors).at[p].set(0.0, mode="drop")
    node_mask = state.node_mask.at[p].set(True, mode="drop")
    adjacency = (
        state.adjacency.at[a, b]
        .set(False, mode="drop")
        .at[b, a]
        .set(False, mode="drop")
        .at[a, p]
        .set(True, mode="drop")
        .at[p, a]
        .set(True, mode="drop")
        .at[b, p]
        .set(True, mode="drop")
        .at[p, b]
        .set(True, mode="drop")
    )
    ages = jnp.where(adjacency, state.ages, 0)
    ages = (
        ages.at[a, p]
        .set(0, mode="drop")
        .at[p, a]
        .set(0, mode="drop")
        .at[b, p]
        .set(0, mode="drop")
        .at[p, b]
        .set(0, mode="drop")
    )
    return state._replace(
        positions=positions, errors=errors, node_mask=node_mask, adjacency=adjacency, ages=ages
    ), saturated

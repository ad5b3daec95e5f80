"""The graph state and per-frame info pytrees, and how a graph starts (Algorithm 1, line 1).

A graph is a fixed-capacity masked pytree: M node slots, of which ``node_mask`` says which hold
a node, and a dense symmetric ``[M, M]`` adjacency/age pair (M is small, 32-256). Functions in
this package take a state and return a new one; nothing is mutated.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class GNGState(NamedTuple):
    """One graph G = (O, R) of thesis Section 3.1.1, in M fixed slots.

    Attributes:
      positions: [M, D] f32, node positions x_i (m for clouds, px for silhouettes).
      errors: [M] f32, spatial errors e_i (Alg. 2 II): accumulated, decayed squared distances in the
        online variants; the last batch's per-node sums of squared distances in the batch ones.
      node_mask: [M] bool, which slots hold a node.
      adjacency: [M, M] bool, symmetric, no self loops, only between active nodes.
      ages: [M, M] i32, edge ages a_k (0 where there is no edge).
      opt_state: the optax state of BC-GNG's position update (re-initialised every frame).
    """

    positions: jax.Array
    errors: jax.Array
    node_mask: jax.Array
    adjacency: jax.Array
    ages: jax.Array
    opt_state: Any


class GNGInfo(NamedTuple):
    """What happened on one frame (fields gain a leading T in ``track``).

    Attributes:
      qe: f32, quantization error (Eq. 3.1) of the returned graph on the frame's valid points
        (NaN on an empty frame).
      iterations: i32, iterations spent (growth + ADAPTATION; see ``Config.max_iters``).
      converged: bool, ``qe <= qe_max``.
      saturated: bool, the graph holds all ``capacity`` nodes and its QE is still above QE_max
        (it would need a node it has no slot for), or, on a frame grown from scratch, growth
        asked for a node when every slot was taken. Set on every such frame; ADAPTATION there
        stops at the update's convergence (``Config.converge_tol``).
      empty: bool, the frame had no valid point (fewer than two for a from-scratch GNG frame);
        the previous graph is returned unchanged.
      n_nodes: i32, active nodes of the returned graph.
    """

    qe: jax.Array
    iterations: jax.Array
    converged: jax.Array
    saturated: jax.Array
    empty: jax.Array
    n_nodes: jax.Array


def empty_state(capacity: int, dim: int, cfg) -> GNGState:
    """A graph with no nodes (all slots free), shaped for ``capacity`` nodes in ``dim`` dims."""
    positions = jnp.zeros((capacity, dim), jnp.float32)
    return GNGState(
        positions=positions,
        errors=jnp.zeros((capacity,), jnp.float32),
        node_mask=jnp.zeros((capacity,), bool),
        adjacency=jnp.zeros((capacity, capacity), bool),
        ages=jnp.zeros((capacity, capacity), jnp.int32),
        opt_state=cfg.optimizer_transform().init(positions),
    )


def init_graph(compact_points: jax.Array, n_valid: jax.Array, key: jax.Array, cfg) -> GNGState:
    """Algorithm 1, line 1: two nodes at two distinct random valid points, one edge of age 0.

    ``compact_points`` holds the valid points first (see ``api.compact``), ``n_valid >= 2`` of them;
    the draw depends only on ``key`` and ``n_valid``, so padding does not change it.
    """
    k0, k1 = jax.random.split(key)
    i0 = jax.random.randint(k0, (), 0, n_valid)
    i1 = (i0 + 1 + jax.random.randint(k1, (), 0, jnp.maximum(n_valid - 1, 1))) % n_valid
    state = empty_state(cfg.capacity, compact_points.shape[1], cfg)
    positions = state.positions.at[0].set(compact_points[i0]).at[1].set(compact_points[i1])
    adjacency = state.adjacency.at[0, 1].set(True).at[1, 0].set(True)
    return state._replace(
        positions=positions, node_mask=state.node_mask.at[:2].set(True), adjacency=adjacency
    )


def reset_optimizer(state: GNGState, cfg) -> GNGState:
    """A fresh optax state for the frame about to be fitted (so schedules restart per frame)."""
    return state._replace(opt_state=cfg.optimizer_transform().init(state.positions))


def n_nodes(state: GNGState) -> jax.Array:
    return jnp.sum(state.node_mask).astype(jnp.int32)

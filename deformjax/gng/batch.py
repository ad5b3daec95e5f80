"""BC-GNG: Algorithm 5 with the batch ADAPTATION of Eq. 3.5-3.7, and the batched GROWING loop.

``batch_update`` is one batch ADAPTATION over the whole frame, from the winners of every point:

* Eq. 3.5, closest contribution: x_i(s1) = (1/N_i) sum_{xi in P_i} w(xi) (xi - x_i), with the
  outlier weight w of Eq. 3.2 multiplying each sample's term (still divided by N_i).
* Eq. 3.6, neighbour contribution: x_i(n) = (1/D_i) sum_j (1/N_j) sum_{xi in P_j} (xi - x_i), the
  outer mean over node i's neighbours j that won samples (D_i = i's degree among them).
* Eq. 3.7: the displacement eps_b x_i(s1) + eps_n x_i(n) is handed to an optax
  ``GradientTransformation`` as the pseudo-gradient ``-displacement``; ``optax.sgd(1.0)`` (the
  default) reproduces Eq. 3.7 exactly, a schedule or another optimizer is one Config field away.
* Edges (Alg. 2 V-VII, batched): every existing edge ages by the winner counts of both its ends
  (N_i + N_j, "an increment of the size of the closest node batch distribution"); every s1-s2 pair
  of this batch then gets an edge of age 0 (created or reset); edges older than a_max go.
  Departure: in the online order a refreshed edge ends the sample at age 1; here at age 0.
* ``errors`` become this batch's per-node sums of squared distances (Alg. 2 II over the batch),
  a fresh measurement each iteration rather than a decayed running sum.

``adapt_bcgng`` repeats it while QE > QE_max (Alg. 5 lines 6-8), and stops early once the update
has converged (nodes move less than ``Config.converge_tol x QE_max`` in an iteration; beyond the
thesis, whose loop never ends when QE_max is out of reach); ``grow_batch_gng`` grows a graph
from two nodes with batch updates plus ``growing.grow_batch`` insertions (``growth="batch"``).
Each loop needs one two-nearest pass per iteration: the winners found to measure the QE of the
graph are the ones the next update uses.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax

from .growing import grow_batch
from .nearest import Winners, masked_mean, nearest_two
from .online import _min_growth_iterations, node_motion, outlier_weight, update_converged
from .state import GNGState, init_graph


def batch_update(
    state: GNGState,
    points: jax.Array,
    mask: jax.Array,
    winners: Winners,
    *,
    eps_b: float,
    eps_n: float,
    max_age: int,
    qe_max: float,
    sigma_m: float,
    remove_isolated: bool,
    inv_two_var: float | None = None,
    tx: optax.GradientTransformation | None,
):
    """One batch ADAPTATION (Eq. 3.5-3.7 and the batched edge rules). Returns (state, distance_sums
    [M]).

    ``tx=None`` adds the displacement directly (used inside batched GROWING).
    """
    capacity, dim = state.positions.shape
    x = state.positions
    s1 = jnp.where(mask, winners.s1, capacity)  # capacity = dropped
    weight = jnp.where(mask, outlier_weight(winners.d1, qe_max, sigma_m, inv_two_var), 0.0)
    d1 = jnp.where(mask, winners.d1, 0.0)
    feats = jnp.concatenate(
        [
            weight[:, None] * points,
            weight[:, None],
            points,
            jnp.ones_like(d1)[:, None],
            d1[:, None],
            (d1 * d1)[:, None],
        ],
        axis=1,
    )
    sums = jax.ops.segment_sum(feats, s1, num_segments=capacity)
    weighted_sum, weight_sum = sums[:, :dim], sums[:, dim]
    point_sum, counts = sums[:, dim + 1 : 2 * dim + 1], sums[:, 2 * dim + 1]
    distance_sums, squared_sums = sums[:, 2 * dim + 2], sums[:, 2 * dim + 3]

    won = counts > 0
    safe_counts = jnp.maximum(counts, 1.0)[:, None]
    closest = jnp.where(
        won[:, None], (weighted_sum - weight_sum[:, None] * x) / safe_counts, 0.0
    )  # Eq. 3.5
    means = point_sum / safe_counts
    linked = (state.adjacency & won[None, :]).astype(jnp.float32)
    degree = jnp.sum(linked, axis=1)
    neighbour_mean = jnp.dot(linked, means, precision=jax.lax.Precision.HIGHEST)
    neighbour = jnp.where(
        (degree > 0)[:, None], neighbour_mean / jnp.maximum(degree, 1.0)[:, None] - x, 0.0
    )  # Eq. 3.6
    displacement = jnp.where(state.node_mask[:, None], eps_b * closest + eps_n * neighbour, 0.0)
    if tx is None:
        positions, opt_state = x + displacement, state.opt_state
    else:  # Eq. 3.7
        updates, opt_state = tx.update(-displacement, state.opt_state, x)
        positions = jnp.where(state.node_mask[:, None], optax.apply_updates(x, updates), x)

    n_won = counts.astype(jnp.int32)
    ages = jnp.where(state.adjacency, state.ages + n_won[:, None] + n_won[None, :], 0)
    pair = jnp.where(
        mask & (winners.s1 != winners.s2), winners.s1 * capacity + winners.s2, capacity * capacity
    )
    pairs = jax.ops.segment_sum(jnp.ones_like(d1), pair, num_segments=capacity * capacity)
    pairs = pairs.reshape(capacity, capacity) > 0
    pairs = pairs | pairs.T
    ages = jnp.where(pairs, 0, ages)
    adjacency = (state.adjacency | pairs) & (ages <= max_age)
    ages = jnp.where(adjacency, ages, 0)
    node_mask, errors = state.node_mask, jnp.where(state.node_mask, squared_sums, 0.0)
    if remove_isolated:
        isolated = node_mask & ~jnp.any(adjacency, axis=1)
        node_mask = node_mask & ~isolated
        errors = jnp.where(isolated, 0.0, errors)
    new = state._replace(
        positions=positions,
        errors=errors,
        node_mask=node_mask,
        adjacency=adjacency,
        ages=ages,
        opt_state=opt_state,
    )
    return new, distance_sums


def _winners(state, points, mask, cfg, points_t=None):
    w = nearest_two(
        points, state.positions, state.node_mask, exact=cfg.exact_winners, points_t=points_t
    )
    return w, masked_mean(w.d1, mask)


AfterUpdate = Callable[[GNGState, GNGState], GNGState]  # (before, after one update) -> state


def adapt_bcgng(state: GNGState, points, mask, cfg, after_update: AfterUpdate | None = None):
    """Algorithm 5, lines 6-8: batch ADAPTATION while QE > QE_max. Returns (state, qe, iterations).

    Also stops once the update has converged (``Config.converge_tol``; see ``node_motion``).
    ``after_update(before, after)``, traced inside the loop, replaces each iteration's updated
    state before its QE and motion are measured (e.g. to keep only part of each update, as
    ``experiments/flow_attribution.py`` measures); None (default): Algorithm 5 as it is.
    """
    tx = cfg.optimizer_transform()

    def cond(c):
        _, _, qe, it, motion = c
        return (it < cfg.min_iters) | (
            (qe > cfg.qe_max) & (it < cfg.max_iters) & ~update_converged(motion, cfg)
        )

    def body(c):
        s0, w, _, it, _ = c
        s, _ = batch_update(
            s0,
            points,
            mask,
            w,
            eps_b=cfg.eps_b,
            eps_n=cfg.eps_n,
            max_age=cfg.max_age,
            qe_max=cfg.qe_max,
            sigma_m=cfg.sigma_m,
            inv_two_var=cfg.outlier_inv_two_var,
            remove_isolated=False,
            tx=tx,
        )
        if after_update is not None:
            s = after_update(s0, s)
        w, qe = _winners(s, points, mask, cfg, points_t)
        return s, w, qe, it + 1, node_motion(s0, s)

    points_t = points.T
    w, qe = _winners(state, points, mask, cfg, points_t)
    init = (state, w, qe, jnp.int32(0), jnp.float32(jnp.inf))
    state, _, qe, it, _ = jax.lax.while_loop(cond, body, init)
    return state, qe, it


def batch_growth_iteration(state, winners, qe, points, mask, n_valid_f, cfg):
    """One batched-GROWING iteration: ``batch_adapt_iters`` batch updates, then ``grow_batch``.

    ``winners``/``qe`` are those of ``state`` on the frame. Returns (state, saturated).
    """
    _, _, max_age = cfg.growth_settings
    for r in range(cfg.batch_adapt_iters):
        if r:
            winners, _ = _winners(state, points, mask, cfg)
        state, distance_sums = batch_update(
            state,
            points,
            mask,
            winners,
            eps_b=cfg.batch_eps_b,
            eps_n=cfg.batch_eps_n,
            max_age=max_age,
            qe_max=cfg.qe_max,
            sigma_m=0.0,
            remove_isolated=True,
            tx=None,
        )
    return grow_batch(state, distance_sums, qe, n_valid_f, cfg.qe_max, cfg.alpha, cfg.grow_fraction)


def grow_batch_gng(points, mask, compact_points, n_valid, key, cfg, max_iters: int):
    """Batched GROWING from two nodes (``growth="batch"``). Returns (state, qe, iterations,
    saturated).

    Each iteration: one batch update with ``batch_eps_b``/``batch_eps_n`` and the GNG edge age
    ``grow_max_age`` (nodes left without edges are removed, as in GNG), then ``grow_batch``.
    """
    state = init_graph(compact_points, n_valid, key, cfg)
    n_valid_f = n_valid.astype(jnp.float32)
    min_grow = _min_growth_iterations(cfg)

    def cond(c):
        _, _, qe, it, sat = c
        return (it < min_grow) | ((qe > cfg.qe_max) & (it < max_iters) & ~sat)

    def body(c):
        s, w, qe, it, sat = c
        s, refused = batch_growth_iteration(s, w, qe, points, mask, n_valid_f, cfg)
        w, qe = _winners(s, points, mask, cfg, points_t)
        return s, w, qe, it + 1, sat | refused

    points_t = points.T
    w, qe = _winners(state, points, mask, cfg, points_t)
    state, _, qe, it, sat = jax.lax.while_loop(
        cond, body, (state, w, qe, jnp.int32(0), jnp.bool_(False))
    )
    return state, qe, it, sat

"""Online GNG and C-GNG: Algorithm 2 (ADAPTATION per sample), Algorithm 1 (GNG), Algorithm 4
(C-GNG).

Organisation:

* ``adapt_sample`` is Algorithm 2 for one sample xi, with the outlier weight of Eq. 3.2-3.4 on the
  closest node's move (``sigma > 0``, C-GNG) and Fritzke's error decay d per sample;
* ``adapt_block`` draws a block of ``lam`` samples and feeds them to ``adapt_sample`` in a
  ``fori_loop``; samples are uniform integers below the number of valid points, indexing the
  valid points compacted to the front, so padding never changes the draws;
* ``grow_gng`` is Algorithm 1 (from scratch, with GROWING every lambda samples) and
  ``adapt_cgng`` Algorithm 4 lines 6-11 (ADAPTATION passes from the previous graph), which also
  stops once a pass moves the nodes less than ``Config.converge_tol x QE_max`` (``node_motion``,
  ``update_converged``; beyond the thesis, whose loop has no end when QE_max is out of reach).

Order inside Algorithm 2, followed literally: positions move (III-IV) with the neighbours the
node had *before* the s1-s2 edge is added or reset (V); then every edge of s1, s1-s2 included,
ages by one (VI), so a refreshed s1-s2 edge has age 1 after the sample; edges older than a_max
go (VII). GNG removes nodes left without edges (VII); the continual variants keep them, because
node ids are the region correspondence after frame 1 (a departure from Alg. 2 VII, documented in
``api``).

Departure from Algorithm 1: QE is evaluated after every GROWING step (every ``lam`` samples), not
after a full pass over the N points, so QE_max and not N / lambda sets the node count. Growth stops
when the capacity is reached (``saturated``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .growing import grow_one
from .nearest import masked_mean, nearest_distance
from .state import GNGState, init_graph


class OnlineParams(NamedTuple):
    """Per-sample settings of Algorithm 2 (plain floats, static under jit; ``qe_max`` and
    ``sigma_m`` traced scalars inside the jitted entry points, ``deformjax.gng.api``)."""

    eps_b: float
    eps_n: float
    max_age: int
    decay: float
    qe_max: float
    sigma_m: float  # kernel sigma in the points' unit; 0 = no outlier weight
    remove_isolated: bool
    inv_two_var: float | None = None  # 1 / (2 sigma_m^2), traced (Config.outlier_inv_two_var)


def outlier_weight(
    distance: jax.Array, qe_max: float, sigma_m: float, inv_two_var: float | None = None
) -> jax.Array:
    """Eq. 3.2-3.3: w = 1 if mu < 0 else exp(-mu^2 / (2 sigma^2)), mu = ||x_s1 - xi|| - QE_max.

    ``inv_two_var``: 1 / (2 sigma^2) when given, a traced scalar computed outside the trace
    (:attr:`~deformjax.gng.config.Config.outlier_inv_two_var`) and multiplied by, as XLA
    computes a division by the constant 2 sigma^2; else the division by ``sigma_m``'s."""
    if not isinstance(sigma_m, jax.core.Tracer) and sigma_m <= 0:  # static: Config.sigma = 0
        return jnp.ones_like(distance)
    mu = distance - qe_max
    if inv_two_var is None:
        return jnp.where(mu < 0, 1.0, jnp.exp(-(mu * mu) / (2.0 * sigma_m * sigma_m)))
    return jnp.where(mu < 0, 1.0, jnp.exp(-(mu * mu) * inv_two_var))


_BIG = jnp.iinfo(jnp.int32).max


def _two_nearest(d2: jax.Array, mask: jax.Array):
    """s1, s2 of one sample from its squared distances [M]: packed keys, as in ``nearest``.

    Two integer minima instead of two argmin passes (fewer passes over the M distances);
    squared distances tying to ~2^(b-23) relative resolve to the lower index. With a single
    active node s2 == s1 (as in ``nearest.nearest_two``), never a free slot.
    """
    capacity = d2.shape[0]
    low = (1 << max(1, (capacity - 1).bit_length())) - 1
    keys = (jax.lax.bitcast_convert_type(jnp.minimum(d2, 3.0e38), jnp.int32) & ~low) | jnp.arange(
        capacity, dtype=jnp.int32
    )
    keys = jnp.where(mask, keys, _BIG)
    k1 = jnp.min(keys)
    k2 = jnp.min(jnp.where(keys == k1, _BIG, keys))
    return k1 & low, jnp.where(k2 == _BIG, k1, k2) & low  # one active node: s2 == s1


def adapt_sample(state: GNGState, xi: jax.Array, p: OnlineParams) -> GNGState:
    """Algorithm 2 for one sample ``xi [D]`` (plus Fritzke's error decay; see the module doc)."""
    x, mask = state.positions, state.node_mask
    diff = xi[None, :] - x
    d2 = jnp.sum(diff * diff, axis=-1)
    s1, s2 = _two_nearest(d2, mask)  # I
    errors = state.errors.at[s1].add(d2[s1])  # II
    weight = outlier_weight(jnp.sqrt(d2[s1]), p.qe_max, p.sigma_m, p.inv_two_var)  # Eq. 3.2
    neighbours = state.adjacency[s1]
    x = x + p.eps_n * diff * neighbours[:, None]  # IV
    x = x.at[s1].add(weight * p.eps_b * diff[s1])  # III / Eq. 3.4
    row = neighbours.at[s2].set(s2 != s1)  # V (no self loop)
    row_age = state.ages[s1].at[s2].set(0)
    row_age = jnp.where(row, row_age + 1, 0)  # VI
    keep = row & (row_age <= p.max_age)  # VII
    row_age = jnp.where(keep, row_age, 0)
    adjacency = state.adjacency.at[s1, :].set(keep).at[:, s1].set(keep)
    ages = state.ages.at[s1, :].set(row_age).at[:, s1].set(row_age)
    if p.remove_isolated:
        isolated = mask & ~jnp.any(adjacency, axis=1)
        mask = mask & ~isolated
        errors = jnp.where(isolated, 0.0, errors)
    return state._replace(
        positions=x, errors=errors * p.decay, node_mask=mask, adjacency=adjacency, ages=ages
    )


def adapt_sequence(
    state: GNGState, samples: jax.Array, n_use: jax.Array, p: OnlineParams
) -> GNGState:
    """Algorithm 2 on ``samples[0], ..., samples[n_use - 1]`` in order."""
    return jax.lax.fori_loop(0, n_use, lambda j, s: adapt_sample(s, samples[j], p), state)


def draw_samples(
    compact_points: jax.Array, n_valid: jax.Array, key: jax.Array, block: int
) -> jax.Array:
    """``block`` samples xi ~ P: uniform indices below ``n_valid`` into the compacted points."""
    return compact_points[jax.random.randint(key, (block,), 0, n_valid)]


def adapt_block(
    state: GNGState,
    compact_points: jax.Array,
    n_valid: jax.Array,
    key: jax.Array,
    n_use: jax.Array,
    block: int,
    p: OnlineParams,
) -> GNGState:
    """Draw ``block`` samples and run Algorithm 2 on the first ``n_use`` of them."""
    return adapt_sequence(state, draw_samples(compact_points, n_valid, key, block), n_use, p)


def node_motion(before: GNGState, after: GNGState) -> jax.Array:
    """Root-mean-square displacement of the active nodes between two states (points' unit)."""
    moved = jnp.sum((after.positions - before.positions) ** 2, axis=-1)
    return jnp.sqrt(masked_mean(moved, after.node_mask & before.node_mask))


def update_converged(motion: jax.Array, cfg) -> jax.Array:
    """True once an ADAPTATION iteration moved the nodes by less than ``converge_tol x qe_max``.

    Beyond the thesis (Alg. 4/5 loop while QE > QE_max, which never ends when the graph cannot
    reach QE_max, e.g. at capacity): further iterations no longer change the graph, so stop.
    """
    if cfg.converge_tol <= 0:
        return jnp.bool_(False)
    return motion < cfg.converge_m


def _qe(state: GNGState, points, mask):
    return masked_mean(nearest_distance(points, state.positions, state.node_mask), mask)


def growth_iteration(state, compact_points, n_valid, key, cfg):
    """One iteration of Algorithm 1: ``lam`` samples of ADAPTATION (GNG settings), then GROWING.

    Returns (state, saturated).
    """
    eps_b, eps_n, max_age = cfg.growth_settings
    p = OnlineParams(eps_b, eps_n, max_age, cfg.decay, cfg.qe_max, 0.0, True)
    state = adapt_block(state, compact_points, n_valid, key, cfg.lam, cfg.lam, p)
    return grow_one(state, cfg.alpha)


def _min_growth_iterations(cfg) -> int:
    """``min_iters`` bounds GNG's per-frame loop (its ADAPTATION is GROWING); the first-frame
    growth of C-GNG/BC-GNG stops as soon as QE <= QE_max, whatever ``min_iters`` asks of their
    ADAPTATION (otherwise a large ``min_iters`` would keep inserting nodes past QE_max)."""
    return cfg.min_iters if cfg.method == "gng" else 1


def grow_gng(points, mask, compact_points, n_valid, key, cfg, max_iters: int):
    """Algorithm 1 (GNG from scratch) with GROWING every ``lam`` samples and QE after each GROWING.

    Returns (state, qe, iterations, saturated); an iteration is one block of ``lam`` samples.
    """
    k_init, k_loop = jax.random.split(key)
    state = init_graph(compact_points, n_valid, k_init, cfg)
    min_grow = _min_growth_iterations(cfg)

    def cond(c):
        _, qe, it, sat = c
        return (it < min_grow) | ((qe > cfg.qe_max) & (it < max_iters) & ~sat)

    def body(c):
        s, _, it, sat = c
        s, refused = growth_iteration(
            s, compact_points, n_valid, jax.random.fold_in(k_loop, it), cfg
        )
        return s, _qe(s, points, mask), it + 1, sat | refused

    init = (state, jnp.float32(jnp.inf), jnp.int32(0), jnp.bool_(False))
    return jax.lax.while_loop(cond, body, init)


def adapt_cgng(state, points, mask, compact_points, n_valid, key, cfg):
    """Algorithm 4, lines 6-11: passes of ``n_valid`` samples from the previous graph while QE >
    QE_max, or until a pass moves the nodes less than ``Config.converge_tol x qe_max`` (RMS).

    Returns (state, qe, iterations). Samples are drawn in blocks of ``lam``; nodes are never
    removed.
    """
    p = OnlineParams(
        cfg.eps_b,
        cfg.eps_n,
        cfg.max_age,
        cfg.decay,
        cfg.qe_max,
        cfg.sigma_m,
        False,
        cfg.outlier_inv_two_var,
    )
    n_blocks = (n_valid + cfg.lam - 1) // cfg.lam

    def one_pass(s, it):
        k_pass = jax.random.fold_in(key, it)

        def block(b, s):
            n_use = jnp.minimum(cfg.lam, n_valid - b * cfg.lam)
            return adapt_block(
                s, compact_points, n_valid, jax.random.fold_in(k_pass, b), n_use, cfg.lam, p
            )

        return jax.lax.fori_loop(0, n_blocks, block, s)

    def cond(c):
        _, qe, it, motion = c
        return (it < cfg.min_iters) | (
            (qe > cfg.qe_max) & (it < cfg.max_iters) & ~update_converged(motion, cfg)
        )

    def body(c):
        s0, _, it, _ = c
        s = one_pass(s0, it)
        return s, _qe(s, points, mask), it + 1, node_motion(s0, s)

    init = (state, _qe(state, points, mask), jnp.int32(0), jnp.float32(jnp.inf))
    state, qe, it, _ = jax.lax.while_loop(cond, body, init)
    return state, qe, it

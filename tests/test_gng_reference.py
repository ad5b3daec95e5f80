"""deformjax.gng's jitted updates against the plain NumPy reference in tests/gng_reference.py.

Same state, same sample order: Algorithm 2 (GNG and C-GNG settings), Algorithm 3, BC-GNG's
Eq. 3.5-3.7 with its edge rules, Eq. 3.1, and the two-nearest search. Shapes are fixed (M=16
slots, N=80 points, D=3) so each jitted function compiles once.
"""

import gng_reference as ref
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from deformjax import gng
from deformjax.gng import batch, growing, nearest, online
from deformjax.gng.state import GNGState

M, N, D = 16, 80, 3
CFG = gng.Config.thesis("bcgng", capacity=M)

_adapt_sequence = jax.jit(online.adapt_sequence, static_argnames="p")
_grow_one = jax.jit(growing.grow_one, static_argnames="alpha")
_nearest_two = jax.jit(nearest.nearest_two, static_argnames="exact")
_qe = jax.jit(gng.quantization_error)
_TX = optax.sgd(1.0)
_batch_update = jax.jit(
    batch.batch_update,
    static_argnames=("eps_b", "eps_n", "max_age", "qe_max", "sigma_m", "remove_isolated", "tx"),
)


def random_state(seed, n_active=10, max_age=35, capacity=M):
    """A graph with n_active nodes in random slots, a ring plus random chords, random ages."""
    rng = np.random.default_rng(seed)
    slots = rng.choice(capacity, n_active, replace=False)
    mask = np.zeros(capacity, bool)
    mask[slots] = True
    adj = np.zeros((capacity, capacity), bool)
    for a, b in zip(slots, np.roll(slots, 1), strict=True):
        adj[a, b] = adj[b, a] = True
    for _ in range(n_active):
        a, b = rng.choice(slots, 2, replace=False)
        adj[a, b] = adj[b, a] = True
    ages = np.triu(rng.integers(0, max_age + 1, (capacity, capacity)), 1)
    ages = np.where(adj, ages + ages.T, 0).astype(np.int32)
    positions = rng.uniform(-0.03, 0.03, (capacity, D)).astype(np.float32)
    errors = np.where(mask, rng.uniform(0, 1e-3, capacity), 0).astype(np.float32)
    return GNGState(
        jnp.asarray(positions),
        jnp.asarray(errors),
        jnp.asarray(mask),
        jnp.asarray(adj),
        jnp.asarray(ages),
        CFG.optimizer_transform().init(jnp.asarray(positions)),
    )


def assert_graph_close(state, expected, atol=1e-6):
    got = ref.to_dict(state)
    np.testing.assert_array_equal(got["node_mask"], expected["node_mask"])
    np.testing.assert_array_equal(got["adjacency"], expected["adjacency"])
    np.testing.assert_array_equal(got["ages"], expected["ages"])
    m = expected["node_mask"]
    np.testing.assert_allclose(got["positions"][m], expected["positions"][m], atol=atol)
    np.testing.assert_allclose(got["errors"], expected["errors"], rtol=1e-4, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("variant", ["gng", "cgng"])
def test_online_adaptation_matches_reference(seed, variant):
    state = random_state(seed, max_age=35 if variant == "gng" else 60)
    rng = np.random.default_rng(100 + seed)
    samples = rng.uniform(-0.035, 0.035, (60, D)).astype(np.float32)
    if variant == "gng":
        p = online.OnlineParams(0.1, 0.005, 35, 0.9995, 0.005, 0.0, True)
    else:  # far samples: the outlier weight; ages near a_max: removal without node loss
        samples[::7] *= 3.0
        p = online.OnlineParams(0.1, 0.005, 60, 0.9995, 0.005, 0.02, False)
    got = _adapt_sequence(state, jnp.asarray(samples), jnp.int32(len(samples)), p)
    g = ref.to_dict(state)
    for xi in samples.astype(np.float64):
        g = ref.adapt_sample(g, xi, *p[:7])  # the settings of Alg. 2 (not inv_two_var, unset)
    assert_graph_close(got, g, atol=2e-6)


def test_online_adaptation_uses_only_the_first_n_use_samples():
    state = random_state(3)
    samples = np.random.default_rng(3).uniform(-0.03, 0.03, (60, D)).astype(np.float32)
    p = online.OnlineParams(0.1, 0.005, 35, 0.9995, 0.005, 0.0, True)
    a = _adapt_sequence(state, jnp.asarray(samples), jnp.int32(20), p)
    b = _adapt_sequence(
        state, jnp.asarray(np.concatenate([samples[:20], samples[:40] * 0 + 9.0])), jnp.int32(20), p
    )
    np.testing.assert_array_equal(np.asarray(a.positions), np.asarray(b.positions))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_growing_matches_reference(seed):
    state = random_state(seed)
    got, saturated = _grow_one(state, alpha=0.5)
    expected, ref_saturated = ref.grow_one(ref.to_dict(state), 0.5)
    assert not bool(saturated) and ref_saturated is False  # free slots left: both insert
    assert_graph_close(got, expected)


def test_growing_at_capacity_saturates_and_changes_nothing():
    state = random_state(4, n_active=M)
    got, saturated = _grow_one(state, alpha=0.5)
    assert bool(saturated)
    assert_graph_close(got, ref.to_dict(state))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("remove_isolated", [False, True])
def test_batch_update_matches_reference(seed, remove_isolated):
    state = random_state(seed, max_age=300)
    rng = np.random.default_rng(200 + seed)
    points = rng.uniform(-0.035, 0.035, (N, D)).astype(np.float32)
    points[::9] *= 2.5  # outliers for the weight of Eq. 3.2
    mask = rng.uniform(size=N) > 0.2
    s1, s2, d1 = ref.nearest_two(
        points.astype(np.float64),
        np.asarray(state.positions, np.float64),
        np.asarray(state.node_mask),
    )
    winners = nearest.Winners(
        jnp.asarray(s1, jnp.int32), jnp.asarray(s2, jnp.int32), jnp.asarray(d1, jnp.float32)
    )
    kw = dict(eps_b=0.4, eps_n=0.01, max_age=300, qe_max=0.005, sigma_m=0.02)
    got, _ = _batch_update(
        state,
        jnp.asarray(points),
        jnp.asarray(mask),
        winners,
        remove_isolated=remove_isolated,
        tx=_TX,
        **kw,
    )
    expected = ref.batch_update(
        ref.to_dict(state),
        points.astype(np.float64),
        mask,
        s1,
        s2,
        d1,
        remove_isolated=remove_isolated,
        **kw,
    )
    assert_graph_close(got, expected, atol=1e-6)


def test_exponential_decay_schedule_scales_the_eq_3_7_step():
    """A named optax schedule: iteration k moves nodes by lr_k times the Eq. 3.7 displacement."""
    cfg = gng.Config.thesis(
        "bcgng",
        capacity=M,
        learning_rate=0.8,
        schedule="exponential_decay",
        schedule_params=(("transition_steps", 1), ("decay_rate", 0.5)),
    )
    tx = cfg.optimizer_transform()
    state = random_state(5)
    state = state._replace(opt_state=tx.init(state.positions))
    points = np.random.default_rng(5).uniform(-0.03, 0.03, (N, D)).astype(np.float32)
    mask = np.ones(N, bool)
    g = ref.to_dict(state)
    for lr in (0.8, 0.4):
        s1, s2, d1 = ref.nearest_two(points.astype(np.float64), g["positions"], g["node_mask"])
        winners = nearest.Winners(
            jnp.asarray(s1, jnp.int32), jnp.asarray(s2, jnp.int32), jnp.asarray(d1, jnp.float32)
        )
        state, _ = batch.batch_update(
            state,
            jnp.asarray(points),
            jnp.asarray(mask),
            winners,
            eps_b=0.4,
            eps_n=0.01,
            max_age=2000,
            qe_max=0.005,
            sigma_m=0.02,
            remove_isolated=False,
            tx=tx,
        )
        g = ref.batch_update(
            g,
            points.astype(np.float64),
            mask,
            s1,
            s2,
            d1,
            0.4,
            0.01,
            2000,
            0.005,
            0.02,
            False,
            step_size=lr,
        )
        np.testing.assert_allclose(np.asarray(state.positions), g["positions"], atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_nearest_two_and_quantization_error(seed):
    state = random_state(seed)
    rng = np.random.default_rng(300 + seed)
    points = rng.uniform(-0.04, 0.04, (N, D)).astype(np.float32)
    positions, node_mask = np.asarray(state.positions, np.float64), np.asarray(state.node_mask)
    s1, s2, d1 = ref.nearest_two(points.astype(np.float64), positions, node_mask)
    exact = _nearest_two(jnp.asarray(points), state.positions, state.node_mask, exact=True)
    # The winners are compared exactly, so this data must have no near-tie that float32 rounding
    # (~1e-7 relative, on any CPU) could swap: the three nearest squared distances of every point
    # differ by far more.
    sq = np.sort(np.where(node_mask, np.sum((points[:, None] - positions[None]) ** 2, -1), np.inf))
    assert ((sq[:, 1:3] - sq[:, 0:2]) / sq[:, 1:3]).min() > 1e-4
    np.testing.assert_array_equal(np.asarray(exact.s1), s1)
    np.testing.assert_array_equal(np.asarray(exact.s2), s2)
    np.testing.assert_allclose(np.asarray(exact.d1), d1, rtol=1e-5)
    # the packed search may only swap nodes whose squared distances tie to ~2^-19 relative
    packed = _nearest_two(jnp.asarray(points), state.positions, state.node_mask, exact=False)
    d = np.linalg.norm(points[:, None].astype(np.float64) - positions[None], axis=-1) ** 2
    rows = np.arange(N)
    for got, want in ((np.asarray(packed.s1), s1), (np.asarray(packed.s2), s2)):
        np.testing.assert_allclose(d[rows, got], d[rows, want], rtol=2e-5)
    assert np.all(node_mask[np.asarray(packed.s1)]) and np.all(
        np.asarray(packed.s1) != np.asarray(packed.s2)
    )
    mask = rng.uniform(size=N) > 0.3
    np.testing.assert_allclose(
        float(_qe(state.positions, state.node_mask, points, mask)),
        ref.quantization_error(positions, node_mask, points, mask),
        rtol=1e-5,
    )


def test_online_adaptation_with_a_single_active_node_adds_no_edge():
    """One active node (e.g. a user's state): s2 is s1, so no self loop and no edge to a free
    slot."""
    state = random_state(6)
    mask = np.zeros(M, bool)
    mask[M - 3] = True
    state = state._replace(
        node_mask=jnp.asarray(mask),
        adjacency=jnp.zeros((M, M), bool),
        ages=jnp.zeros((M, M), jnp.int32),
    )
    samples = np.random.default_rng(6).uniform(-0.03, 0.03, (60, D)).astype(np.float32)
    p = online.OnlineParams(0.1, 0.005, 60, 0.9995, 0.005, 0.02, False)
    got = _adapt_sequence(state, jnp.asarray(samples), jnp.int32(len(samples)), p)
    assert not np.asarray(got.adjacency).any() and not np.asarray(got.ages).any()
    np.testing.assert_array_equal(np.asarray(got.node_mask), mask)
    x = np.asarray(state.positions, np.float64)[M - 3]
    for xi in samples.astype(np.float64):  # Eq. 3.4 only: the node has no neighbours
        x = x + ref.outlier_weight(np.linalg.norm(xi - x), 0.005, 0.02) * 0.1 * (xi - x)
    np.testing.assert_allclose(np.asarray(got.positions)[M - 3], x, atol=2e-6)

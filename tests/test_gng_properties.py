"""Hypothesis properties of deformjax.gng on fixed shapes (values and masks vary, shapes never do).

Every graph: adjacency symmetric, no self loops, edges only between active nodes, ages >= 0 and 0
off the edges; the reported QE equals QE recomputed; padding with masked junk changes nothing.
"""

import gng_reference as ref
import jax
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from test_gng_cases import BCGNG_BATCH, GNG_THESIS, N_PADDED, N, box_cloud, pad_with_junk

from deformjax import gng

seeds = st.integers(0, 2**31 - 1)


def cloud(seed):
    """A box-surface cloud with a random scale, rotation about z, offset and ~30 % masked points."""
    rng = np.random.default_rng(seed)
    points, _ = box_cloud(seed=int(rng.integers(1000)))
    a = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    points = (points * rng.uniform(0.6, 1.2)) @ rot.T + rng.uniform(-0.5, 0.5, 3)
    mask = rng.uniform(size=N) > rng.uniform(0.0, 0.5)
    mask[:2] = True
    return points.astype(np.float32), mask


def assert_valid_graph(state, info, points, mask):
    adj, node_mask, ages = (
        np.asarray(state.adjacency),
        np.asarray(state.node_mask),
        np.asarray(state.ages),
    )
    assert np.array_equal(adj, adj.T)
    assert not adj.diagonal().any()
    assert not adj[~node_mask].any() and not adj[:, ~node_mask].any()
    assert (ages >= 0).all() and (ages[~adj] == 0).all()
    assert int(info.n_nodes) == node_mask.sum() <= node_mask.size
    qe = ref.quantization_error(
        np.asarray(state.positions, np.float64), node_mask, points.astype(np.float64), mask
    )
    np.testing.assert_allclose(float(info.qe), qe, rtol=1e-5)
    assert bool(info.converged) == (float(info.qe) <= BCGNG_BATCH.qe_max)


@settings(max_examples=12)
@given(seeds, seeds)
def test_bcgng_fit_then_step_keeps_a_valid_graph(seed, key_seed):
    points, mask = cloud(seed)
    key = jax.random.key(key_seed)
    state, info = gng.fit(points, mask, BCGNG_BATCH, key)
    assert_valid_graph(state, info, points, mask)
    moved = points * np.float32(0.97) + np.float32(0.002)
    nxt, info2 = gng.step(state, moved, mask, BCGNG_BATCH, jax.random.fold_in(key, 1))
    assert_valid_graph(nxt, info2, moved, mask)
    np.testing.assert_array_equal(np.asarray(nxt.node_mask), np.asarray(state.node_mask))


@settings(max_examples=6)
@given(seeds, seeds)
def test_padding_with_masked_junk_changes_nothing(seed, key_seed):
    points, mask = cloud(seed)
    padded, padded_mask = pad_with_junk(points, mask, N_PADDED, seed)
    key = jax.random.key(key_seed)
    for cfg in (BCGNG_BATCH, GNG_THESIS):  # batch and online (sample draws) variants
        a, info_a = gng.fit(points, mask, cfg, key)
        b, info_b = gng.fit(padded, padded_mask, cfg, key)
        np.testing.assert_array_equal(np.asarray(a.node_mask), np.asarray(b.node_mask))
        np.testing.assert_array_equal(np.asarray(a.adjacency), np.asarray(b.adjacency))
        np.testing.assert_allclose(np.asarray(a.positions), np.asarray(b.positions), atol=1e-6)
        np.testing.assert_allclose(float(info_a.qe), float(info_b.qe), rtol=1e-5)


@settings(max_examples=6)
@given(seeds, st.tuples(*[st.floats(-1.0, 1.0)] * 3))
def test_translating_the_cloud_translates_the_graph(seed, offset):
    points, mask = cloud(seed)
    offset = np.asarray(offset, np.float32)
    key = jax.random.key(seed % 1000)
    a, info_a = gng.fit(points, mask, BCGNG_BATCH, key)
    b, info_b = gng.fit(points + offset, mask, BCGNG_BATCH, key)
    np.testing.assert_array_equal(np.asarray(a.node_mask), np.asarray(b.node_mask))
    m = np.asarray(a.node_mask)
    np.testing.assert_allclose(
        np.asarray(b.positions)[m] - offset, np.asarray(a.positions)[m], atol=5e-5
    )
    np.testing.assert_allclose(float(info_a.qe), float(info_b.qe), rtol=1e-3)

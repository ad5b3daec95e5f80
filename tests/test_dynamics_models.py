"""PropNet / IN (deformjax.dynamics.models) against a plain NumPy reference and graph symmetries."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from deformjax.dynamics import graph as G
from deformjax.dynamics import models

SMALL = models.ModelConfig.small("propnet", propagation_steps=3)
SMALL_CONCAT = models.ModelConfig.small("propnet", propagation_steps=3, factorised=False)
N, E = 14, 30


@pytest.fixture(scope="module")
def params():
    return models.init_params(SMALL, jax.random.key(0))


_apply = jax.jit(lambda p, g: models.apply(SMALL, p, g))
_apply_concat = jax.jit(lambda p, g: models.apply(SMALL_CONCAT, p, g))


def _graph(seed, n=N, e=E):
    rng = np.random.default_rng(seed)
    return G.Graph(
        rng.random((n, 23)).astype(np.float32),
        rng.integers(0, n, e).astype(np.int32),
        rng.integers(0, n, e).astype(np.int32),
        np.ones(n, bool),
        rng.random(e) < 0.8,
    )


def _numpy_propnet(p, g, L):
    """Algorithm 7 in the DPI-Net layout, written out with concatenations and a Python sum."""
    lin = lambda name, x: (
        x @ np.asarray(p[name]["kernel"], np.float64) + np.asarray(p[name]["bias"], np.float64)
    )
    relu = lambda x: np.maximum(x, 0)
    x = np.asarray(g.nodes, np.float64)
    s, r, em = np.asarray(g.senders), np.asarray(g.receivers), np.asarray(g.edge_mask)
    c_o = relu(lin("node_encoder_1", relu(lin("node_encoder_0", x))))
    z = np.concatenate([x[r], x[s]], axis=1)
    for i in range(3):
        z = relu(lin(f"relation_encoder_{i}", z))
    h = np.zeros((x.shape[0], SMALL.effect))
    for _ in range(L):
        e = relu(lin("relation_propagator", np.concatenate([z, h[r], h[s]], axis=1)))
        agg = np.zeros_like(h)
        for k in range(len(s)):
            if em[k]:
                agg[r[k]] += e[k]
        h = relu(lin("node_propagator", np.concatenate([c_o, agg], axis=1)) + h)
    y = relu(lin("decoder_0", h))
    y = relu(lin("decoder_1", y))
    return lin("decoder_2", y)


@pytest.mark.parametrize("kind", ["propnet", "in"])
def test_thesis_models_have_491003_parameters(kind):
    cfg = models.ModelConfig.thesis(kind)
    assert cfg.propagation_steps == (2 if kind == "propnet" else 1)
    assert models.num_params(models.init_params(cfg, jax.random.key(0))) == 491_003


def test_matches_numpy_reference(params):
    g = _graph(0)
    np.testing.assert_allclose(
        np.asarray(_apply(params, g)), _numpy_propnet(params, g, 3), rtol=2e-4, atol=2e-5
    )


@given(st.integers(0, 10_000))
def test_factorised_equals_concatenated_layers(seed):
    p = models.init_params(SMALL, jax.random.key(seed % 7))
    g = _graph(seed)
    np.testing.assert_allclose(
        np.asarray(_apply(p, g)), np.asarray(_apply_concat(p, g)), rtol=1e-4, atol=1e-5
    )


@given(st.integers(0, 10_000))
def test_permuting_nodes_permutes_outputs(params, seed):
    g = _graph(seed)
    perm = np.random.default_rng(seed + 1).permutation(N)
    inv = np.argsort(perm)
    gp = G.Graph(
        g.nodes[perm],
        inv[g.senders].astype(np.int32),
        inv[g.receivers].astype(np.int32),
        g.node_mask[perm],
        g.edge_mask,
    )
    eperm = np.random.default_rng(seed + 2).permutation(E)  # edge order does not matter either
    gp = gp._replace(
        senders=gp.senders[eperm], receivers=gp.receivers[eperm], edge_mask=gp.edge_mask[eperm]
    )
    np.testing.assert_allclose(
        np.asarray(_apply(params, gp)), np.asarray(_apply(params, g))[perm], rtol=1e-4, atol=1e-5
    )


@given(st.integers(0, 10_000))
def test_padding_changes_nothing(params, seed):
    rng = np.random.default_rng(seed)
    n, e = 10, 20  # a real graph of 10 nodes, 20 edges inside the N=14, E=30 padded one
    g = _graph(seed, N, E)
    nodes = g.nodes.copy()
    nodes[n:] = rng.random((N - n, 23))  # garbage in padded rows
    senders, receivers = g.senders.copy(), g.receivers.copy()
    senders[:e] %= n
    receivers[:e] %= n
    edge_mask = np.concatenate([g.edge_mask[:e], np.zeros(E - e, bool)])
    node_mask = np.arange(N) < n
    padded = G.Graph(nodes, senders, receivers, node_mask, edge_mask)
    out = np.asarray(_apply(params, padded))
    ref = _numpy_propnet(
        params, G.Graph(nodes[:n], senders[:e], receivers[:e], node_mask[:n], edge_mask[:e]), 3
    )
    np.testing.assert_allclose(out[:n], ref, rtol=2e-4, atol=2e-5)
    assert np.all(out[n:] == 0)


def test_batch_of_concatenated_graphs_equals_each_graph(params):
    graphs = [_graph(s) for s in range(4)]
    stacked = jax.tree.map(lambda *x: np.stack(x), *graphs)
    out = np.asarray(
        jax.jit(lambda p, g: models.apply(SMALL, p, G.concatenate_graphs(g)))(params, stacked)
    )
    for b, g in enumerate(graphs):
        np.testing.assert_allclose(
            out[b * N : (b + 1) * N], np.asarray(_apply(params, g)), rtol=1e-4, atol=1e-5
        )


def test_in_is_propnet_with_one_step():
    cfg = models.ModelConfig.small("in")
    assert cfg.propagation_steps == 1
    p = models.init_params(cfg, jax.random.key(3))
    g = _graph(5)
    out = np.asarray(jax.jit(lambda p, g: models.apply(cfg, p, g))(p, g))
    np.testing.assert_allclose(out, _numpy_propnet(p, g, 1), rtol=2e-4, atol=2e-5)
    with pytest.raises(ValueError, match="kind"):
        models.ModelConfig.thesis("gcn")


def test_prepared_and_module_forms_agree(params):
    """apply() on params, apply() on prepare()d blocks and the Flax module's own methods run one
    forward (the module's). The four forms are separately compiled XLA programs of the same
    arithmetic, and a compiler may fuse or reorder float32 sums differently between them (and
    between CPUs), so they are compared within a few float32 ulps of the outputs' scale, far below
    any difference a wrong block would make (a swapped or missing block changes outputs at O(1)
    of their scale)."""
    g = _graph(11)
    module = models.PropNet(SMALL)
    a = np.asarray(_apply(params, g))
    b = np.asarray(
        jax.jit(lambda p, g: models.apply(SMALL, models.prepare(SMALL, p), g))(params, g)
    )
    c = np.asarray(jax.jit(lambda p, g: module.apply({"params": p}, g))(params, g))
    w = jax.jit(lambda p: module.apply({"params": p}, method="prepare"))(params)
    assert isinstance(w, models.Prepared)
    d = np.asarray(jax.jit(lambda w, g: module.apply({}, w, g, method="apply_prepared"))(w, g))
    ulps = 8 * np.finfo(np.float32).eps * np.abs(a).max()
    for other in (b, c, d):
        np.testing.assert_allclose(other, a, rtol=0, atol=ulps)
    with pytest.raises(ValueError, match="factorised"):
        models.apply(SMALL_CONCAT, models.prepare(SMALL, params), g)


def test_literal_method_is_the_concatenated_config(params):
    """PropNet.literal on a factorised config's module is what factorised=False runs, and the two
    configurations share one parameter tree (a checkpoint of either loads into the other)."""
    g = _graph(14)
    lit = jax.jit(lambda p, g: models.PropNet(SMALL).apply({"params": p}, g, method="literal"))
    a, b = np.asarray(lit(params, g)), np.asarray(_apply_concat(params, g))
    # two compiled programs of the same arithmetic: within float32 ulps (see the test above)
    np.testing.assert_allclose(a, b, rtol=0, atol=8 * np.finfo(np.float32).eps * np.abs(b).max())
    tree = lambda cfg: jax.tree.map(lambda x: x.shape, models.init_params(cfg, jax.random.key(0)))
    assert tree(SMALL) == tree(SMALL_CONCAT)


def test_factorised_gradient_equals_concatenated_layers(params):
    """The training gradient of the factorised forward (split kernels, merged receiver|sender
    products, masked edges dropped by the segment sum) equals the literal concatenations'."""
    g = _graph(12)
    y = np.random.default_rng(3).normal(size=(N, 3)).astype(np.float32)
    loss = lambda cfg: jax.jit(jax.grad(lambda p: jnp.mean((models.apply(cfg, p, g) - y) ** 2)))
    ga, gb = loss(SMALL)(params), loss(SMALL_CONCAT)(params)
    for a, b in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


def test_dropping_masked_edges_changes_nothing(params):
    """The rollout hands the model graphs with masked contact edges dropped: same output."""
    g = _graph(13)
    keep = np.flatnonzero(g.edge_mask)
    small = G.Graph(g.nodes, g.senders[keep], g.receivers[keep], g.node_mask, g.edge_mask[keep])
    small_apply = jax.jit(lambda p, g: models.apply(SMALL, p, g))
    np.testing.assert_allclose(
        np.asarray(small_apply(params, small)), np.asarray(_apply(params, g)), rtol=1e-5, atol=1e-6
    )


def test_bfloat16_products_agree_with_float32_to_bfloat16_precision(params):
    """matmul_dtype='bfloat16' rounds only the products' operands: outputs within 2 % and gradients
    within 5 % of the float32 model (bfloat16 keeps 8 mantissa bits, ~0.4 % per rounding), and
    not identical (the option takes effect)."""
    bf = dataclasses.replace(SMALL, matmul_dtype="bfloat16")
    g = _graph(14)
    a, b = (
        np.asarray(_apply(params, g)),
        np.asarray(jax.jit(lambda p: models.apply(bf, p, g))(params)),
    )
    assert 0 < np.abs(a - b).max() < 2e-2 * np.abs(a).max()
    y = np.random.default_rng(4).normal(size=(N, 3)).astype(np.float32)
    loss = lambda cfg: jax.jit(jax.grad(lambda p: jnp.mean((models.apply(cfg, p, g) - y) ** 2)))
    ga, gb = loss(SMALL)(params), loss(bf)(params)
    num = sum(
        float(jnp.sum((u - v) ** 2)) for u, v in zip(jax.tree.leaves(ga), jax.tree.leaves(gb))
    )
    den = sum(float(jnp.sum(u**2)) for u in jax.tree.leaves(ga))
    assert np.sqrt(num / den) < 5e-2  # 3.6 % here: bfloat16 rounding through 3 steps and back
    with pytest.raises(ValueError, match="matmul_dtype"):
        models.ModelConfig.small("propnet", matmul_dtype="float16")
    with pytest.raises(ValueError, match="factorised"):
        models.ModelConfig.small("propnet", matmul_dtype="bfloat16", factorised=False)


@pytest.mark.parametrize("rows, inner, out", [(32, 24, 48), (30, 23, 37)])
def test_bfloat16_product_gradients_are_those_of_the_rounded_operands(rows, inner, out):
    """_mm_bf16's backward pads its transposed operands with zeros (so XLA keeps the products in
    bfloat16): both gradients equal the float64 products of the bfloat16-rounded operands, for row
    and column counts that are and are not multiples of the pad (16)."""
    rng = np.random.default_rng(rows)
    x, k, dy = (
        rng.normal(size=s).astype(np.float32) for s in ((rows, inner), (inner, out), (rows, out))
    )
    dx, dk = jax.jit(jax.vjp(models._mm_bf16, x, k)[1])(dy)
    r = lambda a: np.asarray(jnp.asarray(a).astype(jnp.bfloat16).astype(jnp.float32)).astype(
        np.float64
    )  # exact
    np.testing.assert_allclose(np.asarray(dx), r(dy) @ r(k).T, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(dk), r(x).T @ r(dy), rtol=1e-5, atol=1e-5)

"""The relational model's random-walk training noise beyond GNS: the share common to an
object's nodes (``TrainConfig.rigid_noise_share``). The default draws exactly the per-node walk,
a share s gives each node the same std with node-to-node correlation s (against the moments a
NumPy computation expects), a share of 1 moves the object rigidly, the training batch takes it,
and the settings' errors."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deformjax.dynamics import data as D
from deformjax.dynamics import graph as G
from deformjax.dynamics import models, relational
from deformjax.dynamics import relational_samples as RS
from deformjax.dynamics import relational_training as RT
from deformjax.dynamics.train_config import TrainConfig

M = 12
MODEL = models.ModelConfig.small("relational", contact_motion="next")
SIGMA, T0, DRAWS = 2e-3, 15, 2000


@pytest.fixture(scope="module")
def stacked():
    ds = D.build_dataset(
        [D.demo_tracks(seed=s, frames=30, num_nodes=10, capacity=M) for s in range(2)],
        split={"train": [0, 1], "val": [], "test": []},
    )
    view = relational.model_view(G.stack_trajectories(list(ds.trajectories)), MODEL)
    return jax.tree.map(jnp.asarray, view)  # device arrays: indexed by traced frames under jit


@functools.partial(jax.jit, static_argnums=2)
def _sample_all(stacked, keys, share):
    """Samples of frame ``T0`` of trajectory 0, one per key (``share`` None: the call without
    the argument); one compiled function per share for every test."""
    extra = () if share is None else (share,)
    return jax.vmap(
        lambda k: relational.noisy_sample(stacked, 0, T0, k, SIGMA, "velocity", *extra)
    )(keys)


def _draws(stacked, share: float):
    """The noise on the velocity history [DRAWS, N, H+1, D] and on the positions [DRAWS, N, D]
    of ``DRAWS`` samples of frame ``T0``, and the present object nodes."""
    layout = stacked.layout
    H1 = layout.history + 1
    clean, _, _ = relational.noisy_sample(stacked, 0, T0, jax.random.key(0), 0.0, "velocity")
    g, _, _ = _sample_all(stacked, jax.random.split(jax.random.key(3), DRAWS), share)
    delta = np.asarray(g.nodes - clean.nodes, np.float64)
    dv = delta[:, :, layout.velocities].reshape(DRAWS, -1, H1, layout.dim)
    dx = delta[:, :, layout.position]
    present = np.flatnonzero(np.asarray(stacked.node_mask[0, T0, : layout.num_object]))
    return dv, dx, present


def _same_rows(x, axis: int, atol: float):
    """Every node's noise (the nodes along ``axis`` of ``x``) equals the first node's."""
    first = np.take(x, [0], axis=axis)
    np.testing.assert_allclose(x, np.broadcast_to(first, x.shape), atol=atol)


def test_default_is_the_per_node_walk(stacked):
    # the same code path and keys: the default share draws exactly what the call without it does
    keys = jax.random.split(jax.random.key(3), DRAWS)
    a, b = _sample_all(stacked, keys, None), _sample_all(stacked, keys, 0.0)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    c = _sample_all(stacked, keys, 0.5)
    assert not np.allclose(a[0].nodes, c[0].nodes)


@pytest.mark.parametrize("share", [0.0, 0.5])
def test_share_sets_the_correlation_and_keeps_the_std(stacked, share):
    dv, dx, present = _draws(stacked, share)
    H1 = dv.shape[2]
    newest = dv[:, present, 0]  # [DRAWS, nodes, D]: the whole walk, std SIGMA
    # 2000 draws x 10 nodes x 3 axes: a std to ~1 % (3 % leaves room for the shared part, whose
    # 2000 x 3 draws set the std of every node at once)
    np.testing.assert_allclose(newest.std(), SIGMA, rtol=0.03)
    np.testing.assert_allclose(dv[:, present, -1].std(), SIGMA / np.sqrt(H1), rtol=0.03)
    # node-to-node correlation of the newest slot over the draws, per axis, averaged over pairs:
    # each pair's estimate has a standard error of ~1/sqrt(2000) = 0.022, and 45 pairs x 3 axes
    # average it down further; 0.05 is over twice the single estimate's error
    z = (newest - newest.mean(axis=0)) / newest.std(axis=0)
    corr = np.einsum("kid,kjd->ijd", z, z) / DRAWS
    off = ~np.eye(len(present), dtype=bool)
    assert corr[off].mean() == pytest.approx(share, abs=0.05)
    # positions still move by dt times the walk's sum (float32 rounding of ~0.5 m coordinates)
    dt = float(np.asarray(stacked.dt_s)[0])
    np.testing.assert_allclose(dx[:, present], dt * dv[:, present].sum(axis=2), atol=2e-7)
    # the fingertips are observed, never noised
    assert np.all(dv[:, M:] == 0) and np.all(dx[:, M:] == 0)


def test_share_one_is_a_rigid_motion(stacked):
    dv, dx, present = _draws(stacked, 1.0)
    # every present object node gets the same walk (one draw broadcast: exact up to the float32
    # rounding of adding it to each node's own velocity, < 1e-8 m/s at these speeds, and
    # position, ~3e-8 m on 0.5 m coordinates)
    _same_rows(dv[:, present], 1, atol=1e-8)
    _same_rows(dx[:, present], 1, atol=2e-7)
    np.testing.assert_allclose(dv[:, present, 0].std(), SIGMA, rtol=0.05)  # 2000 x 3 draws
    absent = np.setdiff1d(np.arange(M), present)
    assert np.all(dv[:, absent] == 0)


@pytest.mark.slow  # an option off by default: its draws are checked above on noisy_sample
def test_training_samples_take_the_share(stacked):
    # the batch the training step draws (samples_of, which batch_loss and unrolled_loss call):
    # with a share of 1 every sample's present object nodes move together
    ii, tt = jnp.array([0, 1]), jnp.array([T0, T0])
    clean, _, _, _ = RS.samples_of(
        MODEL, 0.0, stacked, ii, tt, jax.random.key(0), RS.Augmentation()
    )
    key, aug = jax.random.key(5), RS.Augmentation()
    g, _, _, _ = RS.samples_of(MODEL, SIGMA, stacked, ii, tt, key, aug, 1.0)
    layout = stacked.layout
    dv = np.asarray(g.nodes - clean.nodes, np.float64)[:, :, layout.velocities]
    for b in range(2):
        present = np.flatnonzero(np.asarray(stacked.node_mask[b, T0, : layout.num_object]))
        _same_rows(dv[b, present], 0, atol=1e-8)
    assert not np.allclose(dv[0, 0], dv[1, 0])  # each sample draws its own rigid walk
    # the compiled training step is keyed on the share (a run with it never reuses one without)
    cfg = TrainConfig(velocity_noise_mps=SIGMA, rigid_noise_share=0.5)
    assert RT._step_key(cfg).rigid_noise_share == 0.5


def test_settings_errors():
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="rigid_noise_share"):
            TrainConfig(velocity_noise_mps=1e-3, rigid_noise_share=bad)
    with pytest.raises(ValueError, match="velocity_noise_mps or velocity_noise_rel"):
        TrainConfig(rigid_noise_share=0.5)
    assert TrainConfig(velocity_noise_rel=0.15, rigid_noise_share=0.5).rigid_noise_share == 0.5
    cfg = TrainConfig(velocity_noise_mps=1e-3, rigid_noise_share=0.5)
    assert "rigid_noise_share" in cfg.refusal("propnet")
    assert cfg.refusal("relational") is None
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg

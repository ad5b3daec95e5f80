"""Training noise on the velocity history (``TrainConfig.velocity_noise_mps``, beyond the thesis),
through the jitted training step the ``train`` loop runs, on a tiny dataset.

One compiled chunk (two optimizer steps of four samples) is shared by every test here; the
checks are the noise's own contract: it touches only the object nodes' velocity history, with the
standard deviation asked for; the step's loss is the loss of exactly those noisy inputs (keys from
seed, epoch and step); the same seed repeats the step bit for bit, another epoch draws other noise.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deformjax.dynamics import data as D
from deformjax.dynamics import models
from deformjax.dynamics.training import (
    TrainConfig,
    _gather,
    _init_optimizer,
    _noisy,
    _step_settings,
    loss_terms,
    make_train_chunk,
)

MODEL = models.ModelConfig.small("propnet")
SIGMA = 0.02  # m/s: the demo's velocities are a few cm/s, so the noise changes the loss clearly
CFG = TrainConfig(batch_size=4, steps_per_call=2, seed=3, velocity_noise_mps=SIGMA)


@pytest.fixture(scope="module")
def setup():
    ds = D.build_dataset(
        [D.demo_tracks(seed=s, frames=24, num_nodes=8, capacity=10) for s in range(3)], seed=0
    )
    idx = ds.indices("train")[:8].reshape(2, 4)  # [steps, batch]
    batches = jax.tree.map(jnp.asarray, _gather(ds, idx, groups=1))  # on device, as in train
    num_object = int(ds.trajectories[0].num_object)
    chunk = make_train_chunk(MODEL, CFG, ds.layout, ds.dt_s)
    params = models.init_params(MODEL, jax.random.key(CFG.seed))
    norm = jax.tree.map(jnp.asarray, ds.normalisation)
    opt_state = _init_optimizer(_step_settings(CFG), params)["opt_state"]

    def run(epoch, first_step=0):
        out = chunk(
            params,
            opt_state,
            jnp.float32(1.0),
            norm,
            batches,
            np.ones(2, bool),
            np.int32(epoch),
            np.int32(first_step),
        )
        return jax.tree.map(np.asarray, out)

    return dict(ds=ds, batches=batches, num_object=num_object, params=params, norm=norm, run=run)


def test_noise_touches_only_the_object_velocity_history_with_the_asked_std(setup):
    ds, num_object = setup["ds"], setup["num_object"]
    graphs = jax.tree.map(lambda a: a[0, 0], setup["batches"].graphs)  # step 0: [B, N, F]
    noisy = _noisy(graphs, jax.random.key(0), SIGMA, ds.layout)
    diff = np.asarray(noisy.nodes, np.float64) - np.asarray(graphs.nodes, np.float64)
    sl = ds.layout.velocities
    inside = np.zeros(diff.shape, bool)
    inside[:, :num_object, sl] = True
    # positions, attributes and fingertip rows: x + 0 is x exactly
    np.testing.assert_array_equal(diff[~inside], 0.0)
    d = diff[inside]
    n = d.size  # 4 samples x 8 object slots x (H + 1) x 3 velocity components
    assert n >= 500
    # the std of a sample std is ~ sigma / sqrt(2n): 6 of those either side; the mean's 6 of its
    # own (sigma / sqrt(n))
    assert abs(d.std() / SIGMA - 1.0) < 6.0 / np.sqrt(2 * n), d.std()
    assert abs(d.mean()) < 6.0 * SIGMA / np.sqrt(n), d.mean()
    # the rest of the graph is the one given
    for name in ("senders", "receivers", "edge_mask", "node_mask"):
        np.testing.assert_array_equal(getattr(noisy, name), getattr(graphs, name))


def test_the_training_step_sees_exactly_the_noisy_inputs(setup):
    """The chunk's first loss is the loss of the inputs noised with the key of (seed, epoch,
    step 0), and differs from the noiseless loss: the noise is in the training path."""
    ds, params, norm = setup["ds"], setup["params"], setup["norm"]
    _, _, losses, _ = setup["run"](epoch=2)
    first = jax.tree.map(lambda a: a[0], setup["batches"])  # step 0: [groups, B, ...]
    key = jax.random.fold_in(jax.random.fold_in(jax.random.key(CFG.seed), 2), 0)
    kw = dict(layout=ds.layout, dt_s=ds.dt_s)
    noisy, _, _ = loss_terms(MODEL, params, norm, first, key=key, noise_mps=SIGMA, **kw)
    clean, _, _ = loss_terms(MODEL, params, norm, first, **kw)
    # one compiled scan against the same arithmetic called eagerly: float32 sums in another
    # order, a few ulps of the loss
    np.testing.assert_allclose(losses[0], float(noisy), rtol=1e-5)
    assert abs(float(noisy) - float(clean)) > 1e-3 * float(clean), (float(noisy), float(clean))
    zero, _, _ = loss_terms(MODEL, params, norm, first, key=key, noise_mps=0.0, **kw)
    assert float(zero) == float(clean)  # zero noise: the noiseless code path itself


def test_same_seed_same_step_another_epoch_other_noise(setup):
    a_params, _, a_losses, _ = setup["run"](epoch=1)
    b_params, _, b_losses, _ = setup["run"](epoch=1)
    c_params, _, c_losses, _ = setup["run"](epoch=4)
    # the same compiled function on the same inputs and keys: bit for bit
    for a, b in zip(jax.tree.leaves(a_params), jax.tree.leaves(b_params), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a_losses, b_losses)
    assert not np.allclose(a_losses, c_losses, rtol=1e-4)
    a_leaves, c_leaves = jax.tree.leaves(a_params), jax.tree.leaves(c_params)
    assert any(not np.allclose(a, c, rtol=1e-5) for a, c in zip(a_leaves, c_leaves, strict=True))

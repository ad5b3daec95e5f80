"""The relational model's training beyond single frames drawn uniformly: the contact-aware draw of
an epoch's windows (``batches.drawn_windows``, ``relational_training.contact_windows``) and the
k-step unrolled loss (``relational_samples.unrolled_loss``) against the rollout machinery."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deformjax import dynamics
from deformjax.dynamics import data as D
from deformjax.dynamics import graph as G
from deformjax.dynamics import models, rollouts, scoring
from deformjax.dynamics import relational_samples as RS
from deformjax.dynamics import relational_training as RT
from deformjax.dynamics.batches import drawn_windows
from deformjax.dynamics.train_config import TrainConfig

M = 12
LOSS = jax.jit(RS.unrolled_loss, static_argnums=(0, 1, 2))  # (model, noise, k) as the step has
# the demo's fingertips come within the thesis' 2.3 cm of the object in part of the frames
MODEL = models.ModelConfig.small("relational", contact_motion="next")


@pytest.fixture(scope="module")
def ds():
    return D.build_dataset(
        [D.demo_tracks(seed=s, frames=30, num_nodes=10, capacity=M) for s in range(4)],
        split={"train": [0, 1], "val": [2], "test": [3]},
    )


def _reference_stream(windows, slots, seed, tag, epochs):
    """Epoch e's draw of one kind, written out: the concatenated permutations, cut in epochs."""
    n = len(windows)
    cycles = math.ceil(epochs * slots / n) + 1
    seq = np.concatenate(
        [np.random.default_rng([seed, tag, c]).permutation(n) for c in range(cycles)]
    )
    return [windows[seq[e * slots : (e + 1) * slots]] for e in range(epochs)]


def test_no_fraction_is_the_plain_permutation():
    flags = np.random.default_rng(0).random(101) < 0.3
    for epoch in (1, 2, 7):
        want = np.random.default_rng([5, epoch]).permutation(101)
        np.testing.assert_array_equal(drawn_windows(flags, None, 5, epoch), want)


@pytest.mark.parametrize("fraction", [0.2, 0.5, 0.9])
def test_draw_has_the_fraction_reaches_every_window_and_matches_a_reference(fraction):
    n = 90
    flags = np.zeros(n, bool)
    flags[np.random.default_rng(1).choice(n, 25, replace=False)] = True  # 25 contact windows
    contact, rest = np.flatnonzero(flags), np.flatnonzero(~flags)
    slots = round(fraction * n)
    epochs = 12
    draws = [drawn_windows(flags, fraction, 3, e) for e in range(1, epochs + 1)]
    ref_c = _reference_stream(contact, slots, 3, 1, epochs)
    ref_r = _reference_stream(rest, n - slots, 3, 2, epochs)
    counts = np.zeros(n, int)
    for e, d in enumerate(draws):
        assert len(d) == n  # the epoch keeps its number of windows (its steps)
        assert flags[d].sum() == slots  # exactly the asked share of contact windows
        # the same multiset as the reference's, in the epoch's shuffled order
        np.testing.assert_array_equal(np.sort(d), np.sort(np.r_[ref_c[e], ref_r[e]]))
        counts += np.bincount(d, minlength=n)
        for kind in (contact, rest):  # a window is drawn once per pass over its kind
            assert counts[kind].max() - counts[kind].min() <= 1
    assert (counts > 0).all()  # over 12 epochs every window was drawn
    np.testing.assert_array_equal(drawn_windows(flags, fraction, 3, 4), draws[3])  # same seed
    assert not np.array_equal(drawn_windows(flags, fraction, 4, 4), draws[3])


def test_draw_edge_cases():
    none = np.zeros(10, bool)
    with pytest.raises(ValueError, match="none of the training windows"):
        drawn_windows(none, 0.5, 0, 1)
    every = np.ones(10, bool)  # no rest windows: every window once
    np.testing.assert_array_equal(np.sort(drawn_windows(every, 0.5, 0, 1)), np.arange(10))
    one = np.zeros(10, bool)
    one[3] = True  # a tiny share still draws one of each kind
    assert drawn_windows(one, 0.01, 0, 1).tolist().count(3) == 1


def test_contact_windows_follow_the_scoring_and_the_models_radius(ds):
    ii, tt = RT._samples(RT._stack(ds, "train", MODEL))
    scored = RT.contact_windows(ds, "train", MODEL, "scoring")
    frames = [scoring.contact_frames(ds.trajectories[i], ds.graph_cfg) for i in ds.split["train"]]
    np.testing.assert_array_equal(scored, [frames[i][t + 1] for i, t in zip(ii, tt)])
    touching = RT.contact_windows(ds, "train", MODEL, "touching")
    radius = MODEL.contact_radius_factor * ds.trajectories[0].layout.contact_radius
    want = []
    for i, t in zip(ii, tt):  # NumPy: a fingertip within the model's radius of a present node
        tr = ds.trajectories[ds.split["train"][i]]
        pos, mask = np.float64(tr.positions[t + 1]), np.asarray(tr.node_mask[t + 1])
        d = np.linalg.norm(pos[M:, None] - pos[None, :M], axis=-1)
        want.append(bool(((d < radius) & mask[None, :M]).any()))
    np.testing.assert_array_equal(touching, want)
    assert 0 < touching.sum() < len(touching)  # the demo's fingertips touch for part of the time


def test_settings_are_checked(tmp_path, ds):
    for bad in (0.0, 1.0, -0.5):
        with pytest.raises(ValueError, match="contact_fraction"):
            TrainConfig(contact_fraction=bad)
    with pytest.raises(ValueError, match="contact_rule"):
        TrainConfig(contact_rule="near")
    with pytest.raises(ValueError, match="multi_step_epochs"):
        TrainConfig(multi_step_epochs=2)  # multi_step is 1
    with pytest.raises(ValueError, match="multi_step_epochs"):
        TrainConfig(epochs=3, multi_step=2, multi_step_epochs=4)
    cfg = TrainConfig(contact_fraction=0.7, contact_rule="touching", multi_step=3)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    old = {k: v for k, v in cfg.to_dict().items() if not k.startswith("contact_")}
    assert TrainConfig.from_dict(old).contact_fraction is None  # a run saved before the fields
    with pytest.raises(ValueError, match="relational model"):
        dynamics.train(
            ds,
            models.ModelConfig.small("propnet"),
            TrainConfig(epochs=1, contact_fraction=0.5),
            tmp_path / "run",
            progress=False,
        )
    assert not (tmp_path / "run").exists()


def _fixed_normalisation(features: int) -> G.Normalisation:
    """A z-score that needs no fitting (its compile): positions by 2 cm, velocities by 3 mm/s."""
    std = np.r_[np.full(3, 0.02), np.full(features - 3, 0.003)].astype(np.float32)
    return G.Normalisation(
        np.zeros(features, np.float32), std, np.zeros(3, np.float32), np.full(3, 3e-3, np.float32)
    )


@pytest.mark.slow  # compiles the unrolled loss and a rollout: ~30 s on the loaded 2 cores
def test_unrolled_loss_is_the_rollouts_position_error(ds):
    """With no noise, the k-step loss in target units is the squared position error of the
    rollout observed at the window's first frame, over dt^2, step by step (the rollout
    machinery as the independent reference); the last window's unroll stops at its one label."""
    trajs = jax.tree.map(jnp.asarray, RT._stack(ds, "train", MODEL))  # as the step gets them
    norm = _fixed_normalisation(trajs.layout.num_features)
    params = models.init_params(MODEL, jax.random.key(0))
    k, T, key = 2, trajs.positions.shape[1], jax.random.key(0)
    ii, tt = np.array([1, 0]), np.array([0, T - 2])  # a window from frame 0, the last window
    _, mse_p, cnt = LOSS(MODEL, 0.0, k, params, norm, trajs, ii, tt, key)
    traj = jax.tree.map(lambda a: a[1], trajs)
    pred, _ = rollouts.rollout_trajectory(rollouts.ModelVelocity(MODEL), (params, norm), traj, 50)
    pos, mask = np.float64(traj.positions[:, :M]), np.asarray(traj.node_mask[:, :M])
    dt = float(traj.dt_s)
    sse, labels = 0.0, 0
    for j in range(1, k + 1):
        lab = mask[0] & mask[j]
        sse += np.sum((np.float64(pred[j]) - pos[j])[lab] ** 2) / dt**2
        labels += 3 * lab.sum()
    last = jax.tree.map(lambda a: a[0], trajs)  # its window T-2 -> T-1: one step, then masked
    v = (np.float64(last.positions[T - 1, :M]) - np.float64(last.positions[T - 2, :M])) / dt
    lab = np.asarray(last.node_mask[T - 2, :M]) & np.asarray(last.node_mask[T - 1, :M])
    labels += 3 * lab.sum()
    g = G.observed_graph(last, T - 2)
    out = models.apply(MODEL, params, G.normalise_graph(norm, g))
    v_pred = np.float64(G.denormalise_targets(norm, out))[:M]
    sse += np.sum((v_pred - v)[lab] ** 2)
    assert int(cnt) == labels
    # float32 positions of ~0.5 m through Eq. 4.2 and a z-score: relative 1e-4 holds on both
    # machines' float32 matmuls
    np.testing.assert_allclose(float(mse_p) * float(cnt), sse, rtol=1e-4)


@pytest.mark.slow  # compiles the single-step and the unrolled training chunks: ~60 s on 2 cores
def test_training_draws_contact_windows_and_unrolls_the_last_epochs(tmp_path, ds):
    cfg = TrainConfig(
        epochs=3,
        batch_size=4,
        velocity_noise_mps=1e-3,
        contact_fraction=0.9,
        contact_rule="touching",
        multi_step=2,
        multi_step_epochs=1,
    )
    res = dynamics.train(ds, MODEL, cfg, tmp_path / "run", progress=False)
    assert [h["multi_step"] for h in res.history] == [1, 1, 2]
    assert all(np.isfinite(h["val_rollout_rmse_m"]) for h in res.history)
    model = dynamics.load_model(tmp_path / "run")
    assert model.train_cfg == cfg  # the resolved settings are saved beside the checkpoints

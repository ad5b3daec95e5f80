"""Rest calibration of the relational model's rollouts (``ModelConfig.rest_calibration``,
``rollouts.RestCalibrated``): a still object stays still, the bias against a graph built here
without contact edges, the three rollout functions agree, the option's validation and old
configurations.

The model is an untrained small relational model (random weights): its velocity on a still
object is far from zero, so a calibration that did not reach the rollout would show."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deformjax.dynamics import data as D
from deformjax.dynamics import graph as G
from deformjax.dynamics import models, relational, rollouts

CFG = G.GraphConfig()
M, T = 12, 30
PLAIN = models.ModelConfig.small("relational", rest_displacement=True)
CAL = dataclasses.replace(PLAIN, rest_calibration=True)
# float32 positions of about 0.45 m (ulp 3e-8 m) moved by velocities that cancel up to the
# summation order of two graphs (the rollout's compacted contact candidates, the rest graph's
# masked ones): a still object may move by a few ulps over the run, not by a learned bias.
STILL_ATOL_M = 1e-6


def _norm(F):
    return G.Normalisation(
        np.zeros(F, np.float32), np.r_[np.full(3, 0.02), np.full(F - 3, 0.003)].astype(np.float32),
        np.zeros(3, np.float32), np.full(3, 0.003, np.float32),
    )  # fmt: skip


def _view(tracks):
    traj = G.trajectory_from_tracks(tracks, CFG, object_edge_capacity_=60)
    return relational.model_view(traj, PLAIN)


@pytest.fixture(scope="module")
def moving():
    """A press: the demo's fingertips squeeze the box."""
    return _view(D.demo_tracks(seed=3, frames=T, num_nodes=10, capacity=M, noise_m=2e-4))


@pytest.fixture(scope="module")
def still():
    """The same box held at its frame-0 place in every frame, the fingertips 1 m away."""
    tr = D.demo_tracks(seed=3, frames=T, num_nodes=10, capacity=M, noise_m=2e-4)
    tr = dataclasses.replace(
        tr,
        positions=np.repeat(tr.positions[:1], T, axis=0),
        adjacency=np.repeat(tr.adjacency[:1], T, axis=0),
        node_mask=np.repeat(tr.node_mask[:1], T, axis=0),
        fingertips=tr.fingertips + np.float32(1.0),
    )
    return _view(tr)


@pytest.fixture(scope="module")
def args(moving):
    params = models.init_params(PLAIN, jax.random.key(11))
    return params, _norm(moving.layout.num_features)


def test_a_still_object_stays_still_only_when_calibrated(still, args):
    plain, _ = rollouts.rollout_trajectory(rollouts.ModelVelocity(PLAIN), args, still, T)
    cal, _ = rollouts.rollout_trajectory(rollouts.ModelVelocity(CAL), args, still, T)
    frame0 = np.asarray(still.positions[0, :M])
    present = np.asarray(still.node_mask[0, :M])
    drift_plain = np.abs(np.asarray(plain)[:, present] - frame0[present]).max()
    drift_cal = np.abs(np.asarray(cal)[:, present] - frame0[present]).max()
    assert drift_plain > 1e-4  # the untrained model moves a still object (by centimetres here)
    assert drift_cal < STILL_ATOL_M


def test_rest_bias_is_the_model_on_frame_0_without_contacts_or_history(moving, args):
    """Against a graph assembled here from its parts: frame 0's present object nodes, every
    velocity zero, the object edges only (the contact candidates left out, not masked)."""
    params, norm = args
    lay = moving.layout
    N = moving.positions.shape[1]
    mask = np.asarray(moving.node_mask[0]) & (np.arange(N) < lay.num_object)
    pos = np.asarray(moving.positions[0])
    hist = np.zeros((N, lay.history + 1, lay.dim), np.float32)
    g = G.Graph(
        nodes=G.node_features(jnp.asarray(pos), jnp.asarray(hist), lay.num_object),
        senders=moving.object_senders[0],
        receivers=moving.object_receivers[0],
        node_mask=jnp.asarray(mask),
        edge_mask=moving.object_edge_mask[0],
        rest_offsets=jnp.zeros_like(jnp.asarray(pos)),
    )
    pred = models.apply(PLAIN, params, G.normalise_graph(norm, g))
    want = np.where(mask[:, None], np.asarray(G.denormalise_targets(norm, pred)), 0.0)
    got = np.asarray(rollouts.rest_bias(rollouts.ModelVelocity(PLAIN), args, moving))
    assert np.abs(want).max() > 1e-4  # a bias to subtract
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-8)  # float32, two edge layouts


def test_the_bias_ignores_the_fingertips_and_the_history_of_frame_0(moving, args):
    vel = rollouts.ModelVelocity(PLAIN)
    pos = np.array(moving.positions)
    pos[0, M:] = pos[0, :3]  # every fingertip on a node: in contact
    pushed = moving.replace(positions=pos, velocities=np.asarray(moving.velocities) + 0.01)
    np.testing.assert_array_equal(
        np.asarray(rollouts.rest_bias(vel, args, pushed)),
        np.asarray(rollouts.rest_bias(vel, args, moving)),
    )


def test_the_calibrated_rollout_subtracts_the_bias_in_every_step(moving, args):
    """The flag's rollout is the plain model's with the bias subtracted by hand
    (``RestCalibrated`` given the bias), on a press, free-running and with a period."""
    vel = rollouts.ModelVelocity(PLAIN)
    bias = rollouts.rest_bias(vel, args, moving)
    for period in (T, 7):
        want, _ = rollouts.rollout_trajectory(
            rollouts.RestCalibrated(vel), (args, bias), moving, period
        )
        got, _ = rollouts.rollout_trajectory(rollouts.ModelVelocity(CAL), args, moving, period)
        # the bias computed eagerly (want) or inside the jitted rollout (got): float32 rounding
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=STILL_ATOL_M)
        plain, _ = rollouts.rollout_trajectory(vel, args, moving, period)
        assert np.abs(np.asarray(plain) - np.asarray(got)).max() > 1e-4


@pytest.mark.slow  # two more compiled rollouts (rollout_many, the loop's step)
def test_rollout_many_and_the_loop_calibrate_each_trajectory_with_its_own_bias(moving, still, args):
    vel = rollouts.ModelVelocity(CAL)
    stacked = jax.tree.map(lambda a, b: jnp.stack([a, b]), moving, still)
    stacked = stacked.replace(layout=moving.layout)
    many, _ = rollouts.rollout_many(vel, args, stacked, T)
    for b, traj in enumerate((moving, still)):
        one, _ = rollouts.rollout_trajectory(vel, args, traj, T)
        # float32: the concatenated graph of rollout_many sums in another order
        np.testing.assert_allclose(np.asarray(many[b]), np.asarray(one), atol=1e-6)
    loop, _ = rollouts.rollout_loop(vel, args, moving, T)
    one, _ = rollouts.rollout_trajectory(vel, args, moving, T)
    np.testing.assert_allclose(np.asarray(loop), np.asarray(one), atol=1e-6)


def test_in_and_propnet_refuse_it_and_old_configurations_read_as_off():
    for kind in ("in", "propnet"):
        with pytest.raises(ValueError, match="rest_calibration"):
            models.ModelConfig.small(kind, rest_calibration=True)
    old = CAL.to_dict()
    del old["rest_calibration"]
    assert models.ModelConfig.from_dict(old).rest_calibration is False
    assert models.ModelConfig.from_dict(CAL.to_dict()) == CAL

"""Rollouts (deformjax.dynamics.rollouts): the cheating-model test, scan == loop, vmap == one by
one.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deformjax.dynamics import data as D
from deformjax.dynamics import graph as G
from deformjax.dynamics import models
from deformjax.dynamics.rollouts import (
    LabelVelocity,
    ModelVelocity,
    default_contact_capacity,
    horizon,
    rollout,
    rollout_loop,
    rollout_many,
    rollout_trajectory,
)

CFG = G.GraphConfig()
MODEL = models.ModelConfig.small("propnet")
M = 12


@pytest.fixture(scope="module")
def trajs():
    return [
        G.trajectory_from_tracks(
            D.demo_tracks(seed=s, frames=40, num_nodes=10, capacity=M, noise_m=2e-4),
            CFG,
            object_edge_capacity_=60,
        )
        for s in range(3)
    ]


@pytest.fixture(scope="module")
def model():
    params = models.init_params(MODEL, jax.random.key(1))
    ds = D.build_dataset(
        [D.demo_tracks(seed=s, frames=40, num_nodes=10, capacity=M) for s in range(3)]
    )
    return params, G.Normalisation(*[jnp.asarray(x) for x in ds.normalisation])


def test_cheating_model_reproduces_integrated_labels(trajs):
    traj = trajs[0]
    pos, rmse = rollout_trajectory(LabelVelocity(), traj.velocities, traj, 1000)
    v = traj.velocities[1:, :M].astype(np.float64)
    expected = traj.positions[0, :M].astype(np.float64) + traj.dt_s * np.cumsum(v, axis=0)
    np.testing.assert_allclose(
        np.asarray(pos[1:]), expected, atol=2e-6
    )  # float32 precision at ~0.45 m
    np.testing.assert_array_equal(np.asarray(pos[0]), traj.positions[0, :M])
    # RMSE is measured against the observed graphs, over the present nodes
    mask = traj.node_mask[:, :M]
    err = np.sqrt(
        (((np.asarray(pos) - traj.positions[:, :M]) ** 2).sum(-1) * mask).sum(1) / mask.sum(1)
    )
    np.testing.assert_allclose(np.asarray(rmse), err, rtol=1e-4, atol=1e-8)


def test_single_step_uses_a_fresh_observation_every_frame(trajs):
    traj = trajs[1]
    pos, _ = rollout_trajectory(LabelVelocity(), traj.velocities, traj, 1)
    expected = traj.positions[:-1, :M] + traj.dt_s * traj.velocities[1:, :M]
    np.testing.assert_allclose(np.asarray(pos[1:]), expected, atol=1e-6)


def test_scan_equals_python_loop_of_single_steps(trajs, model):
    traj = trajs[2]
    period = 16  # free-running stretches and fresh observations (frames 0, 16, 32)
    a = rollout_trajectory(ModelVelocity(MODEL), model, traj, period)
    b = rollout_loop(ModelVelocity(MODEL), model, traj, period)
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(a[1]), np.asarray(b[1]), atol=1e-7)


def test_vmap_over_trajectories_equals_one_at_a_time(trajs, model):
    stacked = G.stack_trajectories(trajs)
    pos, rmse = rollout_many(ModelVelocity(MODEL), model, stacked, 16)
    for i, t in enumerate(trajs):
        p1, r1 = rollout_trajectory(ModelVelocity(MODEL), model, t, 16)
        np.testing.assert_allclose(np.asarray(pos[i]), np.asarray(p1), atol=1e-6)
        np.testing.assert_allclose(np.asarray(rmse[i]), np.asarray(r1), atol=1e-7)


def test_rollout_api_and_horizon(trajs, model):
    params, norm = model
    r = rollout(MODEL, params, norm, trajs[0], T=16, graph_cfg=CFG)
    assert r.positions.shape == (40, M, 3) and r.rmse_m.shape == (40,) and r.rmse_m[0] == 0
    assert r.horizon_frames == horizon(r.rmse_m)
    assert horizon(np.array([0, 1e-4, 2e-3, 5e-4])) == 2 and horizon(np.zeros(5)) is None
    assert horizon(np.array([0, 1e-4, np.nan, np.inf])) == 2  # a blown-up rollout has left 1 mm
    assert r.diverged_frame is None and r.summary()["diverged_frame"] is None
    blown = dataclasses.replace(r, rmse_m=np.concatenate([r.rmse_m[:5], np.full(35, np.nan)]))
    assert blown.diverged_frame == 5
    with pytest.raises(ValueError, match="T"):
        rollout(MODEL, params, norm, trajs[0], T=0)


@pytest.mark.parametrize("capacity", [1, 2])
def test_compacted_contacts_equal_all_candidates(trajs, model, capacity):
    """The model sees at most ``capacity`` active contact candidates (the rest dropped) or, in a
    frame with more, all of them: positions equal those of a rollout that always passes all 3M.
    trajs[2] has frames with 0, 1 and 2 active contacts, so capacity 1 takes both branches."""
    traj = trajs[2]
    full = rollout_trajectory(ModelVelocity(MODEL), model, traj, 16, contact_capacity=3 * M)
    comp = rollout_trajectory(ModelVelocity(MODEL), model, traj, 16, contact_capacity=capacity)
    np.testing.assert_allclose(np.asarray(comp[0]), np.asarray(full[0]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(comp[1]), np.asarray(full[1]), atol=1e-7)
    stacked = G.stack_trajectories(trajs)
    many = rollout_many(ModelVelocity(MODEL), model, stacked, 16, contact_capacity=capacity)
    np.testing.assert_allclose(np.asarray(many[0][2]), np.asarray(full[0]), atol=1e-6)


def test_contact_capacity_defaults():
    assert default_contact_capacity(34) == 16 and default_contact_capacity(12) == 8
    assert default_contact_capacity(100) == 40

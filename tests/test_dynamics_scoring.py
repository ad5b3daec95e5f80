"""Contact / rest scoring (deformjax.dynamics.scoring) against hand-built cases and the rollout's
own RMSE."""

import jax.numpy as jnp
import numpy as np
import pytest

from deformjax.dynamics import data as D
from deformjax.dynamics import graph as G
from deformjax.dynamics import scoring
from deformjax.dynamics.rollouts import rollout_trajectory

CFG = G.GraphConfig()
M = 12


class ZeroVelocity:
    """v = 0 run through the rollout machinery: an independent route to the v = 0 baseline."""

    def __hash__(self):
        return 0

    def __eq__(self, other):
        return isinstance(other, ZeroVelocity)

    def __call__(self, args, graph, t):
        return jnp.zeros_like(graph.nodes[:, :3])


@pytest.fixture(scope="module")
def traj():
    tracks = D.demo_tracks(seed=1, frames=60, num_nodes=10, capacity=M, noise_m=1e-4)
    return G.trajectory_from_tracks(tracks, CFG, object_edge_capacity_=60)


def test_segment_starts_follow_the_rollout():
    np.testing.assert_array_equal(
        scoring.segment_starts(8, 3), [0, 0, 0, 0, 3, 3, 3, 6]
    )  # frame 3 is predicted from frame 0 (it resets the state only for frame 4 on)


@pytest.mark.parametrize("period", [7, 60])
def test_v0_equals_a_zero_velocity_rollout(traj, period):
    pos, rmse = rollout_trajectory(ZeroVelocity(), None, traj, period)
    obs = traj.positions[:, :M]
    still = obs[scoring.segment_starts(len(obs), period)]
    np.testing.assert_allclose(still, pos, atol=1e-7)  # Eq. 4.2 with v = 0 adds exact zeros
    mine = scoring.rmse_per_frame(still, obs, traj.node_mask[:, :M], period)
    np.testing.assert_allclose(mine, rmse, rtol=1e-5, atol=1e-9)  # float64 vs float32 sums


def test_perfect_prediction_has_skill_one_and_full_horizons(traj):
    period = 20
    s = scoring.score_rollouts([traj.positions[:, :M]], [traj], period, CFG)
    for phase in ("contact", "rest"):
        if s[phase]["frames"]:
            assert s[phase]["rmse_m"] == 0.0 and s[phase]["skill"] == 1.0
    # never above 1 mm: each segment counts its full length (20, 20, 19 frames)
    assert s["contact"]["segments"] + s["rest"]["segments"] == 3
    assert s["contact"]["horizon_1mm_frames"] >= 19


def test_v0_prediction_has_skill_zero(traj):
    period = 15
    still = traj.positions[scoring.segment_starts(60, period), :M]
    s = scoring.score_rollouts([still], [traj], period, CFG)
    assert s["contact"]["skill"] == pytest.approx(0.0, abs=1e-12)  # the same arrays both ways
    assert s["contact"]["horizon_1mm_frames"] == s["contact"]["horizon_1mm_frames_v0"]


def test_segment_horizons_by_hand():
    r = np.array([0.0, 0.5, 1.2, 0.1, 0.2, 0.3, np.nan, 0.0]) * 1e-3
    # segments of 3 frames: (1,2,3) leaves at its 2nd frame; (4,5,6) at the NaN; (7) never
    assert scoring.segment_horizons(r, 3) == [(0, 2), (3, 3), (6, 1)]


def test_contact_frames():
    T = 50
    nodes = np.zeros((T, 4, 3), np.float32)
    tips = np.tile(np.array([[0.5, 0, 0], [0, 0.5, 0], [0, 0, 0.5]], np.float32), (T, 1, 1))
    tips[10:20, 0, 0] = 0.01  # fingertip 0 held inside the 2.3 cm sphere of the nodes
    tips[35:, 1, 1] = 0.5 + 0.02 * np.arange(T - 35) / 30  # fingertip 1 moves at 2 cm/s
    pos = np.concatenate([nodes, tips], axis=1)
    tr = G.Trajectory(
        pos, np.zeros_like(pos), np.ones((T, 7), bool), np.zeros((T, 1), np.int32),
        np.zeros((T, 1), np.int32), np.zeros((T, 1), bool), np.float32(1 / 30),
        G.GraphLayout(num_object=4, num_contact=3),
    )  # fmt: skip
    c = scoring.contact_frames(tr, CFG)
    # the 9-frame Savitzky-Golay window sees fingertip 0's jumps in and out 4 frames early/late
    assert c[10:20].all() and not c[:6].any() and not c[25:30].any() and c[39:].all()


def test_material_reference():
    rng = np.random.default_rng(0)
    T, P = 30, 200
    shift = np.linspace(0, 0.01, T)[:, None, None] * np.array([1.0, 0.5, 0.0])  # [T, 1, 3]
    particles = rng.normal(size=(P, 3)) * 0.02 + shift  # the material translates
    on = particles[:, :5]  # nodes sitting on particles, moving with them
    mask = np.ones((T, 5), bool)
    ref = scoring.material_reference(on, mask, particles, period=T, k=1)
    np.testing.assert_allclose(ref, on, atol=1e-12)
    frozen = np.broadcast_to(on[:1], on.shape)  # a tracker whose nodes never move
    ref = scoring.material_reference(frozen, mask, particles, period=10, k=1)
    # each segment's reference starts at the observed node and moves with the material after
    # (a uniform translation: whichever particle is nearest, it moves by the shift)
    np.testing.assert_allclose(ref[11:21], on[0] + shift[11:21] - shift[10], atol=1e-12)
    rmse = scoring.rmse_per_frame(frozen, ref, mask, 10)
    np.testing.assert_allclose(rmse[10], np.linalg.norm(shift[10] - shift[0]), rtol=1e-12)

"""Constraints inside the rollout's step (deformjax.dynamics.constraints, rollouts' ``constrain``):
the hooks against NumPy, a constrained rollout against a NumPy reference loop, and the rollout
without a hook unchanged.

The trajectory is made here: a ring of 2-D contour nodes (pixels) with one pusher coming down
into it. The velocity function is a toy whose velocity depends on the state the rollout hands it
(its newest velocity history and its contact edges), so a constraint that did not reach the next
step's graph would show.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _tracks2d import ball_np, chain_adjacency, pusher_tracks
from hypothesis import given, settings
from hypothesis import strategies as st

from deformjax.dynamics import constraints as K
from deformjax.dynamics import graph as G
from deformjax.dynamics import relational
from deformjax.dynamics.rollouts import rollout_loop, rollout_many, rollout_trajectory
from deformjax.tracks import Tracks

T, M, CAP = 24, 10, 12  # frames, contour nodes, object slots (two absent)
CONTACT_RADIUS = 30.0  # px: the contact edges' reach
BALL = 15.0  # px: the pusher ball's own radius
SINK = np.array([0.0, 10.0])  # px/s: the toy's push downwards (image rows grow down)
GAIN = 0.5  # 1/s: the toy's push away from the pusher along each active contact edge


def ring_press(seed: int) -> Tracks:
    """A ring of M nodes (centre (200, 150), radius 40 px) that never moves, and a pusher that
    comes down from above it into the ring by 55 px: the tracks give the rollout its pusher and
    frame 0; the toy model makes the nodes move."""
    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, M, endpoint=False) + rng.uniform(0, 0.3)
    rest = np.stack([200 + 40 * np.cos(ang), 150 - 40 * np.sin(ang)], axis=1)
    pos = np.zeros((T, CAP, 2), np.float32)
    pos[:, :M] = rest
    pos[:, M:] = 1e3 * rng.uniform(size=(CAP - M, 2))  # absent slots: anything
    mask = np.zeros((T, CAP), bool)
    mask[:, :M] = True
    adj = chain_adjacency(T, CAP, M, closed=True)
    depth = np.linspace(0, 70, T)
    pusher = np.stack([np.full(T, 200 + rng.uniform(-5, 5)), 95 + depth], axis=1)
    return pusher_tracks(pos, mask, adj, pusher, dt=1 / 20, contact_radius=CONTACT_RADIUS)


@dataclasses.dataclass(frozen=True)
class Toy:
    """v(t+1) = 0.5 v(t) + SINK + GAIN sum over the active contact edges c -> i of (x_i - x_c):
    reads the state's newest velocity and its contact edges."""

    def __call__(self, args, graph: G.Graph, t):
        pos, vel, kind = relational.split_features(graph.nodes, 2)
        s, r = graph.senders, graph.receivers
        contact = graph.edge_mask & (kind[s, 1] > 0.5)  # contact node -> object node
        push = jnp.where(contact[:, None], GAIN * (pos[r] - pos[s]), 0.0)
        pushed = jax.ops.segment_sum(push, r, num_segments=pos.shape[0])
        return 0.5 * vel[:, :2] + jnp.asarray(SINK, pos.dtype) + pushed


@dataclasses.dataclass(frozen=True)
class Identity:
    """A constraint that moves nothing."""

    def __call__(self, positions, t, traj):
        return positions


def table_np(x, frame0, mask0):
    out = np.array(x, np.float64)
    out[:, 1] = np.minimum(out[:, 1], frame0[mask0, 1].max())
    return out


def reference_rollout(traj, constrain_np):
    """The toy's free-running rollout as a NumPy loop (float64): contact edges from the
    constrained positions, the constrained step's velocity into the history where a node
    moved."""
    P = np.asarray(traj.positions, np.float64)
    dt = float(traj.dt_s)
    x = P[0, :CAP].copy()
    vn = np.asarray(traj.velocities, np.float64)[0, :CAP]
    out = [x]
    for t in range(T - 1):
        c = P[t, CAP]
        d = x - c
        edge = (np.sum(d * d, axis=1) < CONTACT_RADIUS**2) & np.asarray(traj.node_mask[0, :CAP])
        v = 0.5 * vn + SINK + GAIN * d * edge[:, None]
        free = x + dt * v
        held = constrain_np(free, t + 1)
        vn = np.where(held != free, (held - x) / dt, v)
        x = held
        out.append(x)
    return np.stack(out)


@pytest.fixture(scope="module")
def trajs():
    cfg = G.GraphConfig(contact_radius=CONTACT_RADIUS, history=2)
    return [G.trajectory_from_tracks(ring_press(s), cfg) for s in range(2)]


BOTH = K.Chain((K.OutsidePusher(BALL), K.AboveTable()))
FREE = 10**6  # frames between observations: free-running from frame 0


def both_np(traj):
    P, mask0 = np.asarray(traj.positions, np.float64), np.asarray(traj.node_mask[0, :CAP])
    return lambda x, t: table_np(ball_np(x, P[t, CAP], BALL), P[0, :CAP], mask0)


def test_without_a_hook_the_rollout_is_unchanged(trajs):
    """A hook that moves nothing leaves every position and RMSE bit for bit as the rollout
    without one (the same arithmetic on the same values: exact equality)."""
    traj = trajs[0]
    a = rollout_trajectory(Toy(), None, traj, FREE)
    b = rollout_trajectory(Toy(), None, traj, FREE, constrain=Identity())
    np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b[0]))
    np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))


def test_constrained_rollout_matches_a_numpy_loop(trajs):
    traj = trajs[0]
    pos, _ = rollout_trajectory(Toy(), None, traj, FREE, constrain=BOTH)
    ref = reference_rollout(traj, both_np(traj))
    # float32 against float64 over 23 steps of ~200 px positions (float32 spacing ~1.5e-5 px)
    np.testing.assert_allclose(np.asarray(pos)[:, :M], ref[:, :M], atol=2e-3)
    # the constraint did act: without it the toy leaves nodes in the ball and below the table
    free, _ = rollout_trajectory(Toy(), None, traj, FREE)
    free = np.asarray(free)[:, :M]
    pusher = np.asarray(traj.positions)[:, CAP]
    assert (np.linalg.norm(free - pusher[:, None], axis=-1) < BALL - 1).any()
    assert (free[..., 1] > np.asarray(traj.positions)[0, :M, 1].max() + 1).any()
    held = np.asarray(pos)[:, :M]
    assert (np.linalg.norm(held - pusher[:, None], axis=-1) >= BALL - 1e-3).all()
    assert (held[..., 1] <= np.asarray(traj.positions)[0, :M, 1].max() + 1e-3).all()


def test_the_next_step_sees_the_constrained_state(trajs):
    """Constraining inside the step is not constraining the output: the two differ once a
    constrained node's velocity and contact edges feed the next step."""
    traj = trajs[0]
    inside, _ = rollout_trajectory(Toy(), None, traj, FREE, constrain=BOTH)
    free, _ = rollout_trajectory(Toy(), None, traj, FREE)
    outside = K.on_frames(BOTH, np.asarray(free), traj)
    ref_out = np.stack(
        [np.asarray(free)[0]] + [both_np(traj)(np.asarray(free)[t], t) for t in range(1, T)]
    )
    np.testing.assert_allclose(outside[:, :M], ref_out[:, :M], atol=1e-4)  # float32 rounding
    np.testing.assert_array_equal(outside[0], np.asarray(free)[0])
    assert np.abs(np.asarray(inside)[:, :M] - outside[:, :M]).max() > 1.0


def test_loop_and_many_trajectories_apply_the_same_hook(trajs):
    one = [np.asarray(rollout_trajectory(Toy(), None, tr, FREE, constrain=BOTH)[0]) for tr in trajs]
    loop = np.asarray(rollout_loop(Toy(), None, trajs[1], FREE, constrain=BOTH)[0])
    np.testing.assert_allclose(loop, one[1], atol=1e-4)  # jitted step vs scan: float32 rounding
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *trajs)
    many, _ = rollout_many(Toy(), None, stacked, FREE, constrain=BOTH)
    for b in range(len(trajs)):
        np.testing.assert_allclose(np.asarray(many[b]), one[b], atol=1e-4)


def test_a_fresh_observation_is_not_constrained(trajs):
    """Single-step rollouts (an observation every frame): each predicted frame is constrained,
    and every step starts from the observed frame, so the result is the per-frame hook of the
    observation's one step."""
    traj = trajs[1]
    pos, _ = rollout_trajectory(Toy(), None, traj, 1, constrain=BOTH)
    free, _ = rollout_trajectory(Toy(), None, traj, 1)
    np.testing.assert_allclose(
        np.asarray(pos), K.on_frames(BOTH, np.asarray(free), traj), atol=1e-4
    )


# ------------------------------------------------------------------------------ the hooks


class _Frames:
    """The parts of a trajectory the hooks read: positions [T, N, D] and node_mask [T, N]."""

    def __init__(self, positions, node_mask):
        self.positions, self.node_mask = jnp.asarray(positions), jnp.asarray(node_mask)


def test_above_table_against_numpy():
    rng = np.random.default_rng(0)
    frames = rng.uniform(0, 100, size=(3, 9, 2)).astype(np.float32)
    mask = np.ones((3, 9), bool)
    mask[0, 7:] = False  # absent slots of frame 0 do not set the table
    frames[0, 7:, 1] = 500.0
    x = rng.uniform(0, 150, size=(7, 2)).astype(np.float32)
    got = np.asarray(K.AboveTable()(jnp.asarray(x), 2, _Frames(frames, mask)))
    np.testing.assert_array_equal(got, table_np(x, frames[0, :7], mask[0, :7]).astype(np.float32))
    # sign -1 along axis 0: nothing left of frame 0's leftmost node
    got = np.asarray(K.AboveTable(axis=0, sign=-1.0)(jnp.asarray(x), 2, _Frames(frames, mask)))
    want = x.copy()
    want[:, 0] = np.maximum(x[:, 0], frames[0, :7][mask[0, :7], 0].min())
    np.testing.assert_array_equal(got, want)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(1.0, 40.0))
def test_outside_pusher_against_numpy(seed, radius):
    rng = np.random.default_rng(seed)
    N = 8
    frames = rng.uniform(0, 60, size=(4, N + 1, 2)).astype(np.float32)
    x = rng.uniform(0, 60, size=(N, 2)).astype(np.float32)
    t = int(rng.integers(0, 4))
    hook = K.OutsidePusher(float(radius))
    got = np.asarray(hook(jnp.asarray(x), t, _Frames(frames, np.ones((4, N + 1), bool))))
    centre = frames[t, N].astype(np.float64)
    # float32 positions of tens of px: the projection agrees with float64 to ~1e-4 px
    np.testing.assert_allclose(got, ball_np(x, centre, radius), atol=1e-4)
    dist = np.linalg.norm(x - centre, axis=1)
    np.testing.assert_array_equal(got[dist >= radius], x[dist >= radius])  # untouched: exact
    assert (np.linalg.norm(got - centre, axis=1) >= radius - 1e-4).all()
    again = np.asarray(hook(jnp.asarray(got), t, _Frames(frames, np.ones((4, N + 1), bool))))
    np.testing.assert_allclose(again, got, atol=1e-4)  # a projection: applying it twice is once


def test_a_node_at_the_ball_centre_goes_up():
    frames = np.zeros((1, 2, 2), np.float32)
    frames[0, 1] = (10.0, 20.0)
    got = np.asarray(K.OutsidePusher(5.0)(jnp.asarray(frames[0, 1:]), 0, _Frames(frames, [[1, 1]])))
    np.testing.assert_allclose(got, [[10.0, 15.0]], atol=1e-6)


def test_chain_order_and_empty():
    assert K.chain() is None and K.chain(None, None) is None
    table = K.AboveTable()
    assert K.chain(None, table) is table
    assert K.chain(table, K.OutsidePusher(1.0)) == K.Chain((table, K.OutsidePusher(1.0)))

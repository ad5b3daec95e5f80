"""The pusher's push spread to the graph neighbours (dynamics.constraints.SpreadToNeighbours)
and the prediction without learning (pipeline.real_dynamics.kinematic_rollout), against NumPy
loops on a press made here: a grid of nodes (pixels) with a pusher coming down into its top
row."""

import types

import jax
import numpy as np
import pytest
from _tracks2d import ball_np, pusher_tracks

from deformjax.dynamics import constraints as K
from deformjax.dynamics import graph as G
from deformjax.pipeline.real_dynamics import kinematic_rollout, rollout_constraints
from deformjax.pipeline.real_preset import RealPreset
from deformjax.tracks import Tracks

T, ROWS, COLS, CAP = 8, 3, 6, 20  # frames, grid rows and columns, object slots (two absent)
M = ROWS * COLS
BALL = 15.0  # px: the pusher ball's own radius
SPACING = 12.0  # px between grid neighbours


def grid_press(seed: int) -> Tracks:
    """A grid of ROWS x COLS nodes (top row at y = 100, rows grow downwards) held still, with
    4-neighbour edges, node 7 absent (its edges with it), and a pusher coming down from y = 80
    onto the top row by 4 px a frame; the slots past M are absent."""
    rng = np.random.default_rng(seed)
    yy, xx = np.meshgrid(np.arange(ROWS), np.arange(COLS), indexing="ij")
    rest = np.stack([100 + SPACING * xx.ravel(), 100 + SPACING * yy.ravel()], axis=1)
    rest = rest + rng.uniform(-1, 1, size=rest.shape)
    pos = np.zeros((T, CAP, 2), np.float32)
    pos[:, :M] = rest
    pos[:, M:] = 1e3 * rng.uniform(size=(CAP - M, 2))
    mask = np.zeros((T, CAP), bool)
    mask[:, :M] = True
    mask[:, 7] = False
    adj = np.zeros((T, CAP, CAP), bool)
    for i in range(M):
        r, c = divmod(i, COLS)
        for j in ([i + 1] if c + 1 < COLS else []) + ([i + COLS] if r + 1 < ROWS else []):
            if mask[0, i] and mask[0, j]:
                adj[:, i, j] = adj[:, j, i] = True
    pusher = np.stack([np.full(T, 125.0 + rng.uniform(-2, 2)), 80 + 4.0 * np.arange(T)], axis=1)
    return pusher_tracks(pos, mask, adj, pusher, dt=0.05, contact_radius=2 * BALL, ball_radius=BALL)


def spread_np(x, centre, adjacency, present, passes):
    """The ball, its displacement spread by Jacobi passes of the neighbours' mean (the moved
    nodes held, absent nodes out), the ball again: float64 loops."""
    held = ball_np(x, centre, BALL)
    c = held - x
    moved = np.any(c != 0, axis=1)
    for _ in range(passes):
        new = c.copy()
        for i in range(len(x)):
            if moved[i]:
                continue
            nbrs = [j for j in range(len(x)) if adjacency[j, i] and present[j] and present[i]]
            new[i] = np.mean(c[nbrs], axis=0) if nbrs and present[i] else 0.0
        c = new
    return ball_np(x + c, centre, BALL)


@pytest.fixture(scope="module")
def trajs():
    cfg = G.GraphConfig(contact_radius=2 * BALL, history=2)
    return [G.trajectory_from_tracks(grid_press(s), cfg) for s in range(2)]


@pytest.mark.parametrize("passes", [1, 3])
def test_spread_against_numpy(trajs, passes):
    hook = jax.jit(K.SpreadToNeighbours(K.OutsidePusher(BALL), passes))
    for s, traj in enumerate(trajs):
        tracks = grid_press(s)
        x = np.asarray(traj.positions[0, :CAP], np.float64)
        for t in (4, 7):  # the ball reaches one node, then several
            centre = np.asarray(traj.positions[t, CAP], np.float64)
            got = np.asarray(hook(traj.positions[0, :CAP], t, traj))
            want = spread_np(x, centre, tracks.adjacency[0], tracks.node_mask[0], passes)
            present = tracks.node_mask[0]
            # float32 hook against float64 loops on ~150 px coordinates
            np.testing.assert_allclose(got[present], want[present], atol=1e-3)
            assert np.linalg.norm(got[present] - centre, axis=1).min() >= BALL - 1e-3
            plain = ball_np(x, centre, BALL)
            pushed = ~np.all(plain == x, axis=1)  # the nodes the ball itself moves
            # the push did reach nodes outside the ball
            assert np.abs(got[present & ~pushed] - x[present & ~pushed]).max() > 0.1
            np.testing.assert_allclose(got[7], plain[7], atol=1e-4)  # absent: not dragged


def test_more_passes_reach_farther(trajs):
    """At frame 4 the ball pushes top-row nodes only: one pass moves the first ring around
    them, and the bottom row (two edges down) moves from the second pass on."""
    traj = trajs[0]
    x = np.asarray(traj.positions[0, :CAP])
    bottom = np.arange(2 * COLS, 3 * COLS)
    for passes, moves in ((1, False), (2, True)):
        got = np.asarray(K.SpreadToNeighbours(K.OutsidePusher(BALL), passes)(x, 4, traj))
        assert (np.abs(got[bottom] - x[bottom]).max() > 1e-3) == moves


def test_kinematic_rollout_against_numpy(trajs):
    """Zero velocities: without a constraint every frame is frame 0 (the same values copied:
    exact); with the ball (and its spread) in the step, the nodes are pushed frame after frame
    from where the last frame left them."""
    traj = trajs[1]
    tracks = grid_press(1)
    ds = types.SimpleNamespace(trajectories=[traj], split={"test": [0]})
    still = kinematic_rollout(ds)
    np.testing.assert_array_equal(still, np.repeat(still[:1], T, axis=0))
    np.testing.assert_array_equal(still[0], np.asarray(traj.positions[0, :CAP]))
    for passes in (0, 2):
        preset = RealPreset(pusher_spread=passes, table="off")
        got = kinematic_rollout(ds, rollout_constraints(preset, tracks, "step"))
        x = np.asarray(traj.positions[0, :CAP], np.float64)
        want = [x]
        for t in range(1, T):
            c = np.asarray(tracks.fingertips[t, 0], np.float64)
            x = spread_np(x, c, tracks.adjacency[0], tracks.node_mask[0], passes)
            want.append(x)
        present = tracks.node_mask[0]
        # float32 rollout against float64 loops, 7 steps of ~150 px coordinates
        np.testing.assert_allclose(got[:, present], np.stack(want)[:, present], atol=2e-3)
        assert np.abs(got[-1, present] - got[0, present]).max() > 1.0  # the pusher did dent it


def test_preset_spreads_only_the_ball_in_the_step():
    tracks = grid_press(0)
    assert RealPreset().pusher_spread == 0
    step = rollout_constraints(RealPreset(pusher_spread=2), tracks, "step")
    ball = step.parts[0]
    assert isinstance(ball, K.SpreadToNeighbours) and ball.passes == 2
    assert ball.inner == K.OutsidePusher(BALL)
    out = rollout_constraints(RealPreset(pusher_spread=2), tracks, "output")
    assert out.parts[0] == K.OutsidePusher(BALL)  # the mean's ball is the plain one
    # the ball on the output only: no push inside the step to spread, the plain ball outside
    on_output = RealPreset(pusher_spread=2, pusher_ball="output", table="off")
    assert rollout_constraints(on_output, tracks, "step") is None
    assert rollout_constraints(on_output, tracks, "output") == K.OutsidePusher(BALL)
    with pytest.raises(ValueError, match="whole number of passes"):
        RealPreset(pusher_spread=-1)
    with pytest.raises(ValueError, match="whole number of passes"):
        RealPreset(pusher_spread=1.5)

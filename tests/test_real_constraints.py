"""The real preset's constraints (deformjax.pipeline.real_dynamics: ``RealPreset.table`` /
``pusher_ball``, :func:`rollout_constraints`, :func:`constrained`) against NumPy, on a press made
here."""

import numpy as np
import pytest
from _tracks2d import ball_np, chain_adjacency, pusher_tracks

from deformjax.pipeline.real_dynamics import constrained, pusher_ball_radius, rollout_constraints
from deformjax.pipeline.real_preset import RealPreset
from deformjax.tracks import Tracks

T, M = 6, 5
BALL_PX = 15.0  # the ball's own radius (extra["pusher_radius_px"])
CONTACT_PX = 29.0  # the contact edges' reach: the ball plus 2 QE_max


def press(ball=BALL_PX) -> Tracks:
    """A row of M nodes at y = 100 (tracks' px) and a pusher coming down onto them from y = 80."""
    pos = np.zeros((T, M, 2), np.float32)
    pos[:, :, 0] = 100 + 10 * np.arange(M)
    pos[:, :, 1] = 100
    pusher = np.stack([np.full(T, 120.0), 80 + 4 * np.arange(T)], axis=1)
    adj = chain_adjacency(T, M, M, closed=False)
    mask = np.ones((T, M), bool)
    return pusher_tracks(
        pos, mask, adj, pusher, dt=0.05, contact_radius=CONTACT_PX, ball_radius=ball
    )


def test_constraint_modes_and_their_legacy_spellings():
    assert RealPreset().table == "step" and RealPreset().pusher_ball == "step"
    assert RealPreset(table=False).table == "off"
    assert RealPreset(table=True).table == "output"
    assert RealPreset(table="false", pusher_ball="TRUE").to_dict()["pusher_ball"] == "output"
    assert RealPreset(table="step").table == "step"
    with pytest.raises(ValueError, match=r"RealPreset.pusher_ball must be one of .*'inside'"):
        RealPreset(pusher_ball="inside")


def test_the_ball_is_the_balls_own_radius_not_the_contact_radius():
    tracks = press()
    assert pusher_ball_radius(tracks) == BALL_PX
    hook = rollout_constraints(RealPreset(table="output"), tracks, "step")
    assert hook.radius == BALL_PX  # the ball alone: this table is on the output only
    assert rollout_constraints(RealPreset(table="output"), tracks, "step") == hook
    out = rollout_constraints(RealPreset(table="step", pusher_ball="output"), tracks, "output")
    assert [type(p).__name__ for p in out.parts] == ["OutsidePusher", "AboveTable"]
    with pytest.raises(ValueError, match="pusher_radius_px.*--pusher-radius"):
        pusher_ball_radius(press(ball=None))
    with pytest.raises(ValueError, match="where must be"):
        rollout_constraints(RealPreset(), tracks, "inside")


def test_constrained_output_against_numpy():
    """The rollout's output: the ball pushes the nodes under the pusher out onto it (frames 1..,
    the pusher of the same frame), then the table keeps every node at or above frame 0's row;
    frame 0 is the observation, untouched."""
    tracks = press()
    rng = np.random.default_rng(3)
    pred = np.asarray(tracks.positions, np.float64) + rng.normal(0, 3, size=(T, M, 2))
    pred[0] = tracks.positions[0]
    preset = RealPreset(table="output", pusher_ball="output")
    got = constrained(preset, pred, tracks, CONTACT_PX)
    want = pred.copy()
    for t in range(1, T):
        want[t] = ball_np(pred[t], tracks.fingertips[t, 0], BALL_PX)
        want[t, :, 1] = np.minimum(want[t, :, 1], 100.0)
    np.testing.assert_allclose(got, want, atol=1e-4)  # the hooks run in float32 (~1e-5 px here)
    np.testing.assert_array_equal(got[0], pred[0])
    inside = np.linalg.norm(pred[1:] - tracks.fingertips[1:, :1], axis=-1) < BALL_PX
    assert inside.sum() >= 3  # the pusher does reach into the row: the test has something to do
    # the table alone leaves the ball's nodes where they are
    table = constrained(RealPreset(table="output", pusher_ball="off"), pred, tracks, CONTACT_PX)
    np.testing.assert_allclose(table[..., 0], pred[..., 0], atol=1e-4)
    # "step" constraints are applied again to the output (the ensemble's mean may break them)
    again = constrained(RealPreset(table="step", pusher_ball="step"), pred, tracks, CONTACT_PX)
    np.testing.assert_array_equal(again, got)


def test_constrained_output_of_a_rollout_with_fewer_slots():
    """A rollout holds the dataset's first M' slots (the rest of the track's are unused): the
    hooks then read the track's first M' slots and its pusher."""
    tracks = press()
    pred = np.repeat(np.asarray(tracks.positions, np.float64)[:1, :3], T, axis=0)
    preset = RealPreset(pusher_ball="output", table="off")  # the ball pushes node 2 down
    got = constrained(preset, pred, tracks, CONTACT_PX)
    want = pred.copy()
    for t in range(1, T):
        want[t] = ball_np(pred[t], tracks.fingertips[t, 0], BALL_PX)
    np.testing.assert_allclose(got, want, atol=1e-4)  # float32 hooks
    assert np.abs(got - pred).max() > 1.0  # the pusher reaches node 2 (x = 120)

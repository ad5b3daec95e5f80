"""The pusher's contact constraint and the tolerant snap (deformjax.perception.contact), against
hand-built geometry: a disc, a rod's column and a rectangular mask whose distances are known."""

from typing import NamedTuple

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deformjax.perception.contact import PusherContact, push_out_of_pusher, snap_far_from_mask

# Positions are float64 here end to end; 1e-9 px allows only rounding in hypot / division.
TOL_PX = 1e-9


class _Graph(NamedTuple):  # the fields of a GNGState that the predictors read
    positions: np.ndarray
    node_mask: np.ndarray
    adjacency: np.ndarray


def _State(positions, node_mask):
    n = len(node_mask)
    return _Graph(
        np.asarray(positions, np.float32), np.asarray(node_mask, bool), np.zeros((n, n), bool)
    )


def _rect_mask(shape=(100, 120), box=(20, 30, 80, 90)):
    """Object pixels where ``y0 <= y < y1`` and ``x0 <= x < x1``; ``box = (y0, x0, y1, x1)``."""
    m = np.zeros(shape, bool)
    y0, x0, y1, x1 = box
    m[y0:y1, x0:x1] = True
    return m


def test_node_inside_the_disc_moves_radially_to_its_boundary():
    c = np.array([50.0, 40.0])
    uv = np.array([[53.0, 44.0], [50.0, 40.0], [80.0, 80.0], [51.0, 41.0]])
    nm = np.array([True, True, True, False])
    out, moved = push_out_of_pusher(uv, nm, c, 10.0)
    np.testing.assert_allclose(out[0], c + 10.0 * np.array([0.6, 0.8]), atol=TOL_PX)
    np.testing.assert_allclose(out[1], c + [0.0, 10.0], atol=TOL_PX)  # at the centre: down
    np.testing.assert_array_equal(out[2:], uv[2:])  # outside, and inactive: unchanged
    np.testing.assert_array_equal(moved, [True, True, False, False])


def test_node_in_the_rod_column_moves_sideways_only_above_the_ball():
    c = np.array([50.0, 40.0])
    uv = np.array([[47.0, 10.0], [52.0, 10.0], [47.0, 70.0], [65.0, 10.0]])
    out, moved = push_out_of_pusher(uv, np.ones(4, bool), c, 10.0, rod_half_width_px=6.0)
    np.testing.assert_allclose(out[0], [44.0, 10.0], atol=TOL_PX)
    np.testing.assert_allclose(out[1], [56.0, 10.0], atol=TOL_PX)
    np.testing.assert_array_equal(out[2:], uv[2:])  # below the ball; beside the column
    np.testing.assert_array_equal(moved, [True, True, False, False])


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-50, 150), st.floats(-50, 150)), min_size=1, max_size=20),
    st.floats(1.0, 40.0),
)
def test_no_active_node_ends_inside_the_pusher(points, radius):
    c = np.array([50.0, 50.0])
    uv = np.asarray(points, np.float64)
    out, moved = push_out_of_pusher(uv, np.ones(len(uv), bool), c, radius, radius / 2)
    r = np.hypot(*(out - c).T)
    assert np.all(r >= radius - 1e-6)
    column = ((out - c)[:, 1] < 0) & (np.abs((out - c)[:, 0]) < radius / 2 - 1e-6)
    assert not column.any()
    np.testing.assert_array_equal(out[~moved], uv[~moved])  # only the moved ones change


def test_tolerant_snap_moves_only_nodes_farther_than_the_tolerance():
    mask = _rect_mask()  # object x in [30, 90), y in [20, 80)
    uv = np.array([[50.0, 50.0], [50.0, 81.0], [50.0, 100.0], [110.0, 50.0], [10.0, 10.0]])
    nm = np.array([True, True, True, True, False])
    out, moved = snap_far_from_mask(uv, nm, mask, tolerance_px=4.0)
    np.testing.assert_array_equal(moved, [False, False, True, True, False])
    np.testing.assert_array_equal(out[[0, 1, 4]], uv[[0, 1, 4]])  # 1 px off: kept
    np.testing.assert_array_equal(out[2], [50.0, 79.0])  # 20 px below: onto the last row
    np.testing.assert_array_equal(out[3], [89.0, 50.0])  # 21 px right: onto the last column


def test_snap_with_an_empty_mask_moves_nothing():
    uv = np.array([[50.0, 100.0]])
    out, moved = snap_far_from_mask(uv, np.ones(1, bool), np.zeros((100, 120), bool), 4.0)
    np.testing.assert_array_equal(out, uv)
    assert not moved.any()


def _contact(predicted_uv, masks, xy=((50.0, 40.0),) * 3, **kwargs):
    return PusherContact(lambda t, state: predicted_uv, np.asarray(xy), 10.0, masks=masks, **kwargs)


def test_pusher_contact_wraps_a_predictor():
    mask = _rect_mask()
    mask[30:51, 40:61] = False  # the pusher is never object
    # inside the ball; 1 px off the mask's bottom; 20 px off it; on the object
    uv = np.array([[52.0, 42.0], [70.0, 80.0], [70.0, 99.0], [35.0, 60.0]])
    nm = np.ones(4, bool)
    contact = _contact(uv, [mask] * 3)
    out = contact(1, _State(uv, nm))
    # pushed out of the disc, then onto the mask (whose cut is wider than the ball): the nearest
    # object pixel to (57.8, 47.8) is on the cut's lower side, row 51
    assert np.hypot(*(out[0] - [50.0, 40.0])) >= 10.0
    np.testing.assert_array_equal(out[0], [58.0, 51.0])
    np.testing.assert_array_equal(out[1], uv[1])
    np.testing.assert_array_equal(out[2], [70.0, 79.0])
    np.testing.assert_array_equal(out[3], uv[3])
    assert contact.pushed[1] == 1 and contact.snapped[1] == 2


@pytest.mark.parametrize("keep_adaptation", [False, True])
def test_wrapped_predictor_keeps_its_unconstrained_track(keep_adaptation):
    """The predictor is called with the graph moved back by the constraint's offset: a node it
    predicts inside the ball on frame 1 is given to it on frame 2 where it predicted it, not
    where the push put it, with ADAPTATION's correction only when ``pushed_keep_adaptation``;
    a node the constraint left alone keeps its correction either way."""
    seen = {}

    def predictor(t, state):
        seen[t] = np.asarray(state.positions, np.float64).copy()
        return np.asarray(state.positions, np.float64) + [0.0, 1.0]

    contact = PusherContact(
        predictor,
        np.array([[50.0, 40.0]] * 3),
        10.0,
        margin_px=0.0,
        pushed_keep_adaptation=keep_adaptation,
    )
    # node 0 predicted at (50, 45): pushed to (50, 50); node 1 predicted at (80, 45): left alone
    out1 = contact(1, _State([[50.0, 44.0], [80.0, 44.0]], [True, True]))
    np.testing.assert_allclose(out1, [[50.0, 50.0], [80.0, 45.0]], atol=TOL_PX)
    adapted = out1 + [0.5, 0.0]  # ADAPTATION's correction on frame 1
    contact(2, _State(adapted, [True, True]))
    pushed_seen = [50.5, 45.0] if keep_adaptation else [50.0, 45.0]
    np.testing.assert_allclose(seen[2], [pushed_seen, [80.5, 45.0]], atol=1e-5)  # float32 state


def test_pusher_contact_leaves_the_first_frame_and_3d_graphs_alone():
    none = PusherContact(lambda t, s: None, np.zeros((2, 2)), 5.0)
    assert none(0, _State(np.zeros((1, 2)), [True])) is None
    xyz = np.full((1, 3), 0.5)
    contact = PusherContact(lambda t, s: xyz, np.zeros((2, 2)), 5.0)
    assert contact(1, _State(xyz, [True])) is xyz


def test_pusher_contact_without_a_pusher_in_the_frame_only_snaps():
    uv = np.array([[52.0, 42.0]])
    out = _contact(uv, None, xy=((np.nan, np.nan),) * 3)(1, _State(uv, [True]))
    np.testing.assert_array_equal(out, uv)


def test_pusher_contact_rejects_bad_input():
    with pytest.raises(ValueError, match=r"\[T, 2\]"):
        PusherContact(lambda t, s: None, np.zeros(3), 5.0)
    with pytest.raises(ValueError, match="radius"):
        PusherContact(lambda t, s: None, np.zeros((3, 2)), 0.0)
    uv = np.zeros((1, 2))
    with pytest.raises(ValueError, match="frame 5"):
        _contact(uv, None)(5, _State(uv, [True]))


def test_rod_column_follows_the_rod_direction():
    c = np.array([50.0, 40.0])
    uv = np.array([[70.0, 42.0], [30.0, 42.0]])  # right of the ball, 2 px below its axis
    out, moved = push_out_of_pusher(uv, np.ones(2, bool), c, 10.0, 5.0, rod="right")
    np.testing.assert_allclose(out[0], [70.0, 45.0], atol=TOL_PX)
    np.testing.assert_array_equal(out[1], uv[1])  # on the side away from the rod
    np.testing.assert_array_equal(moved, [True, False])
    with pytest.raises(ValueError, match="rod must be one of"):
        push_out_of_pusher(uv, np.ones(2, bool), c, 10.0, 5.0, rod="above")


def test_track_video_refuses_contact_without_flow(tmp_path, capsys):
    from deformjax.cli import main as cli

    args = ["track-video", str(tmp_path / "x.mp4"), "--roi", "1,1,2,2"]
    args += ["--out", str(tmp_path / "o.npz"), "--motion", "none", "--pusher-contact", "on"]
    assert cli(args) == 2
    assert "--pusher-contact on" in capsys.readouterr().err

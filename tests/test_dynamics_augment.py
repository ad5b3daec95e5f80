"""Augmentation of 2-D side-view tracks (``deformjax.dynamics.augment``): each result is a press
a camera could have seen (the geometry checked against NumPy formulas), and the inputs are never
modified."""

import numpy as np
import pytest

from deformjax.dynamics import augment as A
from deformjax.tracks import Tracks

# track files hold float32 positions: coordinates of a few hundred px are stored to ~3e-5 px
TOL_PX = 1e-3


def _press(T=6, M=5, seed=0):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(100, 300, (T, M, 2))
    finger = np.stack([[200.0, 50.0 + 4.0 * t] for t in range(T)])[:, None]
    return Tracks(
        positions=pos,
        node_mask=rng.uniform(size=(T, M)) > 0.2,
        adjacency=np.zeros((T, M, M), bool),
        qe=np.zeros(T),
        iterations=np.zeros(T, np.int32),
        fingertips=finger,
        fingertip_valid=np.ones((T, 1), bool),
        dt=0.05,
        method="bcgng",
        units="px",
        contact_radius=20.0,
        extra={"qe_max": np.float64(4.0)},
    )


def _pairwise(tr):
    pts = np.concatenate([tr.positions, tr.fingertips], axis=1)
    return np.linalg.norm(pts[:, :, None] - pts[:, None], axis=-1)


def test_mirror_flips_x_about_the_pusher_and_keeps_every_distance():
    tr = _press()
    before = tr.positions.copy()
    m = A.mirrored(tr)
    a = tr.fingertips[0, 0, 0]
    np.testing.assert_allclose(m.positions[..., 0], 2 * a - tr.positions[..., 0], atol=TOL_PX)
    np.testing.assert_array_equal(m.positions[..., 1], tr.positions[..., 1])
    np.testing.assert_allclose(_pairwise(m), _pairwise(tr), atol=TOL_PX)
    np.testing.assert_allclose(A.mirrored(m).positions, tr.positions, atol=TOL_PX)
    np.testing.assert_array_equal(m.node_mask, tr.node_mask)
    assert m.dt == tr.dt and m.units == "px" and m.contact_radius == tr.contact_radius
    np.testing.assert_array_equal(tr.positions, before)  # the input is not modified


def test_rotation_and_scale_about_the_pusher():
    tr = _press()
    r = A.rotated_scaled(tr, 5.0, 1.1)
    np.testing.assert_allclose(_pairwise(r), 1.1 * _pairwise(tr), atol=TOL_PX)
    np.testing.assert_allclose(r.fingertips[0], tr.fingertips[0], atol=TOL_PX)  # the centre
    d, d0 = r.fingertips[1, 0] - r.fingertips[0, 0], tr.fingertips[1, 0] - tr.fingertips[0, 0]
    turn = np.arctan2(d[1], d[0]) - np.arctan2(d0[1], d0[0])
    assert np.rad2deg(turn) == pytest.approx(5.0, abs=1e-3)  # float32 storage, a 4 px step
    np.testing.assert_allclose(A.rotated_scaled(tr, 0.0, 1.0).positions, tr.positions, atol=TOL_PX)
    with pytest.raises(ValueError, match="small"):
        A.rotated_scaled(tr, 40.0, 1.0)
    with pytest.raises(ValueError, match="small"):
        A.rotated_scaled(tr, 0.0, 2.0)


def test_time_subsampling_is_a_faster_press():
    tr = _press(T=7)
    s = A.time_subsampled(tr, 2, 1)
    np.testing.assert_array_equal(s.positions, tr.positions[1::2])
    np.testing.assert_array_equal(s.fingertips, tr.fingertips[1::2])
    assert s.dt == pytest.approx(0.1) and s.num_frames == 3
    with pytest.raises(ValueError, match="at least 2"):
        A.time_subsampled(tr, 4, 3)


def test_errors_name_what_is_wrong():
    tr = _press()
    with pytest.raises(ValueError, match="dimension 3"):
        A.mirrored(
            Tracks(
                **{
                    **tr.__dict__,
                    "positions": np.zeros((6, 5, 3)),
                    "fingertips": np.zeros((6, 1, 3)),
                }
            )
        )
    no_pusher = Tracks(
        **{**tr.__dict__, "fingertips": np.zeros((6, 0, 2)), "fingertip_valid": np.zeros((6, 0))}
    )
    with pytest.raises(ValueError, match="no contact node"):
        A.mirrored(no_pusher)

"""Predicted node motion (``step``/``track``'s ``predicted``) and saturation at capacity."""

import jax
import numpy as np
import pytest
from test_gng_cases import BCGNG_BATCH, CGNG_BATCH, QE, M, box_cloud

from deformjax import gng
from deformjax.gng import shapes

KEY = jax.random.key(0)
SHIFT = np.array([0.02, -0.01, 0.005], np.float32)  # m per frame, a rigid translation
T = 5


@pytest.fixture(scope="module")
def fitted():
    points, mask = box_cloud(seed=1)
    state, info = gng.fit(points, mask, BCGNG_BATCH, KEY)
    assert bool(info.converged)
    return points, mask, state


def translating(points, mask):
    frames = np.stack([points + t * SHIFT for t in range(T)]).astype(np.float32)
    return frames, np.broadcast_to(mask, frames.shape[:2]).copy()


def test_step_moves_the_nodes_to_the_prediction_before_adaptation(fitted):
    """A rigidly moved cloud and the rigidly moved nodes as the prediction: QE is what it was
    (within QE_max), so ADAPTATION does nothing (min_iters=0, the thesis) and the nodes sit
    exactly where they were predicted; edges are kept."""
    points, mask, state = fitted
    active = np.asarray(state.node_mask)
    predicted = np.asarray(state.positions) + SHIFT
    new, info = gng.step(state, points + SHIFT, mask, BCGNG_BATCH, KEY, predicted=predicted)
    assert int(info.iterations) == 0 and bool(info.converged)
    # a copy of the predicted values (jnp.where), not arithmetic on them: exact
    np.testing.assert_array_equal(np.asarray(new.positions)[active], predicted[active])
    np.testing.assert_array_equal(np.asarray(new.adjacency), np.asarray(state.adjacency))
    thesis, _ = gng.step(state, points + SHIFT, mask, BCGNG_BATCH, KEY)
    assert not np.allclose(np.asarray(thesis.positions)[active], predicted[active], atol=QE)


def test_free_slots_and_nan_rows_of_a_prediction_are_ignored(fitted):
    points, mask, state = fitted
    active = np.asarray(state.node_mask)
    predicted = np.asarray(state.positions) + SHIFT
    predicted[~active] = 1e6
    first = int(np.flatnonzero(active)[0])
    predicted[first] = np.nan
    loose = BCGNG_BATCH.replace(qe_max=1.0)  # nothing to adapt: only the prediction acts
    new, info = gng.step(state, points + SHIFT, mask, loose, KEY, predicted=predicted)
    assert int(info.iterations) == 0
    moved = active.copy()
    moved[first] = False
    np.testing.assert_array_equal(np.asarray(new.positions)[moved], predicted[moved])
    kept = ~moved
    np.testing.assert_array_equal(
        np.asarray(new.positions)[kept], np.asarray(state.positions)[kept]
    )


def test_track_with_a_prediction_follows_a_rigid_motion(fitted):
    """The callback sees frame t and the graph after frame t - 1; with the true motion as the
    prediction the nodes follow the material exactly, without it they lag behind."""
    points, mask, state = fitted
    frames, masks = translating(points, mask)
    seen = []

    def oracle(t, prev):
        seen.append((t, np.asarray(prev.positions)))
        return np.asarray(prev.positions) + (SHIFT if t > 0 else 0.0)  # init sat on frame 0

    states, infos = gng.track(frames, masks, BCGNG_BATCH, KEY, init=state, predicted=oracle)
    assert [t for t, _ in seen] == list(range(T))
    np.testing.assert_array_equal(seen[0][1], np.asarray(state.positions))
    for t in range(1, T):  # the state handed over is the one returned for the frame before
        np.testing.assert_array_equal(seen[t][1], np.asarray(states.positions[t - 1]))
    active = np.asarray(state.node_mask)
    rest = np.asarray(state.positions)[active]
    truth = rest[None] + np.arange(T)[:, None, None] * SHIFT
    # float32 sums of up to 4 shifts of ~2 cm: a few ulps of 0.1 m
    np.testing.assert_allclose(np.asarray(states.positions)[:, active], truth, atol=1e-6)
    thesis, _ = gng.track(frames, masks, BCGNG_BATCH, KEY, init=state)
    lag = np.linalg.norm(np.asarray(thesis.positions)[-1, active] - truth[-1], axis=-1)
    assert np.sqrt(np.mean(lag**2)) > QE  # the thesis follows the cloud, not the material


@pytest.mark.parametrize(
    "cfg", [BCGNG_BATCH, pytest.param(CGNG_BATCH, marks=pytest.mark.slow)], ids=["bcgng", "cgng"]
)
def test_a_callback_that_never_predicts_is_the_thesis_tracking(cfg):
    """predicted(t, state) -> None on every frame runs the host loop over the jitted step; it
    must give the scan's result (the same step function, compiled apart: float tolerance)."""
    seq = shapes.squeezed_cuboid(frames=4, n_points=256, seed=3, squeeze=0.25)
    scan, scan_infos = gng.track(seq.frames, seq.masks, cfg, KEY)
    loop, loop_infos = gng.track(seq.frames, seq.masks, cfg, KEY, predicted=lambda t, s: None)
    np.testing.assert_array_equal(np.asarray(loop.node_mask), np.asarray(scan.node_mask))
    np.testing.assert_array_equal(np.asarray(loop.adjacency), np.asarray(scan.adjacency))
    np.testing.assert_array_equal(
        np.asarray(loop_infos.iterations), np.asarray(scan_infos.iterations)
    )
    # positions of ~5 cm after a few hundred float32 updates, reordered by XLA: 1 um
    np.testing.assert_allclose(np.asarray(loop.positions), np.asarray(scan.positions), atol=1e-6)


def test_bad_predictions_are_refused_with_a_clear_error(fitted):
    points, mask, state = fitted
    with pytest.raises(ValueError, match=r"predicted must hold one position per node slot"):
        gng.step(state, points, mask, BCGNG_BATCH, KEY, predicted=np.zeros((M - 1, 3)))
    frames, masks = translating(points, mask)
    with pytest.raises(ValueError, match=r"predicted\(t=0, state\)"):
        gng.track(
            frames, masks, BCGNG_BATCH, KEY, init=state, predicted=lambda t, s: np.zeros((3, 3))
        )
    with pytest.raises(TypeError, match="callable"):
        gng.track(frames, masks, BCGNG_BATCH, KEY, predicted=np.zeros((M, 3)))
    gng_cfg = gng.Config.thesis("gng", capacity=M, qe_max=QE, lam=50)
    with pytest.raises(ValueError, match="continual variants"):
        gng.track(frames, masks, gng_cfg, KEY, predicted=lambda t, s: None)


# ----------------------------------------------------------------------------- saturation

SMALL = BCGNG_BATCH.replace(capacity=6)  # far too few nodes for QE_max 1 cm on the box


@pytest.fixture(scope="module")
def saturated_track():
    seq = shapes.squeezed_cuboid(frames=4, n_points=256, seed=3, squeeze=0.25)
    states, infos = gng.track(seq.frames, seq.masks, SMALL, KEY)
    return seq, states, infos


def test_a_graph_at_capacity_says_saturated_on_every_frame(saturated_track):
    _, states, infos = saturated_track
    assert (np.asarray(infos.n_nodes) == SMALL.capacity).all()
    assert (np.asarray(infos.qe) > QE).all()
    assert np.asarray(infos.saturated).all()
    assert not np.asarray(infos.converged).any()


def test_a_graph_below_capacity_is_not_saturated():
    seq = shapes.squeezed_cuboid(frames=4, n_points=256, seed=3, squeeze=0.25)
    _, infos = gng.track(seq.frames, seq.masks, BCGNG_BATCH, KEY)
    assert (np.asarray(infos.n_nodes) < M).all()
    assert not np.asarray(infos.saturated).any()


def test_adaptation_at_capacity_stops_at_convergence_not_max_iters(saturated_track):
    """Each continual frame stops before max_iters, once an iteration moves the nodes less than
    converge_tol x QE_max; one more iteration from there confirms the update has converged."""
    seq, states, infos = saturated_track
    iterations = np.asarray(infos.iterations)[1:]
    assert (iterations >= 1).all() and (iterations < SMALL.max_iters).all()
    tol = SMALL.converge_tol * SMALL.qe_max
    once = SMALL.replace(min_iters=1, max_iters=1)
    for t in range(1, seq.frames.shape[0]):
        state = jax.tree_util.tree_map(lambda a, t=t: a[t], states)
        again, _ = gng.step(state, seq.frames[t], seq.masks[t], once, KEY)
        moved = np.linalg.norm(np.asarray(again.positions) - np.asarray(state.positions), axis=-1)
        active = np.asarray(state.node_mask)
        assert np.sqrt(np.mean(moved[active] ** 2)) < tol
    # without the tolerance the same frames burn every iteration
    _, infos_off = gng.track(seq.frames, seq.masks, SMALL.replace(converge_tol=0.0), KEY)
    assert (np.asarray(infos_off.iterations)[1:] == SMALL.max_iters).all()

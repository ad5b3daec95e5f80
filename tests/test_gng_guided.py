"""A guided continual frame (``gng.Prediction`` with normals): trusted nodes keep the normal part
of ADAPTATION's correction only; the thesis' update is unchanged without normals."""

import jax
import numpy as np
import pytest
from test_gng_cases import BCGNG_BATCH, M

from deformjax import gng
from deformjax.gng.guided import keep_normal_correction

KEY = jax.random.key(0)
RADIUS_M = 0.05
CENTRE = np.array([0.0, 0.0, 0.5])  # a ball 0.5 m in front of the camera
SHIFT = np.array([0.01, -0.006, 0.004])  # m, a rigid translation with a tangential part
LIFT_M = 0.008  # the prediction puts every node this far off the surface, along its normal


def hemisphere(n=256, seed=0):
    """The camera-facing half of a ball of radius 5 cm (z towards the camera is smaller)."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[:, 2] = -np.abs(v[:, 2])
    return (CENTRE + RADIUS_M * v).astype(np.float32), np.ones(n, bool)


@pytest.fixture(scope="module")
def translated():
    """Frame 0's graph on the ball, frame 1 the ball rigidly translated; the prediction is the
    true motion plus a lift of ``LIFT_M`` along each node's (analytic, radial) normal, so
    ADAPTATION has a shape to correct and, with the thesis' update, a cloud to slide on."""
    points, mask = hemisphere()
    state, _ = gng.fit(points, mask, BCGNG_BATCH, KEY)
    active = np.asarray(state.node_mask)
    rest = np.asarray(state.positions, np.float64)
    normals = (rest - CENTRE) / np.linalg.norm(rest - CENTRE, axis=1, keepdims=True)
    material = rest + SHIFT  # where each node's material went
    predicted = (material + LIFT_M * normals).astype(np.float32)
    normals = np.where(active[:, None], normals, np.nan).astype(np.float32)
    return state, (points + SHIFT).astype(np.float32), mask, predicted, normals, material


def _slide_and_offset(new, material, normals, active):
    """RMS tangential offset of each node from its material point (along the ball's surface),
    and mean distance from the ball's surface, both in m."""
    y = np.asarray(new.positions, np.float64)[active]
    d = y - material[active]
    n = normals[active].astype(np.float64)
    tangential = d - np.sum(d * n, axis=1, keepdims=True) * n
    off = np.abs(np.linalg.norm(y - (CENTRE + SHIFT), axis=1) - RADIUS_M)
    return np.sqrt(np.mean(np.sum(tangential**2, axis=1))), off.mean()


def test_trusted_nodes_follow_a_rigid_translation_and_do_not_slide(translated):
    """With normals, ADAPTATION brings the lifted nodes back towards the ball's surface (shape)
    and leaves each exactly over its material point (no slide); the thesis' update after the
    same prediction slides them millimetres along the surface."""
    state, points, mask, predicted, normals, material = translated
    active = np.asarray(state.node_mask)
    guided, info = gng.step(
        state, points, mask, BCGNG_BATCH, KEY, predicted=gng.Prediction(predicted, normals)
    )
    thesis, thesis_info = gng.step(state, points, mask, BCGNG_BATCH, KEY, predicted=predicted)
    assert int(info.iterations) >= 1  # the lift put QE above QE_max: ADAPTATION ran
    slide, off = _slide_and_offset(guided, material, normals, active)
    thesis_slide, _ = _slide_and_offset(thesis, material, normals, active)
    # float32 positions near 0.5 m (ulp 6e-8 m) and a float32 projection: well below 1 um
    assert slide < 1e-6
    assert thesis_slide > 1e-3  # the thesis' update slides the nodes by millimetres
    assert off < 0.5 * LIFT_M  # the shape is corrected: nodes back towards the surface
    # info.qe is the QE of the graph returned (the loop's own QE was of the unprojected one)
    qe = gng.quantization_error(guided.positions, guided.node_mask, points, mask)
    np.testing.assert_allclose(float(info.qe), float(qe), rtol=1e-6)  # same sum, float32
    assert bool(info.converged) == (float(info.qe) <= BCGNG_BATCH.qe_max)
    # the winners, edges and stopping of the loop are the method's, on every node
    assert int(info.iterations) == int(thesis_info.iterations)
    np.testing.assert_array_equal(np.asarray(guided.adjacency), np.asarray(thesis.adjacency))


def test_zero_normals_keep_the_nodes_where_predicted(translated):
    """A zero normal keeps none of ADAPTATION's correction: every active node is returned where
    it was predicted (``predicted + 0``: exact); the loop still ran, and the QE is the
    returned graph's."""
    state, points, mask, predicted, normals, _ = translated
    active = np.asarray(state.node_mask)
    zero = np.where(active[:, None], np.zeros_like(predicted), np.nan).astype(np.float32)
    new, info = gng.step(
        state, points, mask, BCGNG_BATCH, KEY, predicted=gng.Prediction(predicted, zero)
    )
    assert int(info.iterations) >= 1
    np.testing.assert_array_equal(np.asarray(new.positions)[active], predicted[active])
    qe = gng.quantization_error(new.positions, new.node_mask, points, mask)
    np.testing.assert_allclose(float(info.qe), float(qe), rtol=1e-6)  # same sum, float32


def test_nan_normals_give_the_thesis_update(translated):
    """A node with a NaN normal keeps all of ADAPTATION's correction: NaN normals everywhere
    give the step without normals (the same ADAPTATION compiled in two programs: float32
    positions near 0.5 m within two ulps), and ``Prediction(positions, None)`` is exactly the
    plain array (the same compiled step)."""
    state, points, mask, predicted, normals, _ = translated
    thesis, thesis_info = gng.step(state, points, mask, BCGNG_BATCH, KEY, predicted=predicted)
    none = np.full_like(normals, np.nan)
    nan, nan_info = gng.step(
        state, points, mask, BCGNG_BATCH, KEY, predicted=gng.Prediction(predicted, none)
    )
    np.testing.assert_allclose(np.asarray(nan.positions), np.asarray(thesis.positions), atol=1.2e-7)
    np.testing.assert_allclose(float(nan_info.qe), float(thesis_info.qe), rtol=1e-6)
    bare, _ = gng.step(
        state, points, mask, BCGNG_BATCH, KEY, predicted=gng.Prediction(predicted, None)
    )
    np.testing.assert_array_equal(np.asarray(bare.positions), np.asarray(thesis.positions))


def test_track_takes_predictions_with_normals(translated):
    """``track``'s callback may answer a ``Prediction``; the first frame is ``init`` moved."""
    state, points, mask, predicted, normals, material = translated
    frames = np.stack([points, points])
    masks = np.stack([mask, mask])
    calls = []

    def oracle(t, prev):
        calls.append(t)
        return gng.Prediction(predicted, normals) if t == 0 else None

    states, infos = gng.track(frames, masks, BCGNG_BATCH, KEY, init=state, predicted=oracle)
    assert calls == [0, 1]
    first = jax.tree_util.tree_map(lambda a: a[0], states)
    slide, _ = _slide_and_offset(first, material, normals, np.asarray(state.node_mask))
    assert slide < 1e-6  # as in the step test above


def test_keep_normal_correction_matches_numpy():
    """Against a NumPy reference: unnormalised normals are normalised; a NaN normal, and a
    node not moved, keep the adapted position; a zero normal keeps none of the correction."""
    rng = np.random.default_rng(3)
    adapted = rng.normal(size=(M, 3)).astype(np.float32)
    predicted = rng.normal(size=(M, 3)).astype(np.float32)
    normals = (rng.normal(size=(M, 3)) * rng.uniform(0.1, 10, (M, 1))).astype(np.float32)
    normals[0] = np.nan
    normals[1] = 0.0
    moved = np.ones(M, bool)
    moved[2] = False
    got = np.asarray(keep_normal_correction(adapted, predicted, normals, moved))
    with np.errstate(invalid="ignore"):  # rows 0 and 1 have no direction; replaced below
        n = normals.astype(np.float64) / np.linalg.norm(normals.astype(np.float64), axis=1)[:, None]
    want = predicted + np.sum((adapted - predicted) * n, axis=1)[:, None] * n
    want[[0, 2]] = adapted[[0, 2]]
    want[1] = predicted[1]
    np.testing.assert_allclose(got, want, atol=1e-5)  # float32 sums of values of order 1
    np.testing.assert_array_equal(got[[0, 2]], adapted[[0, 2]])  # a copy (jnp.where), exact
    np.testing.assert_array_equal(got[1], predicted[1])  # predicted + 0 * 0: exact


def test_bad_normals_are_refused_with_a_clear_error(translated):
    state, points, mask, predicted, normals, _ = translated
    with pytest.raises(ValueError, match=r"predicted\.normals must hold one row per node slot"):
        gng.step(
            state,
            points,
            mask,
            BCGNG_BATCH,
            KEY,
            predicted=gng.Prediction(predicted, normals[:-1]),
        )

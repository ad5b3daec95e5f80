"""gng.fit / gng.step / gng.track behaviour: QE_max reached, continual ids, empty frames,
capacity."""

import gng_reference as ref
import jax
import numpy as np
import pytest
from test_gng_cases import BCGNG_BATCH, BCGNG_THESIS, CGNG_BATCH, GNG_THESIS, QE, M, N, box_cloud

from deformjax import gng
from deformjax.gng import shapes

KEY = jax.random.key(0)


def check_graph(state, t=None):
    adj = np.asarray(state.adjacency if t is None else state.adjacency[t])
    mask = np.asarray(state.node_mask if t is None else state.node_mask[t])
    ages = np.asarray(state.ages if t is None else state.ages[t])
    assert np.array_equal(adj, adj.T)
    assert not adj.diagonal().any()
    assert not adj[~mask].any() and not adj[:, ~mask].any()
    assert (ages >= 0).all() and (ages[~adj] == 0).all()


@pytest.mark.parametrize(
    "cfg",
    [BCGNG_BATCH, GNG_THESIS, pytest.param(BCGNG_THESIS, marks=pytest.mark.slow)],
    ids=["bcgng-batch", "gng-thesis", "bcgng-thesis"],
)
def test_fit_reaches_qe_max_on_the_box_surface(cfg):
    points, mask = box_cloud(seed=1)
    state, info = gng.fit(points, mask, cfg, KEY)
    assert bool(info.converged) and not bool(info.saturated) and not bool(info.empty)
    qe = ref.quantization_error(
        np.asarray(state.positions, np.float64),
        np.asarray(state.node_mask),
        points.astype(np.float64),
        mask,
    )
    assert float(info.qe) <= QE
    np.testing.assert_allclose(float(info.qe), qe, rtol=1e-5)
    assert 4 <= int(info.n_nodes) == int(np.sum(state.node_mask)) < M
    check_graph(state)


def test_fit_in_two_dimensions_pixels():
    """D=2 (an image silhouette in pixels): a filled disc of radius 60 px to QE 6 px."""
    rng = np.random.default_rng(0)
    r, a = 60 * np.sqrt(rng.uniform(size=N)), rng.uniform(0, 2 * np.pi, N)
    points = np.column_stack([320 + r * np.cos(a), 240 + r * np.sin(a)]).astype(np.float32)
    cfg = BCGNG_BATCH.replace(qe_max=6.0)
    state, info = gng.fit(points, np.ones(N, bool), cfg, KEY)
    assert bool(info.converged) and state.positions.shape == (M, 2)
    check_graph(state)


@pytest.fixture(scope="module")
def squeeze():
    return shapes.squeezed_cuboid(frames=6, n_points=N, seed=3, squeeze=0.25)


@pytest.fixture(scope="module")
def deep_squeeze():
    """The same frames squeezed to half the box's width at the deepest frames (2 and 3): the
    material there moves about 14 mm on average, well beyond QE_max (10 mm)."""
    return shapes.squeezed_cuboid(frames=6, n_points=N, seed=3, squeeze=0.5)


@pytest.mark.parametrize("cfg", [BCGNG_BATCH, CGNG_BATCH], ids=["bcgng", "cgng"])
def test_track_keeps_node_ids_and_reports_true_qe(cfg, squeeze):
    states, infos = gng.track(squeeze.frames, squeeze.masks, cfg, KEY)
    T = squeeze.frames.shape[0]
    assert states.positions.shape == (T, M, 3) and states.adjacency.shape == (T, M, M)
    for field in ("qe", "iterations", "converged", "saturated", "empty", "n_nodes"):
        assert getattr(infos, field).shape == (T,)
    node_mask = np.asarray(states.node_mask)
    assert (node_mask == node_mask[0]).all()  # continual: ids never change after frame 1
    for t in range(T):
        check_graph(states, t)
        qe = ref.quantization_error(
            np.asarray(states.positions[t], np.float64),
            node_mask[t],
            squeeze.frames[t].astype(np.float64),
            squeeze.masks[t],
        )
        np.testing.assert_allclose(float(infos.qe[t]), qe, rtol=1e-5)
    assert np.asarray(infos.converged).all()


@pytest.mark.parametrize("cfg", [BCGNG_BATCH, CGNG_BATCH], ids=["bcgng", "cgng"])
def test_thesis_adapts_a_frame_only_while_its_qe_is_above_qe_max(cfg, squeeze):
    """Algorithms 4-5, lines 6-8 (``min_iters=0``, ``Config.thesis``): QE is tested before the
    first ADAPTATION, so a frame on which the previous graph is already within QE_max keeps that
    graph untouched, and a frame on which it is not adapts at least once. The previous graph's QE
    on the new frame comes from the NumPy reference; frames within float32 rounding (1e-5
    relative) of QE_max could go either way and are not judged."""
    assert cfg.min_iters == 0
    states, infos = gng.track(squeeze.frames, squeeze.masks, cfg, KEY)
    positions, node_mask = np.asarray(states.positions), np.asarray(states.node_mask)
    iterations = np.asarray(infos.iterations)
    judged = {"still": 0, "adapted": 0}
    for t in range(1, squeeze.frames.shape[0]):
        qe_before = ref.quantization_error(
            positions[t - 1].astype(np.float64),
            node_mask[t - 1],
            squeeze.frames[t].astype(np.float64),
            squeeze.masks[t],
        )
        if qe_before < QE * (1 - 1e-5):
            assert iterations[t] == 0, f"frame {t}: QE {qe_before:.5f} m already within QE_max"
            np.testing.assert_array_equal(positions[t], positions[t - 1])  # nothing ran
            judged["still"] += 1
        elif qe_before > QE * (1 + 1e-5):
            assert iterations[t] >= 1, f"frame {t}: QE {qe_before:.5f} m above QE_max"
            judged["adapted"] += 1
    assert min(judged.values()) >= 1, judged  # the sequence exercises both branches


def test_min_iters_one_adapts_every_frame(squeeze):
    """The departure (``min_iters=1``): every frame adapts, also those already within QE_max
    (the same compiled track as the settle test below)."""
    _, infos = gng.track(squeeze.frames, squeeze.masks, BCGNG_BATCH.replace(min_iters=1), KEY)
    assert (np.asarray(infos.iterations)[1:] >= 1).all()
    _, thesis = gng.track(squeeze.frames, squeeze.masks, BCGNG_BATCH, KEY)
    assert (np.asarray(thesis.iterations)[1:] == 0).any()  # else this checks nothing


@pytest.mark.parametrize("cfg", [BCGNG_BATCH, CGNG_BATCH], ids=["bcgng", "cgng"])
def test_nodes_follow_the_material_at_the_deepest_squeeze(cfg, deep_squeeze):
    """Region correspondence where the squeeze is deepest (not at the end, where the material is
    back at rest and a graph that never moves scores zero): the nodes' drift from the material
    they sat on in frame 1 against that of a graph that never moves. The tracker stops as soon
    as QE <= QE_max, so it may lag the material by up to about QE_max (10 mm) of the ~14 mm the
    material moved; following it means at least 30 % less drift than standing still."""
    seq = deep_squeeze
    states, infos = gng.track(seq.frames, seq.masks, cfg, KEY)
    assert np.asarray(infos.converged).all()
    positions, node_mask = np.asarray(states.positions), np.asarray(states.node_mask)
    deepest = int(np.argmax(seq.squeeze))
    assert deepest in (2, 3) and seq.squeeze[-1] == 0  # at rest again on the last frame
    drift = np.nanmean(shapes.node_drift(positions, node_mask, seq.material_positions)[deepest])
    frozen = np.repeat(positions[:1], len(positions), axis=0)  # the graph of frame 1, kept
    still = np.nanmean(shapes.node_drift(frozen, node_mask, seq.material_positions)[deepest])
    assert still > QE  # the material moved beyond QE_max: standing still is not good enough
    assert drift < 0.7 * still, (drift, still)


def test_step_is_one_frame_of_track(squeeze):
    states, infos = gng.track(squeeze.frames, squeeze.masks, BCGNG_BATCH, KEY)
    first = jax.tree_util.tree_map(lambda a: a[0], states)
    state, info = gng.step(
        first, squeeze.frames[1], squeeze.masks[1], BCGNG_BATCH, jax.random.fold_in(KEY, 1)
    )
    np.testing.assert_allclose(
        np.asarray(state.positions), np.asarray(states.positions[1]), atol=1e-7
    )
    assert int(info.iterations) == int(infos.iterations[1])


def test_empty_and_non_finite_frames(squeeze):
    frames, masks = squeeze.frames.copy(), squeeze.masks.copy()
    masks[3] = False  # an empty frame
    frames[4, :40] = np.nan  # non-finite points count as masked
    states, infos = gng.track(frames, masks, BCGNG_BATCH, KEY)
    assert bool(infos.empty[3]) and not bool(infos.empty[4]) and np.isnan(float(infos.qe[3]))
    assert int(infos.iterations[3]) == 0
    np.testing.assert_array_equal(np.asarray(states.positions[3]), np.asarray(states.positions[2]))
    masks2 = masks.copy()
    masks2[4, :40] = False
    states2, infos2 = gng.track(np.where(np.isnan(frames), 0.0, frames), masks2, BCGNG_BATCH, KEY)
    np.testing.assert_array_equal(np.asarray(states.positions), np.asarray(states2.positions))


def test_gng_retrains_every_frame(squeeze):
    states, infos = gng.track(squeeze.frames, squeeze.masks, GNG_THESIS, KEY)
    assert np.asarray(infos.converged).all()
    assert (np.asarray(infos.iterations) > 1).all()  # grown from two nodes on every frame
    for t in range(squeeze.frames.shape[0]):
        check_graph(states, t)


def test_capacity_stops_growth_and_says_saturated():
    points, mask = box_cloud(seed=2)
    state, info = gng.fit(points * 20.0, mask, BCGNG_BATCH, KEY)  # a 1.4 m box needs > M nodes
    assert bool(info.saturated) and not bool(info.converged)
    assert int(info.n_nodes) == M
    check_graph(state)


def test_same_key_same_result_other_key_other_graph():
    points, mask = box_cloud(seed=5)
    a, _ = gng.fit(points, mask, GNG_THESIS, jax.random.key(7))
    b, _ = gng.fit(points, mask, GNG_THESIS, jax.random.key(7))
    c, _ = gng.fit(points, mask, GNG_THESIS, jax.random.key(8))
    np.testing.assert_array_equal(np.asarray(a.positions), np.asarray(b.positions))
    assert not np.array_equal(np.asarray(a.positions), np.asarray(c.positions))


def test_min_iters_and_max_iters_bound_the_adaptation_loop():
    """Alg. 5 lines 6-8 as a while_loop: at least min_iters iterations, then while QE > QE_max up
    to max_iters."""
    points, mask = box_cloud(seed=4)
    state, _ = gng.fit(points, mask, BCGNG_BATCH, KEY)
    cfg = BCGNG_BATCH.replace(min_iters=3, max_iters=4)
    same, info = gng.step(state, points, mask, cfg, KEY)  # already within QE_max
    assert int(info.iterations) == 3 and bool(info.converged)
    far = points * np.float32(3.0)  # 9x the area: the nodes cannot cover it
    moved, info = gng.step(state, far, mask, cfg, KEY)
    assert int(info.iterations) == 4 and not bool(info.converged)
    qe = ref.quantization_error(
        np.asarray(moved.positions, np.float64),
        np.asarray(moved.node_mask),
        far.astype(np.float64),
        mask,
    )
    np.testing.assert_allclose(float(info.qe), qe, rtol=1e-5)


@pytest.mark.parametrize("cfg", [BCGNG_THESIS, BCGNG_BATCH], ids=["bcgng-thesis", "bcgng-batch"])
def test_min_iters_does_not_grow_the_first_graph_past_qe_max(cfg):
    """min_iters is a bound on ADAPTATION; C-GNG/BC-GNG's first-frame growth still stops at
    QE_max (it must not insert a node per iteration until min_iters growth iterations have run),
    so a large min_iters only adapts the grown graph longer (a settle on frame 1)."""
    points, mask = box_cloud(seed=2)
    base, base_info = gng.fit(points, mask, cfg, KEY)
    n = int(base_info.iterations) + 20  # more than the growth needed
    settled, info = gng.fit(points, mask, cfg.replace(min_iters=n, max_iters=n), KEY)
    assert int(np.sum(settled.node_mask)) == int(np.sum(base.node_mask))
    assert bool(info.converged) and not bool(info.saturated)
    check_graph(settled)


def test_settle_iters_adapts_frame_one_longer_and_the_graph_creeps_less():
    """Beyond the thesis: settle_iters runs more ADAPTATION on frame 1 (node count unchanged);
    on a resting cloud the settled graph then moves less in the following frames when every
    frame adapts (``min_iters=1``; with the thesis' ``min_iters=0`` a graph within QE_max of a
    resting cloud does not move at all)."""
    points, mask = box_cloud(seed=3)
    frames = np.repeat(points[None], 6, axis=0)
    masks = np.repeat(mask[None], 6, axis=0)
    cfg = BCGNG_BATCH.replace(min_iters=1)  # the departure that adapts every frame and creeps
    _, info0 = gng.fit(points, mask, cfg, KEY)
    settled, info1 = gng.fit(points, mask, cfg.replace(settle_iters=40), KEY)
    assert int(info1.iterations) >= int(info0.iterations) + 39 and int(info1.n_nodes) == int(
        info0.n_nodes
    )
    creep = []
    for c in (cfg, cfg.replace(settle_iters=40)):
        st, _ = gng.track(frames, masks, c, KEY)
        x, m = np.asarray(st.positions), np.asarray(st.node_mask).all(0)
        creep.append(np.linalg.norm(x[-1, m] - x[1, m], axis=-1).mean())
    assert creep[1] < 0.5 * creep[0]
    with pytest.raises(ValueError, match="settle_iters"):
        cfg.replace(settle_iters=-1)


def test_a_qe_max_sweep_compiles_once_and_tracks_as_qe_max_compiled_in(squeeze):
    """QE_max enters the jitted track as a traced scalar (``api._jit_over_qe``): a second QE_max
    reuses the compiled program, and the track follows ``_track`` compiled with QE_max as a
    constant (the reference: the static-Config jit) -- the same nodes, edges and iterations, the
    positions and QE to 1e-6 (m, relative): what a wrong QE_max (the cache key's, the sweep's
    previous one) breaks by far more, as the two QE_max values' tracks show. Equality to the last
    bit is what ``experiments/bench_gng.py`` (``qe_sweep``) measures on the machine it runs on; a
    test does not assume that two programs' float32 rounding agrees on every CPU."""
    from deformjax.gng import api

    frames, masks = squeeze.frames, squeeze.masks
    other, _ = gng.track(frames, masks, BCGNG_BATCH.replace(qe_max=0.006), KEY)
    compiled = api._track_jit.jitted._cache_size()
    cfg = BCGNG_BATCH.replace(qe_max=0.009)
    got, got_info = gng.track(frames, masks, cfg, KEY)
    assert api._track_jit.jitted._cache_size() == compiled  # the 0.006 program, reused
    want, want_info = jax.jit(api._track, static_argnames="cfg")(frames, masks, KEY, None, cfg=cfg)
    for name in ("node_mask", "adjacency"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    np.testing.assert_array_equal(got_info.iterations, want_info.iterations)
    mask = np.asarray(want.node_mask)
    np.testing.assert_allclose(
        np.asarray(got.positions)[mask], np.asarray(want.positions)[mask], atol=1e-6
    )
    np.testing.assert_allclose(got_info.qe, want_info.qe, rtol=1e-6)
    assert not np.array_equal(np.asarray(other.node_mask), mask)  # QE_max changes the graph


def test_a_traced_qe_max_config_keeps_its_lengths_and_refuses_what_would_change_them():
    """Inside the jitted entry points ``cfg`` carries traced QE_max lengths
    (``Config.with_traced_qe_max``); ``replace`` keeps them (ADAPTATION's settle iterations use
    it) and refuses a change they are made from, which would leave them stale."""
    cfg = BCGNG_BATCH.replace(qe_max=0.004, sigma=2.0)
    traced = cfg.with_traced_qe_max(**cfg.qe_scalars())
    settled = traced.replace(min_iters=3)
    assert settled.min_iters == 3 and settled.qe_max == np.float32(0.004)
    assert settled.sigma_m == np.float32(0.008) and settled.converge_m == np.float32(
        cfg.converge_tol * 0.004
    )
    assert settled.outlier_inv_two_var == np.float32(1) / np.float32(2 * 0.008 * 0.008)
    assert cfg.outlier_inv_two_var is None  # untraced: Eq. 3.3 divides by the constant
    for change in ({"qe_max": 0.01}, {"sigma": 1.0}, {"converge_tol": 0.5}):
        with pytest.raises(ValueError, match="traced"):
            traced.replace(**change)

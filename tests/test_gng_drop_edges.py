"""``gng.drop_edges`` and ``track``'s ``edge_filter`` (beyond the thesis): edges marked False go,
ages reset, nodes and positions stay; a filter that keeps everything is the thesis' track."""

import jax
import numpy as np
import pytest
from test_gng_cases import BCGNG_BATCH as CFG
from test_gng_cases import box_cloud as _cloud

from deformjax import gng
from deformjax.gng import shapes


def test_drop_edges_removes_marked_edges_symmetrically():
    points, mask = _cloud()
    state, _ = gng.fit(points, mask, CFG, jax.random.key(0))
    adj, ages = np.asarray(state.adjacency), np.asarray(state.ages)
    assert adj.sum() > 0
    keep = np.random.default_rng(1).uniform(size=adj.shape) > 0.3  # not symmetric
    out = gng.drop_edges(state, keep, CFG)
    want = adj & keep & keep.T
    np.testing.assert_array_equal(np.asarray(out.adjacency), want)
    np.testing.assert_array_equal(np.asarray(out.ages), np.where(want, ages, 0))
    assert (adj & ~want).any()  # something was dropped
    np.testing.assert_array_equal(np.asarray(out.positions), np.asarray(state.positions))
    np.testing.assert_array_equal(np.asarray(out.node_mask), np.asarray(state.node_mask))
    with pytest.raises(ValueError, match=r"keep must be a bool array of shape \(32, 32\)"):
        gng.drop_edges(state, keep[:3], CFG)
    with pytest.raises(ValueError, match="keep must be a bool array"):
        gng.drop_edges(state, keep.astype(np.float32), CFG)


def test_track_with_a_keep_all_filter_is_the_thesis_track():
    seq = shapes.squeezed_cuboid(frames=4, n_points=256, seed=3, squeeze=0.25)
    key = jax.random.key(3)
    seen = []

    def keep_all(t, state):
        seen.append(t)
        return np.ones((CFG.capacity, CFG.capacity), bool) if t % 2 else None

    ref, ref_info = gng.track(seq.frames, seq.masks, CFG, key)
    out, info = gng.track(seq.frames, seq.masks, CFG, key, edge_filter=keep_all)
    assert seen == [0, 1, 2, 3]
    np.testing.assert_array_equal(np.asarray(out.adjacency), np.asarray(ref.adjacency))
    np.testing.assert_array_equal(np.asarray(info.iterations), np.asarray(ref_info.iterations))
    # the host loop runs the scan's step function compiled apart (XLA may reorder float32 sums):
    # positions of ~5 cm after a few hundred updates agree to 1 um
    np.testing.assert_allclose(np.asarray(out.positions), np.asarray(ref.positions), atol=1e-6)


def test_track_edge_filter_is_applied_every_frame_and_checked():
    """A filter that drops every edge: the returned graphs have none on any frame. The carried
    graph keeps them by default (positions are the thesis track's), and loses them with
    ``prune_carried`` (Eq. 3.6's neighbour term then starts from no edge: other positions)."""
    seq = shapes.squeezed_cuboid(frames=4, n_points=256, seed=3, squeeze=0.25)
    frames, masks = seq.frames, seq.masks
    key = jax.random.key(3)
    none = np.zeros((CFG.capacity, CFG.capacity), bool)
    ref, _ = gng.track(frames, masks, CFG, key)
    shown, _ = gng.track(frames, masks, CFG, key, edge_filter=lambda t, s: none)
    cut, _ = gng.track(frames, masks, CFG, key, edge_filter=lambda t, s: none, prune_carried=True)
    for out in (shown, cut):
        assert not np.asarray(out.adjacency).any()  # every frame's edges dropped
        np.testing.assert_array_equal(np.asarray(out.node_mask), np.asarray(ref.node_mask))
    # as in the keep-all test: the same step compiled apart, 1 um
    np.testing.assert_allclose(np.asarray(shown.positions), np.asarray(ref.positions), atol=1e-6)
    moved = np.abs(np.asarray(cut.positions) - np.asarray(ref.positions))[1:].max()
    assert moved > 10 * 1e-6
    with pytest.raises(TypeError, match="edge_filter must be a callable"):
        gng.track(frames, masks, CFG, key, edge_filter=none)
    with pytest.raises(ValueError, match=r"edge_filter\(t=0, state\) must be a bool array"):
        gng.track(frames, masks, CFG, key, edge_filter=lambda t, s: none[:2])

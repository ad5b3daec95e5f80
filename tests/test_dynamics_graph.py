"""Graph state and datasets (deformjax.dynamics.graph / data) against plain NumPy references."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from deformjax.dynamics import data as D
from deformjax.dynamics import graph as G
from deformjax.tracks import Tracks


def test_savgol_differentiates_over_time_in_m_per_s():
    # a quadratic trajectory: the SG derivative (order >= 2) is exact, per axis, in m/s
    dt = 1 / 30
    t = np.arange(40) * dt
    coeffs = np.array(
        [[0.1, -0.2, 0.05], [0.3, 0.0, -0.4], [0.45, 0.01, 0.2]]
    )  # c0 + c1 t + c2 t^2
    x = coeffs[0] + coeffs[1] * t[:, None] + coeffs[2] * t[:, None] ** 2
    v = G.savgol_velocities(x[:, None, :], dt, G.GraphConfig())[:, 0]
    expected = coeffs[1] + 2 * coeffs[2] * t[:, None]
    np.testing.assert_allclose(v, expected, atol=1e-5)


def _brute_contacts(pos, mask, M, r):
    out = set()
    for f in range(3):
        for i in range(M):
            if mask[i] and np.linalg.norm(pos[M + f] - pos[i]) < r:
                out.add((M + f, i))
    return out


@given(st.integers(0, 10_000))
def test_contact_edges_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    M = 12
    pos = rng.uniform(-0.03, 0.03, (M + 3, 3)).astype(np.float32)
    mask = np.concatenate([rng.random(M) < 0.8, np.ones(3, bool)])
    s, r, m = G.contact_edges(pos, mask, M, 0.023)
    got = {(int(a), int(b)) for a, b, k in zip(np.asarray(s), np.asarray(r), np.asarray(m)) if k}
    assert got == _brute_contacts(pos, mask, M, 0.023)
    assert np.asarray(s).shape == (3 * M,)  # static candidate set


def test_node_features_layout_has_23_inputs():
    cfg = G.GraphConfig()
    tr = G.trajectory_from_tracks(D.demo_tracks(seed=1, frames=30, num_nodes=10, capacity=12), cfg)
    g = G.observed_graph(tr, 7, cfg)
    nodes = np.asarray(g.nodes)
    assert nodes.shape == (15, 23) and cfg.num_features == 23
    np.testing.assert_array_equal(nodes[:, :3], tr.positions[7])
    for h in range(6):  # v(t), v(t-1), ..., v(t-5)
        np.testing.assert_array_equal(nodes[:, 3 + 3 * h : 6 + 3 * h], tr.velocities[7 - h])
    np.testing.assert_array_equal(nodes[:12, 21:], [[1, 0]] * 12)
    np.testing.assert_array_equal(nodes[12:, 21:], [[0, 1]] * 3)
    # object edges from the adjacency, both directions
    adj = D.demo_tracks(seed=1, frames=30, num_nodes=10, capacity=12).adjacency[7]
    E = tr.object_senders.shape[1]
    es = {
        (int(a), int(b))
        for a, b, k in zip(
            np.asarray(g.senders[:E]), np.asarray(g.receivers[:E]), np.asarray(g.edge_mask[:E])
        )
        if k
    }
    assert es == {(j, i) for i, j in zip(*np.nonzero(adj))}
    assert all((b, a) in es for a, b in es)


def test_non_finite_positions_name_the_frame():
    t = D.demo_tracks(seed=0, frames=20, num_nodes=8, capacity=10)
    pos = t.positions.copy()
    pos[13, 4, 1] = np.nan
    bad = Tracks(
        pos,
        t.node_mask,
        t.adjacency,
        t.qe,
        t.iterations,
        t.fingertips,
        t.fingertip_valid,
        t.dt,
        t.method,
    )
    with pytest.raises(ValueError, match="frame 13.*node slot 4"):
        D.build_dataset([bad, t, t], names=["bad", "a", "b"])
    tips = t.fingertips.copy()
    tips[5, 2, 0] = np.inf
    bad = Tracks(
        t.positions,
        t.node_mask,
        t.adjacency,
        t.qe,
        t.iterations,
        tips,
        t.fingertip_valid,
        t.dt,
        t.method,
    )
    with pytest.raises(ValueError, match="frame 5.*fingertip 2"):
        G.trajectory_from_tracks(bad)
    # NaN in an empty (masked) slot is fine: trackers leave garbage there
    pos = t.positions.copy()
    pos[3, 9] = np.nan
    ok = Tracks(
        pos,
        t.node_mask,
        t.adjacency,
        t.qe,
        t.iterations,
        t.fingertips,
        t.fingertip_valid,
        t.dt,
        t.method,
    )
    G.trajectory_from_tracks(ok)


def test_split_is_16_2_2_and_seeded():
    a = D.split_trajectories(20, seed=3)
    assert [len(a[k]) for k in D.SPLITS] == [16, 2, 2]
    assert sorted(a["train"] + a["val"] + a["test"]) == list(range(20))
    assert a == D.split_trajectories(20, seed=3)
    assert a != D.split_trajectories(20, seed=4)


def test_normalisation_round_trip_and_range():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 7, 23)).astype(np.float32)
    x[..., 5] = 2.0  # constant feature keeps scale 1
    y = rng.normal(size=(50, 7, 3)).astype(np.float32)
    m = rng.random((50, 7)) < 0.7
    norm = G.fit_normalisation(x, m, y, m)
    xn = np.asarray(G.normalise_features(norm, x[m]))
    assert xn.min() >= -1e-6 and xn.max() <= 1 + 1e-6
    np.testing.assert_allclose(np.asarray(G.denormalise_features(norm, xn)), x[m], atol=1e-5)
    yn = G.normalise_targets(norm, y)
    np.testing.assert_allclose(np.asarray(G.denormalise_targets(norm, yn)), y, atol=1e-5)
    back = G.Normalisation.from_dict(norm.to_dict())
    for a, b in zip(back, norm):
        np.testing.assert_array_equal(a, b)


def test_standard_normalisation_is_the_z_score_of_present_rows():
    rng = np.random.default_rng(1)
    x = (rng.normal(size=(60, 7, 23)) * rng.uniform(1e-4, 2.0, 23) + rng.normal(size=23)).astype(
        np.float32
    )
    x[..., 4] = -3.0  # constant feature keeps scale 1
    y = (rng.normal(size=(60, 7, 3)) * [1e-3, 2e-3, 5e-4]).astype(np.float32)
    m = rng.random((60, 7)) < 0.6
    x[~m] = 1e3  # padding rows must not count
    norm = G.fit_normalisation(x, m, y, m, kind="standard")
    xn = np.asarray(G.normalise_features(norm, x[m]), np.float64)
    keep = np.arange(23) != 4
    np.testing.assert_allclose(xn[:, keep].mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(xn[:, keep].std(0), 1.0, rtol=1e-4)
    np.testing.assert_allclose(xn[:, 4], 0.0, atol=1e-6)
    yn = np.asarray(G.normalise_targets(norm, y[m]), np.float64)
    np.testing.assert_allclose(yn.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(yn.std(0), 1.0, rtol=1e-4)
    with pytest.raises(ValueError, match="unknown normalisation"):
        G.fit_normalisation(x, m, y, m, kind="zscore")


def test_dataset_labels_and_round_trip(tmp_path):
    tracks = [D.demo_tracks(seed=i, frames=25, num_nodes=8, capacity=10) for i in range(3)]
    ds = D.build_dataset(
        tracks, seed=0, trim_slots=False
    )  # slot layout of the tracks (trimming: below)
    assert ds.num_samples == 3 * 24
    tr = G.trajectory_from_tracks(tracks[1], ds.graph_cfg)
    i = np.flatnonzero((ds.trajectory == 1) & (ds.frame == 10))[0]
    np.testing.assert_allclose(
        ds.targets[i, :10], tr.velocities[11, :10]
    )  # label: next frame's velocity
    assert ds.target_mask[i, :8].all() and not ds.target_mask[i, 8:].any()  # present objects only
    # edges compacted but the same set as the observed graph
    g = G.observed_graph(tr, 10, ds.graph_cfg)
    want = {
        (int(a), int(b))
        for a, b, k in zip(np.asarray(g.senders), np.asarray(g.receivers), np.asarray(g.edge_mask))
        if k
    }
    got = {
        (int(a), int(b)) for a, b, k in zip(ds.senders[i], ds.receivers[i], ds.edge_mask[i]) if k
    }
    assert want == got
    # min-max normalisation fitted on the training split only (plain NumPy over its present nodes)
    tr_idx = ds.indices("train")
    assert set(ds.trajectory[tr_idx]) == set(ds.split["train"])
    x_train = ds.nodes[tr_idx][ds.node_mask[tr_idx]]
    y_train = ds.targets[tr_idx][ds.target_mask[tr_idx]]
    np.testing.assert_array_equal(ds.normalisation.feature_min, x_train.min(0))
    np.testing.assert_array_equal(ds.normalisation.feature_max, x_train.max(0))
    np.testing.assert_array_equal(ds.normalisation.target_min, y_train.min(0))
    np.testing.assert_array_equal(ds.normalisation.target_max, y_train.max(0))
    x_all = ds.nodes[ds.node_mask]
    assert not (
        np.array_equal(x_all.min(0), x_train.min(0))
        and np.array_equal(x_all.max(0), x_train.max(0))
    )
    D.save_dataset(tmp_path / "ds.npz", ds)
    back = D.load_dataset(tmp_path / "ds.npz")
    for k in ("nodes", "targets", "senders", "edge_mask", "trajectory"):
        np.testing.assert_array_equal(getattr(back, k), getattr(ds, k))
    assert back.split == ds.split and back.graph_cfg == ds.graph_cfg
    for a, b in zip(back.normalisation, ds.normalisation):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(back.trajectories[2].positions, ds.trajectories[2].positions)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz"):
        D.load_dataset(tmp_path / "bad.npz")


def test_concatenated_batch_offsets_nodes():
    rng = np.random.default_rng(1)
    B, N, E = 3, 5, 4
    g = G.Graph(
        rng.random((B, N, 2)),
        rng.integers(0, N, (B, E)),
        rng.integers(0, N, (B, E)),
        np.ones((B, N), bool),
        np.ones((B, E), bool),
    )
    c = G.concatenate_graphs(g)
    assert c.nodes.shape == (B * N, 2)
    for b in range(B):
        np.testing.assert_array_equal(
            np.asarray(c.senders[b * E : (b + 1) * E]), g.senders[b] + b * N
        )
        np.testing.assert_array_equal(np.asarray(c.nodes[b * N : (b + 1) * N]), g.nodes[b])


def test_unused_tracker_slots_are_trimmed_without_changing_predictions():
    """A tracker with 40 slots that uses 10 gives graphs of 16 + 3 nodes (slots rounded up to 8);
    the features, labels, normalisation and a model's velocities of the used slots are those of the
    untrimmed dataset (fingertips renumbered from 40-42 to 16-18)."""
    import jax

    from deformjax.dynamics import models

    tracks = [D.demo_tracks(seed=i, frames=20, num_nodes=10, capacity=40) for i in range(3)]
    assert D.used_slots(tracks) == 16
    full = D.build_dataset(tracks, seed=0, trim_slots=False)
    trim = D.build_dataset(tracks, seed=0)
    assert full.nodes.shape[1] == 43 and trim.nodes.shape[1] == 19
    keep = np.r_[0:16, 40:43]  # used slots, then the fingertips
    np.testing.assert_array_equal(trim.nodes, full.nodes[:, keep])
    np.testing.assert_array_equal(trim.node_mask, full.node_mask[:, keep])
    np.testing.assert_array_equal(trim.targets, full.targets[:, keep])
    for a, b in zip(trim.normalisation, full.normalisation):
        np.testing.assert_array_equal(a, b)
    renumber = np.full(43, -1)
    renumber[keep] = np.arange(19)
    for i in (0, 25, 50):
        e_full = {
            (renumber[s], renumber[r])
            for s, r, m in zip(full.senders[i], full.receivers[i], full.edge_mask[i])
            if m
        }
        e_trim = {
            (s, r) for s, r, m in zip(trim.senders[i], trim.receivers[i], trim.edge_mask[i]) if m
        }
        assert e_full == e_trim and (-1, -1) not in e_full
    cfg = models.ModelConfig.small()
    params = models.init_params(cfg, jax.random.key(0))
    for i in (5, 30):
        g_full = jax.tree.map(lambda a: a[0], full.graphs(np.array([i]))[0])
        g_trim = jax.tree.map(lambda a: a[0], trim.graphs(np.array([i]))[0])
        v_full = np.asarray(
            models.apply(cfg, params, G.normalise_graph(full.normalisation, g_full))
        )
        v_trim = np.asarray(
            models.apply(cfg, params, G.normalise_graph(trim.normalisation, g_trim))
        )
        np.testing.assert_allclose(v_trim, v_full[keep], atol=1e-5)


def test_a_reused_tracker_slot_is_differentiated_per_run_of_presence():
    """A slot empty for one frame and then refilled 3 cm away (another node) must not get a
    velocity jump from a filter window across the gap; labels next to the gap stay those of the
    smooth motion, the empty frame's velocity repeats the refilled node's first one, and a run too
    short for
    the filter is dropped from the slot's presence (with its edges)."""
    base = D.demo_tracks(seed=3, frames=60, num_nodes=8, capacity=10)
    cfg = G.GraphConfig()
    clean = G.trajectory_from_tracks(base, cfg)
    pos = base.positions.copy()
    mask = base.node_mask.copy()
    m = int(np.flatnonzero(mask.all(axis=0))[0])
    mask[30, m] = False
    pos[30, m] = np.nan  # garbage in the empty frame
    pos[31:, m] += np.float32([0.03, 0, 0])  # another node from frame 31 on
    mask[45:47, m2 := int(np.flatnonzero(mask.all(axis=0))[1])] = False
    mask[47:49, m2] = True  # a 2-frame run between gaps ...
    mask[49:51, m2] = False  # ... too short for a velocity
    adj = base.adjacency.copy()
    tr = G.trajectory_from_tracks(
        Tracks(
            pos,
            mask,
            adj,
            base.qe,
            base.iterations,
            base.fingertips,
            base.fingertip_valid,
            base.dt,
            base.method,
        ),
        cfg,
    )
    v, cv = tr.velocities[:, m], clean.velocities[:, m]
    # each run is smooth motion: the velocities match the clean slot's up to the shorter windows
    # at the runs' ends (same motion, shifted by 3 cm), never the 0.16 m/s that a window across
    # the gap gives
    assert np.abs(v - cv).max() < 0.02 and np.abs(cv).max() < 0.05
    for t in (25, 28, 29, 31, 33):
        y, ymask = G.labels_at(tr, t)
        assert bool(ymask[m]) == (t + 1 != 30 and t != 30)
        if ymask[m]:
            np.testing.assert_allclose(y[m], cv[t + 1], atol=0.02)
    h = np.asarray(G.history_at(tr.velocities, 33, cfg.history))[m]  # frames 33, 32, ..., 28
    np.testing.assert_array_equal(h[3], v[31])  # the empty frame repeats v(31)
    np.testing.assert_array_equal(h[4:], v[[29, 28]])  # before it: the slot's earlier run
    # the 2-frame run is gone: no presence, no edges, no labels
    assert not tr.node_mask[47:49, m2].any()
    for t in (47, 48):
        touches = (tr.object_senders[t] == m2) | (tr.object_receivers[t] == m2)
        assert not (touches & tr.object_edge_mask[t]).any()
        assert not bool(G.labels_at(tr, t)[1][m2])
    # slots present throughout keep the velocities of one filter over the trajectory. The two
    # paths filter different array layouts, so their float32 sums may round apart by a few ulps of
    # the largest velocity (CPU-dependent); any real difference (a window across a gap) is >1e-3.
    kept, ref = (np.delete(x.velocities, [m, m2], axis=1) for x in (tr, clean))
    np.testing.assert_allclose(
        kept, ref, rtol=0, atol=8 * np.finfo(np.float32).eps * np.abs(ref).max()
    )

"""The relational model's rest geometry (``ModelConfig.rest_geometry`` / ``rest_displacement``):
the rest frames against a loop, the features against a NumPy reference, translation and padding
invariance, what a rollout and a training sample are given, old configurations."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deformjax.dynamics import data as D
from deformjax.dynamics import graph as G
from deformjax.dynamics import models, relational, rollouts
from deformjax.dynamics.trajectory import rest_frames

CFG = G.GraphConfig()
M = 12
BOTH = models.ModelConfig.small("relational", rest_geometry=True, rest_displacement=True)
EDGES = dataclasses.replace(BOTH, rest_displacement=False)
STRAIN = dataclasses.replace(BOTH, rest_geometry=False, rest_strain=True)
CFGS = pytest.mark.parametrize("cfg", [BOTH, EDGES, STRAIN], ids=["edges+nodes", "edges", "strain"])


def _tracks():
    return D.demo_tracks(seed=3, frames=40, num_nodes=10, capacity=M, noise_m=2e-4)


@pytest.fixture(scope="module")
def view():
    """A trajectory as the rest-geometry model sees it (finite differences, rest frames)."""
    traj = G.trajectory_from_tracks(_tracks(), CFG, object_edge_capacity_=60)
    return relational.model_view(traj, BOTH)


@pytest.fixture(scope="module")
def params():
    return {cfg: models.init_params(cfg, jax.random.key(7)) for cfg in (BOTH, EDGES, STRAIN)}


def _norm(F):
    """A z-score that does not depend on a shift of the scene: positions scaled by 2 cm, not
    centred."""
    return G.Normalisation(
        np.zeros(F, np.float32), np.r_[np.full(3, 0.02), np.full(F - 3, 0.003)].astype(np.float32),
        np.zeros(3, np.float32), np.full(3, 0.003, np.float32),
    )  # fmt: skip


def _graph(traj, t, shift=(0.0, 0.0, 0.0)):
    moved = traj.replace(positions=traj.positions + np.float32(shift))
    g = G.observed_graph(moved, t, CFG)
    return G.normalise_graph(_norm(g.nodes.shape[1]), g)


def test_rest_frames_match_a_loop():
    rng = np.random.default_rng(0)
    mask = rng.random((2, 30, 7)) < 0.7
    mask[:, :, 0] = True  # a node present throughout: rest frame 0
    want = np.zeros(mask.shape, np.int64)
    for b in range(2):
        for n in range(7):
            start = 0
            for t in range(30):
                if mask[b, t, n] and (t == 0 or not mask[b, t - 1, n]):
                    start = t
                want[b, t, n] = start if mask[b, t, n] else t
    np.testing.assert_array_equal(rest_frames(mask), want)
    np.testing.assert_array_equal(rest_frames(mask[1]), want[1])
    assert not rest_frames(mask)[:, :, 0].any()


def test_model_view_adds_rest_frames_only_when_asked(view):
    plain = G.trajectory_from_tracks(_tracks(), CFG, object_edge_capacity_=60)
    assert relational.model_view(plain, models.ModelConfig.relational()).rest_frames is None
    np.testing.assert_array_equal(view.rest_frames, rest_frames(plain.node_mask))
    np.testing.assert_array_equal(view.positions, plain.positions)


def test_graph_offsets_are_displacements_from_frame_0(view):
    g = G.observed_graph(view, 25, CFG)
    off = np.asarray(g.rest_offsets)
    present = np.asarray(view.node_mask[25, :M] & view.node_mask[0, :M])
    assert present.sum() >= 8  # the demo's nodes are tracked from frame 0
    want = view.positions[25, :M] - view.positions[0, :M]
    # one float32 subtraction, the same in both
    np.testing.assert_allclose(off[:M][present], want[present], atol=1e-7)
    assert not off[M:].any() and not off[:M][~np.asarray(view.node_mask[25, :M])].any()
    # normalised by the positions' scale (2 cm), like their differences
    gn = G.normalise_graph(_norm(g.nodes.shape[1]), g)
    np.testing.assert_allclose(np.asarray(gn.rest_offsets), off / 0.02, rtol=1e-6)


def _reference_forward(p, g, cfg):
    """The model written literally in NumPy float64 (concatenations, a dense incidence sum),
    with the rest geometry: the edges' rest displacement x_u^0 - x_v^0 = d - (off_u - off_v) and
    its length, or the strain off_u - off_v and its length; the nodes' displacement from
    rest."""

    def mlp(prefix, x):
        n = sum(name.startswith(prefix + "_") for name in p)
        for i in range(n):
            layer = p[f"{prefix}_{i}"]
            x = x @ np.float64(layer["kernel"]) + np.float64(layer["bias"])
            x = np.maximum(x, 0.0) if i < n - 1 else x
        return x

    x, off = np.float64(g.nodes), np.float64(g.rest_offsets)
    s, r, emask = np.asarray(g.senders), np.asarray(g.receivers), np.asarray(g.edge_mask)
    pos, vel, kind = x[:, :3], x[:, 3:-2], x[:, -2:]
    node = [vel, kind] + ([off] if cfg.rest_displacement else [])
    h = mlp("node_encoder", np.concatenate(node, axis=1))
    d = pos[s] - pos[r]
    edge = [d, np.sqrt((d**2).sum(-1, keepdims=True) + 1e-12), vel[s, :3] - vel[r, :3], kind[s]]
    if cfg.rest_geometry:
        d0 = d - (off[s] - off[r])
        edge += [d0, np.sqrt((d0**2).sum(-1, keepdims=True) + 1e-12)]
    if cfg.rest_strain:
        strain = off[s] - off[r]
        edge += [strain, np.sqrt((strain**2).sum(-1, keepdims=True) + 1e-12)]
    e = mlp("edge_encoder", np.concatenate(edge, axis=1))
    incidence = ((r[None, :] == np.arange(len(x))[:, None]) & emask[None, :]).astype(np.float64)
    for k in range(cfg.propagation_steps):
        e = e + mlp(f"edge_update{k}", np.c_[e, h[r], h[s]])
        h = h + mlp(f"node_update{k}", np.c_[h, incidence @ e])
    return mlp("decoder", h) * np.asarray(g.node_mask)[:, None]


@CFGS
def test_forward_matches_a_numpy_reference(view, params, cfg):
    g = _graph(view, 20)
    assert bool(jnp.any(g.edge_mask[g.senders >= M]))  # contact edges are present
    got = np.asarray(models.apply(cfg, params[cfg], g))
    want = _reference_forward(params[cfg], g, cfg)
    # float32 against float64 through ~10 layers of width 32: agreement to ~1e-5 of the scale
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5 * np.abs(want).max())


@CFGS
def test_the_rest_shape_reaches_the_output(view, params, cfg):
    g = _graph(view, 20)
    y = models.apply(cfg, params[cfg], g)
    # the same current geometry, another rest shape: every object node's rest 5 mm (0.25 of the
    # 2 cm scale) along a node-dependent direction
    other = g._replace(
        rest_offsets=g.rest_offsets + 0.25 * jnp.sin(jnp.arange(45.0)).reshape(-1, 3)
    )
    y_other = models.apply(cfg, params[cfg], other)
    # far above the float32 agreement of the reference test (1e-5 of the scale)
    assert float(jnp.abs(y_other - y).max()) > 1e-3 * float(jnp.abs(y).max())


@CFGS
def test_translation_invariant(view, params, cfg):
    a, b = _graph(view, 20), _graph(view, 20, shift=(0.05, -0.03, 0.2))
    np.testing.assert_allclose(b.rest_offsets, a.rest_offsets, atol=2e-5)  # float32 at 0.5 m
    ya, yb = models.apply(cfg, params[cfg], a), models.apply(cfg, params[cfg], b)
    # the shift enters only through float32 differences of positions ~10 (normalised) apart
    np.testing.assert_allclose(ya, yb, rtol=1e-4, atol=1e-5 * float(jnp.abs(ya).max()))


def test_padding_changes_nothing(view, params):
    g = _graph(view, 25)
    n, F = g.nodes.shape
    padded = G.Graph(
        jnp.concatenate([g.nodes, jnp.ones((5, F))]),
        jnp.concatenate([g.senders, jnp.zeros(7, jnp.int32)]),
        jnp.concatenate([g.receivers, jnp.full(7, 3, jnp.int32)]),
        jnp.concatenate([g.node_mask, jnp.zeros(5, bool)]),
        jnp.concatenate([g.edge_mask, jnp.zeros(7, bool)]),
        rest_offsets=jnp.concatenate([g.rest_offsets, jnp.ones((5, 3))]),
    )
    y, yp = models.apply(BOTH, params[BOTH], g), models.apply(BOTH, params[BOTH], padded)
    # same values, summation order of the segment sum aside
    np.testing.assert_allclose(yp[:n], y, rtol=1e-5, atol=1e-6 * float(jnp.abs(y).max()))
    assert float(jnp.abs(yp[n:]).max()) == 0.0
    # a batch of two graphs concatenated keeps each graph's rest offsets on its own nodes
    both = G.concatenate_graphs(jax.tree.map(lambda a, b: jnp.stack([a, b]), g, g))
    yb = models.apply(BOTH, params[BOTH], both)
    np.testing.assert_allclose(yb[n:], y, rtol=1e-5, atol=1e-6 * float(jnp.abs(y).max()))


def test_strain_normalisation_z_scores_the_displacements_from_rest(view):
    trajs = G.stack_trajectories([view])
    plain = relational.fit_normalisation(trajs, "velocity")
    norm = relational.fit_normalisation(trajs, "velocity", rest_scale=True)
    F = plain.feature_min.shape[0]
    np.testing.assert_array_equal(norm.feature_max[:F], plain.feature_max)  # the features' own
    # the reference: RMS over every present object node of frames 0..T-2 (the samples' frames)
    off = view.positions[:-1, :M] - view.positions[0, :M]
    present = view.node_mask[:-1, :M]
    rms = np.sqrt(np.mean(np.float64(off[present]) ** 2, axis=0))
    np.testing.assert_allclose(norm.feature_max[F:], rms, rtol=1e-5)  # float32 storage
    assert not norm.feature_min[F:].any()
    g = G.observed_graph(view, 25, CFG)
    np.testing.assert_allclose(
        G.normalise_graph(norm, g).rest_offsets, g.rest_offsets / norm.feature_max[F:], rtol=1e-6
    )
    # the node features are normalised as without the extra entries (one code path: exact)
    np.testing.assert_array_equal(
        G.normalise_graph(norm, g).nodes, G.normalise_graph(plain, g).nodes
    )


def test_training_samples_see_the_noisy_position_against_the_true_rest(view):
    trajs = G.stack_trajectories([view])
    g, _, _ = relational.noisy_sample(trajs, 0, 20, jax.random.key(0), 0.0, "velocity")
    np.testing.assert_array_equal(g.rest_offsets, G.observed_graph(view, 20, CFG).rest_offsets)
    noisy, _, _ = relational.noisy_sample(trajs, 0, 20, jax.random.key(0), 0.01, "velocity")
    moved = np.asarray(noisy.nodes[:M, :3] - g.nodes[:M, :3])  # the noise on the positions
    # the rest shape is observed, never noised: the offsets move with the positions
    np.testing.assert_allclose(noisy.rest_offsets[:M] - g.rest_offsets[:M], moved, atol=1e-7)
    assert np.abs(moved).max() > 1e-5


def test_a_rollout_reads_the_rest_shape_of_observed_frames_only():
    T, N, period = 20, 4, 5
    pos = np.arange(T * N * 2, dtype=np.float32).reshape(T, N, 2)
    mask = np.ones((T, N), bool)
    mask[:3, 1] = False  # appears at frame 3, between observations 0 and 5
    mask[10:12, 2] = False  # empties and refills at frame 12, observed first at 15
    traj = G.Trajectory(
        pos, np.zeros_like(pos), mask, np.zeros((T, 1), np.int32), np.zeros((T, 1), np.int32),
        np.zeros((T, 1), bool), np.float32(1 / 30), G.GraphLayout(3, 1, 2, 0, 1.0),
        rest_frames=rest_frames(mask),
    )  # fmt: skip
    for t in range(T):
        rest = np.asarray(rollouts._observed_rest(traj, jnp.int32(t), period))
        last = t - t % period
        first = {0: 0, 1: 0 if last == 0 else 5, 2: 15 if last >= 15 else (10 if last == 10 else 0)}
        for n, f in first.items():
            if mask[last, n]:
                np.testing.assert_array_equal(rest[n], pos[f, n], err_msg=f"t={t} node {n}")
    # free-running: every node's rest shape is frame 0's
    free = np.asarray(rollouts._observed_rest(traj, jnp.int32(17), 100))
    np.testing.assert_array_equal(free, pos[0])


def test_configuration_checks_and_old_configurations():
    old = models.ModelConfig.relational().to_dict()
    for key in ("rest_geometry", "rest_displacement", "rest_strain"):
        old.pop(key)
    back = models.ModelConfig.from_dict(old)  # saved before the options existed: both off
    assert not back.rest_geometry and not back.rest_displacement and not back.uses_rest_shape
    with pytest.raises(ValueError, match="rest_geometry"):
        models.ModelConfig.thesis("propnet", rest_geometry=True)
    with pytest.raises(ValueError, match="rest_displacement"):
        models.ModelConfig.relational(rest_displacement=1)
    with pytest.raises(ValueError, match="exclude each other"):
        models.ModelConfig.relational(rest_geometry=True, rest_strain=True)


def test_a_graph_without_rest_shape_is_refused(view, params):
    g = _graph(view, 20)._replace(rest_offsets=None)
    with pytest.raises(ValueError, match="rest shape"):
        models.apply(EDGES, params[EDGES], g)


@pytest.mark.slow  # one short training of the small model with its compile: ~20 s on 2 cores
def test_strain_model_trains_saves_and_rolls_out(tmp_path):
    from deformjax import dynamics

    ds = D.build_dataset(
        [D.demo_tracks(seed=s, frames=30, num_nodes=10, capacity=M) for s in range(3)],
        split={"train": [0], "val": [1], "test": [2]},
    )
    cfg = models.ModelConfig.small("relational", rest_strain=True, rest_displacement=True)
    tcfg = dynamics.TrainConfig(epochs=1, batch_size=4, velocity_noise_mps=1e-3)
    res = dynamics.train(ds, cfg, tcfg, tmp_path / "run", progress=False)
    F = ds.layout.num_features
    assert res.normalisation.feature_max.shape == (F + 3,)  # the offsets' own z-score
    model = dynamics.load_model(tmp_path / "run")
    assert model.model_cfg == cfg
    for a, b in zip(model.normalisation, res.normalisation, strict=True):
        np.testing.assert_array_equal(a, b)
    got = dynamics.rollout(cfg, model.params, model.normalisation, ds.trajectories[2], 10)
    want = dynamics.rollout(cfg, res.best_params, res.normalisation, ds.trajectories[2], 10)
    np.testing.assert_array_equal(got.positions, want.positions)  # same parameters, same path
    assert np.isfinite(got.rmse_m).all()

"""The relational model (deformjax.dynamics.relational): a NumPy reference of its forward pass,
translation invariance, padding, finite differences, GNS noise, and a short training run."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deformjax import dynamics
from deformjax.dynamics import data as D
from deformjax.dynamics import graph as G
from deformjax.dynamics import models, relational, relational_training
from deformjax.dynamics.rollouts import LabelVelocity, rollout_trajectory

CFG = G.GraphConfig()
MODEL = models.ModelConfig.small("relational")
M = 12


@pytest.fixture(scope="module")
def traj():
    tracks = D.demo_tracks(seed=3, frames=40, num_nodes=10, capacity=M, noise_m=2e-4)
    return relational.with_finite_differences(
        G.trajectory_from_tracks(tracks, CFG, object_edge_capacity_=60)
    )


@pytest.fixture(scope="module")
def params():
    return models.init_params(MODEL, jax.random.key(2))


def _normalised(traj, t, shift=(0.0, 0.0, 0.0)):
    """The graph of frame t with every position shifted by ``shift`` (m), normalised with a
    z-score that does not depend on the shift (positions scaled, not centred, by 2 cm)."""
    g = G.observed_graph(traj.replace(positions=traj.positions + np.float32(shift)), t, CFG)
    F = g.nodes.shape[1]
    norm = G.Normalisation(
        np.zeros(F, np.float32), np.r_[np.full(3, 0.02), np.full(F - 3, 0.003)].astype(np.float32),
        np.zeros(3, np.float32), np.full(3, 0.003, np.float32),
    )  # fmt: skip
    return G.normalise_graph(norm, g)


def _reference_forward(
    p, nodes, senders, receivers, node_mask, edge_mask, steps, orientations=None
):
    """The model written literally in NumPy float64: concatenations, a dense incidence sum;
    with ``orientations`` [N, 3] the contact-orientation features (sender's direction, the
    receiver's signed distance along it)."""

    def mlp(prefix, x):  # ReLU between layers, none after the last
        n = sum(name.startswith(prefix + "_") for name in p)
        for i in range(n):
            x = x @ np.float64(p[f"{prefix}_{i}"]["kernel"]) + np.float64(
                p[f"{prefix}_{i}"]["bias"]
            )
            x = np.maximum(x, 0.0) if i < n - 1 else x
        return x

    x = np.float64(nodes)
    pos, vel, kind = x[:, :3], x[:, 3:-2], x[:, -2:]
    h = mlp("node_encoder", np.c_[vel, kind])
    d = pos[senders] - pos[receivers]
    dist = np.sqrt((d**2).sum(-1, keepdims=True) + 1e-12)
    edge = [d, dist, vel[senders, :3] - vel[receivers, :3], kind[senders]]
    if orientations is not None:
        n = np.float64(orientations)[senders]
        edge += [n, np.einsum("ed,ed->e", pos[receivers] - pos[senders], n)[:, None]]
    e = mlp("edge_encoder", np.concatenate(edge, axis=1))
    incidence = (receivers[None, :] == np.arange(len(x))[:, None]) & edge_mask[None, :]
    for k in range(steps):
        cat = np.c_[e, h[receivers], h[senders]]
        e = e + mlp(f"edge_update{k}", cat)
        h = h + mlp(f"node_update{k}", np.c_[h, incidence.astype(np.float64) @ e])
    return mlp("decoder", h) * node_mask[:, None]


def test_forward_matches_a_numpy_reference(traj, params):
    g = _normalised(traj, 20)
    got = np.asarray(models.apply(MODEL, params, g))
    want = _reference_forward(
        params, *(np.asarray(a) for a in g[:5]), steps=MODEL.propagation_steps
    )
    # float32 against float64 through ~10 layers of width 32: agreement to ~1e-5 of the scale
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5 * np.abs(want).max())


# fingertip 0 turned about x by A, fingertip 1 about y by B, fingertip 2 not turned; quaternions
# (w, x, y, z) scaled by 2 (gap-filled poses need not be unit). Turning e_z about x by A gives
# (0, -sin A, cos A), about y by B (sin B, 0, cos B); the pad presses along -e_z.
A, B = 0.7, -1.1
QUATERNIONS = 2.0 * np.array(
    [[np.cos(A / 2), np.sin(A / 2), 0, 0], [np.cos(B / 2), 0, np.sin(B / 2), 0], [1, 0, 0, 0]]
)
PRESSING = -np.array([[0, -np.sin(A), np.cos(A)], [np.sin(B), 0, np.cos(B)], [0, 0, 1]])
MODEL_ORIENTED = dataclasses.replace(MODEL, contact_orientation=True)


def _turned_tracks():
    tracks = D.demo_tracks(seed=3, frames=40, num_nodes=10, capacity=M, noise_m=2e-4)
    tips = np.array(tracks.fingertips)
    tips[:, :, 3:] = QUATERNIONS
    return dataclasses.replace(tracks, fingertips=tips)


@pytest.fixture(scope="module")
def turned():
    return relational.with_finite_differences(
        G.trajectory_from_tracks(_turned_tracks(), CFG, object_edge_capacity_=60)
    )


def test_pressing_directions_of_known_quaternions(turned):
    # float32 unit vectors: ~1e-7
    np.testing.assert_allclose(turned.contact_normals, np.broadcast_to(PRESSING, (40, 3, 3)),
                               atol=1e-6)  # fmt: skip
    g = G.observed_graph(turned, 20, CFG)
    orient = np.asarray(g.orientations)
    assert orient.shape == (M + 3, 3) and not orient[:M].any()  # object rows: no direction
    np.testing.assert_array_equal(orient[M:], turned.contact_normals[20])


def test_contact_orientation_features_match_a_numpy_reference(turned):
    p = models.init_params(MODEL_ORIENTED, jax.random.key(4))
    g = _normalised(turned, 20)
    assert bool(jnp.any(g.edge_mask[g.senders >= M]))  # contact edges are present
    got = np.asarray(models.apply(MODEL_ORIENTED, p, g))
    arrays = [np.asarray(a) for a in g[:5]]
    want = _reference_forward(p, *arrays, MODEL.propagation_steps, np.asarray(g.orientations))
    # as test_forward_matches_a_numpy_reference
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5 * np.abs(want).max())
    # the directions reach the output: reversing them moves the prediction by well over the
    # float32 agreement above (10x its atol; a random initialisation's few contact edges give a
    # small but real change)
    flipped = np.asarray(models.apply(MODEL_ORIENTED, p, g._replace(orientations=-g.orientations)))
    assert np.abs(flipped - got).max() > 1e-4 * np.abs(got).max()


def test_tracks_without_orientation_are_unchanged_and_refused_by_the_option(turned, params):
    tracks = _turned_tracks()
    positions_only = dataclasses.replace(tracks, fingertips=np.asarray(tracks.fingertips)[..., :3])
    plain = G.trajectory_from_tracks(positions_only, CFG, object_edge_capacity_=60)
    flat = dataclasses.replace(
        tracks,
        positions=np.asarray(tracks.positions)[..., :2],
        fingertips=np.asarray(tracks.fingertips)[..., :2],
    )
    flat_traj = G.trajectory_from_tracks(flat, CFG, object_edge_capacity_=60)
    assert plain.contact_normals is None and flat_traj.contact_normals is None
    assert G.observed_graph(flat_traj, 20, CFG).orientations is None
    # 3-D positions only: the same trajectory as with poses, without the directions
    full = G.trajectory_from_tracks(tracks, CFG, object_edge_capacity_=60)
    for k in G.Trajectory.ARRAYS:
        np.testing.assert_array_equal(getattr(plain, k), getattr(full, k))
    # the model without the option ignores the directions (one code path: exact)
    g = _normalised(turned, 20)
    np.testing.assert_array_equal(
        models.apply(MODEL, params, g), models.apply(MODEL, params, g._replace(orientations=None))
    )
    p = models.init_params(MODEL_ORIENTED, jax.random.key(4))
    with pytest.raises(ValueError, match="orientations"):
        models.apply(MODEL_ORIENTED, p, g._replace(orientations=None))
    ds = D.build_dataset([positions_only, _shifted(positions_only)], CFG, split=SPLIT)
    with pytest.raises(ValueError, match="fingertip orientations"):
        relational_training._check(MODEL_ORIENTED, dynamics.TrainConfig(), ds)
    with pytest.raises(ValueError, match="contact_orientation"):
        models.ModelConfig.thesis("propnet", contact_orientation=True)


SPLIT = {"train": [0], "val": [1], "test": []}


def test_dataset_files_keep_the_pressing_directions(tmp_path):
    tracks = _turned_tracks()
    ds = D.build_dataset([tracks, _shifted(tracks)], CFG, split=SPLIT)
    D.save_dataset(tmp_path / "dataset.npz", ds)
    back = D.load_dataset(tmp_path / "dataset.npz")
    for a, b in zip(ds.trajectories, back.trajectories, strict=True):
        np.testing.assert_array_equal(b.contact_normals, a.contact_normals)
    relational_training._check(MODEL_ORIENTED, dynamics.TrainConfig(), back)  # accepted


def _shifted(tracks):
    """The same tracks 1 cm further from the camera (a second, distinct trajectory)."""
    return dataclasses.replace(tracks, positions=np.asarray(tracks.positions) + np.float32(0.01))


def test_translation_invariant_unlike_propnet(traj, params):
    a, b = _normalised(traj, 20), _normalised(traj, 20, shift=(0.05, -0.03, 0.2))
    ya, yb = models.apply(MODEL, params, a), models.apply(MODEL, params, b)
    # the shift enters only through differences of positions ~10 (normalised) apart: float32
    # rounding of those differences, ~1e-6 relative
    np.testing.assert_allclose(ya, yb, rtol=1e-4, atol=1e-5 * float(jnp.abs(ya).max()))
    prop = models.ModelConfig.small("propnet")
    pp = models.init_params(prop, jax.random.key(0))
    pa, pb = models.apply(prop, pp, a), models.apply(prop, pp, b)
    assert float(jnp.abs(pa - pb).max()) > 1e-3 * float(jnp.abs(pa).max())


def test_padding_changes_nothing(traj, params):
    g = _normalised(traj, 25)
    padded = G.Graph(
        jnp.concatenate([g.nodes, jnp.ones((5, g.nodes.shape[1]))]),
        jnp.concatenate([g.senders, jnp.zeros(7, jnp.int32)]),
        jnp.concatenate([g.receivers, jnp.full(7, 3, jnp.int32)]),
        jnp.concatenate([g.node_mask, jnp.zeros(5, bool)]),
        jnp.concatenate([g.edge_mask, jnp.zeros(7, bool)]),
    )
    y, yp = models.apply(MODEL, params, g), models.apply(MODEL, params, padded)
    n = g.nodes.shape[0]
    # same values, summation order of the segment sum aside
    np.testing.assert_allclose(yp[:n], y, rtol=1e-5, atol=1e-6 * float(jnp.abs(y).max()))
    assert float(jnp.abs(yp[n:]).max()) == 0.0


def test_finite_differences_integrate_back_exactly(traj):
    # Eq. 4.2 with the labels reproduces the positions: the cheating-model rollout, free-running
    pos, rmse = rollout_trajectory(LabelVelocity(), jnp.asarray(traj.velocities), traj, 40)
    both = traj.node_mask[1:, :M] & traj.node_mask[:-1, :M]
    step = traj.positions[:-1, :M] + traj.dt_s * traj.velocities[1:, :M]
    # float32: v = (x1 - x0) / dt then x0 + dt v rounds at ~1e-7 m on 0.45 m coordinates
    np.testing.assert_allclose(step[both], traj.positions[1:, :M][both], atol=1e-6)
    assert float(np.max(rmse)) < 5e-6  # 40 frames of the same rounding
    assert np.all(traj.velocities[0] == 0.0)


def test_next_contact_motion_is_the_forward_difference(traj):
    nxt = relational.with_finite_differences(traj, "next")
    pos, dt = np.float64(traj.positions), np.float64(traj.dt_s)
    # the fingertips' rows at t hold (x(t+1) - x(t)) / dt; float32 rounding of 0.45 m
    # coordinates differenced at 30 Hz: ~6e-8 m / dt, ~2e-6 m/s
    want = (pos[1:, M:] - pos[:-1, M:]) / dt
    np.testing.assert_allclose(nxt.velocities[:-1, M:], want, atol=1e-5)
    np.testing.assert_array_equal(nxt.velocities[-1, M:], traj.velocities[-1, M:])
    np.testing.assert_array_equal(nxt.velocities[:, :M], traj.velocities[:, :M])  # object: v(t)
    # a stack of trajectories shifts each along its own time axis
    both = relational.with_finite_differences(G.stack_trajectories([traj, traj]), "next")
    np.testing.assert_array_equal(both.velocities[1], nxt.velocities)
    # the history of a fingertip at t: its motion into t+1, then v(t), v(t-1), ...
    hist = np.asarray(G.history_at(nxt.velocities, 20, CFG.history))[M:]
    np.testing.assert_array_equal(hist[:, 1:], np.asarray(G.history_at(traj.velocities, 20, 4))[M:])
    with pytest.raises(ValueError, match="contact_motion"):
        relational.with_finite_differences(traj, "future")


@dataclasses.dataclass(frozen=True)
class _FollowFingertip:
    """Every node moves with contact node 0's newest velocity slot, as a rollout hands it."""

    def __call__(self, args, graph, t):
        v = graph.nodes[M, 3:6]  # row M: the first contact node; columns 3:6: its newest velocity
        return jnp.broadcast_to(v, graph.nodes[:, :3].shape)


def test_rollout_hands_the_fingertip_motion_into_the_predicted_frame(traj):
    view = relational.model_view(traj, models.ModelConfig.relational(contact_motion="next"))
    pos, _ = rollout_trajectory(_FollowFingertip(), None, view, 40)  # free-running
    tip = np.float64(traj.positions[:, M])
    # object node 0 moved by the fingertip's displacement of the same frame, t -> t+1, in every
    # frame (float32 rounding of 0.45 m coordinates: ~1e-7 m per step, 40 steps)
    np.testing.assert_allclose(
        np.diff(np.float64(pos[:, 0]), axis=0), np.diff(tip, axis=0), atol=2e-6
    )


def test_model_view_scales_the_contact_radius_only(traj):
    cfg = models.ModelConfig.small("relational", contact_motion="next", contact_radius_factor=2)
    raw = traj.replace(velocities=np.zeros_like(traj.velocities))  # any velocities: replaced
    view = relational.model_view(raw, cfg)
    assert view.layout.contact_radius == 2 * traj.layout.contact_radius
    np.testing.assert_array_equal(
        view.velocities, relational.with_finite_differences(traj, "next").velocities
    )
    np.testing.assert_array_equal(view.positions, traj.positions)
    # the contact edges of the view are those of the doubled radius, computed directly
    g = G.observed_graph(view, 20)
    pos = np.float64(traj.positions[20])
    d = np.linalg.norm(pos[M:, None] - pos[None, :M], axis=-1).ravel()  # contact-major
    want = (d < 2 * traj.layout.contact_radius) & np.tile(traj.node_mask[20, :M], 3)
    np.testing.assert_array_equal(np.asarray(g.edge_mask)[-3 * M :], want)
    assert relational.model_view(traj, MODEL).layout == traj.layout  # factor 1: the dataset's


def test_noise_is_a_random_walk_with_consistent_positions(traj):
    stacked = G.stack_trajectories([traj])
    sigma, t, H1 = 2e-3, 20, CFG.history + 1
    clean, y0, m0 = relational.noisy_sample(stacked, 0, t, jax.random.key(0), 0.0, "velocity")
    ref = G.observed_graph(traj, t, CFG)
    np.testing.assert_array_equal(clean.nodes, ref.nodes)
    keys = jax.random.split(jax.random.key(1), 1000)
    draw = jax.vmap(lambda k: relational.noisy_sample(stacked, 0, t, k, sigma, "acceleration"))
    g, acc, m = draw(keys)
    present = np.flatnonzero(traj.node_mask[t, :M])
    dv = np.asarray(g.nodes - clean.nodes)[:, :, 3 : 3 + 3 * H1].reshape(1000, -1, H1, 3)
    dx = np.asarray(g.nodes - clean.nodes)[:, :, :3]
    # newest slot carries the whole walk (std sigma), the oldest one step (sigma / sqrt(H+1));
    # 1000 x 10 nodes x 3 draws: the std is known to ~1%; positions differ by float32 rounding of
    # 0.45 m coordinates (~6e-8 m) besides
    np.testing.assert_allclose(dv[:, present, 0].std(), sigma, rtol=0.03)
    np.testing.assert_allclose(dv[:, present, -1].std(), sigma / np.sqrt(H1), rtol=0.03)
    np.testing.assert_allclose(
        dx[:, present], traj.dt_s * dv[:, present].sum(axis=2), rtol=1e-3, atol=1e-7
    )
    assert np.all(dv[:, M:] == 0) and np.all(dx[:, M:] == 0)  # fingertips are observed
    # the velocity-change target lands on the true next velocity from the noisy v(t)
    np.testing.assert_allclose(
        (acc + g.nodes[:, :, 3:6])[:, present], np.broadcast_to(y0[present], acc[:, present].shape),
        atol=1e-7,
    )  # fmt: skip
    np.testing.assert_array_equal(m, np.broadcast_to(m0, m.shape))


def test_config_checks():
    with pytest.raises(ValueError, match="target"):
        models.ModelConfig.thesis("propnet", target="acceleration")
    with pytest.raises(ValueError, match="latent"):
        models.ModelConfig.relational(effect=32)  # the encoders still end in 64
    with pytest.raises(ValueError, match="contact_motion"):
        models.ModelConfig.thesis("in", contact_motion="next")
    with pytest.raises(ValueError, match="contact_motion"):
        models.ModelConfig.relational(contact_motion="future")
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="contact_radius_factor"):
            models.ModelConfig.relational(contact_radius_factor=bad)
    with pytest.raises(ValueError, match="contact_radius_factor"):
        models.ModelConfig.thesis("propnet", contact_radius_factor=2.0)
    cfg = models.ModelConfig.relational(target="acceleration", propagation_steps=3)
    assert models.ModelConfig.from_dict(cfg.to_dict()) == cfg
    # a configuration saved before the field existed reads as the contact nodes' past motion
    old = {k: v for k, v in cfg.to_dict().items() if not k.startswith("contact_")}
    old_cfg = models.ModelConfig.from_dict(old)
    assert (old_cfg.contact_motion, old_cfg.contact_radius_factor) == ("past", 1.0)


@pytest.mark.slow  # compiles the training step, validation and rollouts: ~30 s on 2 cores
def test_train_load_and_roll_out(tmp_path):
    ds = D.build_dataset(
        [D.demo_tracks(seed=s, frames=30, num_nodes=10, capacity=M) for s in range(3)],
        split={"train": [0], "val": [1], "test": [2]},
    )
    cfg = models.ModelConfig.small("relational", target="acceleration")
    tcfg = dynamics.TrainConfig(epochs=2, batch_size=4, velocity_noise_mps=1e-3)
    res = dynamics.train(ds, cfg, tcfg, tmp_path / "run", progress=False)
    assert [h["epoch"] for h in res.history] == [1, 2]
    assert all(np.isfinite(h["val_rollout_rmse_m"]) for h in res.history)
    best = min(res.history, key=lambda h: h["val_rollout_rmse_m"])["epoch"]
    assert res.best_epoch == best
    with pytest.raises(ValueError, match="already holds checkpoints"):
        dynamics.train(ds, cfg, tcfg, tmp_path / "run", progress=False)
    more = dynamics.TrainConfig(epochs=3, batch_size=4, velocity_noise_mps=1e-3)
    res3 = dynamics.train(ds, cfg, more, tmp_path / "run", resume=True, progress=False)
    assert [h["epoch"] for h in res3.history] == [1, 2, 3]
    assert res3.history[:2] == res.history
    model = dynamics.load_model(tmp_path / "run")
    assert model.model_cfg == cfg and model.best_epoch == res3.best_epoch
    jax.tree.map(np.testing.assert_array_equal, model.params, res3.best_params)
    r = dynamics.rollout(model.model_cfg, model.params, model.normalisation, ds.trajectories[2], 30)
    assert np.isfinite(r.rmse_m).all()
    meta = json.loads((tmp_path / "run" / "config.json").read_text())
    assert meta["model_cfg"]["kind"] == "relational"


@pytest.mark.slow  # three short trainings of the small model, one compile: ~40 s on 2 cores
def test_seeds_share_one_compiled_step_and_the_schedule_reaches_it(tmp_path):
    from deformjax.dynamics import relational_training as RT

    ds = D.build_dataset(
        [D.demo_tracks(seed=s, frames=30, num_nodes=10, capacity=M) for s in range(3)],
        split={"train": [0], "val": [1], "test": [2]},
    )
    cfg = models.ModelConfig.small("relational")
    base = dynamics.TrainConfig(epochs=2, batch_size=4, velocity_noise_mps=1e-3)
    cosine = dataclasses.replace(base, lr_schedule="cosine", warmup_steps=2, final_lr_fraction=0.1)
    configs = {"a": base, "again": base, "cosine": dataclasses.replace(cosine, seed=1)}
    RT._make_chunk.cache_clear()
    runs = {k: dynamics.train(ds, cfg, c, tmp_path / k, progress=False) for k, c in configs.items()}
    assert RT._make_chunk.cache_info().misses == 1  # seeds and schedules are arguments
    # the same seed draws the same noise and order: identical parameters
    jax.tree.map(np.testing.assert_array_equal, runs["a"].params, runs["again"].params)
    leaves = zip(
        jax.tree.leaves(runs["a"].params), jax.tree.leaves(runs["cosine"].params), strict=True
    )
    assert any(not np.array_equal(x, y) for x, y in leaves)
    first, last = (
        runs["cosine"].history[0]["lr_schedule"],
        runs["cosine"].history[-1]["lr_schedule"],
    )
    assert first[0] == 0.0 and last[1] == pytest.approx(0.1, abs=1e-6)
    assert runs["a"].history[-1]["lr_schedule"] == [1.0, 1.0]
    with pytest.raises(ValueError, match="schedule laid over 2 epochs"):
        longer = dataclasses.replace(cosine, seed=1, epochs=3)
        dynamics.train(ds, cfg, longer, tmp_path / "cosine", resume=True, progress=False)

"""Rotations and mirror images of the relational model's training samples about the vertical
(``relational_samples.symmetry_matrices``, ``transformed_sample``, ``augmented_normalisation``):
a turned sample is the sample of the turned scene, no augmentation is the unaugmented path bit
for bit, a seed fixes the draw, and IN / PropNet refuse the fields."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deformjax.dynamics import data as D
from deformjax.dynamics import graph as G
from deformjax.dynamics import models, relational, training
from deformjax.dynamics import relational_samples as RS
from deformjax.dynamics import relational_training as RT
from deformjax.dynamics.train_config import TrainConfig

M = 12
MODEL = models.ModelConfig.small("relational", contact_motion="next")
# float32 products of positions ~0.5 m and velocities ~0.1 m/s with a rotation matrix: a few
# ulps of the largest entry (1 ulp at 0.5 is 6e-8)
ATOL = 1e-6


@pytest.fixture(scope="module")
def ds():
    return D.build_dataset(
        [D.demo_tracks(seed=s, frames=30, num_nodes=10, capacity=M) for s in range(4)],
        split={"train": [0, 1], "val": [2], "test": [3]},
    )


@pytest.fixture(scope="module")
def trajs(ds):
    return RT._stack(ds, "train", MODEL)


def _turned_trajectories(trajs, A):
    """The stacked trajectories of the scene mapped by A (NumPy, row vectors v @ A.T)."""
    A = np.asarray(A, np.float64)
    turn = lambda a: (np.asarray(a, np.float64) @ A.T).astype(np.float32)  # noqa: E731
    normals = None if trajs.contact_normals is None else turn(trajs.contact_normals)
    return trajs.replace(
        positions=turn(trajs.positions), velocities=turn(trajs.velocities), contact_normals=normals
    )


def _rotation(deg, mirror=False):
    th = math.radians(deg)
    R = np.array([[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1]])
    return R @ np.diag([-1.0 if mirror else 1.0, 1.0, 1.0])


SAMPLE = jax.jit(
    lambda tr, i, t: relational.noisy_sample(tr, i, t, jax.random.key(0), 0.0, "velocity")
)
TURN = jax.jit(RS.transformed_sample, static_argnums=3)


@pytest.mark.parametrize("deg,mirror", [(37.0, False), (-150.0, True)])
def test_turned_sample_is_the_sample_of_the_turned_scene(trajs, deg, mirror):
    A = _rotation(deg, mirror)
    turned_scene = _turned_trajectories(trajs, A)
    for i, t in [(0, 3), (1, 17)]:
        g, y, m = SAMPLE(trajs, i, t)
        g_want, y_want, m_want = SAMPLE(turned_scene, i, t)
        g_got, y_got = TURN(g, y, jnp.asarray(A, jnp.float32), trajs.layout)
        np.testing.assert_allclose(g_got.nodes, g_want.nodes, atol=ATOL)
        np.testing.assert_allclose(y_got, y_want, atol=ATOL)
        # the edges are the same ones: object edges the tracker's, contact edges by distance
        np.testing.assert_array_equal(g_got.edge_mask, g_want.edge_mask)
        np.testing.assert_array_equal(g_got.senders, g.senders)
        np.testing.assert_array_equal(m, m_want)
        assert g.edge_mask[-trajs.layout.num_candidates :].any()  # some contact edge to check

        # NumPy reference of the model's edge geometry: lengths kept, displacements turned
        s, r, em = (np.asarray(a) for a in (g.senders, g.receivers, g.edge_mask))
        x0 = np.asarray(g.nodes[:, :3], np.float64)
        x1 = np.asarray(g_got.nodes[:, :3], np.float64)
        d0, d1 = (x0[s] - x0[r])[em], (x1[s] - x1[r])[em]
        np.testing.assert_allclose(d1, d0 @ A.T, atol=ATOL)
        np.testing.assert_allclose(
            np.linalg.norm(d1, axis=1), np.linalg.norm(d0, axis=1), atol=ATOL
        )
        # the one-hot kind is no vector
        np.testing.assert_array_equal(g_got.nodes[:, -2:], g.nodes[:, -2:])


def test_turned_unrolled_sample_is_that_of_the_turned_scene(trajs):
    """The unrolled loss turns the model's state back, builds the sample from the trajectory and
    turns it again: the same as building it in the turned scene."""
    A = _rotation(70.0, True)
    turned_scene = _turned_trajectories(trajs, A)
    g0, _, _ = SAMPLE(trajs, 0, 5)
    N, L = g0.nodes.shape[0], trajs.layout
    pos = g0.nodes[:, :3] + 1e-3  # a model state off the trajectory
    hist = g0.nodes[:, L.velocities].reshape(N, L.history + 1, 3) * 1.1
    At = jnp.asarray(A, jnp.float32)
    g, y, m = RS.unrolled_sample(trajs, "velocity", 0, 5, 7, pos, hist)
    g_got, y_got = RS.transformed_sample(g, y, At, L)
    g_want, y_want, m_want = RS.unrolled_sample(
        turned_scene, "velocity", 0, 5, 7, pos @ At.T, hist @ At.T
    )
    np.testing.assert_allclose(g_got.nodes, g_want.nodes, atol=ATOL)
    np.testing.assert_allclose(y_got, y_want, atol=ATOL)
    np.testing.assert_array_equal(g_got.edge_mask, g_want.edge_mask)
    np.testing.assert_array_equal(m, m_want)


def test_no_augmentation_is_the_unaugmented_path_bit_for_bit(ds, trajs):
    assert not RS.augmentation(TrainConfig()).active
    assert not RS.augmentation(TrainConfig(rotation_augment_deg=0.0)).active
    norm = relational.fit_normalisation(trajs, "velocity")
    assert RS.augmented_normalisation(norm, trajs.layout, RS.Augmentation()) is norm
    # the identity turns nothing, exactly (x * 1 + y * 0 + z * 0 = x in IEEE arithmetic)
    g, y, _ = SAMPLE(trajs, 1, 9)
    g_id, y_id = TURN(g, y, jnp.eye(3), trajs.layout)
    np.testing.assert_array_equal(g_id.nodes, g.nodes)
    np.testing.assert_array_equal(y_id, y)

    # the loss without augmentation is the loss of the plain noisy samples: the unaugmented
    # loss written out (the same operations in the same order, so the same compiled result)
    def plain_loss(params, norm, trajs, ii, tt, key):
        keys = jax.random.split(key, ii.shape[0])
        graphs, y, m = jax.vmap(
            lambda i, t, k: relational.noisy_sample(trajs, i, t, k, 1e-3, MODEL.target)
        )(ii, tt, keys)
        pred = models.apply(MODEL, params, G.normalise_graph(norm, G.concatenate_graphs(graphs)))
        w = m.reshape(-1, 1).astype(jnp.float32)
        err = (pred - G.normalise_targets(norm, y.reshape(-1, 3))) * w
        phys = err * G.target_scale(norm)
        n = jnp.maximum(jnp.sum(w) * 3, 1.0)
        return jnp.sum(err * err) / n, jnp.sum(phys * phys) / n, jnp.sum(w) * 3

    params = models.init_params(MODEL, jax.random.key(1))
    args = (params, norm, trajs, jnp.array([0, 1, 1]), jnp.array([2, 8, 20]), jax.random.key(4))
    loss = jax.jit(lambda *a: RS.batch_loss(MODEL, 1e-3, *a, RS.Augmentation()))
    for got, want in zip(loss(*args), jax.jit(plain_loss)(*args), strict=True):
        assert float(got) == float(want)


def test_step_samples_are_the_plain_ones_turned_by_the_steps_draw(trajs):
    """The step's samples with augmentation: its noise the unaugmented step's, each sample
    turned by its own matrix from the key folded from the step's."""
    trajs = jax.tree.map(jnp.asarray, trajs)
    aug = RS.Augmentation(math.pi, True)
    ii, tt, key = jnp.array([0, 1, 1, 0]), jnp.array([2, 8, 20, 9]), jax.random.key(4)
    samples = jax.jit(lambda a: RS.samples_of(MODEL, 1e-3, trajs, ii, tt, key, a), static_argnums=0)
    plain, turned = samples(RS.Augmentation()), samples(aug)
    assert plain[3] is None
    A = RS.symmetry_matrices(RS.augment_key(key), 4, aug, 3)
    np.testing.assert_array_equal(turned[3], A)
    assert len({tuple(np.round(np.asarray(a).ravel(), 6)) for a in A}) == 4  # one draw each
    for b in range(4):
        g = jax.tree.map(lambda x, b=b: x[b], plain[0])
        g_want, y_want = TURN(g, plain[1][b], A[b], trajs.layout)
        np.testing.assert_allclose(turned[0].nodes[b], g_want.nodes, atol=ATOL)
        np.testing.assert_allclose(turned[1][b], y_want, atol=ATOL)
    np.testing.assert_array_equal(turned[2], plain[2])


def test_same_key_same_draw_and_the_draw_is_what_it_says():
    aug = RS.Augmentation(math.radians(30.0), True)
    a = np.asarray(RS.symmetry_matrices(jax.random.key(3), 2000, aug, 3))
    np.testing.assert_array_equal(a, RS.symmetry_matrices(jax.random.key(3), 2000, aug, 3))
    assert not np.array_equal(a, RS.symmetry_matrices(jax.random.key(4), 2000, aug, 3))
    # orthogonal, the vertical kept, the x-y plane turned by at most 30 degrees
    np.testing.assert_allclose(
        a @ np.swapaxes(a, 1, 2), np.broadcast_to(np.eye(3), a.shape), atol=1e-6
    )
    np.testing.assert_array_equal(a[:, 2], np.broadcast_to([0.0, 0.0, 1.0], (2000, 3)))
    det = np.linalg.det(a)
    mirrored = det < 0
    # half mirrored: binomial(2000, 1/2) has sd 22, so 1000 +- 110 is 5 sd
    assert abs(mirrored.sum() - 1000) < 110
    # angle of the rotation (the mirror applied first: A = R diag(-1, 1, 1))
    R = a * np.where(mirrored, -1.0, 1.0)[:, None, None] ** np.array([1, 0, 0])[None, None, :]
    th = np.degrees(np.arctan2(R[:, 1, 0], R[:, 0, 0]))
    assert th.min() >= -30.0 - 1e-4 and th.max() <= 30.0 + 1e-4
    assert th.min() < -29.0 and th.max() > 29.0  # the whole interval is reached
    assert abs(np.mean(th)) < 1.5  # uniform: sd of the mean 17.3 / sqrt(2000) = 0.39 deg


@pytest.mark.parametrize("deg", [180.0, 30.0])
def test_augmented_normalisation_is_the_z_score_of_the_turned_samples(deg):
    """Closed form against a Monte-Carlo reference: anisotropic vectors turned by uniform
    angles, their per-axis deviation measured."""
    rng = np.random.default_rng(0)
    layout = G.GraphLayout(num_object=4, num_contact=1, dim=3, history=1)
    sd = np.array([3.0, 1.0, 2.0])
    n = 200_000
    v = rng.normal(size=(n, 3)) * sd
    th = rng.uniform(-math.radians(deg), math.radians(deg), n)
    c, s = np.cos(th), np.sin(th)
    turned = np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]], 1)
    want = turned.std(0)
    F = layout.num_features  # position, 2 velocities, kind
    lo = np.zeros(F, np.float32)
    hi = np.r_[np.tile(sd, 3), 1.0, 1.0].astype(np.float32)
    norm = G.Normalisation(lo, hi, np.zeros(3, np.float32), sd.astype(np.float32))
    out = RS.augmented_normalisation(norm, layout, RS.Augmentation(math.radians(deg)))
    # sampling error of a standard deviation from 2e5 draws: ~0.2 %, so 1 % is 5 of them
    for k in range(0, 9, 3):
        np.testing.assert_allclose(out.feature_max[k : k + 3], want, rtol=0.01)
    np.testing.assert_allclose(out.target_max, want, rtol=0.01)
    np.testing.assert_array_equal(out.feature_max[-2:], hi[-2:])
    np.testing.assert_array_equal(out.feature_min, lo)


def test_in_and_propnet_refuse_and_2d_tracks_refuse_rotation(ds, tmp_path):
    cfg = TrainConfig(epochs=1, rotation_augment_deg=30.0)
    for kind in ("in", "propnet"):
        with pytest.raises(ValueError, match="rotation_augment_deg and mirror_augment"):
            training.train(ds, models.ModelConfig.small(kind), cfg, tmp_path / kind)
        with pytest.raises(ValueError, match="for the relational model"):
            training.train(
                ds, models.ModelConfig.small(kind), TrainConfig(mirror_augment=True), tmp_path
            )
    with pytest.raises(ValueError, match=r"rotation_augment_deg.*\[0, 180\]"):
        TrainConfig(rotation_augment_deg=200.0)
    with pytest.raises(ValueError, match="rotation_scale"):
        TrainConfig(rotation_scale="pooled")
    RT._check(MODEL, cfg, ds)  # 3-D tracks take the rotation
    two_d = type("Dataset2D", (), {"layout": G.GraphLayout(8, 1, 2), "split": ds.split})()
    with pytest.raises(ValueError, match="2-D points"):
        RT._check(MODEL, cfg, two_d)
    RT._check(MODEL, TrainConfig(mirror_augment=True), two_d)  # a mirror is valid in 2-D

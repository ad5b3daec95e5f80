"""Pipeline metrics against plain-loop references written here, and their defining properties."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from deformjax.pipeline import metrics


def _loop_correspondence_mm(pos, mask, particles, k):
    """Independent reference: explicit loops over frames and nodes."""
    T, M, _ = pos.shape
    sq, n = 0.0, 0
    for i in range(M):
        if not mask[0, i]:
            continue
        d = [np.sqrt(((pos[0, i] - p) ** 2).sum()) for p in particles[0]]
        ids = np.argsort(d, kind="stable")[:k]
        for t in range(T):
            if mask[t, i]:
                anchor = particles[t, ids].mean(axis=0)
                sq += ((pos[t, i] - anchor) ** 2).sum()
                n += 1
    return np.sqrt(sq / n) * 1e3


def _world(seed, T=6, M=10, P=200):
    rng = np.random.default_rng(seed)
    base = rng.uniform(-0.03, 0.03, (P, 3))
    # a smooth non-rigid motion: shear + squeeze over time
    t = np.linspace(0, 1, T)[:, None, None]
    particles = (
        base[None] * np.array([1.0, 1.0, 1.0])
        + t * np.stack([0.2 * base[:, 1], -0.1 * base[:, 1], 0 * base[:, 2]], -1)[None]
    )
    pos = base[rng.choice(P, M, replace=False)][None] + 0.002 * rng.normal(size=(T, M, 3))
    mask = rng.random((T, M)) > 0.2
    mask[0, :3] = True
    return pos, mask, particles


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_correspondence_matches_loop_reference(seed):
    pos, mask, particles = _world(seed)
    got = metrics.correspondence_mm(pos, mask, particles, k=5)
    assert got == pytest.approx(_loop_correspondence_mm(pos, mask, particles, 5), rel=1e-9)


def test_correspondence_zero_when_nodes_ride_their_material():
    rng = np.random.default_rng(3)
    base = rng.uniform(-0.03, 0.03, (300, 3))
    T, k = 8, 6
    particles = np.stack(
        [base * np.array([1 - 0.03 * t, 1 + 0.02 * t, 1]) + 0.001 * t for t in range(T)]
    )
    nodes0 = base[:12] + 0.001
    ids = np.argsort(((nodes0[:, None] - base[None]) ** 2).sum(-1), axis=1)[:, :k]
    offset = nodes0 - base[ids].mean(axis=1)  # fixed offset of each node from its anchor
    pos = particles[:, ids].mean(axis=2) + offset[None]  # nodes carried by their material
    mask = np.ones((T, 12), bool)
    assert metrics.correspondence_mm(pos, mask, particles, k=k, relative=True) == pytest.approx(
        0.0, abs=1e-9
    )
    rms_offset = np.sqrt((offset**2).sum(-1).mean()) * 1e3
    assert metrics.correspondence_mm(pos, mask, particles, k=k) == pytest.approx(
        rms_offset, rel=1e-9
    )


def test_correspondence_punishes_node_ids_that_jump():
    pos, mask, particles = _world(4, T=10, M=12)
    mask[:] = True
    stable = metrics.correspondence_mm(pos, mask, particles, k=5)
    rng = np.random.default_rng(0)
    shuffled = np.stack(
        [p[rng.permutation(len(p))] for p in pos]
    )  # GNG-like: ids reassigned per frame
    shuffled[0] = pos[0]
    assert metrics.correspondence_mm(shuffled, mask, particles, k=5) > 3 * stable


@given(shift=st.tuples(*[st.floats(-1, 1)] * 3), seed=st.integers(0, 5))
def test_correspondence_translation_invariant_and_padding_free(shift, seed):
    pos, mask, particles = _world(seed)
    ref = metrics.correspondence_mm(pos, mask, particles, k=4)
    s = np.asarray(shift)
    assert metrics.correspondence_mm(pos + s, mask, particles + s, k=4) == pytest.approx(
        ref, rel=1e-6, abs=1e-9
    )
    # padding with masked junk nodes changes nothing
    junk = np.full((pos.shape[0], 3, 3), 7.0)
    padded = np.concatenate([pos, junk], 1)
    pmask = np.concatenate([mask, np.zeros((pos.shape[0], 3), bool)], 1)
    assert metrics.correspondence_mm(padded, pmask, particles, k=4) == pytest.approx(ref, rel=1e-12)


def test_correspondence_bad_input():
    pos, mask, particles = _world(0)
    with pytest.raises(ValueError, match="particles"):
        metrics.correspondence_mm(pos, mask, particles[:-1], k=4)
    with pytest.raises(ValueError, match="k must be"):
        metrics.correspondence_mm(pos, mask, particles, k=0)
    with pytest.raises(ValueError, match="node_mask"):
        metrics.correspondence_mm(pos, mask[:, :-1], particles, k=4)


def _loop_smoothness_mm(pos, mask):
    sq, n = 0.0, 0
    for t in range(1, pos.shape[0] - 1):
        for i in range(pos.shape[1]):
            if mask[t - 1, i] and mask[t, i] and mask[t + 1, i]:
                a = pos[t + 1, i] - 2 * pos[t, i] + pos[t - 1, i]
                sq += (a**2).sum()
                n += 1
    return np.sqrt(sq / n) * 1e3


def test_smoothness_matches_loop_reference_and_is_zero_for_constant_velocity():
    pos, mask, _ = _world(5, T=12)
    assert metrics.smoothness_mm(pos, mask) == pytest.approx(
        _loop_smoothness_mm(pos, mask), rel=1e-9
    )
    t = np.arange(20)[:, None, None]
    linear = np.ones((1, 4, 3)) * 0.01 + t * np.array([0.001, -0.002, 0.0005])
    assert metrics.smoothness_mm(linear, np.ones((20, 4), bool)) == pytest.approx(0.0, abs=1e-9)


def test_smoothness_of_a_sinusoid_is_analytic():
    # x_t = A sin(w t): second difference = -4 sin^2(w/2) x_t, so RMS = 4 sin^2(w/2) A / sqrt(2)
    A, w, T = 0.002, 0.3, 4000
    x = A * np.sin(w * np.arange(T))
    pos = np.zeros((T, 1, 3))
    pos[:, 0, 0] = x
    expect = 4 * np.sin(w / 2) ** 2 * A / np.sqrt(2) * 1e3
    assert metrics.smoothness_mm(pos, np.ones((T, 1), bool)) == pytest.approx(expect, rel=2e-3)


def test_noise_is_less_smooth_than_signal():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 100)[:, None, None]
    pos = np.ones((1, 5, 3)) * 0.01 * np.sin(2 * np.pi * t)
    noisy = pos + 0.001 * rng.normal(size=pos.shape)
    m = np.ones((100, 5), bool)
    assert metrics.smoothness_mm(noisy, m) > 10 * metrics.smoothness_mm(pos, m)


def test_displacements():
    pos = np.zeros((3, 3, 3))
    pos[:, 0] = [1, 0, 0]
    pos[:, 1] = [0, 1, 0]
    pos[:, 2] = [99, 99, 99]
    mask = np.array([[1, 1, 0]] * 3, bool)
    np.testing.assert_allclose(metrics.global_displacement(pos, mask), [[0.5, 0.5, 0]] * 3)
    loc = metrics.local_displacement(pos, mask, [0, 2])
    np.testing.assert_allclose(loc[:, 0], [[0.5, -0.5, 0]] * 3)
    assert np.isnan(loc[:, 1]).all()


def test_runtime_stats_and_horizon():
    s = metrics.runtime_stats([1.0, 0.01, 0.03, 0.02])
    assert s["first_frame_ms"] == pytest.approx(1000)
    assert s["ms_per_frame"] == pytest.approx(20)
    assert s["frames"] == 4
    assert metrics.horizon_frames([1e-4, 5e-4, 2e-3, 1e-4]) == 2
    assert metrics.horizon_frames([1e-4] * 7) == 7
    assert metrics.horizon_frames([2e-3]) == 0
    assert metrics.horizon_frames([1e-4, np.nan, 1e-4]) == 1
    with pytest.raises(ValueError):
        metrics.runtime_stats([])

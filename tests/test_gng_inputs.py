"""Bad input to deformjax.gng: each raises a clear error naming the argument, before tracing."""

import dataclasses

import jax
import numpy as np
import pytest
from test_gng_cases import BCGNG_BATCH, M, N, box_cloud

from deformjax import gng

KEY = jax.random.key(0)


@pytest.fixture(scope="module")
def fitted():
    points, mask = box_cloud(seed=0)
    state, _ = gng.fit(points, mask, BCGNG_BATCH, KEY)
    return state


def test_config_is_hashable_and_thesis_settings():
    cfg = gng.Config.thesis("bcgng")
    assert hash(cfg) == hash(gng.Config.thesis("bcgng")) and cfg.capacity == 128
    assert (cfg.eps_b, cfg.eps_n, cfg.max_age, cfg.sigma, cfg.qe_max) == (
        0.4,
        0.01,
        2000,
        4.0,
        0.005,
    )
    assert cfg.growth_settings == (0.1, 0.005, 35)  # frame 1 grown with GNG settings
    c = gng.Config.thesis("cgng")
    assert (c.eps_b, c.eps_n, c.max_age) == (0.1, 0.005, 2000)
    g = gng.Config.thesis("gng")
    assert (g.eps_b, g.eps_n, g.max_age, g.alpha, g.decay, g.lam) == (
        0.1,
        0.005,
        35,
        0.5,
        0.9995,
        100,
    )
    assert gng.Config.thesis("bcgng", sigma=0.6).sigma == 0.6  # the towel
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.capacity = 3


@pytest.mark.parametrize(
    "overrides, word",
    [
        (dict(method="som"), "method"),
        (dict(capacity=2), "capacity"),
        (dict(qe_max=0.0), "qe_max"),
        (dict(eps_b=1.5), "eps_b"),
        (dict(growth="fast"), "growth"),
        (dict(min_iters=5, max_iters=2), "min_iters"),
        (dict(sigma=-1.0), "sigma"),
        (dict(max_age=0), "max_age"),
        (dict(schedule_params=[("a", 1)]), "schedule_params"),
    ],
)
def test_bad_config_values(overrides, word):
    with pytest.raises((ValueError, TypeError), match=word):
        gng.Config(**overrides)


def test_thesis_rejects_unknown_method_and_field():
    with pytest.raises(ValueError, match="method"):
        gng.Config.thesis("kmeans")
    with pytest.raises(TypeError, match="qe_maxx"):
        gng.Config.thesis("gng", qe_maxx=0.1)


def test_unknown_optax_names():
    with pytest.raises(ValueError, match="optimizer"):
        gng.Config(optimizer="nope").optimizer_transform()
    with pytest.raises(ValueError, match="schedule"):
        gng.Config(schedule="nope").optimizer_transform()


def test_fit_input_checks():
    points, mask = box_cloud()
    with pytest.raises(ValueError, match="points"):
        gng.fit(points[None], mask, BCGNG_BATCH, KEY)
    with pytest.raises(TypeError, match="points"):
        gng.fit(points.astype(np.complex64), mask, BCGNG_BATCH, KEY)
    with pytest.raises(TypeError, match="mask"):
        gng.fit(points, mask.astype(np.int32), BCGNG_BATCH, KEY)
    with pytest.raises(ValueError, match="mask"):
        gng.fit(points, mask[:-1], BCGNG_BATCH, KEY)
    with pytest.raises(TypeError, match="cfg"):
        gng.fit(points, mask, {"method": "bcgng"}, KEY)
    with pytest.raises(TypeError, match="key"):
        gng.fit(points, mask, BCGNG_BATCH, 0)
    with pytest.raises(TypeError, match="key"):
        gng.fit(points, mask, BCGNG_BATCH, np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="two valid"):
        gng.fit(points, np.eye(1, N, dtype=bool)[0], BCGNG_BATCH, KEY)
    nan_points = points.copy()
    nan_points[1:] = np.nan
    with pytest.raises(ValueError, match="two valid"):  # non-finite points count as masked
        gng.fit(nan_points, mask, BCGNG_BATCH, KEY)


def test_step_and_track_input_checks(fitted):
    points, mask = box_cloud()
    with pytest.raises(ValueError, match="D=2"):
        gng.step(fitted, points[:, :2], mask, BCGNG_BATCH, KEY)
    with pytest.raises(ValueError, match="capacity"):
        gng.step(fitted, points, mask, BCGNG_BATCH.replace(capacity=M + 1), KEY)
    with pytest.raises(TypeError, match="state"):
        gng.step({"positions": fitted.positions}, points, mask, BCGNG_BATCH, KEY)
    with pytest.raises(ValueError, match="state.node_mask must be bool"):
        gng.step(
            fitted._replace(node_mask=np.asarray(fitted.node_mask).astype(np.int32)),
            points,
            mask,
            BCGNG_BATCH,
            KEY,
        )
    with pytest.raises(ValueError, match="state.ages"):
        gng.step(fitted._replace(ages=np.asarray(fitted.ages)[:-1]), points, mask, BCGNG_BATCH, KEY)
    with pytest.raises(ValueError, match="no active node"):
        gng.step(gng.empty_state(M, 3, BCGNG_BATCH), points, mask, BCGNG_BATCH, KEY)
    with pytest.raises(ValueError, match="opt_state"):
        gng.step(
            fitted,
            points,
            mask,
            BCGNG_BATCH.replace(
                schedule="exponential_decay",
                schedule_params=(("transition_steps", 1), ("decay_rate", 0.5)),
            ),
            KEY,
        )
    with pytest.raises(ValueError, match="frames"):
        gng.track(points, mask, BCGNG_BATCH, KEY)
    with pytest.raises(ValueError, match="masks"):
        gng.track(points[None], mask[None, :-1], BCGNG_BATCH, KEY)
    with pytest.raises(ValueError, match=r"frames has no frames \(T=0\)"):
        gng.track(np.zeros((0, N, 3), np.float32), np.zeros((0, N), bool), BCGNG_BATCH, KEY)
    with pytest.raises(ValueError, match=r"frames\[0\]"):
        gng.track(points[None], np.zeros((1, N), bool), BCGNG_BATCH, KEY)
    with pytest.raises(ValueError, match="init"):
        gng.track(points[None, :, :2], mask[None], BCGNG_BATCH, KEY, init=fitted)

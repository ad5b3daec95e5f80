"""gng.Config: the thesis' per-method and per-object settings follow ``method`` and
``object_name`` wherever a Config is made, and every command builds its Config the same way.

The expected values are the table of Section 3.3 (DESIGN.md), written out here; nothing is
traced or compiled except one tiny jitted function that shows a Config works as a static argument.
"""

import argparse
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from synthetic_files import cloud_only_trajectory

from deformjax import gng
from deformjax.gng.config import METHOD_FIELDS, OBJECTS

# Section 3.3: (eps_b, eps_n, max_age, sigma); the iteration caps are the project's
THESIS = {
    "gng": (0.1, 0.005, 35, 0.0),
    "cgng": (0.1, 0.005, 2000, 4.0),
    "bcgng": (0.4, 0.01, 2000, 4.0),
}


def method_values(cfg):
    return (cfg.eps_b, cfg.eps_n, cfg.max_age, cfg.sigma)


@pytest.mark.parametrize("method", sorted(THESIS))
def test_every_way_of_making_a_config_gives_the_methods_thesis_values(method):
    made = {
        "Config(method=...)": gng.Config(method=method),
        "Config.thesis": gng.Config.thesis(method),
        **{
            f"Config.thesis({other!r}).replace(method=...)": gng.Config.thesis(other).replace(
                method=method
            )
            for other in THESIS
        },
    }
    for how, cfg in made.items():
        assert method_values(cfg) == THESIS[method], how
        assert cfg.min_iters == 0, how  # Alg. 4-5 test QE before the first ADAPTATION
        assert cfg == gng.Config.thesis(method) and hash(cfg) == hash(gng.Config.thesis(method))


def test_chosen_values_survive_a_change_of_method_and_named_changes_win():
    cfg = gng.Config.thesis("bcgng", eps_b=0.3, max_iters=7, capacity=40)
    c = cfg.replace(method="cgng")
    assert (c.eps_b, c.max_iters, c.capacity) == (0.3, 7, 40)  # chosen: kept
    assert (c.eps_n, c.max_age, c.sigma) == (0.005, 2000, 4.0)  # thesis values: C-GNG's
    g = cfg.replace(method="gng", max_age=50)
    assert (g.eps_b, g.eps_n, g.max_age, g.sigma) == (0.3, 0.005, 50, 0.0)
    # a field can be handed back to the method explicitly
    assert cfg.replace(method="cgng", eps_b=None).eps_b == 0.1
    assert set(METHOD_FIELDS) == {"eps_b", "eps_n", "max_age", "sigma", "max_iters"}


def test_the_towels_sigma_follows_method_and_object():
    towel = gng.Config.thesis("bcgng", object_name="towel")
    assert towel.sigma == 0.6 and towel.eps_b == 0.4
    assert gng.Config(method="cgng", object_name="towel").sigma == 0.6
    assert gng.Config(method="gng", object_name="towel").sigma == 0.0  # GNG has no outlier weight
    assert towel.replace(method="gng").sigma == 0.0
    assert towel.replace(method="gng").replace(method="cgng").sigma == 0.6
    assert towel.replace(object_name="small_sponge").sigma == 4.0
    assert towel.replace(object_name=None).sigma == 4.0
    assert gng.Config.thesis("bcgng", object_name="small_sponge").replace(
        object_name="towel"
    ).sigma == pytest.approx(0.6)
    assert towel.replace(sigma=2.0).replace(method="cgng").sigma == 2.0  # chosen: kept
    for obj in OBJECTS:
        if obj != "towel":
            assert gng.Config.thesis("bcgng", object_name=obj).sigma == 4.0, obj


def test_the_objects_are_the_thesis_objects_everywhere():
    from deformjax.pipeline.presets import THESIS_OBJECTS
    from deformjax.sim import OBJECTS as SIM_OBJECTS

    assert tuple(OBJECTS) == tuple(THESIS_OBJECTS)
    assert set(OBJECTS) == set(SIM_OBJECTS)


@pytest.mark.parametrize(
    "make, words",
    [
        (lambda: gng.Config(object_name="plasticine"), ("object_name", "towel", "None")),
        (lambda: gng.Config.thesis("bcgng").replace(object_name="towl"), ("object_name",)),
        (lambda: gng.Config.thesis("bcgng").replace(qe_maxx=1.0), ("qe_maxx",)),
        (lambda: gng.Config.thesis("bcgng").replace(method="som"), ("method",)),
        (lambda: gng.Config(min_iters=-1), ("min_iters",)),
        (lambda: gng.Config(sigma=float("nan")), ("sigma",)),
        (lambda: gng.Config(learning_rate=float("nan")), ("learning_rate",)),
        (lambda: gng.Config(max_iters=True), ("max_iters", "integer")),
        (lambda: gng.Config(min_iters=False), ("min_iters", "integer")),
        (lambda: gng.Config(capacity=True), ("capacity", "integer")),
        (lambda: gng.Config(lam=float("nan")), ("lam", "integer")),
        (lambda: gng.Config(max_iters=float("inf")), ("max_iters", "integer")),
        (lambda: gng.Config(settle_iters=float("nan")), ("settle_iters", "integer")),
    ],
)
def test_bad_values_are_named(make, words):
    with pytest.raises((ValueError, TypeError)) as err:
        make()
    for word in words:
        assert word in str(err.value)


def test_a_config_is_a_static_jit_argument_shared_by_equal_configs():
    traces = []

    def body(x, cfg):
        traces.append(cfg.method)  # runs once per compilation
        return x * cfg.eps_b

    f = jax.jit(body, static_argnums=1)
    x = jnp.ones(3)
    a = gng.Config(method="cgng")
    b = gng.Config.thesis("bcgng").replace(method="cgng")
    np.testing.assert_array_equal(f(x, a), f(x, b))  # one compiled function, equal configs
    assert traces == ["cgng"]  # equal and hash-equal: one compilation
    f(x, gng.Config.thesis("bcgng"))
    assert traces == ["cgng", "bcgng"]


def test_objects_with_the_same_settings_share_one_compilation():
    """``object_name`` only chooses the thesis values when a Config is made or replaced; configs
    of objects with identical settings are equal and compile once, the towel's do not."""
    traces = []

    def body(x, cfg):
        traces.append(cfg.sigma)  # runs once per compilation
        return x * cfg.sigma

    f = jax.jit(body, static_argnums=1)
    x = jnp.ones(3)
    same = [gng.Config(method="bcgng", object_name=o) for o in (*OBJECTS, None) if o != "towel"]
    for cfg in same:
        f(x, cfg)
        assert cfg == same[0] and hash(cfg) == hash(same[0])
    assert traces == [4.0] and f._cache_size() == 1
    f(x, gng.Config(method="bcgng", object_name="towel"))
    assert traces == [4.0, 0.6]
    # the name still decides what replace derives
    assert same[0].replace(object_name="towel").sigma == 0.6


def test_a_choice_equal_to_a_thesis_value_is_kept():
    """A value the user gave is kept through any change of method or object, even when it equals
    the thesis value of some method; only the fields left out follow the method."""
    cfg = gng.Config(method="bcgng", eps_b=0.1)  # C-GNG's thesis eps_b, chosen for BC-GNG
    assert cfg.replace(method="cgng").replace(method="bcgng").eps_b == 0.1
    assert gng.Config(method="cgng", eps_b=0.1).replace(method="bcgng").eps_b == 0.1
    assert gng.Config(method="bcgng", sigma=4.0).replace(object_name="towel").sigma == 4.0
    c = gng.Config(method="cgng", max_iters=100).replace(method="bcgng").replace(method="cgng")
    assert c.max_iters == 100
    # the fields left out keep following, through replaces of other fields too
    d = gng.Config(method="bcgng").replace(capacity=40).replace(method="cgng")
    assert method_values(d) == THESIS["cgng"] and d.capacity == 40
    assert d == gng.Config(method="cgng", eps_b=0.1, capacity=40)  # how made is not compared
    assert "derived" not in repr(d)


# ------------------------------------------------------------------ the commands build it alike


def test_the_pipeline_gives_the_towel_its_sigma_for_every_method():
    from deformjax.pipeline import get_preset
    from deformjax.pipeline import run as pipeline_run

    ctx = SimpleNamespace(preset=get_preset("tiny"))
    for method, sigma in (("bcgng", 0.6), ("cgng", 0.6), ("gng", 0.0)):
        cfg = pipeline_run.gng_config(ctx, "towel", method, 0.005)
        assert cfg.sigma == sigma and cfg.object_name == "towel", method
        assert method_values(cfg)[:3] == THESIS[method][:3]
    assert pipeline_run.gng_config(ctx, "small_sponge", "bcgng", 0.005).sigma == 4.0


def _parse(module, argv):
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return parser.parse_args(argv)


def test_track_and_track_video_flags_reach_the_config():
    from deformjax.commands import track, track_video

    args = _parse(track, ["x.bag", "--out", "o.npz", "--method", "cgng"])
    cfg = track.gng_config(gng, args)
    assert cfg == gng.Config.thesis("cgng", qe_max=0.005)  # the thesis unless asked otherwise
    args = _parse(track, ["x.bag", "--out", "o.npz", "--object", "towel", "--min-iters", "1"])
    cfg = track.gng_config(gng, args)
    assert (cfg.sigma, cfg.object_name, cfg.min_iters) == (0.6, "towel", 1)
    args = _parse(track_video, ["v.mp4", "--roi", "1,1,4,4", "--out", "o.npz", "--object", "towel"])
    args.qe_max = 3.0  # the automatic QE_max is set from the first frame
    assert track_video.gng_config(gng, args).sigma == 0.6


def test_reproduce_min_iters_flag_reaches_the_gng_overrides():
    from deformjax.commands import reproduce

    plain = reproduce.preset_from_args(_parse(reproduce, ["--preset", "tiny"]))
    assert "min_iters" not in dict(plain.gng_overrides)  # the thesis' 0 by default
    p = reproduce.preset_from_args(_parse(reproduce, ["--preset", "tiny", "--min-iters", "1"]))
    assert gng.Config.thesis("bcgng", **dict(p.gng_overrides)).min_iters == 1


class _Tracked(Exception):
    """Raised by the stub tracker with the Config ``deformjax track`` handed it."""


def _towel_file(path, T=3, N=64):
    """A synthetic towel trajectory saved without images (only its stored surface cloud)."""
    return cloud_only_trajectory(path, "towel", T, N)


@pytest.mark.parametrize(
    "flags, sigma", [((), 0.6), (("--object", "small_sponge"), 4.0)], ids=["recorded", "flag"]
)
def test_track_takes_the_object_a_synthetic_recording_names(tmp_path, monkeypatch, flags, sigma):
    """A towel tracked by ``deformjax track`` gets the towel's sigma, as in ``reproduce``;
    ``--object`` overrides what the recording names."""
    from deformjax.cli import main as cli
    from deformjax.commands import track

    def stub(gng_module, points, masks, cfg, seed, **options):
        raise _Tracked(cfg)

    monkeypatch.setattr(track, "run_gng", stub)
    path = _towel_file(tmp_path / "towel.npz")
    argv = ["track", str(path), "--out", str(tmp_path / "out.npz"), "--no-progress", *flags]
    with pytest.raises(_Tracked) as got:
        cli(argv)
    cfg = got.value.args[0]
    assert cfg.sigma == sigma and cfg.method == "bcgng" and cfg.eps_b == 0.4

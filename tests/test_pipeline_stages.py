"""Stage runner: caching by settings, validation of cached output, atomic builds."""

import json

import numpy as np
import pytest

from deformjax.pipeline import stages


def fresh(r):
    """A new Runner over the same cache: a new run (a Runner checks each unit once per run)."""
    return stages.Runner(r.root, force=r.force, log=r.log)


class Counter:
    def __init__(self):
        self.calls = 0

    def build(self, d):
        self.calls += 1
        stages.save_npz_atomic(d / "x.npz", x=np.arange(10.0) * self.calls)
        return {"calls": self.calls}


def _validate(d):
    x = stages.load_npz(d / "x.npz", required=["x"])["x"]
    if x.shape != (10,):
        raise ValueError("bad shape")


def test_cached_unit_is_reused_and_settings_change_rebuilds(tmp_path):
    r = stages.Runner(tmp_path, log=lambda m: None)
    c = Counter()
    a = r.run("s/a", {"n": 1}, c.build, validate=_validate)
    b = fresh(r).run("s/a", {"n": 1}, c.build, validate=_validate)
    assert c.calls == 1 and not a.cached and b.cached and a.path == b.path
    assert b.info == {"calls": 1}
    d = fresh(r).run("s/a", {"n": 2}, c.build, validate=_validate)
    assert c.calls == 2 and d.key != a.key
    # an input's key enters the key: a rebuilt input rebuilds the consumer
    e1 = fresh(r).run("s/b", {}, c.build, inputs=[a])
    e2 = fresh(r).run("s/b", {}, c.build, inputs=[d])
    assert e1.key != e2.key and c.calls == 4


def test_settings_key_is_order_independent_and_type_normalised():
    k1 = stages.settings_key("x", {"a": (1, 2), "b": np.float64(0.5)})
    k2 = stages.settings_key("x", {"b": 0.5, "a": [1, 2]})
    assert k1 == k2
    assert stages.settings_key("x", {"a": 1}) != stages.settings_key("y", {"a": 1})


@pytest.mark.parametrize("damage", ["truncate", "flip", "delete", "manifest"])
def test_broken_cached_file_is_rebuilt_not_trusted(tmp_path, damage):
    logs = []
    r = stages.Runner(tmp_path, log=logs.append)
    c = Counter()
    a = r.run("s", {"n": 1}, c.build, validate=_validate)
    f = a.path / "x.npz"
    if damage == "truncate":
        f.write_bytes(f.read_bytes()[:20])
    elif damage == "flip":
        raw = bytearray(f.read_bytes())
        raw[len(raw) // 2] ^= 0xFF
        f.write_bytes(bytes(raw))
    elif damage == "delete":
        f.unlink()
    else:
        (a.path / stages.MANIFEST).write_text("{not json")
    b = fresh(r).run("s", {"n": 1}, c.build, validate=_validate)
    assert c.calls == 2 and not b.cached
    assert any("broken" in m for m in logs)
    np.testing.assert_array_equal(stages.load_npz(b.path / "x.npz")["x"], np.arange(10.0) * 2)


def test_validation_failure_rebuilds(tmp_path):
    r = stages.Runner(tmp_path, log=lambda m: None)
    state = {"ok": True}

    def validate(d):
        if not state["ok"]:
            raise ValueError("stale")

    c = Counter()
    r.run("s", {}, c.build, validate=validate)
    state["ok"] = False
    with pytest.raises(stages.StageError, match="fails its own check"):
        fresh(r).run("s", {}, c.build, validate=validate)
    state["ok"] = True
    # the earlier copy was not destroyed by the failed rebuild
    assert fresh(r).run("s", {}, c.build, validate=validate).cached is True


def test_failed_build_leaves_nothing_and_interrupted_tmp_is_cleaned(tmp_path):
    r = stages.Runner(tmp_path, log=lambda m: None)

    def boom(d):
        (d / "partial.bin").write_bytes(b"123")
        raise RuntimeError("simulated crash")

    with pytest.raises(stages.StageError, match="stage s failed: RuntimeError: simulated crash"):
        r.run("s", {"n": 1}, boom)
    key = stages.settings_key("s", {"n": 1})
    assert not (tmp_path / "s" / key).exists()
    assert list((tmp_path / "s").iterdir()) == []
    # a leftover from a killed process is removed when the unit is built
    (tmp_path / "s" / f".{key}.tmp-999-abc").mkdir()
    c = Counter()
    fresh(r).run("s", {"n": 1}, c.build)
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == [key]


def test_force_and_history(tmp_path):
    c = Counter()
    stages.Runner(tmp_path, log=lambda m: None).run("track/x", {}, c.build)
    r = stages.Runner(tmp_path, force=["track"], log=lambda m: None)
    assert not r.run("track/x", {}, c.build).cached and c.calls == 2
    assert r.history[-1]["cached"] is False
    manifest = json.loads(
        (tmp_path / "track/x" / r.history[-1]["key"] / "manifest.json").read_text()
    )
    assert set(manifest["files"]) == {"x.npz"}


def test_presets_are_consistent_and_overridable():
    from deformjax.pipeline.presets import PRESETS, get_preset

    for p in PRESETS.values():
        seeds = p.split_seeds()
        assert sum(len(v) for v in seeds.values()) == p.trajectories
        assert not set(seeds["train"]) & set(seeds["test"])
    thesis = PRESETS["thesis"]
    assert (len(thesis.objects), thesis.trajectories, thesis.frames, thesis.split) == (
        5,
        20,
        800,
        (16, 2, 2),
    )
    assert (
        thesis.epochs == 20 and thesis.batch_size == 1 and thesis.qe_sweep == (0.007, 0.005, 0.003)
    )
    q = get_preset("quick", objects=["ball"], frames=None)
    assert (
        q.objects == ("ball",) and q.figure_object == "ball" and q.frames == PRESETS["quick"].frames
    )
    with pytest.raises(ValueError, match="split"):
        get_preset("quick", trajectories=3)
    with pytest.raises(ValueError, match="unknown object"):
        get_preset("quick", objects=["sponge"])
    with pytest.raises(ValueError, match="unknown preset"):
        get_preset("huge")


def test_resumable_unit_keeps_its_work_after_a_crash(tmp_path):
    r = stages.Runner(tmp_path, log=lambda m: None)
    seen = []

    def build(d):
        seen.append(sorted(p.name for p in d.iterdir()))
        if not (d / "epoch1.ckpt").exists():
            (d / "epoch1.ckpt").write_text("1")
            raise KeyboardInterrupt  # killed mid-training
        (d / "final.txt").write_text("done")

    with pytest.raises(KeyboardInterrupt):
        r.run("train/x", {}, build, resumable=True)
    res = fresh(r).run("train/x", {}, build, resumable=True)
    assert seen == [[], ["epoch1.ckpt"]]
    assert (res.path / "final.txt").exists() and fresh(r).run(
        "train/x", {}, build, resumable=True
    ).cached

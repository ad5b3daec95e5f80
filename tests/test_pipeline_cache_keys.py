"""The stage cache's keys cover everything that changes a stage's output, and a cached file is
trusted only if it is byte for byte what was written.

* Every field of :class:`~deformjax.pipeline.presets.Preset` is changed in turn (the fields are
  listed with ``dataclasses.fields``, so a new field cannot be forgotten) and the stage kinds
  whose units get new keys, and those that gain new units, are read from an explicit table: a
  field missing from the table fails. Likewise an edit of a library module or a stage function.
  The keys come from :func:`deformjax.pipeline.run.plan` (the real stage functions over a
  planning runner, ``Runner(plan=True)``, which builds nothing).
* One real run: another preset seed reuses the observations (they depend on the trajectory seed
  only) and rebuilds the tracks (the GNG's random key depends on the preset seed too).
* A cached file edited in place, same size, still loadable, is rebuilt (only its sha256 says so).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from deformjax.pipeline import run as pipeline_run
from deformjax.pipeline import stages
from deformjax.pipeline.presets import get_preset

KINDS = ("observe", "track", "dataset", "train", "rollout")
ALL = frozenset(KINDS)
NONE: frozenset[str] = frozenset()
TRACKS_ON = frozenset({"track", "dataset", "train", "rollout"})  # a track and what it feeds
DATASET_ON = frozenset({"dataset", "train", "rollout"})
MODELS_ON = frozenset({"train", "rollout"})
TRACK = frozenset({"track"})

# 4 trajectories so that ``split`` can change without ``trajectories`` (tiny has (1, 1, 1)).
BASE = get_preset("tiny", trajectories=4, split=(2, 1, 1))

# field -> (the change, with any field it must change together with; the stage kinds with a unit
# of the same name that must get a new key (rebuilt); the kinds that gain units of new names
# (added)). Whoever adds a preset field adds its row.
CHANGES: dict[str, tuple[dict, frozenset[str], frozenset[str]]] = {
    "name": ({"name": "tiny-renamed"}, NONE, NONE),
    "objects": ({"objects": ("ball",)}, NONE, ALL),
    # a fifth trajectory moves the test split
    "trajectories": ({"trajectories": 5, "split": (3, 1, 1)}, DATASET_ON, {"observe", "track"}),
    "frames": ({"frames": 20}, ALL, NONE),
    # the same four trajectories, split differently: nothing is observed or tracked again
    "split": ({"split": (1, 2, 1)}, DATASET_ON, NONE),
    # training seeds 0 and 3 around validation 1 and test 2: the same trajectories, split anew
    "held_out_after": ({"held_out_after": 1}, DATASET_ON, NONE),
    # trajectories 1-3 again: their observations are reused (a trajectory is its own seed), their
    # tracks are not (the GNG's key is made from both seeds); trajectory 4 is new
    "seed": ({"seed": 1}, TRACKS_ON, {"observe", "track"}),
    "chunk": ({"chunk": 8}, ALL, NONE),
    "max_points": ({"max_points": 300}, ALL, NONE),
    "capacity": ({"capacity": 16}, TRACKS_ON, NONE),
    "qe_max": ({"qe_max": 0.007, "qe_sweep": (0.007,)}, DATASET_ON, TRACK),  # QE in the name
    "qe_sweep": ({"qe_sweep": (0.005, 0.007)}, NONE, TRACK),  # the runtime study's extra QE
    "methods": ({"methods": ("cgng", "bcgng")}, NONE, NONE),  # fewer units, none new
    # C-GNG's tracks of the trajectories beyond the evaluated one are new, and so is the dataset
    # unit of C-GNG's tracks (``dataset/<object>/cgng``) that every model then reads
    "dynamics_method": ({"dynamics_method": "cgng"}, MODELS_ON, {"track", "dataset"}),
    # one model's own tracks: the flow-guided tracks of the trajectories beyond the evaluated
    # one and their dataset are new; that model's train unit and what it feeds read them
    "dynamics_method_by_model": (
        {"dynamics_method_by_model": (("in", "bcgng_flow"),)},
        MODELS_ON,
        {"track", "dataset"},
    ),
    "eval_trajectories": ({"eval_trajectories": 2}, NONE, TRACK),
    "gng_overrides": ({"gng_overrides": (("eps_n", 0.02),)}, TRACKS_ON, NONE),
    "model_size": ({"model_size": "thesis"}, MODELS_ON, NONE),
    "model_overrides": ({"model_overrides": (("propagation_steps", 3),)}, MODELS_ON, NONE),
    # one model's own inputs: its train unit and what it feeds
    "model_by_model": ({"model_by_model": (("in", (("propagation_steps", 3),)),)}, MODELS_ON, NONE),
    "train_overrides": ({"train_overrides": (("learning_rate", 5e-4),)}, MODELS_ON, NONE),
    # one model's own training budget: its train unit and what it feeds
    "train_by_model": ({"train_by_model": (("in", (("epochs", 3),)),)}, MODELS_ON, NONE),
    "models": ({"models": ("in",)}, NONE, NONE),
    "epochs": ({"epochs": 3}, MODELS_ON, NONE),
    "batch_size": ({"batch_size": 4}, MODELS_ON, NONE),
    "rollout_T": ({"rollout_T": (1, 8, 16)}, frozenset({"rollout"}), NONE),
    # k of the rollouts' material scores; the tracking scores are computed outside the stages
    "correspondence_k": ({"correspondence_k": 4}, frozenset({"rollout"}), NONE),
    "fingertips": ({"fingertips": "ground_truth"}, ALL, NONE),
    "figure_frames": ({"figure_frames": 5}, NONE, NONE),  # figures only
    "motion": ({"motion": "none"}, NONE, NONE),  # the flow-guided tracks are left out
}


def rebuilt_and_added(base: dict[str, str], changed: dict[str, str]) -> tuple[set, set]:
    """Stage kinds with a unit of ``changed`` whose name ``base`` has with another key, and kinds
    with a unit whose name ``base`` lacks."""
    rebuilt = {n.split("/")[0] for n, k in changed.items() if n in base and base[n] != k}
    return rebuilt, {n.split("/")[0] for n in changed if n not in base}


@pytest.fixture(scope="module")
def base_units(tmp_path_factory):
    return pipeline_run.plan(BASE)


def test_the_plan_covers_every_stage_kind_and_is_deterministic(base_units):
    assert {name.split("/")[0] for name in base_units} == ALL
    # bcgng_flow runs on the evaluated trajectory beside the thesis' methods
    assert any(name.endswith("bcgng_flow-qe0.005") for name in base_units)
    # each plan runs in a fresh temporary folder: keys do not depend on the folder
    assert pipeline_run.plan(BASE) == base_units


def test_the_change_table_names_every_preset_field():
    fields = {f.name for f in dataclasses.fields(BASE)}
    missing, stale = fields - CHANGES.keys(), CHANGES.keys() - fields
    assert not missing, f"add a row to CHANGES for the new preset field(s) {sorted(missing)}"
    assert not stale, f"CHANGES names field(s) the preset no longer has: {sorted(stale)}"


@pytest.mark.parametrize("field", sorted(f.name for f in dataclasses.fields(BASE)))
def test_changing_a_preset_field_rebuilds_exactly_its_stages(field, base_units):
    if field not in CHANGES:
        pytest.fail(f"preset field {field!r} has no row in CHANGES: say which stages it rebuilds")
    change, rebuilt, added = CHANGES[field]
    assert field in change and getattr(BASE, field) != change[field], "the row changes nothing"
    changed = pipeline_run.plan(dataclasses.replace(BASE, **change))
    assert rebuilt_and_added(base_units, changed) == (set(rebuilt), set(added))


def test_a_code_change_invalidates_and_a_docstring_or_comment_does_not(tmp_path, monkeypatch):
    pkg = tmp_path / "deformjax"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text('"""Package."""\n')
    (pkg / "sub" / "__init__.py").write_text("from .leaf import f\n")
    leaf = pkg / "sub" / "leaf.py"
    leaf.write_text('"""Leaf."""\n\n\ndef f(x):\n    return x + 1\n')
    monkeypatch.setattr(stages, "_PACKAGE_ROOT", pkg)
    monkeypatch.setattr(stages, "_part_digests", functools.cache(stages._part_digests.__wrapped__))

    def new_process_hash():  # hashes are kept for the life of a process
        stages._part_digests.cache_clear()
        return stages.code_hash("deformjax.sub")

    h0 = new_process_hash()
    leaf.write_text('"""Another docstring."""\n\n\ndef f(x):  # a comment\n    return (x + 1)\n')
    assert new_process_hash() == h0
    leaf.write_text('"""Leaf."""\n\n\ndef f(x):\n    return x + 2\n')  # imported, not named
    assert stages.code_hash("deformjax.sub") == h0  # this process still runs the code it read
    assert new_process_hash() != h0
    with pytest.raises(ValueError, match="not a deformjax module"):
        stages.code_hash("deformjax.missing")


def test_an_excluded_package_and_what_only_it_imports_leave_the_hash(tmp_path, monkeypatch):
    pkg = tmp_path / "deformjax"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "cmd.py").write_text("def main(video):\n    if video:\n        from . import view\n")
    (pkg / "view.py").write_text("from . import heavy\n")
    heavy = pkg / "heavy.py"
    heavy.write_text("X = 1\n")
    monkeypatch.setattr(stages, "_PACKAGE_ROOT", pkg)
    monkeypatch.setattr(stages, "_part_digests", functools.cache(stages._part_digests.__wrapped__))

    def hashes():
        stages._part_digests.cache_clear()
        return stages.code_hash("deformjax.cmd"), stages.code_hash(
            "deformjax.cmd", exclude=("deformjax.view",)
        )

    full, without_view = hashes()
    heavy.write_text("X = 2\n")
    full2, without_view2 = hashes()
    assert full2 != full  # followed through the lazy import by default
    assert without_view2 == without_view  # the excluded module's imports are not followed
    (pkg / "cmd.py").write_text("def main(video):\n    return 1\n")
    assert hashes()[1] != without_view  # the module itself still counts


def test_stage_code_is_in_every_key():
    # the library modules a stage calls are hashed with their imports: GNG into the tracks,
    # the simulator into the observations
    assert "deformjax.gng.growing" in stages._module_closure("deformjax.gng")
    assert "deformjax.sim.render" in stages._module_closure("deformjax.sim")
    assert "deformjax.sim.raster" in stages._module_closure("deformjax.sim")
    assert "deformjax.dynamics.graph" in stages._module_closure("deformjax.dynamics.data")


@pytest.mark.slow  # simulates, renders and tracks a trajectory twice
def test_another_preset_seed_reuses_observations_and_rebuilds_tracks(tmp_path):
    obj, traj = BASE.figure_object, 1  # trajectory 1 is in the seed 0 and the seed 1 presets
    logs: list[str] = []
    results = []
    for preset_seed in (0, 1):
        p = get_preset("tiny", seed=preset_seed)
        ctx = pipeline_run.Context.create(p, tmp_path, progress=False, log=logs.append)
        obs = pipeline_run.observe(ctx, obj, traj)
        tr = pipeline_run.track(ctx, obs, obj, traj, "bcgng", p.qe_max)
        results.append((obs, tr, pipeline_run.load_track(tr)))
        # the planning runner gives the keys the real one uses
        plan = pipeline_run.plan(p)
        assert plan[obs.name] == obs.key and plan[tr.name] == tr.key
    (obs0, tr0, t0), (obs1, tr1, t1) = results
    assert obs1.cached and obs1.key == obs0.key  # the simulation depends on its own seed only
    assert not tr1.cached and tr1.key != tr0.key and tr1.name == tr0.name
    # the key must change: another random key gives another graph (node positions in metres,
    # far more apart than any rounding)
    assert not np.allclose(t0.positions, t1.positions, atol=1e-6)


class _TextUnit:
    def __init__(self):
        self.calls = 0

    def build(self, d):
        self.calls += 1
        (d / "numbers.txt").write_text("0123456789\n")


def test_a_cached_file_edited_in_place_is_rebuilt(tmp_path):
    """Same size, still readable, no validate hook: only the recorded sha256 can tell."""
    logs: list[str] = []
    unit = _TextUnit()
    a = stages.Runner(tmp_path, log=logs.append).run("s/text", {"n": 1}, unit.build)
    victim = a.file("numbers.txt")
    victim.write_text("0123456780\n")
    b = stages.Runner(tmp_path, log=logs.append).run("s/text", {"n": 1}, unit.build)
    assert unit.calls == 2 and not b.cached
    assert victim.read_text() == "0123456789\n"
    assert any("sha256" in m for m in logs), logs


# an edit of this module or stage function -> the stage kinds whose units must rebuild. A module
# reaches a stage through the imports of the modules the stage names (importing
# ``deformjax.dynamics.data`` runs the package's ``__init__``, which imports training too).
CODE_EDITS = {
    "deformjax.sim.render": ALL,
    "deformjax.sim.raster": ALL,
    "deformjax.sim.fingers": ALL,
    "deformjax.perception.markers": ALL,
    # the flow field reaches every stage (deformjax.perception imports perception.contact, which
    # imports perception.flow_field); the predictor and its carrying only the flow-guided tracks,
    # which the dataset does not read (it takes the thesis' BC-GNG tracks)
    "deformjax.perception.flow_field": ALL,
    "deformjax.perception.carry": frozenset({"track"}),
    "deformjax.perception.flow": frozenset({"track"}),
    "deformjax.gng.growing": TRACKS_ON,
    "deformjax.tracks": TRACKS_ON,
    "deformjax.dynamics.data": DATASET_ON,
    "deformjax.dynamics.training": DATASET_ON,
    "deformjax.pipeline.observe.observe": ALL,
    "deformjax.pipeline.track.track": TRACKS_ON,
    "deformjax.pipeline.dataset.dataset": DATASET_ON,
    "deformjax.pipeline.train.train": MODELS_ON,
    "deformjax.pipeline.rollout.rollout": frozenset({"rollout"}),
}


@pytest.mark.parametrize("edited", sorted(CODE_EDITS))
def test_editing_a_stage_module_rebuilds_what_it_feeds(edited, base_units, tmp_path, monkeypatch):
    original = stages._part_digests

    def edited_digests(part, exclude=()):
        digests = dict(original(part, exclude))
        if edited in digests:
            digests[edited] = "edited" + digests[edited]
        return digests

    monkeypatch.setattr(stages, "_part_digests", edited_digests)
    changed = pipeline_run.plan(BASE)
    assert rebuilt_and_added(base_units, changed) == (set(CODE_EDITS[edited]), set())

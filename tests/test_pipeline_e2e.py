"""`deformjax reproduce --preset tiny` end to end: every figure and the report come out, a rerun
skips every finished stage, a damaged intermediate file is rebuilt (not trusted)."""

import json
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
from report_tables import TABLES, check_report

from deformjax import cli
from deformjax.pipeline import run as pipeline_run
from deformjax.pipeline import schema
from deformjax.pipeline.stages import StageError

FIGURES = [
    "fig3_10_gng_sequence",
    "fig3_11_cgng_sequence",
    "fig3_12_bcgng_sequence",
    "fig4_6_augmented_graph",
    "fig3_13_runtime_sequence",
    "fig3_14_runtime_mean",
    "fig3_15_displacement",
    "fig3_16_gng_nodes",
    "fig3_17_cgng_nodes",
    "fig3_18_bcgng_nodes",
    "correspondence",
    "fig4_7_training",
    "fig4_8_in_vs_propnet",
    "fig4_9_rollout_rmse",
]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    status = cli.main(
        ["reproduce", "--preset", "tiny", "--out", str(out), "--no-progress", "--jobs", "2"]
    )
    return out, status


def _metrics(out):
    return json.loads((Path(out) / "metrics.json").read_text())


def test_tiny_produces_every_figure_and_the_report(tiny_run):
    out, status = tiny_run
    m = _metrics(out)
    assert status == 0, m.get("failures")
    for name in FIGURES:
        png = out / m["figures"][name]
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    # the report's figure list (schema.FIGURES) is what the experiments draw
    assert sorted(m["figures"]) == sorted(FIGURES) == sorted(schema.FIGURES)
    report = (out / "report.md").read_text()
    for name in FIGURES:
        assert m["figures"][name] in report, name
    for method in ("gng", "cgng", "bcgng"):
        t = m["tracking"][method]
        for key in ("ms_per_frame", "correspondence_mm", "smoothness"):
            assert np.isfinite(t[key]) and t[key] > 0, (method, key)
    for model in ("in", "propnet"):
        d = m["dynamics"][model]
        assert len(d["val_mse"]) == m["preset"]["epochs"]
        assert all(np.isfinite(v) and v > 0 for v in d["val_mse"])
        assert np.isfinite(d["single_step_rmse_m"]) and d["single_step_rmse_m"] > 0
        assert 0 <= d["horizon_1mm_frames"] <= m["preset"]["frames"]
    # the report quotes the metrics' numbers, not others
    assert f"{m['tracking']['bcgng']['correspondence_mm']:.3g}" in report


def test_the_run_builds_exactly_the_planned_stage_units(tiny_run):
    """``plan(preset)`` lists the units a run builds, with the keys it builds them under."""
    out, _ = tiny_run
    ran = _metrics(out)["stages"]
    assert len({s["name"] for s in ran}) == len(ran)  # each unit once
    assert {s["name"]: s["key"] for s in ran} == pipeline_run.plan(pipeline_run.get_preset("tiny"))


def test_every_report_table_shows_metrics_json_cell_by_cell(tiny_run):
    """The real run's report against its metrics.json (``tests/report_tables.py``; the synthetic
    report of ``test_pipeline_report_tables.py`` makes every number distinct)."""
    out, _ = tiny_run
    found, problems = check_report((out / "report.md").read_text(), _metrics(out))
    assert not problems, "\n".join(problems)
    assert sorted(found) == sorted(TABLES)  # the tiny run writes every table, each once


def test_rerun_skips_every_finished_stage(tiny_run):
    out, _ = tiny_run
    status, m = pipeline_run.reproduce(pipeline_run.get_preset("tiny"), out, progress=False)
    assert status == 0
    assert m["stages"] and all(s["cached"] for s in m["stages"]), [
        s for s in m["stages"] if not s["cached"]
    ]


def test_trainings_side_by_side_train_what_one_after_another_trains(tiny_run, tmp_path):
    """The fixture's run trained IN and PropNet side by side (the CLI's default --jobs, pinned
    to 2 by the fixture); trained again one after another from a copy of its
    stages, every epoch's losses are the same. Exact equality: the same function on the same
    inputs and seed, whether or not a thread beside it runs."""
    import shutil

    out, _ = tiny_run
    again = tmp_path / "again"
    shutil.copytree(out, again)
    status, m = pipeline_run.reproduce(
        pipeline_run.get_preset("tiny"), again, force=("train",), progress=False,
        only=("training",), jobs=1,
    )  # fmt: skip
    assert status == 0, m.get("failures")
    rebuilt = sorted(s["name"] for s in m["stages"] if not s["cached"])
    assert rebuilt == ["train/small_sponge/in", "train/small_sponge/propnet"]
    side_by_side = _metrics(out)["dynamics"]
    for model in ("in", "propnet"):
        for key in ("train_mse", "val_mse", "best_epoch"):
            assert m["dynamics"][model][key] == side_by_side[model][key], (model, key)
    # the report says when the train stage's seconds may overlap
    assert m["jobs"] == 1 and "at a time" not in (again / "report.md").read_text()
    _, m2 = pipeline_run.reproduce(
        pipeline_run.get_preset("tiny"), again, progress=False, only=("training",), jobs=2
    )  # every unit cached now
    assert (
        m2["jobs"] == 2
        and "allowed up to 2 trainings at a time" in (again / "report.md").read_text()
    )


def test_trajectories_tracked_side_by_side_are_those_tracked_one_at_a_time(tiny_run, tmp_path):
    """The fixture's run (--jobs 2) observed and tracked trajectories 1 and 2 (timings no report
    shows) in threads; built again one at a time, the same nodes. Exact: the same functions on
    the same seed."""
    import shutil

    from deformjax.pipeline.context import Context
    from deformjax.pipeline.dataset import untimed_seeds
    from deformjax.pipeline.stages import Runner

    out, _ = tiny_run
    tiny = pipeline_run.get_preset("tiny")
    assert untimed_seeds(Context(tiny, out, Runner(out / "stages"), jobs=2), "small_sponge") == [
        1,
        2,
    ]  # trajectory 0: the runtime study's and the tracking table's timings
    again = tmp_path / "again"
    shutil.copytree(out, again)
    force = ("observe/small_sponge/001", "track/small_sponge/001/bcgng-")
    status, m = pipeline_run.reproduce(
        tiny, again, force=force, progress=False, only=("training",), jobs=1
    )
    assert status == 0, m.get("failures")
    rebuilt = sorted(s["name"] for s in m["stages"] if not s["cached"])
    assert rebuilt == ["observe/small_sponge/001", "track/small_sponge/001/bcgng-qe0.005"]
    for run in (out, again):
        (path,) = (run / "stages" / "track" / "small_sponge" / "001" / "bcgng-qe0.005").glob(
            "*/tracks.npz"
        )
        with np.load(path) as d:
            if run == out:
                first = {k: d[k] for k in ("positions", "node_mask", "adjacency")}
            else:
                for k, v in first.items():
                    np.testing.assert_array_equal(d[k], v, err_msg=k)


def test_side_by_side_trainings_resume_and_log_a_damaged_checkpoint_set_aside(tiny_run, tmp_path):
    """Both trainings interrupted after their last epoch's checkpoint (their units' folders put
    back as work folders), PropNet's last checkpoint garbled: run again side by side, both
    resume and each worker thread's warning becomes a `note:` log line: IN has nothing left to
    train, PropNet sets the damaged checkpoint aside and trains that epoch again, ending with
    the losses of the uninterrupted run."""
    import os
    import shutil

    out, _ = tiny_run
    again = tmp_path / "again"
    shutil.copytree(out, again)
    for model in ("in", "propnet"):
        (unit,) = (again / "stages" / "train" / "small_sponge" / model).iterdir()
        (unit / "manifest.json").unlink()
        unit.rename(unit.with_name(f".{unit.name}.work"))  # the runner's resumable build folder
        if model == "propnet":
            for root, _, files in os.walk(
                unit.with_name(f".{unit.name}.work") / "model" / "checkpoints" / "2"
            ):
                for f in files:
                    Path(root, f).write_bytes(b"\x00garbage")
    logs = []
    status, m = pipeline_run.reproduce(
        pipeline_run.get_preset("tiny"), again, progress=False, only=("training",),
        log=logs.append, jobs=2,
    )  # fmt: skip
    assert status == 0, m.get("failures")
    notes = [line for line in logs if line.startswith("[stage] train: note: ")]
    assert len(notes) == 2, logs  # IN: all its epochs trained already; PropNet: the damage
    (done,) = [n for n in notes if "/in/" in n]
    (damaged,) = [n for n in notes if "/propnet/" in n]
    assert "has trained all its 2 epochs" in done
    assert "epoch 2" in damaged and "damaged" in damaged and "corrupt_checkpoints" in damaged
    side_by_side = _metrics(out)["dynamics"]
    for model in ("in", "propnet"):
        (unit,) = (again / "stages" / "train" / "small_sponge" / model).iterdir()
        assert json.loads((unit / "manifest.json").read_text())["info"]["resumed"] is True
        for key in ("train_mse", "val_mse"):
            np.testing.assert_allclose(  # a resumed epoch: as in the dynamics' own resume test
                m["dynamics"][model][key], side_by_side[model][key], rtol=1e-5
            )


def test_a_unit_asked_for_by_two_threads_at_once_is_built_once(tmp_path):
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from deformjax.pipeline.stages import Runner

    runner, builds, gate = Runner(tmp_path / "stages", log=lambda _: None), [], threading.Event()

    def build(path):
        builds.append(path)
        gate.wait(5)  # the second caller arrives while the first builds
        (path / "x.txt").write_text("built")
        return {"n": len(builds)}

    with ThreadPoolExecutor(2) as pool:
        futures = [pool.submit(runner.run, "unit/a", {"v": 1}, build) for _ in range(2)]
        threading.Timer(0.3, gate.set).start()
        results = [f.result() for f in futures]
    assert len(builds) == 1
    assert results[0].path == results[1].path and results[0].info == results[1].info == {"n": 1}
    assert (results[0].path / "x.txt").read_text() == "built"


def test_broken_intermediate_file_is_rebuilt(tiny_run):
    out, _ = tiny_run
    victim = next(
        (out / "stages" / "track" / "small_sponge" / "000" / "gng-qe0.005").rglob("tracks.npz")
    )
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])  # a crash mid-write
    logs = []
    status, m = pipeline_run.reproduce(
        pipeline_run.get_preset("tiny"), out, progress=False, log=logs.append, only=("runtime",)
    )
    assert status == 0
    rebuilt = [s["name"] for s in m["stages"] if not s["cached"]]
    assert rebuilt == ["track/small_sponge/000/gng-qe0.005"], (
        rebuilt
    )  # the simulation is not redone
    assert any("broken" in line for line in logs)
    np.load(victim)  # readable again


def test_experiment_script_runs_alone_from_the_cache(tiny_run, capsys, monkeypatch):
    """``experiments/fig_runtime.py`` alone redraws the runtime figures and rewrites
    ``runtime.json`` (deleted first, so only the script can have written them) from the cached
    track stages, building none: its per-frame times are the ones stored in each stage's
    ``tracks.npz`` under the right method and QE_max, and its means follow from them (Section
    3.3.3: frames after the first)."""
    from deformjax.tracks import load_tracks

    out, _ = tiny_run
    m = _metrics(out)

    def stage_dirs():
        # A stage unit holds one folder per cache key (hidden folders are builds in progress).
        root = out / "stages" / "track"
        return sorted(p for p in root.glob("*/*/*/*") if p.is_dir() and p.name[0] != ".")

    before = stage_dirs()
    runtime_json = out / "figures" / "runtime.json"
    pngs = [out / m["figures"][k] for k in ("fig3_13_runtime_sequence", "fig3_14_runtime_mean")]
    for path in [runtime_json, *pngs]:
        path.unlink()
    capsys.readouterr()
    monkeypatch.setattr(sys, "argv", ["fig_runtime.py", "--preset", "tiny", "--out", str(out)])
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(
            str(Path(__file__).parents[1] / "experiments" / "fig_runtime.py"), run_name="__main__"
        )
    assert exit_.value.code == 0
    assert stage_dirs() == before  # nothing rebuilt: the script read the cache
    printed = json.loads(capsys.readouterr().out)
    assert Path(printed["json"]) == runtime_json
    assert sorted(Path(f).name for f in printed["figures"].values()) == sorted(p.name for p in pngs)
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    rt = json.loads(runtime_json.read_text())
    preset = pipeline_run.get_preset("tiny")
    obj, seed = m["figure_object"], preset.seeds[0]
    assert rt["object"] == obj and rt["seed"] == seed
    stage_root = out / "stages" / "track" / obj / f"{seed:03d}"
    qes = [f"{q:g}" for q in preset.qe_sweep]
    assert sorted(rt["seconds_per_frame"]) == sorted(qes)
    for qe in qes:
        assert sorted(rt["seconds_per_frame"][qe]) == sorted(preset.methods)
        for method in preset.methods:
            (key_dir,) = [d for d in before if d.parent == stage_root / f"{method}-qe{qe}"]
            tracks = load_tracks(key_dir / "tracks.npz")
            assert tracks.method == method
            stored = np.asarray(tracks.extra["seconds_per_frame"], np.float64)
            # JSON round-trips float64 exactly: the same numbers, not a recomputation.
            np.testing.assert_array_equal(rt["seconds_per_frame"][qe][method], stored)
            info = rt["by_method"][method][qe]
            assert info["frames"] == stored.size == preset.frames
            # Mean of frames after the first, recomputed here: summation order may differ.
            assert info["ms_per_frame"] == pytest.approx(1e3 * stored[1:].mean(), rel=1e-12)
            assert info["first_frame_ms"] == pytest.approx(1e3 * stored[0], rel=1e-12)
            # The report's metrics quote the same stage results.
            by_qe = m["tracking"][method]["by_qe"][qe]
            assert by_qe["ms_per_frame"] == info["ms_per_frame"]


def test_missing_stage_module_fails_with_a_clear_message():
    with pytest.raises(StageError, match="stage 'observe' needs deformjax.no_such_module"):
        pipeline_run.require("deformjax.no_such_module", "observe", "the synthetic world")

"""Every table of ``report.md`` shows, cell by cell, the number ``metrics.json`` holds for it.

The metrics here are synthetic with every number distinct by more than the report's rounding
(3 % apart, 3 significant digits shown), so a swapped column or row, or a column filled from
another metric, disagrees with ``tests/report_tables.py``'s own map of which metric each column
shows. The same check runs on a real run's report in ``test_pipeline_e2e.py``. Planting a swapped
column in the report's declared columns must fail the check.
"""

from __future__ import annotations

import itertools
import json

import pytest
from report_tables import MIXED_TRACKS, TABLES, check_report, table_intros

from deformjax.pipeline import report


def _distinct_metrics() -> dict:
    """A full metrics dict (every table has rows) whose numbers all differ by at least 3 %."""
    counter = itertools.count()

    def num() -> float:
        return 1.5 * 1.031 ** next(counter)

    def count() -> int:
        return 100 + 7 * next(counter)

    tracking: dict = {}
    for m in ("gng", "cgng", "bcgng", "bcgng_flow"):
        tracking[m] = {
            k: num()
            for k in (
                "ms_per_frame", "first_frame_ms", "nodes_mean", "qe_mean_m", "iterations_mean",
                "correspondence_mm", "drift_mm", "drift_deepest_mm", "drift_end_mm",
                "frozen_drift_mm", "frozen_drift_deepest_mm", "frozen_drift_end_mm",
                "smoothness", "smoothness_global",
            )
        }  # fmt: skip
        tracking[m]["trajectories"] = 1
        if m != "bcgng_flow":
            tracking[m]["by_qe"] = {
                qe: {k: num() for k in ("ms_per_frame", "first_frame_ms", "nodes_mean")}
                for qe in ("0.007", "0.005", "0.003")
            }
    tracking["k"] = 8
    dynamics: dict = {}
    # IN and PropNet on the thesis' tracks, the relational model on the flow-guided ones
    tracks = {"in": "bcgng", "propnet": "bcgng", "relational": "bcgng_flow"}
    for m in ("in", "propnet", "relational"):
        phases = {
            phase: {
                "frames": count(),
                "horizon_1mm_frames": count(),
                "horizon_1mm_frames_v0": count(),
                **{
                    k: num()
                    for k in ("rmse_m", "rmse_v0_m", "skill", "rmse_material_m", "skill_material")
                },
            }
            for phase in ("contact", "rest")
        }
        dynamics[m] = {
            "train_mse": [num() for _ in range(3)],
            "val_mse": [num() for _ in range(3)],
            "params": count(),
            "val_velocity_rms_mps": num(),
            "single_step_rmse_m": num(),
            "horizon_1mm_frames": count(),
            "rmse_by_T": {T: num() for T in ("1", "8", "24")},
            "score_period": 8,
            "tracks": tracks[m],
            **phases,
        }
    perception = {
        k: num()
        for k in (
            "iou_mean", "points_mean", "fingertip_seen_fraction", "fingertip_error_mm_median",
            "sim_ms_per_frame", "perception_ms_per_frame",
        )
    }  # fmt: skip
    stages = [
        {"name": f"{kind}/x/{i}", "key": f"k{i}", "cached": i % 2 == 0, "build_seconds": num()}
        for kind, n in (("observe", 2), ("track", 5), ("dataset", 1), ("train", 3))
        for i in range(n)
    ]
    stages.append(dict(stages[0]))  # a unit used twice in a run counts once
    return {
        "preset": {"name": "synthetic", "objects": ["small_sponge"], "frames": 24},
        "figure_object": "small_sponge",
        "wall_seconds": num(),
        "failures": {},
        "figures": {},
        "tracking": tracking,
        "dynamics": dynamics,
        "perception": perception,
        "stages": stages,
    }


@pytest.fixture
def written(tmp_path):
    """metrics.json written and read back (the report renders what the JSON holds); ``change``
    edits the metrics first."""

    def write(change=lambda metrics: None):
        metrics = _distinct_metrics()
        change(metrics)
        report.write_metrics(tmp_path / "metrics.json", metrics)
        metrics = json.loads((tmp_path / "metrics.json").read_text())
        report.write_report(tmp_path, metrics)
        return (tmp_path / "report.md").read_text(), metrics

    return write


def test_every_table_shows_its_metrics_cell_by_cell(written):
    text, metrics = written()
    found, problems = check_report(text, metrics)
    assert not problems, "\n".join(problems)
    # every table the check knows is in the report, each once, each with rows
    assert sorted(found) == sorted(TABLES)
    assert all(TABLES[h](metrics) for h in found)


PLANTS = {
    "correspondence: drift and frozen drift swapped": (
        "CORRESPONDENCE_COLUMNS",
        lambda cols: (cols[0], cols[1], cols[5], *cols[3:5], cols[2], *cols[6:]),
    ),
    "smoothness: nodes and centroid swapped": (
        "SMOOTHNESS_COLUMNS",
        lambda cols: (cols[0], (cols[1][0], cols[2][1]), (cols[2][0], cols[1][1])),
    ),
    "sweep: ms/frame filled with the first frame's time": (
        "SWEEP_COLUMNS",
        lambda cols: (*cols[:2], (cols[2][0], "first_frame_ms"), *cols[3:]),
    ),
    "perception: IoU and points swapped": (
        "PERCEPTION_COLUMNS",
        lambda cols: ((cols[0][0], cols[1][1]), (cols[1][0], cols[0][1]), *cols[2:]),
    ),
    "training: every model shown on the thesis' tracks": (
        "_tracks_label",
        lambda f: lambda d: "BC-GNG",
    ),
    "rollout tables: models on different tracks compared without saying so": (
        "_mixed_tracks",
        lambda f: lambda *args: "",
    ),
    "runtime: ours and first-frame headers swapped": (
        "RUNTIME_HEADER",
        lambda h: (h[0], h[4], *h[2:4], h[1], *h[5:]),
    ),
}


@pytest.mark.parametrize("plant", sorted(PLANTS))
def test_a_planted_swap_fails_the_check(plant, written, monkeypatch):
    name, change = PLANTS[plant]
    monkeypatch.setattr(report, name, change(getattr(report, name)))
    text, metrics = written()
    found, problems = check_report(text, metrics)
    assert problems, f"the check passed a report with {plant}"


def test_the_rollout_tables_say_when_the_models_learned_from_different_tracks(written):
    """The single-step / horizon table and the RMSE-by-T table (no tracks column) introduce
    models on different tracks with the groups; on one kind of tracks they say nothing."""
    text, metrics = written()
    intros = table_intros(text)
    for header in (report.ROLLOUT_HEADER, report.RMSE_BY_T_HEADER):
        assert "IN, PropNet from BC-GNG; relational from BC-GNG + flow" in intros[header]
        assert MIXED_TRACKS in intros[header]

    def same_tracks(m):
        for d in m["dynamics"].values():
            d["tracks"] = "bcgng"

    text, metrics = written(same_tracks)
    found, problems = check_report(text, metrics)
    assert not problems, "\n".join(problems)
    assert MIXED_TRACKS not in text
    # the same report read against metrics that claim mixed tracks: the check sees the silence
    assert check_report(text, _distinct_metrics())[1]


def _settings_line(tmp_path, models) -> str:
    metrics = _distinct_metrics()
    metrics["dynamics"] = {m: metrics["dynamics"][m] for m in models}
    metrics["preset"] |= {
        "models": list(models),
        "dynamics_method_by_model": {"relational": "bcgng_flow"},
        "train_by_model": {"relational": {"epochs": 7}, "in": {"epochs": 5}},
        "model_by_model": {"relational": {"latent": 64}},
    }
    text = open(report.write_report(tmp_path, metrics)).read()
    return next(ln for ln in text.splitlines() if ln.startswith("Settings beyond the thesis"))


def test_the_settings_line_lists_only_the_models_that_ran(tmp_path):
    """Per-model settings (tracks, training budget, model size) of a model the run did not
    train (``--models in propnet`` of a preset that gives the relational model its own) are
    left out; those of a model that ran are listed."""
    without = _settings_line(tmp_path, ("in", "propnet"))
    assert "`train.in.epochs=5`" in without
    assert "relational" not in without
    full = _settings_line(tmp_path, ("in", "propnet", "relational"))
    for setting in ("tracks.relational=bcgng_flow", "train.relational.epochs=7",
                    "model.relational.latent=64", "train.in.epochs=5"):  # fmt: skip
        assert f"`{setting}`" in full

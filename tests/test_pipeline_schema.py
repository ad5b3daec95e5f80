"""The metrics schema: experiments' slices merge into one ``metrics.json`` layout, and a stage
result that lacks a field the schema requires is refused by name."""

from __future__ import annotations

from pathlib import Path

import pytest

from deformjax.pipeline import schema


def test_pick_takes_the_schema_fields_and_names_a_missing_one():
    info = {"ms_per_frame": 2.0, "first_frame_ms": 9.0, "nodes_mean": 30.0, "qe_mean_m": 0.004,
            "iterations_mean": 1.5, "median_ms": 1.9}  # fmt: skip
    assert schema.pick(schema.RuntimeStats, info) == {
        k: v for k, v in info.items() if k != "median_ms"
    }
    del info["qe_mean_m"]
    with pytest.raises(KeyError, match="RuntimeStats needs qe_mean_m"):
        schema.pick(schema.RuntimeStats, info)
    # optional fields are taken when present, never required
    assert schema.pick(schema.RolloutPhaseMetrics, {"score_period": 8, "x": 1}) == {
        "score_period": 8
    }


def test_slices_of_two_experiments_merge_into_one_method_entry(tmp_path):
    runtime = schema.ExperimentResult(
        record={},
        figures={"fig3_13_runtime_sequence": str(tmp_path / "figures" / "a.png")},
        metrics={"tracking": {"bcgng": {"by_qe": {"0.005": {"ms_per_frame": 1.0}}}}},
    )
    quality = {"correspondence_mm": 2.0, "ms_per_frame": 1.1}
    corr = schema.ExperimentResult(
        record={}, figures={}, metrics={"tracking": {"bcgng": quality, "k": 8}}
    )
    sweep = schema.ExperimentResult(
        record={}, figures={}, metrics={"tracking": {"bcgng": {"by_qe": {"0.007": {}}}}}
    )
    results = {"runtime": runtime, "corr": corr, "sweep": sweep}
    m = schema.assemble_metrics({"name": "x"}, "ball", Path(tmp_path), results, {}, 3.0, [])
    assert m["tracking"] == {
        "bcgng": {"by_qe": {"0.005": {"ms_per_frame": 1.0}, "0.007": {}},
                  "correspondence_mm": 2.0, "ms_per_frame": 1.1},
        "k": 8,
    }  # fmt: skip
    assert m["figures"] == {"fig3_13_runtime_sequence": "figures/a.png"}  # relative to the run
    assert m["dynamics"] == {} and m["failures"] == {} and m["wall_seconds"] == 3.0
    # the experiments' own dicts are not changed by the merge
    assert quality == {"correspondence_mm": 2.0, "ms_per_frame": 1.1}
    assert runtime.metrics["tracking"]["bcgng"] == {"by_qe": {"0.005": {"ms_per_frame": 1.0}}}


def test_every_report_section_has_its_figures_in_order():
    sections = {f.section for f in schema.FIGURES.values()}
    assert sections == {"graphs", "runtime", "smoothing", "correspondence", "training", "rollout"}
    assert [n for n, _ in schema.section_figures("runtime")] == [
        "fig3_13_runtime_sequence",
        "fig3_14_runtime_mean",
    ]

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
from report_tables import TABLES, check_report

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
    """metrics.json written and read back (the report renders what the JSON holds)."""

    def write():
        report.write_metrics(tmp_path / "metrics.json", _distinct_metrics())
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

"""Figures and report from plain arrays: every figure writes a PNG; the report's numbers are the
metrics' numbers and its reading follows them."""

import json

import numpy as np

from deformjax.gng.plot import THESIS_VIEW, plot_graph_sequence
from deformjax.pipeline import figures, report


def _metrics(bc_fast=True):
    tr = {}
    for m, ms, sm, co in (
        ("gng", 300.0, 2.0, 20.0),
        ("cgng", 30.0, 0.5, 4.0),
        ("bcgng", 3.0, 0.2, 2.0),
    ):
        tr[m] = {
            "ms_per_frame": ms if bc_fast or m != "bcgng" else 1e4,
            "first_frame_ms": 500.0,
            "smoothness": sm,
            "smoothness_global": sm / 3,
            "correspondence_mm": co,
            "correspondence_drift_mm": co / 2,
            "nodes_mean": 60.0,
            "qe_mean_m": 0.0048,
            "iterations_mean": 1.2,
            "by_qe": {"0.005": {"ms_per_frame": ms, "nodes_mean": 60.0}},
        }
    tr["k"] = 8
    dy = {
        "in": {
            "val_mse": [3e-6, 2e-6, 1e-6],
            "train_mse": [4e-6, 2e-6, 1e-6],
            "single_step_rmse_m": 2e-6,
            "horizon_1mm_frames": 40,
            "rmse_by_T": {"1": 2e-6, "50": 4e-4},
            "params": 491003,
        },
        "propnet": {
            "val_mse": [2e-6, 1e-6, 1e-6],
            "train_mse": [3e-6, 1e-6, 1e-6],
            "single_step_rmse_m": 1e-6,
            "horizon_1mm_frames": 55,
            "rmse_by_T": {"1": 1e-6},
            "params": 491003,
        },
    }
    return {
        "preset": {"name": "tiny", "objects": ["small_sponge"], "frames": 100},
        "tracking": tr,
        "dynamics": dy,
        "figure_object": "small_sponge",
        "figures": {},
        "wall_seconds": 12.5,
    }


def test_reading_follows_the_numbers():
    text = "\n".join(report.reading(_metrics()))
    assert "Fastest: BC-GNG" in text and "this agrees with the thesis" in text
    assert (
        "PropNet vs IN" in text and "does NOT" not in text.split("PropNet vs IN")[1].split("\n")[0]
    )
    slow = "\n".join(report.reading(_metrics(bc_fast=False)))
    assert "Fastest: C-GNG" in slow and "does NOT agree" in slow


def test_report_and_metrics_written(tmp_path):
    m = _metrics()
    m["failures"] = {"rollout": "deformjax.dynamics has no rollout yet"}
    report.write_metrics(tmp_path / "metrics.json", m)
    path = report.write_report(tmp_path, m)
    text = open(path).read()
    assert (
        json.loads((tmp_path / "metrics.json").read_text())["tracking"]["bcgng"]["ms_per_frame"]
        == 3.0
    )
    for thesis_number in ("| 80.7 |", "| 7.4 |", "| 0.4 |", "| 34 |", "| 50 |"):
        assert thesis_number in text
    assert "rollout" in text and "did not run" in text


def test_every_figure_function_writes_a_png(tmp_path):
    rng = np.random.default_rng(0)
    T, M = 30, 12
    pos = rng.normal(size=(3, M, 3)) * 0.01
    adj = np.zeros((3, M, M), bool)
    adj[:, 0, 1] = adj[:, 1, 0] = True
    paths = [
        plot_graph_sequence(
            tmp_path / "seq.png",
            pos,
            np.ones((3, M), bool),
            adj,
            [0, 1, 2],
            points=rng.normal(size=(3, 50, 3)) * 0.01,
            points_mask=np.ones((3, 50), bool),
            contacts=rng.normal(size=(3, 3, 3)) * 0.01,
            contact_edges=rng.random((3, 3, M)) > 0.7,
            view=THESIS_VIEW,
        ),
        figures.plot_runtime_sequence(
            tmp_path / "rs.png",
            {0.005: {"gng": rng.random(T) + 0.1, "bcgng": rng.random(T) * 1e-3 + 1e-4}},
        ),
        figures.plot_runtime_mean(
            tmp_path / "rm.png",
            {0.007: {"gng": 0.2, "bcgng": 1e-3}, 0.005: {"gng": 0.3, "bcgng": 2e-3}},
        ),
        figures.plot_displacement(
            tmp_path / "d.png",
            {"gng": rng.normal(size=(T, 3))},
            {"gng": rng.normal(size=(T, 3))},
            smoothness={"gng": 1.0},
        ),
        figures.plot_local_nodes(
            tmp_path / "n.png",
            rng.normal(size=(T, 6, 3)),
            "bcgng",
            reference=rng.normal(size=(T, 6, 3)),
            correspondence=1.5,
            figure_number="3.18",
        ),
        figures.plot_correspondence(tmp_path / "c.png", {"gng": rng.random(T)}, {"gng": 1.0}),
        figures.plot_loss_curves(
            tmp_path / "t.png", {"in": {"train": [1e-5, 1e-6], "val": [2e-5, 3e-6]}}
        ),
        figures.plot_loss_curves(
            tmp_path / "tc.png",
            {
                "in": {"train": [1e-5, 1e-6], "val": [2e-5, 3e-6]},
                "propnet": {"train": [1e-5], "val": [1e-5]},
            },
            panels="split",
        ),
        figures.plot_rollout_rmse(
            tmp_path / "r.png",
            {"in": {1: rng.random(T) * 1e-5, T: np.linspace(0, 3e-3, T)}},
            horizons={"in": {T: 10}},
        ),
    ]
    for p in paths:
        data = open(p, "rb").read()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, p

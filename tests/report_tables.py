"""The report's tables read back from ``report.md`` and checked cell by cell against the metrics
they claim to show.

Each table is named by its header row; :data:`TABLES` says, independently of the report's code,
which metric each column of each table shows (so a column the report swaps, or fills from
another metric, disagrees here). :func:`check_report` parses every table of a report, refuses a
table this file does not know (a new table needs its row here) and returns the cells that
disagree with ``metrics``, and each table comparing models without a tracks column whose
introducing sentence does not say that the models learned from different tracks where they did
(or says it where they did not).

A cell shows 3 significant digits (``report._fmt``): a float agrees with its metric within half a
unit of the third digit, relative 5e-3. Integers, ``-`` (None), ``n/a`` (NaN) and labels compare
exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

METHOD_LABELS = {"gng": "GNG", "cgng": "C-GNG", "bcgng": "BC-GNG", "bcgng_flow": "BC-GNG + flow"}
MODEL_LABELS = {"in": "IN", "propnet": "PropNet", "relational": "relational"}
THESIS_SECONDS = {"gng": 80.7, "cgng": 7.4, "bcgng": 0.4}  # Section 3.3.1
THESIS_NODES, THESIS_MSE, THESIS_SINGLE_STEP, THESIS_HORIZON = 34, 1e-9, 1e-7, 50
DIGITS_REL = 5e-3  # 3 significant digits shown


def parse_tables(markdown: str) -> list[tuple[tuple[str, ...], list[list[str]]]]:
    """Every pipe table of ``markdown``: (header cells, body rows of cells)."""
    lines = markdown.splitlines()
    out = []
    i = 0
    while i + 1 < len(lines):
        if lines[i].startswith("|") and lines[i + 1].startswith("|---"):
            header = tuple(c.strip() for c in lines[i].strip().strip("|").split("|"))
            rows = []
            i += 2
            while i < len(lines) and lines[i].startswith("|"):
                rows.append([c.strip() for c in lines[i].strip().strip("|").split("|")])
                i += 1
            out.append((header, rows))
        else:
            i += 1
    return out


def table_intros(markdown: str) -> dict[tuple[str, ...], str]:
    """The line above each pipe table of ``markdown`` (its introducing sentence), by header."""
    lines = markdown.splitlines()
    out = {}
    for i in range(1, len(lines) - 1):
        if lines[i].startswith("|") and lines[i + 1].startswith("|---"):
            if not lines[i - 1].startswith("|"):
                header = tuple(c.strip() for c in lines[i].strip().strip("|").split("|"))
                above = [ln for ln in lines[:i] if ln.strip()]
                out[header] = above[-1] if above else ""
    return out


def cell_agrees(cell: str, value: Any) -> bool:
    if value is None:
        return cell == "-"
    if isinstance(value, bool):
        return cell == ("yes" if value else "no")
    if isinstance(value, int):
        return cell == str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return cell == "n/a"
        try:
            shown = float(cell)
        except ValueError:
            return False
        return math.isclose(shown, value, rel_tol=DIGITS_REL, abs_tol=0.0)
    return cell == str(value)


def _thesis_methods(m) -> list[str]:
    return [k for k in ("gng", "cgng", "bcgng") if k in m.get("tracking", {})]


def _tracked(m) -> list[str]:
    return _thesis_methods(m) + [k for k in ("bcgng_flow",) if k in m.get("tracking", {})]


def _models(m) -> list[str]:
    return [k for k in ("in", "propnet", "relational") if k in m.get("dynamics", {})]


def _perception(m):
    p = m["perception"]
    keys = ("iou_mean", "points_mean", "fingertip_seen_fraction", "fingertip_error_mm_median",
            "sim_ms_per_frame", "perception_ms_per_frame")  # fmt: skip
    return [[p.get(k) for k in keys]]


def _runtime(m):
    tr = m["tracking"]
    rows = []
    for k in _thesis_methods(m):
        t = tr[k]
        rows.append(
            [METHOD_LABELS[k], t["ms_per_frame"], THESIS_SECONDS[k],
             THESIS_SECONDS[k] / (t["ms_per_frame"] / 1e3), t["first_frame_ms"], t["nodes_mean"],
             THESIS_NODES, t["qe_mean_m"], t["iterations_mean"]]
        )  # fmt: skip
    return rows


def _sweep(m):
    tr = m["tracking"]
    rows = []
    for k in _thesis_methods(m):
        for qe in sorted(tr[k].get("by_qe", {}), key=lambda q: -float(q)):
            v = tr[k]["by_qe"][qe]
            rows.append(
                [METHOD_LABELS[k], float(qe), v["ms_per_frame"], v["first_frame_ms"],
                 v["nodes_mean"]]
            )  # fmt: skip
    return rows


def _smoothness(m):
    tr = m["tracking"]
    return [
        [METHOD_LABELS[k], tr[k]["smoothness"], tr[k]["smoothness_global"]]
        for k in _thesis_methods(m)
    ]


def _correspondence(m):
    tr = m["tracking"]
    keys = ("correspondence_mm", "drift_mm", "drift_deepest_mm", "drift_end_mm",
            "frozen_drift_mm", "frozen_drift_deepest_mm", "frozen_drift_end_mm")  # fmt: skip
    return [[METHOD_LABELS[k]] + [tr[k].get(c) for c in keys] for k in _tracked(m)]


def _training(m):
    dy = m["dynamics"]
    return [
        [MODEL_LABELS[k], METHOD_LABELS[dy[k]["tracks"]] if "tracks" in dy[k] else None,
         dy[k]["params"], dy[k]["train_mse"][-1], dy[k]["val_mse"][0], dy[k]["val_mse"][-1],
         THESIS_MSE]
        for k in _models(m)
    ]  # fmt: skip


def _rollout(m):
    dy = m["dynamics"]
    return [
        [MODEL_LABELS[k], dy[k]["single_step_rmse_m"], THESIS_SINGLE_STEP,
         dy[k]["horizon_1mm_frames"], THESIS_HORIZON]
        for k in _models(m)
    ]  # fmt: skip


def _rmse_by_T(m):
    dy = m["dynamics"]
    return [
        [MODEL_LABELS[k], int(T), dy[k]["rmse_by_T"][T]]
        for k in _models(m)
        for T in sorted(dy[k].get("rmse_by_T", {}), key=int)
    ]


def _phases(m):
    dy = m["dynamics"]
    keys = ("frames", "horizon_1mm_frames", "horizon_1mm_frames_v0", "rmse_m", "rmse_v0_m",
            "skill", "rmse_material_m", "skill_material")  # fmt: skip
    return [
        [MODEL_LABELS[k], phase] + [dy[k][phase].get(c) for c in keys]
        for k in _models(m)
        for phase in ("contact", "rest")
        if (dy[k].get(phase) or {}).get("frames")
    ]


def _stage_time(m):
    kinds: dict[str, list] = {}
    seen = set()
    for h in m.get("stages") or []:
        if (h["name"], h["key"]) in seen:
            continue
        seen.add((h["name"], h["key"]))
        row = kinds.setdefault(h["name"].split("/")[0], [0, 0, 0.0])
        row[0] += 1
        row[1] += 0 if h["cached"] else 1
        row[2] += float(h["build_seconds"])
    return [[k, *v] for k, v in kinds.items()]


TABLES: dict[tuple[str, ...], Callable[[dict], list[list[Any]]]] = {
    ("mask IoU (mean)", "points per cloud", "fingertip frames seen",
     "fingertip error (median mm)", "sim+render ms/frame", "perception ms/frame"): _perception,
    ("method", "ours ms/frame", "thesis s/frame", "thesis/ours", "first frame ms",
     "nodes (ours)", "nodes (thesis)", "mean QE (m)", "iterations/frame"): _runtime,
    ("method", "QE_max (m)", "ms/frame", "first frame ms", "nodes"): _sweep,
    ("method", "smoothness, nodes (mm)", "smoothness, centroid (mm)"): _smoothness,
    ("method", "correspondence (mm)", "drift mean (mm)", "drift deepest (mm)", "drift end (mm)",
     "frozen drift mean (mm)", "frozen drift deepest (mm)",
     "frozen drift end (mm)"): _correspondence,
    ("model", "tracks", "params", "train MSE last (m^2/s^2)", "val MSE first", "val MSE last",
     "thesis MSE order"): _training,
    ("model", "single-step RMSE (m)", "thesis single-step", "1 mm horizon (frames)",
     "thesis horizon"): _rollout,
    ("model", "T", "mean RMSE (m)"): _rmse_by_T,
    ("model", "phase", "frames", "1 mm horizon", "v = 0 horizon", "RMSE (m)", "v = 0 RMSE (m)",
     "skill", "material RMSE (m)", "material skill"): _phases,
    ("stage", "units", "built this run", "seconds"): _stage_time,
}  # fmt: skip
"""Each table the report writes, by its header: the rows it must show, from the metrics."""

MIXED_TRACKS = "learned from different tracks"
"""What a table comparing models without a tracks column says where their tracks differ."""


def _without_tracks_column() -> list[tuple[str, ...]]:
    """The tables that compare models but show no tracks column (the model tables but the
    training one): their introducing sentence must say when the models' tracks differ."""
    return [h for h in TABLES if h[0] == "model" and "tracks" not in h]


def _tracks_problems(markdown: str, metrics: dict) -> list[str]:
    """Each model table without a tracks column that hides models on different tracks (or
    claims different tracks for models on one), with the groups of its sentence checked."""
    dy = metrics.get("dynamics") or {}
    tracks = {k: dy[k]["tracks"] for k in _models(metrics) if dy[k].get("tracks")}
    mixed = len(set(tracks.values())) > 1
    problems = []
    for header, intro in table_intros(markdown).items():
        if header not in _without_tracks_column():
            continue
        if (MIXED_TRACKS in intro) != mixed:
            said = "says" if MIXED_TRACKS in intro else "does not say"
            problems.append(f"{header[:2]}: {said} {MIXED_TRACKS!r} for tracks {tracks}: {intro!r}")
        elif mixed:
            for method in sorted(set(tracks.values())):
                labels = ", ".join(MODEL_LABELS[k] for k, t in tracks.items() if t == method)
                if f"{labels} from {METHOD_LABELS[method]}" not in intro:
                    problems.append(
                        f"{header[:2]}: the sentence does not name {labels} from "
                        f"{METHOD_LABELS[method]}: {intro!r}"
                    )
    return problems


def check_report(markdown: str, metrics: dict) -> tuple[list[tuple[str, ...]], list[str]]:
    """(the headers of the tables found, every disagreement as a readable line)."""
    problems, found = [], []
    for header, rows in parse_tables(markdown):
        found.append(header)
        if header not in TABLES:
            problems.append(f"a table this check does not know: {header}")
            continue
        expected = TABLES[header](metrics)
        if len(rows) != len(expected):
            problems.append(f"{header[:2]}: {len(rows)} rows, expected {len(expected)}")
            continue
        for r, (row, want) in enumerate(zip(rows, expected)):
            if len(row) != len(want):
                problems.append(f"{header[:2]} row {r}: {len(row)} cells, expected {len(want)}")
                continue
            for column, cell, value in zip(header, row, want):
                if not cell_agrees(cell, value):
                    problems.append(f"{header[:2]} row {r}, {column!r}: {cell!r} is not {value!r}")
    return found, problems + _tracks_problems(markdown, metrics)

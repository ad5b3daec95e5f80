"""``metrics.json`` and ``report.md``: every number of a run, beside the thesis' own.

:func:`write_metrics` writes the metrics dict as it is (atomically). :func:`write_report` renders
``report.md`` from the same dict, so the report never shows a number that is not in the JSON. The
report has one section per figure group (the figure, a table of our numbers beside the thesis',
and what the numbers say), then a reading that compares the thesis' qualitative findings with ours.
The reading's sentences are chosen by comparing numbers, never written in advance.

The layout of ``metrics`` is :mod:`deformjax.pipeline.schema` (missing parts are reported as not
run); each section's figures are the schema's :data:`~deformjax.pipeline.schema.FIGURES` of that
section, and each table's columns are declared once here (``*_COLUMNS``: header and the metric
key each column shows; ``*_HEADER`` where a column shows the thesis' number beside ours).
Models of one run may learn from different tracks (the preset's ``dynamics_method_by_model``):
the training table has a tracks column, and every other table of models says so in the sentence
that introduces it. The settings line lists per-model settings of the models the run trained
only.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from deformjax.pipeline.schema import Metrics, section_figures
from deformjax.pipeline.stages import write_json_atomic

THESIS = {
    "seconds_per_frame": {"gng": 80.7, "cgng": 7.4, "bcgng": 0.4},  # Section 3.3.1, QE 0.005
    "nodes_at_0.005": 34,  # Section 3.3.1
    "mse_order": 1e-9,  # Section 4.4.1, Fig. 4.7
    "single_step_rmse_order_m": 1e-7,  # Section 4.4.1, Fig. 4.9
    "horizon_frames": 50,  # Section 4.4.1, Fig. 4.9
}
METHOD_LABELS = {"gng": "GNG", "cgng": "C-GNG", "bcgng": "BC-GNG", "bcgng_flow": "BC-GNG + flow"}
MODEL_LABELS = {"in": "IN", "propnet": "PropNet", "relational": "relational"}


def write_metrics(path: str | os.PathLike, metrics: Metrics) -> None:
    write_json_atomic(path, metrics)


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        if math.isnan(x):
            return "n/a"
        if x != 0 and (abs(x) < 1e-2 or abs(x) >= 1e5):
            return f"{x:.{digits - 1}e}"
        return f"{x:.{digits}g}"
    return str(x)


def _table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_fmt(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _img(figures: Mapping[str, str], name: str, caption: str) -> str:
    if name not in figures:
        return f"*(figure {name} was not produced)*"
    return f"![{caption}]({figures[name]})"


def _best(values: Mapping[str, float], lower: bool = True) -> str | None:
    vals = {k: v for k, v in values.items() if v is not None and not math.isnan(v)}
    if not vals:
        return None
    return (min if lower else max)(vals, key=vals.get)


def reading(metrics: Metrics) -> list[str]:
    """Sentences comparing the thesis' findings with this run's numbers."""
    out: list[str] = []
    tr = metrics.get("tracking", {})
    methods = [m for m in ("gng", "cgng", "bcgng") if m in tr]
    if methods:
        speed = {m: tr[m].get("ms_per_frame") for m in methods}
        smooth = {m: tr[m].get("smoothness") for m in methods}
        corr = {m: tr[m].get("correspondence_mm") for m in methods}
        for what, vals, word, claim in (
            ("fastest", speed, "ms per frame", "is the fastest (Section 3.3.1)"),
            (
                "smoothest",
                smooth,
                "mm RMS second difference",
                "gives the smoothest displacements (Section 3.3.2)",
            ),
            (
                "best region correspondence",
                corr,
                "mm",
                "keeps region correspondence best (Section 3.3.3)",
            ),
        ):
            b = _best(vals)
            if b is None:
                continue
            listing = ", ".join(f"{METHOD_LABELS[m]} {_fmt(vals[m])}" for m in methods)
            verdict = "agrees with" if b == "bcgng" else "does NOT agree with"
            out.append(
                f"**{what.capitalize()}: {METHOD_LABELS[b]}** ({listing} {word}); this {verdict} "
                f"the thesis, where BC-GNG {claim}."
            )
        out += _drift_reading(tr)
        if "bcgng" in speed and speed["bcgng"] is not None:
            ratio = THESIS["seconds_per_frame"]["bcgng"] * 1e3 / speed["bcgng"]
            out.append(
                f"Absolute speed is not comparable with the thesis (its Python GNG on a laptop CPU "
                f"versus jitted JAX here, and a synthetic cloud of a different size): BC-GNG runs "
                f"{_fmt(speed['bcgng'])} ms per frame against the thesis' 400 ms ({_fmt(ratio)}x)."
            )
        n = tr.get("bcgng", {}).get("nodes_mean")
        if n is not None:
            out.append(
                f"At QE_max 0.005 m BC-GNG uses {_fmt(n)} nodes on average; the thesis reports 34 "
                "for its partial overhead view of the real small sponge. The count depends on how "
                "much surface the camera sees, so only the order of magnitude is meant to agree."
            )
    dy = metrics.get("dynamics", {})
    if "in" in dy and "propnet" in dy:
        vi, vp = dy["in"].get("val_mse") or [], dy["propnet"].get("val_mse") or []
        k = min(3, len(vi), len(vp))
        if k:
            early_i, early_p = sum(vi[:k]) / k, sum(vp[:k]) / k
            verdict = "agrees with" if early_p < early_i else "does NOT agree with"
            out.append(
                f"**PropNet vs IN early in training**: mean validation MSE over the first {k} "
                f"epochs {_fmt(early_p)} (PropNet) vs {_fmt(early_i)} (IN) m^2/s^2; this {verdict} "
                "the thesis (PropNet lower early)."
            )
    for model in ("in", "propnet"):
        d = dy.get(model)
        if not d:
            continue
        val, rms = (d.get("val_mse") or [None])[-1], d.get("val_velocity_rms_mps")
        if val is not None:
            rel = (
                f", i.e. an RMS error of {_fmt(math.sqrt(val) / rms)} of the RMS node velocity "
                f"{_fmt(rms)} m/s"
                if rms
                else ""
            )
            out.append(
                f"{MODEL_LABELS[model]} final validation velocity MSE {_fmt(val)} m^2/s^2{rel} "
                "(thesis: order 1e-9 m^2/s^2 on a real sponge squeezed over 800 frames; the MSE "
                "scales with the square of how fast the nodes move, so compare the relative "
                "error, not the raw MSE)."
            )
        s = d.get("single_step_rmse_m")
        if s is not None:
            verdict = "far below" if s < 1e-4 else ("below" if s < 1e-3 else "ABOVE")
            out.append(
                f"{MODEL_LABELS[model]} single-step (T=1) position RMSE {_fmt(s)} m is {verdict} 1 "
                "mm (thesis: order 1e-7 m)."
            )
        h = d.get("horizon_1mm_frames")
        if h is not None:
            frames = metrics.get("preset", {}).get("frames")
            if frames is not None and h >= frames:
                verdict = "never leave 1 mm within the trajectory"
            elif h >= 0.8 * THESIS["horizon_frames"]:
                verdict = "comparable to or longer than the thesis' horizon"
            else:
                verdict = "much shorter than the thesis' horizon"
            out.append(
                f"{MODEL_LABELS[model]} free-running rollouts stay within 1 mm for {h} frames, "
                f"{verdict} (thesis: about 50 frames; median over the test trajectories, which "
                f"have {frames or '?'} frames)."
            )
    out.extend(_squeeze_reading(dy))
    for name, msg in (metrics.get("failures") or {}).items():
        out.append(f"**{name} did not run**: {msg}")
    return out


PHASE_COLUMNS = (
    "model", "phase", "frames", "1 mm horizon", "v = 0 horizon", "RMSE (m)", "v = 0 RMSE (m)",
    "skill", "material RMSE (m)", "material skill",
)  # fmt: skip


def _phase_table(dy: Mapping[str, Any], models: list[str]) -> list[str]:
    """Contact / rest scores of each model beside v = 0 (``deformjax.dynamics.scoring``)."""
    rows = []
    for m in models:
        for phase in ("contact", "rest"):
            d = dy[m].get(phase)
            if d and d.get("frames"):
                rows.append(
                    [MODEL_LABELS[m], phase, d.get("frames"), d.get("horizon_1mm_frames"),
                     d.get("horizon_1mm_frames_v0"), d.get("rmse_m"), d.get("rmse_v0_m"),
                     d.get("skill"), d.get("rmse_material_m"), d.get("skill_material")]
                )  # fmt: skip
    if not rows:
        return []
    period = next((dy[m].get("score_period") for m in models if dy[m].get("score_period")), "?")
    mixed = _mixed_tracks(
        dy,
        models,
        "the RMSE, v = 0 and skill columns are against each one's own tracked nodes, the "
        "material columns are the reference they share",
    )
    return [
        f"\nWhile the hand moves (contact: a fingertip touching the object or moving) and at rest, "
        f"with a fresh observation every {period} frames; v = 0 holds every node where it was "
        f"last observed; skill = 1 - RMSE / RMSE(v = 0); material: against the ground-truth "
        f"particles under each node instead of the tracked nodes.{mixed}\n",
        _table(PHASE_COLUMNS, rows),
    ]


def model_tracks(dy: Mapping[str, Any], models) -> dict[str, str]:
    """{model: the tracks it learned from} of the ``models`` whose metrics say so."""
    return {
        m: dy[m]["tracks"] for m in models if isinstance(dy.get(m), Mapping) and dy[m].get("tracks")
    }


def _mixed_tracks(dy: Mapping[str, Any], models: list[str], consequence: str) -> str:
    """The sentence that introduces a table of ``models`` learned from different tracks,
    ``" The models learned from different tracks (IN from BC-GNG; ...): <consequence>."``, or
    ``""`` where their tracks agree (or the metrics do not say)."""
    tracks = model_tracks(dy, models)
    if len(set(tracks.values())) < 2:
        return ""
    return f" The models learned from different tracks ({_tracks_clause(tracks)}): {consequence}."


ROLLOUT_MIXED = "each is scored against its own tracked nodes, so the rows are not on one reference"
"""What the rollout tables of models on different tracks say about their rows."""


def _tracks_clause(tracks: Mapping[str, str]) -> str:
    """ "IN, PropNet from BC-GNG; relational from BC-GNG + flow" (models grouped by tracks)."""
    groups: dict[str, list[str]] = {}
    for m, t in tracks.items():
        groups.setdefault(t, []).append(MODEL_LABELS[m])
    return "; ".join(f"{', '.join(ms)} from {_label(t)}" for t, ms in groups.items())


def _squeeze_reading(dy: Mapping[str, Any]) -> list[str]:
    """Which model predicts the squeeze (contact phase) best, and by how much against v = 0.

    Each model's own-node skill is measured against the nodes of the tracks it learned from.
    Where the models learned from different tracks those are different references, so the models
    are ranked against the material (the ground-truth particles under each node, on synthetic
    runs) when every one of them has that score; without it the sentence says that the skills
    are not on one reference."""
    scored = {
        m: dy[m]["contact"]
        for m in ("in", "propnet", "relational")
        if isinstance(dy.get(m), Mapping) and (dy[m].get("contact") or {}).get("skill") is not None
    }
    if not scored:
        return []
    tracks = model_tracks(dy, scored)
    if len(set(tracks.values())) > 1:
        if all(v.get("skill_material") is not None for v in scored.values()):
            return [_squeeze_on_material(scored, tracks)]
        caveat = (
            f" The models learned from different tracks ({_tracks_clause(tracks)}) and this run "
            "has no material scores, so each skill is against its own tracks' nodes: they are "
            "not on one reference."
        )
    else:
        caveat = ""
    best = max(scored, key=lambda m: scored[m]["skill"])
    c = scored[best]
    others = ", ".join(
        f"{MODEL_LABELS[m]} {_fmt(v['skill'])}" for m, v in scored.items() if m != best
    )
    verdict = "beats" if c["skill"] > 0 else "does NOT beat"
    mat = (
        f"; against the material its skill is {_fmt(c['skill_material'])}"
        if c.get("skill_material") is not None
        else ""
    )
    on_material = {
        m: v["skill_material"] for m, v in scored.items() if v.get("skill_material") is not None
    }
    best_mat = max(on_material, key=on_material.get) if on_material else best
    if best_mat != best:
        mat += (
            f", while against the material {MODEL_LABELS[best_mat]} is best "
            f"({_fmt(on_material[best_mat])})"
        )
    return [
        f"**Predicting the squeeze**: {MODEL_LABELS[best]} predicts the contact frames best and "
        f"{verdict} v = 0 (nothing moves): skill {_fmt(c['skill'])} (mean RMSE "
        f"{_fmt(c['rmse_m'])} m vs {_fmt(c['rmse_v0_m'])} m), 1 mm horizon "
        f"{_fmt(c['horizon_1mm_frames'])} vs {_fmt(c['horizon_1mm_frames_v0'])} frames after "
        f"each fresh observation{mat}" + (f" (others: {others})." if others else ".") + caveat
    ]


def _squeeze_on_material(scored: Mapping[str, Mapping[str, Any]], tracks: Mapping[str, str]) -> str:
    """The squeeze sentence of models that learned from different tracks: ranked by their
    contact skill against the material, their own-node skills beside."""
    best = max(scored, key=lambda m: scored[m]["skill_material"])
    c = scored[best]
    verdict = "beats" if c["skill_material"] > 0 else "does NOT beat"
    others = ", ".join(
        f"{MODEL_LABELS[m]} {_fmt(v['skill_material'])}" for m, v in scored.items() if m != best
    )
    return (
        f"**Predicting the squeeze, against the material** (the models learned from different "
        f"tracks: {_tracks_clause(tracks)}; each one's own nodes are another reference, so they "
        f"are compared on the ground-truth particles under the nodes): {MODEL_LABELS[best]} "
        f"predicts the contact frames best and {verdict} v = 0 (nothing moves): skill "
        f"{_fmt(c['skill_material'])} against the material (mean RMSE "
        f"{_fmt(c.get('rmse_material_m'))} m vs {_fmt(c.get('rmse_material_v0_m'))} m), 1 mm "
        f"horizon {_fmt(c.get('horizon_material_1mm_frames'))} vs "
        f"{_fmt(c.get('horizon_material_1mm_frames_v0'))} frames after each fresh observation; "
        f"on its own {_label(tracks.get(best, '?'))} nodes its skill is {_fmt(c['skill'])}"
        + (f" (others against the material: {others})." if others else ".")
    )


def _drift_reading(tr: Mapping[str, Any]) -> list[str]:
    """One sentence: each method's drift beside its frozen graph's, and which beat standing
    still."""
    parts, better = [], []
    for m in tracked_methods(tr):
        drift, frozen = tr[m].get("drift_mm"), tr[m].get("frozen_drift_mm")
        if drift is None or frozen is None or math.isnan(drift) or not frozen > 0:
            continue
        parts.append(f"{_label(m)} {_fmt(drift)} vs {_fmt(frozen)} mm ({_fmt(drift / frozen)}x)")
        if drift < frozen:
            better.append(_label(m))
    if not parts:
        return []
    return [
        f"**Following the material** (drift from the material, mean over frames, beside a graph "
        f"that never moves): {'; '.join(parts)}. Better than standing still: "
        f"{', '.join(better) or 'none'} (the thesis, Section 4.5, expects its graphs not to "
        f"capture the long-term deformation)."
    ]


def stage_seconds(history) -> dict[str, dict[str, Any]]:
    """Build seconds per stage kind (``observe``, ``track``, ...), each unit counted once."""
    seen, out = set(), {}
    for h in history:
        if (h["name"], h["key"]) in seen:
            continue
        seen.add((h["name"], h["key"]))
        kind = h["name"].split("/")[0]
        d = out.setdefault(kind, {"units": 0, "built": 0, "seconds": 0.0})
        d["units"] += 1
        d["built"] += 0 if h["cached"] else 1
        d["seconds"] += float(h["build_seconds"])
    return out


CORRESPONDENCE_COLUMNS = (
    ("method", None),
    ("correspondence (mm)", "correspondence_mm"),
    ("drift mean (mm)", "drift_mm"),
    ("drift deepest (mm)", "drift_deepest_mm"),
    ("drift end (mm)", "drift_end_mm"),
    ("frozen drift mean (mm)", "frozen_drift_mm"),
    ("frozen drift deepest (mm)", "frozen_drift_deepest_mm"),
    ("frozen drift end (mm)", "frozen_drift_end_mm"),
)
"""The region-correspondence table: header and the ``tracking.<method>`` key of each column."""


def tracked_methods(tracking: Mapping[str, Any]) -> list[str]:
    """The methods of ``metrics["tracking"]`` in report order: the thesis' three, then the
    flow-guided runs (``<method>_flow``)."""
    thesis = [m for m in ("gng", "cgng", "bcgng") if m in tracking]
    return thesis + [f"{m}_flow" for m in ("cgng", "bcgng") if f"{m}_flow" in tracking]


def correspondence_table(tracking: Mapping[str, Any]) -> str:
    """The region-correspondence and drift table (one row per tracked method)."""
    rows = [
        [_label(m)] + [tracking[m].get(key) for _, key in CORRESPONDENCE_COLUMNS[1:]]
        for m in tracked_methods(tracking)
    ]
    return _table([h for h, _ in CORRESPONDENCE_COLUMNS], rows)


def _label(method: str) -> str:
    return METHOD_LABELS.get(method, method)


PERCEPTION_COLUMNS = (
    ("mask IoU (mean)", "iou_mean"),
    ("points per cloud", "points_mean"),
    ("fingertip frames seen", "fingertip_seen_fraction"),
    ("fingertip error (median mm)", "fingertip_error_mm_median"),
    ("sim+render ms/frame", "sim_ms_per_frame"),
    ("perception ms/frame", "perception_ms_per_frame"),
)
"""The perception table: header and the ``perception`` key of each column."""

RUNTIME_HEADER = (
    "method", "ours ms/frame", "thesis s/frame", "thesis/ours", "first frame ms", "nodes (ours)",
    "nodes (thesis)", "mean QE (m)", "iterations/frame",
)  # fmt: skip
SWEEP_COLUMNS = (
    ("method", None),
    ("QE_max (m)", None),
    ("ms/frame", "ms_per_frame"),
    ("first frame ms", "first_frame_ms"),
    ("nodes", "nodes_mean"),
)
"""The QE sweep table: header and the ``tracking.<method>.by_qe.<QE_max>`` key of each column."""

SMOOTHNESS_COLUMNS = (
    ("method", None),
    ("smoothness, nodes (mm)", "smoothness"),
    ("smoothness, centroid (mm)", "smoothness_global"),
)
"""The smoothness table: header and the ``tracking.<method>`` key of each column."""

TRAINING_HEADER = (
    "model", "tracks", "params", "train MSE last (m^2/s^2)", "val MSE first", "val MSE last",
    "thesis MSE order",
)  # fmt: skip
ROLLOUT_HEADER = (
    "model", "single-step RMSE (m)", "thesis single-step", "1 mm horizon (frames)",
    "thesis horizon",
)  # fmt: skip
RMSE_BY_T_HEADER = ("model", "T", "mean RMSE (m)")
STAGE_TIME_HEADER = ("stage", "units", "built this run", "seconds")


def _images(figs: Mapping[str, str], section: str) -> list[str]:
    return [_img(figs, name, caption) for name, caption in section_figures(section)]


def _runtime_tables(tr: Mapping[str, Any], methods: list[str]) -> list[str]:
    """The runtime table at QE_max (beside the thesis' seconds and nodes) and the QE sweep."""
    rows = []
    for m in methods:
        t = tr[m]
        ours_s = t.get("ms_per_frame", float("nan")) / 1e3
        thesis_s = THESIS["seconds_per_frame"][m]
        rows.append(
            [METHOD_LABELS[m], t.get("ms_per_frame"), thesis_s,
             thesis_s / ours_s if ours_s else None, t.get("first_frame_ms"), t.get("nodes_mean"),
             THESIS["nodes_at_0.005"], t.get("qe_mean_m"), t.get("iterations_mean")]
        )  # fmt: skip
    out = ["\nAt QE_max 0.005 m, mean over frames t > 1:\n", _table(list(RUNTIME_HEADER), rows)]
    sweep_rows = []
    for m in methods:
        for qe, v in sorted((tr[m].get("by_qe") or {}).items(), key=lambda kv: -float(kv[0])):
            sweep_rows.append(
                [METHOD_LABELS[m], float(qe)] + [v.get(key) for _, key in SWEEP_COLUMNS[2:]]
            )
    if sweep_rows:
        out += ["\nQE sweep (one trajectory):\n", _table([h for h, _ in SWEEP_COLUMNS], sweep_rows)]
    return out


def _tracks_label(d: Mapping[str, Any]) -> str | None:
    """The label of the tracks a model learned from (``None``: a run that does not say)."""
    return _label(d["tracks"]) if d.get("tracks") else None


def _dynamics_tables(dy: Mapping[str, Any], models: list[str]) -> tuple[list[str], list[str]]:
    """(the training table, the rollout tables) of ``models``."""
    training = [
        _table(
            list(TRAINING_HEADER),
            [
                [MODEL_LABELS[m], _tracks_label(dy[m]), dy[m].get("params"),
                 (dy[m].get("train_mse") or [None])[-1],
                 (dy[m].get("val_mse") or [None])[0], (dy[m].get("val_mse") or [None])[-1],
                 THESIS["mse_order"]]
                for m in models
            ],
        )
    ]  # fmt: skip
    mixed = _mixed_tracks(dy, models, ROLLOUT_MIXED)
    rollout = [
        f"\nOn the test trajectories (never used for training or model selection)"
        f"{'.' + mixed if mixed else ':'}\n",
        _table(
            list(ROLLOUT_HEADER),
            [
                [MODEL_LABELS[m], dy[m].get("single_step_rmse_m"),
                 THESIS["single_step_rmse_order_m"], dy[m].get("horizon_1mm_frames"),
                 THESIS["horizon_frames"]]
                for m in models
            ],
        ),
    ]  # fmt: skip
    rows = []
    for m in models:
        for T, v in sorted((dy[m].get("rmse_by_T") or {}).items(), key=lambda kv: int(kv[0])):
            rows.append([MODEL_LABELS[m], int(T), v])
    if rows:
        rollout += [
            f"\nMean position RMSE over frames, per observation interval T"
            f"{'.' + mixed if mixed else ':'}\n",
            _table(list(RMSE_BY_T_HEADER), rows),
        ]
    return training, rollout + _phase_table(dy, models)


def write_report(out_dir: str | os.PathLike, metrics: Metrics) -> str:
    """Render ``out_dir/report.md`` from ``metrics`` (figure paths relative to ``out_dir``)."""
    out_dir = Path(out_dir)
    figs: Mapping[str, str] = metrics.get("figures", {})
    preset = metrics.get("preset", {})
    tr = metrics.get("tracking", {})
    dy = metrics.get("dynamics", {})
    obj = metrics.get("figure_object", "?")
    methods = [m for m in ("gng", "cgng", "bcgng") if m in tr]
    models = [m for m in ("in", "propnet", "relational") if m in dy]
    L: list[str] = []
    L.append(f"# deformjax reproduce: preset `{preset.get('name', '?')}`\n")
    build_s = sum(v["seconds"] for v in stage_seconds(metrics.get("stages") or []).values())
    L.append(
        f"Objects {', '.join(preset.get('objects', []))}; {preset.get('trajectories')} "
        f"trajectories x {preset.get('frames')} frames at 30 Hz per object (split "
        f"{preset.get('split')}); up to {preset.get('max_points')} points per cloud, node capacity "
        f"{preset.get('capacity')}, QE_max {preset.get('qe_max')} m. Chapter 3/4 figures show the "
        f"**{obj}**. Wall time of this run {(metrics.get('wall_seconds') or 0) / 60:.1f} min; "
        "building every stage it used took "
        f"{build_s / 60:.1f} "
        "min (stages found in the cache cost nothing now; see the last table). Every number here "
        "is in `metrics.json`.\n"
    )
    # per-model settings of the models this run trained only (a preset's relational budget or
    # tracks say nothing about a `--models in propnet` run)
    ran = set(preset.get("models") or models)

    def per_model(field: str) -> dict[str, Any]:
        return {m: v for m, v in (preset.get(field) or {}).items() if m in ran}

    beyond = {
        **{f"gng.{k}": v for k, v in (preset.get("gng_overrides") or {}).items()},
        **{f"train.{k}": v for k, v in (preset.get("train_overrides") or {}).items()},
        **{
            f"train.{model}.{k}": v
            for model, over in per_model("train_by_model").items()
            for k, v in over.items()
        },
        **{f"model.{k}": v for k, v in (preset.get("model_overrides") or {}).items()},
        **{
            f"model.{model}.{k}": v
            for model, over in per_model("model_by_model").items()
            for k, v in over.items()
        },
        **{
            f"tracks.{model}": method
            for model, method in per_model("dynamics_method_by_model").items()
        },
    }
    if beyond:
        L.append(
            "Settings beyond the thesis in this run: "
            + ", ".join(f"`{k}={v}`" for k, v in sorted(beyond.items()))
            + ".\n"
        )
    if metrics.get("notes"):
        L += [f"- {n}" for n in metrics["notes"]]
        L.append("")

    L.append("## Reading\n")
    L += [f"- {s}" for s in reading(metrics)] or ["- (no results)"]
    L.append("")

    per = metrics.get("perception") or {}
    if per:
        L.append("## Perception (Section 3.2.2) on the first trajectory\n")
        L.append(
            "Segmentation (HSV back-projection + depth crop) scored against the simulator's "
            "visible-object mask; fingertip poses (ArUco + PnP + depth plane) against the "
            "simulator's marker poses.\n"
        )
        L.append(
            _table(
                [h for h, _ in PERCEPTION_COLUMNS], [[per.get(k) for _, k in PERCEPTION_COLUMNS]]
            )
        )
        if per.get("fingers_never_seen"):
            L.append(
                f"\nFingers whose marker was never seen (their ground-truth poses were used): "
                f"{per['fingers_never_seen']}"
            )
        L.append("")

    L.append("## Point clouds and graphs (Figures 3.10-3.12, 4.6)\n")
    L += _images(figs, "graphs")
    L.append("")

    L.append("## Runtime (Figures 3.13-3.14)\n")
    L += _images(figs, "runtime")
    if methods:
        L += _runtime_tables(tr, methods)
    L.append("")

    L.append("## Temporal smoothing (Figure 3.15)\n")
    L += _images(figs, "smoothing")
    if methods:
        L.append(
            "\nSmoothness = RMS second difference of node positions between consecutive frames "
            "(mm; lower is smoother). The thesis shows this only as plots (GNG noisy, BC-GNG a "
            "low-pass). GNG regrows its graph every frame, so its node i is a different node each "
            "frame and its per-node number mostly measures that; the centroid column (the global "
            "displacement of Fig. 3.15 a) compares the signals' noise on equal terms.\n"
        )
        L.append(
            _table(
                [h for h, _ in SMOOTHNESS_COLUMNS],
                [
                    [METHOD_LABELS[m]] + [tr[m].get(k) for _, k in SMOOTHNESS_COLUMNS[1:]]
                    for m in methods
                ],
            )
        )
    L.append("")

    L.append("## Region correspondence (Figures 3.16-3.18)\n")
    L += _images(figs, "correspondence")
    if methods:
        k = tr.get("k", "?")
        L.append(
            "\nCorrespondence error = RMS over nodes and frames of the distance between a node "
            f"and the mean current position of the k = {k} ground-truth particles nearest to it at "
            "the first frame (mm). Drift = how far a node has moved away from those particles "
            "relative to its frame-1 offset, RMS over nodes per frame, as the mean over frames t "
            "> 1, at the deepest squeeze (the frame the material is furthest from rest) and at "
            "the last frame; the frozen graph (frame 1's nodes held still) is the baseline a "
            "tracker must beat. The thesis judged this by eye only.\n"
        )
        L.append(correspondence_table(tr))
    L.append("")

    training, rollout = _dynamics_tables(dy, models) if models else ([], [])
    L.append("## Training (Figures 4.7-4.8)\n")
    L += _images(figs, "training")
    if models:
        L.append("")
        L += training
    L.append("")

    L.append("## Rollouts (Figure 4.9)\n")
    L += _images(figs, "rollout")
    L += rollout
    L.append("")

    times = stage_seconds(metrics.get("stages") or [])
    if times:
        L.append("## Where the time went\n")
        side_by_side = (
            f" This run allowed up to {metrics['jobs']} trainings at a time (`--jobs`), and "
            "as many observations and tracks whose timings no figure shows, so the seconds of "
            "the units it built may add up time they shared; the run's wall time was "
            f"{metrics['wall_seconds']:.0f} s."
            if metrics.get("jobs", 1) > 1
            else ""
        )
        L.append(
            "Build time of every stage unit this run used (cached units count the time they took "
            f"when built).{side_by_side}\n"
        )
        L.append(
            _table(
                list(STAGE_TIME_HEADER),
                [[k, v["units"], v["built"], v["seconds"]] for k, v in times.items()],
            )
        )
        L.append("")

    if metrics.get("failures"):
        L.append("## Stages that failed\n")
        for name, msg in metrics["failures"].items():
            L.append(f"- **{name}**: {msg}")
        L.append("")
    path = out_dir / "report.md"
    tmp = out_dir / f".report.md.tmp-{os.getpid()}"
    tmp.write_text("\n".join(L) + "\n")
    os.replace(tmp, path)
    return str(path)

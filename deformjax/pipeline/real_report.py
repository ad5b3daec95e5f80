"""The real preset's held-out-press figures (outlines over the frames, error against frame) and
its ``report.md``, from the scores of :mod:`deformjax.pipeline.real_scores`; the figures of
every tracked recording are :mod:`deformjax.pipeline.real_figures`', and the report embeds each
figure with a caption that says what to look for."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from deformjax.pipeline.real_scores import (
    OUTLINE_RADIUS_X_QE,
    against_tracks_series,
    kept_frames,
    label_frames,
    pusher_px,
    scored_shapes,
    to_full_px,
)

if TYPE_CHECKING:
    from deformjax.pipeline.real_preset import RealPreset


def _strict_json(obj):
    """``obj`` with every NaN or infinite float as ``None`` (JSON has no NaN: a frame that is not
    scored is ``null``)."""
    if isinstance(obj, dict):
        return {k: _strict_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_strict_json(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def load_metrics(out) -> dict:
    with open(Path(out) / "metrics.json") as f:
        return json.load(f)


SERIES_STYLE = {
    "predicted": ("predicted (free-running)", "tab:red"),
    "tracked": ("tracked (flow-guided BC-GNG)", "tab:blue"),
    "nothing_moves": ('"nothing moves" (frame 0 graph)', "tab:gray"),
    "kinematic": (
        "constraints alone (frame 0 graph pushed by the ball; no learning)",
        "tab:purple",
    ),
    "flow_floor": ("flow floor (labels carried by Farneback)", "tab:green"),
}


def _outline_rows(tracks, preset: RealPreset, predicted=None) -> tuple[list, float]:
    """``([(name, positions, node_mask, adjacency)], outline radius)`` of the graphs a held-out
    press's ``outlines.png`` draws, in full-resolution px: the tracked graph and, given
    ``predicted`` ``[T,M,2]`` in the track's pixels, the prediction with frame 0's nodes and
    edges."""
    pos = to_full_px(tracks.positions, preset.scale)
    nm, adj = np.asarray(tracks.node_mask), np.asarray(tracks.adjacency)
    rows = [("tracked", pos, nm, adj)]
    if predicted is not None:
        pred = to_full_px(predicted, preset.scale)
        M = pred.shape[1]
        rows.append(("predicted", pred, np.repeat(nm[:1, :M], len(pred), 0), adj[:1, :M, :M]))
    radius = OUTLINE_RADIUS_X_QE * float(tracks.extra["qe_max"]) * (1.0 / preset.scale)
    return rows, radius


def _outline_axes(plt, rows, picks, points, shape):
    """The figure and ``[len(rows), len(picks)]`` axes of an ``outlines.png``, and the crop
    ``(x0, y0, x1, y1)`` around ``points [N, 2]`` (80 px around them, 120 more above for the
    finger), inside a frame of ``shape`` ``(H, W)``."""
    (x0, y0), (x1, y1) = points.min(0) - 80, points.max(0) + 80
    x0, y0 = max(0, int(x0)), max(0, int(y0 - 120))  # room above for the finger
    x1, y1 = min(shape[1], int(x1)), min(shape[0], int(y1))
    fig, axes = plt.subplots(
        len(rows), len(picks), figsize=(4.2 * len(picks), 3.2 * len(rows)), squeeze=False
    )
    return fig, axes, (x0, y0, x1, y1)


def write_figures(
    folder, rec, preset: RealPreset, tracks, scores: dict, predicted=None, mask0=None
) -> list:
    """``outlines.png`` (the held-out press at its first, deepest and last tracked frame: the
    label polygon, the tracked graph's outline and the predicted one over the real frame, and,
    given frame 0's object mask ``mask0``, the carried silhouette's outline dashed: the shape the
    IoU is judged on) and ``contour_error.png`` (the graph outline's contour distance and the
    carried silhouette's IoU against frame, with "nothing moves" and the flow floor beside
    them). Returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from deformjax.evaluation.real import graph_outline
    from deformjax.io.real import iter_frames, label_polygon

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ids = scores["frames"]
    picks = sorted({0, scores["deepest_index"], len(ids) - 1})
    rows, radius = _outline_rows(tracks, preset, predicted)
    lf = None if mask0 is None else label_frames(rec, preset, tracks, mask0)
    carried = {  # the outline of the very shape the IoU is judged on, at the frames drawn
        name: dict(zip(picks, scored_shapes(lf, p, m, picks), strict=True))
        for name, p, m, _ in rows
        if lf is not None
    }
    fig, axes, (x0, y0, x1, y1) = _outline_axes(plt, rows, picks, label_polygon(rec, 0), rec.shape)
    for j, k in enumerate(picks):
        t = ids[k]
        rgb = next(iter_frames(rec, start=t, stop=t + 1))
        for i, (name, p, m, a) in enumerate(rows):
            ax = axes[i, j]
            ax.imshow(rgb[y0:y1, x0:x1], extent=(x0, x1, y1, y0))
            lab = label_polygon(rec, t)
            ax.plot(*np.vstack([lab, lab[:1]]).T, color="yellow", lw=1.2, label="label polygon")
            a_t = a[min(k, len(a) - 1)]
            for c in graph_outline(p[k], m[k], a_t, rec.shape, radius):
                ax.plot(*np.vstack([c, c[:1]]).T, color=SERIES_STYLE[name][1], lw=1.2)
            for c in carried.get(name, {}).get(k, []):
                ax.plot(*np.vstack([c, c[:1]]).T, color=SERIES_STYLE[name][1], lw=1.0, ls="--")
            ser = scores["series"][name]
            title = f"{name}, frame {t}: {ser['contour_px'][k]:.1f} px"
            if "shape_iou" in ser and ser["shape_iou"][k] is not None:
                title += f", IoU {ser['shape_iou'][k]:.3f}"
            ax.set_title(title, fontsize=9)
            ax.set_xlim(x0, x1)
            ax.set_ylim(y1, y0)
            ax.axis("off")
    fig.suptitle(
        f"{rec.name} (held out): yellow the label polygon, solid the graph's outline, dashed "
        f"the scored shape\n(frame 0's mask carried by the graph, the pusher left out); title: "
        f"the graph outline's contour distance, the carried shape's IoU",
        fontsize=10,
    )
    fig.tight_layout()
    paths = [folder / "outlines.png", folder / "contour_error.png"]
    fig.savefig(paths[0], dpi=90)
    plt.close(fig)

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.9))
    for name, (label, colour) in SERIES_STYLE.items():
        if name not in scores["series"]:
            continue
        ser = scores["series"][name]
        ax[0].plot(ids, ser["contour_px"], color=colour, label=label)
        iou = ser.get("shape_iou", ser["iou"])  # the carried silhouette where there is one
        ax[1].plot(ids, np.array(iou, np.float64), color=colour, label=label)
    for a_ in ax:
        a_.axvline(scores["deepest_frame"], color="k", ls=":", lw=0.8)
        a_.set_xlabel("video frame")
    ax[0].set_ylabel("contour distance to the labels (px)")
    ax[1].set_ylabel("silhouette IoU (carried shape)")
    handles, labels = ax[0].get_legend_handles_labels()  # below the panels: no curve hidden
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=7, frameon=False)
    fig.suptitle(f"{rec.name} (held out); dotted: the deepest press", fontsize=10)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.savefig(paths[1], dpi=90)
    plt.close(fig)
    return [str(p) for p in paths]


def write_unlabelled_figures(
    folder, rec, preset: RealPreset, tracks, predicted=None, series=None
) -> list:
    """The held-out press's figures where it has no labels: ``outlines.png`` (its first, deepest
    and last tracked frame with the tracked graph's outline and, given ``predicted`` ``[T,M,2]``
    in the track's pixels, the predicted one over the real frame) and ``contour_error.png`` (the
    contour distance of the prediction's and of "nothing moves"' outline to the tracked outline
    against frame: :func:`~deformjax.pipeline.real_scores.against_tracks_series`, a label-free
    comparison, the tracking not ground truth). The deepest press: the tracked frame where the
    pusher is farthest from its frame-0 place (else where the tracked nodes are farthest from
    frame 0's). ``series``: the distances where the caller has them already (computed here
    otherwise). Returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from deformjax.evaluation.real import deepest_frame, graph_outline
    from deformjax.io.real import iter_frames

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    T = tracks.num_frames
    ids = kept_frames(rec, preset.step)[:T]
    rows, radius = _outline_rows(tracks, preset, predicted)
    _, pos, nm, adj = rows[0]
    finger = pusher_px(rec, tracks, preset, ids)
    if finger is not None:
        deep = deepest_frame(finger)
    else:
        moved = np.where(nm & nm[:1], np.linalg.norm(pos - pos[:1], axis=-1), 0.0)
        deep = int(np.argmax(moved.sum(axis=1)))
    picks = sorted({0, deep, T - 1})
    if series is None:
        series = against_tracks_series(tracks, preset, predicted)
    shown = np.concatenate([p[k][m[k]] for _, p, m, _ in rows for k in picks])  # in the crop
    fig, axes, (x0, y0, x1, y1) = _outline_axes(plt, rows, picks, shown, rec.shape)
    for j, k in enumerate(picks):
        t = int(ids[k])
        rgb = next(iter_frames(rec, start=t, stop=t + 1))
        tracked = graph_outline(pos[k], nm[k], adj[k], rec.shape, radius)
        for i, (name, p, m, a) in enumerate(rows):
            ax = axes[i, j]
            ax.imshow(rgb[y0:y1, x0:x1], extent=(x0, x1, y1, y0))
            if name != "tracked":  # the tracked outline beside it, thin: what it is compared to
                for c in tracked:
                    ax.plot(*np.vstack([c, c[:1]]).T, color=SERIES_STYLE["tracked"][1], lw=0.8)
            for c in graph_outline(p[k], m[k], a[min(k, len(a) - 1)], rec.shape, radius):
                ax.plot(*np.vstack([c, c[:1]]).T, color=SERIES_STYLE[name][1], lw=1.2)
            title = f"{name}, frame {t}"
            if name in series and np.isfinite(series[name][k]):
                title += f": {series[name][k]:.1f} px from the tracked outline"
            ax.set_title(title, fontsize=9)
            ax.set_xlim(x0, x1)
            ax.set_ylim(y1, y0)
            ax.axis("off")
    what = (
        "red the predicted one\n(free-running from frame 0, only the pusher known)"
        if predicted is not None
        else "no prediction (the report says why)"
    )
    fig.suptitle(
        f"{rec.name} (held out, no labels): blue the tracked graph's outline, {what}",
        fontsize=10,
    )
    fig.tight_layout()
    paths = [folder / "outlines.png", folder / "contour_error.png"]
    fig.savefig(paths[0], dpi=90)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.9))
    for name in ("predicted", "nothing_moves"):
        if name in series:
            label, colour = SERIES_STYLE[name]
            ax.plot(ids, series[name], color=colour, label=label)
    ax.axvline(int(ids[deep]), color="k", ls=":", lw=0.8)
    ax.set_xlabel("video frame")
    ax.set_ylabel("contour distance to the tracked outline (px)")
    if finger is not None:  # when the pusher presses and lets go
        depth = ax.twinx()
        depth.plot(ids, np.linalg.norm(finger - finger[:1], axis=-1), color="k", lw=0.8, ls="--")
        depth.set_ylabel("pusher from its frame-0 place (px, dashed)", fontsize=8)
    ax.legend(fontsize=7, frameon=False, loc="upper left")
    ax.set_title(
        f"{rec.name} (held out, no labels); dotted: the deepest press\nlabel-free: the tracking "
        f"is not ground truth",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(paths[1], dpi=90)
    plt.close(fig)
    return [str(p) for p in paths]


def _fmt(x, digits=1) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def _held_section(metrics: dict) -> list[str]:
    """The held-out press's table and the targets (a labelled press), or what cannot be scored
    (a press without labels)."""
    held = metrics["test_recording"]
    if held not in metrics["scores"]:
        lines = [f"## {held} (held out)", "", f"{held}: {metrics['unscored'][held]}.", ""]
        vs = metrics.get("against_tracks", {}).get(held)
        if vs:
            lines += [
                "Label-free comparison: contour distance (px) of each outline to the tracked "
                "graph's outline (the tracking is not ground truth), mean over frames 1..T-1:",
                "",
                "| what | contour distance to the tracked outline (px) |",
                "|---|---|",
                *[f"| {SERIES_STYLE[k][0]} | {_fmt(v)} |" for k, v in vs.items()],
                "",
            ]
        return lines + ["## Targets", "", f"- not measured on {held}: no labels"]
    s = metrics["scores"][held]["summary"]
    lines = [
        f"## {held} (held out): mean over frames 1..T-1 / at the deepest press "
        f"(video frame {metrics['scores'][held]['deepest_frame']})",
        "",
        "| what | **contour distance, graph outline (px)** | **silhouette IoU, carried "
        "shape** | contour distance, carried shape's outline (px) | silhouette IoU, graph "
        "silhouette | labels carried, per point (px) |",
        "|---|---|---|---|---|---|",
    ]

    def pair(row, key, digits=1):
        return f"{_fmt(row.get(f'{key}_mean'), digits)} / {_fmt(row.get(f'{key}_deepest'), digits)}"

    rows = [(label, s[name]) for name, (label, _) in SERIES_STYLE.items() if name in s]
    rows.append(("frame-0 labels held still (per-point baseline)", s["labels_held"]))
    for label, row in rows:
        graph = "shape_iou_mean" in row  # a graph's row; the others carry the label polygon
        lines.append(
            f"| {label} | {pair(row, 'contour_px')} | "
            f"{pair(row, 'shape_iou' if graph else 'iou', 3)} | "
            f"{pair(row, 'shape_contour_px') if graph else '-'} | "
            f"{pair(row, 'iou', 3) if graph else '-'} | {pair(row, 'per_point_px')} |"
        )
    lines += [
        "",
        "Mean over frames 1..T-1 / at the deepest press. The carried shape is frame 0's object "
        "mask (the segmentation the track started from) carried by each graph's node motion, the "
        "pusher's ball and rod left out; for the flow floor and the labels held still it is the "
        "label polygon itself, carried. Judged: the contour distance of the graph's outline "
        "and the IoU of the carried shape (the graph's own silhouette, triangles "
        "and discs around the nodes, is only as fine as the node spacing). Per-point numbers "
        "reward predicting how the labels slide along the contour; judge by the contour distance.",
        "",
        "## Targets",
        "",
    ]
    nm = s["nothing_moves"]["contour_px_mean"]
    if "predicted" in s:
        p = s["predicted"]
        ratio = p["contour_px_mean"] / nm
        iou = p.get("shape_iou_deepest", p["iou_deepest"])
        what = "carried shape" if "shape_iou_deepest" in p else "graph silhouette"
        lines += [
            f'- contour distance <= 0.5x "nothing moves": {_fmt(p["contour_px_mean"])} / '
            f"{_fmt(nm)} px = {ratio:.2f}x: {'met' if ratio <= 0.5 else 'not met'}",
            f"- IoU >= 0.9 at the deepest press ({what}): {_fmt(iou, 3)}: "
            f"{'met' if iou is not None and iou >= 0.9 else 'not met'}",
        ]
    else:
        lines.append(f"- prediction targets: not measured ({metrics['prediction_note']})")
    return lines


def _ordinal(n: int) -> str:
    """``1st``, ``2nd``, ``3rd``, ``4th``, ... ``11th``, ``12th``, ``21st``."""
    n = int(n)
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def _tracked_size(r: dict) -> tuple[int, int]:
    """``(W, H)`` of a recording's tracked frames (``metrics["recordings"][name]``: its
    ``tracked_size``, else its frame size times its scale, as the frames stage rounds it)."""
    if r.get("tracked_size"):
        return tuple(int(v) for v in r["tracked_size"])
    return tuple(round(v * r["track_scale"]) for v in r["frame_size"])


def _recording_notes(recordings: dict, said: tuple[str, ...] = ()) -> list[str]:
    """Report lines for what differs between the run's tracked recordings and what was not
    stated (``metrics["recordings"]``): frame sizes that differ, with the width each was tracked
    at, said apart where the tracked widths differ too (a recording narrower than the tracked
    width is never enlarged), a label file not read as labels (``labels_note``; not for the
    recordings ``said``, whose unscored note says it), and a ball radius measured by colour
    (none stated)."""
    lines = []
    scales = {r.get("track_scale") for r in recordings.values()}
    widths = {_tracked_size(r)[0] for r in recordings.values()}
    if len(scales) > 1 or len(widths) > 1:
        each = ", ".join(
            f"{name} {'x'.join(map(str, r['frame_size']))} at {r['track_scale']:g}x"
            + (f" ({'x'.join(map(str, _tracked_size(r)))} px)" if len(widths) > 1 else "")
            for name, r in sorted(recordings.items())
        )
        if len(widths) == 1:
            lines += [
                "",
                f"Frame sizes differ; every recording tracked at the same width "
                f"({widths.pop()} px): {each}.",
            ]
        else:
            lines += [
                "",
                f"Tracked widths differ: {each}. A recording narrower than the tracked width is "
                f"tracked at its own width, never enlarged, so these tracks are in pixels of "
                f"different sizes and cannot share one dataset (the prediction says what was "
                f"made of it).",
            ]
    for name, r in sorted(recordings.items()):
        if r.get("labels_note") and name not in said:  # an unscored press's note says it
            lines += ["", f"{name}: {r['labels_note']}."]
    measured = {
        name: r["finger_radius_px"]
        for name, r in sorted(recordings.items())
        if r.get("finger_radius_source") == "measured"
    }
    if measured:
        each = ", ".join(f"{name} {v:.1f} px" for name, v in measured.items())
        lines += [
            "",
            f"No fingertip ball radius stated (finger_radius_px.txt) for: {each}, measured from "
            f"the ball's colour (the area of its red pixels, a few percent under the ball's "
            f"outline); write the radius into the recording's finger_radius_px.txt to state it.",
        ]
    return lines


def write_report(path, metrics: dict) -> None:
    """``report.md``: the held-out press's scores beside the baselines and the targets (or, for a
    press without labels, what cannot be scored), the tracking scores of every labelled
    recording, then every figure of ``metrics["figures"]`` with its caption."""
    held = metrics["test_recording"]
    recordings = metrics.get("recordings", {})
    own = recordings.get(held, {})
    size = "x".join(str(v) for v in own.get("frame_size", ())) or "the labels'"
    scale = own.get("track_scale", metrics["settings"]["scale"])
    lines = [
        "# Real recordings: tracked and predicted (`deformjax reproduce --preset real`)",
        "",
        f"Folder `{metrics['folder']}`; held-out press **{held}**, trained on "
        f"{', '.join(metrics['train_recordings']) or 'nothing'}; every "
        f"{_ordinal(metrics['settings']['step'])} video frame tracked at {scale:g}x resolution; "
        f"all distances in the held-out press's full-resolution pixels ({size}). Prediction: "
        f"{metrics['prediction_note']}"
        + (
            " (positions in `predicted.npy`, full-resolution px)."
            if metrics.get("predicted_file")
            else "."
        ),
        *_recording_notes(recordings, said=tuple(metrics.get("unscored", {}))),
        *(["", f"Split: {metrics['split_note']}."] if metrics.get("split_note") else []),
        "",
        *_held_section(metrics),
    ]
    wall = metrics["wall_seconds"]
    stages = metrics.get("stages", [])
    cached = sum(1 for st in stages if st.get("cached"))
    lines += [
        f"- whole preset <= 10 min: {wall:.0f} s: {'met' if wall <= 600 else 'not met'} "
        f"({cached} of {len(stages)} stages taken from the cache)",
        *_seed_section(metrics.get("seed_spread")),
        "",
        "## Tracking against the labels, every labelled recording",
        "",
    ]
    if metrics["scores"]:
        lines += [
            "| recording | tracked contour (px) | nothing moves (px) | flow floor (px) | tracked "
            "IoU mean / deepest |",
            "|---|---|---|---|---|",
        ]
    else:
        lines.append("No recording of this folder has contour labels.")
    for name, sc in metrics["scores"].items():
        sm = sc["summary"]
        lines.append(
            f"| {name} | {_fmt(sm['tracked']['contour_px_mean'])} | "
            f"{_fmt(sm['nothing_moves']['contour_px_mean'])} | "
            f"{_fmt(sm['flow_floor']['contour_px_mean'])} | "
            f"{_fmt(sm['tracked']['iou_mean'], 3)} / {_fmt(sm['tracked']['iou_deepest'], 3)} |"
        )
    if metrics.get("loop_closure_px"):
        lines += [
            "",
            "Loop closure (RMS node displacement, last tracked frame against the first, px; a "
            "material that springs back, the sponge, brings nodes that follow it back; the "
            "plasticine keeps its dent): "
            + ", ".join(f"{n} {_fmt(v)}" for n, v in metrics["loop_closure_px"].items()),
        ]
    for name, why in metrics["skipped"].items():
        lines.append(f"\n{name} not tracked: {why}")
    lines += ["", *_figures_section(metrics)]
    Path(path).write_text("\n".join(lines))


def _seed_section(spread: dict | None) -> list[str]:
    """Each ensemble seed's free run beside the tracked graph
    (:func:`~deformjax.pipeline.real_scores.seed_spread`), and the seeds that stray; nothing
    for a single model or no prediction."""
    if not spread:
        return []
    tracked = _fmt(spread["tracked_last_frame_displacement_px"])
    lines = [
        "",
        "Each seed's free run beside the tracked graph (label-free: how far the seeds' models "
        "stray from the tracking and from each other, not how right they are):",
        "",
        "| seed | RMS distance from the tracked nodes, mean (px) | contour distance to the "
        "tracked outline, mean (px) | mean node displacement at the last frame (px; tracked "
        f"{tracked}) |",
        "|---|---|---|---|",
    ]
    for row in spread["seeds"]:
        lines.append(
            f"| {row['seed']} | {_fmt(row['rmse_to_tracked_px'])} | "
            f"{_fmt(row['contour_to_tracked_px'])} | {_fmt(row['last_frame_displacement_px'])} |"
        )
    if spread["strays"] is None:
        lines += ["", "(Two seeds: their median lies between them, so no seed is named.)"]
    elif spread["strays"]:
        strays = spread["strays"]
        who = (
            f"Seed {strays[0]} strays"
            if len(strays) == 1
            else (f"Seeds {', '.join(str(s) for s in strays)} stray")
        )
        lines += [
            "",
            f"**{who}**: more than {spread['stray_factor']:g}x the seeds' median RMS distance "
            f"from the tracked nodes ({_fmt(spread['median_rmse_to_tracked_px'])} px). With two "
            "training presses one seed's model can fail where the others do not; the "
            "prediction, the seeds' mean, carries part of it (`docs/real_recordings.md`, "
            '"Eighth round").',
        ]
    return lines


HELD_CAPTIONS = {
    "outlines": (
        "The held-out press at its first, deepest and last tracked frame: the label polygon "
        "(yellow), the graph's outline (solid) and the carried shape scored by the IoU (dashed), "
        "tracked (top row) and, where there is a prediction, predicted (bottom row). Look "
        'for: the predicted outline on the label polygon at the deepest press, where "nothing '
        'moves" is farthest off.'
    ),
    "contour_error": (
        "Contour distance and silhouette IoU against the video frame, the prediction beside "
        'the tracking, "nothing moves" and the flow floor; dotted: the deepest press. Look '
        'for: the predicted curve near the tracked one and well below "nothing moves".'
    ),
}
"""Captions of :func:`write_figures`' figures (the others are
:data:`deformjax.pipeline.real_figures.CAPTIONS`)."""
UNLABELLED_CAPTIONS = {
    "outlines": (
        "The held-out press (no labels) at its first, deepest and last tracked frame: the "
        "tracked graph's outline (blue, top row; thin under the prediction) and, where there is "
        "a prediction, the predicted one (red, bottom row). Look for: the red outline following "
        "the blue one into the dent, and back where the object springs back."
    ),
    "contour_error": (
        "Contour distance of the prediction's and \"nothing moves\"' outlines to the tracked "
        "outline against the video frame, the pusher's distance from its frame-0 place dashed; "
        "dotted: the deepest press. Label-free: the tracking is not ground truth. Look for: the "
        'red curve below "nothing moves" while the pusher presses and after it lets go.'
    ),
}
"""Captions of :func:`write_unlabelled_figures`' figures."""
NO_PREDICTION_CAPTIONS = {
    "outlines": (
        "The held-out press (no labels, no prediction: the report says why) at its first, "
        "deepest and last tracked frame: the tracked graph's outline."
    ),
    "contour_error": (
        "Contour distance of \"nothing moves\"' outline (frame 0's graph held still) to the "
        "tracked outline against the video frame, the pusher's distance from its frame-0 place "
        "dashed: how far the object moves from its frame-0 shape, as the tracking sees it."
    ),
}
"""Captions of :func:`write_unlabelled_figures`' figures where there is no prediction."""


def _figures_section(metrics: dict) -> list[str]:
    """``## Figures``: each figure of ``metrics["figures"]`` embedded, with its caption."""
    from deformjax.pipeline.real_figures import CAPTIONS

    labelled = metrics["test_recording"] in metrics["scores"]
    held_captions = HELD_CAPTIONS if labelled else UNLABELLED_CAPTIONS
    if not labelled and metrics.get("prediction") is None:
        held_captions = NO_PREDICTION_CAPTIONS
    captions = {**held_captions, **CAPTIONS}
    if not metrics["figures"]:
        return ["## Figures", "", "none (no recording was tracked)", ""]
    seconds = metrics.get("seconds", {}).get("figures")
    lines = ["## Figures", ""]
    if seconds is not None:
        lines += [f"Drawn from the cached stages in {seconds:.1f} s.", ""]
    for f in metrics["figures"]:
        name = Path(f).stem
        lines += [f"![{name}](figures/{Path(f).name})", "", captions.get(name, ""), ""]
    return lines

"""The thesis' figures, drawn from plain arrays (no pipeline state, no JAX).

One function per figure group, each writing one PNG and returning its path:

=============================  =====================================================================
function                       thesis figure
=============================  =====================================================================
:func:`plot_runtime_sequence`  3.13 runtime per frame, GNG/C-GNG/BC-GNG, one panel per QE_max
:func:`plot_runtime_mean`      3.14 mean runtime per frame, bars, semi-log, thesis values marked
:func:`plot_displacement`      3.15 global (centroid) and local (node 1) displacement
:func:`plot_local_nodes`       3.16-3.18 local displacement of nodes 1-6 (+ ground-truth anchors)
:func:`plot_correspondence`    beyond the thesis: region-correspondence error per frame
:func:`plot_loss_curves`       4.7 train/validation MSE per model; 4.8 IN vs PropNet
:func:`plot_rollout_rmse`      4.9 position RMSE per frame for several T, 1 mm line and horizon
=============================  =====================================================================

The graph sequences of Figures 3.10-3.12 and 4.6 are :func:`deformjax.gng.plot.plot_graph_sequence`
(the figure ``deformjax track`` draws too).

Figures use matplotlib's object API (``matplotlib.figure.Figure``), never ``pyplot``, so no GUI
backend or global state is involved. Node "1..6" in captions are ids 0..5 here.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

METHOD_LABELS = {"gng": "GNG", "cgng": "C-GNG", "bcgng": "BC-GNG", "bcgng_flow": "BC-GNG + flow"}
METHOD_COLORS = {
    "gng": "tab:blue",
    "cgng": "tab:orange",
    "bcgng": "tab:green",
    "bcgng_flow": "tab:purple",
}
MODEL_LABELS = {"in": "IN", "propnet": "PropNet", "relational": "relational", "v0": "v = 0"}
AXES = ("X", "Y", "Z")
# Section 3.3.1: mean seconds per frame at QE_max = 0.005 m on the small sponge (800 frames).
THESIS_SECONDS_PER_FRAME = {"gng": 80.7, "cgng": 7.4, "bcgng": 0.4}


def _save(fig: Figure, path: str | os.PathLike) -> str:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    os.replace(tmp, path)
    return str(path)


def _label(method: str) -> str:
    return METHOD_LABELS.get(method, method)


def plot_runtime_sequence(path, seconds: Mapping[float, Mapping[str, np.ndarray]]) -> str:
    """Figure 3.13: runtime per frame (s, log scale) of each method, one panel per QE_max (m)."""
    qes = sorted(seconds, reverse=True)
    fig = Figure(figsize=(4.2 * len(qes), 3.4))
    for i, qe in enumerate(qes):
        ax = fig.add_subplot(1, len(qes), i + 1)
        for method, s in seconds[qe].items():
            s = np.asarray(s, float)
            ax.semilogy(
                np.arange(1, len(s) + 1),
                s,
                label=_label(method),
                c=METHOD_COLORS.get(method),
                lw=0.9,
            )
        ax.set_title(f"QE$_{{max}}$ = {qe:g} m")
        ax.set_xlabel("frame")
        ax.set_ylabel("runtime per frame (s)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Runtime sequence (Fig. 3.13)")
    fig.tight_layout()
    return _save(fig, path)


def plot_runtime_mean(
    path,
    mean_seconds: Mapping[float, Mapping[str, float]],
    thesis: Mapping[str, float] = THESIS_SECONDS_PER_FRAME,
    thesis_qe: float = 0.005,
) -> str:
    """Figure 3.14: mean runtime per frame after the first (bars, log scale) per QE_max and method;
    the thesis' 80.7/7.4/0.4 s at QE_max 0.005 drawn as hollow bars beside ours."""
    qes = sorted(mean_seconds, reverse=True)
    methods = list(dict.fromkeys(m for q in qes for m in mean_seconds[q]))
    fig = Figure(figsize=(6.5, 3.8))
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / len(methods)
    for j, method in enumerate(methods):
        xs = np.arange(len(qes)) + (j - (len(methods) - 1) / 2) * width
        ys = [mean_seconds[q].get(method, np.nan) for q in qes]
        ax.bar(
            xs, ys, width * 0.9, color=METHOD_COLORS.get(method), label=f"{_label(method)} (ours)"
        )
        if method in thesis and thesis_qe in qes:
            k = qes.index(thesis_qe)
            ax.bar(
                xs[k],
                thesis[method],
                width * 0.9,
                fill=False,
                edgecolor=METHOD_COLORS.get(method),
                hatch="//",
                label=f"{_label(method)} (thesis)",
            )
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(qes)))
    ax.set_xticklabels([f"{q:g}" for q in qes])
    ax.set_xlabel("QE$_{max}$ (m)")
    ax.set_ylabel("mean runtime per frame, t > 1 (s)")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("Average runtime (Fig. 3.14)")
    return _save(fig, path)


def plot_displacement(
    path,
    global_disp: Mapping[str, np.ndarray],
    local_disp: Mapping[str, np.ndarray],
    smoothness: Mapping[str, float] | None = None,
    node: int = 0,
) -> str:
    """Figure 3.15: a) global displacement (centroid, m) and b) local displacement of one node
    (relative to the centroid) per axis, for each method; smoothness (mm) in the legend."""
    fig = Figure(figsize=(12, 6))
    for row, (name, data) in enumerate(
        (("global", global_disp), (f"local, node {node + 1}", local_disp))
    ):
        for a in range(3):
            ax = fig.add_subplot(2, 3, 3 * row + a + 1)
            for method, d in data.items():
                d = np.asarray(d, float)
                lab = _label(method)
                if smoothness and row == 0 and a == 0 and method in smoothness:
                    lab += f" (smoothness {smoothness[method]:.3g} mm)"
                ax.plot(d[:, a], label=lab, c=METHOD_COLORS.get(method), lw=0.9)
            ax.set_title(f"{'ab'[row]}) {name}: {AXES[a]}", fontsize=9)
            ax.set_xlabel("frame")
            ax.set_ylabel(f"{AXES[a]} (m)")
            ax.grid(True, alpha=0.3)
            if a == 0:
                ax.legend(fontsize=7)
    fig.suptitle("Global and local displacement (Fig. 3.15)")
    fig.tight_layout()
    return _save(fig, path)


def plot_local_nodes(
    path,
    local,
    method: str,
    reference=None,
    correspondence: float | None = None,
    figure_number: str = "",
) -> str:
    """Figures 3.16-3.18: local displacement (m, relative to the centroid) of nodes 1-6 per axis.
    ``local`` is ``[T,K,3]``; ``reference`` (same shape, optional) the nodes' ground-truth material
    anchors relative to the particles' centroid, dashed."""
    local = np.asarray(local, float)
    K = local.shape[1]
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]
    fig = Figure(figsize=(12, 3.4))
    for a in range(3):
        ax = fig.add_subplot(1, 3, a + 1)
        for k in range(K):
            c = colors[k % len(colors)]
            ax.plot(local[:, k, a], c=c, lw=0.9, label=f"node {k + 1}")
            if reference is not None:
                ax.plot(np.asarray(reference, float)[:, k, a], c=c, lw=0.7, ls="--")
        ax.set_xlabel("frame")
        ax.set_ylabel(f"{AXES[a]} (m)")
        ax.grid(True, alpha=0.3)
        if a == 0:
            ax.legend(fontsize=7, ncol=2)
    title = f"Local displacement of nodes 1-{K}, {_label(method)}"
    if figure_number:
        title += f" (Fig. {figure_number})"
    if correspondence is not None:
        title += f"; correspondence error {correspondence:.2f} mm"
    if reference is not None:
        title += "; dashed: ground-truth material anchors"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_correspondence(
    path, per_frame_mm: Mapping[str, np.ndarray], summary_mm: Mapping[str, float]
) -> str:
    """Region-correspondence error (mm) per frame for each method, and the RMS as bars."""
    fig = Figure(figsize=(10, 3.4))
    ax = fig.add_subplot(1, 2, 1)
    for method, e in per_frame_mm.items():
        ax.plot(np.asarray(e, float), c=METHOD_COLORS.get(method), label=_label(method), lw=0.9)
    ax.set_xlabel("frame")
    ax.set_ylabel("RMS node-to-material distance (mm)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax2 = fig.add_subplot(1, 2, 2)
    methods = list(summary_mm)
    ax2.bar(
        [_label(m) for m in methods],
        [summary_mm[m] for m in methods],
        color=[METHOD_COLORS.get(m) for m in methods],
    )
    ax2.set_ylabel("correspondence error (mm)")
    ax2.grid(True, axis="y", alpha=0.3)
    fig.suptitle("Region correspondence against ground-truth material tracks")
    fig.tight_layout()
    return _save(fig, path)


SPLIT_LABELS = {"train": "training", "val": "validation"}


def plot_loss_curves(
    path,
    histories: Mapping[str, Mapping[str, Sequence[float]]],
    panels: str = "model",
    title: str | None = None,
    ylabel: str | Mapping[str, str] = "velocity MSE (m$^2$/s$^2$)",
) -> str:
    """The loss-curve figure: loss per epoch (log scale) of ``histories[model][split]``
    (``split``: ``"train"``, ``"val"``), epochs numbered from 1.

    ``panels="model"``: one panel per model, a line per split (Figure 4.7); ``panels="split"``:
    one panel per split, a line per model (Figure 4.8, IN vs PropNet). A missing or empty split
    draws no line. ``ylabel``: one label for every panel, or one per panel key (a training run's
    ``history.png`` draws its normalised and physical-unit MSEs as two such panels)."""
    if panels not in ("model", "split"):
        raise ValueError(f"panels must be 'model' or 'split', got {panels!r}")
    models = list(histories)
    splits = list(dict.fromkeys(s for h in histories.values() for s in h)) or ["train", "val"]
    outer = models if panels == "model" else splits
    missing = [] if isinstance(ylabel, str) else [k for k in outer if k not in ylabel]
    if missing:
        raise ValueError(
            f"ylabel names no label for panel(s) {missing}; give one label per panel or one string"
        )
    fig = Figure(figsize=(5 * len(outer), 3.6))
    for i, key in enumerate(outer):
        ax = fig.add_subplot(1, len(outer), i + 1)
        if panels == "model":
            lines = [(s, histories[key].get(s, []), SPLIT_LABELS.get(s, s)) for s in splits]
            name = MODEL_LABELS.get(key, key)
        else:
            lines = [(m, histories[m].get(key, []), MODEL_LABELS.get(m, m)) for m in models]
            name = SPLIT_LABELS.get(key, key)
        for series, values, label in lines:
            y = np.asarray(values, float)
            if y.size:
                style = "--" if panels == "model" and series == "val" else "-"
                ax.semilogy(np.arange(1, y.size + 1), y, style, marker="o", ms=3, label=label)
        ax.set_title(f"{'abcdefgh'[i % 8]}) {name}")
        ax.set_xlabel("epoch")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # epochs are whole numbers
        ax.set_ylabel(ylabel if isinstance(ylabel, str) else ylabel[key])
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    if title is None:
        title = (
            "Training and validation error (Fig. 4.7)"
            if panels == "model"
            else " vs ".join(MODEL_LABELS.get(m, m) for m in models) + " (Fig. 4.8)"
        )
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_rollout_rmse(
    path,
    rmse: Mapping[str, Mapping[int, np.ndarray]],
    threshold_m: float = 1e-3,
    horizons: Mapping[str, Mapping[int, int]] | None = None,
    thesis_horizon: int = 50,
    tracks: Mapping[str, str] | None = None,
) -> str:
    """Figure 4.9: node position RMSE (m, log scale) per frame of rollouts that get a fresh observed
    graph every T frames (``rmse[model][T][0]`` is the observed frame 0 and is not drawn), one panel
    per model (``"v0"``, or ``"v0_<method>"`` on another kind of track: every node held at its last
    observation, the baseline); the 1 mm line, each free-running horizon (the largest T) as a
    dotted vertical line, and the thesis' ~50-frame horizon in grey. ``tracks``: the GNG method
    whose tracked nodes each panel is scored against, named in its title (given where the models
    learned from different tracks)."""
    models = list(rmse)
    fig = Figure(figsize=(5.5 * len(models), 3.8))
    for i, model in enumerate(models):
        ax = fig.add_subplot(1, len(models), i + 1)
        Ts = sorted(rmse[model])
        for T in Ts:
            r = np.asarray(rmse[model][T], float)
            # frame 0 is the observation itself (error 0): start the log axis at the first
            # prediction; an exact 0 (v = 0 where the tracker left every node still) is a gap
            (line,) = ax.semilogy(
                np.arange(1, r.size), np.where(r[1:] > 0, r[1:], np.nan), lw=0.9, label=f"T = {T}"
            )
            if horizons and T == Ts[-1] and T in horizons.get(model, {}):
                h = horizons[model][T]
                ax.axvline(h, c=line.get_color(), ls=":", lw=1.2, label=f"horizon {h} frames")
        ax.axhline(threshold_m, c="k", ls="--", lw=1, label="1 mm")
        ax.axvline(
            thesis_horizon, c="grey", ls="-.", lw=1, label=f"thesis ~{thesis_horizon} frames"
        )
        label = MODEL_LABELS.get("v0" if model.startswith("v0") else model, model)
        if tracks and model in tracks:
            label += f" on {_label(tracks[model])} tracks"
        ax.set_title(f"{'abcdefgh'[i % 8]}) {label}")
        ax.set_xlabel("frame")
        ax.set_ylabel("position RMSE (m)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Rollout error for observation intervals T (Fig. 4.9)")
    fig.tight_layout()
    return _save(fig, path)

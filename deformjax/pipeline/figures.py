"""The thesis' figures, drawn from plain arrays (no pipeline state, no JAX).

One function per figure group, each writing one PNG and returning its path:

==============================  ====================================================================
function                        thesis figure
==============================  ====================================================================
:func:`plot_graph_sequence_3d`  3.10-3.12 point cloud + graph per frame; 4.6 with contact
nodes/edges :func:`plot_runtime_sequence`   3.13 runtime per frame, GNG/C-GNG/BC-GNG, one panel per
QE_max :func:`plot_runtime_mean`       3.14 mean runtime per frame, bars, semi-log, thesis values
marked :func:`plot_displacement`       3.15 global (centroid) and local (node 1) displacement
:func:`plot_local_nodes`        3.16-3.18 local displacement of nodes 1-6 (+ ground-truth anchors)
:func:`plot_correspondence`     beyond the thesis: region-correspondence error per frame
:func:`plot_training_curves`    4.7 train/validation MSE per model; 4.8 IN vs PropNet
:func:`plot_rollout_rmse`       4.9 position RMSE per frame for several T, 1 mm line and horizon
==============================  ====================================================================

Figures use matplotlib's object API (``matplotlib.figure.Figure``), never ``pyplot``, so no GUI
backend or global state is involved. Node "1..6" in captions are ids 0..5 here.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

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
# The thesis' view of its 3-D plots (Section 3.2: pitch 240 deg, yaw 225 deg).
THESIS_VIEW = (240.0, 225.0)


def _save(fig: Figure, path: str | os.PathLike) -> str:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    os.replace(tmp, path)
    return str(path)


def _label(method: str) -> str:
    return METHOD_LABELS.get(method, method)


def plot_graph_sequence_3d(
    path,
    positions,
    node_mask,
    adjacency,
    frame_ids: Sequence[int],
    points=None,
    points_mask=None,
    contacts=None,
    contact_edges=None,
    title: str | None = None,
    view=THESIS_VIEW,
) -> str:
    """Point cloud and graph at a few frames, one 3-D panel each (Figures 3.10-3.12, 4.6).

    Args:
      positions: ``[F,M,3]`` node positions (m) of the shown frames; node_mask ``[F,M]``;
        adjacency ``[F,M,M]`` bool.
      frame_ids: the F frame numbers, for the panel titles.
      points, points_mask: optional ``[F,N,3]`` cloud + ``[F,N]`` mask, drawn light behind the
      graph.
      contacts: optional ``[F,C,3]`` contact (fingertip) nodes, drawn as red triangles.
      contact_edges: optional ``[F,C,M]`` bool, directed contact edges fingertip -> object node.
    """
    positions = np.asarray(positions, float)
    F = positions.shape[0]
    node_mask = np.asarray(node_mask, bool)
    adjacency = np.asarray(adjacency, bool)
    fig = Figure(figsize=(3.4 * F, 3.6))
    lo = np.nanmin(np.where(node_mask[..., None], positions, np.nan), axis=(0, 1))
    hi = np.nanmax(np.where(node_mask[..., None], positions, np.nan), axis=(0, 1))
    if contacts is not None:
        c = np.asarray(contacts, float)
        lo, hi = np.fmin(lo, np.nanmin(c, axis=(0, 1))), np.fmax(hi, np.nanmax(c, axis=(0, 1)))
    pad = 0.1 * np.nanmax(hi - lo) + 1e-3
    for f in range(F):
        ax = fig.add_subplot(1, F, f + 1, projection="3d")
        if points is not None:
            p = np.asarray(points[f], float)
            m = np.ones(len(p), bool) if points_mask is None else np.asarray(points_mask[f], bool)
            p = p[m][:: max(1, m.sum() // 1500)]
            ax.scatter(
                p[:, 0], p[:, 1], p[:, 2], s=1, c="lightsteelblue", alpha=0.5, depthshade=False
            )
        x, m = positions[f], node_mask[f]
        ii, jj = np.nonzero(np.triu(adjacency[f] & m[:, None] & m[None, :], 1))
        for i, j in zip(ii, jj):
            ax.plot(*zip(x[i], x[j]), c="k", lw=0.7)
        ax.scatter(x[m, 0], x[m, 1], x[m, 2], s=8, c="navy", depthshade=False)
        if contacts is not None:
            c = np.asarray(contacts[f], float)
            ax.scatter(c[:, 0], c[:, 1], c[:, 2], s=40, c="red", marker="^", depthshade=False)
            if contact_edges is not None:
                e = np.asarray(contact_edges[f], bool) & m[None, :]
                for ci, ni in zip(*np.nonzero(e)):
                    ax.plot(*zip(c[ci], x[ni]), c="red", lw=0.6, alpha=0.7)
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_zlim(lo[2] - pad, hi[2] + pad)
        ax.view_init(elev=view[0], azim=view[1])
        ax.set_title(f"t = {int(frame_ids[f])}  ({int(m.sum())} nodes)", fontsize=9)
        ax.tick_params(labelsize=6)
        ax.set_xlabel("x (m)", fontsize=7)
        ax.set_ylabel("y (m)", fontsize=7)
        ax.set_zlabel("z (m)", fontsize=7)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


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


def plot_training_curves(path, histories: Mapping[str, Mapping[str, Sequence[float]]]) -> str:
    """Figure 4.7: training and validation MSE (m^2/s^2, log scale) per epoch, one panel per
    model.
    """
    models = list(histories)
    fig = Figure(figsize=(5 * len(models), 3.6))
    for i, model in enumerate(models):
        ax = fig.add_subplot(1, len(models), i + 1)
        for split, style in (("train", "-"), ("val", "--")):
            y = np.asarray(histories[model].get(split, []), float)
            if y.size:
                ax.semilogy(np.arange(1, y.size + 1), y, style, marker="o", ms=3, label=split)
        ax.set_title(f"{'ab'[i % 2]}) {MODEL_LABELS.get(model, model)}")
        ax.set_xlabel("epoch")
        ax.set_ylabel("velocity MSE (m$^2$/s$^2$)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Training and validation error (Fig. 4.7)")
    fig.tight_layout()
    return _save(fig, path)


def plot_training_comparison(path, histories: Mapping[str, Mapping[str, Sequence[float]]]) -> str:
    """Figure 4.8: a) training and b) validation MSE of IN and PropNet on one axis each."""
    fig = Figure(figsize=(10, 3.6))
    for i, split in enumerate(("train", "val")):
        ax = fig.add_subplot(1, 2, i + 1)
        for model, h in histories.items():
            y = np.asarray(h.get(split, []), float)
            if y.size:
                ax.semilogy(
                    np.arange(1, y.size + 1),
                    y,
                    marker="o",
                    ms=3,
                    label=MODEL_LABELS.get(model, model),
                )
        ax.set_title(f"{'ab'[i]}) {'training' if split == 'train' else 'validation'}")
        ax.set_xlabel("epoch")
        ax.set_ylabel("velocity MSE (m$^2$/s$^2$)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("IN vs PropNet (Fig. 4.8)")
    fig.tight_layout()
    return _save(fig, path)


def plot_rollout_rmse(
    path,
    rmse: Mapping[str, Mapping[int, np.ndarray]],
    threshold_m: float = 1e-3,
    horizons: Mapping[str, Mapping[int, int]] | None = None,
    thesis_horizon: int = 50,
) -> str:
    """Figure 4.9: node position RMSE (m, log scale) per frame of rollouts that get a fresh observed
    graph every T frames (``rmse[model][T][0]`` is the observed frame 0 and is not drawn), one panel
    per model (``"v0"``: every node held at its last observation, the baseline); the 1 mm line,
    each free-running horizon (the largest
    T) as a dotted vertical line, and the thesis' ~50-frame horizon in grey."""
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
        ax.set_title(f"{'abcdefgh'[i % 8]}) {MODEL_LABELS.get(model, model)}")
        ax.set_xlabel("frame")
        ax.set_ylabel("position RMSE (m)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Rollout error for observation intervals T (Fig. 4.9)")
    fig.tight_layout()
    return _save(fig, path)

"""The real preset's figures a reader judges by eye, for every tracked recording: the
counterparts over real frames of the synthetic preset's graph figures, drawn from the cached
stages only (the track files, the recordings' frames, the training stages' ``history.json``):
nothing is tracked or trained again.

=============================  ==================================================================
function                       figure (thesis counterpart)
=============================  ==================================================================
:func:`plot_graphs`            ``real_graphs.png``: Figs. 3.10-3.12, the tracked graph over the
                               frames (first, deepest press, last), the pusher's ball drawn
:func:`plot_nodes`             ``real_nodes.png``: Figs. 3.16-3.18, nodes coloured by where they
                               sat on frame 0 (:func:`deformjax.gng.plot.start_colours`)
:func:`plot_contact`           ``real_contact.png``: Fig. 4.6, the graph with its contact node
                               and contact edges at the deepest press, the contact radius drawn
:func:`plot_training`          ``real_training.png``: Fig. 4.7, the held-out press's models'
                               training curves, one line per ensemble seed
:func:`plot_displacement`      ``real_displacement.png``: Fig. 3.15, the held-out press's node
                               displacement from frame 0, tracked vs predicted vs the pusher
=============================  ==================================================================

:func:`write_recording_figures` draws them all and returns their paths; :data:`CAPTIONS` says
what to look for in each (``report.md`` prints it under the figure). Figures (a)-(c) have a row
(or, for (c), a panel) per recording; the drawing of one graph is
:func:`deformjax.gng.plot.plot_graph_frame`, the loss curves
:func:`deformjax.pipeline.figures.plot_loss_curves`: the synthetic figures' code.

Positions are drawn in full-resolution pixels over the full-resolution frames
(:func:`~deformjax.pipeline.real_scores.to_full_px`). The contact edges are those of the
dynamics' graph (:func:`deformjax.dynamics.graph.contact_edges`: object nodes within the contact
radius of the pusher's centre), at the track file's contact radius times the preset's
``contact_radius_factor`` (the dataset of a prediction takes the largest radius of its track
files; the recordings' radii differ by a few pixels). The training curves are in the tracks'
pixels (half resolution at the preset's ``scale``), as the training sees them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from deformjax.pipeline.real_scores import kept_frames, pusher_px, recording_preset, to_full_px

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from deformjax.pipeline.real_preset import RealPreset

PICK_NAMES = ("first frame", "deepest press", "last frame")
BALL_COLOR = "#ff7f0e"
CONTACT_EDGE_COLOR = "cyan"  # the pusher's ball is red in these recordings
NODE_EDGE_COLOR = "white"

CAPTIONS = {
    "real_graphs": (
        "The tracked graph (flow-guided BC-GNG) over the real frames: first frame, deepest press, "
        "last frame, a row per recording (the counterpart of Figs. 3.10-3.12); orange circle: "
        "the pusher's ball. Look for: nodes and edges covering the object and nothing else, no "
        "edge bridging the dent around the ball or the background, the dent visible in the "
        "graph at the deepest press, and the sponge's graph back in its rest shape on the last "
        "frame (the plasticine keeps its dent)."
    ),
    "real_nodes": (
        "Nodes coloured by where they sat on frame 0 (hue: angle about the frame-0 centroid, "
        "brightness: distance from it; grey: nodes inserted later) over the dimmed frames, the "
        "counterpart of Figs. 3.16-3.18. Look for: the rainbow staying in place on the object "
        "from frame to frame (a graph that follows its material); a colour among the wrong "
        "neighbours is a node that slid along the object."
    ),
    "real_contact": (
        "The graph the dynamics see at the deepest press of each recording, zoomed on the "
        "pusher (the counterpart of Fig. 4.6): the pusher as the contact node (cyan triangle at "
        "the ball's centre), its directed contact edges to the object nodes within the contact "
        "radius (cyan lines, those nodes ringed; dashed circle: the radius, the track file's "
        "times the preset's factor), the pusher's ball in orange. Look for: contact edges only "
        "to the nodes around the ball, none to nodes it does not reach."
    ),
    "real_training": (
        "Training curves of the held-out press's models, one line per ensemble seed (the "
        "counterpart of Fig. 4.7): the velocity MSE on the training presses and on their "
        "validation quarters (the tracks' pixels, px^2/s^2), and, where the trainer measures it, "
        "the validation rollout RMSE (px) by which the kept epoch is chosen (its lowest). Look "
        "for: training error falling, validation error not rising, the seeds agreeing."
    ),
    "real_displacement": (
        "The held-out press's node displacement from frame 0 against the video frame, in "
        "full-resolution px (the counterpart of Fig. 3.15): the mean over a) every frame-0 node "
        "and b) the nodes under the ball at the deepest press (the dent) of its distance from "
        "its frame-0 place, tracked (flow-guided BC-GNG) against predicted (free-running, only "
        "the pusher known); dashed, right axis: how far the ball's bottom is below the frame-0 "
        'graph\'s top under it. "Nothing moves" is the zero line. Look for: the dent moving '
        "while the pusher is in the object and, for a plastic material, staying when it "
        "retracts; the predicted curve on the tracked one."
    ),
}
"""What each figure shows and what to look for (``report.md`` prints it under the figure)."""


class RecordingView(NamedTuple):
    """One recording's track at the three drawn frames, in full-resolution pixels
    (:func:`recording_view`)."""

    name: str
    ids: np.ndarray  # [T] the video frame of each tracked frame
    picks: tuple[int, int, int]  # tracked-frame indices: first, deepest press, last
    images: list  # [3] RGB frames at the picks
    positions: np.ndarray  # [T,M,2]
    node_mask: np.ndarray  # [T,M]
    adjacency: np.ndarray  # [T,M,M]
    pusher: np.ndarray | None  # [T,2] the pusher's centre (None: no pusher)
    ball_radius: float  # the pusher's ball (px)
    contact_radius: float  # the contact edges' reach (px; NaN: the track file states none)
    crop: tuple[int, int, int, int]  # x0, y0, x1, y1 of the drawn part of the frames


def deepest_tracked_index(positions, node_mask, pusher) -> int:
    """The tracked frame of the deepest press: where the pusher ``[T,2]`` is farthest from its
    frame-0 place (:func:`deformjax.evaluation.real.deepest_frame`, as the scores take it), else
    where the frame-0 nodes moved farthest on average."""
    from deformjax.evaluation.real import deepest_frame

    if pusher is not None:
        return deepest_frame(pusher)
    return int(np.argmax(mean_displacement(positions, node_mask)))


def mean_displacement(positions, node_mask) -> np.ndarray:
    """``[T]`` the mean over the nodes present on frame 0 and on frame t of their distance from
    their frame-0 place (NaN where none is present)."""
    pos, nm = np.asarray(positions, np.float64), np.asarray(node_mask, bool)
    both = nm & nm[:1]
    d = np.linalg.norm(pos - pos[:1], axis=-1)
    n = both.sum(axis=1)
    return np.where(n > 0, (d * both).sum(axis=1) / np.maximum(n, 1), np.nan)


def recording_view(rec, preset: RealPreset, tracks) -> RecordingView:
    """The :class:`RecordingView` of ``rec``'s track ``tracks`` (the preset's pixels): its
    frames read from the recording at the first, deepest and last tracked frame."""
    from deformjax.io.real import iter_frames

    ids = kept_frames(rec, preset.step)[: tracks.num_frames]
    pos = to_full_px(tracks.positions, preset.scale)
    nm, adj = np.asarray(tracks.node_mask, bool), np.asarray(tracks.adjacency, bool)
    pusher = pusher_px(rec, tracks, preset, ids)
    picks = (0, deepest_tracked_index(pos, nm, pusher), len(ids) - 1)
    # one sequential decode up to the last drawn frame (exact, and cheaper than three seeks)
    wanted = {int(ids[k]) for k in picks}
    decoded = enumerate(iter_frames(rec, stop=max(wanted) + 1))
    frames = {t: rgb for t, rgb in decoded if t in wanted}
    images = [frames[int(ids[k])] for k in picks]
    radius = np.nan if tracks.contact_radius is None else float(tracks.contact_radius)
    # a length, not a place: divided by the scale (to_full_px's pixel-centre offset cancels)
    contact_radius = radius / preset.scale * preset.contact_radius_factor
    ball = float(rec.finger_radius_px)
    # the drawn part: every node and the ball at the drawn frames, and a margin
    shown = [pos[k][nm[k]] for k in picks]
    if pusher is not None:
        shown += [pusher[k] + ball * np.array([[-1, -1], [1, 1]]) for k in picks]
    shown = np.concatenate([s for s in shown if len(s)] or [np.zeros((1, 2))])
    lo, hi = shown.min(axis=0), shown.max(axis=0)
    margin = 0.12 * float(max(hi - lo)) + 10.0
    H, W = images[0].shape[:2]
    x0, y0 = (int(max(0, np.floor(v - margin))) for v in lo)
    x1, y1 = int(min(W, np.ceil(hi[0] + margin))), int(min(H, np.ceil(hi[1] + margin)))
    return RecordingView(
        rec.name, ids, picks, images, pos, nm, adj, pusher, ball, contact_radius, (x0, y0, x1, y1)
    )


def contact_edge_matrix(view: RecordingView, k: int) -> np.ndarray:
    """``bool [1, M]`` the dynamics' contact edges pusher -> object node at tracked frame ``k``
    (:func:`deformjax.dynamics.graph.contact_edges` at ``view.contact_radius``; none without a
    pusher or a radius)."""
    M = view.positions.shape[1]
    out = np.zeros((1, M), bool)
    if view.pusher is None or not np.isfinite(view.contact_radius):
        return out
    from deformjax.dynamics.graph import contact_edges

    pos = np.concatenate([view.positions[k], view.pusher[k][None]]).astype(np.float64)
    mask = np.concatenate([view.node_mask[k], [True]])
    senders, receivers, on = contact_edges(pos, mask, M, view.contact_radius)
    on = np.asarray(on, bool)
    out[np.asarray(senders)[on] - M, np.asarray(receivers)[on]] = True
    return out


# ------------------------------------------------------------------------------------ drawing


def _panel(ax, view: RecordingView, c: int, *, colours=None, contacts=False, crop=None) -> int:
    """Draw column ``c`` (0, 1, 2: first, deepest, last) of ``view`` into ``ax`` (the part
    ``crop``, default ``view.crop``); returns the number of graph edges drawn."""
    from matplotlib.patches import Circle

    from deformjax.gng.plot import plot_graph_frame

    k = view.picks[c]
    crop = view.crop if crop is None else crop
    x0, y0, x1, y1 = crop
    pusher = None if view.pusher is None else view.pusher[k]
    edges = contact_edge_matrix(view, k) if contacts else None
    n = plot_graph_frame(
        ax,
        view.positions[k],
        view.node_mask[k],
        view.adjacency[k],
        node_colors=colours,
        # coloured nodes over a dimmed frame: yellow and green nodes stand out on a yellow object
        image=view.images[c][y0:y1, x0:x1] if colours is None else _dimmed(view.images[c], crop),
        image_extent=(x0, x1, y1, y0),
        node_size=16 if colours is not None else 7 if not contacts else 12,
        edge_color=NODE_EDGE_COLOR if colours is not None else "#08306b",
        edge_width=0.4 if colours is not None else 0.6,
        edge_alpha=0.55 if colours is not None else 0.9,
        contacts=None if not contacts or pusher is None else pusher[None],
        contact_edges=edges,
        contact_color=CONTACT_EDGE_COLOR,
        contact_edge_width=1.4,
    )
    if pusher is not None:
        ax.add_patch(Circle(pusher, view.ball_radius, fill=False, ec=BALL_COLOR, lw=1.2))
        if contacts and np.isfinite(view.contact_radius):
            ax.add_patch(
                Circle(pusher, view.contact_radius, fill=False, ec=CONTACT_EDGE_COLOR, lw=1.0,
                       ls="--")
            )  # fmt: skip
    if contacts and edges is not None and edges.any():  # the contacted nodes, ringed
        on = edges[0] & view.node_mask[k]
        ax.scatter(*view.positions[k][on].T, s=40, facecolors="none",
                   edgecolors=CONTACT_EDGE_COLOR, linewidths=1.0)  # fmt: skip
    ax.set_xlim(x0, x1)
    ax.set_ylim(y1, y0)
    ax.set_xticks([])
    ax.set_yticks([])
    return n


def _dimmed(rgb: np.ndarray, crop, factor: float = 0.55) -> np.ndarray:
    x0, y0, x1, y1 = crop
    return (rgb[y0:y1, x0:x1].astype(np.float32) * factor).astype(np.uint8)


def _save(fig: Figure, path: Path) -> str:
    from deformjax.pipeline.figures import _save as save

    return save(fig, path)


def _tight_under_title(fig: Figure, title_in: float = 0.4) -> None:
    """``tight_layout`` leaving ``title_in`` inches at the top for the figure's title."""
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 1.0 - title_in / fig.get_figheight()))


PANEL_IN = 3.3
"""Width of one image panel (inches); its height follows the recording's crop."""


def _aspect(crop) -> float:
    x0, y0, x1, y1 = crop
    return (y1 - y0) / max(x1 - x0, 1)


def _rows_figure(views: list[RecordingView], colours_by: str | None) -> Figure:
    """A row per recording, a column per drawn frame; each row as tall as its crop needs."""
    from matplotlib.figure import Figure

    from deformjax.gng.plot import start_colours

    aspects = [_aspect(v.crop) for v in views]
    title_in = 0.45  # two lines of panel title
    fig = Figure(figsize=(3 * PANEL_IN, sum(PANEL_IN * a + title_in for a in aspects) + 0.4))
    axes = fig.subplots(
        len(views), 3, squeeze=False, gridspec_kw={"height_ratios": [a + 0.14 for a in aspects]}
    )
    for r, view in enumerate(views):
        colours = None
        if colours_by == "start":
            colours = start_colours(view.positions[0], view.node_mask[0])
        for c in range(3):
            ax = axes[r, c]
            edges = _panel(ax, view, c, colours=colours)
            k = view.picks[c]
            ax.set_title(
                f"{view.name}: {PICK_NAMES[c]}, frame {view.ids[k]}\n"
                f"{int(view.node_mask[k].sum())} nodes, {edges} edges",
                fontsize=8,
            )
    return fig


def plot_graphs(path, views: list[RecordingView]) -> str:
    """``real_graphs.png`` (:data:`CAPTIONS`): a row per recording, its first, deepest and last
    tracked frame with the graph over it (Figs. 3.10-3.12's style: dark nodes and edges)."""
    fig = _rows_figure(views, None)
    fig.suptitle(
        "Tracked graphs over the real frames (Figs. 3.10-3.12); orange: the pusher's ball",
        fontsize=10,
    )
    _tight_under_title(fig)
    return _save(fig, Path(path))


def plot_nodes(path, views: list[RecordingView]) -> str:
    """``real_nodes.png`` (:data:`CAPTIONS`): as :func:`plot_graphs`, each node coloured by where
    it sat on frame 0 (:func:`deformjax.gng.plot.start_colours`)."""
    fig = _rows_figure(views, "start")
    fig.suptitle(
        "Node colour = where the node sat on frame 0 (Figs. 3.16-3.18): does it stay on its "
        "material?",
        fontsize=10,
    )
    _tight_under_title(fig)
    return _save(fig, Path(path))


def contact_crop(view: RecordingView) -> tuple[int, int, int, int]:
    """The part of the frames :func:`plot_contact` draws: ``view.crop`` narrowed to a square of
    2.5 contact radii (at least 4 ball radii) about the pusher at the deepest press."""
    if view.pusher is None:
        return view.crop
    r = np.nanmax([2.5 * view.contact_radius, 4.0 * view.ball_radius])
    (cx, cy), (x0, y0, x1, y1) = view.pusher[view.picks[1]], view.crop
    return (int(max(x0, cx - r)), int(max(y0, cy - r)), int(min(x1, cx + r)),
            int(min(y1, cy + r)))  # fmt: skip


def plot_contact(path, views: list[RecordingView]) -> str:
    """``real_contact.png`` (:data:`CAPTIONS`): a panel per recording at its deepest press,
    zoomed on the pusher (:func:`contact_crop`), the graph with the contact node, its contact
    edges, the contacted nodes ringed and the contact radius (Fig. 4.6)."""
    from matplotlib.figure import Figure

    crops = [contact_crop(v) for v in views]
    n = len(views)
    height = PANEL_IN * max(_aspect(c) for c in crops)
    fig = Figure(figsize=(PANEL_IN * n, height + 0.9))
    axes = fig.subplots(1, n, squeeze=False)[0]
    for ax, view, crop in zip(axes, views, crops, strict=True):
        k = view.picks[1]
        _panel(ax, view, 1, contacts=True, crop=crop)
        count = int(contact_edge_matrix(view, k).sum())
        radius = (
            "no contact radius"
            if not np.isfinite(view.contact_radius)
            else f"radius {view.contact_radius:.0f} px"
        )
        ax.set_title(
            f"{view.name}: deepest press, frame {view.ids[k]}\n{count} contact edges, {radius}",
            fontsize=8,
        )
    fig.suptitle(
        "The graph with its contact node (triangle) and contact edges at the deepest press "
        "(Fig. 4.6)",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, Path(path))


ROLLOUT_PANEL = "validation rollout RMSE"


def training_histories(histories: dict[str, list[dict]]) -> dict[str, dict[str, list[float]]]:
    """``{seed name: {"train", "val", ROLLOUT_PANEL: per-epoch values}}`` from the training
    stages' ``history.json`` records (``train_mse_phys``, ``val_mse_phys``,
    ``val_rollout_rmse_px`` where the trainer writes it), in the form of
    :func:`~deformjax.pipeline.figures.plot_loss_curves`."""

    def series(records, key):
        return [np.nan if r.get(key) is None else float(r[key]) for r in records]

    out = {}
    for name, records in histories.items():
        h = {"train": series(records, "train_mse_phys"), "val": series(records, "val_mse_phys")}
        if any(r.get("val_rollout_rmse_px") is not None for r in records):
            h[ROLLOUT_PANEL] = series(records, "val_rollout_rmse_px")
        out[name] = h
    return out


def plot_training(path, histories: dict[str, list[dict]], units: str = "px") -> str:
    """``real_training.png`` (:data:`CAPTIONS`):
    :func:`~deformjax.pipeline.figures.plot_loss_curves` with a panel per split and a line per
    ensemble seed; ``units`` names the tracks' pixels."""
    from deformjax.pipeline.figures import plot_loss_curves

    curves = training_histories(histories)
    ylabel = {
        "train": f"velocity MSE (({units})$^2$/s$^2$)",
        "val": f"velocity MSE (({units})$^2$/s$^2$)",
        ROLLOUT_PANEL: f"rollout RMSE ({units})",
    }
    return plot_loss_curves(
        path,
        curves,
        panels="split",
        title="Training curves of the held-out press's models, one line per seed (Fig. 4.7)",
        ylabel=ylabel,
    )


def dent_nodes(view: RecordingView) -> np.ndarray:
    """``bool [M]`` the frame-0 nodes under the ball at the deepest press: within the contact
    radius of the pusher there (the contact edges' nodes), else the 3 nodes nearest it."""
    k = view.picks[1]
    on = view.node_mask[k] & view.node_mask[0]
    if view.pusher is None:
        return on
    under = contact_edge_matrix(view, k)[0] & on
    if under.any():
        return under
    d = np.where(on, np.linalg.norm(view.positions[k] - view.pusher[k], axis=-1), np.inf)
    out = np.zeros_like(on)
    out[np.argsort(d)[: min(3, int(on.sum()))]] = True
    return out


def pusher_depth(view: RecordingView) -> np.ndarray | None:
    """``[T]`` how far the bottom of the pusher's ball is below the top of the frame-0 graph
    under it (px; 0 above it): the press, on the scale of the dent. The top is the highest
    frame-0 node within a ball radius of the pusher's frame-0 column (else the highest node);
    ``None`` without a pusher."""
    if view.pusher is None:
        return None
    nodes = view.positions[0][view.node_mask[0]]
    if not len(nodes):
        return None
    under = np.abs(nodes[:, 0] - view.pusher[0, 0]) < view.ball_radius
    top = float((nodes[under] if under.any() else nodes)[:, 1].min())
    return np.maximum(view.pusher[:, 1] + view.ball_radius - top, 0.0)


def plot_displacement(path, view: RecordingView, predicted=None) -> str:
    """``real_displacement.png`` (:data:`CAPTIONS`): the held-out press's mean node
    displacement from frame 0 over every frame-0 node (a) and over the nodes under the ball at
    the deepest press (b, :func:`dent_nodes`) against the video frame, tracked against
    ``predicted`` (``[T,M',2]`` full-resolution px, frame 0's node slots; optional), with the
    pusher's depth into the object (:func:`pusher_depth`) on the right-hand axis."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 3.8))
    axes = fig.subplots(1, 2)
    ids = view.ids
    dent = dent_nodes(view)
    graphs = [("tracked (flow-guided BC-GNG)", "tab:blue", view.positions, view.node_mask)]
    if predicted is not None:
        pred = np.asarray(predicted, np.float64)
        M = pred.shape[1]
        graphs.append(("predicted (free-running)", "tab:red", pred,
                       np.repeat(view.node_mask[:1, :M], len(pred), axis=0)))  # fmt: skip
    depth = pusher_depth(view)
    for i, ax in enumerate(axes):
        for label, colour, pos, mask in graphs:
            T = min(len(pos), len(ids))
            keep = mask[:T] & (dent[: pos.shape[1]] if i == 1 else True)
            ax.plot(ids[:T], mean_displacement(pos[:T], keep), color=colour, label=label)
        ax.axhline(0.0, color="tab:gray", lw=0.8, label='"nothing moves"')
        ax.axvline(ids[view.picks[1]], color="k", ls=":", lw=0.8)
        ax.set_xlabel("video frame")
        ax.set_ylabel("mean node displacement from frame 0 (px)")
        ax.grid(True, alpha=0.3)
        handles, labels = ax.get_legend_handles_labels()
        if depth is not None:
            right = ax.twinx()
            (line,) = right.plot(ids, depth, color=BALL_COLOR, ls="--", lw=1.0)
            right.set_ylabel("the pusher's depth into the object (px)", color=BALL_COLOR)
            right.tick_params(axis="y", colors=BALL_COLOR)
            right.set_ylim(bottom=0.0)
            handles, labels = [*handles, line], [*labels, "the pusher's depth (right axis)"]
        ax.legend(handles, labels, fontsize=7, loc="upper left")
    axes[0].set_title("a) every frame-0 node", fontsize=9)
    axes[1].set_title(
        f"b) the {int(dent.sum())} nodes under the ball at the deepest press", fontsize=9
    )
    fig.suptitle(
        f"{view.name} (held out): displacement from frame 0 (Fig. 3.15); dotted: the deepest press",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, Path(path))


# ------------------------------------------------------------------------------------- runner


def stage_histories(runner) -> dict[str, list[dict]]:
    """``{"seed N": history records}`` of the training stages this run used
    (``train_rollout/seedN`` in ``runner.history``; their ``history.json``)."""
    out = {}
    for h in runner.history:
        name = h["name"]
        if not name.startswith("train_rollout/seed"):
            continue
        f = Path(runner.root) / name / h["key"] / "history.json"
        if f.is_file():
            out[f"seed {name.removeprefix('train_rollout/seed')}"] = json.loads(f.read_text())
    return out


def write_recording_figures(
    folder, recs, preset: RealPreset, tracks_by_name: dict, held, predicted=None, histories=None
) -> list[str]:
    """Every figure of this module for the recordings ``recs`` that have a track in
    ``tracks_by_name`` (``{name: (path, Tracks)}``): (a)-(c) for each, (d) where ``histories``
    (:func:`stage_histories`) holds training records, (e) for the held-out ``held`` (its
    prediction ``predicted [T,M',2]`` in the tracks' pixels where given). Returns the paths."""
    folder = Path(folder)
    views = [recording_view(r, recording_preset(preset, r), tracks_by_name[r.name][1])
             for r in recs if r.name in tracks_by_name]  # fmt: skip
    if not views:
        return []
    paths = [
        plot_graphs(folder / "real_graphs.png", views),
        plot_nodes(folder / "real_nodes.png", views),
        plot_contact(folder / "real_contact.png", views),
    ]
    if histories:
        units = f"px at {preset.scale:g}x"  # the tracks' pixels, as the training sees them
        paths.append(plot_training(folder / "real_training.png", histories, units))
    held_view = next((v for v in views if v.name == held.name), None)
    if held_view is not None:
        scale = recording_preset(preset, held).scale
        pred = None if predicted is None else to_full_px(predicted, scale)
        paths.append(plot_displacement(folder / "real_displacement.png", held_view, pred))
    return paths

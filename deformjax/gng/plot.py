"""The one graph-sequence figure of the project: :func:`plot_graph_frame` draws one frame's graph
into a matplotlib axes, :func:`plot_graph_sequence` a row of such panels, one per chosen frame
(PNG). ``deformjax track``, ``reproduce``'s Figures 3.10-3.12 and 4.6, the real preset's graph
figures (:mod:`deformjax.pipeline.real_figures`) and ``experiments/fig_real_nodes.py`` draw with
them; :func:`start_colours` colours each node by where it sat on frame 0, so that a reader sees
whether the nodes stay on their material (the counterpart of Figures 3.16-3.18 over images).
(``track-video``'s strip is the graph drawn into the frames' pixels with OpenCV,
:mod:`deformjax.perception.overlay`, as the overlay videos are.)

3-D graphs (D=3) are drawn on 3-D axes with equal scale, 2-D graphs (D=2, image pixels) on flat
axes with y pointing down like an image, optionally over the frame itself. Points are light and
small, nodes dark, edges thin lines, as in the thesis' Figures 3.10-3.12; the contact (fingertip)
nodes of Figure 4.6, when given, are red triangles with their directed contact edges as red
lines. Uses matplotlib's object API (``matplotlib.figure.Figure``, no ``pyplot`` state, no display
needed).
"""

from __future__ import annotations

import colorsys
import os

import numpy as np

THESIS_VIEW = (240.0, 225.0)
"""The thesis' view of its 3-D plots (Section 3.2: pitch 240 deg, yaw 225 deg), as
(elevation, azimuth) in degrees."""


def _check(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    if value.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {value.shape}")
    return value


NODE_COLOR = "#08306b"
POINT_COLOR = "#fd8d3c"
CONTACT_COLOR = "red"


def start_colours(positions0, mask0) -> np.ndarray:
    """``[M, 3]`` RGB in [0, 1] per node id from its frame-0 position ``positions0 [M, D]``
    (``mask0 [M]``: the nodes present on frame 0): hue the angle about the frame-0 nodes'
    centroid in the first two axes, brightness the distance from it (dark at the centre, bright
    at the rim); grey for a node absent on frame 0 (it was inserted later). Drawn with the same
    colours on every frame, a graph that follows its material keeps its rainbow in place on the
    object, and a node that slid shows up as a colour among the wrong neighbours."""
    positions0, mask0 = np.asarray(positions0, np.float64), np.asarray(mask0, bool)
    out = np.full((positions0.shape[0], 3), 0.6)
    if not mask0.any():
        return out
    p = positions0[mask0, :2] - positions0[mask0, :2].mean(0)
    angle = (np.arctan2(p[:, 1], p[:, 0]) / (2 * np.pi)) % 1.0
    radius = np.linalg.norm(p, axis=1)
    radius = radius / max(radius.max(), 1e-12)
    out[mask0] = [
        colorsys.hsv_to_rgb(a, 0.9, 0.45 + 0.55 * r) for a, r in zip(angle, radius, strict=True)
    ]
    return out


def _add_lines(ax, segments: np.ndarray, color, width: float, alpha: float) -> None:
    """Line segments ``[S, 2, D]`` as one collection (none for no segment: matplotlib's 3-D
    axes cannot take an empty one)."""
    if not len(segments):
        return
    if segments.shape[-1] == 2:
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(segments, colors=color, linewidths=width, alpha=alpha))
    else:
        from mpl_toolkits.mplot3d.art3d import Line3DCollection

        ax.add_collection3d(Line3DCollection(segments, colors=color, linewidths=width, alpha=alpha))


def plot_graph_frame(
    ax,
    positions,
    node_mask,
    adjacency,
    *,
    points=None,
    contacts=None,
    contact_edges=None,
    node_colors=None,
    image=None,
    image_extent=None,
    node_size: float = 9,
    edge_color=NODE_COLOR,
    edge_width: float = 0.7,
    edge_alpha: float = 1.0,
    contact_color=CONTACT_COLOR,
    contact_edge_width: float = 0.6,
) -> int:
    """Draw one frame's graph into ``ax`` (3-D axes for D=3); returns the number of edges drawn.

    Args:
      positions: [M, D] node positions; node_mask [M] bool; adjacency [M, M] bool (symmetric:
        an edge is drawn once).
      points: optional [N, D] points drawn light behind the graph (already masked).
      contacts: optional [C, D] contact nodes (red triangles); contact_edges [C, M] bool.
      node_colors: optional [M, 3] RGB in [0, 1] per node (default: one dark colour).
      image, image_extent: optional background image of a 2-D graph and its
        ``(left, right, bottom, top)`` in pixels (matplotlib's ``imshow`` extent).
      contact_color, contact_edge_width: the contact nodes' and edges' colour and the edges'
        width (over a real frame the pusher itself may be red).
    """
    dim = positions.shape[-1]
    flat = {} if dim == 2 else {"depthshade": False}
    if image is not None:
        ax.imshow(image, extent=image_extent)
    if points is not None and len(points):
        ax.scatter(*points.T, s=3, c=POINT_COLOR, alpha=0.35, linewidths=0)
    i, j = np.nonzero(np.triu(adjacency & node_mask[:, None] & node_mask[None, :], 1))
    _add_lines(ax, np.stack([positions[i], positions[j]], 1), edge_color, edge_width, edge_alpha)
    colors = NODE_COLOR if node_colors is None else np.asarray(node_colors)[node_mask]
    outline = {} if node_colors is None else {"edgecolors": "black", "linewidths": 0.3}
    ax.scatter(*positions[node_mask].T, s=node_size, c=colors, **outline, **flat)
    if contacts is not None:
        if contact_edges is not None:
            ci, ni = np.nonzero(contact_edges & node_mask[None, :])
            segments = np.stack([contacts[ci], positions[ni]], 1)
            _add_lines(ax, segments, contact_color, contact_edge_width, 0.7)
        ax.scatter(*contacts.T, s=40, c=contact_color, marker="^", **flat)
    return len(i)


def plot_graph_sequence(
    path,
    positions,
    node_mask,
    adjacency,
    frame_ids,
    points=None,
    points_mask=None,
    title=None,
    max_points: int = 4000,
    contacts=None,
    contact_edges=None,
    view: tuple[float, float] = (35.0, -60.0),
) -> str:
    """Save a PNG with one panel per frame in ``frame_ids``; returns ``path``.

    Args:
      path: output PNG file (parent folders are created).
      positions: [T, M, D] node positions (D = 2 or 3).
      node_mask: [T, M] bool. adjacency: [T, M, M] bool.
      frame_ids: indices into T of the frames to draw (a panel each, left to right).
      points: optional [T, N, D] point clouds drawn behind the graphs; points_mask [T, N] bool.
      title: optional figure title. max_points: points drawn per panel (a fixed subsample).
      contacts: optional [T, C, D] contact (fingertip) nodes (Figure 4.6).
      contact_edges: optional [T, C, M] bool, directed contact edges fingertip -> object node.
      view: (elevation, azimuth) of the 3-D panels in degrees (:data:`THESIS_VIEW`: the
        thesis').
    """
    from matplotlib.figure import Figure

    positions = np.asarray(positions, np.float64)
    node_mask = np.asarray(node_mask, bool)
    adjacency = np.asarray(adjacency, bool)
    if positions.ndim != 3 or positions.shape[-1] not in (2, 3):
        raise ValueError(f"positions must be [T,M,D] with D in (2, 3), got shape {positions.shape}")
    t_len, m, dim = positions.shape
    if node_mask.shape != (t_len, m) or adjacency.shape != (t_len, m, m):
        raise ValueError(
            f"node_mask must be {(t_len, m)} and adjacency {(t_len, m, m)}, got "
            f"{node_mask.shape} and {adjacency.shape}"
        )
    frame_ids = [int(f) for f in np.atleast_1d(frame_ids)]
    if not frame_ids or any(not 0 <= f < t_len for f in frame_ids):
        raise ValueError(f"frame_ids must be indices in [0, {t_len}), got {frame_ids}")
    if points is not None:
        points = np.asarray(points, np.float64)
        if points.ndim != 3 or points.shape[0] != t_len or points.shape[-1] != dim:
            raise ValueError(f"points must be [T,N,{dim}] with T={t_len}, got shape {points.shape}")
        points_mask = (
            np.ones(points.shape[:2], bool)
            if points_mask is None
            else _check("points_mask", np.asarray(points_mask, bool), points.shape[:2])
        )
    if contacts is not None:
        contacts = np.asarray(contacts, np.float64)
        if contacts.ndim != 3 or contacts.shape[0] != t_len or contacts.shape[-1] != dim:
            raise ValueError(
                f"contacts must be [T,C,{dim}] with T={t_len}, got shape {contacts.shape}"
            )
        if contact_edges is not None:
            contact_edges = _check(
                "contact_edges", np.asarray(contact_edges, bool), (t_len, contacts.shape[1], m)
            )
    elif contact_edges is not None:
        raise ValueError("contact_edges needs contacts (the fingertip nodes they start from)")

    def shown_points(f: int) -> np.ndarray:
        return points[f][points_mask[f] & np.all(np.isfinite(points[f]), -1)]

    # common limits over the drawn frames, equal scale on every axis
    chunks = [positions[f][node_mask[f]] for f in frame_ids]
    if points is not None:
        chunks += [shown_points(f) for f in frame_ids]
    if contacts is not None:
        chunks += [contacts[f][np.all(np.isfinite(contacts[f]), -1)] for f in frame_ids]
    allp = np.concatenate([c for c in chunks if len(c)] or [np.zeros((1, dim))])
    centre = 0.5 * (allp.min(0) + allp.max(0))
    half = 0.55 * max(float(np.max(allp.max(0) - allp.min(0))), 1e-9)

    n = len(frame_ids)
    fig = Figure(figsize=(3.6 * n, 3.8))
    rng = np.random.default_rng(0)  # the same subsample of points on every call
    for k, f in enumerate(frame_ids):
        ax = fig.add_subplot(1, n, k + 1, projection="3d" if dim == 3 else None)
        pts = None
        if points is not None:
            pts = shown_points(f)
            if len(pts) > max_points:
                pts = pts[rng.choice(len(pts), max_points, replace=False)]
        edges = plot_graph_frame(
            ax,
            positions[f],
            node_mask[f],
            adjacency[f],
            points=pts,
            contacts=None if contacts is None else contacts[f],
            contact_edges=None if contact_edges is None else contact_edges[f],
        )
        for axis, c in zip("xyz"[:dim], centre):
            getattr(ax, f"set_{axis}lim")(c - half, c + half)
        if dim == 3:
            ax.set_box_aspect((1, 1, 1))
            ax.view_init(elev=view[0], azim=view[1])
            ax.set_xlabel("x (m)", fontsize=7)
            ax.set_ylabel("y (m)", fontsize=7)
            ax.set_zlabel("z (m)", fontsize=7)
        else:
            ax.set_aspect("equal")
            ax.invert_yaxis()
            ax.set_xlabel("u (px)", fontsize=7)
            ax.set_ylabel("v (px)", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.set_title(f"frame {f}: {int(node_mask[f].sum())} nodes, {edges} edges", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    folder = os.path.dirname(os.fspath(path))
    if folder:
        os.makedirs(folder, exist_ok=True)
    # written beside the target and moved into place: a crash never leaves half a PNG
    tmp = os.path.join(folder, f".{os.path.basename(os.fspath(path))}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    return os.fspath(path)

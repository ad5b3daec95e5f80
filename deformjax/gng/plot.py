"""``plot_graph_sequence``: a row of panels, one per chosen frame, of GNG graphs over their points
(PNG).

3-D graphs (D=3) are drawn on 3-D axes with equal scale, 2-D graphs (D=2, image pixels) on flat
axes with y pointing down like an image. Points are light and small, nodes dark, edges thin
lines, as in the thesis' Figures 3.10-3.12. Uses matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import os

import numpy as np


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
) -> str:
    """Save a PNG with one panel per frame in ``frame_ids``; returns ``path``.

    Args:
      path: output PNG file (parent folders are created).
      positions: [T, M, D] node positions (D = 2 or 3).
      node_mask: [T, M] bool. adjacency: [T, M, M] bool.
      frame_ids: indices into T of the frames to draw (a panel each, left to right).
      points: optional [T, N, D] point clouds drawn behind the graphs; points_mask [T, N] bool.
      title: optional figure title. max_points: points drawn per panel (a fixed subsample).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    positions = np.asarray(positions, np.float64)
    node_mask = np.asarray(node_mask, bool)
    adjacency = np.asarray(adjacency, bool)
    if positions.ndim != 3 or positions.shape[-1] not in (2, 3):
        raise ValueError(f"positions must be [T,M,D] with D in (2, 3), got shape {positions.shape}")
    t_len, m = positions.shape[:2]
    if node_mask.shape != (t_len, m) or adjacency.shape != (t_len, m, m):
        raise ValueError(
            f"node_mask must be {(t_len, m)} and adjacency {(t_len, m, m)}, got "
            f"{node_mask.shape} and {adjacency.shape}"
        )
    frame_ids = [int(f) for f in np.atleast_1d(frame_ids)]
    if not frame_ids or any(not 0 <= f < t_len for f in frame_ids):
        raise ValueError(f"frame_ids must be indices in [0, {t_len}), got {frame_ids}")
    dim = positions.shape[-1]
    if points is not None:
        points = np.asarray(points, np.float64)
        if points.ndim != 3 or points.shape[0] != t_len or points.shape[-1] != dim:
            raise ValueError(f"points must be [T,N,{dim}] with T={t_len}, got shape {points.shape}")
        points_mask = (
            np.ones(points.shape[:2], bool)
            if points_mask is None
            else np.asarray(points_mask, bool)
        )
        if points_mask.shape != points.shape[:2]:
            raise ValueError(f"points_mask must be {points.shape[:2]}, got {points_mask.shape}")

    # common limits over the drawn frames, equal scale on every axis
    chunks = [positions[f][node_mask[f]] for f in frame_ids]
    if points is not None:
        chunks += [
            points[f][points_mask[f] & np.all(np.isfinite(points[f]), -1)] for f in frame_ids
        ]
    allp = np.concatenate([c for c in chunks if len(c)] or [np.zeros((1, dim))])
    centre = 0.5 * (allp.min(0) + allp.max(0))
    half = 0.55 * max(float(np.max(allp.max(0) - allp.min(0))), 1e-9)

    n = len(frame_ids)
    fig = plt.figure(figsize=(3.6 * n, 3.8))
    rng = np.random.default_rng(0)
    for k, f in enumerate(frame_ids):
        ax = fig.add_subplot(1, n, k + 1, projection="3d" if dim == 3 else None)
        if points is not None:
            pts = points[f][points_mask[f] & np.all(np.isfinite(points[f]), -1)]
            if len(pts) > max_points:
                pts = pts[rng.choice(len(pts), max_points, replace=False)]
            ax.scatter(*pts.T, s=3, c="#fd8d3c", alpha=0.35, linewidths=0)
        active = node_mask[f]
        i, j = np.nonzero(np.triu(adjacency[f] & active[:, None] & active[None, :], 1))
        for a, b in zip(i, j):
            ax.plot(*np.stack([positions[f, a], positions[f, b]]).T, c="#08306b", lw=0.7)
        ax.scatter(
            *positions[f][active].T, s=9, c="#08306b", depthshade=False
        ) if dim == 3 else ax.scatter(*positions[f][active].T, s=9, c="#08306b")
        for axis, c in zip("xyz"[:dim], centre):
            getattr(ax, f"set_{axis}lim")(c - half, c + half)
        if dim == 3:
            ax.set_box_aspect((1, 1, 1))
            ax.view_init(elev=35, azim=-60)
            ax.set_xlabel("x (m)", fontsize=7)
            ax.set_ylabel("y (m)", fontsize=7)
            ax.set_zlabel("z (m)", fontsize=7)
        else:
            ax.set_aspect("equal")
            ax.invert_yaxis()
            ax.set_xlabel("u (px)", fontsize=7)
            ax.set_ylabel("v (px)", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.set_title(f"frame {f}: {int(active.sum())} nodes, {len(i)} edges", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    folder = os.path.dirname(os.fspath(path))
    if folder:
        os.makedirs(folder, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return os.fspath(path)

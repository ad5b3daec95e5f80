"""Overlays for the 2-D path: a graph drawn onto its color frame, and a strip of a few frames.

:func:`draw_graph` draws the GNG edges (lines) and nodes (dots) of one frame onto a copy of the
image, pixel coordinates (u right, v down); :func:`save_strip` writes frames side by side as a PNG,
each labelled with its frame index.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import cv2
import numpy as np


def draw_graph(
    rgb: np.ndarray,
    positions: np.ndarray,
    node_mask: np.ndarray,
    adjacency: np.ndarray,
    mask: np.ndarray | None = None,
    node_color=(0, 0, 0),
    edge_color=(255, 255, 0),
) -> np.ndarray:
    """``rgb`` with the graph (``positions [M,2]`` px, ``node_mask [M]``, ``adjacency [M,M]``) and,
    when given, the outline of the object ``mask``."""
    img = np.ascontiguousarray(np.asarray(rgb, np.uint8).copy())
    if mask is not None:
        contours, _ = cv2.findContours(
            np.asarray(mask, np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
        )
        cv2.drawContours(img, contours, -1, (0, 255, 255), 1)
    pos = np.asarray(positions, np.float64)
    on = np.asarray(node_mask, bool)
    adj = np.asarray(adjacency, bool) & on[:, None] & on[None, :]
    for i, j in zip(*np.nonzero(np.triu(adj, 1))):
        cv2.line(
            img,
            tuple(np.round(pos[i]).astype(int)),
            tuple(np.round(pos[j]).astype(int)),
            edge_color,
            1,
            cv2.LINE_AA,
        )
    for i in np.flatnonzero(on):
        cv2.circle(img, tuple(np.round(pos[i]).astype(int)), 2, node_color, -1, cv2.LINE_AA)
    return img


def save_strip(
    path: str | os.PathLike, images: Sequence[np.ndarray], labels: Sequence[str] = ()
) -> None:
    """Write RGB ``images`` (same height) side by side as one PNG, with optional labels."""
    tiles = []
    for k, img in enumerate(images):
        img = np.ascontiguousarray(img.copy())
        if k < len(labels):
            cv2.putText(
                img,
                str(labels[k]),
                (8, 22),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.6,
                (255, 255, 255),
                2,
                cv2.LINE_AA,
            )
        tiles.append(img)
    strip = np.concatenate(tiles, axis=1)
    if not cv2.imwrite(os.fspath(path), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR)):
        raise ValueError(f"cannot write the overlay strip {os.fspath(path)!r}")

"""A stable colour per GNG node slot, shared by the Rerun recording and the overlay video.

Slot ``i`` gets hue ``frac(i * phi)`` (phi the golden ratio conjugate): consecutive ids land far
apart on the colour wheel and a slot's colour does not depend on how many slots the graph has,
so the same node has the same colour in every frame, every output and every capacity M. A node
that stays on its material therefore keeps one colour on one patch of the object; a node that
slides shows as a colour wandering over the surface.
"""

from __future__ import annotations

import numpy as np

_PHI = 0.6180339887498949


def slot_colors(ids) -> np.ndarray:
    """``[len(ids), 3] uint8`` RGB of the slot ids ``ids`` (an int array, or ``M`` for 0..M-1)."""
    ids = np.arange(ids) if np.ndim(ids) == 0 else np.asarray(ids)
    hue = (ids.astype(np.float64) * _PHI) % 1.0
    # two brightness levels alternate so neighbouring hues on the wheel still differ
    sat = np.where(ids % 2 == 0, 0.85, 0.65)
    val = np.where(ids % 3 == 0, 1.0, 0.85)
    h6 = hue * 6.0
    k = np.floor(h6).astype(int) % 6
    f = h6 - np.floor(h6)
    p, q, t = val * (1 - sat), val * (1 - sat * f), val * (1 - sat * (1 - f))
    table = np.stack(
        [
            np.stack([val, t, p], -1),
            np.stack([q, val, p], -1),
            np.stack([p, val, t], -1),
            np.stack([p, q, val], -1),
            np.stack([t, p, val], -1),
            np.stack([val, p, q], -1),
        ]
    )
    rgb = np.take_along_axis(table, k[None, :, None], axis=0)[0]
    return np.round(rgb * 255).astype(np.uint8)

"""Gap filling of fingertip poses (thesis Section 4.3.1: "a linear interpolation is applied with
the available data in order to fill in the missing values of the position while maintaining the
last available orientation estimation").

:func:`fill_gaps` takes poses ``[T,F,7]`` (position + quaternion w,x,y,z) and ``valid [T,F]``:

* position: linear interpolation in time between the seen frames; before the first and after the
  last seen frame the nearest seen position is held (``np.interp``'s ends);
* orientation: the last seen one; before the first seen frame, the first seen one (the thesis says
  nothing about leading gaps; holding is the only choice that uses no invented data).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def fill_gaps(
    poses: np.ndarray,
    valid: np.ndarray,
    names: Sequence[str] | None = None,
    on_missing: str = "raise",
) -> np.ndarray:
    """Filled copy of ``poses [T,F,7]`` (see module docstring). A column ``f`` with no valid frame
    raises ``ValueError`` naming ``names[f]`` (``on_missing="raise"``) or becomes position 0 with
    the identity quaternion (1, 0, 0, 0) (``on_missing="zeros"``)."""
    poses = np.array(poses, np.float64)
    valid = np.asarray(valid, bool)
    if poses.ndim != 3 or poses.shape[2] != 7 or valid.shape != poses.shape[:2]:
        raise ValueError(
            f"poses must be [T,F,7] with valid [T,F], got {poses.shape} and {valid.shape}"
        )
    if on_missing not in ("raise", "zeros"):
        raise ValueError(f"on_missing must be 'raise' or 'zeros', got {on_missing!r}")
    T, F, _ = poses.shape
    names = list(names) if names is not None else [f"finger {f + 1}" for f in range(F)]
    t = np.arange(T)
    for f in range(F):
        seen = np.flatnonzero(valid[:, f])
        if seen.size == 0:
            if on_missing == "raise":
                raise ValueError(
                    f"{names[f]} was never detected in {T} frames: check that its marker is in "
                    "view and that the dictionary, border bits and marker ids match the printed "
                    "markers (or allow missing fingers, which writes zeros with valid=False)"
                )
            poses[:, f] = 0.0
            poses[:, f, 3] = 1.0  # identity orientation: a valid quaternion, never NaN downstream
            continue
        for k in range(3):
            poses[:, f, k] = np.interp(t, seen, poses[seen, f, k])
        # Index of the last seen frame at or before t (the first seen frame before it).
        last = np.maximum.accumulate(np.where(valid[:, f], t, -1))
        last = np.where(last < 0, seen[0], last)
        poses[:, f, 3:] = poses[last, f, 3:]
    return poses

"""Track files: the hand-off between tracking (``deformjax track``) and dynamics.

One ``.npz`` per trajectory (npz: plain NumPy, no extra dependency, readable anywhere; the
arrays are small once frames are reduced to graphs). Keys, all in the camera frame, SI units:

=================  ==============  ====================================================
key                shape / dtype   meaning
=================  ==============  ====================================================
``positions``      [T,M,D] f32     node positions (m for D=3, pixels for D=2)
``node_mask``      [T,M] bool      which of the M fixed slots hold a node
``adjacency``      [T,M,M] bool    GNG edges (symmetric, no self loops)
``qe``             [T] f32         quantization error (Eq. 3.1) of each frame's graph
``iterations``     [T] i32         ADAPTATION iterations spent on each frame
``fingertips``     [T,3,7] f32     fingertip marker poses: position + quaternion (w,x,y,z)
``fingertip_valid``[T,3] bool      where the marker was actually observed (else filled)
``dt``             () f64          frame period in seconds
``method``         () str          "gng", "cgng" or "bcgng"
=================  ==============  ====================================================

Extra keys (ground truth, per-frame diagnostics) are kept in ``extra`` and round-trip unchanged.
"""

from __future__ import annotations

import dataclasses
import os
import zipfile
from typing import Any

import numpy as np

from deformjax.npzfile import save_npz_atomic

_REQUIRED = (
    "positions",
    "node_mask",
    "adjacency",
    "qe",
    "iterations",
    "fingertips",
    "fingertip_valid",
    "dt",
    "method",
)


@dataclasses.dataclass
class Tracks:
    """The graphs of one tracked trajectory plus the fingertip poses (see the module docstring)."""

    positions: np.ndarray
    node_mask: np.ndarray
    adjacency: np.ndarray
    qe: np.ndarray
    iterations: np.ndarray
    fingertips: np.ndarray
    fingertip_valid: np.ndarray
    dt: float
    method: str
    extra: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        self.positions = np.asarray(self.positions, np.float32)
        if self.positions.ndim != 3:
            raise ValueError(f"positions must be [T,M,D], got shape {self.positions.shape}")
        T, M, _ = self.positions.shape
        checks = {
            "node_mask": (T, M),
            "adjacency": (T, M, M),
            "qe": (T,),
            "iterations": (T,),
            "fingertips": (T, 3, 7),
            "fingertip_valid": (T, 3),
        }
        for name, shape in checks.items():
            value = np.asarray(getattr(self, name))
            if value.shape != shape:
                raise ValueError(
                    f"{name} must have shape {shape} for positions {self.positions.shape}, "
                    f"got {value.shape}"
                )
        self.node_mask = np.asarray(self.node_mask, bool)
        self.adjacency = np.asarray(self.adjacency, bool)
        self.qe = np.asarray(self.qe, np.float32)
        self.iterations = np.asarray(self.iterations, np.int32)
        self.fingertips = np.asarray(self.fingertips, np.float32)
        self.fingertip_valid = np.asarray(self.fingertip_valid, bool)
        self.dt = float(self.dt)
        self.method = str(self.method)

    @property
    def num_frames(self) -> int:
        return self.positions.shape[0]


def save_tracks(path: str | os.PathLike, tracks: Tracks) -> None:
    """Write ``tracks`` to ``path`` (``.npz``, compressed), atomically: a crash never leaves a
    half-written file under the final name."""
    path = os.fspath(path)
    arrays: dict[str, Any] = {k: getattr(tracks, k) for k in _REQUIRED}
    arrays["dt"] = np.float64(tracks.dt)
    arrays["method"] = np.array(tracks.method)
    clash = set(tracks.extra) & set(arrays)
    if clash:
        raise ValueError(f"extra keys {sorted(clash)} clash with the required track keys")
    arrays.update({f"extra__{k}": np.asarray(v) for k, v in tracks.extra.items()})
    save_npz_atomic(path, **arrays)


def load_tracks(path: str | os.PathLike) -> Tracks:
    """Read a track file written by :func:`save_tracks`; a missing, corrupt or incomplete file
    raises ``ValueError`` naming the file and what is wrong."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"track file {path!r} does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            contents = {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
        raise ValueError(
            f"track file {path!r} is not a readable .npz ({err}); rebuild it with `deformjax track`"
        ) from err
    missing = [k for k in _REQUIRED if k not in contents]
    if missing:
        raise ValueError(f"track file {path!r} lacks the keys {missing} (has {sorted(contents)})")
    extra = {k[len("extra__") :]: v for k, v in contents.items() if k.startswith("extra__")}
    return Tracks(**{k: contents[k] for k in _REQUIRED}, extra=extra)

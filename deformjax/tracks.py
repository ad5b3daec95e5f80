"""Track files: the hand-off between tracking (``deformjax track``, ``track-video``) and dynamics.

One ``.npz`` per trajectory (npz: plain NumPy, no extra dependency, readable anywhere; the
arrays are small once frames are reduced to graphs). Keys, all in one frame and one unit:

====================  ==============  ====================================================
key                   shape / dtype   meaning
====================  ==============  ====================================================
``positions``         [T,M,D] f32     node positions (D = 3: camera frame; D = 2: image)
``node_mask``         [T,M] bool      which of the M fixed slots hold a node
``adjacency``         [T,M,M] bool    GNG edges (symmetric, no self loops)
``qe``                [T] f32         quantization error (Eq. 3.1) of each frame's graph
``iterations``        [T] i32         ADAPTATION iterations spent on each frame
``fingertips``        [T,C,7] f32     C contact nodes: marker poses, position + quaternion
                      or [T,C,2]      (w,x,y,z), for D = 3; or, for D = 2, contact points
                                      (the pusher's centre, in the positions' units)
``fingertip_valid``   [T,C] bool      where the contact node was actually observed (else filled)
``dt``                () f64          frame period in seconds
``method``            () str          "gng", "cgng" or "bcgng"
``units``             () str          "m" or "px": the unit of positions, fingertip positions
                                      and contact_radius
``contact_radius``    () f64          optional: the contact region's radius in ``units``
                                      (required to build a dataset from a "px" file)
====================  ==============  ====================================================

Files written before ``units`` existed load unchanged: a D = 3 file is in metres; a D = 2 file
is read in the unit its ``extra__units`` names (``track-video`` wrote "pixels"). A D = 2 file with
neither loads with ``units=None`` (a viewer can still draw it over its image) but is refused by
everything that computes with lengths (``build-dataset``, ``rollout``: its unit cannot be guessed,
and mixing pixels with metres would be silent).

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
UNITS = ("m", "px")
IMAGE_WIDTH_KEY, IMAGE_HEIGHT_KEY = "image_width_px", "image_height_px"
"""The ``extra`` keys of a 2-D pixel track holding the size (px) of the frames it was tracked on
(``deformjax track-video`` writes them): scalars, so :meth:`Tracks.frames` keeps them whole
whatever the number of frames."""
_LEGACY_UNITS = {"m": "m", "metres": "m", "meters": "m", "px": "px", "pixels": "px"}


@dataclasses.dataclass
class Tracks:
    """The graphs of one tracked trajectory plus its contact nodes (see the module docstring).

    units: ``"m"`` or ``"px"``; ``None`` reads an older in-memory track: metres for D = 3, the
    unit named by ``extra["units"]`` for D = 2 (moved out of ``extra``), else unknown (``None``:
    such a track cannot build a dataset). contact_radius: optional, in ``units``.
    """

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
    units: str | None = None
    contact_radius: float | None = None

    def __post_init__(self):
        self.positions = np.asarray(self.positions, np.float32)
        if self.positions.ndim != 3:
            raise ValueError(f"positions must be [T,M,D], got shape {self.positions.shape}")
        T, M, D = self.positions.shape
        tips = np.asarray(self.fingertips)
        if tips.ndim != 3 or tips.shape[0] != T or tips.shape[2] not in {7, D}:
            raise ValueError(
                f"fingertips must have shape (T, C, 7) (poses) or (T, C, {D}) (contact points) "
                f"for positions {self.positions.shape}, got {tips.shape}"
            )
        C = tips.shape[1]
        checks = {
            "node_mask": (T, M),
            "adjacency": (T, M, M),
            "qe": (T,),
            "iterations": (T,),
            "fingertip_valid": (T, C),
        }
        for name, shape in checks.items():
            value = np.asarray(getattr(self, name))
            if value.shape != shape:
                raise ValueError(
                    f"{name} must have shape {shape} for positions {self.positions.shape} and "
                    f"fingertips {tips.shape}, got {value.shape}"
                )
        self.node_mask = np.asarray(self.node_mask, bool)
        self.adjacency = np.asarray(self.adjacency, bool)
        self.qe = np.asarray(self.qe, np.float32)
        self.iterations = np.asarray(self.iterations, np.int32)
        self.fingertips = np.asarray(self.fingertips, np.float32)
        self.fingertip_valid = np.asarray(self.fingertip_valid, bool)
        self.dt = float(self.dt)
        self.method = str(self.method)
        self.extra = dict(self.extra)
        if "units" in self.extra:  # where the unit was written before the key existed
            legacy = str(self.extra.pop("units"))
            if _LEGACY_UNITS.get(legacy, legacy) not in UNITS:
                raise ValueError(f"extra['units'] is {legacy!r}; the units are one of {UNITS}")
            if self.units is not None and self.units != _LEGACY_UNITS[legacy]:
                raise ValueError(f"units={self.units!r} but extra['units'] says {legacy!r}")
            self.units = _LEGACY_UNITS[legacy]
        if self.units is None and D == 3:
            self.units = "m"
        if self.units is not None:
            self.units = str(self.units)
            if self.units not in UNITS:
                raise ValueError(f"units must be one of {UNITS}, got {self.units!r}")
        if self.contact_radius is not None:
            r = float(self.contact_radius)
            if not np.isfinite(r) or r <= 0:
                raise ValueError(f"contact_radius must be a positive length in units, got {r}")
            self.contact_radius = r

    @property
    def num_frames(self) -> int:
        return self.positions.shape[0]

    @property
    def dim(self) -> int:
        """The point dimension D."""
        return self.positions.shape[2]

    @property
    def num_contact(self) -> int:
        """C, the contact nodes (fingertips or pusher points)."""
        return self.fingertips.shape[1]

    def frames(self, cut: slice, keep_extra: bool = False) -> Tracks:
        """The track at the frames ``cut`` selects (``slice(lo, hi, step)``), its ``dt`` times
        the step. The ``extra`` entries are left out unless ``keep_extra``: then an entry whose
        first axis has one row per frame is cut with the track, any other is kept whole (a
        scalar such as ``qe_max``, a name list such as ``joint_names``)."""
        step = cut.step or 1
        if step < 1:
            raise ValueError(f"Tracks.frames: the step must be >= 1, got {step}")
        T = self.num_frames
        extra = {}
        if keep_extra:
            extra = {
                k: (np.asarray(v)[cut] if np.ndim(v) and len(v) == T else v)
                for k, v in self.extra.items()
            }
        return Tracks(
            positions=self.positions[cut],
            node_mask=self.node_mask[cut],
            adjacency=self.adjacency[cut],
            qe=self.qe[cut],
            iterations=self.iterations[cut],
            fingertips=self.fingertips[cut],
            fingertip_valid=self.fingertip_valid[cut],
            dt=self.dt * step,
            method=self.method,
            units=self.units,
            contact_radius=self.contact_radius,
            extra=extra,
        )


def save_tracks(path: str | os.PathLike, tracks: Tracks) -> None:
    """Write ``tracks`` to ``path`` (``.npz``, compressed), atomically: a crash never leaves a
    half-written file under the final name."""
    path = os.fspath(path)
    arrays: dict[str, Any] = {k: getattr(tracks, k) for k in _REQUIRED}
    arrays["dt"] = np.float64(tracks.dt)
    arrays["method"] = np.array(tracks.method)
    if tracks.units is not None:
        arrays["units"] = np.array(tracks.units)
    if tracks.contact_radius is not None:
        arrays["contact_radius"] = np.float64(tracks.contact_radius)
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
    if missing and {"meta_json", "nodes", "targets"} <= contents.keys():
        raise ValueError(
            f"{path!r} is a graph dataset (written by `deformjax build-dataset`, read by "
            f"`deformjax train` and `deformjax rollout --dataset`), not a track file (`deformjax "
            f"track`)"
        )
    if missing and {"particles", "format_version"} <= contents.keys():
        raise ValueError(
            f"{path!r} is a synthetic trajectory (written by `deformjax simulate`), not a track "
            f"file: track it first with `deformjax track {path}`"
        )
    if missing:
        raise ValueError(f"track file {path!r} lacks the keys {missing} (has {sorted(contents)})")
    extra = {k[len("extra__") :]: v for k, v in contents.items() if k.startswith("extra__")}
    units = str(contents["units"]) if "units" in contents else None
    radius = float(contents["contact_radius"]) if "contact_radius" in contents else None
    try:
        tracks = Tracks(
            **{k: contents[k] for k in _REQUIRED}, extra=extra, units=units, contact_radius=radius
        )
    except ValueError as err:
        raise ValueError(f"track file {path!r}: {err}") from None
    return tracks

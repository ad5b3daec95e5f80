"""Trajectory files: one compressed ``.npz`` per trajectory (``save_trajectory`` /
``load_trajectory``).

Why npz: a trajectory is a handful of fixed-shape arrays written once and read whole by the
next stage; ``np.savez_compressed`` does that with NumPy alone (no extra dependency), one
self-contained file per trajectory that copies, lists and deletes like any file, and
``np.load`` opens it lazily (one array at a time). Chunked, appendable storage (zarr) would
only pay off for frame-level random access into huge image stacks, and the pipeline gets those
from :func:`deformjax.sim.stream` without writing frames at all.

Contents (format version 1). Always: ``particles [T, P, 3]`` f32, ``fingertips [T, 3, 7]`` f32,
``contact [T, 3]`` bool, ``joints [T, 4]`` f32, ``frame_ids [T]``, ``intrinsics [3, 3]``,
``dt``, ``depth_scale``, ``object_name``, ``seed``, ``meta_json`` (scene metadata as JSON),
``cloud [T, N, 3]`` (stored as int16 in 0.02 mm units, exact to 0.01 mm; loaded as f32 metres)
+ ``cloud_mask [T, N]``, ``object_mask`` (bit-packed ``[T, H, W]`` bool), and
``preview_ids [K]`` + ``preview_rgb [K, H, W, 3]`` + ``preview_depth [K, H, W]`` (a few frames).
With ``images=True`` also every frame: ``rgb [T, H, W, 3]`` u8, ``depth [T, H, W]`` u16.
Raw frames are ~1.8 MB each, so they are off by default.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from deformjax.npzfile import save_npz_atomic
from deformjax.sim.world import Trajectory, concatenate

FORMAT_VERSION = 1
CLOUD_UNIT_M = 2e-5
N_PREVIEW = 5


def preview_ids(frames: int, previews: int = N_PREVIEW) -> np.ndarray:
    """The frame indices kept as preview frames: ``previews`` evenly spaced, first and last
    included."""
    return np.unique(np.linspace(0, frames - 1, min(previews, frames)).round().astype(int))


def record(
    chunks: Iterable[Trajectory],
    frames: int,
    images: bool = False,
    previews: int = N_PREVIEW,
    on_chunk: Callable[[int], None] | None = None,
) -> Trajectory:
    """Gather :func:`deformjax.sim.stream` chunks into what :func:`save_trajectory` stores.

    Without ``images`` only the preview frames' RGB-D survive (in ``meta``), so memory stays at
    ground truth + clouds + masks, never 800 raw frames. ``on_chunk(n)`` is called per chunk
    (progress bars).
    """
    keep = preview_ids(frames, previews)
    kept, out = [], []
    for c in chunks:
        if c.rgb is not None and not images:
            sel = np.isin(c.frame_ids, keep)
            kept.append((c.frame_ids[sel], c.rgb[sel], c.depth[sel]))
            c = dataclasses.replace(c, rgb=None, depth=None)
        out.append(c)
        if on_chunk is not None:
            on_chunk(len(c))
    traj = concatenate(out)
    if kept:
        traj.meta = dict(
            traj.meta,
            preview_ids=np.concatenate([k[0] for k in kept]),
            preview_rgb=np.concatenate([k[1] for k in kept]),
            preview_depth=np.concatenate([k[2] for k in kept]),
        )
    return traj


def save_trajectory(
    path, traj: Trajectory, images: bool = False, previews: int = N_PREVIEW
) -> Path:
    """Write ``traj`` to ``path`` (``.npz`` appended if missing); returns the path written."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    if images and (traj.rgb is None or traj.depth is None):
        raise ValueError(
            "save_trajectory(images=True) needs a rendered trajectory "
            "(simulate(..., render=True)); this one has no rgb/depth"
        )
    t = len(traj)
    arrays = dict(
        format_version=np.int32(FORMAT_VERSION),
        object_name=np.str_(traj.object_name),
        seed=np.int64(traj.seed),
        dt=np.float64(traj.dt),
        depth_scale=np.float64(traj.depth_scale),
        intrinsics=np.asarray(traj.intrinsics, np.float64),
        particles=np.asarray(traj.particles, np.float32),
        fingertips=np.asarray(traj.fingertips, np.float32),
        contact=np.asarray(traj.contact, bool),
        joints=np.asarray(traj.joints, np.float32),
        frame_ids=np.asarray(traj.frame_ids, np.int32),
        meta_json=np.str_(
            json.dumps({k: v for k, v in traj.meta.items() if not k.startswith("preview_")})
        ),
    )
    if traj.cloud is not None:
        arrays["cloud"] = np.round(np.asarray(traj.cloud) / CLOUD_UNIT_M).astype(np.int16)
        arrays["cloud_mask"] = np.asarray(traj.cloud_mask, bool)
    if traj.object_mask is not None:
        m = np.asarray(traj.object_mask, bool)
        arrays["object_mask_bits"] = np.packbits(m.reshape(t, -1), axis=1)
        arrays["object_mask_shape"] = np.asarray(m.shape, np.int64)
    if traj.rgb is not None and previews > 0:
        ids = preview_ids(t, previews)
        arrays.update(preview_ids=ids, preview_rgb=traj.rgb[ids], preview_depth=traj.depth[ids])
    elif "preview_rgb" in traj.meta:
        arrays.update(
            preview_ids=np.asarray(traj.meta["preview_ids"]),
            preview_rgb=np.asarray(traj.meta["preview_rgb"]),
            preview_depth=np.asarray(traj.meta["preview_depth"]),
        )
    if images:
        arrays.update(rgb=np.asarray(traj.rgb, np.uint8), depth=np.asarray(traj.depth, np.uint16))
    path.parent.mkdir(parents=True, exist_ok=True)
    save_npz_atomic(path, **arrays)
    return path


def load_trajectory(path) -> Trajectory:
    """Read a file written by :func:`save_trajectory` back into a :class:`Trajectory`.

    Preview frames come back in ``meta["preview_ids"]``, ``meta["preview_rgb"]`` and
    ``meta["preview_depth"]``; ``rgb``/``depth`` are ``None`` unless the file holds every frame.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"trajectory file {path} does not exist (write it with "
            f"`deformjax simulate --out DIR` or sim.save_trajectory)"
        )
    with np.load(path, allow_pickle=False) as z:
        if "particles" not in z.files or "format_version" not in z.files:
            raise ValueError(
                f"{path} is not a deformjax trajectory file (no 'particles'/'format_version')"
            )
        if int(z["format_version"]) > FORMAT_VERSION:
            raise ValueError(
                f"{path} has format version {int(z['format_version'])}; this deformjax "
                f"reads up to {FORMAT_VERSION}: upgrade deformjax"
            )
        meta = json.loads(str(z["meta_json"]))
        mask = None
        if "object_mask_bits" in z.files:
            shape = tuple(int(s) for s in z["object_mask_shape"])
            n = int(np.prod(shape[1:]))
            mask = np.unpackbits(z["object_mask_bits"], axis=1, count=n).astype(bool).reshape(shape)
        if "preview_ids" in z.files:
            meta.update(
                preview_ids=z["preview_ids"],
                preview_rgb=z["preview_rgb"],
                preview_depth=z["preview_depth"],
            )
        cloud = (
            z["cloud"].astype(np.float32) * np.float32(CLOUD_UNIT_M) if "cloud" in z.files else None
        )
        return Trajectory(
            object_name=str(z["object_name"]),
            seed=int(z["seed"]),
            dt=float(z["dt"]),
            depth_scale=float(z["depth_scale"]),
            intrinsics=z["intrinsics"],
            particles=z["particles"],
            fingertips=z["fingertips"],
            contact=z["contact"],
            joints=z["joints"],
            frame_ids=z["frame_ids"],
            cloud=cloud,
            cloud_mask=z["cloud_mask"] if "cloud_mask" in z.files else None,
            object_mask=mask,
            rgb=z["rgb"] if "rgb" in z.files else None,
            depth=z["depth"] if "depth" in z.files else None,
            meta=meta,
        )

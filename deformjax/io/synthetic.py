"""The synthetic world's trajectory files as recordings.

:func:`load_synthetic` is :func:`deformjax.sim.store.load_trajectory` (the simulation engineer's
reader, re-exported). :func:`read_synthetic` wraps a loaded trajectory (or a file holding one) as a
:class:`~deformjax.io.recording.Recording` so ``deformjax track`` treats it like any other
recording; the scene's metadata (object name and color, suggested depth crop) and the ground
truth (particles, object masks, fingertip poses, contact flags) go into ``rec.meta``.
"""

from __future__ import annotations

import os
import zipfile
import zlib

import numpy as np

from deformjax.io.recording import Frame, Recording


def load_synthetic(path):
    """Load a synthetic trajectory file (``deformjax.sim.store.load_trajectory``).

    A file that is not a readable trajectory (truncated, not a zip, keys missing or of the wrong
    kind) raises ``ValueError`` naming it; a missing file ``FileNotFoundError``.
    """
    from deformjax.sim.store import load_trajectory

    try:
        return load_trajectory(path)
    except FileNotFoundError:
        raise
    except ValueError as err:
        if os.fspath(path) in str(err):
            raise  # the reader's own message names the file
        raise _unreadable(path, err) from err
    except (zipfile.BadZipFile, EOFError, OSError, KeyError, TypeError, zlib.error) as err:
        raise _unreadable(path, err) from err


def _unreadable(path, err: BaseException) -> ValueError:
    what = f"{type(err).__name__}: {err}" if isinstance(err, KeyError) else str(err) or repr(err)
    return ValueError(
        f"{os.fspath(path)!r} is not a readable deformjax trajectory file ({what}); write it "
        f"again with `deformjax simulate`"
    )


def _get(obj, name, default=None):
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


GROUND_TRUTH = (
    "particles",
    "object_mask",
    "fingertips",
    "contact",
    "cloud",
    "cloud_mask",
    "joints",
)


class NoImagesError(ValueError):
    """A synthetic trajectory file without rendered frames (only its ground truth and clouds)."""


def trajectory_recording(traj, source: str = "<synthetic>") -> Recording:
    """A :class:`Recording` over a loaded synthetic ``Trajectory`` (needs its rendered frames)."""
    rgb, depth = _get(traj, "rgb"), _get(traj, "depth")
    if rgb is None or depth is None:
        raise NoImagesError(
            f"{source}: the synthetic trajectory holds no rendered images (it was saved "
            f"without them); simulate it again with images to run perception on it"
        )
    rgb, depth = np.asarray(rgb), np.asarray(depth)
    dt = float(_get(traj, "dt", 1 / 30))
    meta = {}
    scene = _get(traj, "meta", None) or _get(traj, "scene", None) or {}
    if not isinstance(scene, dict):
        scene = {k: v for k, v in vars(scene).items()} if hasattr(scene, "__dict__") else {}
    meta.update(scene)
    for key in ("object_name", "object_color", "depth_range_m", "box_m", "roi"):
        v = _get(traj, key, None)
        if v is not None:
            meta[key] = v
    for alias in ("object_rgb", "object_color_rgb"):
        if "object_color" not in meta and alias in meta:
            meta["object_color"] = meta[alias]
    if "box_m" not in meta and meta.get("box_cam_m") is not None:
        lo, hi = np.asarray(meta["box_cam_m"], np.float64).reshape(2, 3)  # (min corner, max corner)
        meta["box_m"] = (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])
    if "object_color" not in meta and meta.get("object_name"):
        try:
            from deformjax.sim.objects import get_spec

            meta["object_color"] = get_spec(str(meta["object_name"])).color_rgb
        except (ImportError, ValueError):
            pass
    for key in GROUND_TRUTH:
        v = _get(traj, key, None)
        if v is not None:
            meta[key] = np.asarray(v)

    def frames():
        for t in range(rgb.shape[0]):
            yield Frame(rgb[t], depth[t], t * dt)

    return Recording(
        source=source,
        num_frames=rgb.shape[0],
        dt=dt,
        frame_fn=frames,
        intrinsics=np.asarray(_get(traj, "intrinsics"), np.float64),
        depth_scale=float(_get(traj, "depth_scale")),
        meta=meta,
    )


def read_synthetic(path: str | os.PathLike) -> Recording:
    """A :class:`Recording` of a synthetic trajectory file."""
    return trajectory_recording(load_synthetic(path), source=os.fspath(path))

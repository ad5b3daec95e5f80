"""Readers: every recording becomes a :class:`Recording` of RGB (+ aligned depth) frames.

* :mod:`~deformjax.io.recording`   -- :class:`Recording`, :class:`Frame`, :func:`from_arrays`.
* :mod:`~deformjax.io.synthetic`   -- :func:`load_synthetic` (the sim's ``load_trajectory``),
  :func:`read_synthetic`.
* :mod:`~deformjax.io.rosbag`      -- :func:`read_bag`: ROS1/ROS2 bags through ``rosbags``.
* :mod:`~deformjax.io.realsense`   -- :func:`read_realsense`: RealSense ``.bag`` via optional
  ``pyrealsense2``.
* :mod:`~deformjax.io.rgbd_folder` -- :func:`read_rgbd_folder` / :func:`write_rgbd_folder`.
* :mod:`~deformjax.io.images`      -- :func:`read_image_folder` (natural sort), :func:`read_video`.
* :mod:`~deformjax.io.real`        -- :func:`read_real`: real side-view press recordings (video,
  finger track, contour labels in video time) and their label polygons.
* :func:`open_recording`           -- picks the reader from what the path is.
"""

from __future__ import annotations

import os
from pathlib import Path

from deformjax.io.images import (
    IMAGE_EXTENSIONS,
    VIDEO_EXTENSIONS,
    natural_sort,
    read_image_folder,
    read_video,
    write_video,
)
from deformjax.io.real import RealRecording, iter_frames, read_real, scored_label_mask
from deformjax.io.realsense import read_realsense
from deformjax.io.recording import Frame, Recording, from_arrays
from deformjax.io.rgbd_folder import INTRINSICS_FILE, read_rgbd_folder, write_rgbd_folder
from deformjax.io.rosbag import is_bag, read_bag
from deformjax.io.synthetic import (
    NoImagesError,
    load_synthetic,
    read_synthetic,
    trajectory_recording,
)

__all__ = [
    "Frame",
    "Recording",
    "from_arrays",
    "open_recording",
    "load_synthetic",
    "read_synthetic",
    "trajectory_recording",
    "NoImagesError",
    "is_bag",
    "read_bag",
    "read_realsense",
    "RealRecording",
    "read_real",
    "iter_frames",
    "scored_label_mask",
    "read_rgbd_folder",
    "write_rgbd_folder",
    "read_image_folder",
    "read_video",
    "write_video",
    "natural_sort",
]


def _is_realsense_bag(path: Path) -> bool:
    """RealSense SDK recordings are ROS1 ``.bag`` (or, from librealsense 2.57, ROS2 sqlite ``.db3``)
    files whose topics start with ``/device_0/``."""
    try:
        if path.suffix == ".db3":
            import sqlite3

            with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as db:
                return any(
                    name.startswith("/device_0/")
                    for (name,) in db.execute("SELECT name FROM topics")
                )
        from rosbags.rosbag1 import Reader

        with Reader(path) as reader:
            return any(c.topic.startswith("/device_0/") for c in reader.connections)
    except Exception:
        return False


def open_recording(path: str | os.PathLike, **bag_options) -> Recording:
    """The :class:`Recording` at ``path``, by what it is:

    * a folder with ``intrinsics.json`` -> RGB-D folder; with ``metadata.yaml`` -> ROS2 bag;
      with images only -> color-only image folder; with one ``.npz`` -> that synthetic trajectory;
    * ``.bag`` -> ROS1 bag (``bag_options`` go to :func:`read_bag`), or a RealSense SDK recording
      (topics under ``/device_0/``; also ``.db3`` from librealsense >= 2.57) read with pyrealsense2;
    * ``.db3``/``.mcap`` -> ROS2 bag; a video extension -> video;
    * anything else -> a synthetic trajectory file (``deformjax simulate``'s output).
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"recording {str(p)!r} does not exist")
    if p.is_dir():
        if (p / INTRINSICS_FILE).exists():
            return read_rgbd_folder(p)
        if (p / "metadata.yaml").exists():
            return read_bag(p, **bag_options)
        if any(f.suffix.lower() in IMAGE_EXTENSIONS for f in p.iterdir()):
            return read_image_folder(p)
        files = natural_sort(f.name for f in p.iterdir() if f.suffix == ".npz")
        if len(files) == 1:
            return read_synthetic(p / files[0])
        raise ValueError(
            f"{str(p)!r} is not a recording folder (no intrinsics.json, metadata.yaml or images)"
            + (
                f"; it holds {len(files)} trajectory files, give one of them: {files[:5]}"
                if files
                else ""
            )
        )
    suffix = p.suffix.lower()
    if suffix == ".bag":
        topics_given = any(k.endswith("_topic") for k in bag_options)
        if not topics_given and _is_realsense_bag(p):
            return read_realsense(p)
        return read_bag(p, **bag_options)
    if suffix in (".db3", ".mcap"):
        topics_given = any(k.endswith("_topic") for k in bag_options)
        if suffix == ".db3" and not topics_given and _is_realsense_bag(p):
            return read_realsense(p)
        return read_bag(p, **bag_options)
    if suffix in VIDEO_EXTENSIONS:
        return read_video(p)
    return read_synthetic(p)

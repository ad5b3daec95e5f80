"""Color-only recordings: folders of images (natural sort) and video files, read with OpenCV.

* :func:`natural_sort` -- ``frame2.png`` before ``frame10.png`` (numbers compared as numbers).
* :func:`read_image_folder` -- every ``.png/.jpg/.jpeg/.bmp/.tif/.tiff`` in a folder, in natural
  order.
* :func:`read_video` -- any file ``cv2.VideoCapture`` opens (``.mp4``, ``.avi``, ``.mkv``, ...).
* :func:`imread_rgb` / :func:`imread_depth` -- one file, with an error that names it.

Frames come out RGB ``uint8`` (OpenCV's BGR is converted); 16-bit color images are scaled to 8 bit.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

from deformjax.io.recording import Frame, Recording

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v", ".mpg", ".mpeg")


def natural_sort(names):
    """``names`` sorted with digit runs compared as integers (``img2`` < ``img10``)."""

    def key(name):
        return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", os.fspath(name))]

    return sorted(names, key=key)


def list_images(folder: str | os.PathLike) -> list[Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"image folder {str(folder)!r} does not exist")
    return [
        folder / n
        for n in natural_sort(
            p.name for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()
        )
    ]


def imread_rgb(path: str | os.PathLike) -> np.ndarray:
    """``[H,W,3] uint8`` RGB of an image file; an unreadable file raises ``ValueError`` naming it."""
    img = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(
            f"cannot read image {os.fspath(path)!r} (missing, empty or not an image OpenCV decodes)"
        )
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def imread_depth(path: str | os.PathLike) -> np.ndarray:
    """``[H,W] uint16`` of a single-channel 16-bit depth PNG (or TIFF); errors name the file."""
    img = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(
            f"cannot read depth image {os.fspath(path)!r} (missing, empty or not an image)"
        )
    if img.ndim != 2 or img.dtype != np.uint16:
        raise ValueError(
            f"depth image {os.fspath(path)!r} must be single-channel 16-bit "
            f"(got {img.dtype} with shape {img.shape}); save depth as uint16 PNG"
        )
    return img


def read_image_folder(folder: str | os.PathLike, fps: float = 30.0) -> Recording:
    """A color-only :class:`Recording` of the images in ``folder`` (natural sort)."""
    paths = list_images(folder)
    if not paths:
        raise ValueError(
            f"image folder {os.fspath(folder)!r} holds no images ({', '.join(IMAGE_EXTENSIONS)})"
        )

    def frames():
        for t, p in enumerate(paths):
            yield Frame(imread_rgb(p), None, t / fps)

    return Recording(source=os.fspath(folder), num_frames=len(paths), dt=1.0 / fps, frame_fn=frames)


def read_video(path: str | os.PathLike, fps: float | None = None) -> Recording:
    """A color-only :class:`Recording` of a video file (frame rate from the file unless ``fps``)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"video {path!r} does not exist")
    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        raise ValueError(
            f"cannot open video {path!r} (not a video OpenCV's FFmpeg backend decodes)"
        )
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    file_fps = cap.get(cv2.CAP_PROP_FPS)
    cap.release()
    fps = fps or (file_fps if file_fps and file_fps > 0 else 30.0)

    def frames():
        cap = cv2.VideoCapture(path)
        try:
            t = 0
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                yield Frame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), None, t / fps)
                t += 1
        finally:
            cap.release()

    if n <= 0:  # some containers do not store the count: decode once to count
        n = sum(1 for _ in frames())
    if n == 0:
        raise ValueError(f"video {path!r} has no decodable frames")
    return Recording(source=path, num_frames=n, dt=1.0 / fps, frame_fn=frames)


def write_video(
    path: str | os.PathLike, rgb: np.ndarray, fps: float = 30.0, fourcc: str = "FFV1"
) -> None:
    """Write ``rgb [T,H,W,3] uint8`` as a video (default FFV1: lossless, so it reads back exactly)."""
    rgb = np.asarray(rgb)
    T, H, W, _ = rgb.shape
    writer = cv2.VideoWriter(os.fspath(path), cv2.VideoWriter_fourcc(*fourcc), fps, (W, H))
    if not writer.isOpened():
        raise ValueError(f"cannot write video {os.fspath(path)!r} with codec {fourcc!r}")
    try:
        for frame in rgb:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()

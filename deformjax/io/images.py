"""Color-only recordings: folders of images (natural sort) and video files, read with OpenCV.

* :func:`natural_sort` -- ``frame2.png`` before ``frame10.png`` (numbers compared as numbers).
* :func:`read_image_folder` -- every ``.png/.jpg/.jpeg/.bmp/.tif/.tiff`` in a folder, in natural
  order, all of one size; a damaged file is refused or skipped (``on_bad_frame``), and the PNG
  plot that ``deformjax track``/``track-video`` writes beside its track file is never a frame.
* :func:`read_video` -- any file ``cv2.VideoCapture`` opens (``.mp4``, ``.avi``, ``.mkv``, ...).
* :func:`imread_rgb` / :func:`imread_depth` -- one file, with an error that names it.

Frames come out RGB ``uint8`` (OpenCV's BGR is converted); 16-bit color images are scaled to 8 bit.

A truncated JPEG or PNG is found by walking its structure (JPEG's marker segments to EOI, PNG's
chunks to IEND) before it is decoded: ``cv2.imread`` decodes a truncated JPEG without an error,
filling the missing rows with grey (libjpeg only prints "Premature end of JPEG file"), so the
decoder alone cannot tell.
"""

from __future__ import annotations

import os
import re
import warnings
import zipfile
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


BAD_FRAME_POLICIES = ("error", "skip")


class DamagedImageError(ValueError):
    """An image file that is truncated or that OpenCV cannot decode; ``path`` names it."""

    def __init__(self, path: str | os.PathLike, reason: str):
        self.path = os.fspath(path)
        super().__init__(f"image {self.path!r} is {reason}")


class FrameSkippedWarning(UserWarning):
    """A file of an image folder that was not used as a frame (damaged, or the project's output)."""


def is_track_plot(path: str | os.PathLike) -> bool:
    """Whether ``path`` is the PNG that ``deformjax track``/``track-video`` writes beside its
    track file (``OUT.png`` beside ``OUT.npz``, whose keys are a track file's)."""
    path = Path(path)
    track = path.with_suffix(".npz")
    if path.suffix.lower() != ".png" or not track.is_file():
        return False
    try:
        with zipfile.ZipFile(track) as z:
            names = set(z.namelist())
    except (zipfile.BadZipFile, OSError):
        return False
    return {"positions.npy", "node_mask.npy", "adjacency.npy", "qe.npy"} <= names


def list_images(folder: str | os.PathLike) -> list[Path]:
    """The image files of ``folder`` in natural order, without the track plots of
    :func:`is_track_plot` (a :class:`FrameSkippedWarning` names each one left out)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"image folder {str(folder)!r} does not exist")
    paths = [
        folder / n
        for n in natural_sort(
            p.name for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()
        )
    ]
    images = []
    for p in paths:
        if is_track_plot(p):
            warnings.warn(
                FrameSkippedWarning(
                    f"{str(p)!r} is not a frame: it is the plot of the track file "
                    f"{p.with_suffix('.npz').name} beside it"
                ),
                stacklevel=2,
            )
        else:
            images.append(p)
    return images


def truncation(data: bytes) -> str | None:
    """Why the encoded image ``data`` is truncated (a JPEG whose marker segments end before its
    EOI marker, a PNG whose chunks end before a complete IEND chunk), or ``None``. Other formats
    are left to the decoder. Bytes after the end (a CRLF, fill, a phone's appended motion-photo
    video) are allowed, as decoders allow them."""
    if data[:2] == b"\xff\xd8":
        return None if _jpeg_complete(data) else "a truncated JPEG (no end-of-image marker)"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return None if _png_complete(data) else "a truncated PNG (no IEND chunk)"
    return None


def _png_complete(data: bytes) -> bool:
    """Whether the chunks (length, type, data, CRC) after PNG's signature reach a whole IEND."""
    pos = 8
    while pos + 8 <= len(data):
        length = int.from_bytes(data[pos : pos + 4], "big")
        end = pos + 12 + length
        if end > len(data):
            return False
        if data[pos + 4 : pos + 8] == b"IEND":
            return True
        pos = end
    return False


def _jpeg_complete(data: bytes) -> bool:
    """Whether JPEG's marker segments after SOI reach the EOI marker (ITU T.81, B.1).

    Segments with a length are skipped by it (so an EXIF thumbnail's own EOI, inside APP1, is not
    taken for the file's); after SOS the entropy-coded data runs to the next ``FF xx`` with ``xx``
    not a stuffed zero, a restart marker ``D0``-``D7`` or fill ``FF``. Bytes between segments that
    are not a marker are skipped, as libjpeg skips them."""
    n, pos = len(data), 2
    while True:
        pos = data.find(b"\xff", pos)
        if pos < 0 or pos + 1 >= n:
            return False
        marker = data[pos + 1]
        if marker == 0xD9:
            return True
        if marker == 0xFF or marker == 0x00:  # fill before a marker, or a stray stuffed zero
            pos += 1
            continue
        if 0xD0 <= marker <= 0xD8 or marker == 0x01:  # RSTn, SOI, TEM: no length
            pos += 2
            continue
        if pos + 4 > n:
            return False
        pos += 2 + int.from_bytes(data[pos + 2 : pos + 4], "big")
        if pos > n:
            return False
        if marker == 0xDA:  # SOS: skip the entropy-coded data to the next marker
            while True:
                pos = data.find(b"\xff", pos)
                if pos < 0 or pos + 1 >= n:
                    return False
                nxt = data[pos + 1]
                if nxt == 0x00 or 0xD0 <= nxt <= 0xD7:
                    pos += 2
                elif nxt == 0xFF:
                    pos += 1
                else:
                    break


def _decode(path: str | os.PathLike, what: str = "image") -> np.ndarray:
    path = os.fspath(path)
    try:
        data = np.fromfile(path, np.uint8)
    except OSError as err:
        raise ValueError(f"cannot read {what} {path!r} ({err.strerror or err})") from None
    if data.size == 0:
        raise DamagedImageError(path, "empty (0 bytes)")
    reason = truncation(data.tobytes())
    if reason is not None:
        raise DamagedImageError(path, reason)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DamagedImageError(path, "not an image OpenCV decodes (damaged, or another format)")
    return img


def imread_rgb(path: str | os.PathLike) -> np.ndarray:
    """``[H,W,3] uint8`` RGB of an image file; a missing, truncated or undecodable file raises
    ``ValueError`` (:class:`DamagedImageError` when the file is there) naming it."""
    img = _decode(path)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def imread_depth(path: str | os.PathLike) -> np.ndarray:
    """``[H,W] uint16`` of a single-channel 16-bit depth PNG (or TIFF); errors name the file."""
    img = _decode(path, "depth image")
    if img.ndim != 2 or img.dtype != np.uint16:
        raise ValueError(
            f"depth image {os.fspath(path)!r} must be single-channel 16-bit "
            f"(got {img.dtype} with shape {img.shape}); save depth as uint16 PNG"
        )
    return img


def read_image_folder(
    folder: str | os.PathLike, fps: float = 30.0, on_bad_frame: str = "error"
) -> Recording:
    """A color-only :class:`Recording` of the images in ``folder`` (natural sort).

    Every frame must have the first frame's size (a ``ValueError`` names the one that differs).
    A damaged file (truncated, undecodable) raises :class:`DamagedImageError` with
    ``on_bad_frame="error"``; with ``"skip"`` it is left out with a :class:`FrameSkippedWarning`
    naming it, and the frames after it keep their time stamps (file index / fps).
    """
    if on_bad_frame not in BAD_FRAME_POLICIES:
        raise ValueError(f"on_bad_frame must be one of {BAD_FRAME_POLICIES}, got {on_bad_frame!r}")
    paths = list_images(folder)
    if not paths:
        raise ValueError(
            f"image folder {os.fspath(folder)!r} holds no images ({', '.join(IMAGE_EXTENSIONS)})"
        )

    def frames():
        size = None
        for t, p in enumerate(paths):
            try:
                rgb = imread_rgb(p)
            except DamagedImageError as err:
                if on_bad_frame == "error":
                    raise
                warnings.warn(
                    FrameSkippedWarning(f"frame {t} skipped: {err}"),
                    stacklevel=2,
                )
                continue
            if size is None:
                size = (rgb.shape[1], rgb.shape[0], paths[t].name)
            elif (rgb.shape[1], rgb.shape[0]) != size[:2]:
                raise ValueError(
                    f"image {str(p)!r} is {rgb.shape[1]}x{rgb.shape[0]} px but the first frame "
                    f"({size[2]}) is {size[0]}x{size[1]}: the frames of a folder must all have "
                    f"one size; move the odd file out"
                )
            yield Frame(rgb, None, t / fps)

    return Recording(source=os.fspath(folder), num_frames=len(paths), dt=1.0 / fps, frame_fn=frames)


def read_video(path: str | os.PathLike, fps: float | None = None) -> Recording:
    """A color-only :class:`Recording` of a video file (frame rate from the file unless ``fps``).

    A file that decodes fewer frames than its container lists (cut short, damaged) gives a
    :class:`FrameSkippedWarning` once its frames are read to the end."""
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
        if 0 < t < n:  # a cut or damaged file: the decoder stops early without an error
            warnings.warn(
                FrameSkippedWarning(
                    f"video {path!r}: {t} of the {n} frames its container lists could be "
                    f"decoded; the file may be cut short or damaged (the last frame read may "
                    f"be partly decoded)"
                ),
                stacklevel=2,
            )

    if n <= 0:  # some containers do not store the count: decode once to count
        n = sum(1 for _ in frames())
    if n == 0:
        raise ValueError(f"video {path!r} has no decodable frames")
    return Recording(source=path, num_frames=n, dt=1.0 / fps, frame_fn=frames)


def write_video(
    path: str | os.PathLike, rgb: np.ndarray, fps: float = 30.0, fourcc: str = "FFV1"
) -> None:
    """Write ``rgb [T,H,W,3] uint8`` as a video (default FFV1: lossless, so it reads back
    exactly)."""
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

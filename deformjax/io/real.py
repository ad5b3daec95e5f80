"""Real side-view recordings of a finger pressing an object (the layout of ``shared/real``).

A recording folder holds ``video.mp4`` and/or ``images/frame0.jpg ... frameN.jpg`` (numeric
order), and optionally:

* ``finger_position.txt`` -- one row per video frame, ``x y`` in pixels (x right, y down): the
  centre of the red fingertip ball;
* ``roi.txt`` -- ``x y w h`` in pixels: a rectangle inside the object on the first frame, where
  segmentation learns the object's colour (a recording without labels needs it to be placed);
* ``finger_radius_px.txt`` -- the fingertip ball's radius in pixels (below);
* ``fixed_control_points.npy`` ``[T, P, 2]`` -- contour points of the object per frame, pixels,
  **stored in reversed time** (row k is video frame T-1-k) and in no spatial order. The points
  slide along the contour over time, so they are a silhouette and a contour, never material points.
  A file that repeats one frame in every row (as the published file of the dataset's sponge
  does) holds no contour over time: it is not read as labels (``labels_px`` is ``None``,
  ``labels_note`` says why), and its one frame is kept as ``static_label_frame_px``, which
  still says where the object is (the real preset places its ROI by it).

What is here:

* :class:`RealRecording` / :func:`read_real` -- the folder's metadata, finger track and contour
  labels in video time (the stored label array flipped ``[::-1]``), with errors that name what is
  missing or inconsistent.
* :func:`iter_frames` -- RGB ``uint8`` frames, decoded one at a time (``video.mp4`` when present,
  since the labels and finger track are indexed by video frame; else the image files).
* :func:`label_polygon`, :func:`polygon_is_simple`, :func:`polygon_mask`,
  :func:`scored_label_mask` -- the label polygon of a frame (points in the order that sorts frame
  0's points by angle around their centroid) and the silhouette it encloses, with the fingertip's
  disc removed: the labels wrap around the fingertip where it presses in, and a segmentation that
  (rightly) cuts the finger out must not be charged for it.

The fingertip radius is not measured here (that is perception's job, see
:mod:`deformjax.perception.pusher`). A folder's ``finger_radius_px`` is, in this order: the
``finger_radius_px`` argument; the number in the folder's ``finger_radius_px.txt`` (optional: a
user's own recording states its ball there); the value the dataset's README gives for its four
folders (30 px; 26 px for ``plasticine_shortside``), for a folder of that name whose frames are
the dataset's 1288x964 (:func:`is_dataset_frame_size`); else an assumption: the README's value
(that of the folder's name, else 30 px) at the dataset's 1288 px width scaled to the frame's
width, i.e. the same camera at another resolution. A folder named like one of the dataset's at
another frame size is a resized copy or another camera under the same name: the README does not
state its ball, so its radius is only assumed. ``finger_radius_source`` says which
(``"given"``, ``"file"``, ``"readme"``, ``"assumed"``), so that a pipeline can measure an
assumed radius by colour instead (:func:`deformjax.pipeline.real.reproduce_real` does).
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

VIDEO_FILE = "video.mp4"
IMAGES_DIR = "images"
FINGER_FILE = "finger_position.txt"
LABELS_FILE = "fixed_control_points.npy"
FINGER_RADIUS_FILE = "finger_radius_px.txt"
ROI_FILE = "roi.txt"
IMAGES_FPS = 40.0
"""Frame rate of a recording folder's ``images/`` without a video: the dataset's (its videos run
at 40 fps and its image files are their frames)."""

DEFAULT_FINGER_RADIUS_PX = 30.0
"""Fingertip ball radius in pixels that the dataset's README gives for its recordings."""
REFERENCE_WIDTH_PX = 1288
"""The width of the dataset's frames, at which :data:`DEFAULT_FINGER_RADIUS_PX` holds."""
REFERENCE_FRAME_SIZE = (REFERENCE_WIDTH_PX, 964)
"""``(width, height)`` of the dataset's frames: the size at which the README's radii
(:data:`KNOWN_FINGER_RADIUS_PX`) and the preset's known ROIs hold."""
KNOWN_FINGER_RADIUS_PX = {
    "sponge_shortside": 30.0,
    "plasticine_centre": 30.0,
    "plasticine_longside": 30.0,
    "plasticine_shortside": 26.0,  # the camera was closer
}
"""The radius the dataset's README gives for each of its folders (px), at
:data:`REFERENCE_FRAME_SIZE`."""
FINGER_RADIUS_SOURCES = ("given", "file", "readme", "assumed", "measured")
"""Where a recording's ``finger_radius_px`` comes from (see the module docstring); the reader
gives the first four, ``"measured"`` is a pipeline's that measured an assumed radius
(:func:`deformjax.pipeline.real_stages.with_measured_radius`)."""


@dataclasses.dataclass(frozen=True)
class RealRecording:
    """One real recording folder.

    Attributes:
      name: the folder's name (e.g. ``"plasticine_centre"``).
      folder: the folder.
      num_frames: number of frames T.
      frame_size: ``(width, height)`` in pixels.
      fps: frames per second (the video's; :data:`IMAGES_FPS` for an image folder without a
        video).
      finger_xy_px: ``[T, 2] float`` fingertip ball centre per frame, or ``None`` when the folder
        has no ``finger_position.txt``.
      finger_radius_px: fingertip ball radius in pixels (see the module docstring).
      finger_radius_source: where ``finger_radius_px`` comes from, one of
        :data:`FINGER_RADIUS_SOURCES`; ``"assumed"`` is not a measurement.
      roi_px: ``(x, y, w, h)`` from the folder's ``roi.txt``, or ``None``.
      labels_px: ``[T, P, 2] float`` contour labels in VIDEO time (the stored array flipped), or
        ``None`` when the folder has none or its file repeats one frame.
      labels_note: why a label file in the folder is not read as labels (it repeats one frame),
        else ``None``.
      static_label_frame_px: ``[P, 2]`` the one frame such a file repeats, else ``None``.
      video_path: ``video.mp4`` when present, else ``None``.
      image_paths: the image files in numeric order (empty when the folder has none).
    """

    name: str
    folder: Path
    num_frames: int
    frame_size: tuple[int, int]
    fps: float
    finger_xy_px: np.ndarray | None
    finger_radius_px: float
    labels_px: np.ndarray | None
    video_path: Path | None = None
    image_paths: tuple[Path, ...] = ()
    finger_radius_source: str = "readme"
    roi_px: tuple[int, int, int, int] | None = None
    labels_note: str | None = None
    static_label_frame_px: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)`` of a frame, the order of an image array."""
        return (self.frame_size[1], self.frame_size[0])


def _numeric_images(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png")]

    def frame_number(p: Path) -> int:
        digits = re.findall(r"\d+", p.stem)
        if not digits:
            raise ValueError(
                f"image {str(p)!r} has no frame number in its name; name the files "
                f"frame0.jpg, frame1.jpg, ..."
            )
        return int(digits[-1])

    return sorted(files, key=frame_number)


def read_real(folder: str | os.PathLike, finger_radius_px: float | None = None) -> RealRecording:
    """Read a real recording folder (see the module docstring for the layout).

    Args:
      folder: the recording folder.
      finger_radius_px: the fingertip ball radius in pixels; ``None`` takes the folder's
        ``finger_radius_px.txt``, else the README's value for the dataset's folder names at the
        dataset's frame size, else the assumption of the module docstring.

    Raises:
      FileNotFoundError: the folder does not exist or has neither ``video.mp4`` nor image files.
      ValueError: the video cannot be opened, the label array is not ``[T, P, 2]``, the
        finger track / labels do not have one row per frame, ``finger_radius_px.txt`` does
        not hold one positive number, or ``roi.txt`` is not a rectangle inside the frame.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"real recording folder {str(folder)!r} does not exist")
    video = folder / VIDEO_FILE
    video_path = video if video.is_file() else None
    image_paths = (
        tuple(_numeric_images(folder / IMAGES_DIR)) if (folder / IMAGES_DIR).is_dir() else ()
    )
    if video_path is None and not image_paths:
        raise FileNotFoundError(
            f"{str(folder)!r} has no {VIDEO_FILE} and no images/frameN.jpg files; a real "
            f"recording folder needs one of them"
        )
    if video_path is not None:
        cap = cv2.VideoCapture(os.fspath(video_path))
        try:
            if not cap.isOpened():
                raise ValueError(
                    f"cannot open video {str(video_path)!r} (not a video OpenCV decodes); "
                    f"re-encode it as H.264 mp4 or put its frames in {IMAGES_DIR}/"
                )
            num_frames = int(round(cap.get(cv2.CAP_PROP_FRAME_COUNT)))
            fps = float(cap.get(cv2.CAP_PROP_FPS)) or IMAGES_FPS
            size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        finally:
            cap.release()
    else:
        num_frames, fps = len(image_paths), IMAGES_FPS
        first = cv2.imread(os.fspath(image_paths[0]), cv2.IMREAD_COLOR)
        if first is None:
            raise ValueError(f"cannot read image {str(image_paths[0])!r} (not an image)")
        size = (first.shape[1], first.shape[0])
    if num_frames <= 0:
        raise ValueError(f"{str(folder)!r}: the recording has no frames")

    finger = None
    finger_file = folder / FINGER_FILE
    if finger_file.is_file():
        try:
            finger = np.loadtxt(finger_file, dtype=np.float64, ndmin=2)
        except ValueError as e:
            raise ValueError(
                f"{str(finger_file)!r} is not a table of 'x y' pixel rows: {e}"
            ) from None
        if finger.shape != (num_frames, 2):
            raise ValueError(
                f"{str(finger_file)!r} has shape {finger.shape}; expected one 'x y' row per "
                f"frame, i.e. ({num_frames}, 2)"
            )

    labels, labels_note, static_frame = None, None, None
    labels_file = folder / LABELS_FILE
    if labels_file.is_file():
        stored = np.load(labels_file)
        if stored.ndim != 3 or stored.shape[2] != 2 or stored.shape[1] < 3:
            raise ValueError(
                f"{str(labels_file)!r} has shape {stored.shape}; expected [T, P, 2] contour "
                f"points (P >= 3) in pixels"
            )
        if stored.shape[0] != num_frames:
            raise ValueError(
                f"{str(labels_file)!r} has {stored.shape[0]} frames of labels but the recording "
                f"has {num_frames} frames; they must match one to one"
            )
        if not np.all(np.isfinite(stored)):
            raise ValueError(f"{str(labels_file)!r} holds NaN or infinite coordinates")
        labels = np.ascontiguousarray(stored[::-1], dtype=np.float64)  # stored in reversed time
        if num_frames > 1 and np.array_equal(stored, np.broadcast_to(stored[:1], stored.shape)):
            static_frame, labels = labels[0], None
            labels_note = (
                f"{LABELS_FILE} repeats one frame in all {num_frames} rows, so its contour "
                f"never moves: not used as labels (its one frame only places the object)"
            )

    source = "given"
    radius_file = folder / FINGER_RADIUS_FILE
    if finger_radius_px is None and radius_file.is_file():
        finger_radius_px, source = read_finger_radius(radius_file), "file"
    elif finger_radius_px is None:
        readme = KNOWN_FINGER_RADIUS_PX.get(folder.name)
        if readme is not None and is_dataset_frame_size(size):
            finger_radius_px, source = readme, "readme"
        else:  # the same camera at another resolution: a guess, measured by a pipeline
            readme = DEFAULT_FINGER_RADIUS_PX if readme is None else readme
            finger_radius_px, source = readme * size[0] / REFERENCE_WIDTH_PX, "assumed"
    if not finger_radius_px > 0:
        raise ValueError(f"finger_radius_px must be positive, got {finger_radius_px}")
    return RealRecording(
        name=folder.name,
        folder=folder,
        num_frames=num_frames,
        frame_size=size,
        fps=fps,
        finger_xy_px=finger,
        finger_radius_px=float(finger_radius_px),
        labels_px=labels,
        video_path=video_path,
        image_paths=image_paths,
        finger_radius_source=source,
        roi_px=read_roi(folder / ROI_FILE, size) if (folder / ROI_FILE).is_file() else None,
        labels_note=labels_note,
        static_label_frame_px=static_frame,
    )


def is_dataset_frame_size(size: tuple[int, int]) -> bool:
    """Whether ``size = (W, H)`` is the dataset's frame size (:data:`REFERENCE_FRAME_SIZE`), the
    one at which what the README and the preset know of its folders by name holds."""
    return tuple(int(v) for v in size) == REFERENCE_FRAME_SIZE


def read_roi(path: Path, size: tuple[int, int] | None = None) -> tuple[int, int, int, int]:
    """``(x, y, w, h)`` of a ``roi.txt`` (four integers, spaces or commas), a non-empty
    rectangle (inside a frame of ``size = (W, H)`` where given); ``ValueError`` naming the file
    otherwise."""
    text = path.read_text(encoding="utf-8", errors="replace")
    words = " ".join(line.split("#")[0] for line in text.splitlines()).replace(",", " ").split()
    try:
        x, y, w, h = (int(v) for v in words)
    except ValueError:
        raise ValueError(
            f"{str(path)!r} must hold four integers 'x y w h' (pixels): a rectangle inside the "
            f"object on the first frame, got {text.strip()[:60]!r}"
        ) from None
    outside = size is not None and (x + w > size[0] or y + h > size[1])
    if w <= 0 or h <= 0 or x < 0 or y < 0 or outside:
        frame = "" if size is None else f" inside the {size[0]}x{size[1]} frame"
        raise ValueError(
            f"{str(path)!r}: ({x}, {y}, {w}, {h}) must be a non-empty rectangle{frame}"
        )
    return (x, y, w, h)


def read_finger_radius(path: Path) -> float:
    """The one positive number (px) of a ``finger_radius_px.txt``; ``ValueError`` naming the
    file otherwise."""
    text = path.read_text(encoding="utf-8", errors="replace")
    words = [w for line in text.splitlines() for w in line.split("#")[0].split()]
    try:
        (value,) = (float(w) for w in words)
    except ValueError:
        value = float("nan")
    if not np.isfinite(value) or value <= 0:
        raise ValueError(
            f"{str(path)!r} must hold one positive number, the fingertip ball's radius in "
            f"pixels (e.g. 30), got {text.strip()[:60]!r}"
        )
    return value


def iter_frames(
    rec: RealRecording, start: int = 0, stop: int | None = None, step: int = 1
) -> Iterator[np.ndarray]:
    """RGB ``[H, W, 3] uint8`` frames ``start, start+step, ... < stop`` of ``rec``.

    Decodes ``video.mp4`` when the folder has one, else the image files. A frame that fails to
    decode raises ``ValueError`` naming the frame and the file.
    """
    stop = rec.num_frames if stop is None else min(stop, rec.num_frames)
    if start < 0 or step < 1:
        raise ValueError(f"iter_frames needs start >= 0 and step >= 1, got {start}, {step}")
    if rec.video_path is None:
        for t in range(start, stop, step):
            bgr = cv2.imread(os.fspath(rec.image_paths[t]), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(
                    f"{rec.name}: frame {t} ({str(rec.image_paths[t])!r}) fails to decode"
                )
            yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        return
    cap = cv2.VideoCapture(os.fspath(rec.video_path))
    try:
        if start:
            cap.set(cv2.CAP_PROP_POS_FRAMES, start)
        t = start
        while t < stop:
            ok, bgr = cap.read()
            if not ok or bgr is None:
                raise ValueError(
                    f"{rec.name}: frame {t} of {str(rec.video_path)!r} fails to decode "
                    f"(the video is truncated or damaged)"
                )
            yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            for _ in range(step - 1):
                t += 1
                if t >= stop:
                    break
                if not cap.grab():
                    raise ValueError(
                        f"{rec.name}: frame {t} of {str(rec.video_path)!r} fails to decode"
                    )
            t += 1
    finally:
        cap.release()


def _require_labels(rec: RealRecording, t: int) -> np.ndarray:
    if rec.labels_px is None:
        raise ValueError(
            f"{rec.name} has no contour labels ({LABELS_FILE}); only labelled recordings can be "
            f"scored against a label polygon"
        )
    if not 0 <= t < rec.num_frames:
        raise IndexError(f"{rec.name}: frame {t} is outside 0..{rec.num_frames - 1}")
    return rec.labels_px


def label_polygon(rec: RealRecording, t: int) -> np.ndarray:
    """``[P, 2]`` the contour labels of frame ``t`` as a polygon.

    The stored points are in no spatial order, but each index keeps its place along the contour
    while the points slide: the order is the one that sorts frame 0's points by angle around
    frame 0's centroid, applied to every frame. (Sorting each frame by angle afresh would always
    give a star-shaped polygon, which cuts across a deep dent instead of following it.) Where the
    points slide past each other the polygon self-crosses (plasticine_shortside's slit): check
    :func:`polygon_is_simple`.
    """
    labels = _require_labels(rec, t)
    first = labels[0]
    centre = first.mean(axis=0)
    order = np.argsort(np.arctan2(first[:, 1] - centre[1], first[:, 0] - centre[0]), kind="stable")
    return labels[t][order]


def polygon_is_simple(poly: np.ndarray) -> bool:
    """Whether the closed polygon ``poly [P, 2]`` has no two non-adjacent edges that intersect.

    Edges i and j (i -> i+1, j -> j+1) are tested with the strict orientation test; edges that
    share a vertex are skipped, touching without crossing counts as simple.
    """
    p = np.asarray(poly, dtype=np.float64)
    n = len(p)
    if n < 3:
        return False
    a, b = p, np.roll(p, -1, axis=0)

    def orient(o, u, v):  # sign of the cross product (u - o) x (v - o), broadcast [n, n]
        return np.sign(
            (u[..., 0] - o[..., 0]) * (v[..., 1] - o[..., 1])
            - (u[..., 1] - o[..., 1]) * (v[..., 0] - o[..., 0])
        )

    ai, bi = a[:, None], b[:, None]
    aj, bj = a[None, :], b[None, :]
    crosses = (orient(ai, bi, aj) * orient(ai, bi, bj) < 0) & (
        orient(aj, bj, ai) * orient(aj, bj, bi) < 0
    )
    idx = np.arange(n)
    gap = np.abs(idx[:, None] - idx[None, :])
    adjacent = (gap <= 1) | (gap == n - 1)
    return not bool(np.any(crosses & ~adjacent))


def polygon_mask(
    poly: np.ndarray,
    shape: tuple[int, int],
    exclude_disc: tuple[float, float, float] | None = None,
) -> np.ndarray:
    """``bool [H, W]`` pixels whose centre lies inside the polygon ``poly [P, 2]`` (x, y pixels).

    Pixel centres are at integer coordinates (pixel ``(x, y)`` covers ``x-0.5 .. x+0.5``).
    ``cv2.fillPoly`` also fills every pixel the outline touches, which adds half a pixel all around
    (about 1 % of a 300 px silhouette, a bias a 0.95 IoU score cannot afford), so the test is done
    on the pixel centres of the polygon's bounding box with ``matplotlib.path.Path``.

    Args:
      poly: the polygon's vertices in order.
      shape: ``(H, W)`` of the mask.
      exclude_disc: ``(cx, cy, r)`` in pixels: a disc (the fingertip) removed from the mask.
    """
    from matplotlib.path import Path as MplPath

    h, w = int(shape[0]), int(shape[1])
    poly = np.asarray(poly, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
        raise ValueError(f"polygon must be [P >= 3, 2] (x, y) points, got shape {poly.shape}")
    mask = np.zeros((h, w), bool)
    x0, y0 = np.maximum(np.floor(poly.min(axis=0)).astype(int), 0)
    x1 = min(int(np.ceil(poly[:, 0].max())) + 1, w)
    y1 = min(int(np.ceil(poly[:, 1].max())) + 1, h)
    if x0 >= x1 or y0 >= y1:
        return mask
    gx, gy = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1))
    centres = np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float64)
    inside = MplPath(poly).contains_points(centres).reshape(gx.shape)
    if exclude_disc is not None:
        cx, cy, r = (float(v) for v in exclude_disc)
        inside &= (gx - cx) ** 2 + (gy - cy) ** 2 > r * r
    mask[y0:y1, x0:x1] = inside
    return mask


def scored_label_mask(rec: RealRecording, t: int) -> np.ndarray | None:
    """``bool [H, W]`` the label polygon of frame ``t`` minus the fingertip disc, or ``None``.

    ``None`` where the label polygon is not simple (it self-crosses, so it encloses no well-defined
    silhouette). The disc is the finger track's ``(x, y)`` with ``finger_radius_px``; a recording
    without a finger track has nothing removed.
    """
    poly = label_polygon(rec, t)
    if not polygon_is_simple(poly):
        return None
    disc = None
    if rec.finger_xy_px is not None:
        cx, cy = rec.finger_xy_px[t]
        disc = (cx, cy, rec.finger_radius_px)
    return polygon_mask(poly, rec.shape, exclude_disc=disc)

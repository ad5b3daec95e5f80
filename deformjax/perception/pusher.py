"""The pusher's track in a colour video: the fingertip ball found by its colour, frame by frame.

The real recordings (``shared/real``) press the object with a finger that ends in a red ball. Its
centre per frame is the pusher's contact node for the dynamics (a 2-D analogue of the thesis'
fingertip markers, Section 4.3.1), and its disc is what segmentation must never call object.

* :func:`ball_color_mask` -- pixels of the ball's colour: a hue band around a named colour
  (``"red"``, ...) or around the hue of a colour sample, with saturation and value floors (the
  thesis' HSV reasoning of Section 3.2.2: hue survives shading, grey and dark pixels have none).
* :func:`detect_ball` -- the largest blob of that colour in one frame: its centroid and the radius
  of a disc of its area.
* :func:`track_pusher` -- every frame, then gaps (frames without a blob) filled by linear
  interpolation in time as :func:`~deformjax.perception.gaps.fill_gaps` does for the fingertips;
  the radius is the median of the detected ones unless it is given.
* :func:`read_pusher` -- the same :class:`PusherTrack` from a ``finger_position.txt`` file.

Departures: the thesis tracks ArUco markers on a robot hand; a side camera sees one finger with a
coloured ball and no marker, so colour is the cue here.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Sequence

import cv2
import numpy as np

from deformjax.perception.gaps import fill_gaps

NAMED_HUES_DEG = {
    "red": 0.0,
    "orange": 30.0,
    "yellow": 55.0,
    "green": 120.0,
    "cyan": 180.0,
    "blue": 230.0,
    "magenta": 300.0,
}
"""Hue of each named colour in degrees (0..360)."""


@dataclasses.dataclass(frozen=True)
class BallColor:
    """A hue band ``hue_deg +- hue_tol_deg`` with ``saturation >= min_saturation`` and
    ``value >= min_value`` (OpenCV's 8-bit HSV scales: S and V 0..255)."""

    hue_deg: float
    hue_tol_deg: float = 25.0
    min_saturation: int = 150
    min_value: int = 50

    @classmethod
    def of(cls, color: str | Sequence[float] | BallColor, **kwargs) -> BallColor:
        """A named colour (``"red"``, see :data:`NAMED_HUES_DEG`), an RGB sample (0..255), or a
        :class:`BallColor` as is."""
        if isinstance(color, BallColor):
            return color
        if isinstance(color, str):
            if color not in NAMED_HUES_DEG:
                raise ValueError(
                    f"unknown colour name {color!r}; use one of {sorted(NAMED_HUES_DEG)} or an "
                    f"RGB sample such as (200, 40, 0)"
                )
            return cls(NAMED_HUES_DEG[color], **kwargs)
        rgb = np.asarray(color, np.float64).reshape(-1)
        if rgb.shape != (3,) or not np.all((rgb >= 0) & (rgb <= 255)):
            raise ValueError(f"a colour sample must be 3 values R,G,B in 0..255, got {color!r}")
        hsv = cv2.cvtColor(rgb.astype(np.uint8)[None, None], cv2.COLOR_RGB2HSV)[0, 0]
        if hsv[1] < 60:
            raise ValueError(
                f"the colour sample {tuple(int(v) for v in rgb)} is too grey to have a hue "
                f"(saturation {int(hsv[1])} of 255); the ball must be a saturated colour"
            )
        return cls(2.0 * float(hsv[0]), **kwargs)


@dataclasses.dataclass(frozen=True)
class PusherTrack:
    """The pusher's track: ``xy_px [T, 2]`` (gaps filled), ``valid [T]`` (detected or read in that
    frame) and the ball's ``radius_px``."""

    xy_px: np.ndarray
    valid: np.ndarray
    radius_px: float


def ball_color_mask(rgb: np.ndarray, color: BallColor) -> np.ndarray:
    """``bool [H, W]`` pixels of ``rgb`` in the ball's colour band."""
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    h = hsv[..., 0].astype(np.int16) * 2  # degrees
    dh = np.abs(h - int(round(color.hue_deg)) % 360)
    dh = np.minimum(dh, 360 - dh)
    return (
        (dh <= color.hue_tol_deg)
        & (hsv[..., 1] >= color.min_saturation)
        & (hsv[..., 2] >= color.min_value)
    )


def detect_ball(
    rgb: np.ndarray,
    color: BallColor | str = "red",
    min_area_px: int = 50,
    window: tuple[int, int, int, int] | None = None,
) -> tuple[np.ndarray, float, bool]:
    """``(centre_xy [2], radius_px, found)`` of the largest ball-coloured blob in ``rgb``.

    The colour mask is opened with a 5 px ellipse (stray pixels and thin rims of a similar hue never
    count); the centre is the blob's centroid and the radius its area's, ``sqrt(area / pi)``
    (against the dataset's finger tracks these beat the minimum enclosing circle, which a one-pixel
    tail of shadow pulls off). ``window = (x0, y0, x1, y1)`` searches only there (pixels; the
    result is in frame coordinates). ``found`` is False, the centre NaN, when no blob has
    ``min_area_px`` pixels.
    """
    x0 = y0 = 0
    if window is not None:
        h, w = rgb.shape[:2]
        x0, y0 = max(0, int(window[0])), max(0, int(window[1]))
        x1, y1 = min(w, int(window[2])), min(h, int(window[3]))
        rgb = rgb[y0:y1, x0:x1]
    if rgb.size == 0:
        return np.full(2, np.nan), float("nan"), False
    mask = ball_color_mask(rgb, BallColor.of(color)).astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
    n, _, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return np.full(2, np.nan), float("nan"), False
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    area = int(stats[k, cv2.CC_STAT_AREA])
    if area < min_area_px:
        return np.full(2, np.nan), float("nan"), False
    return centroids[k] + (x0, y0), float(np.sqrt(area / np.pi)), True


def _well_inside(c, r, window, shape) -> bool:
    """Whether the disc ``(c, r)`` lies inside ``window`` (clipped to the frame ``shape``)."""
    x0, y0 = max(0.0, window[0]), max(0.0, window[1])
    x1, y1 = min(float(shape[1]), window[2]), min(float(shape[0]), window[3])
    return x0 <= c[0] - r and c[0] + r <= x1 and y0 <= c[1] - r and c[1] + r <= y1


def track_pusher(
    frames: Iterable[np.ndarray],
    color: BallColor | str | Sequence[float] = "red",
    radius_px: float | None = None,
    min_area_px: int = 50,
) -> PusherTrack:
    """The ball found in every frame of ``frames`` (RGB ``uint8``); see the module docstring.

    After a detection the next frame is searched in a window of 4 radii around it (the ball moves
    a few pixels a frame), and the whole frame when that finds nothing or a blob the window's edge
    may have cut. Raises ``ValueError`` when
    the ball is found in no frame.
    """
    color = BallColor.of(color)
    xy, radii, found = [], [], []
    window = None
    for rgb in frames:
        c, r, ok = detect_ball(rgb, color, min_area_px, window)
        if window is not None and not (ok and _well_inside(c, 1.5 * r, window, rgb.shape)):
            # Not found, or cut by the window's edge (a part of the ball has a shifted
            # centroid): search the whole frame.
            c, r, ok = detect_ball(rgb, color, min_area_px)
        xy.append(c)
        radii.append(r)
        found.append(ok)
        window = (c[0] - 4 * r, c[1] - 4 * r, c[0] + 4 * r + 1, c[1] + 4 * r + 1) if ok else None
    if not found:
        raise ValueError("no frames to find the pusher in")
    found = np.asarray(found)
    if not found.any():
        raise ValueError(
            f"the pusher's ball (hue {color.hue_deg:.0f} deg, saturation >= "
            f"{color.min_saturation}) is found in none of the {len(found)} frames; give its "
            f"colour as a sample (R,G,B of a ball pixel) or read its track from a file"
        )
    poses = np.zeros((len(found), 1, 7))
    poses[:, 0, :2] = np.where(found[:, None], np.asarray(xy), 0.0)
    poses[:, 0, 3] = 1.0
    filled = fill_gaps(poses, found[:, None], names=["the pusher's ball"])[:, 0, :2]
    if radius_px is None:
        radius_px = float(np.median(np.asarray(radii)[found]))
    return PusherTrack(filled, found, float(radius_px))


def read_pusher(path: str | os.PathLike, radius_px: float) -> PusherTrack:
    """A :class:`PusherTrack` from a text file of ``x y`` pixel rows, one per frame (the
    ``finger_position.txt`` format; blank lines and ``#`` comments are skipped); every frame is
    valid. A malformed row is named by its line number and text."""
    name = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as fh:
            lines = fh.read().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"cannot read the pusher's track {name!r}: {e}") from None
    rows = []
    for number, line in enumerate(lines, start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        fields = text.replace(",", " ").split()
        try:
            row = [float(f) for f in fields]
        except ValueError:
            row = []
        if len(row) != 2 or not np.all(np.isfinite(row)):
            raise ValueError(
                f"{name!r} line {number} is {line.strip()!r}; expected two finite numbers 'x y' "
                "(the pusher's pixel position), one row per frame"
            )
        rows.append(row)
    if not rows:
        raise ValueError(f"{name!r} has no 'x y' rows; expected one row per frame")
    xy = np.asarray(rows, dtype=np.float64)
    return PusherTrack(xy, np.ones(len(xy), bool), float(radius_px))

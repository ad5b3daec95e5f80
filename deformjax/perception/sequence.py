"""A whole recording through perception: per-frame padded clouds, fingertip poses, mask sizes.

This is what ``deformjax track`` (3-D) and ``deformjax track-video`` (2-D) run before GNG:

* :func:`make_segmenter` -- the Section 3.2.2 set-up for a recording: the color reference from an
  ROI on the first frame (``roi``), else from a known object color (``color_rgb``, or the
  recording's metadata: the synthetic world reports its object's color); the depth crop from
  ``depth_range`` (or the metadata's), else from the first frame's color mask (1st-99th percentile
  of its depths, widened by ``margin_m``: a user would set the crop around the object the same way).
  ``method="hsv"`` is the thesis' back-projection (:class:`Segmenter`); ``method="grabcut"`` the
  propagated two-class colour model + graph cut (:class:`GraphCutSegmenter`, beyond the thesis),
  which keeps the previous frame's mask: give it the frames in order, once. In
  :func:`observe_rgbd` it is told the fingertip markers' boxes (:func:`marker_boxes`), never
  object.
* :func:`observe_rgbd` -- frames -> ``points [T,N,3]`` + mask, fingertip poses ``[T,3,7]`` (raw and
  filled) + seen ``[T,3]``, mask pixel counts ``[T]``. One pass; frames are not kept.
* :func:`observe_color` -- the 2-D path: frames -> silhouette pixels ``[T,N,2]`` + mask + counts.

A frame without the object gives an all-False cloud mask and a zero pixel count (the "empty" flag),
never an error; GNG reports such frames as ``empty``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np

from deformjax.perception.cloud import point_cloud, silhouette_points
from deformjax.perception.gaps import fill_gaps
from deformjax.perception.graphcut import GraphCutSegmenter
from deformjax.perception.markers import (
    FINGER_NAMES,
    MarkerConfig,
    detect_fingertips,
    detect_markers,
)
from deformjax.perception.segmentation import Segmenter

SEGMENTATION_METHODS = ("hsv", "grabcut")


def make_segmenter(
    rgb0: np.ndarray,
    depth0: np.ndarray | None = None,
    *,
    roi: Sequence[int] | None = None,
    color_rgb: Sequence[float] | None = None,
    depth_range: Sequence[float] | None = None,
    box_m: Sequence[float] | None = None,
    depth_scale: float | None = None,
    intrinsics: np.ndarray | None = None,
    meta: dict | None = None,
    margin_m: float = 0.03,
    method: str = "hsv",
) -> Segmenter | GraphCutSegmenter:
    """A :class:`Segmenter` (``method="hsv"``) or :class:`GraphCutSegmenter` (``"grabcut"``) for
    a recording whose first frame is ``rgb0``/``depth0`` (see the module docstring for the order in
    which the reference and the depth crop are chosen)."""
    if method not in SEGMENTATION_METHODS:
        raise ValueError(
            f"unknown segmentation method {method!r}; use one of {', '.join(SEGMENTATION_METHODS)}"
        )
    meta = meta or {}
    roi = roi if roi is not None else meta.get("roi")
    color_rgb = color_rgb if color_rgb is not None else meta.get("object_color")
    if depth_range is None:
        depth_range = meta.get("depth_range_m", meta.get("depth_range"))
    box_m = box_m if box_m is not None else meta.get("box_m")
    if roi is None and color_rgb is None:
        raise ValueError(
            "no region of interest: pass --roi x,y,w,h (a rectangle inside the object on the "
            "first frame) or --color r,g,b; this recording's metadata names neither"
        )
    if depth0 is None:
        kwargs = {}
    else:
        kwargs = dict(depth_scale=depth_scale, intrinsics=intrinsics)
        if box_m is not None:
            kwargs["box_m"] = tuple(float(v) for v in np.asarray(box_m).ravel())

    def build(**kw) -> Segmenter:
        if roi is not None:
            return Segmenter.from_roi(
                rgb0, roi=tuple(int(v) for v in np.asarray(roi).ravel()), **kw
            )
        return Segmenter.from_color(rgb0, color_rgb, **kw)

    if depth0 is not None and depth_range is None:
        color0 = build().color(rgb0) & (depth0 > 0)
        if color0.sum() < 20:
            raise ValueError(
                "the object is not found in the first frame's color, so the depth crop cannot "
                "be set from it: pass --depth-range near,far (m) or a better --roi"
            )
        z = depth0[color0].astype(np.float64) * depth_scale
        depth_range = (
            max(0.0, float(np.percentile(z, 1)) - margin_m),
            float(np.percentile(z, 99)) + margin_m,
        )
    if depth0 is not None:
        kwargs["depth_range"] = tuple(float(v) for v in np.asarray(depth_range).ravel()[:2])
    if method == "hsv":
        return build(**kwargs)
    kwargs.pop("intrinsics", None)
    if "box_m" in kwargs:
        raise ValueError(
            "a camera-frame crop box (box_m) is only supported by the hsv segmentation; give "
            "a depth range instead, or use method hsv"
        )
    if roi is not None:
        return GraphCutSegmenter.from_roi(
            rgb0, tuple(int(v) for v in np.asarray(roi).ravel()), **kwargs
        )
    return GraphCutSegmenter.from_color(rgb0, color_rgb, **kwargs)


def marker_boxes(rgb: np.ndarray, detector, grow: float = 1.5) -> np.ndarray:
    """``[H,W] bool``: the fingertip markers' quadrilaterals found in ``rgb``, each scaled by
    ``grow`` about its centre (the card around the printed square): never object."""
    import cv2

    out = np.zeros(rgb.shape[:2], np.uint8)
    for corners in detect_markers(rgb, detector).values():
        c = corners.mean(axis=0)
        quad = np.round(c + grow * (corners - c)).astype(np.int32)
        cv2.fillConvexPoly(out, quad, 1)
    return out > 0


@dataclasses.dataclass
class RGBDObservation:
    """Perception's output for a recording (shapes in the field comments)."""

    points: np.ndarray  # [T,N,3] f32, m, camera frame
    points_mask: np.ndarray  # [T,N] bool
    mask_pixels: np.ndarray  # [T] i32, pixels in the object mask (0 = object not seen)
    fingertips: np.ndarray  # [T,F,7] f32, gaps filled (Section 4.3.1)
    fingertips_raw: np.ndarray  # [T,F,7] f32, as detected (zeros where unseen)
    fingertip_seen: np.ndarray  # [T,F] bool
    dt: float


def observe_rgbd(
    frames,
    segmenter: Segmenter,
    intrinsics: np.ndarray,
    depth_scale: float,
    *,
    dt: float,
    max_points: int = 2048,
    markers: MarkerConfig | None = MarkerConfig(),
    on_missing: str = "raise",
    total: int | None = None,
    progress: bool = False,
    on_mask: Callable[[int, np.ndarray], None] | None = None,
) -> RGBDObservation:
    """Run segmentation, deprojection and marker poses over ``frames`` (an iterable of
    :class:`~deformjax.io.recording.Frame` or ``(rgb, depth)`` pairs); ``markers=None`` skips the
    fingertips (zeros, never seen). ``on_mask(t, mask)`` is called with each frame's object mask
    ``[H,W] bool`` (to score it against a ground truth, say: a propagated segmenter cannot be
    asked for a frame's mask again)."""
    it = frames
    if progress:
        from tqdm import tqdm

        it = tqdm(frames, total=total, desc="perception", unit="frame")
    detector = markers.detector() if markers is not None else None
    F = len(markers.finger_ids) if markers is not None else 3
    points, pmask, counts, raw, seen = [], [], [], [], []
    for t, frame in enumerate(it):
        rgb, depth = frame[0], frame[1]
        if depth is None:
            raise ValueError(
                f"frame {t} has no depth: 3-D tracking needs RGB-D (use track-video for color only)"
            )
        if isinstance(segmenter, GraphCutSegmenter) and detector is not None:
            mask = segmenter(rgb, depth, exclude=marker_boxes(rgb, detector))
        else:
            mask = segmenter(rgb, depth)
        if on_mask is not None:
            on_mask(t, mask)
        pts, ok = point_cloud(depth, mask, intrinsics, depth_scale, max_points=max_points)
        points.append(pts)
        pmask.append(ok)
        counts.append(int(mask.sum()))
        if detector is not None:
            pose, s = detect_fingertips(rgb, depth, intrinsics, depth_scale, markers, detector)
        else:
            pose, s = np.zeros((F, 7)), np.zeros(F, bool)
            pose[:, 3] = 1.0  # identity orientation
        raw.append(pose)
        seen.append(s)
    if not points:
        raise ValueError("the recording has no frames")
    raw, seen = np.stack(raw), np.stack(seen)
    if markers is not None:
        names = [
            f"{FINGER_NAMES[f] if f < 3 else f'finger {f + 1}'} (marker id {i})"
            for f, i in enumerate(markers.finger_ids)
        ]
        filled = fill_gaps(raw, seen, names=names, on_missing=on_missing)
    else:
        filled = raw
    return RGBDObservation(
        np.stack(points),
        np.stack(pmask),
        np.asarray(counts, np.int32),
        filled.astype(np.float32),
        raw.astype(np.float32),
        seen,
        float(dt),
    )


@dataclasses.dataclass
class ColorObservation:
    """The 2-D path's output: silhouette pixels per frame."""

    points: np.ndarray  # [T,N,2] f32, pixels (u right, v down)
    points_mask: np.ndarray  # [T,N] bool
    mask_pixels: np.ndarray  # [T] i32
    kept_frames: dict  # frame index -> rgb, for the overlay strip
    dt: float
    kept_masks: dict = dataclasses.field(default_factory=dict)  # frame index -> [H,W] bool mask


def observe_color(
    frames,
    segmenter: Segmenter | GraphCutSegmenter,
    *,
    dt: float,
    max_points: int = 2048,
    keep: Sequence[int] = (),
    total: int | None = None,
    progress: bool = False,
) -> ColorObservation:
    """Color segmentation over ``frames``; the mask's pixels become 2-D points (subsampled). The
    frames and masks of the ``keep`` indices are kept (a propagated segmenter cannot be asked for
    a frame's mask again out of order)."""
    it = frames
    if progress:
        from tqdm import tqdm

        it = tqdm(frames, total=total, desc="segmentation", unit="frame")
    keep = set(int(k) for k in keep)
    points, pmask, counts, kept, kept_masks = [], [], [], {}, {}
    for t, frame in enumerate(it):
        rgb = frame[0]
        mask = segmenter(rgb, None)
        pts, ok = silhouette_points(mask, max_points=max_points)
        points.append(pts)
        pmask.append(ok)
        counts.append(int(mask.sum()))
        if t in keep:
            kept[t] = np.asarray(rgb).copy()
            kept_masks[t] = mask
    if not points:
        raise ValueError("the recording has no frames")
    return ColorObservation(
        np.stack(points),
        np.stack(pmask),
        np.asarray(counts, np.int32),
        kept,
        float(dt),
        kept_masks,
    )

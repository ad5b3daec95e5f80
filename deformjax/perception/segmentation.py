"""Object segmentation: a color mask from HSV histogram back-projection and a depth mask from a
crop volume, combined (thesis Section 3.2.2, "Non-Rigid Object Detection", Figure 3.7).

How the file is organised:

* :func:`hs_histogram` -- the reference: a hue-saturation histogram of the object's pixels.
* :func:`color_mask`   -- back-projection of that histogram, filtered by a convolution with a disc
  and a threshold (the thesis' "convolution with threshold operation"), then a morphological
  opening and closing.
* :func:`depth_mask`   -- the crop volume: near/far limits on depth and, optionally, a box in
  camera coordinates (needs the intrinsics).
* :class:`Segmenter`   -- the two together. ``Segmenter.from_roi(rgb, roi=...)`` takes the reference
  from a region of interest inside the object on one frame; ``Segmenter.from_sample(rgb, mask)``
  from any image and mask of the object; ``Segmenter.from_color(rgb, color_rgb)`` from the pixels of
  a frame near a known color (what the synthetic world's metadata gives). ``seg(rgb, depth)``
  returns the object mask ``[H,W] bool``; ``depth=None`` gives the color mask alone (the 2-D path).
* :func:`edges_on_mask` / :class:`MaskEdgeFilter` -- beyond the thesis: which edges of a graph
  leave the object mask (they bridge the background), for :func:`deformjax.gng.drop_edges` and
  ``gng.track``'s ``edge_filter``.

Images are RGB ``uint8`` (readers convert from OpenCV's BGR); depth is ``uint16`` sensor units
with ``depth_scale`` metres per unit (0 = no measurement).

Departures from the thesis: it does not give the histogram bins, kernel sizes or threshold; the
defaults below are OpenCV's back-projection tutorial's (30 hue x 32 saturation bins, a 5 px disc,
threshold 50 of 255), plus a 3 px opening/closing and, optionally (``min_area_px > 0``; off by
default: a connected-components pass per frame), dropping connected components smaller than
``min_area_px`` (speckles from background pixels of similar hue, which the thesis mentions for the
towel; the depth crop removes most of them already). Pixels too dark or too grey to have a
meaningful hue (V < ``min_value``, S < ``min_saturation``) are excluded from the reference and
never match.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import cv2
import numpy as np

HUE_RANGE = (0, 180)  # OpenCV's 8-bit hue: degrees / 2
SAT_RANGE = (0, 256)


def _check_rgb(rgb: np.ndarray, name: str = "rgb") -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"{name} must be an RGB image [H,W,3], got shape {rgb.shape}")
    if rgb.dtype != np.uint8:
        raise ValueError(
            f"{name} must be uint8 (0..255), got {rgb.dtype}; convert it first, e.g. (img * "
            "255).astype(np.uint8) for float images in [0,1]"
        )
    return np.ascontiguousarray(
        rgb
    )  # OpenCV needs contiguous rows (views such as img[:, ::-1] are not)


def _check_same_size(rgb: np.ndarray, depth: np.ndarray) -> None:
    if depth.shape[:2] != rgb.shape[:2]:
        raise ValueError(
            f"color {rgb.shape[1]}x{rgb.shape[0]} and depth {depth.shape[1]}x{depth.shape[0]} "
            "differ in size: segmentation needs depth aligned to color (e.g. the "
            "realsense2_camera topic aligned_depth_to_color, or rs.align(rs.stream.color) when "
            "recording)"
        )


def hs_histogram(
    rgb: np.ndarray,
    mask: np.ndarray,
    bins: tuple[int, int] = (30, 32),
    min_saturation: int = 40,
    min_value: int = 40,
) -> np.ndarray:
    """Hue-saturation histogram ``[bins_h, bins_s] float32`` of the pixels of ``rgb`` under
    ``mask``,
    scaled to 0..255 (the reference of the back-projection)."""
    rgb = _check_rgb(rgb)
    mask = np.asarray(mask, bool)
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    usable = mask & (hsv[..., 1] >= min_saturation) & (hsv[..., 2] >= min_value)
    if not usable.any():
        raise ValueError(
            f"the reference region has no colored pixels ({int(mask.sum())} pixels selected, none "
            f"with saturation >= {min_saturation} and value >= {min_value}): pick a region of "
            "interest inside the object, whose color must be saturated enough to separate it from "
            "the scene"
        )
    hist = cv2.calcHist(
        [hsv], [0, 1], usable.astype(np.uint8), list(bins), [*HUE_RANGE, *SAT_RANGE]
    )
    cv2.normalize(hist, hist, 0, 255, cv2.NORM_MINMAX)
    return hist


def color_mask(
    rgb: np.ndarray,
    histogram: np.ndarray,
    *,
    filter_px: int = 5,
    threshold: int = 50,
    morph_px: int = 3,
    min_saturation: int = 40,
    min_value: int = 40,
    min_area_px: int = 0,
) -> np.ndarray:
    """Back-project ``histogram`` onto ``rgb``, convolve with a disc of ``filter_px``, threshold at
    ``threshold`` (0..255) and keep only pixels with evidence of their own, open and close with a
    ``morph_px`` ellipse, drop components smaller
    than ``min_area_px``. Returns ``[H,W] bool``.

    Only the per-pixel evidence (colour conversion, back-projection) is computed on the whole
    frame; the filtering and morphology run on the bounding box of the pixels with evidence plus
    a margin that covers the reach of the disc and of the opening and closing. Outside that box
    the mask is False whatever happens there (a pixel without evidence is never object), so the
    result is the whole frame's: the morphology is integer min/max, and the disc average of the
    default 5 px disc (17 pixels, an odd count) never lands on a rounding tie, so no summation
    order changes a pixel (for a disc with an even pixel count a tie could round either way).
    """
    rgb = _check_rgb(rgb)
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    prob = cv2.calcBackProject([hsv], [0, 1], histogram, [*HUE_RANGE, *SAT_RANGE], 1)
    # Pixels without a meaningful hue carry no evidence (their hue is noise).
    colored = cv2.inRange(hsv, (0, min_saturation, min_value), (255, 255, 255))
    cv2.bitwise_and(prob, colored, dst=prob)
    out = np.zeros(prob.shape, bool)
    bx, by, bw, bh = cv2.boundingRect(prob)
    if bw == 0:
        return out
    reach = max(filter_px, 1) // 2 + 2 * (max(morph_px, 1) // 2) + 2
    H, W = prob.shape
    x0, y0 = max(0, bx - reach), max(0, by - reach)
    x1, y1 = min(W, bx + bw + reach), min(H, by + bh + reach)
    out[y0:y1, x0:x1] = _filtered_evidence(
        np.ascontiguousarray(prob[y0:y1, x0:x1]), filter_px, threshold, morph_px, min_area_px
    )
    return out


def _filtered_evidence(prob, filter_px, threshold, morph_px, min_area_px) -> np.ndarray:
    """:func:`color_mask`'s filtering of the back-projection ``prob [h, w] uint8``."""
    if filter_px > 1:
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (filter_px, filter_px)).astype(
            np.float32
        )
        smooth = cv2.filter2D(prob, -1, disc / disc.sum())
    else:
        smooth = prob
    _, binary = cv2.threshold(smooth, threshold, 255, cv2.THRESH_BINARY)
    # The convolution spreads the object's evidence onto its neighbours; a pixel of another color
    # (zero evidence of its own) next to the object is not the object.
    binary = cv2.bitwise_and(binary, cv2.threshold(prob, 0, 255, cv2.THRESH_BINARY)[1])
    if morph_px > 1:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (morph_px, morph_px))
        binary = cv2.morphologyEx(binary, cv2.MORPH_OPEN, kernel)
        binary = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, kernel)
    if min_area_px > 0:
        binary = remove_small_components(binary, min_area_px)
    return binary > 0


def fill_small_holes(binary: np.ndarray, max_fraction: float) -> np.ndarray:
    """``binary`` with its holes (8-connected regions of False not touching the image border)
    smaller than ``max_fraction`` of its True area set to True.

    The holes are labelled on the mask's bounding box only: a False pixel outside it is joined
    to the image border by a straight line of False pixels, and one on the box's edge to a pixel
    outside it, so a region touching the box's edge touches the border and the regions inside are
    the same as on the whole frame."""
    binary = np.asarray(binary, bool)
    bx, by, bw, bh = cv2.boundingRect(binary.view(np.uint8))  # a view: no whole-frame copy
    if bw == 0:
        return binary
    box = binary[by : by + bh, bx : bx + bw]
    holes = (~box).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(holes, connectivity=8)
    if n <= 1:
        return binary
    x, y, w, h, area = (stats[:, k] for k in range(5))
    inner = (x > 0) & (y > 0) & (x + w < bw) & (y + h < bh)
    small = inner & (area < max_fraction * max(int(np.count_nonzero(box)), 1))
    small[0] = False  # label 0 is the mask itself
    if not small.any():
        return binary
    out = binary.copy()
    out[by : by + bh, bx : bx + bw] |= small[labels]
    return out


def remove_small_components(binary: np.ndarray, min_area_px: int) -> np.ndarray:
    """Zero the 8-connected components of ``binary`` with fewer than ``min_area_px`` pixels."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary.astype(np.uint8), connectivity=8)
    if n <= 1:
        return binary
    keep = stats[:, cv2.CC_STAT_AREA] >= min_area_px
    keep[0] = False
    return np.where(keep[labels], binary, 0).astype(binary.dtype)


def pixel_rays(shape: tuple[int, int], intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel ``((u - cx)/fx, (v - cy)/fy)`` for an ``[H,W]`` image: x = z * rx, y = z * ry."""
    K = check_intrinsics(intrinsics)
    h, w = shape
    rx = (np.arange(w, dtype=np.float32) - K[0, 2]) / K[0, 0]
    ry = (np.arange(h, dtype=np.float32) - K[1, 2]) / K[1, 1]
    return np.broadcast_to(rx[None, :], (h, w)), np.broadcast_to(ry[:, None], (h, w))


def check_intrinsics(intrinsics) -> np.ndarray:
    K = np.asarray(intrinsics, np.float64)
    if K.shape != (3, 3) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(
            "intrinsics must be a 3x3 camera matrix [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > "
            f"0, got {K.tolist() if K.size <= 9 else K.shape}"
        )
    return K


def depth_mask(
    depth: np.ndarray,
    depth_scale: float,
    depth_range: tuple[float, float] | None = None,
    box_m: Sequence[float] | None = None,
    intrinsics: np.ndarray | None = None,
) -> np.ndarray:
    """The crop volume (Section 3.2.2): valid depth (non-zero) with ``near <= z <= far`` metres and,
    when ``box_m = (x_min, x_max, y_min, y_max, z_min, z_max)`` is given, inside that camera-frame
    box (x right, y down, z forward, metres; needs ``intrinsics``). Returns ``[H,W] bool``."""
    depth = np.ascontiguousarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a single-channel image [H,W], got shape {depth.shape}")
    if not depth_scale or depth_scale <= 0:
        raise ValueError(
            "depth_scale must be the metres per depth unit (> 0, e.g. 0.001 for millimetres), got "
            f"{depth_scale!r}"
        )
    if depth_range is None and box_m is None:
        return depth > 0
    if box_m is None and depth.dtype == np.uint16:
        # near <= z <= far on the integer units directly (one cv2 pass; 0 is never inside).
        lo = max(1, int(np.ceil(depth_range[0] / depth_scale - 1e-6)))
        hi = min(65535, int(np.floor(depth_range[1] / depth_scale + 1e-6)))
        return cv2.inRange(depth, lo, hi) > 0 if lo <= hi else np.zeros(depth.shape, bool)
    valid = depth > 0
    z = depth.astype(np.float32) * np.float32(depth_scale)
    if depth_range is not None:
        near, far = depth_range
        valid &= (z >= near) & (z <= far)
    if box_m is not None:
        if intrinsics is None:
            raise ValueError("box_m (a camera-frame crop box) needs the camera intrinsics")
        x0, x1, y0, y1, z0, z1 = (float(v) for v in box_m)
        rx, ry = pixel_rays(depth.shape, intrinsics)
        x, y = z * rx, z * ry
        valid &= (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1) & (z >= z0) & (z <= z1)
    return valid


def roi_mask(shape: tuple[int, int], roi: Sequence[int]) -> np.ndarray:
    """``[H,W] bool`` of the rectangle ``roi = (x, y, w, h)`` (pixels); checks it lies in the
    image.
    """
    try:
        x, y, w, h = (int(v) for v in roi)
    except (TypeError, ValueError):
        raise ValueError(f"roi must be (x, y, w, h) in pixels, got {roi!r}") from None
    H, W = shape
    if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > W or y + h > H:
        raise ValueError(
            f"roi (x={x}, y={y}, w={w}, h={h}) must be a non-empty rectangle inside the {W}x{H} "
            "image"
        )
    mask = np.zeros(shape, bool)
    mask[y : y + h, x : x + w] = True
    return mask


@dataclasses.dataclass(frozen=True, eq=False)
class Segmenter:
    """Color (HSV back-projection) and depth (crop volume) segmentation of the object, combined by
    AND as in Section 3.2.2: the depth crop removes background pixels of similar color, the color
    mask removes the table, the hand and everything else inside the volume.

    Build it with :meth:`from_roi`, :meth:`from_sample` or :meth:`from_color`; call it on frames.
    Fields: the reference ``histogram``; the crop volume (``depth_range`` m, ``box_m``,
    ``depth_scale``, ``intrinsics``); the color-mask parameters (see :func:`color_mask`);
    ``keep_missing_depth`` and ``max_hole_fraction`` (see :meth:`__call__`).
    """

    histogram: np.ndarray
    depth_range: tuple[float, float] | None = None
    box_m: tuple[float, ...] | None = None
    depth_scale: float | None = None
    intrinsics: np.ndarray | None = None
    filter_px: int = 5
    threshold: int = 50
    morph_px: int = 3
    min_saturation: int = 40
    min_value: int = 40
    min_area_px: int = 0
    keep_missing_depth: bool = True
    max_hole_fraction: float = 0.25

    # --- construction -------------------------------------------------------------------------
    @classmethod
    def from_sample(
        cls,
        rgb: np.ndarray,
        mask: np.ndarray,
        *,
        bins: tuple[int, int] = (30, 32),
        depth_range=None,
        box_m=None,
        depth_scale=None,
        intrinsics=None,
        **params,
    ) -> Segmenter:
        """Reference histogram from the pixels of ``rgb`` under ``mask`` (an image of the
        object).
        """
        min_s = params.get("min_saturation", cls.min_saturation)
        min_v = params.get("min_value", cls.min_value)
        hist = hs_histogram(rgb, mask, bins, min_saturation=min_s, min_value=min_v)
        if (depth_range is not None or box_m is not None) and depth_scale is None:
            raise ValueError(
                "depth_range / box_m are in metres: pass depth_scale (metres per depth unit)"
            )
        if box_m is not None and intrinsics is None:
            raise ValueError("box_m (a camera-frame crop box) needs the camera intrinsics")
        if depth_range is not None:
            near, far = (float(v) for v in depth_range)
            if not 0 <= near < far:
                raise ValueError(
                    f"depth_range must be (near_m, far_m) with 0 <= near < far, got {depth_range}"
                )
            depth_range = (near, far)
        return cls(
            histogram=hist,
            depth_range=depth_range,
            box_m=None if box_m is None else tuple(float(v) for v in box_m),
            depth_scale=None if depth_scale is None else float(depth_scale),
            intrinsics=None if intrinsics is None else check_intrinsics(intrinsics),
            **params,
        )

    @classmethod
    def from_roi(cls, rgb: np.ndarray, roi: Sequence[int], **kwargs) -> Segmenter:
        """Reference from the region of interest ``roi = (x, y, w, h)`` (pixels) of ``rgb``; pick a
        rectangle inside the object. Other arguments as :meth:`from_sample`."""
        rgb = _check_rgb(rgb)
        return cls.from_sample(rgb, roi_mask(rgb.shape[:2], roi), **kwargs)

    @classmethod
    def from_color(
        cls,
        rgb: np.ndarray,
        color_rgb: Sequence[float],
        *,
        hue_tol_deg: float = 12.0,
        sat_tol: int = 70,
        **kwargs,
    ) -> Segmenter:
        """Reference from the pixels of ``rgb`` whose hue is within ``hue_tol_deg`` and saturation
        within ``sat_tol`` of ``color_rgb`` (0..255 or 0..1 floats), e.g. the object color the
        synthetic world reports. Taking real pixels (not the nominal color) keeps the shading."""
        rgb = _check_rgb(rgb)
        c = np.asarray(color_rgb, np.float64).reshape(3)
        if c.max() <= 1.0:
            c = c * 255.0
        c_hsv = cv2.cvtColor(np.clip(c, 0, 255).astype(np.uint8)[None, None], cv2.COLOR_RGB2HSV)[
            0, 0
        ]
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV).astype(np.int32)
        dh = np.abs(hsv[..., 0] - int(c_hsv[0]))
        dh = np.minimum(dh, 180 - dh) * 2.0  # degrees, circular
        near = (dh <= hue_tol_deg) & (np.abs(hsv[..., 1] - int(c_hsv[1])) <= sat_tol)
        if near.sum() < 10:
            raise ValueError(
                f"no pixels of the frame are near the object color {tuple(c.round())} (hue "
                f"{2 * int(c_hsv[0])} deg): is the object in view? else give a --roi"
            )
        return cls.from_sample(rgb, near, **kwargs)

    # --- use -------------------------------------------------------------------------------------
    def color(self, rgb: np.ndarray) -> np.ndarray:
        """The color mask alone ``[H,W] bool``."""
        return color_mask(
            rgb,
            self.histogram,
            filter_px=self.filter_px,
            threshold=self.threshold,
            morph_px=self.morph_px,
            min_saturation=self.min_saturation,
            min_value=self.min_value,
            min_area_px=self.min_area_px,
        )

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """The depth (crop-volume) mask alone ``[H,W] bool``."""
        if self.depth_scale is None:  # no crop volume: only drop pixels without a measurement
            return np.asarray(depth) > 0
        return depth_mask(depth, self.depth_scale, self.depth_range, self.box_m, self.intrinsics)

    def __call__(self, rgb: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
        """Object mask ``[H,W] bool``: color AND depth (``depth=None``: color only).

        With ``keep_missing_depth`` (default) pixels without a depth measurement (0) are judged
        by color alone: no measurement is no evidence against the object, and deprojection drops
        them anyway (:func:`~deformjax.perception.cloud.point_cloud`), so the cloud is the same;
        only the 2-D mask keeps the object's full silhouette.

        Holes enclosed by the mask and smaller than ``max_hole_fraction`` of its area are filled
        (beyond the thesis): a specular highlight has lost the object's hue, so back-projection
        drops it although depth sees the object there. 0 turns this off."""
        rgb = _check_rgb(rgb)
        mask = self.color(rgb)
        if depth is not None:
            depth = np.asarray(depth)
            _check_same_size(rgb, depth)
            inside = self.depth(depth)
            if self.keep_missing_depth:
                inside |= depth == 0
            mask &= inside
        if self.max_hole_fraction > 0:
            mask = fill_small_holes(mask, self.max_hole_fraction)
        return mask


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def _on_mask(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Whether the pixels nearest to ``uv [..., 2]`` are mask pixels (off the image: no)."""
    H, W = mask.shape
    col, row = np.round(uv[..., 0]).astype(np.int64), np.round(uv[..., 1]).astype(np.int64)
    ok = np.isfinite(uv).all(-1) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    out = np.zeros(uv.shape[:-1], bool)
    out[ok] = mask[row[ok], col[ok]]
    return out


def edges_on_mask(
    mask: np.ndarray,
    positions: np.ndarray,
    adjacency: np.ndarray,
    *,
    samples: int = 3,
    tolerance_px: int = 0,
    intrinsics: np.ndarray | None = None,
) -> np.ndarray:
    """``bool [M, M]``: the edges of a graph that stay on the object mask, to keep.

    An edge is kept when each of ``samples`` points evenly spaced along it (``k / (samples + 1)``
    of the way, k = 1..samples: the midpoint for 1) falls on a pixel of ``mask [H, W]`` dilated
    by ``tolerance_px``; an edge across the background (around a pressing finger, across a slit
    between two lobes) has such a point off the object and is marked False, for
    :func:`deformjax.gng.drop_edges`. Beyond the thesis, whose edges go only by age. Points are
    ``positions [M, 2]`` pixels ``(u, v)``, or ``[M, 3]`` camera-frame points projected with the
    3x3 ``intrinsics``. Entries that are not edges are True (nothing to drop).
    """
    mask = np.asarray(mask, bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be [H, W] bool, got shape {mask.shape}")
    positions = np.asarray(positions, np.float64)
    adjacency = np.asarray(adjacency, bool)
    m = positions.shape[0]
    if positions.ndim != 2 or adjacency.shape != (m, m):
        raise ValueError(
            f"positions must be [M, D] and adjacency [M, M], got {positions.shape} and "
            f"{adjacency.shape}"
        )
    if samples < 1:
        raise ValueError(f"samples must be at least 1 (the midpoint), got {samples}")
    if positions.shape[1] == 3:
        if intrinsics is None:
            raise ValueError(
                "3-D node positions need the camera's 3x3 intrinsics to be projected onto the "
                "mask; pass intrinsics="
            )
        k = check_intrinsics(intrinsics)
        z = positions[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack(
                [k[0, 0] * positions[:, 0] / z + k[0, 2], k[1, 1] * positions[:, 1] / z + k[1, 2]],
                axis=1,
            )
        uv[~(z > 0)] = np.nan
    elif positions.shape[1] == 2:
        uv = positions
    else:
        raise ValueError(f"positions must be 2-D pixels or 3-D points, got D={positions.shape[1]}")
    if tolerance_px > 0:
        size = 2 * int(tolerance_px) + 1
        ell = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
        mask = cv2.dilate(mask.astype(np.uint8), ell) > 0
    keep = np.ones((m, m), bool)
    a, b = np.nonzero(np.triu(adjacency, 1))
    if a.size == 0:
        return keep
    f = np.arange(1, samples + 1, dtype=np.float64)[None, :, None] / (samples + 1)
    along = uv[a][:, None, :] + f * (uv[b] - uv[a])[:, None, :]
    on = _on_mask(mask, along).all(axis=1)
    keep[a, b] = keep[b, a] = on
    return keep


@dataclasses.dataclass
class MaskEdgeFilter:
    """``edge_filter(t, state)`` for :func:`deformjax.gng.track`: after frame t's ADAPTATION,
    drop the edges that leave frame t's object mask (:func:`edges_on_mask`).

    ``masks``: the masks ``[H, W] bool`` as a sequence indexed by track frame (a
    :class:`~deformjax.perception.flow.MaskLog` included) or a callable ``t -> mask``; a frame
    whose mask is ``None`` or empty keeps its edges. ``samples``, ``tolerance_px`` and
    ``intrinsics`` (3-D graphs) are :func:`edges_on_mask`'s. ``dropped`` maps each frame to the
    number of edges dropped there.
    """

    masks: object
    samples: int = 3
    tolerance_px: int = 0
    intrinsics: np.ndarray | None = None
    dropped: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if not (hasattr(self.masks, "__getitem__") or callable(self.masks)):
            raise TypeError(
                f"masks must be a sequence of [H, W] masks or a callable t -> mask, got "
                f"{type(self.masks).__name__}"
            )

    def __call__(self, t: int, state) -> np.ndarray | None:
        # indexing first: a MaskLog is both indexable (its masks) and callable (a segmenter)
        mask = self.masks[t] if hasattr(self.masks, "__getitem__") else self.masks(t)
        if mask is None or not np.any(mask):
            return None
        positions = np.asarray(state.positions)
        adjacency = np.asarray(state.adjacency) & np.asarray(state.node_mask)[:, None]
        keep = edges_on_mask(
            mask,
            positions,
            adjacency,
            samples=self.samples,
            tolerance_px=self.tolerance_px,
            intrinsics=self.intrinsics,
        )
        self.dropped[t] = int((~keep).sum() // 2)
        return keep

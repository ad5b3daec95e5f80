"""Segmentation that holds on real frames: a two-class colour model refined by graph cut and
propagated from frame to frame (beyond the thesis; its HSV back-projection of Section 3.2.2 is
:class:`~deformjax.perception.segmentation.Segmenter`).

Real side views shade the object (its lower third is much darker than its top) and light the
background with a similar hue, so a fixed colour reference either loses the shaded part or takes
background with it. Here:

* :class:`ColorModel` -- two histograms, object and background, over normalised chromaticity
  ``(r, g) = (R, G) / (R + G + B)`` (shading scales R, G and B together and leaves it unchanged)
  and a coarse brightness axis (so dark background and shaded object, whose chromaticity is noisy,
  are still told apart); a pixel's evidence is the log-likelihood ratio of the two.
* :class:`GraphCutSegmenter` -- per frame:

  1. a crop around the previous mask (its bounding box plus ``margin_px``; on the first frame the
     object-coloured region connected to the ROI): graph cut costs per pixel;
  2. an initial labelling for ``cv2.grabCut`` in mask mode from the previous mask and the colour
     model: well inside the previous mask (``shrink_px``) and object-coloured, sure object; near
     it, probable object or background by colour (the previous object stays probable object
     whatever its colour: the cut decides); farther than ``grow_px``, sure
     background; the manipulator -- pixels of the pusher's colour, the disc of its detected ball
     (:mod:`~deformjax.perception.pusher`), a strip for the rod behind it (``pusher_rod``) and
     any ``exclude`` pixels -- sure background (a grey rod has no colour of its own to go by,
     and where the object closes around it the slit would otherwise be a hole the cut fills);
  3. ``cv2.grabCut`` (Rother, Kolmogorov and Blake 2004, "GrabCut": colour GMMs and a min-cut
     with contrast-sensitive smoothness) on a copy scaled to about ``graph_pixels`` pixels;
  4. the boundary re-decided at full resolution in a band around the upsampled cut, each pixel by
     its colour between the local object and background means (a matting-style alpha);
  5. the largest connected component, its small holes filled, the manipulator removed.

  The result is the next frame's prior, so a changing shape and changing lighting are followed.
  The first frame starts from the ROI (sure object) with the colour model learned there; the model
  is then re-learned from the first frame's whole mask and the first frame segmented again with
  that mask as its prior until the mask settles.

A :class:`GraphCutSegmenter` keeps the previous mask between calls: call it on the frames in order
(``reset()`` starts again from the ROI). With depth, the mask is ANDed with a depth crop as the
thesis' method does (:func:`~deformjax.perception.segmentation.depth_mask`).

Departures from GrabCut as published: it is interactive and iterates to convergence on one image;
here the user's rectangle is replaced by the previous frame's mask, one iteration is run per frame
(the prior is already close), and the cut is computed at reduced resolution with a full-resolution
boundary (the cut's cost grows with the pixel count, the boundary's accuracy is what the
silhouette scores measure).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence

import cv2
import numpy as np

from deformjax.perception.pusher import BallColor, ball_color_mask, detect_ball
from deformjax.perception.segmentation import Segmenter, _check_rgb, depth_mask, roi_mask


def chromaticity_features(rgb: np.ndarray, bins: int, value_bins: int) -> np.ndarray:
    """``int32 [H, W]`` histogram cell of each pixel: ``(r, g)`` chromaticity in ``bins`` x ``bins``
    cells and brightness ``max(R, G, B)`` in ``value_bins`` cells, raveled."""
    red, green, blue = cv2.split(np.ascontiguousarray(rgb))
    total = cv2.add(cv2.add(red, green, dtype=cv2.CV_32F), blue, dtype=cv2.CV_32F) + 1.0
    r = cv2.multiply(red, bins, dtype=cv2.CV_32F) / total  # < bins: R < R + G + B + 1
    g = cv2.multiply(green, bins, dtype=cv2.CV_32F) / total
    v = (cv2.max(cv2.max(red, green), blue).astype(np.int32) * value_bins) >> 8
    return (r.astype(np.int32) * bins + g.astype(np.int32)) * value_bins + v


@dataclasses.dataclass(frozen=True, eq=False)
class ColorModel:
    """Object / background colour histograms; ``log_ratio [bins * bins * value_bins]`` is
    ``log p(colour | object) - log p(colour | background)`` per histogram cell."""

    log_ratio: np.ndarray
    bins: int = 32
    value_bins: int = 4

    @classmethod
    def learn(
        cls,
        rgb: np.ndarray,
        object_mask: np.ndarray,
        background_mask: np.ndarray,
        bins: int = 32,
        value_bins: int = 4,
        prior_count: float = 1.0,
    ) -> ColorModel:
        """Histograms of the pixels under ``object_mask`` and ``background_mask``, each smoothed
        with a 3x3 box over chromaticity and with ``prior_count`` added to every cell (unseen
        colours get ratio ~0: no evidence either way)."""
        rgb = _check_rgb(rgb)
        obj, bg = np.asarray(object_mask, bool), np.asarray(background_mask, bool)
        if obj.sum() < 20 or bg.sum() < 20:
            raise ValueError(
                f"the colour model needs object and background pixels ({int(obj.sum())} object, "
                f"{int(bg.sum())} background); pick an ROI inside the object that leaves "
                f"background around it"
            )
        cells = chromaticity_features(rgb, bins, value_bins)
        n = bins * bins * value_bins

        def hist(m):
            h = np.bincount(cells[m], minlength=n).astype(np.float32).reshape(bins, bins, -1)
            h = cv2.blur(h, (3, 3), borderType=cv2.BORDER_CONSTANT).reshape(-1) + prior_count
            return h / h.sum()

        return cls(np.log(hist(obj) / hist(bg)).astype(np.float32), bins, value_bins)

    def log_likelihood_ratio(self, rgb: np.ndarray) -> np.ndarray:
        """``float32 [H, W]`` object-vs-background evidence of each pixel of ``rgb``."""
        return self.log_ratio[chromaticity_features(rgb, self.bins, self.value_bins)]


def largest_component_filled(mask: np.ndarray, max_hole_frac: float = 0.01) -> np.ndarray:
    """The largest 8-connected component of ``mask`` with its holes smaller than
    ``max_hole_frac`` of its area filled (``bool``). Small holes are shading or specular spots;
    a large one is real (a slit closing over the finger), and stays open."""
    m = mask.astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return np.zeros(mask.shape, bool)
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    one = labels == k
    # Holes are labelled on the component's bounding box: a background pixel outside it reaches
    # the image border in a straight line, so a region touching the box's edge touches the
    # border, and the regions inside the box are those of the whole image.
    x, y, w, h, area = (int(v) for v in stats[k])
    box = one[y : y + h, x : x + w]
    holes = (~box).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(holes, connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    small = stats[:, cv2.CC_STAT_AREA] < max_hole_frac * area
    small[border] = False
    small[0] = False
    box |= small[labels]
    return one


def _connected_to(mask: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """The 8-connected components of ``mask`` that touch ``seed`` (``bool``)."""
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[np.unique(labels[seed & mask])] = True
    keep[0] = False
    return keep[labels]


def _disc(shape, cx, cy, r):
    """``bool [h, w]``: the pixels within ``r`` of ``(cx, cy)``, tested on the disc's bounding
    box only (every pixel outside it is farther than ``r``)."""
    h, w = shape
    out = np.zeros((h, w), bool)
    x0, x1 = max(0, int(np.floor(cx - r))), min(w, int(np.ceil(cx + r)) + 1)
    y0, y1 = max(0, int(np.floor(cy - r))), min(h, int(np.ceil(cy + r)) + 1)
    if x0 < x1 and y0 < y1:
        yy, xx = np.ogrid[y0:y1, x0:x1]
        out[y0:y1, x0:x1] = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
    return out


ROD_DIRECTIONS = ("up", "down", "left", "right")


def _rod(shape, cx, cy, width, direction) -> np.ndarray:
    """``bool [h, w]``: a strip ``width`` px wide from ``(cx, cy)`` to the image's edge in
    ``direction`` (the finger's rod behind its ball)."""
    h, w = shape
    out = np.zeros((h, w), bool)
    lo_x, hi_x = max(0, int(round(cx - width / 2))), max(0, int(round(cx + width / 2)) + 1)
    lo_y, hi_y = max(0, int(round(cy - width / 2))), max(0, int(round(cy + width / 2)) + 1)
    x, y = max(0, int(round(cx))), max(0, int(round(cy)))
    if direction == "up":
        out[:y, lo_x:hi_x] = True
    elif direction == "down":
        out[y:, lo_x:hi_x] = True
    elif direction == "left":
        out[lo_y:hi_y, :x] = True
    else:
        out[lo_y:hi_y, x:] = True
    return out


def _window_sums(crop: np.ndarray, side: np.ndarray, ys, xs, radius: int):
    """``(count [K], colour sum [K, 3])`` (``float32``) of the pixels of ``side [h, w] uint8``
    (0/1) and of their colours in ``crop [h, w, 3]`` over the ``2 radius + 1`` square around
    each pixel ``(ys, xs)`` (``cv2.boxFilter``'s default border). One box filter of the uint8
    planes into float32: the sums are integers below 2**24, exact, with no float copy of the
    crop."""
    planes = cv2.merge([side, cv2.copyTo(crop, side)])  # [h, w, 4]: side, its colours
    k = 2 * int(radius) + 1
    sums = cv2.boxFilter(planes, cv2.CV_32F, (k, k), normalize=False)[ys, xs]
    return sums[:, 0], sums[:, 1:]


def _refine_boundary(crop: np.ndarray, soft: np.ndarray, band_px: int) -> np.ndarray:
    """Full-resolution boundary of a mask upsampled from the coarse graph cut.

    ``soft [h, w]`` is the coarse mask linearly upsampled (1 inside, 0 outside). In a band of
    ``band_px`` around its 0.5 level each pixel is given to the side whose local mean colour it is
    closer to along the line between the two means (its alpha, as in alpha matting, above 0.5:
    object): a blurred edge's mixed pixels then split at the half-way point, where a chromaticity
    test would give them all to the brighter side. Elsewhere, and where a side has no pixels
    nearby, the coarse decision stands.
    """
    inside = soft > 0.5
    k = 2 * band_px + 1
    ell = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    core = cv2.erode(inside.astype(np.uint8), ell)
    far = 1 - cv2.dilate(inside.astype(np.uint8), ell)
    ys, xs = np.nonzero((core == 0) & (far == 0))
    if ys.size == 0:
        return inside
    n_in, sum_in = _window_sums(crop, core, ys, xs, 2 * band_px)
    n_out, sum_out = _window_sums(crop, far, ys, xs, 2 * band_px)
    mu_in = sum_in / np.maximum(n_in, 1)[:, None]
    mu_out = sum_out / np.maximum(n_out, 1)[:, None]
    d = mu_in - mu_out
    dd = np.einsum("ij,ij->i", d, d)
    f = crop[ys, xs].astype(np.float32)
    alpha = np.einsum("ij,ij->i", f - mu_out, d) / np.maximum(dd, 1.0)
    decided = (n_in > 0) & (n_out > 0) & (dd >= 100.0)
    out = inside.copy()
    out[ys[decided], xs[decided]] = alpha[decided] > 0.5
    return out


@dataclasses.dataclass(eq=False)
class GraphCutSegmenter:
    """The propagated graph-cut segmentation of the module docstring (stateful: frames in order).

    Build it with :meth:`from_roi`, :meth:`from_sample` or :meth:`from_color`. Fields: the
    ``model`` (:class:`ColorModel`); ``initial``, the first frame's sure-object pixels (the ROI);
    the crop ``margin_px``; ``shrink_px`` / ``grow_px``, how far inside the previous mask a pixel is
    sure object and how far outside it the object may grow in one frame; ``iterations`` of
    ``cv2.grabCut`` and ``graph_pixels``, the size the crop is scaled to for it; ``first_passes``,
    how many times at most the first frame is segmented again with its own mask as the prior (it
    stops when the mask settles); the manipulator's
    colour (``pusher_color``, ``None``: no manipulator), the margin around its detected ball
    (``pusher_margin_px``) and the rod that holds the ball (``pusher_rod``: the direction it
    leaves the ball in the image, ``None`` for none; ``pusher_rod_width`` times the ball's radius
    wide), both sure background; the depth crop (``depth_range`` m, ``depth_scale``; see
    :func:`~deformjax.perception.segmentation.depth_mask`); the ``seed`` OpenCV's random number
    generator is set to before each ``cv2.grabCut`` (its k-means initialisation draws from it), so
    that a frame's mask depends on nothing but its inputs.
    """

    model: ColorModel
    initial: np.ndarray
    margin_px: int = 40
    shrink_px: int = 12
    grow_px: int = 12
    iterations: int = 1
    graph_pixels: int = 8000
    first_passes: int = 4
    pusher_color: BallColor | None = dataclasses.field(default_factory=lambda: BallColor.of("red"))
    pusher_margin_px: float = 3.0
    pusher_rod: str | None = "up"
    pusher_rod_width: float = 0.5
    depth_range: tuple[float, float] | None = None
    depth_scale: float | None = None
    seed: int = 0
    previous: np.ndarray | None = None

    def __post_init__(self):
        if self.pusher_rod is not None and self.pusher_rod not in ROD_DIRECTIONS:
            raise ValueError(
                f"pusher_rod must be one of {', '.join(ROD_DIRECTIONS)} or None, got "
                f"{self.pusher_rod!r}"
            )
        self._first_model = self.model

    @classmethod
    def from_sample(
        cls,
        rgb: np.ndarray,
        object_mask: np.ndarray,
        *,
        pusher_color: BallColor | str | Sequence[float] | None = "red",
        background_margin_px: int | None = None,
        **params,
    ) -> GraphCutSegmenter:
        """The colour model from the first frame ``rgb``: object = ``object_mask`` (pixels surely
        on the object, e.g. a rectangle inside it), background = everything farther than
        ``background_margin_px`` from their bounding box (default: the box's larger side, so the
        rest of the object is not taken as background). The manipulator's pixels are never taken
        as object."""
        rgb = _check_rgb(rgb)
        inside = np.asarray(object_mask, bool)
        if inside.shape != rgb.shape[:2]:
            raise ValueError(
                f"the object sample mask is {inside.shape[1]}x{inside.shape[0]} but the frame is "
                f"{rgb.shape[1]}x{rgb.shape[0]}"
            )
        color = None if pusher_color is None else BallColor.of(pusher_color)
        if color is not None:
            of_pusher = ball_color_mask(rgb, color) & inside
            if of_pusher.sum() >= 0.5 * inside.sum():
                # The object itself has the pusher's colour: colour cannot tell them apart.
                warnings.warn(
                    f"the object sample has the pusher's colour (hue {color.hue_deg:.0f} deg) in "
                    f"{of_pusher.sum()} of {inside.sum()} pixels, so the pusher is not cut out "
                    f"by colour; name the pusher's colour if it differs",
                    stacklevel=2,
                )
                color = None
            else:
                inside = inside & ~of_pusher
        ys, xs = np.nonzero(inside)
        if xs.size < 20:
            raise ValueError(
                f"the object sample has {xs.size} pixels (of another colour than the pusher); "
                f"pick a region of interest inside the object"
            )
        x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
        m = max(x1 - x0, y1 - y0) if background_margin_px is None else int(background_margin_px)
        bg = np.ones(inside.shape, bool)
        bg[max(0, y0 - m) : y1 + m, max(0, x0 - m) : x1 + m] = False
        model = ColorModel.learn(rgb, inside, bg)
        if depth_range := params.get("depth_range"):
            near, far = (float(v) for v in depth_range)
            if not 0 <= near < far or params.get("depth_scale") is None:
                raise ValueError(
                    f"depth_range must be (near_m, far_m) with 0 <= near < far, with depth_scale "
                    f"(metres per depth unit), got {depth_range} and {params.get('depth_scale')}"
                )
            params["depth_range"] = (near, far)
        return cls(model=model, initial=inside, pusher_color=color, **params)

    @classmethod
    def from_roi(cls, rgb: np.ndarray, roi: Sequence[int], **kwargs) -> GraphCutSegmenter:
        """:meth:`from_sample` with the rectangle ``roi = (x, y, w, h)`` (pixels, inside the
        object on the first frame)."""
        rgb = _check_rgb(rgb)
        return cls.from_sample(rgb, roi_mask(rgb.shape[:2], roi), **kwargs)

    @classmethod
    def from_color(cls, rgb: np.ndarray, color_rgb: Sequence[float], **kwargs) -> GraphCutSegmenter:
        """:meth:`from_sample` with the largest blob of pixels near the colour ``color_rgb`` (as
        :meth:`Segmenter.from_color <deformjax.perception.segmentation.Segmenter.from_color>`
        selects them), eroded so that only its inside is taken as surely object."""
        rgb = _check_rgb(rgb)
        hsv_ref = Segmenter.from_color(rgb, color_rgb)
        blob = largest_component_filled(hsv_ref.color(rgb)).astype(np.uint8)
        sure = cv2.erode(blob, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9))) > 0
        return cls.from_sample(rgb, sure if sure.sum() >= 20 else blob > 0, **kwargs)

    def reset(self) -> None:
        """Forget the previous mask (and the colour model re-learned on the first frame): the next
        call starts again from the first frame's sample."""
        self.previous = None
        self.model = self._first_model

    def _pusher_disc(self, crop: np.ndarray) -> tuple[np.ndarray, tuple[float, float, float]]:
        """The manipulator inside ``crop``: pixels of its colour (dilated by 1 px) and the disc
        of its detected ball widened by ``pusher_margin_px`` (``(cx, cy, r)``, ``r = 0`` when no
        ball is seen)."""
        if self.pusher_color is None:
            return np.zeros(crop.shape[:2], bool), (0.0, 0.0, 0.0)
        colour = ball_color_mask(crop, self.pusher_color).astype(np.uint8)
        colour = cv2.dilate(colour, np.ones((3, 3), np.uint8)) > 0
        c, r, ok = detect_ball(crop, self.pusher_color)
        disc = (float(c[0]), float(c[1]), r + self.pusher_margin_px) if ok else (0.0, 0.0, 0.0)
        return colour, disc

    def _segment_crop(
        self, crop: np.ndarray, prior: np.ndarray, first: bool, never: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(object, manipulator)`` masks of ``crop``; ``prior`` is the previous mask there."""
        h, w = prior.shape
        llr = self.model.log_likelihood_ratio(crop)
        colour, (cx, cy, cr) = self._pusher_disc(crop)
        pusher = colour | _disc((h, w), cx, cy, cr) if cr > 0 else colour
        if cr > 0 and self.pusher_rod is not None:
            pusher |= _rod((h, w), cx, cy, self.pusher_rod_width * cr, self.pusher_rod)
        if never is not None:
            pusher = pusher | never
        # Graph cut on a copy scaled to about graph_pixels pixels (its cost grows with the pixel
        # count), then the boundary re-decided at full resolution in a band around it.
        scale = min(1.0, float(np.sqrt(self.graph_pixels / (h * w))))
        size = (max(8, round(w * scale)), max(8, round(h * scale)))
        sx = size[0] / w
        small = cv2.resize(crop, size, interpolation=cv2.INTER_AREA)
        llr_s = cv2.resize(llr, size, interpolation=cv2.INTER_AREA)
        prior_s = cv2.resize(prior.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST)
        pusher_s = cv2.resize(pusher.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
        if first:  # prior = the ROI: sure object; the rest by colour
            sure_fg = prior_s > 0
            reach = np.ones(sure_fg.shape, bool)
        else:
            k = 2 * max(1, round(self.shrink_px * sx)) + 1
            ell = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
            sure_fg = (cv2.erode(prior_s, ell) > 0) & (llr_s > 0)
            k = 2 * max(1, round(self.grow_px * sx)) + 1
            ell = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
            reach = cv2.dilate(prior_s, ell) > 0
        gc = np.full(sure_fg.shape, cv2.GC_BGD, np.uint8)
        gc[reach & (llr_s <= 0)] = cv2.GC_PR_BGD
        gc[reach & (llr_s > 0)] = cv2.GC_PR_FGD
        if not first:
            # The previous object stays probable object where its colour is doubtful (the
            # shaded parts): the cut decides, not colour alone.
            gc[(prior_s > 0) & (llr_s <= 0)] = cv2.GC_PR_FGD
        gc[sure_fg] = cv2.GC_FGD
        gc[pusher_s] = cv2.GC_BGD
        # GC_FGD = 1 and GC_PR_FGD = 3 are the odd labels: object, sure or probable
        if not (gc & 1).any():
            return np.zeros((h, w), bool), pusher
        if np.count_nonzero((gc & 1) == 0) >= 10:
            bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
            bgr = cv2.cvtColor(small, cv2.COLOR_RGB2BGR)
            cv2.setRNGSeed(self.seed)  # grabCut's k-means draws from OpenCV's global RNG
            cv2.grabCut(bgr, gc, None, bgd, fgd, self.iterations, cv2.GC_INIT_WITH_MASK)
        coarse = (gc & 1).astype(np.float32)
        soft = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR)
        if scale >= 1.0:
            fg = soft > 0.5
        else:
            fg = _refine_boundary(crop, soft, round(1.0 / scale))
        return fg & ~pusher, pusher

    def __call__(
        self,
        rgb: np.ndarray,
        depth: np.ndarray | None = None,
        exclude: np.ndarray | None = None,
    ) -> np.ndarray:
        """Object mask ``[H, W] bool`` of this frame (the next call's prior). ``exclude [H, W]
        bool``: pixels that are never object (the manipulator found otherwise, e.g. the RGB-D
        fingertip marker boxes), sure background like the pusher's colour."""
        rgb = _check_rgb(rgb)
        H, W = rgb.shape[:2]
        if exclude is not None:
            exclude = np.asarray(exclude, bool)
            if exclude.shape != (H, W):
                raise ValueError(
                    f"exclude mask is {exclude.shape[1]}x{exclude.shape[0]}, the frame {W}x{H}"
                )
        first = self.previous is None
        if self.initial.shape != (H, W):
            raise ValueError(
                f"frame is {W}x{H} but the segmenter was set up on a "
                f"{self.initial.shape[1]}x{self.initial.shape[0]} frame"
            )
        prior_full = self.initial if first else self.previous
        region = prior_full
        if first:
            # The object's extent is not known yet: the crop is around the object-coloured
            # region connected to the sample (plus the margin), which holds the whole object.
            region = _connected_to(self.model.log_likelihood_ratio(rgb) > 0, prior_full) | region
        bx, by, bw, bh = cv2.boundingRect(region.view(np.uint8))
        if bw == 0:  # lost: start again from the first frame's sample next frame
            self.previous = None
            return np.zeros((H, W), bool)
        m = self.margin_px
        box = (bx - m, by - m, bx + bw + m, by + bh + m)
        x0, y0 = max(0, int(box[0])), max(0, int(box[1]))
        x1, y1 = min(W, int(box[2])), min(H, int(box[3]))
        crop = rgb[y0:y1, x0:x1]
        never = None if exclude is None else exclude[y0:y1, x0:x1]
        fg, pusher = self._segment_crop(crop, prior_full[y0:y1, x0:x1], first, never)
        mask = np.zeros((H, W), bool)
        mask[y0:y1, x0:x1] = largest_component_filled(fg) & ~pusher
        if first and mask.any():
            # Re-learn the colour model from the whole first-frame object against everything
            # beyond grow_px of it (the background right around the object matters most).
            k = 2 * self.grow_px + 1
            ring = cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
            self.model = ColorModel.learn(rgb, mask, ~ring, self.model.bins, self.model.value_bins)
            # ... and segment the first frame again with its own mask as the prior, as every
            # later frame is (the ROI alone is a weak prior for the object's far parts), until
            # the mask settles (at most first_passes times).
            for _ in range(self.first_passes):
                self.previous = mask
                again = self(rgb, None, exclude)
                settled = np.count_nonzero(again != mask) <= 1e-3 * max(1, again.sum())
                mask = again
                if settled:
                    break
        if depth is not None and self.depth_scale is not None:
            inside = depth_mask(depth, self.depth_scale, self.depth_range)
            mask &= inside | (np.asarray(depth) == 0)
        self.previous = mask
        return mask

"""The fast paths of the per-frame perception give the results of the plain whole-frame
computation: the colour mask filtered on the evidence's bounding box, holes and components
labelled on the mask's bounding box, the graph cut's boundary sums read at the band's pixels, the
object-only flow average and frame, and the two flow directions computed in two threads.

References are independent of the code under test: the whole-frame OpenCV pipeline written out
here, ``scipy.ndimage`` labelling, NumPy window sums, ``np.median``; and, for the threaded flows,
the public functions called one after the other (the same OpenCV calls on the same inputs, so
exact equality is the right check there).
"""

from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import ndimage

from deformjax.perception import flow as F
from deformjax.perception.graphcut import _disc, _window_sums, largest_component_filled
from deformjax.perception.segmentation import (
    HUE_RANGE,
    SAT_RANGE,
    Segmenter,
    color_mask,
    fill_small_holes,
    remove_small_components,
)

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real"
needs_real = pytest.mark.skipif(
    not (REAL / "sponge_shortside").is_dir(), reason=f"real recordings not found at {REAL}"
)
H, W = 120, 160
YELLOW = (220, 190, 30)


def whole_frame_color_mask(rgb, histogram, filter_px=5, threshold=50, morph_px=3, min_area_px=0):
    """The colour mask computed on the whole frame, step by step (Section 3.2.2's pipeline)."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    prob = cv2.calcBackProject([hsv], [0, 1], histogram, [*HUE_RANGE, *SAT_RANGE], 1)
    prob = cv2.bitwise_and(prob, cv2.inRange(hsv, (0, 40, 40), (255, 255, 255)))
    if filter_px > 1:
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (filter_px, filter_px))
        disc = disc.astype(np.float32)
        smooth = cv2.filter2D(prob, -1, disc / disc.sum())
    else:
        smooth = prob
    binary = cv2.threshold(smooth, threshold, 255, cv2.THRESH_BINARY)[1]
    binary = cv2.bitwise_and(binary, cv2.threshold(prob, 0, 255, cv2.THRESH_BINARY)[1])
    if morph_px > 1:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (morph_px, morph_px))
        binary = cv2.morphologyEx(binary, cv2.MORPH_OPEN, kernel)
        binary = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, kernel)
    if min_area_px > 0:
        binary = remove_small_components(binary, min_area_px)
    return binary > 0


def blob_frame(x, y, r, speckles, seed):
    """A grey textured frame with a shaded yellow ellipse at ``(x, y)`` (may leave the frame)
    and ``speckles`` yellow dots scattered anywhere, the frame's edges included."""
    rng = np.random.default_rng(seed)
    img = np.clip(rng.normal(90, 25, (H, W, 3)), 0, 255).astype(np.uint8)
    blob = np.zeros((H, W), np.uint8)
    cv2.ellipse(blob, (x, y), (r, int(r * 0.7)), 20, 0, 360, 1, -1)
    shade = rng.uniform(0.5, 1.0, (H, W, 1))
    img = np.where(blob[..., None] > 0, (np.array(YELLOW) * shade).astype(np.uint8), img)
    for _ in range(speckles):
        cx, cy = int(rng.integers(0, W)), int(rng.integers(0, H))
        cv2.circle(img, (cx, cy), int(rng.integers(0, 3)), YELLOW, -1)
    return img


@pytest.fixture(scope="module")
def yellow_histogram():
    ref = blob_frame(80, 60, 30, 0, seed=0)
    return Segmenter.from_roi(ref, roi=(70, 52, 20, 16)).histogram


@given(
    x=st.integers(-20, W + 20),
    y=st.integers(-20, H + 20),
    r=st.integers(3, 50),
    speckles=st.integers(0, 6),
    seed=st.integers(0, 2**16),
)
def test_color_mask_on_the_evidence_box_is_the_whole_frame_mask(
    yellow_histogram, x, y, r, speckles, seed
):
    """Wherever the object and the stray object-coloured pixels are (at the frame's edges too,
    where the filters' borders apply), the cropped filtering gives the whole frame's mask."""
    rgb = blob_frame(x, y, r, speckles, seed)
    got = color_mask(rgb, yellow_histogram)
    np.testing.assert_array_equal(got, whole_frame_color_mask(rgb, yellow_histogram))


@pytest.mark.parametrize(
    "filter_px, morph_px, min_area_px, threshold", [(1, 1, 0, 50), (7, 5, 0, 30), (3, 7, 40, 80)]
)
def test_color_mask_crop_holds_for_other_filter_sizes(
    yellow_histogram, filter_px, morph_px, min_area_px, threshold
):
    """Larger reaches (disc, opening and closing, the component filter) widen the margin."""
    params = dict(filter_px=filter_px, morph_px=morph_px, min_area_px=min_area_px)
    for seed, (x, y) in enumerate([(3, 4), (W - 5, H - 2), (80, 60), (W // 2, 1)]):
        rgb = blob_frame(x, y, 25, 4, seed)
        got = color_mask(rgb, yellow_histogram, threshold=threshold, **params)
        want = whole_frame_color_mask(rgb, yellow_histogram, threshold=threshold, **params)
        np.testing.assert_array_equal(got, want)


def test_color_mask_without_evidence_is_empty(yellow_histogram):
    grey = np.full((H, W, 3), 128, np.uint8)
    assert not color_mask(grey, yellow_histogram).any()


@needs_real
def test_hsv_segmenter_on_real_frames_is_the_whole_frame_result():
    """The thesis' segmentation of the real sponge press (shaded object, background pixels of a
    similar hue), at the recording's size and resized, against the whole-frame pipeline."""
    from deformjax.io import real

    rec = real.read_real(REAL / "sponge_shortside")
    frames = list(real.iter_frames(rec, stop=60))[::20]
    seg = Segmenter.from_roi(frames[0], roi=(540, 300, 140, 260))
    for rgb in frames:
        for size in (None, (640, 480)):
            img = rgb if size is None else cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            want = whole_frame_color_mask(img, seg.histogram)
            want = want | scipy_small_holes(want, seg.max_hole_fraction, connectivity=8)
            np.testing.assert_array_equal(seg(img), want)


def scipy_small_holes(mask, max_fraction, connectivity):
    """Holes of ``mask`` (regions of False not touching the image border, 4- or 8-connected)
    smaller than ``max_fraction`` of its area, labelled by ``scipy.ndimage`` on the whole frame."""
    structure = ndimage.generate_binary_structure(2, 1 if connectivity == 4 else 2)
    labels, n = ndimage.label(~mask, structure=structure)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    areas = np.bincount(labels.ravel(), minlength=n + 1)
    small = areas < max_fraction * max(int(mask.sum()), 1)
    small[border] = False
    small[0] = False
    return small[labels]


def random_mask(seed, shape=(90, 110), blobs=6):
    """Blobs with holes of every size, some cut by the image border, some holes opening onto the
    outside only through a diagonal gap."""
    rng = np.random.default_rng(seed)
    m = np.zeros(shape, np.uint8)
    for _ in range(blobs):
        c = (int(rng.integers(-10, shape[1] + 10)), int(rng.integers(-10, shape[0] + 10)))
        cv2.circle(m, c, int(rng.integers(4, 30)), 1, -1)
    holes = rng.random(shape) < 0.03
    holes |= ndimage.binary_dilation(rng.random(shape) < 0.004, iterations=2)
    return (m > 0) & ~holes


@pytest.mark.parametrize("seed", range(12))
def test_fill_small_holes_labels_on_the_bounding_box_as_on_the_whole_frame(seed):
    mask = random_mask(seed)
    for fraction in (0.002, 0.05, 1.0):
        want = mask | scipy_small_holes(mask, fraction, connectivity=8)
        np.testing.assert_array_equal(fill_small_holes(mask, fraction), want)


def test_fill_small_holes_keeps_its_input_and_an_empty_mask():
    mask = random_mask(3)
    before = mask.copy()
    fill_small_holes(mask, 0.5)
    np.testing.assert_array_equal(mask, before)
    empty = np.zeros((20, 30), bool)
    np.testing.assert_array_equal(fill_small_holes(empty, 0.5), empty)
    for view in (mask[::2, 1::2], mask.T):  # strided and transposed views read as their copies
        np.testing.assert_array_equal(
            fill_small_holes(view, 0.05), fill_small_holes(view.copy(), 0.05)
        )


@pytest.mark.parametrize("seed", range(12))
def test_largest_component_filled_matches_whole_frame_labelling(seed):
    """The largest 8-connected component, its 4-connected holes smaller than the fraction
    filled: holes labelled on its bounding box, as ``scipy.ndimage`` does on the whole frame."""
    mask = random_mask(seed)
    labels, n = ndimage.label(mask, structure=np.ones((3, 3), int))
    areas = np.bincount(labels.ravel())[1:]
    one = labels == 1 + int(np.argmax(areas))
    for fraction in (0.001, 0.01, 0.5):
        want = one | scipy_small_holes(one, fraction, connectivity=4)
        np.testing.assert_array_equal(largest_component_filled(mask, fraction), want)


def numpy_window_sums(img, radius):
    """Sums of ``img [h, w, c]`` over the ``2 radius + 1`` square around every pixel, the image
    reflected at its border without repeating the edge pixel (OpenCV's default border, NumPy's
    ``"reflect"``), in int64 for integer images and float64 otherwise."""
    wide = np.int64 if np.issubdtype(img.dtype, np.integer) else np.float64
    pad = np.pad(img.astype(wide), ((radius, radius), (radius, radius), (0, 0)), "reflect")
    k = 2 * radius + 1
    return np.lib.stride_tricks.sliding_window_view(pad, (k, k), axis=(0, 1)).sum((-1, -2))


@pytest.mark.parametrize("radius", [1, 4, 8])
def test_graph_cut_band_sums_are_exact_window_sums(radius):
    rng = np.random.default_rng(radius)
    crop = rng.integers(0, 256, (40, 57, 3)).astype(np.uint8)
    side = (rng.random((40, 57)) < 0.6).astype(np.uint8)
    ys, xs = np.nonzero(rng.random((40, 57)) < 0.3)  # the image's edges included
    count, colour = _window_sums(crop, side, ys, xs, radius)
    want = numpy_window_sums(np.dstack([side, crop * side[..., None]]), radius)[ys, xs]
    assert count.dtype == colour.dtype == np.float32
    np.testing.assert_array_equal(count, want[:, 0])  # integers below 2**24: exact in float32
    np.testing.assert_array_equal(colour, want[:, 1:])


@given(
    cx=st.floats(-40, 100, allow_nan=False),
    cy=st.floats(-40, 100, allow_nan=False),
    r=st.floats(0, 50, allow_nan=False),
    whole=st.booleans(),
)
def test_pusher_disc_on_its_bounding_box_is_the_whole_crop_test(cx, cy, r, whole):
    """The manipulator's disc, tested on its bounding box only, is every pixel within r."""
    if whole:  # integer centres and radii put pixels exactly on the circle
        cx, cy, r = float(round(cx)), float(round(cy)), float(round(r))
    yy, xx = np.ogrid[:50, :70]
    want = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
    np.testing.assert_array_equal(_disc((50, 70), cx, cy, r), want)


def test_object_flow_is_the_masked_window_mean():
    """Against NumPy window means in float64 (OpenCV's box filter sums float32 values, so a
    relative 1e-5 covers its rounding); 0 exactly where no object pixel is in the window."""
    rng = np.random.default_rng(0)
    flow = (rng.normal(size=(50, 70, 2)) * 5).astype(np.float32)
    mask = np.zeros((80, 100), bool)
    mask[20:60, 15:70] = rng.random((40, 55)) < 0.7
    field = F.FlowField((10, 12), flow)
    got = F.object_flow(field, mask, window_px=9)
    m = mask[12:62, 10:80, None]
    weight = numpy_window_sums(m.astype(np.int64), 4)
    summed = numpy_window_sums(flow.astype(np.float64) * m, 4)
    want = np.where(weight > 0, summed / np.maximum(weight, 1), 0.0)
    assert got.origin == field.origin and got.flow.dtype == np.float32
    np.testing.assert_allclose(got.flow, want, rtol=1e-5, atol=1e-5 * np.abs(flow).max())
    assert np.all(got.flow[weight[..., 0] == 0] == 0) and (weight == 0).any()
    np.testing.assert_array_equal(field.flow, flow)  # the input is not overwritten


@pytest.mark.parametrize("fraction", [0.0, 0.01, 0.5, 1.0])
def test_object_frame_fill_is_the_median_grey(fraction):
    rng = np.random.default_rng(int(fraction * 100))
    rgb = rng.integers(0, 256, (30, 41, 3)).astype(np.uint8)
    mask = rng.random((30, 41)) < fraction
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    got = F.object_frame(rgb, mask)
    want = grey if not mask.any() else np.where(mask, grey, np.uint8(np.median(grey[mask])))
    np.testing.assert_array_equal(got, want)
    view = np.zeros((40, 50), bool)
    view[:30, :41] = mask  # a non-contiguous mask (a crop of a larger one) reads the same
    np.testing.assert_array_equal(F.object_frame(rgb, view[:30, :41]), want)


@pytest.mark.parametrize("values", [[10, 20, 31, 200], [7, 9, 250], [0, 255], [255]])
def test_object_frame_fill_of_a_few_pixels(values):
    """Few object pixels of distinct greys: an even count takes the mean of the two middle
    values, truncated to uint8, as ``np.uint8(np.median(...))`` does."""
    grey = np.full((6, 8), 128, np.uint8)
    mask = np.zeros((6, 8), bool)
    grey.flat[: len(values)] = values
    mask.flat[: len(values)] = True
    fill = np.uint8(np.median(np.asarray(values, np.uint8)))
    np.testing.assert_array_equal(F.object_frame(grey, mask), np.where(mask, grey, fill))


def textured_pair(seed=0, shift=(2.0, 1.0)):
    """Two frames of a textured disc on a textured background, the disc shifted by ``shift``."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.integers(0, 256, (H, W)).astype(np.uint8), (0, 0), 1.5)
    back = cv2.GaussianBlur(rng.integers(0, 256, (H, W)).astype(np.uint8), (0, 0), 3)
    frames, masks = [], []
    for k in range(2):
        m = np.zeros((H, W), np.uint8)
        cv2.circle(m, (int(70 + k * shift[0]), int(60 + k * shift[1])), 35, 1, -1)
        warp = np.float32([[1, 0, k * shift[0]], [0, 1, k * shift[1]]])
        moved = cv2.warpAffine(tex, warp, (W, H), borderMode=cv2.BORDER_REFLECT)
        grey = np.where(m > 0, moved, back)
        frames.append(np.repeat(grey[..., None], 3, axis=2))
        masks.append(m > 0)
    return frames, masks


@pytest.mark.parametrize("scale", [0.5, 0.37])
def test_reduced_flow_is_rescaled_to_full_resolution_pixels(scale):
    """``scale < 1``: the flow of the resized crop, resized back and multiplied by the size
    ratio per axis (written out with NumPy here; IEEE float32 products, so the same bits)."""
    frames, _ = textured_pair()
    a, b = (cv2.cvtColor(f, cv2.COLOR_RGB2GRAY)[5:105, 10:150] for f in frames)
    got = F.optical_flow(frames[0], frames[1], (10, 5, 150, 105), scale=scale)
    small = (round(140 * scale), round(100 * scale))
    a, b = (cv2.resize(x, small, interpolation=cv2.INTER_AREA) for x in (a, b))
    flow = cv2.calcOpticalFlowFarneback(a, b, None, **F.FARNEBACK_PARAMS)
    gain = np.array([140 / small[0], 100 / small[1]], np.float32)
    want = cv2.resize(flow, (140, 100), interpolation=cv2.INTER_LINEAR) * gain
    assert got.origin == (10, 5) and got.flow.dtype == np.float32
    np.testing.assert_array_equal(got.flow, want)


@pytest.mark.parametrize(
    "options",
    [
        dict(),
        dict(backward_check=False),
        dict(scale=0.5),
        dict(masked_frames=False),
        dict(object_window_px=1),
        dict(use_masks=False),
        dict(method="dis"),
    ],
    ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "default",
)
def test_predictor_flows_in_two_threads_are_the_serial_flows(options):
    """``FlowPredictor``'s flows (backward in a second thread) equal the public functions called
    one after the other on the nodes' crop, for every option that changes what is computed."""
    options = dict(options)
    use_masks = options.pop("use_masks", True)
    frames, masks = textured_pair()
    predictor = F.FlowPredictor(frames, masks=masks if use_masks else None, **options)
    uv = np.array([[50.0, 40.0], [95.0, 85.0], [70.5, 60.25]])
    forward, backward = predictor._flows(0, 1, uv)

    x0, y0, x1, y1 = F.box_around(uv, (H, W), predictor.margin_px)
    crop = (slice(y0, y1), slice(x0, x1))
    a, b = frames[0][crop], frames[1][crop]
    if use_masks and predictor.masked_frames:
        a, b = F.object_frame(a, masks[0][crop]), F.object_frame(b, masks[1][crop])
    args = (None, predictor.method, predictor.scale, predictor.levels, predictor.winsize)
    want = [F.FlowField((x0, y0), F.optical_flow(p, q, *args).flow) for p, q in ((a, b), (b, a))]
    if use_masks and predictor.object_window_px > 1:
        want = [F.object_flow(f, m, predictor.object_window_px) for f, m in zip(want, masks)]
    assert forward.origin == (x0, y0)
    np.testing.assert_array_equal(forward.flow, want[0].flow)
    if predictor.backward_check:
        assert backward.origin == (x0, y0)
        np.testing.assert_array_equal(backward.flow, want[1].flow)
    else:
        assert backward is None


def test_an_error_in_the_second_thread_reaches_the_caller():
    """The backward direction fails (its mask is not an image) in the second thread: the
    exception is raised to the caller, not lost."""
    frames, masks = textured_pair()
    predictor = F.FlowPredictor(frames, masks=[masks[0], masks[1].ravel()], masked_frames=False)
    with pytest.raises(IndexError):
        predictor._flows(0, 1, np.array([[50.0, 40.0], [90.0, 80.0]]))

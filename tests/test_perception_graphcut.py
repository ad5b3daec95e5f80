"""The propagated graph-cut segmentation: on a drawn press (shaded object, a red ball pressing a
dent, exact ground truth) and on real plasticine frames against the contour labels, where the
thesis' HSV back-projection fails."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from deformjax import perception
from deformjax.io import real
from deformjax.perception.graphcut import ColorModel, GraphCutSegmenter, largest_component_filled
from deformjax.perception.segmentation import Segmenter, iou

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real"
needs_real = pytest.mark.skipif(
    not (REAL / "plasticine_centre").is_dir(), reason=f"real recordings not found at {REAL}"
)
H, W, T = 200, 260, 8


def drawn_press(seed=0):
    """A yellow block, lit from above (its lower part three times darker), pressed from above by a
    red ball on a grey rod that sinks into it, in front of a dark textured wall."""
    rng = np.random.default_rng(seed)
    frames, truths, balls = [], [], []
    for t in range(T):
        img = np.clip(rng.normal(40, 6, (H, W, 3)), 0, 255).astype(np.float32)
        obj = np.zeros((H, W), np.uint8)
        cv2.rectangle(obj, (60, 80), (200, 170), 1, -1)
        depth = 6 * t  # the dent follows the ball
        cx, cy, r = 130, 64 + depth, 16
        cv2.circle(obj, (cx, cy), r + 1, 0, -1)
        light = np.linspace(1.0, 0.35, H)[:, None, None]
        yellow = np.array([220, 190, 30], np.float32) * light * rng.normal(1, 0.03, (H, W, 1))
        img = np.where(obj[..., None] > 0, yellow, img)
        ball = np.zeros((H, W), np.uint8)
        cv2.circle(ball, (cx, cy), r, 1, -1)
        img[:cy, cx - 3 : cx + 4] = (120, 120, 120)  # the rod
        img[ball > 0] = (175, 45, 0)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
        truths.append(obj > 0)
        balls.append(ball > 0)
    return frames, truths, balls


@pytest.fixture(scope="module")
def press():
    frames, truths, balls = drawn_press()
    seg = GraphCutSegmenter.from_roi(frames[0], (100, 110, 40, 30))
    masks = [seg(f) for f in frames]
    return frames, truths, balls, masks, seg


def test_drawn_press_follows_the_dent_and_never_takes_the_ball(press):
    frames, truths, balls, masks, _ = press
    for t in range(T):
        assert iou(masks[t], truths[t]) > 0.97, t
        assert not (masks[t] & balls[t]).any(), t
        n, _ = cv2.connectedComponents(masks[t].astype(np.uint8))
        assert n == 2  # background + one object


def test_reset_and_rerun_give_the_same_masks(press):
    frames, _, _, masks, seg = press
    seg.reset()
    again = [seg(f) for f in frames]
    for a, b in zip(masks, again, strict=True):
        np.testing.assert_array_equal(a, b)  # same code path, same seed: identical


def test_make_segmenter_methods_and_errors(press):
    frames, *_ = press
    roi = (100, 110, 40, 30)
    gc = perception.make_segmenter(frames[0], roi=roi, method="grabcut")
    assert isinstance(gc, GraphCutSegmenter)
    assert isinstance(perception.make_segmenter(frames[0], roi=roi), Segmenter)
    with pytest.raises(ValueError, match="unknown segmentation method 'snake'"):
        perception.make_segmenter(frames[0], roi=roi, method="snake")
    with pytest.raises(ValueError, match="inside the 260x200 image"):
        GraphCutSegmenter.from_roi(frames[0], (250, 190, 40, 30))
    with pytest.raises(
        ValueError, match="frame is 130x100 but the segmenter was set up on a 260x200"
    ):
        gc(frames[0][::2, ::2])


def test_exclude_and_depth_crop(press):
    """RGB-D: pixels given as ``exclude`` (the fingertip boxes) are never object, and the depth
    crop set from the first frame removes object-coloured pixels far behind the object."""
    frames, truths, _, _, _ = press
    depth = np.where(truths[0], 500, 800).astype(np.uint16)  # mm
    depth[160:170, 62:72] = 1500  # a patch of the block's colour, far behind it (<1 %)
    seg = perception.make_segmenter(
        frames[0], depth, roi=(100, 110, 40, 30), depth_scale=1e-3, method="grabcut"
    )
    assert seg.depth_range is not None and seg.depth_range[1] < 1.5
    box = np.zeros((H, W), bool)
    box[90:120, 170:200] = True  # a fingertip card over the block's right part
    mask = seg(frames[0], depth, exclude=box)
    assert not (mask & box).any() and not mask[160:170, 62:72].any()
    assert iou(mask, truths[0] & ~box) > 0.9


def test_colour_model_and_components():
    rng = np.random.default_rng(1)
    img = np.zeros((40, 40, 3), np.uint8)
    img[:, :20] = (200, 170, 20)  # yellow
    img[:, 20:] = (30, 40, 60)  # dark blue-grey
    img = np.clip(img + rng.integers(-5, 6, img.shape), 0, 255).astype(np.uint8)
    left = np.zeros((40, 40), bool)
    left[:, :20] = True
    llr = ColorModel.learn(img, left, ~left).log_likelihood_ratio(img)
    assert (llr[:, :20] > 0).all() and (llr[:, 20:] < 0).all()
    # The same yellow three times darker (shading) is still object: chromaticity is kept.
    dark = (img[:, :20].astype(np.float32) / 3).astype(np.uint8)
    model = ColorModel.learn(img, left, ~left, value_bins=1)
    assert (model.log_likelihood_ratio(dark) > 0).mean() > 0.95
    with pytest.raises(ValueError, match="needs object and background pixels"):
        ColorModel.learn(img, left, np.zeros_like(left))
    # A small hole is filled, a large one stays; the smaller blob goes.
    m = np.zeros((100, 100), bool)
    m[10:90, 10:90] = True
    m[20:22, 20:22] = False  # 4 px hole
    m[40:70, 40:70] = False  # 900 px hole
    m[95:98, 95:98] = True  # a speck
    out = largest_component_filled(m)
    assert out[21, 21] and not out[55, 55] and not out[96, 96]


def label_roi(rec, scale):
    p = rec.labels_px[0] * scale
    lo, hi = p.min(axis=0), p.max(axis=0)
    c, half = (lo + hi) / 2, (hi - lo) / 4
    return (int(c[0] - half[0]), int(c[1] - half[1]), int(2 * half[0]), int(2 * half[1]))


@needs_real
def test_real_plasticine_iou_where_hsv_fails():
    """plasticine_centre at half resolution, every second frame into the press: the graph cut
    scores IoU >= 0.9 against the labels (minus the fingertip disc) at frames 20 and 30
    (full-resolution runs score 0.93-0.95 there; the labels lie inside the visible top edge); the
    thesis' HSV back-projection from the same ROI stays below 0.6. The red ball is never object."""
    rec = real.read_real(REAL / "plasticine_centre")
    size, s = (644, 482), 0.5
    frames = [
        cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in real.iter_frames(rec, 0, 31, 2)
    ]
    roi = label_roi(rec, s)
    gc = GraphCutSegmenter.from_roi(frames[0], roi)
    hsv = Segmenter.from_roi(frames[0], roi=roi)
    for k, rgb in enumerate(frames):
        t = 2 * k
        mask = gc(rgb)
        fx, fy = rec.finger_xy_px[t] * s
        assert not mask[
            int(round(fy)) - 8 : int(round(fy)) + 9, int(round(fx)) - 8 : int(round(fx)) + 9
        ].any()
        if t in (20, 30):
            disc = (fx, fy, rec.finger_radius_px * s)
            truth = real.polygon_mask(real.label_polygon(rec, t) * s, (482, 644), exclude_disc=disc)
            assert iou(mask, truth) >= 0.9, (t, iou(mask, truth))
            assert iou(hsv(rgb), truth) < 0.6, t


def test_track_video_rejects_a_bad_pusher_colour(capsys):
    from deformjax.cli import main as cli

    for bad, says in (("purple", "is not a colour name"), ("120,120,120", "too grey")):
        with pytest.raises(SystemExit) as exit_info:
            cli(
                [
                    "track-video",
                    "x.mp4",
                    "--roi",
                    "1,1,2,2",
                    "--out",
                    "o.npz",
                    "--pusher-color",
                    bad,
                ]
            )
        assert exit_info.value.code == 2 and says in capsys.readouterr().err


def test_rod_strip_and_its_validation(press):
    from deformjax.perception.graphcut import _rod

    up = _rod((50, 40), 20.0, 30.0, 6.0, "up")
    ys, xs = np.nonzero(up)
    assert ys.min() == 0 and ys.max() == 29 and xs.min() == 17 and xs.max() == 23
    left = _rod((50, 40), 20.0, 30.0, 6.0, "left")
    ys, xs = np.nonzero(left)
    assert xs.min() == 0 and xs.max() == 19 and ys.min() == 27 and ys.max() == 33
    frames, *_ = press
    with pytest.raises(ValueError, match="pusher_rod must be one of up, down, left, right"):
        GraphCutSegmenter.from_roi(frames[0], (100, 110, 40, 30), pusher_rod="above")


@pytest.mark.slow
def test_track_video_drops_bridging_edges_by_default_with_flow(tmp_path):
    """The drawn press through ``track-video`` with its defaults (grabcut, ``--motion flow``):
    ``--bridging-edges`` resolves to ``drop``, is recorded in the track file, and every edge
    midpoint of every frame lies on the drawn object (1 px wider: the mask's boundary pixels may
    differ from the drawing). The settings are the track-video tests' (QE_max 3 px, 64 slots,
    1024 points): one compilation for both."""
    from deformjax.cli import main as cli
    from deformjax.evaluation.tracking import on_object_fraction
    from deformjax.tracks import load_tracks

    frames, truths, _ = drawn_press()
    folder = tmp_path / "press"
    folder.mkdir()
    for t, rgb in enumerate(frames):
        cv2.imwrite(str(folder / f"frame{t}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    out = tmp_path / "press.npz"
    args = ["track-video", str(folder), "--roi", "100,110,40,30", "--qe-max", "3"]
    args += ["--capacity", "64", "--max-points", "1024", "--no-progress", "--out", str(out)]
    assert cli(args) == 0
    tr = load_tracks(out)
    assert str(tr.extra["bridging_edges"]) == "drop" and str(tr.extra["motion"]) == "flow"
    for t in range(T):
        near = cv2.dilate(truths[t].astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        _, mids = on_object_fraction(near, tr.positions[t], tr.node_mask[t], tr.adjacency[t])
        assert mids == 1.0, t

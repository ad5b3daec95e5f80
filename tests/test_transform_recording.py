"""``experiments/transform_recording.py``: the mirrored, resized, relit and trimmed copies of a
real recording carry their labels and finger track with the frames.

The source is a small recording cut at test time from ``shared/real/plasticine_centre`` (three
frames, cropped to the block and the finger, as PNG files with the crop's labels and finger
rows), so every check runs on real pixels in about a second.
"""

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from deformjax.io import real

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import transform_recording as X  # noqa: E402

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real"
needs_real = pytest.mark.skipif(
    not (REAL / "plasticine_centre").is_dir(), reason=f"real recordings not found at {REAL}"
)
FRAMES = (0, 50, 99)  # at rest, the deepest press, after the release
CROP = (400, 90, 1100, 500)  # x0, y0, x1, y1 (full-resolution px): the block and the finger,
# off the crop's centre, so that labels left unmirrored miss the mirrored block


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A three-frame recording folder cut from plasticine_centre (labels stored reversed, as
    the dataset stores them; finger rows integers, as the dataset has them)."""
    rec = real.read_real(REAL / "plasticine_centre")
    folder = tmp_path_factory.mktemp("src") / "plasticine_crop"
    (folder / "images").mkdir(parents=True)
    x0, y0, x1, y1 = CROP
    for i, t in enumerate(FRAMES):
        rgb = next(real.iter_frames(rec, start=t, stop=t + 1))[y0:y1, x0:x1]
        cv2.imwrite(str(folder / "images" / f"frame{i}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    finger = np.loadtxt(REAL / "plasticine_centre" / "finger_position.txt")[list(FRAMES)]
    np.savetxt(folder / "finger_position.txt", finger - (x0, y0), fmt="%d")
    labels = rec.labels_px[list(FRAMES)] - (x0, y0)
    np.save(folder / "fixed_control_points.npy", labels[::-1])  # reversed time, as stored
    (folder / "finger_radius_px.txt").write_text("30\n")  # the README's, for this folder
    return folder


def _frames(rec):
    return np.stack(list(real.iter_frames(rec)))


def _iou(a, b):
    return np.count_nonzero(a & b) / np.count_nonzero(a | b)


@needs_real
def test_mirroring_twice_is_the_identity(source, tmp_path):
    once = tmp_path / "once"
    X.transform_recording(source, once, mirror=True)
    X.transform_recording(once, tmp_path / "twice", mirror=True)
    a, b = real.read_real(source), real.read_real(tmp_path / "twice")
    np.testing.assert_array_equal(_frames(b), _frames(a))  # lossless PNG, integer flips
    rows = np.loadtxt(tmp_path / "once" / "finger_position.txt")
    np.testing.assert_array_equal(rows, np.round(rows))  # integer rows stay integers
    np.testing.assert_array_equal(b.finger_xy_px, a.finger_xy_px)
    # w - 1 - (w - 1 - x) in float64 rounds once each way: exact to a few ulps of 320 px
    np.testing.assert_allclose(b.labels_px, a.labels_px, rtol=0, atol=1e-12)


@needs_real
def test_mirrored_labels_and_finger_land_on_the_mirrored_object(source, tmp_path):
    """The mirrored copy's label polygon against the mirrored frame's own segmentation scores
    what the original's polygon scores against the original frame's, frame by frame, and the red
    ball found in the mirrored frame sits on the mirrored finger row."""
    from deformjax.perception import GraphCutSegmenter
    from deformjax.perception.pusher import detect_ball
    from deformjax.pipeline.real_recordings import label_roi

    X.transform_recording(source, tmp_path / "m", mirror=True)
    a, m = real.read_real(source), real.read_real(tmp_path / "m")
    assert m.frame_size == a.frame_size and a.finger_radius_source == "file"
    assert m.finger_radius_source == "file" and m.finger_radius_px == a.finger_radius_px
    w = a.frame_size[0]
    fa, fm = _frames(a), _frames(m)
    np.testing.assert_array_equal(fm, fa[:, :, ::-1])
    assert label_roi(m)[1:] == label_roi(a)[1:]
    for t in range(a.num_frames):
        c, r, ok = detect_ball(fm[t])
        assert ok and abs(r - a.finger_radius_px) < 4  # the README's 30 px ball, seen
        ca, _, _ = detect_ball(fa[t])  # the ball found in the mirrored frame is mirrored
        assert abs((w - 1 - ca[0]) - c[0]) < 0.5 and abs(ca[1] - c[1]) < 0.5
        # the dataset's finger rows sit a few pixels off the ball's colour centroid; the
        # mirrored row sits off the mirrored centroid by the mirrored offset
        off_a, off_m = a.finger_xy_px[t] - ca, m.finger_xy_px[t] - c
        np.testing.assert_allclose(off_m, off_a * (-1, 1), atol=0.5)
        assert np.abs(off_m).max() < 6
        poly_a = real.polygon_mask(real.label_polygon(a, t), a.shape)
        poly_m = real.polygon_mask(real.label_polygon(m, t), m.shape)
        # the same pixel centres mirrored; only centres on an edge could go either way
        assert _iou(poly_m, poly_a[:, ::-1]) > 0.999
        if t == a.num_frames - 1:  # segmented at rest and at the deepest press
            continue
        # each frame segmented from frame 0's ROI (the preset's segmenter, built afresh)
        seg_a = GraphCutSegmenter.from_roi(fa[0], label_roi(a))(fa[t])
        seg_m = GraphCutSegmenter.from_roi(fm[0], label_roi(m))(fm[t])
        iou_a, iou_m = _iou(seg_a, poly_a), _iou(seg_m, poly_m)
        assert iou_a > 0.75  # frame 0's labels sit below the visible top face (about 0.78)
        # the graph cut is not mirror-symmetric to the pixel (its colour model's k-means and
        # the ROI's rounding), so the mirrored score is the original's to within 0.01 ...
        assert abs(iou_m - iou_a) < 0.01, (t, iou_a, iou_m)
        # ... and labels left unmirrored would score far less on the mirrored block
        assert _iou(seg_m, poly_a) < iou_m - 0.1


@needs_real
def test_resized_labels_and_finger_follow_the_resized_frames(source, tmp_path):
    from deformjax.perception.pusher import detect_ball

    X.transform_recording(source, tmp_path / "s", size=(350, 205))
    a, s = real.read_real(source), real.read_real(tmp_path / "s")
    assert s.frame_size == (350, 205)
    assert s.finger_radius_source == "file" and s.finger_radius_px == 15.0  # stated, scaled
    for t in range(a.num_frames):
        poly_a = real.polygon_mask(real.label_polygon(a, t), a.shape).astype(np.float32)
        down = cv2.resize(poly_a, s.frame_size, interpolation=cv2.INTER_AREA) > 0.5
        poly_s = real.polygon_mask(real.label_polygon(s, t), s.shape)
        assert _iou(poly_s, down) > 0.97  # the resized polygon is the resized silhouette
        c, r, ok = detect_ball(_frames(s)[t], min_area_px=20)
        ca, ra, _ = detect_ball(_frames(a)[t])
        # the ball measured on the resized frame: half its size (to a pixel: its rim's blur)
        assert ok and abs(r - 0.5 * ra) < 1.0
        # the moved finger row sits off the ball's centroid by half the original's offset
        # (the dataset's rows are a few pixels off it), to the resize's sub-pixel shift
        off_a, off_s = a.finger_xy_px[t] - ca, s.finger_xy_px[t] - c
        np.testing.assert_allclose(off_s, 0.5 * off_a, atol=0.5)


@needs_real
def test_trimmed_and_relit_copies_keep_the_geometry(source, tmp_path):
    a = real.read_real(source)
    X.transform_recording(source, tmp_path / "t", frames=(1, 3))
    t = real.read_real(tmp_path / "t")
    assert t.num_frames == 2
    np.testing.assert_array_equal(t.labels_px, a.labels_px[1:3])  # the same numbers, copied
    np.testing.assert_array_equal(t.finger_xy_px, a.finger_xy_px[1:3])
    np.testing.assert_array_equal(_frames(t), _frames(a)[1:3])
    X.transform_recording(source, tmp_path / "l", gamma=1.6, gain=0.8)
    lit = real.read_real(tmp_path / "l")
    np.testing.assert_array_equal(lit.labels_px, a.labels_px)
    table = X.light_table(1.6, 0.8)
    np.testing.assert_array_equal(_frames(lit), table[_frames(a)])
    assert table[0] == 0 and table[255] == 204 and np.all(np.diff(table.astype(int)) >= 0)


@needs_real
def test_a_slowed_copy_repeats_each_frame_with_its_finger_row_and_labels(source, tmp_path):
    a = real.read_real(source)
    X.transform_recording(source, tmp_path / "s", frames=(1, 3), slow=3)
    s = real.read_real(tmp_path / "s")
    assert s.num_frames == 6
    np.testing.assert_array_equal(s.labels_px, np.repeat(a.labels_px[1:3], 3, 0))
    np.testing.assert_array_equal(s.finger_xy_px, np.repeat(a.finger_xy_px[1:3], 3, 0))
    np.testing.assert_array_equal(_frames(s), np.repeat(_frames(a)[1:3], 3, 0))
    with pytest.raises(ValueError, match="--slow must be a whole number"):
        X.transform_recording(source, tmp_path / "z", slow=0)
    assert not (tmp_path / "z").exists()


def test_a_stated_roi_moves_with_the_frames(tmp_path):
    """An unlabelled recording's roi.txt (what places its segmentation) is mirrored and resized
    with the frames: mirroring twice is the identity, halving the frame halves it."""
    src = tmp_path / "sponge_x"
    (src / "images").mkdir(parents=True)
    img = np.zeros((48, 64, 3), np.uint8)
    img[12:20, 10:30] = (0, 200, 255)  # the object where the ROI is
    for i in range(2):
        cv2.imwrite(str(src / "images" / f"frame{i}.png"), img)
    (src / "roi.txt").write_text("10 12 20 8\n")
    X.transform_recording(src, tmp_path / "m", mirror=True)
    m = real.read_real(tmp_path / "m")
    assert m.roi_px == (64 - 30, 12, 20, 8)
    frame = next(real.iter_frames(m))
    x, y, w, h = m.roi_px
    assert (frame[y : y + h, x : x + w] == (255, 200, 0)).all()  # RGB: still on the object
    X.transform_recording(tmp_path / "m", tmp_path / "mm", mirror=True)
    assert real.read_real(tmp_path / "mm").roi_px == (10, 12, 20, 8)
    X.transform_recording(src, tmp_path / "s", size=(32, 24))
    assert real.read_real(tmp_path / "s").roi_px == (5, 6, 10, 4)
    assert X.transform_rect((10, 12, 20, 8), (64, 48), True, (32, 24)) == (17, 6, 10, 4)


@needs_real
def test_bad_arguments_are_refused_without_writing(source, tmp_path):
    (tmp_path / "exists").mkdir()
    with pytest.raises(ValueError, match="exists"):
        X.transform_recording(source, tmp_path / "exists", mirror=True)
    with pytest.raises(ValueError, match="inside the source"):
        X.transform_recording(source, source / "copy", mirror=True)
    with pytest.raises(ValueError, match="at least 2"):
        X.transform_recording(source, tmp_path / "few", frames=(2, 3))
    assert not (tmp_path / "few").exists() and not (source / "copy").exists()
    assert X.main([str(source), str(tmp_path / "exists"), "--mirror"]) == 2


def _video(folder, fps, frames=3, size=(32, 24)):
    """A recording folder holding only a ``video.mp4`` of ``frames`` flat frames at ``fps``."""
    folder.mkdir(parents=True)
    writer = cv2.VideoWriter(str(folder / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    for i in range(frames):
        writer.write(np.full((size[1], size[0], 3), 40 * i, np.uint8))
    writer.release()
    return folder


def test_a_source_at_another_frame_rate_is_refused(tmp_path):
    """A copy is a folder of images, read at the dataset's 40 fps: a 30 fps video would become a
    recording 4/3 as fast, so it is refused, naming both rates, and nothing is written; a 40 fps
    video is copied and read back at 40 fps."""
    slow = _video(tmp_path / "slow", 30.0)
    assert real.read_real(slow).fps == pytest.approx(30.0, abs=X.FPS_TOLERANCE)
    with pytest.raises(ValueError, match=r"30 fps.*play at 40 fps.*--fps 30"):
        X.transform_recording(slow, tmp_path / "copy", mirror=True)
    assert not (tmp_path / "copy").exists()
    assert X.main([str(slow), str(tmp_path / "copy"), "--mirror"]) == 2
    ok = _video(tmp_path / "ok", real.IMAGES_FPS)
    X.transform_recording(ok, tmp_path / "copy", mirror=True)
    assert real.read_real(tmp_path / "copy").fps == real.IMAGES_FPS

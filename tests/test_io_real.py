"""The real-recording reader and the label polygon helpers.

Synthetic polygons (a square, a bow-tie, a dented shape with a known area) check ordering,
simplicity and rasterisation; the time flip and the reader's errors are checked on small folders
written here, and the reader against ``shared/real`` when it is present.
"""

from pathlib import Path

import cv2
import numpy as np
import pytest

from deformjax.io import real

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real"
needs_real = pytest.mark.skipif(
    not (REAL / "plasticine_centre").is_dir(),
    reason=f"real recordings not found at {REAL} (the dataset of shared/real/README.md)",
)


def write_folder(tmp_path, T=6, size=(64, 48), labels=None, finger=None, images=True):
    """A recording folder of T flat frames whose pixel (0, 0) encodes the frame number."""
    folder = tmp_path / "rec"
    (folder / "images").mkdir(parents=True)
    for t in range(T):
        img = np.full((size[1], size[0], 3), 30, np.uint8)
        img[0, 0] = (10 * t, 0, 0)  # BGR: the blue channel carries t
        if images:
            cv2.imwrite(str(folder / "images" / f"frame{t}.png"), img)
    if labels is not None:
        np.save(folder / "fixed_control_points.npy", labels)
    if finger is not None:
        np.savetxt(folder / "finger_position.txt", finger, fmt="%d")
    return folder


def test_labels_are_flipped_to_video_time_and_frames_sorted_numerically(tmp_path):
    T = 12  # frame10 and frame11 sort before frame2 as strings
    stored = np.random.default_rng(0).uniform(5, 40, (T, 5, 2))
    finger = np.stack([np.full(T, 20), np.arange(T)], axis=1)
    rec = real.read_real(write_folder(tmp_path, T, labels=stored, finger=finger))
    assert rec.num_frames == T and rec.frame_size == (64, 48)
    np.testing.assert_array_equal(rec.labels_px[0], stored[-1])
    np.testing.assert_array_equal(rec.labels_px[T - 1], stored[0])
    np.testing.assert_array_equal(rec.finger_xy_px[:, 1], np.arange(T))
    frames = list(real.iter_frames(rec, start=1, stop=11, step=3))
    assert [int(f[0, 0, 2]) // 10 for f in frames] == [1, 4, 7, 10]  # RGB: blue is channel 2
    assert frames[0].dtype == np.uint8 and frames[0].shape == (48, 64, 3)


def test_a_label_file_that_repeats_one_frame_is_not_read_as_labels(tmp_path):
    """The dataset's published sponge labels repeat one frame: such a file holds no contour over
    time, so it is no label source (a press scored against it would make "nothing moves"
    perfect), but its frame still places the object: the real preset's ROI, the central half of
    its box. One point moved by a pixel in one frame is a label file again."""
    from deformjax.pipeline.real_recordings import choose_split, label_roi, unlabelled_note

    T = 6
    frame = np.array([[10.0, 10], [50, 10], [50, 30], [10, 30], [30, 5]])
    stored = np.repeat(frame[None], T, axis=0)
    rec = real.read_real(write_folder(tmp_path, T, labels=stored))
    assert rec.labels_px is None and "repeats one frame in all 6 rows" in rec.labels_note
    np.testing.assert_array_equal(rec.static_label_frame_px, frame)
    assert label_roi(rec) == (20, 11, 20, 12)  # x 10..50, y 5..30: the central half
    assert "repeats one frame" in unlabelled_note(rec) and "cannot be scored" in unlabelled_note(
        rec
    )
    with pytest.raises(ValueError, match="no recording has contour labels"):
        choose_split([rec], None)
    from deformjax.pipeline import real_report

    entry = {"frame_size": [64, 48], "track_scale": 0.5, "tracked_size": [32, 24]}
    notes = real_report._recording_notes(
        {"rec": {**entry, "labels_note": rec.labels_note}, "other": {**entry, "labels_note": None}}
    )
    assert [n for n in notes if n] == [f"rec: {rec.labels_note}."]  # said in the report, once
    both = {"rec": {**entry, "labels_note": rec.labels_note}}
    assert not [n for n in real_report._recording_notes(both, said=("rec",)) if n]  # unscored
    stored[2, 0, 0] += 1.0
    (tmp_path / "rec" / "fixed_control_points.npy").unlink()
    np.save(tmp_path / "rec" / "fixed_control_points.npy", stored)
    moving = real.read_real(tmp_path / "rec")
    assert moving.labels_px is not None and moving.labels_note is None
    assert moving.static_label_frame_px is None


def test_reader_errors_name_the_problem(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        real.read_real(tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="no video.mp4 and no images"):
        real.read_real(empty)
    bad = write_folder(tmp_path, 4, labels=np.zeros((4, 5, 3)))
    with pytest.raises(ValueError, match=r"expected \[T, P, 2\]"):
        real.read_real(bad)
    (bad / "fixed_control_points.npy").unlink()
    np.save(bad / "fixed_control_points.npy", np.zeros((3, 5, 2)))
    with pytest.raises(ValueError, match="3 frames of labels but the recording has 4"):
        real.read_real(bad)
    (bad / "fixed_control_points.npy").unlink()
    np.savetxt(bad / "finger_position.txt", np.zeros((5, 2)))
    with pytest.raises(ValueError, match="one 'x y' row per frame"):
        real.read_real(bad)
    (bad / "finger_position.txt").unlink()
    (bad / "images" / "frame2.png").write_bytes(b"not a png")
    rec = real.read_real(bad)
    with pytest.raises(ValueError, match="frame 2 .*fails to decode"):
        list(real.iter_frames(rec))


def test_the_finger_radius_is_given_stated_known_or_assumed(tmp_path):
    """The argument, else the folder's finger_radius_px.txt, else the dataset's README for its
    folder names, else 30 px at the dataset's 1288 px width scaled to the frame's: each says
    where it came from, and a malformed file is named."""
    folder = write_folder(tmp_path, 2, size=(644, 48))
    rec = real.read_real(folder)
    assert rec.finger_radius_source == "assumed" and rec.finger_radius_px == 15.0
    (folder / "finger_radius_px.txt").write_text("# the red ball\n12.5\n")
    rec = real.read_real(folder)
    assert rec.finger_radius_source == "file" and rec.finger_radius_px == 12.5
    rec = real.read_real(folder, finger_radius_px=9.0)
    assert rec.finger_radius_source == "given" and rec.finger_radius_px == 9.0
    for bad in ("", "12 13", "-3", "thirty"):
        (folder / "finger_radius_px.txt").write_text(bad)
        with pytest.raises(ValueError, match="finger_radius_px.txt.*one positive number"):
            real.read_real(folder)


def test_the_readme_radius_holds_only_at_the_datasets_frame_size(tmp_path):
    """A folder named like one of the dataset's gets the README's radius only where its frames
    are the dataset's 1288x964; at another size (a resized copy, or another camera under the
    same name) the README's value scaled by the width is only assumed, so that the preset
    measures the ball by colour instead of taking 30 px for a 15 px ball."""
    cases = [
        ("plasticine_shortside", (1288, 964), "readme", 26.0),
        ("plasticine_centre", (1288, 964), "readme", 30.0),
        ("plasticine_centre", (644, 482), "assumed", 15.0),
        ("plasticine_shortside", (644, 482), "assumed", 13.0),
        ("sponge_shortside", (1288, 500), "assumed", 30.0),  # cropped: not the dataset's frame
    ]
    for i, (name, size, source, radius) in enumerate(cases):
        folder = write_folder(tmp_path / str(i), 1, size=size).rename(tmp_path / str(i) / name)
        rec = real.read_real(folder)
        assert (rec.finger_radius_source, rec.finger_radius_px) == (source, radius), (name, size)


def test_a_stated_roi_is_read_and_checked(tmp_path):
    """roi.txt places the segmentation of a recording without labels: four integers inside the
    frame, with commas or spaces; anything else is refused naming the file."""
    from deformjax.pipeline.real_recordings import label_roi

    folder = write_folder(tmp_path, 2, size=(64, 48))
    rec = real.read_real(folder)
    assert rec.roi_px is None
    with pytest.raises(ValueError, match="roi.txt"):  # nothing places it: the fix is named
        label_roi(rec)
    (folder / "roi.txt").write_text("# inside the block\n10, 12, 20 8\n")
    rec = real.read_real(folder)
    assert rec.roi_px == (10, 12, 20, 8) and label_roi(rec) == (10, 12, 20, 8)
    for bad in ("10 12 20", "10 12 60 8", "-1 0 5 5", "a b c d", "10 12 0 8"):
        (folder / "roi.txt").write_text(bad)
        with pytest.raises(ValueError, match="roi.txt"):
            real.read_real(folder)


def test_polygon_simplicity_on_synthetic_polygons():
    square = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    bowtie = square[[0, 2, 1, 3]]
    assert real.polygon_is_simple(square)
    assert not real.polygon_is_simple(bowtie)
    # A deep dent (a slit) stays simple; a circle with two far-apart vertices swapped does not.
    dent = np.array([[0, 0], [10, 0], [10, 10], [6, 10], [5, 2], [4, 10], [0, 10]], float)
    assert real.polygon_is_simple(dent)
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    circle = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    assert real.polygon_is_simple(circle)
    assert not real.polygon_is_simple(circle[[0, 1, 8, 3, 4, 5, 6, 7, 2, 9, 10, 11]])


def test_label_polygon_keeps_frame0_order_along_a_dent(tmp_path):
    """Frame 0 is a circle (ordered by angle); by the last frame the top points have slid into a
    dent. The frame-0 order follows the dent; sorting that frame by angle afresh would not."""
    P = 24
    ang = np.linspace(-np.pi, np.pi, P, endpoint=False)
    circle = np.stack([32 + 15 * np.cos(ang), 24 + 15 * np.sin(ang)], axis=1)
    dented = circle.copy()
    top = np.abs(ang + np.pi / 2) < 0.6  # image y down: -pi/2 is the top
    dented[top, 1] += 12 * (1 - np.abs(ang[top] + np.pi / 2) / 0.6)
    perm = np.random.default_rng(1).permutation(P)
    video = np.stack([circle, dented])[:, perm]  # stored in no spatial order
    rec = real.read_real(write_folder(tmp_path, 2, labels=video[::-1]))
    poly = real.label_polygon(rec, 1)
    np.testing.assert_allclose(poly, dented)  # the circle's angular order, slid points included
    assert real.polygon_is_simple(poly)
    # The rasterised dent: the count of pixel centres inside agrees with the shoelace area within
    # a tenth of the perimeter (the boundary's pixels are cut at random fractions, which average
    # out; a rasteriser that fills every pixel the outline touches is off by half the perimeter).
    mask = real.polygon_mask(poly, (48, 64))
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    perimeter = np.linalg.norm(poly - np.roll(poly, -1, axis=0), axis=1).sum()
    assert abs(mask.sum() - area) < 0.1 * perimeter


def test_polygon_mask_removes_the_disc():
    square = np.array([[9.5, 9.5], [50.5, 9.5], [50.5, 40.5], [9.5, 40.5]])
    full = real.polygon_mask(square, (48, 64))
    cut = real.polygon_mask(square, (48, 64), exclude_disc=(30, 10, 6))
    assert full[10, 30] and not cut[10, 30] and not cut[15, 30] and cut[20, 30]
    assert full.sum() == 41 * 31  # pixel centres 10..50 x 10..40
    # Half the disc lies inside the square: pi r^2 / 2 pixels removed, within the arc's length.
    removed = full.sum() - cut.sum()
    assert abs(removed - np.pi * 36 / 2) < np.pi * 6
    with pytest.raises(ValueError, match="polygon must be"):
        real.polygon_mask(square[:2], (48, 64))


@needs_real
def test_shared_real_recordings():
    rec = real.read_real(REAL / "plasticine_shortside")
    assert rec.num_frames == 100 and rec.frame_size == (1288, 964) and rec.fps == 40.0
    stored = np.load(REAL / "plasticine_shortside" / "fixed_control_points.npy")
    np.testing.assert_array_equal(rec.labels_px[0], stored[-1])
    assert rec.finger_radius_px == 26.0
    # The README counts 34 frames where the shortside polygon self-crosses at the slit.
    simple = [real.polygon_is_simple(real.label_polygon(rec, t)) for t in range(100)]
    assert sum(not s for s in simple) == 34
    t = 40
    mask = real.scored_label_mask(rec, t)
    fx, fy = rec.finger_xy_px[t].astype(int)
    assert mask.shape == (964, 1288) and not mask[fy, fx]
    assert real.scored_label_mask(rec, 80) is None
    sponge = real.read_real(REAL / "sponge_shortside")
    assert sponge.labels_px is None and sponge.finger_xy_px.shape == (100, 2)
    with pytest.raises(ValueError, match="no contour labels"):
        real.label_polygon(sponge, 0)
    frame = next(real.iter_frames(sponge, start=50, stop=51))
    assert frame.shape == (964, 1288, 3)

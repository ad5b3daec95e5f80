"""The pusher's track: the fingertip ball found by colour, against drawn ground truth and against
the real recordings' ``finger_position.txt`` (an independent track that came with the dataset)."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from deformjax.io import real
from deformjax.perception import pusher

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real"
BALL_RGB = (175, 45, 0)  # the real ball's colour (hue 16 deg)


def drawn_frames(T=8, radius=14, gaps=(3, 4)):
    """A ball moving down on a textured dark wall beside a yellow block; absent in ``gaps``."""
    rng = np.random.default_rng(0)
    frames, centres = [], []
    for t in range(T):
        img = np.clip(rng.normal(35, 6, (120, 160, 3)), 0, 255).astype(np.uint8)
        cv2.rectangle(img, (90, 60), (150, 110), (200, 180, 20), -1)  # a yellow object
        c = (50.0, 20.0 + 6.0 * t)
        if t not in gaps:
            cv2.circle(
                img, (int(c[0] * 16), int(c[1] * 16)), radius * 16, BALL_RGB, -1, cv2.LINE_AA, 4
            )
        frames.append(img)
        centres.append(c)
    return frames, np.array(centres)


def test_drawn_ball_track_with_gaps_filled():
    frames, centres = drawn_frames()
    track = pusher.track_pusher(frames, "red")
    np.testing.assert_array_equal(track.valid, [True, True, True, False, False, True, True, True])
    # Detected frames: the centroid of an anti-aliased disc is its centre to a fraction of a pixel.
    np.testing.assert_allclose(track.xy_px[track.valid], centres[track.valid], atol=0.5)
    # Gaps: linear interpolation between the detections on either side (the ball moves uniformly).
    np.testing.assert_allclose(track.xy_px[~track.valid], centres[~track.valid], atol=0.5)
    assert abs(track.radius_px - 14) < 0.7  # sqrt(area / pi) of a rasterised disc
    # A colour sample of the ball finds the same track (its hue band is centred elsewhere, so it
    # takes a few other anti-aliased edge pixels: a tenth of a pixel's difference at most).
    sampled = pusher.track_pusher(frames, BALL_RGB)
    np.testing.assert_array_equal(sampled.valid, track.valid)
    np.testing.assert_allclose(sampled.xy_px, track.xy_px, atol=0.1)


def test_colour_errors_are_clear():
    with pytest.raises(ValueError, match="unknown colour name 'purple'"):
        pusher.BallColor.of("purple")
    with pytest.raises(ValueError, match="too grey to have a hue"):
        pusher.BallColor.of((120, 120, 125))
    with pytest.raises(ValueError, match="3 values R,G,B"):
        pusher.BallColor.of((1, 2))
    frames, _ = drawn_frames(T=3, gaps=(0, 1, 2))
    with pytest.raises(ValueError, match="found in none of the 3 frames"):
        pusher.track_pusher(frames, "red")


def test_read_pusher(tmp_path):
    path = tmp_path / "finger_position.txt"
    path.write_text("10 20\n11 22\n")
    track = pusher.read_pusher(path, radius_px=30)
    np.testing.assert_array_equal(track.xy_px, [[10, 20], [11, 22]])
    assert track.valid.all() and track.radius_px == 30
    path.write_text("# x y\n10 20\n\n11 22\n")
    np.testing.assert_array_equal(pusher.read_pusher(path, 30).xy_px, [[10, 20], [11, 22]])
    for text, line in [("10 20 3\n", 1), ("10 20\n11 x\n", 2), ("10 20\n\nnan 3\n", 3)]:
        path.write_text(text)
        with pytest.raises(ValueError, match=f"line {line} is .*one row per frame"):
            pusher.read_pusher(path, radius_px=30)
    path.write_text("\n# nothing\n")
    with pytest.raises(ValueError, match="no 'x y' rows"):
        pusher.read_pusher(path, radius_px=30)
    with pytest.raises(ValueError, match="cannot read the pusher's track"):
        pusher.read_pusher(tmp_path / "missing.txt", radius_px=30)


@pytest.mark.skipif(
    not (REAL / "plasticine_centre").is_dir(), reason=f"real recordings not found at {REAL}"
)
@pytest.mark.parametrize(
    "name", ["plasticine_centre", "plasticine_longside", "plasticine_shortside"]
)
def test_real_ball_against_finger_position_file(name):
    """Every 9th frame: within a few pixels of the dataset's track. (The file itself jumps by up to
    20 px between neighbouring frames where the ball moves smoothly, e.g. plasticine_shortside
    frame 76, and sits ~5 px above the ball on the sponge; those frames are not sampled here.)"""
    rec = real.read_real(REAL / name)
    frames = list(real.iter_frames(rec, step=9))
    track = pusher.track_pusher(frames)
    err = np.linalg.norm(track.xy_px - rec.finger_xy_px[::9], axis=1)
    assert track.valid.all()
    assert np.median(err) < 3.0 and err.max() < 6.0, err.round(1)
    # The README's radius is "about 30 px; 26 px in plasticine_shortside".
    assert 25.0 < track.radius_px < 31.0

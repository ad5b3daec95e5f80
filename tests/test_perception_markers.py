"""Fingertip markers: detection, PnP + depth-plane refinement, gap filling (Section 4.3.1).

The scenes are independent of the synthetic world: an ArUco marker from
``cv2.aruco.generateImageMarker`` on a white card, warped by the homography of a known pose onto
an image, with the plane's exact depth. The pose error is measured against that known pose.
"""

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from deformjax import perception
from deformjax.perception import markers as M

K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
DEPTH_SCALE = 1e-4  # 0.1 mm units, as the synthetic world's sensor


def render_marker_cards(
    cards,
    shape=(480, 640),
    dictionary=cv2.aruco.DICT_5X5_50,
    border_bits=1,
    length_m=0.018,
    card_m=0.03,
    background_depth_m=0.8,
    seed=0,
    px=240,
    background=None,
):
    """RGB uint8 + depth uint16 of white cards carrying markers; ``cards`` = [(marker_id, R, t)]
    (marker frame: x right, y up, z out of the face, OpenCV's convention). ``background``: an
    optional ``(rgb uint8, depth_m float)`` scene to paste the cards into."""
    H, W = shape
    d = (
        dictionary
        if isinstance(dictionary, cv2.aruco.Dictionary)
        else cv2.aruco.getPredefinedDictionary(dictionary)
    )
    rng = np.random.default_rng(seed)
    if background is None:
        gray = cv2.GaussianBlur(rng.integers(60, 200, (H, W), dtype=np.uint8), (0, 0), 3)
        gray = np.repeat(gray[..., None], 3, axis=2)
        depth_m = np.full((H, W), background_depth_m)
    else:
        gray, depth_m = background[0].copy(), background[1].copy()
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    for marker_id, R, t in cards:
        marker = cv2.aruco.generateImageMarker(d, marker_id, px, borderBits=border_bits)
        pad = int(round(px * (card_m - length_m) / (2 * length_m)))
        tex = cv2.copyMakeBorder(marker, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
        s = length_m / px
        half = tex.shape[0] * s / 2
        S = np.array([[s, 0, -half + s / 2], [0, -s, half - s / 2], [0, 0, 1]])
        Hm = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ S
        warped = cv2.warpPerspective(tex, Hm, (W, H), flags=cv2.INTER_LINEAR)
        cover = cv2.warpPerspective(np.full_like(tex, 255), Hm, (W, H), flags=cv2.INTER_NEAREST) > 0
        gray = np.where(cover[..., None], warped[..., None], gray)
        n = R[:, 2]
        depth_m = np.where(cover, (n @ t) / (rays @ n), depth_m)
    return gray.astype(np.uint8), np.round(depth_m / DEPTH_SCALE).astype(np.uint16)


def random_pose(rng, dist=(0.3, 0.5), tilt_deg=40.0):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(axis * np.radians(rng.uniform(0, tilt_deg))).as_matrix() @ np.diag(
        [1.0, -1, -1]
    )
    z = rng.uniform(*dist)
    return R, np.array([rng.uniform(-0.1, 0.1) * z, rng.uniform(-0.08, 0.08) * z, z])


@pytest.fixture(scope="module")
def scenes():
    """Ten frames, three markers each (ids 0, 1, 2) at random poses, spaced across the image."""
    rng = np.random.default_rng(3)
    out = []
    for k in range(10):
        cards = []
        for f, x in enumerate((-0.07, 0.0, 0.07)):
            R, t = random_pose(rng)
            t = np.array([x * t[2] / 0.4, t[1], t[2]])
            cards.append((f, R, t))
        rgb, depth = render_marker_cards(cards, seed=k)
        out.append((rgb, depth, cards))
    return out


def _errors(poses, seen, cards):
    across, along, angle = [], [], []
    for f, R, t in cards:
        assert seen[f], f"finger {f + 1} not detected"
        err = poses[f, :3] - t
        ray = t / np.linalg.norm(t)
        along.append(abs(err @ ray))
        across.append(np.linalg.norm(err - (err @ ray) * ray))
        angle.append(
            perception.rotation_angle_deg(poses[f, 3:], perception.rotation_to_quaternion(R))
        )
    return np.array(across), np.array(along), np.array(angle)


def test_marker_pose_against_known_homography(scenes):
    errs = [
        _errors(*perception.detect_fingertips(rgb, depth, K, DEPTH_SCALE), cards)
        for rgb, depth, cards in scenes
    ]
    across, along, angle = (np.concatenate(e) for e in zip(*errs))
    assert across.max() <= 0.003, across.max()
    assert along.max() <= 0.005, along.max()
    assert angle.max() <= 5.0, angle.max()


def test_depth_refinement_beats_pnp_alone(scenes):
    """The plane fit matters: PnP alone on a 1.8 cm marker has centimetre depth errors or flips."""
    cfg = perception.MarkerConfig(refine_with_depth=False)
    errs = [
        _errors(*perception.detect_fingertips(rgb, depth, K, DEPTH_SCALE, cfg), cards)
        for rgb, depth, cards in scenes
    ]
    _, along, angle = (np.concatenate(e) for e in zip(*errs))
    refined = [
        _errors(*perception.detect_fingertips(rgb, depth, K, DEPTH_SCALE), cards)
        for rgb, depth, cards in scenes
    ]
    _, along_r, angle_r = (np.concatenate(e) for e in zip(*refined))
    assert np.median(along_r) < np.median(along)
    assert np.median(angle_r) < np.median(angle)


def test_fingertip_poses_fills_hidden_frames(scenes):
    """Hide finger 2's marker in some frames: valid marks them, positions are interpolated."""
    rgbs, depths = [], []
    hidden = {2, 3, 7}
    truth = []
    for t, (rgb, depth, cards) in enumerate(scenes):
        rgb = rgb.copy()
        if t in hidden:
            _, R, tt = cards[1]
            pts, _ = cv2.projectPoints(
                M.marker_object_points(0.03), cv2.Rodrigues(R)[0], tt, K, None
            )
            cv2.fillConvexPoly(rgb, np.round(pts.reshape(4, 2)).astype(np.int32), (128, 128, 128))
        rgbs.append(rgb)
        depths.append(depth)
        truth.append(cards[1][2])
    poses, valid = perception.fingertip_poses(np.stack(rgbs), np.stack(depths), K, DEPTH_SCALE)
    assert poses.shape == (10, 3, 7) and valid.shape == (10, 3)
    assert valid[:, [0, 2]].all()
    assert not valid[sorted(hidden), 1].any() and valid[[0, 1, 4, 5, 6, 8, 9], 1].all()
    truth = np.array(truth)
    # Frame 7 lies between seen frames 6 and 8; frames 2, 3 between 1 and 4.
    np.testing.assert_allclose(poses[7, 1, :3], (poses[6, 1, :3] + poses[8, 1, :3]) / 2, atol=1e-6)
    np.testing.assert_allclose(
        poses[2, 1, :3], poses[1, 1, :3] + (poses[4, 1, :3] - poses[1, 1, :3]) / 3, atol=1e-6
    )
    np.testing.assert_array_equal(poses[[2, 3], 1, 3:], poses[[1, 1], 1, 3:])
    np.testing.assert_array_equal(poses[7, 1, 3:], poses[6, 1, 3:])
    assert np.abs(poses[valid[:, 1], 1, :3] - truth[valid[:, 1]]).max() < 0.005


def test_never_seen_marker_names_the_finger(scenes):
    rgb, depth, _ = scenes[0]
    cfg = perception.MarkerConfig(finger_ids=(0, 1, 7))
    with pytest.raises(ValueError, match=r"finger 3 \(marker id 7\) was never detected"):
        perception.fingertip_poses(rgb[None], depth[None], K, DEPTH_SCALE, cfg)
    poses, valid = perception.fingertip_poses(
        rgb[None], depth[None], K, DEPTH_SCALE, cfg, on_missing="zeros"
    )
    assert valid[0].tolist() == [True, True, False]
    np.testing.assert_array_equal(poses[0, 2], [0, 0, 0, 1, 0, 0, 0])


def test_custom_dictionary_and_border_bits():
    """A dictionary built from bit patterns and a 2-bit border decode, with the ids of the
    patterns."""
    base = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_50)
    bits = np.stack(
        [
            cv2.aruco.Dictionary.getBitsFromByteList(base.bytesList[i : i + 1], 5)
            for i in (10, 20, 30)
        ]
    )
    custom = perception.custom_dictionary(bits[[2, 0, 1]])  # ids 0,1,2 are ArUco's 30,10,20
    rng = np.random.default_rng(0)
    cards = [(f, *random_pose(rng, tilt_deg=20)) for f in range(3)]
    for f in range(3):
        cards[f][2][0] = (-0.07 + 0.07 * f) * cards[f][2][2] / 0.4
    rgb, depth = render_marker_cards(cards, dictionary=custom, border_bits=2)
    cfg = perception.MarkerConfig(dictionary=custom, border_bits=2)
    poses, seen = perception.detect_fingertips(rgb, depth, K, DEPTH_SCALE, cfg)
    assert seen.all()
    across, along, angle = _errors(poses, seen, cards)
    assert across.max() < 0.003 and along.max() < 0.005 and angle.max() < 5
    # The default 1-bit-border detector reads none of them as fingers.
    _, seen_default = perception.detect_fingertips(
        rgb, depth, K, DEPTH_SCALE, perception.MarkerConfig()
    )
    assert not seen_default.any()


def test_color_and_depth_of_different_sizes(scenes):
    rgb, depth, _ = scenes[0]
    with pytest.raises(ValueError, match="differ in size"):
        perception.detect_fingertips(rgb, depth[:240, :320], K, DEPTH_SCALE)


def _reference_fill(poses, valid):
    """Plain-loop reference of Section 4.3.1's gap filling."""
    out = poses.copy()
    T, F, _ = poses.shape
    for f in range(F):
        seen = [t for t in range(T) if valid[t, f]]
        for t in range(T):
            if valid[t, f]:
                continue
            before = [s for s in seen if s < t]
            after = [s for s in seen if s > t]
            if before and after:
                a, b = before[-1], after[0]
                w = (t - a) / (b - a)
                out[t, f, :3] = (1 - w) * poses[a, f, :3] + w * poses[b, f, :3]
            else:
                out[t, f, :3] = poses[(before or after)[-1 if before else 0], f, :3]
            out[t, f, 3:] = poses[before[-1] if before else after[0], f, 3:]
    return out


@given(
    st.lists(st.booleans(), min_size=36, max_size=36).filter(
        lambda v: any(v[0::3]) and any(v[1::3]) and any(v[2::3])
    ),
    st.integers(0, 2**31 - 1),
)
def test_fill_gaps_matches_reference(pattern, seed):
    valid = np.array(pattern).reshape(12, 3)
    poses = np.random.default_rng(seed).normal(size=(12, 3, 7))
    filled = perception.fill_gaps(poses, valid)
    np.testing.assert_allclose(filled, _reference_fill(poses, valid), atol=1e-12)
    np.testing.assert_array_equal(filled[valid], poses[valid])


def test_quaternion_round_trip():
    R = Rotation.random(20, random_state=1).as_matrix()
    q = perception.rotation_to_quaternion(R)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(perception.quaternion_to_rotation(q), R, atol=1e-12)
    assert perception.rotation_angle_deg(q, q).max() < 1e-4


@pytest.fixture(scope="module")
def one_marker():
    """One tilted marker card: the image, its exact depth, the detected corners and PnP pose."""
    R, t = random_pose(np.random.default_rng(11), tilt_deg=30)
    rgb, depth = render_marker_cards([(0, R, t)])
    corners = M.detect_markers(rgb, M.MarkerConfig().detector())[0]
    p, Rp = M.pnp_pose(corners, K, 0.018)
    return depth, corners, p, Rp


def _refine(one_marker, depth, depth_scale=DEPTH_SCALE, min_depth_pixels=12):
    _, corners, p, Rp = one_marker
    return M.refine_with_depth(corners, p, Rp, depth, K, depth_scale, 0.018, min_depth_pixels)


def _centre_px(corners):
    return np.round(M.image_centre(corners)).astype(int)


@pytest.mark.parametrize(
    "offset_m",
    [
        0.01,  # within the marker's size in depth: removed by fit_plane's refit
        0.05,  # beyond it: removed before the fit (an SVD fit would tilt towards it)
    ],
)
def test_plane_refinement_rejects_outlying_depth(one_marker, offset_m):
    """A block of about a tenth of the marker's pixels lies behind it (a fingertip's edge, flying
    pixels): the refined pose is the one of the clean depth."""
    depth, corners, _, _ = one_marker
    p_clean, R_clean, ok_clean = _refine(one_marker, depth)
    assert ok_clean
    u0, v0 = _centre_px(corners)
    bad = depth.copy()
    bad[v0 - 6 : v0, u0 - 6 : u0 + 6] += np.uint16(round(offset_m / DEPTH_SCALE))
    p, R, ok = _refine(one_marker, bad)
    assert ok
    # The inliers are the clean pixels less the block: the fit moves by far less than one depth
    # unit (0.1 mm); a fit that keeps the block moves by about 1 mm and tilts by about 10 degrees.
    assert np.linalg.norm(p - p_clean) < 1e-4
    q, q_clean = perception.rotation_to_quaternion(R), perception.rotation_to_quaternion(R_clean)
    assert perception.rotation_angle_deg(q, q_clean) < 0.5


def test_fit_plane_refit_against_numpy_plane():
    """Points on a known plane plus a cluster 1 cm off it: the refit recovers the plane."""
    rng = np.random.default_rng(2)
    normal = np.array([0.2, -0.3, -1.0]) / np.linalg.norm([0.2, -0.3, -1.0])
    a = np.cross(normal, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    centre = np.array([0.02, -0.01, 0.4])
    uv = rng.uniform(-0.008, 0.008, (300, 2))
    pts = centre + uv[:, :1] * a + uv[:, 1:] * b
    pts[:30] += 0.01 * normal  # 10 % of the points 1 cm off the plane
    c, n = M.fit_plane(pts)
    # Exact points on the plane: only float64 rounding separates the fit from the truth.
    assert abs(abs(n @ normal) - 1.0) < 1e-9
    assert abs((c - centre) @ normal) < 1e-9


def test_too_few_depth_pixels_keep_the_pnp_pose(one_marker):
    """Fewer than ``min_depth_pixels`` valid depth pixels inside the marker: the PnP pose is kept
    unchanged; at the threshold the plane is fitted."""
    depth, corners, p, Rp = one_marker
    u0, v0 = _centre_px(corners)
    grid = [(v0 + dv, u0 + du) for dv in (-6, -2, 2, 6) for du in (-6, -2, 2, 6)]
    for count, refined in ((11, False), (12, True)):
        sparse = np.zeros_like(depth)
        for v, u in grid[:count]:
            sparse[v, u] = depth[v, u]
        pos, rot, ok = _refine(one_marker, sparse)
        assert ok is refined, count
        if not refined:
            assert pos is p and rot is Rp
    pos, rot, ok = _refine(one_marker, np.zeros_like(depth))
    assert not ok and pos is p and rot is Rp


def test_plane_off_the_marker_size_keeps_the_pnp_pose(one_marker):
    """Depth that puts the marker 1.5 times as far (its edges 50 % too long, beyond the 30 %
    tolerance) is not trusted; 1.2 times as far is within it and moves the pose."""
    depth, corners, p, Rp = one_marker
    pos, rot, ok = _refine(one_marker, depth, depth_scale=1.5 * DEPTH_SCALE)
    assert not ok and pos is p and rot is Rp
    pos, _, ok = _refine(one_marker, depth, depth_scale=1.2 * DEPTH_SCALE)
    assert ok and np.linalg.norm(pos) == pytest.approx(1.2 * np.linalg.norm(p), rel=0.02)


def test_detect_fingertips_falls_back_to_pnp_without_depth_under_a_marker(scenes):
    """No depth under marker 2 (a hole in the depth image): its pose is the PnP pose (the same
    solvePnP call computes both, so they are equal), the others are refined."""
    rgb, depth, cards = scenes[0]
    poses, seen = perception.detect_fingertips(rgb, depth, K, DEPTH_SCALE)
    pnp, _ = perception.detect_fingertips(
        rgb, depth, K, DEPTH_SCALE, perception.MarkerConfig(refine_with_depth=False)
    )
    corners = M.detect_markers(rgb, M.MarkerConfig().detector())[1]
    x0, y0 = np.floor(corners.min(axis=0)).astype(int) - 2
    x1, y1 = np.ceil(corners.max(axis=0)).astype(int) + 2
    holed = depth.copy()
    holed[y0:y1, x0:x1] = 0
    poses_h, seen_h = perception.detect_fingertips(rgb, holed, K, DEPTH_SCALE)
    assert seen_h.all()
    np.testing.assert_array_equal(poses_h[1], pnp[1])
    np.testing.assert_array_equal(poses_h[[0, 2]], poses[[0, 2]])
    assert not np.array_equal(poses[1], pnp[1])


# Frames of the closing hand in which a finger's marker is hidden (not drawn: occluded), by finger.
HIDDEN = {0: (3, 4, 5), 2: (8,)}


@pytest.fixture(scope="module")
def closing_hand():
    """The synthetic world's fingertip marker poses while the hand closes on the small sponge
    (frames 4-15 of a 60-frame squeeze: the fingertips move about 3 mm a frame), drawn as marker
    cards at those poses, with the markers of ``HIDDEN`` left out. Returns the detected and
    gap-filled poses, ``valid`` and the true poses [T,3,7]."""
    from deformjax.sim import hand, objects, world

    spec = objects.get_spec("small_sponge")
    geom = hand.geometry_for(spec)
    truth = world.fingertip_poses(hand.make_trajectory(spec, 0, 60, geom), geom)[4:16]
    truth = truth.astype(np.float64)
    rgbs, depths = [], []
    for t, tips in enumerate(truth):
        cards = [
            (f, perception.quaternion_to_rotation(tips[f, 3:]), tips[f, :3])
            for f in range(3)
            if t not in HIDDEN.get(f, ())
        ]
        rgb, depth = render_marker_cards(cards, seed=t)
        rgbs.append(rgb)
        depths.append(depth)
    poses, valid = perception.fingertip_poses(rgbs, depths, K, DEPTH_SCALE)
    return poses.astype(np.float64), valid, truth


def test_gap_filled_fingertips_against_the_synthetic_worlds_truth(closing_hand):
    """Hidden frames are scored against the true fingertip poses: a filled position is off the
    truth by at most the truth's own departure from the straight line between the seen frames
    around the gap, plus the detection error at those frames; a filled orientation by at most the
    true rotation since the last seen frame plus the detection error there (both bounds are the
    triangle inequality, so they hold for a correct fill whatever the detection error; the 1e-6 m
    and 1e-3 degree slack covers the float32 rounding of the returned poses)."""
    poses, valid, truth = closing_hand
    expected = np.ones_like(valid)
    for f, frames in HIDDEN.items():
        expected[list(frames), f] = False
    np.testing.assert_array_equal(valid, expected)
    pos_err = np.linalg.norm(poses[..., :3] - truth[..., :3], axis=-1)
    ang_err = perception.rotation_angle_deg(poses[..., 3:], truth[..., 3:])
    assert pos_err[valid].max() <= 0.005 and ang_err[valid].max() <= 5.0
    for f, frames in HIDDEN.items():
        a, b = frames[0] - 1, frames[-1] + 1  # the seen frames around the gap
        for t in frames:
            w = (t - a) / (b - a)
            line = (1 - w) * truth[a, f, :3] + w * truth[b, f, :3]
            bend = np.linalg.norm(line - truth[t, f, :3])
            assert pos_err[t, f] <= bend + max(pos_err[a, f], pos_err[b, f]) + 1e-6, (t, f)
            turned = perception.rotation_angle_deg(truth[a, f, 3:], truth[t, f, 3:])
            assert ang_err[t, f] <= turned + ang_err[a, f] + 1e-3, (t, f)
    # The gaps matter: holding the last seen position would be millimetres off the truth.
    held = np.linalg.norm(truth[5, 0, :3] - truth[2, 0, :3])
    assert held > 3 * pos_err[5, 0], (held, pos_err[5, 0])

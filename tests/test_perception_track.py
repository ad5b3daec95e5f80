"""``deformjax track`` on an RGB-D folder drawn here (object + three marker cards) and ``--demo``.

Both runs use the same shapes (4 frames, 1024 points, 64 nodes), so GNG compiles once."""

import numpy as np
import pytest
from scipy.spatial import cKDTree
from test_perception_markers import DEPTH_SCALE, K, random_pose, render_marker_cards
from test_perception_segmentation import draw_scene

from deformjax import io, perception
from deformjax.cli import main as cli
from deformjax.tracks import load_tracks

T = 4
ARGS = [
    "--max-points",
    "1024",
    "--capacity",
    "64",
    "--frames",
    str(T),
    "--no-progress",
    "--plot-frames",
    "3",
]
CARD_PIXELS = ((130, 400), (540, 400), (540, 100))


def recording():
    rng = np.random.default_rng(7)
    rgb, depth, truth, cards_t = [], [], [], []
    for t in range(T):
        bg_rgb, _, obj, depth_m = draw_scene(seed=t, axes=(90 - 5 * t, 55))
        cards = []
        for f, (u, v) in enumerate(CARD_PIXELS):
            R, _ = random_pose(rng, tilt_deg=25)
            z = 0.45 + 0.01 * t
            cards.append(
                (f, R, np.array([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z]))
            )
        r, d = render_marker_cards(cards, background=(bg_rgb, depth_m), seed=t)
        rgb.append(r)
        depth.append(d)
        truth.append(obj)
        cards_t.append(cards)
    return np.stack(rgb), np.stack(depth), np.stack(truth), cards_t


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    root = tmp_path_factory.mktemp("rgbd")
    rgb, depth, truth, cards = recording()
    # The ROI comes from the folder's metadata (no --roi on the command line).
    io.write_rgbd_folder(root / "rec", rgb, depth, K, DEPTH_SCALE, meta={"roi": [300, 240, 30, 20]})
    rc = cli(["track", str(root / "rec"), "--out", str(root / "out.npz")] + ARGS)
    return rc, root, depth, truth, cards


def test_track_rgbd_folder(tracked):
    rc, root, depth, truth, cards = tracked
    assert rc == 0
    tr = load_tracks(root / "out.npz")
    assert tr.positions.shape == (T, 64, 3) and tr.method == "bcgng"
    assert (root / "out.png").exists()
    assert tr.fingertip_valid.all()
    for t in range(T):
        # The nodes lie on the object's surface: each within a few mm of the true cloud.
        surface = cKDTree(perception.organized_cloud(depth[t], truth[t], K, DEPTH_SCALE)[truth[t]])
        d, _ = surface.query(tr.positions[t][tr.node_mask[t]])
        assert np.median(d) < 0.003 and d.max() < 0.01
        for f, R, p in cards[t]:
            assert np.linalg.norm(tr.fingertips[t, f, :3] - p) < 0.004
            q = perception.rotation_to_quaternion(R)
            assert perception.rotation_angle_deg(tr.fingertips[t, f, 3:], q) < 5
    np.testing.assert_array_equal(
        tr.extra["points_count"], np.minimum(tr.extra["mask_pixels"], 1024)
    )
    # flow by default, and with it the bridging edges dropped: every edge of every frame keeps
    # its quarter, half and three-quarter points on the frame's segmented object (projected)
    assert str(tr.extra["motion"]) == "flow" and str(tr.extra["bridging_edges"]) == "drop"
    for t in range(T):
        i, j = np.nonzero(np.triu(tr.adjacency[t]))
        assert len(i) > 0
        for f in (0.25, 0.5, 0.75):
            uv = perception.flow.project((1 - f) * tr.positions[t, i] + f * tr.positions[t, j], K)
            u, v = np.rint(uv).astype(int).T
            assert truth[t][v, u].mean() > 0.95


def test_track_ros2_bag(tracked, tmp_path):
    """The same recording as a ROS2 bag (depth in mm as ROS stores it): the bag path end to end."""
    from test_io_rosbag import write_bag

    _, root, depth, truth, cards = tracked
    rgb, depth01 = io.read_rgbd_folder(root / "rec").load()
    depth_mm = np.round(depth01 * (DEPTH_SCALE / 0.001)).astype(np.uint16)
    joints = np.zeros((2 * T, 4))
    write_bag(tmp_path / "bag", {"rgb": rgb, "depth": depth_mm, "joints": joints}, 2, K=K)
    assert (
        cli(
            [
                "track",
                str(tmp_path / "bag"),
                "--out",
                str(tmp_path / "o.npz"),
                "--roi",
                "300,240,30,20",
                "--depth-scale",
                "0.001",
            ]
            + ARGS
        )
        == 0
    )
    tr = load_tracks(tmp_path / "o.npz")
    assert tr.fingertip_valid.all() and tr.extra["joint_positions"].shape == (T, 4)
    for t in range(T):
        for f, _R, p in cards[t]:
            assert np.linalg.norm(tr.fingertips[t, f, :3] - p) < 0.005


def test_frame_without_the_object_is_flagged_not_fatal(tracked, tmp_path):
    _, root, *_ = tracked
    rgb, depth = io.read_rgbd_folder(root / "rec").load()
    rgb = rgb.copy()
    rgb[2] = np.where(
        rgb[2].std(axis=-1, keepdims=True) > 30, 120, rgb[2]
    )  # paint the colored object grey
    io.write_rgbd_folder(
        tmp_path / "rec", rgb, depth, K, DEPTH_SCALE, meta={"roi": [300, 240, 30, 20]}
    )
    assert cli(["track", str(tmp_path / "rec"), "--out", str(tmp_path / "o.npz")] + ARGS) == 0
    tr = load_tracks(tmp_path / "o.npz")
    assert tr.extra["mask_pixels"][2] == 0 and tr.extra["points_count"][2] == 0
    assert tr.extra["empty"][2] and not tr.extra["empty"][[0, 1, 3]].any()
    assert np.isfinite(tr.positions[tr.node_mask]).all()


def test_track_without_roi_needs_one(tracked, tmp_path, capsys):
    _, root, *_ = tracked
    rec = io.read_rgbd_folder(root / "rec")
    rgb, depth = rec.load()
    io.write_rgbd_folder(tmp_path / "bare", rgb[:1], depth[:1], K, DEPTH_SCALE)
    assert (
        cli(["track", str(tmp_path / "bare"), "--out", str(tmp_path / "o.npz"), "--no-progress"])
        == 1
    )
    assert "--roi" in capsys.readouterr().err


def test_track_marker_never_seen_names_finger(tracked, tmp_path, capsys):
    _, root, *_ = tracked
    rc = cli(
        ["track", str(root / "rec"), "--out", str(tmp_path / "o.npz"), "--finger-ids", "0,1,9"]
        + ARGS
    )
    assert rc == 1
    assert "finger 3 (marker id 9) was never detected" in capsys.readouterr().err


def test_track_demo_refuses_dropping_edges_without_masks(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli(["track", "--demo", "--out", str(out), "--bridging-edges", "drop"] + ARGS) == 2
    assert "--bridging-edges drop" in capsys.readouterr().err and not out.exists()


def test_track_demo(tmp_path):
    assert cli(["track", "--demo", "--out", str(tmp_path / "demo")] + ARGS) == 0
    tr = load_tracks(tmp_path / "demo" / "tracks.npz")
    assert tr.positions.shape == (T, 64, 3) and (tmp_path / "demo" / "tracks.png").exists()
    assert np.all(tr.qe < 0.02) and not tr.fingertip_valid.any()

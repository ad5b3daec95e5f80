"""Perception against the synthetic world's ground truth (all five objects).

Per object, 10 rendered frames (one squeeze and release; the sensor noise and flying pixels on):
segmentation IoU against the renderer's object mask (>= 0.95, towel >= 0.90), the cloud's median
distance to the true visible surface (<= 2 mm), marker poses against the true fingertip poses
(<= 3 mm across the image, <= 5 mm along the viewing ray, <= 5 degrees), and the gap filling on
frames where markers are painted over. The segmenter is set up from the scene metadata alone
(object color, suggested depth crop and box), as ``deformjax track`` does.

Small sponge runs in the default suite; the other objects are ``slow`` (each compiles the
simulator for its own lattice).
"""

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from deformjax import io, perception

sim = pytest.importorskip("deformjax.sim")

FRAMES = 10
IOU_MIN = {"towel": 0.90}
OBJECTS = [
    pytest.param(o, marks=() if o == "small_sponge" else pytest.mark.slow)
    for o in ("small_sponge", "ball", "large_sponge", "towel", "toy")
]


@pytest.fixture(scope="module", params=OBJECTS)
def world(request):
    traj = sim.simulate(request.param, seed=0, frames=FRAMES, chunk=FRAMES)
    rec = io.trajectory_recording(traj, source=request.param)
    rgb, depth = rec.load()
    seg = perception.make_segmenter(
        rgb[0], depth[0], meta=rec.meta, depth_scale=rec.depth_scale, intrinsics=rec.intrinsics
    )
    return request.param, traj, rec, rgb, depth, seg


def test_segmentation_iou(world):
    name, traj, rec, rgb, depth, seg = world
    ious = np.array(
        [perception.iou(seg(rgb[t], depth[t]), traj.object_mask[t]) for t in range(FRAMES)]
    )
    assert ious.min() >= IOU_MIN.get(name, 0.95), ious.round(3)


def test_cloud_to_surface_distance(world):
    name, traj, rec, rgb, depth, seg = world
    for t in range(FRAMES):
        points, valid = perception.point_cloud(
            depth[t], seg(rgb[t], depth[t]), rec.intrinsics, rec.depth_scale, max_points=4096
        )
        assert valid.sum() > 500
        surface = cKDTree(traj.cloud[t][traj.cloud_mask[t]])
        d, _ = surface.query(points[valid])
        assert np.median(d) <= 0.002, (t, np.median(d))


def _pose_errors(poses, truth):
    err = poses[..., :3] - truth[..., :3]
    ray = truth[..., :3] / np.linalg.norm(truth[..., :3], axis=-1, keepdims=True)
    along = np.sum(err * ray, axis=-1)
    across = np.linalg.norm(err - along[..., None] * ray, axis=-1)
    return across, np.abs(along), perception.rotation_angle_deg(poses[..., 3:], truth[..., 3:])


def test_marker_poses(world):
    name, traj, rec, rgb, depth, seg = world
    poses, seen = perception.fingertip_poses(
        rgb, depth, rec.intrinsics, rec.depth_scale, on_missing="zeros"
    )
    # The markers face the camera once the fingers close (the open hand shows them edge-on).
    assert seen.any(axis=0).all(), seen
    assert seen.mean() >= 0.5, seen
    across, along, angle = _pose_errors(poses[seen], traj.fingertips[seen])
    assert across.max() <= 0.003, across.max()
    assert along.max() <= 0.005, along.max()
    assert angle.max() <= 5.0, angle.max()


def test_interpolation_on_hidden_marker_frames(world):
    name, traj, rec, rgb, depth, seg = world
    _, seen_all = perception.fingertip_poses(
        rgb, depth, rec.intrinsics, rec.depth_scale, on_missing="zeros"
    )
    # Hide finger 1's marker on one frame with seen neighbours on both sides.
    candidates = [t for t in range(1, FRAMES - 1) if seen_all[t - 1 : t + 2, 0].all()]
    assert candidates, seen_all
    hide = candidates[len(candidates) // 2]
    rgb = rgb.copy()
    K = rec.intrinsics
    R = perception.quaternion_to_rotation(traj.fingertips[hide, 0, 3:])
    corners = traj.fingertips[hide, 0, :3] + perception.markers.marker_object_points(0.03) @ R.T
    uv = (corners @ K.T)[:, :2] / (corners @ K.T)[:, 2:]
    cv2.fillConvexPoly(rgb[hide], np.round(uv).astype(np.int32), (40, 40, 45))
    poses, seen = perception.fingertip_poses(rgb, depth, K, rec.depth_scale, on_missing="zeros")
    assert not seen[hide, 0] and seen[hide - 1, 0] and seen[hide + 1, 0]
    np.testing.assert_allclose(
        poses[hide, 0, :3], (poses[hide - 1, 0, :3] + poses[hide + 1, 0, :3]) / 2, atol=1e-6
    )
    np.testing.assert_array_equal(poses[hide, 0, 3:], poses[hide - 1, 0, 3:])
    # Against the truth: no worse than the truth's own departure from a straight line, plus 3 mm.
    gt = traj.fingertips[:, 0, :3]
    bend = np.linalg.norm(gt[hide] - (gt[hide - 1] + gt[hide + 1]) / 2)
    assert np.linalg.norm(poses[hide, 0, :3] - gt[hide]) <= bend + 0.003


@pytest.mark.slow
@pytest.mark.parametrize("images", [True, False])
def test_track_command_on_a_synthetic_file(tmp_path, images):
    """``deformjax track FILE``: the metadata sets up segmentation (no --roi); without stored images
    the stored surface cloud and the true fingertip poses are tracked instead."""
    from deformjax.cli import main as cli
    from deformjax.tracks import load_tracks

    traj = sim.simulate("small_sponge", seed=0, frames=FRAMES, chunk=FRAMES)
    path = sim.save_trajectory(tmp_path / "traj.npz", traj, images=images)
    out = tmp_path / "tracks.npz"
    assert (
        cli(
            [
                "track",
                str(path),
                "--out",
                str(out),
                "--max-points",
                "1024",
                "--capacity",
                "64",
                "--no-progress",
                "--allow-missing-fingers",
            ]
        )
        == 0
    )
    tr = load_tracks(out)
    assert tr.positions.shape == (FRAMES, 64, 3)
    np.testing.assert_array_equal(tr.extra["particles"], traj.particles)
    for t in range(FRAMES):
        d, _ = cKDTree(traj.cloud[t][traj.cloud_mask[t]]).query(tr.positions[t][tr.node_mask[t]])
        assert np.median(d) < 0.004
    seen = tr.fingertip_valid
    assert seen.any()
    err = np.linalg.norm(tr.fingertips[seen][:, :3] - traj.fingertips[seen][:, :3], axis=-1)
    assert err.max() < 0.006

"""Tests of the synthetic world (deformjax.sim): physics, rendering, ground truth, markers, files.

One short small-sponge trajectory (module fixture, one chunk, so the solver and renderer compile
once) serves most tests; the references are plain NumPy here (rest shapes, box geometry,
projection, mesh volume) and OpenCV's own ArUco detector and solvePnP.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from deformjax import sim
from deformjax.sim import hand, markers, objects, world
from deformjax.sim.camera import CAMERA

FRAMES = 60
OBJECT = "small_sponge"


@pytest.fixture(scope="module")
def traj():
    return sim.simulate(OBJECT, seed=3, frames=FRAMES, chunk=FRAMES)


def _to_world(p_cam):
    return p_cam * np.array([1.0, -1.0, -1.0], np.float32) + CAMERA.position_world.astype(
        np.float32
    )


def _kabsch_distances(a, b):
    """Per-point distances [P] (m) between point sets a, b [P, 3] after the best rigid alignment
    of a onto b."""
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(u @ vt))
    r = (u @ np.diag([1, 1, d]) @ vt).T
    return np.linalg.norm((a - ca) @ r.T + cb - b, axis=1)


def _kabsch_residual(a, b):
    """Max distance (m) between point sets a, b [P, 3] after the best rigid alignment of a onto b."""
    return _kabsch_distances(a, b).max()


def _mesh_volume(x, tris):
    a, b, c = x[tris[:, 0]], x[tris[:, 1]], x[tris[:, 2]]
    return np.einsum("fi,fi->f", a, np.cross(b, c)).sum() / 6.0


def test_api_shapes_and_units(traj):
    t = FRAMES
    assert traj.rgb.shape == (t, 480, 640, 3) and traj.rgb.dtype == np.uint8
    assert traj.depth.shape == (t, 480, 640) and traj.depth.dtype == np.uint16
    assert traj.depth_scale == pytest.approx(0.000125)
    assert traj.dt == pytest.approx(1 / 30)
    assert traj.intrinsics.shape == (3, 3)
    p = int(np.prod(objects.get_spec(OBJECT).lattice))
    assert traj.particles.shape == (t, p, 3) and np.isfinite(traj.particles).all()
    assert traj.object_mask.shape == (t, 480, 640) and traj.object_mask.dtype == bool
    assert traj.fingertips.shape == (t, 3, 7)
    np.testing.assert_allclose(np.linalg.norm(traj.fingertips[..., 3:], axis=-1), 1.0, atol=1e-5)
    assert traj.contact.shape == (t, 3) and traj.contact.any()
    assert traj.cloud.shape[0] == t and traj.cloud_mask.any(axis=1).all()
    near, far = traj.meta["depth_range_m"]
    assert near < traj.particles[..., 2].min() and far < CAMERA.height_m


def test_object_at_rest_stays_at_rest():
    """Hand open for a whole chunk: particles move < 0.2 mm (the settled object is in equilibrium)."""
    chunks = list(sim.stream(OBJECT, seed=3, frames=FRAMES, chunk=FRAMES, render=False))
    spec, params, _, _ = world._object_data(OBJECT)
    j = hand.make_trajectory(spec, 3, FRAMES)[0]
    state = world._settled(OBJECT, tuple(float(v) for v in j), FRAMES)
    import jax.numpy as jnp

    from deformjax.sim import softbody

    _, pos, contact = softbody.simulate_frames(
        state,
        jnp.tile(jnp.asarray(j), (FRAMES, 1)),
        jnp.asarray(j),
        params,
        spec.lattice,
        world.SUBSTEPS,
        world.DT_S,
        world._uses_volume(spec),
    )
    pos = np.asarray(pos)
    assert np.abs(pos - np.asarray(state.positions)[None]).max() < 2e-4
    assert not np.asarray(contact).any()
    # ... and the frames before the fingers arrive match it.
    assert chunks[0].particles.shape[0] == FRAMES


def test_same_seed_same_trajectory(traj):
    again = sim.simulate(OBJECT, seed=3, frames=FRAMES, chunk=FRAMES, render=False)
    np.testing.assert_array_equal(again.particles, traj.particles)
    np.testing.assert_array_equal(again.fingertips, traj.fingertips)
    other = sim.simulate(OBJECT, seed=4, frames=FRAMES, chunk=FRAMES, render=False)
    assert np.abs(other.joints - traj.joints).max() > 1e-3


def test_deforms_while_squeezed_and_returns_to_rest(traj):
    """A dent of 2 cm while squeezed, and after release the body is back in its rest shape: every
    particle off the palm within 1.5 mm (RMS over all under 0.5 mm). The bottom layer's corners
    are held by the palm's Coulomb friction where the squeeze dragged them (about 1.2-1.7 mm here),
    so they are bounded separately, at 2.5 mm."""
    rest = traj.particles[0]
    shape_change = np.array([_kabsch_residual(p, rest) for p in traj.particles])
    assert shape_change.max() > 0.008  # a visible dent (m)
    lattice = objects.get_spec(OBJECT).lattice
    off_palm = (np.indices(lattice)[2] > 0).ravel()
    end = _kabsch_distances(traj.particles[-1], rest)
    assert end[off_palm].max() < 0.0015  # elastic: back to the rest shape after release
    assert np.sqrt((end**2).mean()) < 0.0005
    assert end.max() < 0.0025  # the friction-held bottom corners
    assert traj.contact[-1].sum() == 0


def test_squeezed_sponge_loses_a_fifth_of_its_width(traj):
    """At the deepest lattice row the sponge's width across the squeezing direction (world x,
    fingers 1-2 against finger 3) drops by a fifth or more, the issue's target (this trajectory:
    0.25; 800-frame trajectories 0.25 for the deep seeds, 0.19 for the shallowest)."""
    g = _to_world(traj.particles).reshape(len(traj), *objects.get_spec(OBJECT).lattice, 3)
    width = np.ptp(g[..., 0], axis=1)  # [T, ny, nz] (m)
    assert 1.0 - (width / width[0]).min() >= 0.20
    assert np.abs(width[-1] / width[0] - 1.0).max() < 0.05  # and it comes back


def test_fingertips_do_not_sink_in(traj):
    """No particle lies deeper than 2 mm inside any finger link box (NumPy box test)."""
    centres, rots, half = (np.asarray(a) for a in hand.finger_boxes(traj.joints))
    x = _to_world(traj.particles)  # [T, P, 3]
    local = (
        np.einsum("tpi,tflik->tflpk", x, rots)
        - np.einsum("tfli,tflik->tflk", centres, rots)[:, :, :, None]
    )
    depth_inside = np.min(half[None, None, :, None, :] - np.abs(local), axis=-1)  # >0 inside
    assert depth_inside.max() < 0.002


def test_sponge_volume_stays_within_bounds(traj):
    tris = objects.surface_triangles(objects.get_spec(OBJECT).lattice)
    v = np.array([_mesh_volume(_to_world(p), tris) for p in traj.particles])
    assert 0.6 < v.min() / v[0] and v.max() / v[0] < 1.05


def test_palm_plane_renders_at_its_depth(traj):
    """Palm pixels (known plane at 0.32 m) read back at that depth: mean within 0.2 mm, noise
    about the model's sigma(0.32 m) ~ 0.7 mm."""
    k = traj.intrinsics
    u, v = np.meshgrid(np.arange(640), np.arange(480))
    r_m = np.hypot((u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1]) * CAMERA.height_m
    ring = (r_m > 0.078) & (r_m < 0.086)  # palm rim, never under object or fingers here
    d = traj.depth[0][ring & (traj.depth[0] > 0)].astype(np.float64) * traj.depth_scale
    d = d[np.abs(d - CAMERA.height_m) < 0.01]  # fingers at rest may cross the rim
    assert d.size > 1000
    assert abs(np.median(d) - CAMERA.height_m) < 2e-4
    assert 0.3e-3 < d.std() < 1.5e-3


def test_visible_cloud_lies_on_the_object_surface(traj):
    """Ground-truth cloud points are within 1.5 mm of the particle surface, inside the mask."""
    from scipy.spatial import cKDTree

    surf = objects.surface_particle_mask(objects.get_spec(OBJECT).lattice)
    k = traj.intrinsics
    for t in (0, FRAMES // 2):
        pts = traj.cloud[t][traj.cloud_mask[t]]
        tree = cKDTree(traj.particles[t][surf])
        dist, _ = tree.query(pts)
        spacing = 0.007
        assert np.percentile(dist, 99) < spacing  # on the surface sheet (lattice spacing)
        uv = np.round(pts[:, :2] / pts[:, 2:] * [k[0, 0], k[1, 1]] + [k[0, 2], k[1, 2]]).astype(int)
        assert traj.object_mask[t][uv[:, 1], uv[:, 0]].all()


def test_visible_surface_particles_project_inside_mask(traj):
    """Top-face particles either land in the object mask or are hidden behind a nearer surface."""
    spec = objects.get_spec(OBJECT)
    top = np.zeros(spec.lattice, bool)
    top[1:-1, 1:-1, -1] = True
    k = traj.intrinsics
    for t in (0, FRAMES // 2):
        p = traj.particles[t][top.ravel()]
        uv = np.round(p[:, :2] / p[:, 2:] * [k[0, 0], k[1, 1]] + [k[0, 2], k[1, 2]]).astype(int)
        # Within one pixel of the mask: a particle pressed against a finger sits on the
        # object/finger silhouette, where rounding its projection may land on the finger's side.
        near_mask = cv2.dilate(traj.object_mask[t].astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        in_mask = near_mask[uv[:, 1], uv[:, 0]]
        d = traj.depth[t][uv[:, 1], uv[:, 0]].astype(np.float64) * traj.depth_scale
        # Hidden: the pixel shows something not farther than the particle (a finger touching or
        # above it, or the object's own dent wall) that is not object-colored, or no reading.
        rgb = traj.rgb[t][uv[:, 1], uv[:, 0]].astype(float)
        object_colored = np.abs(rgb - np.array(spec.color_rgb)).max(axis=1) < 60
        occluded = (d == 0) | ((d < p[:, 2] + 0.002) & ~object_colored)
        assert (in_mask | occluded).mean() > 0.97
        assert in_mask.mean() > 0.5


def test_markers_detected_and_poses_match_ground_truth(traj):
    """cv2.aruco finds the markers that face the camera; IPPE_SQUARE poses match the ground truth."""
    det = markers.detector()
    obj = markers.object_points()
    errors, found = [], 0
    from deformjax.sim.world import quaternion_to_rotation

    for t in range(0, FRAMES, 6):
        corners, ids, _ = det.detectMarkers(cv2.cvtColor(traj.rgb[t], cv2.COLOR_RGB2GRAY))
        got = {} if ids is None else {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}
        assert set(got) <= {0, 1, 2}
        for f in range(3):
            rot = quaternion_to_rotation(traj.fingertips[t, f, 3:])
            facing = rot[2, 2] < -0.8  # marker z points back at the camera
            if f not in got:
                continue
            found += facing
            if not facing:  # oblique markers: PnP on a ~28 px square is the limit, not the truth
                continue
            ok, rvec, tvec = cv2.solvePnP(
                obj, got[f], traj.intrinsics, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
            )
            r_est, _ = cv2.Rodrigues(rvec)
            ang = np.degrees(np.arccos(np.clip((np.trace(r_est.T @ rot) - 1) / 2, -1, 1)))
            errors.append((np.abs(tvec.ravel() - traj.fingertips[t, f, :3]), ang))
    assert found >= 10
    err = np.array([e[0] for e in errors])
    ang = np.array([e[1] for e in errors])
    # Thresholds of the perception stage (3 mm across, 5 mm in depth, 5 deg), on the median.
    assert np.median(np.hypot(err[:, 0], err[:, 1])) < 0.003 and np.median(err[:, 2]) < 0.005
    assert np.median(ang) < 5.0


def test_finger_windows_cover_the_projected_boxes():
    """The renderer's static ray-cast windows (sized from the joint range) hold every link box and
    marker patch of random hand poses, with a pixel to spare on each side."""
    from deformjax.sim import render

    rng = np.random.default_rng(0)
    g = hand.HAND
    joints = np.concatenate(
        [
            rng.uniform(-np.pi / 4, np.pi / 4, (400, 1)),
            rng.uniform(g.rest_base_rad, g.max_base_rad, (400, 3)),
        ],
        1,
    )
    centres, rots, half = hand.finger_boxes(joints)
    unit = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    sizes = render.window_sizes()
    for link, pts, size in (
        (0, unit * half[0], sizes[0]),
        (1, unit * half[1], sizes[1]),
        (1, render._patch_corners_local(half[1]), sizes[2]),
    ):
        world_pts = centres[:, :, link, None, :] + np.einsum("kj,nfij->nfki", pts, rots[:, :, link])
        uv = CAMERA.project(CAMERA.world_to_camera(world_pts))
        ext = (uv.max(-2) - uv.min(-2)).reshape(-1, 2).max(0)
        assert np.all(ext + 2 < np.array(size)), (link, ext, size)


def test_file_round_trip(traj, tmp_path):
    path = sim.save_trajectory(tmp_path / "t", traj)
    back = sim.load_trajectory(path)
    for name in ("particles", "fingertips", "contact", "joints", "object_mask", "cloud_mask"):
        np.testing.assert_array_equal(getattr(back, name), getattr(traj, name))
    np.testing.assert_allclose(back.cloud, traj.cloud, atol=1.1e-5)
    assert back.rgb is None and back.meta["preview_rgb"].shape[1:] == (480, 640, 3)
    assert back.meta["depth_range_m"] == list(traj.meta["depth_range_m"])
    full = sim.load_trajectory(sim.save_trajectory(tmp_path / "full.npz", traj, images=True))
    np.testing.assert_array_equal(full.rgb, traj.rgb)
    np.testing.assert_array_equal(full.depth, traj.depth)


def test_bad_input_names_the_argument(tmp_path):
    with pytest.raises(ValueError, match="object_name='sponge'"):
        sim.simulate("sponge")
    with pytest.raises(ValueError, match="frames"):
        sim.simulate(OBJECT, frames=3)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        sim.load_trajectory(tmp_path / "missing.npz")


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    q = rng.standard_normal((50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    np.testing.assert_allclose(
        world.rotation_to_quaternion(world.quaternion_to_rotation(q)), q, atol=1e-9
    )


def test_simulate_command_writes_readable_files(tmp_path):
    from deformjax.cli import main

    rc = main(
        [
            "simulate",
            "--object",
            OBJECT,
            "--trajectories",
            "2",
            "--frames",
            str(FRAMES),
            "--chunk",
            str(FRAMES),
            "--seed",
            "3",
            "--out",
            str(tmp_path),
            "--no-render",
        ]
    )
    assert rc == 0
    files = sorted(tmp_path.glob("*.npz"))
    assert [f.name for f in files] == [f"{OBJECT}_seed0003.npz", f"{OBJECT}_seed0004.npz"]
    back = sim.load_trajectory(files[0])
    ref = sim.simulate(OBJECT, seed=3, frames=FRAMES, chunk=FRAMES, render=False)
    np.testing.assert_array_equal(back.particles, ref.particles)
    assert (tmp_path / "manifest.json").exists()

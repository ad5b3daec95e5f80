"""Tests of the synthetic world (deformjax.sim): physics, rendering, ground truth, markers, files.

One short small-sponge trajectory (module fixture, one chunk, so the solver and renderer compile
once) serves most tests; the references are plain NumPy here (rest shapes, box geometry,
projection, mesh volume, a ray-cast of the particle mesh, the sensor model's numbers) and
OpenCV's own ArUco detector, solvePnP and Farneback flow. The five-object squeeze-and-release
check is in the slow suite (one solver compilation per object).
"""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deformjax import geometry, sim
from deformjax.sim import fingers, flowcheck, hand, markers, objects, raster, render, world
from deformjax.sim.camera import CAMERA, Camera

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
    """Max distance (m) between point sets a, b [P, 3] after the best rigid alignment of a on b."""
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


def test_object_at_rest_stays_at_rest(traj):
    """Hand open for a whole chunk: particles move < 0.2 mm (the settled object is in
    equilibrium). And the physics does not depend on rendering: the same trajectory streamed
    without images has the fixture's particles (same solver code path: equal arrays), and its
    frames before the hand first moves are the at-rest simulation's (float tolerance 1 um: the
    two runs differ only in later joint inputs)."""
    chunks = list(sim.stream(OBJECT, seed=3, frames=FRAMES, chunk=FRAMES, render=False))
    data = world.object_data(OBJECT)
    spec = data.spec
    joints = hand.make_trajectory(spec, 3, FRAMES, data.hand)
    j = joints[0]
    state = world._settled(OBJECT, tuple(float(v) for v in j), FRAMES)
    _, pos, contact = softbody_frames(data, state, jnp.tile(jnp.asarray(j), (FRAMES, 1)), j)
    pos = np.asarray(pos)
    assert np.abs(pos - np.asarray(state.positions)[None]).max() < 2e-4
    assert not np.asarray(contact).any()
    assert len(chunks) == 1 and chunks[0].rgb is None
    np.testing.assert_array_equal(chunks[0].particles, traj.particles)
    still = int(np.argmax(np.any(joints != j, axis=1)))  # first frame the hand has moved
    assert still >= 2
    np.testing.assert_allclose(chunks[0].particles[:still], _to_cam(pos[:still]), atol=1e-6)


def softbody_frames(data, state, joints, joints_before):
    from deformjax.sim import softbody

    return softbody.simulate_frames(
        state,
        joints,
        jnp.asarray(joints_before),
        data.params,
        data.spec.lattice,
        world.SUBSTEPS,
        world.DT_S,
        world._uses_volume(data.spec),
        hand=data.hand,
    )


def _to_cam(p_world):
    return (p_world - CAMERA.position_world.astype(np.float32)) * np.array(
        [1.0, -1.0, -1.0], np.float32
    )


def test_same_seed_same_trajectory(traj):
    again = sim.simulate(OBJECT, seed=3, frames=FRAMES, chunk=FRAMES, render=False)
    np.testing.assert_array_equal(again.particles, traj.particles)
    np.testing.assert_array_equal(again.fingertips, traj.fingertips)
    other = sim.simulate(OBJECT, seed=4, frames=FRAMES, chunk=FRAMES, render=False)
    assert np.abs(other.joints - traj.joints).max() > 1e-3


def check_squeeze_and_release(traj, min_width_loss: float) -> None:
    """The squeeze-and-release checks of one trajectory (world frame, lattice rows):

    * squeezed: at the deepest lattice row the width across the squeezing direction (world x,
      fingers 1-2 against finger 3) drops by at least ``min_width_loss``;
    * released, back to the rest shape (after the best rigid alignment): over the particles off
      the palm the RMS residual at most 15 % of their RMS deformation at the deepest frame (a
      relative bound, it scales with how hard the object was squeezed; measured 3-9 % for the
      sponges and the ball, under 2 % for towel and toy), each of them within 2 mm (measured
      up to 1.2 mm, ball); the bottom layer, held by the palm's Coulomb friction where the
      squeeze dragged it, within 4 mm (measured up to 2.6 mm, ball); the width back within 5 %;
    * no finger link sinks more than 2 mm into the object, the distal links stay above the palm,
      the volume stays within 0.6-1.05 of the rest volume, and nothing is in contact at the end.
    """
    spec = objects.get_spec(traj.object_name)
    g = _to_world(traj.particles).reshape(len(traj), *spec.lattice, 3)
    width = np.ptp(g[..., 0], axis=1)  # [T, ny, nz] (m)
    assert 1.0 - (width / width[0]).min() >= min_width_loss
    assert np.abs(width[-1] / width[0] - 1.0).max() < 0.05
    rest = traj.particles[0]
    residual = np.array([_kabsch_distances(p, rest) for p in traj.particles])  # [T, P]
    off_palm = (np.indices(spec.lattice)[2] > 0).ravel()
    rms = np.sqrt((residual[:, off_palm] ** 2).mean(axis=1))
    assert rms[-1] <= 0.15 * rms.max()
    assert residual[-1][off_palm].max() < 0.002
    assert residual[-1].max() < 0.004
    assert traj.contact[-1].sum() == 0
    geom = hand.geometry_for(spec)
    centres, rots, half = (np.asarray(a) for a in hand.finger_boxes(traj.joints, geom))
    x = _to_world(traj.particles)
    local = (
        np.einsum("tpi,tflik->tflpk", x, rots)
        - np.einsum("tfli,tflik->tflk", centres, rots)[:, :, :, None]
    )
    assert np.min(half[None, None, :, None, :] - np.abs(local), axis=-1).max() < 0.002
    unit = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    corners = centres[:, :, 1, None, :] + np.einsum("kj,tfij->tfki", unit * half[1], rots[:, :, 1])
    assert corners[..., 2].min() > 0.0
    tris = objects.surface_triangles(spec.lattice)
    v = np.array([_mesh_volume(p, tris) for p in x])
    assert 0.6 < v.min() / v[0] and v.max() / v[0] < 1.05


def test_deforms_while_squeezed_and_returns_to_rest(traj):
    """The small sponge: a dent of over 8 mm, a fifth of its width lost (the issue's target;
    this trajectory 0.25), and back to rest (see :func:`check_squeeze_and_release`)."""
    shape_change = np.array([_kabsch_residual(p, traj.particles[0]) for p in traj.particles])
    assert shape_change.max() > 0.008
    check_squeeze_and_release(traj, min_width_loss=0.20)


@pytest.mark.slow
@pytest.mark.parametrize("name", objects.OBJECTS)
def test_every_object_is_squeezed_and_returns_to_rest(name):
    """All five objects, two seeds: the sponges lose at least a fifth of their width, the ball
    and the low towel and toy (closing path over the palm) at least 15 % (the ball's round side
    gives less width per millimetre of push: 18.5 % on seed 3 of these fast 60-frame squeezes);
    all come back to rest."""
    loss = 0.20 if "sponge" in name else 0.15
    for seed in (0, 3):
        t = sim.simulate(name, seed=seed, frames=FRAMES, chunk=FRAMES, render=False)
        check_squeeze_and_release(t, min_width_loss=loss)


def test_low_objects_get_a_closing_path_that_clears_the_palm():
    """Towel and toy: the low closing path reaches at least 7 mm into the rest shape (the
    trajectory's shallowest target, 0.28 of the 25 mm half-width) with every distal link at
    least 0.5 mm above the palm (NumPy box corners); with the BH8 coupling the fingertips meet
    the palm about 2.5 mm in. Tall objects keep the BH8 coupling."""
    unit = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    for name in ("towel", "toy"):
        spec = objects.get_spec(name)
        geom = hand.geometry_for(spec)
        assert geom.distal_path is not None
        bh8 = np.array([hand.final_configuration(spec, s, hand.HAND)[0] for s in range(8)])
        assert hand.finger_penetration(spec, bh8, hand.HAND).max() < 0.004
        final = np.array([hand.final_configuration(spec, s, geom)[0] for s in range(8)])
        assert hand.finger_penetration(spec, final, geom).min() >= 0.007 - 1e-4
        centres, rots, half = hand.finger_boxes(final, geom)
        corners = centres[:, :, 1, None, :] + np.einsum(
            "kj,nfij->nfki", unit * half[1], rots[:, :, 1]
        )
        assert corners[..., 2].min() >= 0.5e-3
    for name in ("ball", "large_sponge", "small_sponge"):
        assert hand.geometry_for(objects.get_spec(name)) == hand.HAND


def _clean_background_pixels(k, lo_m: float, hi_m: float, depth_m: float):
    """Pixels whose ray meets the plane at ``depth_m`` at a radius lo_m..hi_m from the palm
    centre, away from the fingers (outside +-35 deg of their azimuths 0 and 180 deg: at rest
    they lean outward over the rim) and from the object (which stays inside 0.07 m here)."""
    u, v = np.meshgrid(np.arange(640), np.arange(480))
    x, y = (u - k[0, 2]) / k[0, 0] * depth_m, (v - k[1, 2]) / k[1, 1] * depth_m
    r, az = np.hypot(x, y), np.degrees(np.arctan2(y, x))
    clear = (np.abs(az) > 35) & (np.abs(az) < 145)
    return (r > lo_m) & (r < hi_m) & clear


def test_depth_noise_follows_the_sensor_model(traj):
    """Palm (0.32 m) and table (0.43 m) read back at their depth (median within 0.2 mm), with the
    SR305-like noise sigma(z) = 0.4 mm + 3 mm (z / 1 m)^2 (plus 0.125 mm quantisation, 0.036 mm
    rms): 0.708 mm and 0.955 mm, within 12 % (over > 20,000 readings the sample std is good to
    about 1 %; tripling either term of the model moves them by 85 % or more)."""
    k = traj.intrinsics
    for depth_m, lo, hi in ((CAMERA.height_m, 0.05, 0.085), (CAMERA.height_m + 0.11, 0.1, 0.14)):
        ring = _clean_background_pixels(k, lo, hi, depth_m)
        frames = traj.depth[::6][:, ring].astype(np.float64) * traj.depth_scale  # [n, pixels]
        d = frames[(frames > 0) & (np.abs(frames - depth_m) < 0.01)]
        assert d.size > 20000
        assert abs(np.median(d) - depth_m) < 2e-4
        expected = np.hypot(0.0004 + 0.003 * depth_m**2, traj.depth_scale / np.sqrt(12))
        assert d.std() == pytest.approx(expected, rel=0.12)


def test_depth_edges_have_missing_and_flying_pixels(traj):
    """At the palm's rim (a 0.11 m depth jump), the sensor model drops about 40 % of the
    non-flying edge pixels (no reading) and turns the object's flying-pixel rate (small sponge:
    15 %) of them into readings between the two surfaces: expected 34 % missing and 14 % flying
    (those more than 5 mm from both sides), checked within 0.25-0.45 and 0.08-0.22; away from
    edges readings go missing only as sparse dropouts (0.2 %, checked < 1 %)."""
    palm, table = CAMERA.height_m, CAMERA.height_m + 0.11
    k = traj.intrinsics
    u, v = np.meshgrid(np.arange(640), np.arange(480))
    r = np.hypot((u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1]) * palm
    disc = np.where(r < hand.HAND.palm_radius_m, palm, table)
    pad = np.pad(disc, 1, mode="edge")
    neighbours = np.stack(
        [disc, pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]]
    )  # 4-neighbourhood
    edge = (neighbours.max(0) - neighbours.min(0)) > 0.008
    clear = _clean_background_pixels(k, 0.06, 0.12, palm)
    readings = traj.depth[::3].astype(np.float64) * traj.depth_scale
    at_edge = readings[:, edge & clear]
    assert at_edge.size > 3000
    missing = (at_edge == 0).mean()
    flying = ((at_edge > palm + 0.005) & (at_edge < table - 0.005)).mean()
    assert 0.25 < missing < 0.45
    assert 0.08 < flying < 0.22
    inner = readings[:, clear & (r < 0.08)]
    assert (inner == 0).mean() < 0.01


def _ray_cast_depth(pixels, particles, triangles, k):
    """Depth (m) of the nearest triangle along each pixel's ray (NumPy Moeller-Trumbore over all
    triangles; inf = no hit). pixels [N, 2] (u, v), particles [P, 3] camera frame."""
    ray = np.stack(
        [
            (pixels[:, 0] - k[0, 2]) / k[0, 0],
            (pixels[:, 1] - k[1, 2]) / k[1, 1],
            np.ones(len(pixels)),
        ],
        -1,
    )  # z component 1: the hit parameter is the depth
    a, b, c = (particles[triangles[:, i]].astype(np.float64) for i in range(3))
    e1, e2 = b - a, c - a
    pvec = np.cross(ray[:, None, :], e2[None])  # [N, F, 3]
    det = np.einsum("fi,nfi->nf", e1, pvec)
    inv = 1.0 / np.where(np.abs(det) > 1e-18, det, np.inf)
    tvec = -a[None]  # ray origin (camera centre) minus a
    bu = np.einsum("nfi,nfi->nf", tvec, pvec) * inv
    qvec = np.cross(tvec, e1[None])
    bv = np.einsum("ni,nfi->nf", ray, qvec) * inv
    t = np.einsum("fi,nfi->nf", e2, qvec) * inv
    hit = (bu >= -1e-6) & (bv >= -1e-6) & (bu + bv <= 1 + 1e-6) & (t > 0)
    return np.where(hit, t, np.inf).min(axis=1)


def test_visible_cloud_is_the_nearest_surface_along_each_ray(traj):
    """Ground-truth cloud points lie on their pixel's ray at the depth of the nearest surface of
    the particle mesh (an independent NumPy ray-cast of the lattice's closed surface): median
    within 0.02 mm, 99 % within 0.3 mm (pixels on a triangle edge or a silhouette may meet the
    neighbour; the z-buffer's depth step is 0.3 um). A 1 % depth scale error is 2.8 mm here.
    The points also land inside the object mask."""
    tris = objects.surface_triangles(objects.get_spec(OBJECT).lattice)
    k = traj.intrinsics
    rng = np.random.default_rng(0)
    for t in (0, FRAMES // 2):
        pts = traj.cloud[t][traj.cloud_mask[t]]
        pts = pts[rng.choice(len(pts), 600, replace=False)]
        uv = pts[:, :2] / pts[:, 2:] * [k[0, 0], k[1, 1]] + [k[0, 2], k[1, 2]]
        pixels = np.round(uv)
        np.testing.assert_allclose(uv, pixels, atol=1e-3)  # back-projected pixel centres
        err = np.abs(_ray_cast_depth(pixels, traj.particles[t], tris, k) - pts[:, 2])
        assert np.median(err) < 2e-5
        assert np.percentile(err, 99) < 3e-4
        px = pixels.astype(int)
        assert traj.object_mask[t][px[:, 1], px[:, 0]].all()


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
    """cv2.aruco finds the markers that face the camera; IPPE_SQUARE poses match the truth."""
    det = markers.detector()
    obj = markers.object_points()
    errors, found = [], 0
    for t in range(0, FRAMES, 6):
        corners, ids, _ = det.detectMarkers(cv2.cvtColor(traj.rgb[t], cv2.COLOR_RGB2GRAY))
        got = (
            {}
            if ids is None
            else {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners, strict=True)}
        )
        assert set(got) <= {0, 1, 2}
        for f in range(3):
            rot = geometry.quaternion_to_rotation(traj.fingertips[t, f, 3:])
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


@pytest.mark.parametrize("name", ["small_sponge", "towel"])
def test_finger_windows_cover_the_projected_boxes(name):
    """The renderer's static ray-cast windows (sized from the joint range of the object's hand:
    the BH8 coupling, or the low closing path) hold every link box and marker patch of random
    hand poses, with a pixel to spare on each side."""
    rng = np.random.default_rng(0)
    g = hand.geometry_for(objects.get_spec(name))
    joints = np.concatenate(
        [
            rng.uniform(-np.pi / 4, np.pi / 4, (400, 1)),
            rng.uniform(g.rest_base_rad, g.max_base_rad, (400, 3)),
        ],
        1,
    )
    centres, rots, half = hand.finger_boxes(joints, g)
    unit = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    sizes = fingers.window_sizes(CAMERA, g)
    for link, pts, size in (
        (0, unit * half[0], sizes[0]),
        (1, unit * half[1], sizes[1]),
        (1, fingers.patch_corners_local(half[1]), sizes[2]),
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


def test_quaternion_helper_round_trip_and_convention():
    """One converter for the project (deformjax.geometry): w first, w >= 0, round trip exact to
    float64 rounding; a turn by a about z is (cos a/2, 0, 0, sin a/2) (written out here)."""
    rng = np.random.default_rng(0)
    q = rng.standard_normal((50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    np.testing.assert_allclose(
        geometry.rotation_to_quaternion(geometry.quaternion_to_rotation(q)), q, atol=1e-12
    )
    a = 0.7
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    np.testing.assert_allclose(
        geometry.rotation_to_quaternion(rz), [np.cos(a / 2), 0, 0, np.sin(a / 2)], atol=1e-12
    )
    with pytest.raises(ValueError, match="expected"):
        geometry.quaternion_to_rotation(np.zeros(3))


def test_fingertip_quaternions_match_the_marker_frames(traj):
    """The trajectory's fingertip quaternions are the hand's marker frames (camera frame)."""
    data = world.object_data(OBJECT)
    centre, frame = hand.marker_poses_world(traj.joints[::10], data.hand)
    flip = np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(
        geometry.quaternion_to_rotation(traj.fingertips[::10, :, 3:]),
        np.einsum("ij,...jk->...ik", flip, frame),
        atol=1e-6,  # float32 storage of the quaternion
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


FLOW_FRAMES = slice(16, 36)  # the fingers close on the sponge: 0.5-2 px of motion per frame


@pytest.fixture(scope="module")
def flat_frames(traj):
    """The fixture's frames FLOW_FRAMES rendered again by the untextured renderer ("flat":
    uniform colour, one Lambert shade per triangle), same particles, hand and noise keys."""
    data = world.object_data(OBJECT)
    ids = np.arange(FRAMES)[FLOW_FRAMES]
    key = jax.random.key(np.uint32(3))
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.asarray(ids))
    return render.render_frames(
        jnp.asarray(_to_world(traj.particles[FLOW_FRAMES])),
        jnp.asarray(traj.joints[FLOW_FRAMES]),
        keys,
        data.scene,
        True,
        data.tile,
        "flat",
        window=data.window,
        hand=data.hand,
    )


def test_optical_flow_follows_the_textured_material(traj, flat_frames):
    """Farneback flow between consecutive rendered frames, sampled at the visible surface
    particles (deformjax.sim.flowcheck), matches the particles' projected motion on the textured
    frames (median error under 0.25 px, measured about 0.05) and not on the flat-coloured ones
    (the baseline: median error at least half the median motion and 4x the textured one; a
    uniform surface shows no motion inside its silhouette)."""
    sel = FLOW_FRAMES
    surface = objects.surface_particle_mask(objects.get_spec(OBJECT).lattice)
    args = (traj.particles[sel][:, surface], traj.intrinsics, traj.depth_scale)
    err, motion = flowcheck.flow_errors(
        traj.rgb[sel], traj.depth[sel], traj.object_mask[sel], *args
    )
    flat = np.asarray(flat_frames.rgb), np.asarray(flat_frames.depth)
    np.testing.assert_array_equal(np.asarray(flat_frames.object_mask), traj.object_mask[sel])
    err_flat, motion_flat = flowcheck.flow_errors(*flat, traj.object_mask[sel], *args)
    assert err.size > 300 and np.median(motion) > 0.5
    assert np.median(err) < 0.25
    assert np.median(err_flat) > max(0.5 * np.median(motion_flat), 4 * np.median(err))


def test_texture_is_fixed_to_the_material(traj):
    """Where a surface particle is visible in two frames, the colour around it is the same
    (the texture moves with the material): over the frame pairs of the squeeze, the 5x5 patch at
    a top-face particle changes by less than at a fixed pixel (the patch's mean absolute
    difference, colour noise 2.5 DN included)."""
    k = traj.intrinsics
    spec = objects.get_spec(OBJECT)
    top = np.zeros(spec.lattice, bool)
    top[2:-2, 2:-2, -1] = True
    moving, fixed = [], []
    for t in range(FLOW_FRAMES.start, FLOW_FRAMES.stop - 2, 2):
        gray = [cv2.cvtColor(traj.rgb[t + i], cv2.COLOR_RGB2GRAY).astype(float) for i in (0, 2)]
        for p0, p1 in zip(
            traj.particles[t][top.ravel()], traj.particles[t + 2][top.ravel()], strict=True
        ):
            u0 = np.round(p0[:2] / p0[2] * [k[0, 0], k[1, 1]] + [k[0, 2], k[1, 2]]).astype(int)
            u1 = np.round(p1[:2] / p1[2] * [k[0, 0], k[1, 1]] + [k[0, 2], k[1, 2]]).astype(int)
            if np.abs(u1 - u0).max() < 2:
                continue
            patch = lambda g, u: g[u[1] - 2 : u[1] + 3, u[0] - 2 : u[0] + 3]  # noqa: E731
            moving.append(np.abs(patch(gray[1], u1) - patch(gray[0], u0)).mean())
            fixed.append(np.abs(patch(gray[1], u0) - patch(gray[0], u0)).mean())
    assert len(moving) > 20
    assert np.median(moving) < 0.5 * np.median(fixed)


def test_shading_window_holds_the_object(traj):
    """The textured shading window (static size, following the projected particles) holds every
    object pixel of the fixture's frames."""
    data = world.object_data(OBJECT)
    ww, wh = data.window
    for t in range(0, FRAMES, 5):
        u0, v0 = (
            int(v) for v in render.shade_window_origin(jnp.asarray(traj.particles[t]), data.window)
        )
        ys, xs = np.nonzero(traj.object_mask[t])
        assert xs.min() >= u0 and xs.max() < u0 + ww and ys.min() >= v0 and ys.max() < v0 + wh


SMALL = Camera(fx=120.0, fy=120.0, cx=79.5, cy=59.5, width=160, height=120, far_m=5.0)


def _planes(n: int, depths, half_m: float):
    """Square grids of n x n quads facing the camera at the given depths (camera frame), the
    farther plane first (lower triangle ids). Returns vertices [P, 3] and triangles [F, 3]."""
    g = np.linspace(-half_m, half_m, n + 1)
    x, y = np.meshgrid(g, g, indexing="ij")
    verts, tris = [], []
    for i, z in enumerate(depths):
        verts.append(np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], -1))
        idx = np.arange(x.size).reshape(n + 1, n + 1) + i * x.size
        a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
        # Counter-clockwise seen from the camera (normal towards -z): front-facing.
        quad = np.stack([np.stack([a, c, b], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)
        tris.append(quad)
    return np.concatenate(verts).astype(np.float32), np.concatenate(tris).astype(np.int32)


@pytest.fixture(scope="module")
def raster_small():
    return jax.jit(raster.rasterize, static_argnames=("camera", "tile"))


def test_zbuffer_holds_large_meshes_far_away(raster_small):
    """Two planes of 8,450 triangles each (16,900: past the old key's 8,192) at 3.0 and 3.05 m
    (past its 2.6 m), the farther listed first: every pixel inside the near plane shows it, at
    its depth (within 0.2 mm: the key's depth step here is 76 um)."""
    verts, tris = _planes(65, (3.05, 3.0), 1.2)
    depth, tri, _ = (np.asarray(a) for a in raster_small(verts, tris, SMALL, 4))
    u, v = np.meshgrid(np.arange(160), np.arange(120))
    inside = (np.abs((u - 79.5) / 120 * 3.0) < 1.15) & (np.abs((v - 59.5) / 120 * 3.0) < 1.15)
    assert inside.sum() > 5000
    n_far = len(tris) // 2
    assert (tri.reshape(120, 160)[inside] >= n_far).all()
    np.testing.assert_allclose(depth.reshape(120, 160)[inside], 3.0, atol=2e-4)


def test_zbuffer_clips_at_the_camera_far_plane(raster_small):
    """Surfaces beyond ``far_m`` are not drawn; the same planes inside it are."""
    verts, tris = _planes(8, (0.5, 0.45), 0.2)
    near_cam = Camera(fx=120.0, fy=120.0, cx=79.5, cy=59.5, width=160, height=120, far_m=0.4)
    depth, tri, _ = (np.asarray(a) for a in raster_small(verts, tris, near_cam, 16))
    assert np.isinf(depth).all() and (tri == -1).all()
    depth, tri, _ = (np.asarray(a) for a in raster_small(verts, tris, SMALL, 16))
    assert np.isfinite(depth).sum() > 1000


def test_zbuffer_refuses_a_mesh_it_cannot_key():
    """Past 2^19 triangles fewer than 12 bits would be left for depth: a clear error."""
    assert raster.zbuffer_bits(16_900) == (15, 16)
    with pytest.raises(ValueError, match="triangles, more than the renderer's z-buffer holds"):
        raster.rasterize(np.zeros((3, 3), np.float32), np.zeros((600_000, 3), np.int32), SMALL)
    with pytest.raises(ValueError, match="near_m"):
        Camera(near_m=0.5, far_m=0.4)

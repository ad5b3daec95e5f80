"""Segmentation (HSV back-projection + depth crop) and deprojection, on scenes drawn here: a shaded
colored ellipse on a textured table, a finger of another color over it, exact depth. Checked
against the drawn ground truth and a plain-NumPy pinhole deprojection."""

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from deformjax import perception

K = np.array([[610.0, 0, 318], [0, 605, 243], [0, 0, 1]])
SCALE = 1e-4
H, W = 480, 640


def draw_scene(
    seed=0,
    color=(40, 175, 60),
    finger_color=(60, 90, 210),
    centre=(330, 250),
    axes=(90, 55),
    angle=20.0,
    clutter_color=(200, 60, 40),
):
    """rgb, depth (0.1 mm units), object mask. Table at 0.6 m, object a dome up to 0.52 m."""
    rng = np.random.default_rng(seed)
    table = rng.integers(90, 150, (H, W, 1)) + rng.integers(-12, 12, (H, W, 3))
    rgb = np.clip(cv2.GaussianBlur(table.astype(np.float32), (0, 0), 1.5), 0, 255)
    # Clutter of another hue beside the object (the depth crop does not remove it; color does).
    cv2.rectangle(rgb, (20, 20), (120, 90), clutter_color, -1)
    obj = np.zeros((H, W), np.uint8)
    cv2.ellipse(obj, centre, axes, angle, 0, 360, 1, -1)
    obj = obj.astype(bool)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    th = np.radians(angle)
    du, dv = u - centre[0], v - centre[1]
    r2 = ((du * np.cos(th) + dv * np.sin(th)) / axes[0]) ** 2 + (
        (-du * np.sin(th) + dv * np.cos(th)) / axes[1]
    ) ** 2
    shade = 0.65 + 0.35 * np.sqrt(np.clip(1 - r2, 0, 1))  # darker towards the rim
    obj_rgb = np.asarray(color, np.float32) * shade[..., None] + rng.normal(0, 4, (H, W, 3))
    rgb = np.where(obj[..., None], obj_rgb, rgb)
    depth_m = np.full((H, W), 0.6)
    depth_m = np.where(obj, 0.6 - 0.08 * np.sqrt(np.clip(1 - r2, 0, 1)), depth_m)
    finger = np.zeros((H, W), np.uint8)
    cv2.rectangle(
        finger, (centre[0] + 40, centre[1] - 120), (centre[0] + 75, centre[1] + 10), 1, -1
    )
    finger = finger.astype(bool)
    rgb = np.where(finger[..., None], np.asarray(finger_color, np.float32), rgb)
    depth_m = np.where(finger, 0.45, depth_m)
    rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    depth = np.round(depth_m / SCALE).astype(np.uint16)
    return rgb, depth, obj & ~finger, depth_m


@pytest.fixture(scope="module")
def scene():
    return draw_scene()


def test_iou_against_drawn_truth(scene):
    rgb, depth, truth, _ = scene
    seg = perception.Segmenter.from_roi(
        rgb, roi=(300, 240, 30, 20), depth_range=(0.3, 0.59), depth_scale=SCALE, intrinsics=K
    )
    mask = seg(rgb, depth)
    assert mask.shape == (H, W) and mask.dtype == bool
    assert perception.iou(mask, truth) >= 0.95
    # Color alone: the table is excluded but nothing of the finger or the clutter is taken.
    color_only = seg(rgb, None)
    assert perception.iou(color_only, truth) >= 0.95
    assert not color_only[20:90, 20:120].any()


def test_depth_crop_removes_background_of_the_same_color():
    """Same-colored clutter on the table (behind the crop's far limit) is removed by the depth
    mask."""
    rgb, depth, truth, _ = draw_scene(seed=1, clutter_color=(40, 175, 60))
    seg = perception.Segmenter.from_roi(
        rgb, roi=(300, 240, 30, 20), depth_range=(0.3, 0.59), depth_scale=SCALE, intrinsics=K
    )
    assert perception.iou(seg(rgb, None), truth) < 0.9
    assert perception.iou(seg(rgb, depth), truth) >= 0.95


def _box_reference(depth, box_m):
    """Per-limit masks ``[6,H,W]`` of the camera-frame box ``(x_min, x_max, y_min, y_max, z_min,
    z_max)`` by plain pinhole deprojection in float64, and the pixels within 1e-6 m of a limit
    (the code deprojects in float32: 0.9 m rounds by 3e-8 m)."""
    z = depth.astype(np.float64) * SCALE
    v, u = np.mgrid[: depth.shape[0], : depth.shape[1]]
    x, y = (u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1]
    limits = [x >= box_m[0], x <= box_m[1], y >= box_m[2], y <= box_m[3]]
    limits += [z >= box_m[4], z <= box_m[5]]
    near = np.zeros(depth.shape, bool)
    for c, b in zip((x, x, y, y, z, z), box_m):
        near |= np.abs(c - b) < 1e-6
    return np.stack(limits), near & (depth > 0)


def test_box_crop_against_numpy_deprojection():
    """Random depth (0.3-0.9 m, a tenth missing): the crop box pixel by pixel against a NumPy
    deprojection, with each of its six limits removing pixels that the other five keep."""
    rng = np.random.default_rng(4)
    depth = rng.integers(3000, 9000, (H, W)).astype(np.uint16)
    depth[rng.random((H, W)) < 0.1] = 0
    box_m = (-0.1, 0.12, -0.08, 0.09, 0.4, 0.8)
    limits, near = _box_reference(depth, box_m)
    inside = limits.all(axis=0) & (depth > 0)
    for k in range(6):
        others = np.delete(limits, k, axis=0).all(axis=0) & (depth > 0)
        assert (others & ~limits[k] & ~near).sum() > 1000, f"limit {k} of the box cuts nothing"
    assert near.sum() < 1e-3 * depth.size
    mask = perception.depth_mask(depth, SCALE, box_m=box_m, intrinsics=K)
    np.testing.assert_array_equal(mask[~near], inside[~near])
    # With a depth range as well, both apply.
    both = perception.depth_mask(depth, SCALE, (0.5, 0.7), box_m=box_m, intrinsics=K)
    z = depth * SCALE
    ranged = inside & (z >= 0.5) & (z <= 0.7)
    keep = ~near & (np.abs(z - 0.5) > 1e-6) & (np.abs(z - 0.7) > 1e-6)
    np.testing.assert_array_equal(both[keep], ranged[keep])


def test_box_crop_in_camera_frame(scene):
    """The segmenter's depth crop is the box: its mask lies inside it and holds the object
    there."""
    rgb, depth, truth, _ = scene
    box_m = (0.0, 0.06, -0.03, 0.04, 0.3, 0.59)
    limits, near = _box_reference(depth, box_m)
    inside = limits.all(axis=0) & (depth > 0)
    seg = perception.Segmenter.from_roi(
        rgb, roi=(300, 240, 30, 20), box_m=box_m, depth_scale=SCALE, intrinsics=K
    )
    mask = seg(rgb, depth)
    assert not (mask & ~inside & ~near).any()
    assert (truth & ~inside).sum() > 0.3 * truth.sum()  # the box cuts the object
    assert perception.iou(mask, truth & inside) >= 0.95


def test_from_color_matches_from_roi(scene):
    rgb, depth, truth, _ = scene
    seg = perception.Segmenter.from_color(
        rgb, (40, 175, 60), depth_range=(0.3, 0.59), depth_scale=SCALE
    )
    assert perception.iou(seg(rgb, depth), truth) >= 0.95


def test_frame_without_object_gives_empty_cloud(scene):
    rgb, depth, truth, _ = scene
    seg = perception.Segmenter.from_roi(
        rgb, roi=(300, 240, 30, 20), depth_range=(0.3, 0.59), depth_scale=SCALE
    )
    empty_rgb = np.full_like(rgb, 120)
    mask = seg(empty_rgb, depth)
    assert not mask.any()
    points, valid = perception.point_cloud(depth, mask, K, SCALE, max_points=512)
    assert points.shape == (512, 3) and not valid.any()
    # All-zero depth: no error; the mask falls back to color (no measurement is no evidence
    # against the object), the cloud is empty.
    zero = np.zeros_like(depth)
    np.testing.assert_array_equal(seg(rgb, zero), seg(rgb, None))
    strict = perception.Segmenter(**{**vars(seg), "keep_missing_depth": False})
    assert not strict(rgb, zero).any()
    points, valid = perception.point_cloud(zero, truth, K, SCALE, max_points=512)
    assert not valid.any() and not np.isnan(points).any()
    assert np.isnan(perception.organized_cloud(zero, truth, K, SCALE)).all()


def test_bad_input_messages(scene):
    rgb, depth, _, _ = scene
    seg = perception.Segmenter.from_roi(rgb, roi=(300, 240, 30, 20))
    with pytest.raises(ValueError, match="differ in size"):
        seg(rgb, depth[:, :320])
    with pytest.raises(ValueError, match="roi"):
        perception.Segmenter.from_roi(rgb, roi=(600, 400, 100, 100))
    with pytest.raises(ValueError, match="no colored pixels"):
        perception.Segmenter.from_roi(np.full_like(rgb, 128), roi=(0, 0, 10, 10))
    with pytest.raises(ValueError, match="depth_scale"):
        perception.Segmenter.from_roi(rgb, roi=(300, 240, 30, 20), depth_range=(0.3, 0.6))
    with pytest.raises(ValueError, match="uint8"):
        seg(rgb.astype(np.float32))


def _reference_deprojection(depth, mask, K, scale):
    v, u = np.nonzero(mask & (depth > 0))
    z = depth[v, u] * scale
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)


def test_point_cloud_matches_pinhole_reference(scene):
    rgb, depth, truth, depth_m = scene
    ref = _reference_deprojection(depth, truth, K, SCALE)
    points, valid = perception.point_cloud(depth, truth, K, SCALE, max_points=ref.shape[0] + 100)
    assert valid.sum() == ref.shape[0] and not valid[ref.shape[0] :].any()
    np.testing.assert_allclose(points[valid], ref, atol=1e-6)
    org = perception.organized_cloud(depth, truth, K, SCALE)
    np.testing.assert_allclose(org[truth], ref, atol=1e-6)
    assert np.isnan(org[~truth]).all()
    # Capped: a deterministic, evenly spaced subset of the same points.
    capped, cvalid = perception.point_cloud(depth, truth, K, SCALE, max_points=1000)
    assert cvalid.all()
    np.testing.assert_allclose(
        capped, ref[perception.subsample_indices(ref.shape[0], 1000)], atol=1e-6
    )
    again, _ = perception.point_cloud(depth, truth, K, SCALE, max_points=1000)
    np.testing.assert_array_equal(capped, again)


@given(st.integers(0, 2**31 - 1), st.floats(0.0, 0.9))
def test_point_cloud_property(seed, zero_fraction):
    rng = np.random.default_rng(seed)
    depth = rng.integers(2000, 9000, (48, 64)).astype(np.uint16)
    depth[rng.random((48, 64)) < zero_fraction] = 0
    mask = rng.random((48, 64)) < 0.5
    Ks = np.array([[60.0, 0, 31.5], [0, 62, 23.5], [0, 0, 1]])
    ref = _reference_deprojection(depth, mask, Ks, SCALE)
    points, valid = perception.point_cloud(depth, mask, Ks, SCALE, max_points=2000)
    assert valid.sum() == ref.shape[0]
    np.testing.assert_allclose(points[valid], ref, atol=1e-6)
    np.testing.assert_array_equal(points[~valid], 0)


def test_subsample_indices_even_and_unique():
    idx = perception.subsample_indices(10_007, 1000)
    assert idx.size == 1000 and np.unique(idx).size == 1000 and idx[-1] < 10_007
    assert np.ptp(np.diff(idx)) <= 1
    np.testing.assert_array_equal(perception.subsample_indices(5, 10), np.arange(5))


def test_silhouette_points_are_mask_pixels(scene):
    _, _, truth, _ = scene
    pts, ok = perception.silhouette_points(truth, max_points=1500)
    assert ok.all()
    u, v = pts[:, 0].astype(int), pts[:, 1].astype(int)
    assert truth[v, u].all()


def test_small_enclosed_holes_are_filled_and_open_notches_and_large_holes_are_kept():
    """A specular highlight (a small hole enclosed by the object) becomes object; a notch open to
    the background and a hole larger than ``max_fraction`` of the object stay background."""
    from deformjax.perception.segmentation import fill_small_holes

    m = np.zeros((50, 60), bool)
    m[10:40, 10:50] = True
    m[20:25, 20:25] = False  # enclosed, 25 px of 1200
    m[30:40, 45:50] = False  # open to the background on the right
    out = fill_small_holes(m, 0.25)
    assert out[20:25, 20:25].all() and not out[30:40, 45:50].any()
    assert out.sum() - m.sum() == 25
    ring = np.zeros((50, 60), bool)
    ring[10:40, 10:50] = True
    ring[12:38, 12:48] = False  # a hole far larger than the ring itself
    np.testing.assert_array_equal(fill_small_holes(ring, 0.25), ring)


# ---------------------------------------------------------- edges that bridge the background

U_SHAPE = np.zeros((120, 160), bool)
U_SHAPE[20:110, 20:140] = True
U_SHAPE[20:80, 65:95] = False  # the slot between the two arms (x 65..94, y 20..79)


def test_edges_on_mask_by_hand():
    # (u0, v0) -> (u1, v1), kept with 3 samples (1/4, 1/2, 3/4), kept with the midpoint only;
    # the slot is columns 65..94 of rows 20..79
    cases = [
        ((30, 30), (50, 70), True, True),  # inside the left arm
        ((50, 40), (110, 40), False, False),  # straight across the slot: (65, 40), (80, 40) off
        ((30, 100), (130, 100), True, True),  # along the bottom bar, under the slot
        ((75, 60), (75, 100), False, True),  # quarter (75, 70) in the slot, midpoint (75, 80) on
    ]
    pos = np.array([p for c in cases for p in c[:2]], np.float64)
    m = pos.shape[0]
    adj = np.zeros((m, m), bool)
    for k in range(len(cases)):
        adj[2 * k, 2 * k + 1] = adj[2 * k + 1, 2 * k] = True
    keep3 = perception.segmentation.edges_on_mask(U_SHAPE, pos, adj, samples=3)
    keep1 = perception.segmentation.edges_on_mask(U_SHAPE, pos, adj, samples=1)
    for k, (_, _, want3, want1) in enumerate(cases):
        assert keep3[2 * k, 2 * k + 1] == keep3[2 * k + 1, 2 * k] == want3, k
        assert keep1[2 * k, 2 * k + 1] == want1, k
    assert keep3[~adj].all()  # non-edges are never marked
    # tolerance: an edge 2 px outside the mask's left side is kept only when tolerated
    side = np.array([[18.0, 30.0], [18.0, 90.0]])
    one = np.array([[False, True], [True, False]])
    assert not perception.segmentation.edges_on_mask(U_SHAPE, side, one)[0, 1]
    assert perception.segmentation.edges_on_mask(U_SHAPE, side, one, tolerance_px=2)[0, 1]


def test_edges_on_mask_projects_3d_graphs_and_rejects_bad_input():
    k = np.array([[100.0, 0, 80], [0, 100, 60], [0, 0, 1]])
    uv = np.array([[50.0, 40], [110, 40], [30, 30], [50, 70]])
    z = np.array([0.5, 0.8, 0.6, 0.7])
    xyz = np.stack([(uv[:, 0] - 80) * z / 100, (uv[:, 1] - 60) * z / 100, z], axis=1)
    adj = np.zeros((4, 4), bool)
    adj[0, 1] = adj[1, 0] = adj[2, 3] = adj[3, 2] = True
    keep = perception.segmentation.edges_on_mask(U_SHAPE, xyz, adj, intrinsics=k)
    np.testing.assert_array_equal(keep, perception.segmentation.edges_on_mask(U_SHAPE, uv, adj))
    assert not keep[0, 1] and keep[2, 3]
    with pytest.raises(ValueError, match="intrinsics"):
        perception.segmentation.edges_on_mask(U_SHAPE, xyz, adj)
    with pytest.raises(ValueError, match=r"mask must be \[H, W\]"):
        perception.segmentation.edges_on_mask(U_SHAPE[None], uv, adj)
    with pytest.raises(ValueError, match="adjacency"):
        perception.segmentation.edges_on_mask(U_SHAPE, uv, adj[:3])
    with pytest.raises(TypeError, match="masks must be"):
        perception.segmentation.MaskEdgeFilter(masks=3)


def test_bcgng_on_an_opening_slot_keeps_bridges_unless_they_are_filtered():
    """Frame 0 is a 60 x 40 px block; then a slot opens from the top (a finger pressing a slit
    in). The thesis' BC-GNG keeps the edges across the slot (a_max 2000: they never age out);
    with the mask edge filter every edge midpoint is on the object and no node is removed."""
    import jax

    from deformjax import gng
    from deformjax.evaluation.tracking import on_object_fraction

    block = np.zeros((200, 240), bool)
    block[60:100, 70:130] = True
    slot = block.copy()
    slot[60:88, 94:106] = False
    masks = [block] + [slot] * 4
    cloud = [perception.silhouette_points(m, max_points=256) for m in masks]
    points, pmask = np.stack([c[0] for c in cloud]), np.stack([c[1] for c in cloud])
    # the flow tests' config and shapes (D = 2, N = 256, T = 5): one compilation for both
    cfg = gng.Config.thesis("bcgng", capacity=32, qe_max=4.0, growth="batch")
    key = jax.random.key(0)
    thesis, _ = gng.track(points, pmask, cfg, key)
    edge_filter = perception.segmentation.MaskEdgeFilter(masks)
    pruned, _ = gng.track(points, pmask, cfg, key, edge_filter=edge_filter)
    last = [np.asarray(a[-1]) for a in (thesis.positions, thesis.node_mask, thesis.adjacency)]
    _, thesis_mids = on_object_fraction(slot, *last)
    last = [np.asarray(a[-1]) for a in (pruned.positions, pruned.node_mask, pruned.adjacency)]
    _, mids = on_object_fraction(slot, *last)
    assert thesis_mids < 1.0  # the thesis' graph bridges the slot ...
    assert mids == 1.0  # ... the filtered one does not
    assert edge_filter.dropped[1] > 0 and edge_filter.dropped[0] == 0
    # frame 0 (the whole block) loses nothing; no node is removed; the nodes move as the thesis'
    # (the carried graph keeps its edges; the same step compiled apart: float32 tolerance, px)
    np.testing.assert_array_equal(pruned.adjacency[0], thesis.adjacency[0])
    np.testing.assert_array_equal(pruned.node_mask, thesis.node_mask)
    np.testing.assert_allclose(pruned.positions, thesis.positions, atol=1e-3)

"""perception.flow: flow sampling, the forward-backward check, neighbour fill, 2-D/3-D carrying,
OpenCV flow on a known shift, and flow-guided tracking with an oracle flow."""

import warnings
from typing import NamedTuple

import jax
import numpy as np
import pytest
from scipy import ndimage

from deformjax import gng
from deformjax.perception import flow as F


def grid_field(fn, shape, origin=(0, 0)):
    """A FlowField whose flow at pixel (x, y) is ``fn(x, y) -> (du, dv)`` (an oracle flow)."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    du, dv = fn(x + origin[0], y + origin[1])
    return F.FlowField(origin, np.stack([du, dv], -1).astype(np.float32))


def test_sample_is_bilinear_and_knows_the_crop():
    rng = np.random.default_rng(0)
    field = F.FlowField((10, 20), rng.normal(size=(30, 40, 2)).astype(np.float32))
    uv = np.column_stack([rng.uniform(10, 49, 200), rng.uniform(20, 49, 200)])
    got, inside = field.sample(uv)
    assert inside.all()
    coords = [uv[:, 1] - 20, uv[:, 0] - 10]  # (row, col) in the crop
    for c in range(2):  # scipy's linear spline is the independent bilinear reference
        want = ndimage.map_coordinates(field.flow[..., c].astype(np.float64), coords, order=1)
        np.testing.assert_allclose(got[:, c], want, atol=1e-5)  # float32 flow, O(1) values
    out, inside = field.sample(np.array([[9.0, 25.0], [30.0, 50.5], [np.nan, 30.0]]))
    assert not inside.any() and (out == 0).all()


def test_forward_backward_check():
    f = np.array([[3.0, 0.0], [3.0, 0.0], [10.0, -4.0]])
    b = np.array([[-3.0, 0.0], [0.0, 0.0], [-10.2, 4.1]])
    # cancel; a pixel that does not come back (occluded); 2 % of a 10 px motion is tolerated
    assert F.flow_reliable(f, b).tolist() == [True, False, True]


def test_fill_from_neighbours_hop_by_hop():
    # chain 0-1-2-3, a triangle 4-5-6 where only 4 and 5 are reliable, node 7 alone, slot 8 free
    m = 9
    adj = np.zeros((m, m), bool)
    for a, b in [(0, 1), (1, 2), (2, 3), (4, 5), (5, 6), (4, 6)]:
        adj[a, b] = adj[b, a] = True
    node_mask = np.ones(m, bool)
    node_mask[8] = False
    disp = np.zeros((m, 2))
    disp[0], disp[4], disp[5] = (1.0, 2.0), (2.0, 0.0), (4.0, 2.0)
    disp[[1, 2, 3, 6, 7]] = 99.0  # unreliable values must not leak
    reliable = np.zeros(m, bool)
    reliable[[0, 4, 5]] = True
    out = F.fill_from_neighbours(disp, reliable, node_mask, adj)
    np.testing.assert_array_equal(out[:4], np.tile([1.0, 2.0], (4, 1)))  # carried down the chain
    np.testing.assert_array_equal(out[6], [3.0, 1.0])  # mean of its two reliable neighbours
    np.testing.assert_array_equal(out[7], [0.0, 0.0])  # nobody reaches it: it stays
    np.testing.assert_array_equal(out[8], [0.0, 0.0])  # free slot


def affine(x, y):
    """A squeeze about (100, 80): 5 % shorter in x, 3 % taller in y, plus a 1.5 px drift."""
    return -0.05 * (x - 100) + 1.5, 0.03 * (y - 80)


def affine_flow(shape):
    """A FlowSource of the motion ``affine`` applied once per frame: from frame t0 to frame t1
    every pixel moves by the map iterated t1 - t0 times (backward flow: none)."""

    def flow(t0, t1):
        def steps(x, y):
            x1, y1 = x, y
            for _ in range(t1 - t0):
                du, dv = affine(x1, y1)
                x1, y1 = x1 + du, y1 + dv
            return x1 - x, y1 - y

        return grid_field(steps, shape), None

    return flow


def ring_graph(n=12, radius=30.0, centre=(100.0, 80.0), capacity=16):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    uv = np.zeros((capacity, 2))
    uv[:n] = np.column_stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)])
    adj = np.zeros((capacity, capacity), bool)
    for i in range(n):
        adj[i, (i + 1) % n] = adj[(i + 1) % n, i] = True
    mask = np.zeros(capacity, bool)
    mask[:n] = True
    return uv, mask, adj


def test_carry_pixels_with_an_oracle_flow_and_an_occluder():
    """An affine motion is exactly bilinear, so reliable nodes land exactly on it; nodes whose
    backward flow disagrees (an "occluder" over x > 120) take their neighbours' motion, which on
    a ring of 12 nodes differs from their own by at most the motion's change over two edges."""
    shape = (200, 240)
    uv, mask, adj = ring_graph()
    forward = grid_field(affine, shape)
    truth = uv + np.column_stack(affine(uv[:, 0], uv[:, 1]))

    def backward_fn(x, y):  # the inverse to first order, broken where the occluder is
        du, dv = affine(x, y)
        return np.where(x > 120, 5.0, -du), np.where(x > 120, 5.0, -dv)

    backward = grid_field(backward_fn, shape)
    got, reliable = F.carry_pixels(uv, mask, adj, forward, backward)
    occluded = mask & (uv[:, 0] + np.column_stack(affine(uv[:, 0], uv[:, 1]))[:, 0] > 120)
    assert occluded.sum() >= 2 and (reliable == (mask & ~occluded)).all()
    np.testing.assert_allclose(got[reliable], truth[reliable], atol=1e-3)  # float32 px ~100
    edge = 2 * np.pi * 30 / 12
    err = np.linalg.norm(got[occluded] - truth[occluded], axis=1)
    assert (err <= 0.05 * 2 * edge + 1e-3).all()
    # the new frame's mask: a node carried off it is unreliable too
    next_mask = np.ones(shape, bool)
    next_mask[:, :90] = False
    _, reliable_m = F.carry_pixels(uv, mask, adj, forward, None, next_mask)
    assert (reliable_m == (mask & (truth[:, 0] >= 89.5))).all()


def test_carry_points_lifts_the_pixel_motion_with_depth():
    """A plane at 1 m moving 2 px right in the image moves 2 px x z / f to the right in 3-D; a
    node over a depth hole moves with its neighbours."""
    k = np.array([[500.0, 0, 120], [0, 500.0, 100], [0, 0, 1]])
    shape = (200, 240)
    depth0 = np.full(shape, 1000, np.uint16)
    depth1 = depth0.copy()
    uv, mask, adj = ring_graph(radius=40.0, centre=(120.0, 100.0))
    xyz = np.column_stack([(uv[:, 0] - 120) / 500, (uv[:, 1] - 100) / 500, np.ones(len(uv))])
    xyz[~mask] = 0.0
    hole = int(np.argmax(uv[:, 0] * mask))  # the rightmost node
    u, v = np.rint(uv[hole] + [2.0, 0.0]).astype(int)
    r = F.SURFACE_WINDOW_PX // 2 + 1  # the hole covers the whole window the surface is read in
    depth1[v - r : v + r + 1, u - r : u + r + 1] = 0
    forward = grid_field(lambda x, y: (np.full_like(x, 2.0), np.zeros_like(y)), shape)
    got, reliable = F.carry_points(xyz, mask, adj, forward, None, depth0, depth1, k, 0.001)
    assert reliable.sum() == mask.sum() - 1 and not reliable[hole]
    want = xyz[mask] + [2.0 / 500, 0.0, 0.0]
    np.testing.assert_allclose(got[mask], want, atol=2e-4)  # 1 mm depth steps, rounded pixels
    old, _ = F.carry_points(xyz, mask, adj, forward, None, depth0, depth1, k, 0.001, lift="pixel")
    np.testing.assert_allclose(old[mask & reliable], want[reliable[mask]], atol=2e-4)
    with pytest.raises(ValueError, match="lift"):
        F.carry_points(xyz, mask, adj, forward, None, depth0, depth1, k, 0.001, lift="median")


def noisy_plane_scene(frames, sigma_m=0.001, seed=0):
    """A static plane 0.5 m from a 500 px camera, seen through a sensor whose depth noise
    (sigma 1 mm, 0.1 mm units) is new every frame; a graph of 40 nodes on it at sub-pixel
    positions. Nothing moves, so any predicted motion is the tracker's own."""
    rng = np.random.default_rng(seed)
    k = np.array([[500.0, 0, 100], [0, 500.0, 80], [0, 0, 1]])
    shape = (160, 200)
    depths = [
        np.rint((0.5 + sigma_m * rng.standard_normal(shape)) / 1e-4).astype(np.uint16)
        for _ in range(frames)
    ]
    uv = np.column_stack([rng.uniform(40, 160, 40), rng.uniform(30, 130, 40)])
    xyz = np.column_stack([(uv - [100, 80]) * 0.5 / 500, np.full(40, 0.5)])
    adj = np.zeros((40, 40), bool)
    return k, shape, depths, xyz, np.ones(40, bool), adj


def test_the_surface_lift_does_not_random_walk_with_depth_noise():
    """Static scene, zero flow, noisy depth: the pixel lift moves every node by the difference
    of two noise draws each frame (about sqrt(2) sigma = 1.4 mm, and the nodes' sub-pixel
    rounding then changes the pixel it reads); the plane fitted over the window averages the
    noise out, so the nodes stay put over 20 frames."""
    k, shape, depths, xyz, mask, adj = noisy_plane_scene(21)
    still = grid_field(lambda x, y: (0.0 * x, 0.0 * y), shape)
    err = {}
    for lift in F.LIFTS:
        x = xyz.copy()
        for t in range(1, len(depths)):
            x, _ = F.carry_points(
                x, mask, adj, still, None, depths[t - 1], depths[t], k, 1e-4, lift=lift
            )
        err[lift] = float(np.sqrt(np.mean(np.sum((x - xyz) ** 2, -1))))
    # 49 pixels per window: the plane's noise is about sigma / 5 at each end; 0.5 mm leaves a
    # factor 2 of room for it and fails the pixel lift by a factor 2 or more
    assert err["surface"] < 5e-4, err
    assert err["pixel"] > 1e-3, err


def test_the_surface_depth_leaves_out_the_finger_and_follows_the_slope():
    """A sloped plane (1 mm per pixel in u) with a finger 3 cm in front over part of the window:
    with the object's mask the finger is left out, and the plane is read at the sub-pixel point
    (a nearest-pixel read would be off by up to half a pixel's slope, 0.5 mm)."""
    h, w = 40, 60
    cols = np.arange(w)[None, :].repeat(h, 0)
    depth = np.rint((0.4 + 0.001 * cols) / 1e-4).astype(np.uint16)
    mask = np.ones((h, w), bool)
    depth[:, 31:] -= 300  # the finger, 3 cm nearer, right of column 30
    mask[:, 31:] = False
    uv = np.array([[29.4, 20.0], [10.0, 10.0], [55.0, 20.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning, and no warnings filter of its own (the
        before = list(warnings.filters)  # filters are process-wide: tracks built in threads)
        z = F.surface_depth(uv, depth, 1e-4, mask)
        assert warnings.filters == before
    np.testing.assert_allclose(z[:2], 0.4 + 0.001 * uv[:2, 0], atol=2e-5)  # 0.1 mm units
    assert np.isnan(z[2])  # no object pixel in its window: no depth, the neighbours decide
    with pytest.raises(ValueError, match="mask"):
        F.surface_depth(uv, depth, 1e-4, mask[:-1])


def textured(shape, seed):
    rng = np.random.default_rng(seed)
    img = ndimage.gaussian_filter(rng.uniform(0, 255, shape), 2.0)
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return img.astype(np.uint8)


def test_opencv_flow_recovers_a_known_shift_on_a_crop():
    img = textured((160, 200), seed=1)
    moved = np.roll(img, (2, 3), axis=(0, 1))  # 3 px right, 2 px down
    for method in F.FLOW_METHODS:
        field = F.optical_flow(img, moved, box=(40, 30, 160, 130), method=method)
        assert field.origin == (40, 30) and field.flow.shape == (100, 120, 2)
        inner = field.flow[15:-15, 15:-15].reshape(-1, 2)
        # sub-pixel on a smooth texture; DIS is coarser than Farneback
        np.testing.assert_allclose(np.median(inner, axis=0), [3.0, 2.0], atol=0.25)
    with pytest.raises(ValueError, match="flow method"):
        F.optical_flow(img, moved, method="lk")
    with pytest.raises(ValueError, match="differ in size"):
        F.optical_flow(img, moved[:-1])


def test_masked_frames_keep_a_moving_finger_out_of_the_objects_flow():
    """A textured object moving 1 px right under a textured finger moving 6 px left: on the
    frames as they are, Farneback's windows give the object's pixels beside the finger part of
    the finger's motion; on :func:`object_frame` (the finger flattened to the object's median
    grey) they keep the object's own."""
    h, w = 120, 160
    obj, finger = textured((h, w + 20), seed=3), textured((h, w + 20), seed=4)
    fmask = np.zeros((h, w), bool)
    frames, masks = [], []
    for t in range(2):
        img = obj[:, 10 - t : 10 - t + w].copy()  # the object moves 1 px right
        fm = fmask.copy()
        fm[40:80, 90 - 6 * t : 130 - 6 * t] = True  # the finger moves 6 px left
        img[fm] = finger[:, :w][fm]
        frames.append(img)
        masks.append(~fm)
    beside = np.array([[u, v] for u in (78.0, 80.0, 82.0) for v in (45.0, 60.0, 75.0)])
    err = {}
    for masked in (False, True):
        a, b = frames
        if masked:
            a, b = F.object_frame(a, masks[0]), F.object_frame(b, masks[1])
        flow, _ = F.optical_flow(a, b, (20, 20, 150, 110)).sample(beside)
        err[masked] = float(np.sqrt(np.mean(np.sum((flow - [1.0, 0.0]) ** 2, -1))))
    # within half a pixel (the flat grey's moving edge still pulls a little), against a
    # contamination of over a pixel on the frames as they are
    assert err[True] < 0.5, err
    assert err[False] > 2 * err[True], err
    with pytest.raises(ValueError, match="mask"):
        F.object_frame(frames[0], masks[0][:-1])


def test_object_flow_ignores_the_background_beside_the_object():
    field = F.FlowField((0, 0), np.zeros((20, 20, 2), np.float32))
    field.flow[:, 10:] = (4.0, 0.0)  # the object (right half) moves, the background does not
    mask = np.zeros((20, 20), bool)
    mask[:, 10:] = True
    out = F.object_flow(field, mask, window_px=5)
    np.testing.assert_array_equal(out.flow[:, 10:], field.flow[:, 10:])
    raw, _ = field.sample(np.array([[10.0, 5.0]]))
    assert raw[0, 0] == 4.0


def test_box_around_clips_to_the_image():
    uv = np.array([[5.0, 10.0], [50.0, 40.0], [np.nan, 0.0]])
    assert F.box_around(uv, (60, 80), 8) == (0, 2, 59, 49)


def test_predictor_errors_name_what_is_missing():
    with pytest.raises(ValueError, match="colour frames"):
        F.FlowPredictor()
    with pytest.raises(ValueError, match="intrinsics"):
        F.FlowPredictor([np.zeros((4, 4, 3), np.uint8)], depths=[np.zeros((4, 4), np.uint16)])
    with pytest.raises(ValueError, match="grazing_cos"):
        F.FlowPredictor([np.zeros((4, 4, 3), np.uint8)], grazing_cos=1.5)
    with pytest.raises(ValueError, match="levels >= 1"):
        F.FlowPredictor([np.zeros((4, 4, 3), np.uint8)], levels=0)
    state = gng.empty_state(4, 3, gng.Config.thesis("bcgng", capacity=4))
    with pytest.raises(ValueError, match="3-D"):
        F.FlowPredictor([np.zeros((4, 4, 3), np.uint8)] * 2)(1, state)
    frames = iter([textured((40, 40), s) for s in range(3)])
    pred = F.FlowPredictor(frames, masks=None)
    state2 = gng.empty_state(4, 2, gng.Config.thesis("bcgng", capacity=4))
    state2 = state2._replace(node_mask=state2.node_mask.at[:2].set(True))
    assert pred(1, state2).shape == (4, 2) and pred(2, state2).shape == (4, 2)
    with pytest.raises(ValueError, match="read in order"):
        pred(1, state2)


def test_snap_moves_only_nodes_off_the_mask_to_the_nearest_object_pixel():
    mask = np.zeros((60, 80), bool)
    mask[20:40, 30:50] = True
    uv = np.array([[35.0, 25.0], [20.0, 30.0], [45.5, 10.0], [0.0, 0.0]])
    node_mask = np.array([True, True, True, False])
    got = F.snap_to_mask(uv, node_mask, mask)
    np.testing.assert_array_equal(got[0], uv[0])  # on the object: untouched
    np.testing.assert_array_equal(got[1], [30.0, 30.0])  # left of the square: its left edge
    assert got[2, 1] == 20.0 and abs(got[2, 0] - 45.5) <= 0.5  # above: the top edge
    np.testing.assert_array_equal(got[3], uv[3])  # free slot


def test_mask_log_keeps_every_mask_for_the_predictor():
    calls = []

    def segment(rgb, depth=None):
        calls.append(rgb.shape)
        return rgb[..., 0] > 100

    log = F.MaskLog(segment)
    images = [textured((30, 40), s) for s in range(3)]
    rgbs = [np.repeat(img[..., None], 3, axis=2) for img in images]
    got = [log(rgb, None) for rgb in rgbs]
    assert len(log) == 3 and len(calls) == 3
    for t in range(3):
        np.testing.assert_array_equal(log[t], got[t])
    reader = F.InOrder(log, "masks")  # as FlowPredictor reads it: by index, no new segmentation
    np.testing.assert_array_equal(reader(2), got[2])
    assert len(calls) == 3


def squeezing_silhouette(t_frames=5, n=256, seed=0):
    """Material points of a 60 x 40 px rectangle squeezed by the affine motion above, frame by
    frame (the same material every frame, like a dense silhouette)."""
    rng = np.random.default_rng(seed)
    rest = np.column_stack([rng.uniform(70, 130, n), rng.uniform(60, 100, n)])
    frames = [rest]
    for _ in range(1, t_frames):
        x = frames[-1]
        frames.append(x + np.column_stack(affine(x[:, 0], x[:, 1])))
    return np.stack(frames).astype(np.float32)


class _Graph(NamedTuple):
    positions: np.ndarray
    node_mask: np.ndarray
    adjacency: np.ndarray


def test_predictor_chained_over_frames_carries_nodes_with_the_material():
    """The fast guard of the tracking test below, without ``gng`` (no compile): FlowPredictor
    called as ``track`` calls it, frame after frame on its own output, with the true motion as
    the flow, keeps every node on the material it started on (float32 positions over 4 steps:
    1e-3 px); an empty slot stays put."""
    shape = (200, 240)
    rng = np.random.default_rng(1)
    start = np.column_stack([rng.uniform(80, 120, 12), rng.uniform(65, 95, 12)])
    node_mask = np.ones(12, bool)
    node_mask[-1] = False  # an empty slot stays where it is
    adjacency = np.ones((12, 12), bool) & ~np.eye(12, dtype=bool)
    oracle = F.FlowPredictor(flow=affine_flow(shape))
    state, truth = _Graph(start.astype(np.float32), node_mask, adjacency), start.copy()
    for t in range(1, 5):
        state = state._replace(positions=oracle(t, state))
        truth = truth + np.column_stack(affine(truth[:, 0], truth[:, 1]))
    np.testing.assert_allclose(state.positions[node_mask], truth[node_mask], atol=1e-3)
    np.testing.assert_array_equal(state.positions[~node_mask], start[~node_mask].astype("f4"))
    assert oracle.reliable_fraction == {t: 1.0 for t in range(1, 5)}
    assert oracle(0, state) is None  # no previous frame to measure motion from


def test_view_cosine_is_one_facing_the_camera_and_small_edge_on():
    """A plane z = 0.5 m seen at the principal point faces the camera (cosine 1); a plane whose
    depth changes by 0.1 m a pixel (a pixel spans z / f = 1 mm there: a slope of 100, about
    89.4 degrees) is seen nearly edge-on (cosine 1 / sqrt(1 + 100^2))."""
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    uv = np.array([[320.0, 240.0], [320.0, 240.0]])
    plane = np.array([[0.5, 0.0, 0.0], [0.5, 0.1, 0.0]])
    cos = F.view_cosine(uv, plane, K)
    np.testing.assert_allclose(cos[0], 1.0, atol=1e-12)  # exact geometry, float64
    np.testing.assert_allclose(cos[1], 1 / np.sqrt(1 + 100.0**2), rtol=1e-9)


def test_fingertip_motion_moves_only_covered_nodes_near_a_seen_fingertip():
    """Candidates within the radius of a fingertip take the nearest one's displacement; a
    candidate too far, a reliable node beside the fingertip and a fingertip not seen (NaN)
    move nothing."""
    xyz = np.array([[0.0, 0, 0.5], [0.05, 0, 0.5], [0.001, 0, 0.5], [0.2, 0, 0.5], [0.3, 0, 0.5]])
    motion = np.full((5, 3), 7.0)
    candidates = np.array([True, True, False, True, True])
    first = np.array([[0.0, 0, 0.48], [0.21, 0, 0.48], [np.nan, 0, 0]])
    second = first + np.array([[0.0, 0, 0.002], [0.001, 0, 0], [0.0, 0, 0]])
    out, pressed = F.fingertip_motion(xyz, motion, candidates, first, second, radius_m=0.03)
    np.testing.assert_array_equal(pressed, [True, False, False, True, False])
    np.testing.assert_array_equal(out[0], second[0] - first[0])  # the same subtraction
    np.testing.assert_array_equal(out[3], second[1] - first[1])
    np.testing.assert_array_equal(out[[1, 2, 4]], motion[[1, 2, 4]])
    with pytest.raises(ValueError, match="fingertips must be two"):
        F.fingertip_motion(xyz, motion, candidates, first[:, :2], second[:, :2])


@pytest.mark.slow
def test_flow_guided_tracking_follows_the_material_with_an_oracle_flow():
    """gng.track with FlowPredictor fed by the true motion (no OpenCV): the nodes' drift from
    the material they started on is far below the thesis' BC-GNG and a frozen graph. Slow (two
    compiles of the graph's steps, 40-60 s on the 2-core machine); the fast guard of the
    predictor's side is the test above."""
    frames = squeezing_silhouette()
    masks = np.ones(frames.shape[:2], bool)
    cfg = gng.Config.thesis("bcgng", capacity=32, qe_max=4.0, growth="batch")
    shape = (200, 240)
    oracle = F.FlowPredictor(flow=affine_flow(shape))
    key = jax.random.key(0)
    states, _ = gng.track(frames, masks, cfg, key, predicted=oracle)
    thesis, _ = gng.track(frames, masks, cfg, key)
    first = np.asarray(states.positions[0])
    active = np.asarray(states.node_mask[0])
    truth = first.astype(np.float64)
    for _ in range(1, frames.shape[0]):  # the material under each frame-0 node, carried
        truth = truth + np.column_stack(affine(truth[:, 0], truth[:, 1]))

    def drift(pos):
        return np.sqrt(np.mean(np.sum((pos[active] - truth[active]) ** 2, -1)))

    frozen = drift(first)
    assert oracle.reliable_fraction == {t: 1.0 for t in range(1, frames.shape[0])}
    assert drift(np.asarray(states.positions[-1])) < 0.1 * frozen
    assert drift(np.asarray(states.positions[-1])) < 0.5 * drift(np.asarray(thesis.positions[-1]))


def test_only_the_normal_part_of_adaptation_is_carried_on_in_3d():
    """A static plane facing the camera, zero flow: what the next prediction starts from is the
    node as the predictor placed it plus ADAPTATION's correction along the surface normal (the
    camera axis here); the slide along the plane is dropped, a correction beyond the gate (a
    reused slot, a new node) is kept whole, ``adaptation_kept="all"`` keeps everything and
    ``"none"`` nothing but the reused slot (``"unreliable"`` the same: every node's flow is
    trusted here)."""
    k = np.array([[500.0, 0, 100], [0, 500.0, 80], [0, 0, 1]])
    shape = (160, 200)
    depths = [np.full(shape, 5000, np.uint16)] * 3  # 0.5 m in 0.1 mm units
    still = grid_field(lambda x, y: (0.0 * x, 0.0 * y), shape)
    cfg = gng.Config.thesis("bcgng", capacity=4)
    uv = np.array([[80.0, 60.0], [120.0, 90.0], [100.0, 100.0]])
    xyz = np.column_stack([(uv - [100, 80]) * 0.5 / 500, np.full(3, 0.5)])
    state = gng.empty_state(4, 3, cfg)
    state = state._replace(
        positions=state.positions.at[:3].set(xyz), node_mask=state.node_mask.at[:3].set(True)
    )
    correction = np.array([[0.002, 0.0, 0.001], [0.0, -0.003, -0.0005], [0.02, 0.0, 0.0]])
    got = {}
    for kept in F.ADAPTATION_KEPT:
        pred = F.FlowPredictor(
            flow=lambda t0, t1: (still, None),
            depths=depths,
            intrinsics=k,
            depth_scale=1e-4,
            adaptation_kept=kept,
            trusted_correction="full",  # positions only: what the prediction starts from
        )
        placed = pred(1, state)
        np.testing.assert_allclose(placed[:3], xyz, atol=1e-6)  # nothing moves
        adapted = state._replace(positions=state.positions.at[:3].add(correction))
        got[kept] = pred(2, adapted)[:3]
    normal_only = xyz + correction * [0.0, 0.0, 1.0]
    normal_only[2] = xyz[2] + correction[2]  # beyond the gate: kept whole
    np.testing.assert_allclose(got["normal"], normal_only, atol=1e-6)  # float32 positions
    np.testing.assert_allclose(got["all"], xyz + correction, atol=1e-6)
    none_kept = xyz.copy()
    none_kept[2] = xyz[2] + correction[2]  # a reused slot keeps its adapted place
    np.testing.assert_allclose(got["none"], none_kept, atol=1e-6)
    np.testing.assert_allclose(got["unreliable"], none_kept, atol=1e-6)  # every node reliable
    with pytest.raises(ValueError, match="adaptation_kept"):
        F.FlowPredictor(flow=lambda t0, t1: (still, None), adaptation_kept="tangential")


def test_bench_cycle_by_height_bands_nodes_from_the_top_down():
    """experiments/bench_correspondence.py's cycle error by height: nodes sorted by their
    first-frame y into bands of equal count, RMS per band, top first; invalid nodes left out."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "bench_correspondence.py"
    spec = importlib.util.spec_from_file_location("bench_correspondence_cycle", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    y = np.array([50.0, 10, 40, 20, 30, 0])
    start = np.column_stack([np.zeros(6), y])
    err = np.array([5.0, 1, 4, 2, 3, 99])  # the node at y = 0 is invalid
    end = start + np.column_stack([err, np.zeros(6)])
    valid = np.array([True, True, True, True, True, False])
    got = bench.cycle_by_height(start, end, valid, bands=2)
    # top band: y = 10, 20, 30 -> errors 1, 2, 3; bottom: y = 40, 50 -> 4, 5
    np.testing.assert_allclose(got, [np.sqrt(14 / 3), np.sqrt(41 / 2)], rtol=1e-12)

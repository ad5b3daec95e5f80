"""``deformjax.evaluation.real``: each score against a brute-force NumPy reference or an exact
geometric answer."""

import cv2
import numpy as np
import pytest

from deformjax.evaluation import real as R
from deformjax.io.real import polygon_mask


def square(x0, y0, side, n_per_side=1):
    """A closed square ``[4 n, 2]`` with ``n_per_side`` vertices per side (counter-clockwise)."""
    s = np.linspace(0.0, 1.0, n_per_side, endpoint=False)
    a = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float64)
    pts = [a[i] + s[:, None] * (a[(i + 1) % 4] - a[i]) for i in range(4)]
    return np.array([x0, y0]) + side * np.concatenate(pts)


def dense_reference(a, b, step=0.02):
    """Brute force: both contours sampled every ``step`` px, each sample's distance the minimum
    over the other's dense samples."""

    def dense(poly):
        out = []
        for p, q in zip(poly, np.roll(poly, -1, axis=0)):
            n = max(1, int(np.ceil(np.linalg.norm(q - p) / step)))
            out.append(p + np.arange(n)[:, None] / n * (q - p))
        return np.concatenate(out)

    da, db = dense(a), dense(b)
    d = np.sqrt(((da[:, None] - db[None]) ** 2).sum(-1))
    return 0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean())


def test_contour_distance_of_concentric_squares_is_exact():
    """Squares of sides 20 and 30 with one centre: every point of either is 5 px from the other's
    edges except near the corners, where the outer square's points are sqrt(2) x farther. The
    inner-to-outer mean is 5; the outer-to-inner mean integrates the corner region exactly:
    per corner of the outer square, 2 x int_0^5 sqrt(25 + s^2) ds over a 120 px perimeter."""
    inner, outer = square(5, 5, 20), square(0, 0, 30)
    corner = 2 * (5 * np.sqrt(50) / 2 + 25 / 2 * np.arcsinh(1.0))  # 2 int_0^5 sqrt(25+s^2) ds
    outer_mean = (4 * corner + 4 * 20 * 5) / 120
    expected = 0.5 * (5.0 + outer_mean)
    # sampled at 0.5 px along the edges: an arc-length mean to ~1e-3 px on this shape
    assert R.contour_distance(inner, outer) == pytest.approx(expected, abs=5e-3)
    assert R.contour_distance(outer, inner) == pytest.approx(expected, abs=5e-3)
    assert R.contour_distance(outer, outer) == pytest.approx(0.0, abs=1e-12)


def test_contour_distance_against_dense_brute_force():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 2 * np.pi, 23, endpoint=False)
    a = np.stack([50 + 20 * np.cos(t), 40 + 12 * np.sin(t)], 1) + rng.normal(0, 1.0, (23, 2))
    t2 = np.linspace(0, 2 * np.pi, 31, endpoint=False) + 0.1
    b = np.stack([53 + 18 * np.cos(t2), 41 + 14 * np.sin(t2)], 1)
    ref = dense_reference(a, b)
    # the dense reference's samples are 0.02 px apart: its minimum overestimates by < 0.01 px
    assert R.contour_distance(a, b) == pytest.approx(ref, abs=0.02)
    # several contours on one side: the union of their edges
    c = square(0, 0, 10) + 200
    both = R.contour_distance([a, c], b)
    da = R.distance_to_contour(R.sample_contour([a, c]), b)
    db = R.distance_to_contour(R.sample_contour(b), [a, c])
    assert both == pytest.approx(0.5 * (da.mean() + db.mean()), rel=1e-12)
    assert both > R.contour_distance(a, b)  # the far square counts against it


def test_distance_to_contour_matches_brute_force_segments():
    rng = np.random.default_rng(1)
    poly = rng.uniform(0, 50, (9, 2))
    pts = rng.uniform(-10, 60, (200, 2))
    ref = []
    for p in pts:
        best = np.inf
        for a, b in zip(poly, np.roll(poly, -1, axis=0)):
            s = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1)
            best = min(best, float(np.linalg.norm(a + s * (b - a) - p)))
        ref.append(best)
    np.testing.assert_allclose(R.distance_to_contour(pts, poly), ref, rtol=1e-10, atol=1e-10)


def test_mask_outline_of_a_rectangle():
    mask = np.zeros((40, 60), bool)
    mask[10:20, 5:35] = True
    other = np.zeros_like(mask)
    other[30:35, 50:55] = True
    outlines = R.mask_outline(mask | other)
    assert len(outlines) == 2
    pts = np.concatenate(outlines)
    # boundary pixel centres of the two rectangles
    on_a = (pts[:, 0] >= 5) & (pts[:, 0] <= 34) & (pts[:, 1] >= 10) & (pts[:, 1] <= 19)
    on_b = (pts[:, 0] >= 50) & (pts[:, 0] <= 54) & (pts[:, 1] >= 30) & (pts[:, 1] <= 34)
    assert (on_a | on_b).all()
    rect = np.array([[5, 10], [34, 10], [34, 19], [5, 19]], float)
    big = max(outlines, key=len)
    assert R.contour_distance(big, rect) == pytest.approx(0.0, abs=1e-9)
    assert R.mask_outline(np.zeros((5, 5), bool)) == []


def numpy_carry(positions, mask, p0, k):
    """Brute force: per point, the k nearest frame-0 nodes by a full sort, 1/d weights."""
    out = np.repeat(p0[None], len(positions), axis=0)
    act = np.flatnonzero(mask[0])
    for j, p in enumerate(p0):
        d = np.linalg.norm(positions[0, act] - p, axis=1)
        near = act[np.argsort(d, kind="stable")[:k]]
        dn = np.sort(d)[:k]
        for t in range(len(positions)):
            ok = mask[t, near]
            if not ok.any():
                continue
            w = 1.0 / dn[ok]
            disp = positions[t, near[ok]] - positions[0, near[ok]]
            out[t, j] = p + (w[:, None] * disp).sum(0) / w.sum()
    return out


def test_carry_points_against_numpy_reference():
    rng = np.random.default_rng(2)
    T, M = 6, 30
    pos = np.cumsum(rng.normal(0, 1.0, (T, M, 2)), axis=0) + rng.uniform(0, 100, (1, M, 2))
    mask = rng.random((T, M)) > 0.15
    mask[0] = rng.random(M) > 0.1
    p0 = rng.uniform(0, 100, (12, 2))
    got = R.carry_points(pos, mask, p0, k=4)
    np.testing.assert_allclose(got, numpy_carry(pos, mask, p0, 4), rtol=1e-10, atol=1e-9)
    np.testing.assert_array_equal(got[0], p0)


def test_carry_points_rigid_motion_and_on_node():
    """A translation carries every point by it; a point on a node takes that node's motion."""
    rng = np.random.default_rng(3)
    pos0 = rng.uniform(0, 50, (20, 2))
    shift = np.array([3.5, -2.0])
    pos = np.stack([pos0, pos0 + shift, pos0 + 2 * shift])
    mask = np.ones((3, 20), bool)
    p0 = rng.uniform(0, 50, (7, 2))
    got = R.carry_points(pos, mask, p0)
    np.testing.assert_allclose(got[2] - p0, np.broadcast_to(2 * shift, p0.shape), atol=1e-9)
    pos[1, 5] += (10.0, 0.0)  # one node alone moves: a point on it follows exactly
    on = R.carry_points(pos, mask, pos0[5:6])
    np.testing.assert_allclose(on[1, 0], pos[1, 5], atol=1e-9)


def numpy_thin_plate(x0, disp, points, smoothing):
    """Reference: the 2-D thin-plate spline solved directly, ``[K + s I, P; P^T, 0] [w; c] =
    [d; 0]`` with ``K_ij = r^2 log r`` and the affine part ``P = [1, x, y]``, evaluated at
    ``points``."""

    def phi(a, b):
        r = np.linalg.norm(a[:, None] - b[None], axis=-1)
        return np.where(r > 0, r**2 * np.log(np.where(r > 0, r, 1.0)), 0.0)

    n = len(x0)
    P = np.hstack([np.ones((n, 1)), x0])
    lhs = np.zeros((n + 3, n + 3))
    lhs[:n, :n] = phi(x0, x0) + smoothing * np.eye(n)
    lhs[:n, n:], lhs[n:, :n] = P, P.T
    sol = np.linalg.solve(lhs, np.vstack([disp, np.zeros((3, 2))]))
    return phi(points, x0) @ sol[:n] + np.hstack([np.ones((len(points), 1)), points]) @ sol[n:]


@pytest.mark.parametrize("smoothing", [0.0, 50.0])
def test_thin_plate_points_against_numpy_reference(smoothing):
    """Each frame's field is the thin-plate spline through the nodes present on frames 0 and t
    (solved here directly); frame 0 is the points themselves. The tolerance is the conditioning
    of a 30-node system in doubles, far below a pixel."""
    rng = np.random.default_rng(5)
    T, M = 4, 30
    pos = np.cumsum(rng.normal(0, 2.0, (T, M, 2)), axis=0) + rng.uniform(0, 100, (1, M, 2))
    mask = rng.random((T, M)) > 0.2
    mask[0] = True
    p0 = rng.uniform(-20, 120, (15, 2))  # inside and outside the nodes' hull
    got = R.thin_plate_points(pos, mask, p0, smoothing)
    np.testing.assert_array_equal(got[0], p0)
    for t in range(1, T):
        ok = mask[t]
        want = p0 + numpy_thin_plate(pos[0, ok], pos[t, ok] - pos[0, ok], p0, smoothing)
        np.testing.assert_allclose(got[t], want, rtol=1e-7, atol=1e-7)
    how = R.Carry("thin_plate", smoothing_px2=smoothing)
    np.testing.assert_array_equal(R.carry(pos, mask, p0, how), got)


def test_thin_plate_points_carry_an_affine_motion_exactly_anywhere():
    """An affine motion of the nodes is in the spline's affine part (no bending), so every point,
    inside the nodes' hull or far outside it, follows it exactly at any smoothing; with fewer
    than 3 nodes present a frame carries the points by their mean displacement."""
    rng = np.random.default_rng(6)
    pos0 = rng.uniform(0, 50, (25, 2))
    A = np.array([[1.05, 0.1], [-0.08, 0.93]])
    b = np.array([4.0, -3.0])
    pos = np.stack([pos0, pos0 @ A.T + b])
    mask = np.ones((2, 25), bool)
    p0 = rng.uniform(-100, 150, (9, 2))
    for smoothing in (0.0, 1e4):
        got = R.thin_plate_points(pos, mask, p0, smoothing)
        np.testing.assert_allclose(got[1], p0 @ A.T + b, atol=1e-6)
    few = mask.copy()
    few[1, 2:] = False
    got = R.thin_plate_points(pos, few, p0)
    np.testing.assert_allclose(got[1], p0 + (pos[1, :2] - pos0[:2]).mean(0), atol=1e-12)
    none = mask.copy()
    none[1] = False
    np.testing.assert_array_equal(R.thin_plate_points(pos, none, p0)[1], p0)


def test_flow_carried_points_follow_a_translated_texture():
    """A smooth random texture shifted by (2, 1) px per frame: points carried by the flow follow
    it (Farneback on a textured rigid shift is accurate to about a tenth of a pixel per frame)."""
    rng = np.random.default_rng(4)
    big = cv2.GaussianBlur(rng.uniform(0, 255, (200, 260)).astype(np.float32), (0, 0), 3)
    big = cv2.normalize(big, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    frames = [
        np.ascontiguousarray(big[20 - t : 170 - t, 40 - 2 * t : 240 - 2 * t]) for t in range(4)
    ]
    p0 = np.array([[80.0, 60.0], [120.0, 80.0], [100.0, 70.0]])
    got = R.flow_carried_points(frames, p0)
    expected = p0[None] + np.arange(4)[:, None, None] * np.array([2.0, 1.0])
    np.testing.assert_allclose(got, expected, atol=0.5)  # 3 frames x ~0.15 px


def test_graph_scores_of_a_square_graph_against_its_polygon():
    """A 4-node square graph with both triangles, radius 0: its silhouette is the square's pixels;
    its IoU with the polygon's mask is 1 up to the boundary rows, its outline within a pixel."""
    sq = np.array([[20.0, 20.0], [60.0, 20.0], [60.0, 50.0], [20.0, 50.0]])
    adj = np.zeros((4, 4), bool)
    for i, j in [(0, 1), (1, 2), (2, 3), (3, 0), (0, 2)]:
        adj[i, j] = adj[j, i] = True
    T = 3
    pos = np.repeat(sq[None], T, axis=0)
    pos[2] += (5.0, 0.0)  # the last frame shifted by 5 px
    mask = np.ones((T, 4), bool)
    shape = (80, 100)
    polys = [sq] * T
    masks = [polygon_mask(sq, shape)] * 2 + [None]
    s = R.graph_scores(pos, mask, np.repeat(adj[None], T, 0), polys, masks, shape, 0.0)
    assert s["contour_px"][0] < 1.0  # boundary pixel centres vs the polygon's edges
    assert s["iou"][0] > 0.95
    assert np.isnan(s["iou"][2])
    # shifted by 5 px: the distance of the exact shifted square, to within the raster's pixel
    assert s["contour_px"][2] == pytest.approx(dense_reference(sq + (5.0, 0.0), sq, 0.1), abs=1.0)
    labels = np.repeat(sq[None], T, axis=0)
    s = R.graph_scores(pos, mask, np.repeat(adj[None], T, 0), polys, masks, shape, 0.0, labels)
    np.testing.assert_allclose(s["per_point_px"], [0.0, 0.0, 5.0], atol=1e-9)


def test_points_scores_and_summary():
    sq = square(10.3, 10.6, 30, 3)  # off the pixel grid: no centre on an edge
    order = np.arange(len(sq))[::-1]
    labels = np.stack([sq, sq + (0.0, 4.0)])
    held = np.stack([sq, sq])  # "nothing moves"
    shape = (60, 60)
    masks = [polygon_mask(sq[order], shape), polygon_mask(labels[1][order], shape)]
    s = R.points_scores(held, labels, order, masks, shape)
    np.testing.assert_allclose(s["per_point_px"], [0.0, 4.0])
    assert s["contour_px"][0] == pytest.approx(0.0, abs=1e-12)
    # shifted 4 px down: the top and bottom edges are 4 px off over the 30 px overlap
    assert 1.5 < s["contour_px"][1] < 4.0
    assert s["iou"][0] == 1.0
    assert s["iou"][1] == pytest.approx(26 / 34, abs=1e-12)  # 26 of 34 pixel rows overlap
    summary = R.summarise(s, deepest=1)
    assert summary["per_point_px_mean"] == pytest.approx(4.0)
    assert summary["per_point_px_deepest"] == pytest.approx(4.0)


def test_polygon_pixels_match_the_readers_polygon_mask():
    """The scanline mask is the set of pixel centres matplotlib's point-in-polygon test gives
    (vertices off the pixel grid, so no centre lies on an edge and the two must agree exactly);
    a self-crossing polygon has no scored mask."""
    rng = np.random.default_rng(5)
    t = np.sort(rng.uniform(0, 2 * np.pi, 40))
    r = 60 + 15 * np.sin(3 * t) + rng.uniform(-5, 5, 40)
    poly = np.stack([100.3 + r * np.cos(t), 90.7 + 0.6 * r * np.sin(t)], 1)
    shape = (200, 220)
    disc = (110.2, 60.1, 17.5)
    np.testing.assert_array_equal(R.polygon_pixels(poly, shape), polygon_mask(poly, shape))
    np.testing.assert_array_equal(
        R.polygon_pixels(poly, shape, disc), polygon_mask(poly, shape, exclude_disc=disc)
    )
    np.testing.assert_array_equal(
        R.scored_mask(poly, shape, disc), R.polygon_pixels(poly, shape, disc)
    )
    bowtie = np.array([[10.2, 10.1], [50.3, 40.2], [50.1, 10.4], [10.3, 40.3]])
    assert R.scored_mask(bowtie, shape) is None
    off = poly + 1000.0  # off the image: empty
    assert not R.polygon_pixels(off, shape).any()


def test_contours_pixels_of_several_parts_match_point_in_polygon():
    """Two separate star-shaped polygons of a few hundred vertices each (vertices off the pixel
    grid): the union of matplotlib's point-in-polygon sets, minus a disc; a self-crossing
    outline loses the piece it covers twice (the even-odd rule)."""
    rng = np.random.default_rng(6)
    polys = []
    for cx, cy in ((60.3, 70.1), (170.2, 110.6)):
        t = np.sort(rng.uniform(0, 2 * np.pi, 300))
        r = 35 + 8 * np.sin(5 * t) + rng.uniform(-2, 2, 300)
        polys.append(np.stack([cx + r * np.cos(t), cy + 0.8 * r * np.sin(t)], 1))
    shape = (190, 230)
    disc = (75.4, 55.2, 12.3)
    want = polygon_mask(polys[0], shape, exclude_disc=disc) | polygon_mask(
        polys[1], shape, exclude_disc=disc
    )
    np.testing.assert_array_equal(R.contours_pixels(polys, shape, disc), want)
    a = np.array([[10.2, 10.1], [50.3, 10.2], [50.1, 40.4], [10.3, 40.3]])
    twice = np.concatenate([a, a + [20.05, 0.07]])  # one outline around both squares in turn
    got = R.contours_pixels([a, a + [20.05, 0.07]], shape)
    both = polygon_mask(a, shape) & polygon_mask(a + [20.05, 0.07], shape)
    assert got.sum() > 0 and not (got & both).any()
    assert R.contours_pixels(twice, shape).sum() > 0
    with pytest.raises(ValueError, match="P >= 3"):
        R.contours_pixels([a, a[:2]], shape)


@pytest.mark.parametrize("how", [R.Carry(), R.Carry("thin_plate", smoothing_px2=100.0)])
def test_carried_silhouette_of_a_translated_mask_is_exact(how):
    """Nodes translated by d_t carry frame 0's mask outline by d_t: it fills the translated
    rectangle's pixel centres exactly (the translations' fractional parts keep every centre off
    the edges), so against labels that translate with it the IoU is 1 and the contour distance
    0; held still, its IoU is that of the two pixel sets (counted by NumPy)."""
    shape = (120, 160)
    mask0 = np.zeros(shape, bool)
    mask0[30:70, 20:100] = True  # boundary pixel centres x 20..99, y 30..69
    outline0 = R.mask_edge_outline(mask0)  # 0.25 px outside them: x 19.75..99.25
    np.testing.assert_array_equal(R.contours_pixels(outline0, shape), mask0)
    gx, gy = np.meshgrid(np.linspace(25, 95, 8), np.linspace(35, 65, 4))
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    d = np.array([[3.3, 1.7]]) * np.arange(5)[:, None]  # fractional parts 0.1 .. 0.9
    pos = grid[None] + d[:, None]
    nm = np.ones(pos.shape[:2], bool)
    rect = np.array([[19.75, 29.75], [99.25, 29.75], [99.25, 69.25], [19.75, 69.25]])
    polys = [rect + dt for dt in d]
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    sets = [
        (xx > 19.75 + dx) & (xx < 99.25 + dx) & (yy > 29.75 + dy) & (yy < 69.25 + dy)
        for dx, dy in d
    ]
    np.testing.assert_array_equal(sets[0], mask0)
    s = R.carried_silhouette_scores(pos, nm, outline0, polys, sets, shape, how=how)
    np.testing.assert_array_equal(s["iou"], 1.0)
    np.testing.assert_allclose(s["contour_px"], 0.0, atol=1e-9)
    held = R.carried_silhouette_scores(np.repeat(pos[:1], 5, 0), nm, outline0, polys, sets, shape)
    want = [(mask0 & m).sum() / (mask0 | m).sum() for m in sets]
    np.testing.assert_allclose(held["iou"], want, rtol=1e-12)
    assert (np.diff(held["contour_px"]) > 0).all()
    discs = [(60.0, 30.0 + dy, 10.0) for _, dy in d]  # the fingertip: its pixels left out

    def pusher(t):
        return R.pusher_pixels(shape, discs[t], rod_width_px=5.0)

    cut = R.carried_silhouette_scores(pos, nm, outline0, polys, sets, shape, pusher, how=how)
    want = [(m & ~pusher(t)).sum() / m.sum() for t, m in enumerate(sets)]
    np.testing.assert_allclose(cut["iou"], want, rtol=1e-12)
    # the scored shape's outline runs around the ball's notch, which the labels do not have
    assert (cut["contour_px"] > 0.5).all()

    def nothing(t):
        return np.zeros(shape, bool)

    # the outline of the filled pixels: within a pixel of the translated rectangle they fill
    # (the grid quantises its edges), and on it where the shift is 0
    same = R.carried_silhouette_scores(pos, nm, outline0, polys, sets, shape, nothing, how=how)
    np.testing.assert_array_equal(same["iou"], 1.0)
    assert same["contour_px"][0] < 1e-9 and (same["contour_px"] < 1.0).all()
    ball = R.pusher_pixels(shape, discs[0])
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    np.testing.assert_array_equal(ball, (xx - 60) ** 2 + (yy - 30) ** 2 <= 100)
    rod = (np.abs(xx - 60) <= 2.5) & (yy <= 30)  # 5 px wide, above the ball's centre
    np.testing.assert_array_equal(pusher(0), ball | rod)
    assert (pusher(0) & ~ball)[:20, 58:63].all()
    masks = [None] * 5
    assert np.isnan(
        R.carried_silhouette_scores(pos, nm, outline0, polys, masks, shape)["iou"]
    ).all()


def test_deepest_frame():
    xy = np.array([[700, 100], [700, 130], [700, 180], [700, 150]], float)
    assert R.deepest_frame(xy) == 2


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="contour must be"):
        R.contour_distance(np.zeros((1, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="no active node"):
        R.carry_points(np.zeros((2, 3, 2)), np.zeros((2, 3), bool), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="Carry.scheme"):
        R.carry(np.zeros((2, 3, 2)), np.ones((2, 3), bool), np.zeros((1, 2)), R.Carry("rbf"))
    with pytest.raises(ValueError, match="smoothing_px2"):
        R.thin_plate_points(np.zeros((2, 3, 2)), np.ones((2, 3), bool), np.zeros((1, 2)), -1.0)
    with pytest.raises(ValueError, match=r"\[T,P,2\]"):
        R.per_point_error(np.zeros((2, 3, 2)), np.zeros((2, 4, 2)))

"""Tracking scores (deformjax.evaluation.tracking) against loop and brute-force references written
here, synthetic ground truth, and their defining properties."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deformjax.evaluation import tracking as S
from deformjax.perception import iou

# Every score below is a few float64 sums of O(100) terms: the references agree to ~1e-12 relative.
REL = 1e-9


def _loop_drift(pos, mask, particles, k):
    """Independent reference: explicit loops; anchors from a stable full sort (not argpartition)."""
    T, M, _ = pos.shape
    out = np.full(T, np.nan)
    for t in range(T):
        sq, n = 0.0, 0
        for i in range(M):
            if not (mask[0, i] and mask[t, i]):
                continue
            d = np.sqrt(((particles[0] - pos[0, i]) ** 2).sum(-1))
            ids = np.argsort(d, kind="stable")[:k]
            a0, at = particles[0, ids].mean(0), particles[t, ids].mean(0)
            sq += (((pos[t, i] - at) - (pos[0, i] - a0)) ** 2).sum()
            n += 1
        if n:
            out[t] = np.sqrt(sq / n)
    return out


def _world(seed, T=7, M=12, P=250, D=3):
    rng = np.random.default_rng(seed)
    base = rng.uniform(-0.03, 0.03, (P, D))
    s = np.sin(np.linspace(0, np.pi, T))[:, None, None]  # squeeze then release
    shear = np.zeros((P, D))
    shear[:, 0] = 0.3 * base[:, 1]
    particles = base[None] * (1 - 0.2 * s * (np.arange(D) == 0)) + s * shear[None]
    pos = base[rng.choice(P, M, replace=False)][None] + 0.002 * rng.normal(size=(T, M, D))
    mask = rng.random((T, M)) > 0.2
    mask[0, :3] = True
    return pos, mask, particles


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_drift_matches_loop_reference(seed):
    pos, mask, particles = _world(seed)
    anchors = S.material_anchors(pos, mask, particles, k=5)
    got = S.drift_per_frame(pos, mask, anchors)
    np.testing.assert_allclose(got, _loop_drift(pos, mask, particles, 5), rtol=REL)
    assert got[0] == 0.0


def test_frozen_drift_is_the_material_displacement_under_frame_0_nodes():
    pos, mask, particles = _world(3)
    k = 4
    d = S.material_drift(pos, mask, particles, k=k)
    ref = []
    for t in range(pos.shape[0]):
        disp = []
        for i in np.flatnonzero(mask[0]):
            ids = np.argsort(((particles[0] - pos[0, i]) ** 2).sum(-1), kind="stable")[:k]
            disp.append(((particles[t, ids].mean(0) - particles[0, ids].mean(0)) ** 2).sum())
        ref.append(np.sqrt(np.mean(disp)))
    np.testing.assert_allclose(d.frozen, ref, rtol=REL, atol=1e-15)
    # the default deepest frame is where the material is furthest from rest (the sine's peak)
    assert d.deepest == int(np.argmax(ref)) == 3


def test_drift_zero_for_nodes_carried_by_their_material_and_frozen_not():
    pos, mask, particles = _world(4)
    k = 6
    ids = np.argsort(((pos[0][:, None] - particles[0][None]) ** 2).sum(-1), axis=1)[:, :k]
    offset = pos[0] - particles[0, ids].mean(axis=1)
    carried = particles[:, ids].mean(axis=2) + offset[None]
    d = S.material_drift(carried, mask, particles, k=k)
    # float64 round-off of a few subtractions of ~3 cm numbers
    np.testing.assert_allclose(d.tracked, 0.0, atol=1e-15)
    assert d.frozen[d.deepest] > 1e-3  # the material moved by millimetres
    s = d.summary()
    assert s["ratio_mean"] == pytest.approx(0.0, abs=1e-12)
    assert s["frozen_deepest"] == d.frozen[d.deepest] and s["end"] == d.tracked[-1]


def test_summary_takes_mean_over_later_frames_and_named_frames():
    tracked = np.array([0.0, 1.0, 3.0, np.nan, 2.0])
    frozen = np.array([0.0, 2.0, 4.0, 6.0, 8.0])
    s = S.Drift(tracked, frozen, 2).summary()
    assert s["mean"] == pytest.approx(2.0, rel=REL)  # nanmean of 1, 3, 2
    assert s["frozen_mean"] == pytest.approx(5.0, rel=REL)
    assert (s["deepest"], s["frozen_deepest"], s["end"], s["frozen_end"]) == (3.0, 4.0, 2.0, 8.0)
    assert s["ratio_mean"] == pytest.approx(0.4, rel=REL)
    assert s["deepest_frame"] == 2


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    shift=st.tuples(*[st.floats(-1.0, 1.0)] * 3),
    pad=st.integers(1, 5),
)
def test_drift_ignores_a_common_translation_and_padding(seed, shift, pad):
    pos, mask, particles = _world(seed % 50, T=4, M=6, P=60)
    base = S.material_drift(pos, mask, particles, k=3)
    shift = np.asarray(shift)
    moved = S.material_drift(pos + shift, mask, particles + shift, k=3)
    # translation by up to 1 m changes the float64 sums by ~1e-16 m * 1e2
    np.testing.assert_allclose(moved.tracked, base.tracked, atol=1e-12)
    padded_pos = np.concatenate([pos, np.full((4, pad, 3), 7.0)], axis=1)
    padded_mask = np.concatenate([mask, np.zeros((4, pad), bool)], axis=1)
    padded = S.material_drift(padded_pos, padded_mask, particles, k=3)
    # the same terms, summed by NumPy's pairwise sum over a longer row: ulps apart
    np.testing.assert_allclose(padded.tracked, base.tracked, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(padded.frozen, base.frozen, rtol=1e-12, atol=1e-18)


def test_rms_displacement_matches_loop():
    rng = np.random.default_rng(5)
    a, b = rng.normal(size=(20, 2)), rng.normal(size=(20, 2))
    ma, mb = rng.random(20) > 0.3, rng.random(20) > 0.3
    b[0] = np.nan
    ref = [((a[i] - b[i]) ** 2).sum() for i in range(20) if ma[i] and mb[i] and i != 0]
    assert S.rms_displacement(a, b, ma, mb) == pytest.approx(np.sqrt(np.mean(ref)), rel=REL)
    assert np.isnan(S.rms_displacement(a, b, np.zeros(20, bool)))


def test_graph_triangles_against_brute_force():
    rng = np.random.default_rng(6)
    M = 15
    adj = rng.random((M, M)) > 0.6
    adj = adj | adj.T
    np.fill_diagonal(adj, False)
    want = {
        (i, j, k)
        for i in range(M)
        for j in range(i + 1, M)
        for k in range(j + 1, M)
        if adj[i, j] and adj[j, k] and adj[i, k]
    }
    got = {tuple(int(x) for x in row) for row in S.graph_triangles(adj)}
    assert got == want and len(want) > 0


def _point_in_triangle(p, a, b, c):
    def cross(o, u, v):
        return (u[0] - o[0]) * (v[1] - o[1]) - (u[1] - o[1]) * (v[0] - o[0])

    s = np.stack([cross(a, b, p), cross(b, c, p), cross(c, a, p)])
    return np.all(s >= 0, axis=0) | np.all(s <= 0, axis=0)


def test_graph_silhouette_against_geometry():
    """One triangle plus a dangling node: pixels well inside the triangle or within the discs are
    set, pixels well outside all of them are not (1 px either side of a boundary may go either way
    under OpenCV's rasterisation, so those are not checked)."""
    pos = np.array([[10.0, 10.0], [50.0, 12.0], [30.0, 45.0], [70.0, 40.0], [0.0, 0.0]])
    mask = np.array([True, True, True, True, False])
    adj = np.zeros((5, 5), bool)
    for i, j in ((0, 1), (1, 2), (0, 2), (0, 4)):  # node 4 inactive: its edge must not count
        adj[i, j] = adj[j, i] = True
    r = 3.0
    sil = S.graph_silhouette(pos, mask, adj, (60, 90), r)
    v, u = np.mgrid[0:60, 0:90]
    p = np.stack([u, v]).astype(float)
    tri = _point_in_triangle(p, *pos[:3])
    disc = np.zeros_like(tri)
    for n in range(4):
        disc |= np.hypot(u - pos[n, 0], v - pos[n, 1]) <= r
    # distance to the triangle's edges, to leave the 1 px boundary band out
    dist = np.full(tri.shape, np.inf)
    for a, b in ((0, 1), (1, 2), (0, 2)):
        A, B = pos[a], pos[b]
        t = np.clip(
            ((u - A[0]) * (B - A)[0] + (v - A[1]) * (B - A)[1]) / ((B - A) ** 2).sum(), 0, 1
        )
        dist = np.minimum(dist, np.hypot(u - A[0] - t * (B - A)[0], v - A[1] - t * (B - A)[1]))
    inside = (tri & (dist > 1.0)) | (dist < r - 1.0)
    for n in range(4):
        inside |= np.hypot(u - pos[n, 0], v - pos[n, 1]) < r - 1.0
    outside = ~tri & (dist > r + 1.5) & ~disc
    for n in range(4):
        outside &= np.hypot(u - pos[n, 0], v - pos[n, 1]) > r + 1.5
    assert sil[inside].all()
    assert not sil[outside].any()
    assert not sil[0:2, 0:2].any()  # the inactive node at the origin draws nothing


def test_graph_silhouette_of_a_clique_is_the_union_of_its_triangles():
    """A 4-clique on a convex quadrilateral: every interior pixel lies in two of its four
    triangles, so the silhouette (radius 0) must be their union, not their even-odd parity. The
    reference is a brute-force point-in-triangle test; pixels within 1 px of a triangle edge may
    go either way under OpenCV's rasterisation and are not checked."""
    pos = np.array([[10.0, 8.0], [62.0, 12.0], [58.0, 55.0], [12.0, 60.0]])
    adj = ~np.eye(4, dtype=bool)
    sil = S.graph_silhouette(pos, np.ones(4, bool), adj, (70, 70), 0.0)
    v, u = np.mgrid[0:70, 0:70]
    p = np.stack([u, v]).astype(float)
    union = np.zeros(u.shape, bool)
    for tri in S.graph_triangles(adj):
        union |= _point_in_triangle(p, *pos[tri])
    dist = np.full(u.shape, np.inf)
    for a in range(4):
        for b in range(a + 1, 4):
            A, B = pos[a], pos[b]
            t = np.clip(
                ((u - A[0]) * (B - A)[0] + (v - A[1]) * (B - A)[1]) / ((B - A) ** 2).sum(), 0, 1
            )
            dist = np.minimum(dist, np.hypot(u - A[0] - t * (B - A)[0], v - A[1] - t * (B - A)[1]))
    far = dist > 1.0
    assert union[far].sum() > 1500  # the quadrilateral's interior is checked, not just its rim
    np.testing.assert_array_equal(sil[far], union[far])


def test_silhouette_iou_fails_a_graph_that_bridges_a_dent():
    """A U-shaped object (a dent from above): a graph meshing only the object scores near 1, the
    same nodes with triangles across the dent score visibly lower."""
    H, W = 60, 80
    obj = np.zeros((H, W), bool)
    obj[10:50, 10:70] = True
    obj[10:35, 30:50] = False  # the dent
    xs, ys = np.meshgrid(np.arange(12, 70, 6.0), np.arange(12, 50, 6.0))
    pos = np.stack([xs.ravel(), ys.ravel()], 1)
    on = obj[pos[:, 1].astype(int), pos[:, 0].astype(int)]
    d = np.hypot(*(pos[:, None] - pos[None]).transpose(2, 0, 1))
    lattice = (d < 6.1 * np.sqrt(2)) & (d > 0)
    honest = lattice & on[:, None] & on[None]
    # edges across the dent (left arm x <= 24 to right arm x >= 54, rows above its bottom)
    upper = pos[:, 1] < 36
    across = (d < 31) & upper[:, None] & upper[None] & on[:, None] & on[None] & (d > 0)
    bridging = honest | across
    good = iou(S.graph_silhouette(pos, on, honest, (H, W), 3.0), obj)
    bad = iou(S.graph_silhouette(pos, on, bridging, (H, W), 3.0), obj)
    # the dent is 20 x 25 px = 500 px of background beside a 1900 px object
    assert good > 0.85 and bad < good - 0.1
    nodes, mids = S.on_object_fraction(obj, pos, on, bridging)
    i, j = np.nonzero(np.triu(bridging, 1))
    mid = 0.5 * (pos[i] + pos[j])
    in_dent = (mid[:, 0] > 30.5) & (mid[:, 0] < 48.5) & (mid[:, 1] < 34.5)
    assert in_dent.sum() >= 5
    assert nodes == 1.0 and mids == pytest.approx(1 - in_dent.mean(), abs=1e-12)
    assert S.on_object_fraction(obj, pos, on, honest) == (1.0, 1.0)


def test_coverage_matches_brute_force():
    rng = np.random.default_rng(7)
    obj = rng.random((30, 40)) > 0.5
    pos = rng.uniform(0, 40, (9, 2))
    mask = np.ones(9, bool)
    mask[4] = False
    v, u = np.nonzero(obj)
    d = np.hypot(u[:, None] - pos[mask][None, :, 0], v[:, None] - pos[mask][None, :, 1])
    assert S.coverage(obj, pos, mask) == pytest.approx(d.min(1).mean(), rel=REL)
    assert np.isnan(S.coverage(np.zeros((5, 5), bool), pos, mask))


def test_on_object_fraction_counts_nearest_pixels_and_off_image_as_off():
    obj = np.zeros((10, 10), bool)
    obj[2:6, 2:6] = True
    pos = np.array([[3.4, 3.4], [5.4, 2.0], [8.0, 8.0], [-3.0, 4.0]])
    adj = np.zeros((4, 4), bool)
    adj[0, 1] = adj[1, 0] = True  # midpoint (4.4, 2.7) -> pixel (4, 3): on
    adj[0, 2] = adj[2, 0] = True  # midpoint (5.7, 5.7) -> pixel (6, 6): off
    nodes, mids = S.on_object_fraction(obj, pos, np.ones(4, bool), adj)
    assert nodes == 0.5 and mids == 0.5


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: S.material_anchors(np.zeros((2, 3, 3)), np.ones((2, 4), bool), None), "node_mask"),
        (
            lambda: S.material_anchors(
                np.zeros((2, 3, 3)), np.ones((2, 3), bool), np.zeros((3, 5, 3))
            ),
            "particles",
        ),
        (
            lambda: S.material_anchors(
                np.zeros((2, 3, 3)), np.ones((2, 3), bool), np.zeros((2, 5, 3)), k=9
            ),
            "k must be",
        ),
        (lambda: S.graph_silhouette(np.zeros((3, 3)), np.ones(3, bool), None, (5, 5), 1), "[M,2]"),
        (lambda: S.coverage(np.zeros(5, bool), np.zeros((3, 2)), np.ones(3, bool)), "object_mask"),
        (
            lambda: S.rms_displacement(np.zeros((3, 2)), np.zeros((4, 2)), np.ones(3, bool)),
            "a and b",
        ),
    ],
)
def test_bad_input_names_the_argument(call, match):
    with pytest.raises(ValueError, match=match.replace("[", r"\[").replace("]", r"\]")):
        call()


# ------------------------------------------------------------------ reproduce's report and metrics


def _markdown_table(text: str, header: list[str]) -> list[list[str]]:
    """The body rows of the markdown table whose header row is ``header``."""
    lines = text.splitlines()
    head = "| " + " | ".join(header) + " |"
    start = lines.index(head)  # ValueError if the report has no such table
    rows = []
    for line in lines[start + 2 :]:  # past the header and the |---| line
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def test_report_correspondence_table_matches_metrics_json_cell_by_cell(tmp_path):
    """Every cell of the drift table is the number metrics.json holds for that method and column:
    the values all differ, so a swapped column or row fails. They have three significant digits,
    which the report keeps, so the cells compare exactly."""
    import json

    from deformjax.pipeline import report

    methods = ("gng", "cgng", "bcgng", "bcgng_flow")
    keys = [key for _, key in report.CORRESPONDENCE_COLUMNS[1:]]
    tracking = {
        m: {key: 100.0 * (i + 1) + 10.0 * j for j, key in enumerate(keys)}
        for i, m in enumerate(methods)
    }
    tracking["k"] = 8
    report.write_metrics(tmp_path / "metrics.json", {"tracking": tracking})
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    report.write_report(tmp_path, metrics)
    header = [h for h, _ in report.CORRESPONDENCE_COLUMNS]
    body = _markdown_table((tmp_path / "report.md").read_text(), header)
    assert [r[0] for r in body] == ["GNG", "C-GNG", "BC-GNG", "BC-GNG + flow"]
    for row, m in zip(body, methods, strict=True):
        assert [float(c) for c in row[1:]] == [metrics["tracking"][m][k] for k in keys], m


def test_report_reading_says_whether_a_method_beats_the_frozen_graph(tmp_path):
    from deformjax.pipeline import report

    tracking = {
        "bcgng": {"drift_mm": 3.0, "frozen_drift_mm": 2.0},
        "bcgng_flow": {"drift_mm": 0.5, "frozen_drift_mm": 2.0},
    }
    text = " ".join(report.reading({"tracking": tracking}))
    assert "BC-GNG 3 vs 2 mm (1.5x); BC-GNG + flow 0.5 vs 2 mm (0.25x)" in text
    assert "Better than standing still: BC-GNG + flow (" in text
    tracking["bcgng_flow"]["drift_mm"] = 2.5
    assert "Better than standing still: none" in " ".join(report.reading({"tracking": tracking}))


def test_reproduce_motion_flag_picks_the_flow_guided_rows():
    import argparse

    from deformjax.commands import reproduce
    from deformjax.pipeline.presets import base_method, flow_methods, get_preset

    parser = argparse.ArgumentParser()
    reproduce.add_arguments(parser)
    default = reproduce.preset_from_args(parser.parse_args(["--preset", "tiny"]))
    none = reproduce.preset_from_args(parser.parse_args(["--preset", "tiny", "--motion", "none"]))
    assert (default.motion, flow_methods(default)) == ("flow", ("bcgng_flow",))
    assert (none.motion, flow_methods(none)) == ("none", ())
    assert base_method("bcgng_flow") == ("bcgng", True) and base_method("cgng") == ("cgng", False)
    with pytest.raises(ValueError, match="motion must be one of"):
        get_preset("tiny", motion="optical")


def test_bench_targets_judge_the_flow_rows_and_keep_the_thesis_beside():
    """experiments/bench_correspondence.py's target check on a hand-made result: each target is
    met or not by the flow-guided value, with the thesis' BC-GNG value beside it."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "bench_correspondence.py"
    spec = importlib.util.spec_from_file_location("bench_correspondence", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    real_row = dict(
        coverage_px_mean=9.0,  # 1.125 x QE_max 8: met
        loop_closure_px=5.0,  # 0.625 x: not met
        cycle_px=7.9,
        on_object_nodes=0.96,
        on_object_edge_midpoints=0.90,
        graph_iou_median=0.96,
    )
    result = {
        "synthetic": {
            "box": {
                "methods": {
                    "bcgng": {"drift_mean_mm": 3.0},
                    "bcgng_flow": {"drift_mean_mm": 1.0},
                    "frozen": {"drift_mean_mm": 2.5},
                }
            },
            "still": {  # the squeeze hardly moves this material: no ratio is judged
                "methods": {
                    "bcgng": {"drift_mean_mm": 0.1},
                    "bcgng_flow": {"drift_mean_mm": 1.0},
                    "frozen": {"drift_mean_mm": 0.1},
                }
            },
        },
        "real": {
            "sponge_x": {
                "methods": {"bcgng": dict(real_row, cycle_px=20.0), "bcgng_flow": real_row}
            }
        },
    }
    t = bench.evaluate_targets(result, qe_px=8.0)
    assert t["synthetic/box/drift_vs_frozen"]["met"] and t["synthetic/box/drift_mm"]["met"]
    assert t["synthetic/box/drift_vs_frozen"]["value"] == pytest.approx(0.4, rel=REL)
    assert t["synthetic/box/drift_mm"]["thesis_bcgng"] == 3.0
    assert t["synthetic/still/drift_vs_frozen"]["met"] is None
    assert t["synthetic/still/drift_mm"]["met"] is True
    assert t["real/sponge_x/coverage_x_qe"]["met"]
    assert not t["real/sponge_x/loop_closure_x_qe"]["met"]
    assert t["real/sponge_x/cycle_x_qe"]["met"]
    assert t["real/sponge_x/cycle_x_qe"]["thesis_bcgng"] == pytest.approx(2.5, rel=REL)
    assert t["real/sponge_x/on_object_nodes"]["met"]
    assert not t["real/sponge_x/on_object_edge_midpoints"]["met"]

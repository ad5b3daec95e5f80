"""Contour points moved onto the image's edges (deformjax.perception.contour), against a drawn
rectangle whose edges are known exactly."""

import numpy as np
import pytest

from deformjax.perception.contour import edge_strength, outward_normals, snap_contour_to_edges

# A bright rectangle on a dark background: pixels x in [X0, X1), y in [Y0, Y1). A step between
# pixel centres k - 1 and k has its steepest gradient half-way, at k - 0.5.
X0, X1, Y0, Y1 = 40, 120, 30, 90


def rectangle_image() -> np.ndarray:
    rgb = np.full((128, 160, 3), 30, np.uint8)
    rgb[Y0:Y1, X0:X1] = (200, 180, 20)
    return rgb


def side_points(inset: float, per_side: int = 5, clockwise: bool = False) -> np.ndarray:
    """Points on the rectangle's four sides moved ``inset`` px inwards, away from the corners
    (a corner's normal is diagonal), in counter-clockwise (image) order or reversed."""
    left, right = X0 - 0.5 + inset, X1 - 0.5 - inset
    top, bottom = Y0 - 0.5 + inset, Y1 - 0.5 - inset
    xs = np.linspace(X0 + 15, X1 - 15, per_side)
    ys = np.linspace(Y0 + 15, Y1 - 15, per_side)
    pts = np.concatenate(
        [
            np.column_stack([xs, np.full(per_side, top)]),
            np.column_stack([np.full(per_side, right), ys]),
            np.column_stack([xs[::-1], np.full(per_side, bottom)]),
            np.column_stack([np.full(per_side, left), ys[::-1]]),
        ]
    )
    return pts[::-1] if clockwise else pts


@pytest.mark.parametrize("clockwise", [False, True])
def test_normals_point_out_of_the_polygon_in_either_order(clockwise):
    poly = side_points(5.0, clockwise=clockwise)
    normal = outward_normals(poly)
    centre = np.array([(X0 + X1) / 2, (Y0 + Y1) / 2])
    assert np.allclose(np.linalg.norm(normal, axis=1), 1.0)
    # every normal points away from the rectangle's centre (the sides' middles: exactly along
    # an axis; points next to a corner lean towards it, still outwards)
    assert np.all(np.einsum("ij,ij->i", normal, poly - centre) > 0)
    # the middle point of each side (every fifth from the third): straight out of its side
    expected = {(0.0, -1.0), (1.0, 0.0), (0.0, 1.0), (-1.0, 0.0)}
    assert {tuple(np.round(n, 6) + 0.0) for n in normal[2::5]} == expected


@pytest.mark.parametrize("inset", [-4.0, 3.0, 7.5])
def test_points_inside_or_outside_move_onto_the_rectangle_edge(inset):
    poly = side_points(inset)
    snapped, offset, moved = snap_contour_to_edges(poly, rectangle_image(), reach_px=12.0)
    assert moved.all()
    # the middle points of the sides move straight out (or in) to the edge at k - 0.5: the
    # samples straddle the step symmetrically, and the flat top's middle is the step itself
    # (the tolerance is float rounding only)
    for k, n_axis, edge in (
        (2, 1, Y0 - 0.5),
        (7, 0, X1 - 0.5),
        (12, 1, Y1 - 0.5),
        (17, 0, X0 - 0.5),
    ):
        assert snapped[k, n_axis] == pytest.approx(edge, abs=1e-6)
        assert offset[k] == pytest.approx(inset, abs=1e-6)
    # and no point ends farther than half a search step (0.25 px) from the rectangle's
    # outline (the points next to a corner search along a slanted normal)
    d = np.minimum.reduce(
        [
            np.abs(snapped[:, 0] - (X0 - 0.5)),
            np.abs(snapped[:, 0] - (X1 - 0.5)),
            np.abs(snapped[:, 1] - (Y0 - 0.5)),
            np.abs(snapped[:, 1] - (Y1 - 0.5)),
        ]
    )
    assert d.max() <= 0.25 + 1e-6


def test_points_near_the_kept_disc_stay():
    poly = side_points(5.0)
    disc = (poly[2, 0], poly[2, 1] - 5.0, 3.0)  # on the top edge, over the middle point
    snapped, offset, moved = snap_contour_to_edges(poly, rectangle_image(), 12.0, keep_disc=disc)
    near = np.hypot(poly[:, 0] - disc[0], poly[:, 1] - disc[1]) < disc[2] + 12.0
    assert near.any() and (~near).any()
    assert np.array_equal(moved, ~near)
    assert np.array_equal(snapped[near], poly[near]) and np.all(offset[near] == 0.0)


def test_edge_strength_peaks_on_the_edge_and_is_zero_on_flat_colour():
    e = edge_strength(rectangle_image())
    column = e[:, (X0 + X1) // 2]
    assert int(np.argmax(column[: (Y0 + Y1) // 2])) in (Y0 - 1, Y0)
    assert column[5] == pytest.approx(0.0, abs=1e-3)  # flat background, far from any edge


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="reach_px and step_px"):
        snap_contour_to_edges(side_points(1.0), rectangle_image(), reach_px=0.0)
    with pytest.raises(ValueError, match=r"polygon must be \[P >= 3, 2\]"):
        outward_normals(np.zeros((2, 2)))

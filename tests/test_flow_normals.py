"""perception.flow: the surface normals FlowPredictor hands to ``gng`` for its trusted nodes
(``trusted_correction="normal"``; zero normals for ``"none"``, the 3-D default), against an
analytic tilted plane."""

from typing import NamedTuple

import numpy as np
import pytest

from deformjax import gng
from deformjax.perception import flow as F

K = np.array([[500.0, 0, 100], [0, 500.0, 80], [0, 0, 1]])
SHAPE = (160, 200)
DEPTH_SCALE = 1e-4  # 0.1 mm per depth unit
NORMAL = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])  # towards the camera
POINT = np.array([0.0, 0.0, 0.5])  # a point of the plane, m


class Graph(NamedTuple):
    positions: np.ndarray
    node_mask: np.ndarray
    adjacency: np.ndarray


def plane_depth():
    """Depth image (uint16, 0.1 mm) of the plane through ``POINT`` with normal ``NORMAL``."""
    v, u = np.mgrid[: SHAPE[0], : SHAPE[1]].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    z = (NORMAL @ POINT) / (rays @ NORMAL)
    return np.rint(z / DEPTH_SCALE).astype(np.uint16)


def on_plane(uv):
    rays = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]])
    rays = np.column_stack([rays, np.ones(len(uv))])
    return rays * ((NORMAL @ POINT) / (rays @ NORMAL))[:, None]


def still(t0, t1):
    return F.FlowField((0, 0), np.zeros((*SHAPE, 2), np.float32)), None


def predictor(**options):
    depth = plane_depth()
    mask = np.ones(SHAPE, bool)
    mask[:, 150:] = False  # a node carried there is off the object: its flow is not trusted
    return F.FlowPredictor(
        flow=still,
        masks=[mask] * 3,
        depths=[depth] * 3,
        intrinsics=K,
        depth_scale=DEPTH_SCALE,
        keyframes=False,
        **options,
    )


def graph():
    uv = np.array([[60.0, 50.0], [100.0, 80.0], [130.0, 110.0], [170.0, 70.0]])
    adjacency = np.ones((5, 5), bool) & ~np.eye(5, dtype=bool)
    node_mask = np.array([True, True, True, True, False])  # slot 4 is free
    positions = np.zeros((5, 3), np.float32)
    positions[:4] = on_plane(uv)
    return Graph(positions, node_mask, adjacency)


def test_trusted_nodes_get_the_plane_normal_the_others_none():
    """On a still tilted plane every node on the object keeps its place and gets the plane's
    normal (fitted to 0.1 mm depth steps in a 7x7 window: within 0.5 degrees); the node off
    the object's mask and the free slot get NaN (ADAPTATION corrects them whole)."""
    out = predictor(trusted_correction="normal")(1, graph())
    assert isinstance(out, gng.Prediction)
    np.testing.assert_allclose(out.positions[:4], graph().positions[:4], atol=1e-6)
    normals = np.asarray(out.normals, np.float64)
    assert np.isnan(normals[3:]).all()
    np.testing.assert_allclose(np.linalg.norm(normals[:3], axis=1), 1.0, atol=1e-9)
    cosine = np.abs(normals[:3] @ NORMAL)
    assert (cosine > np.cos(np.radians(0.5))).all()
    # the default, "none": zero normals for the same trusted nodes (none of the correction)
    none = predictor()(1, graph())
    np.testing.assert_array_equal(none.positions, out.positions)
    np.testing.assert_array_equal(none.normals[:3], 0.0)
    assert none.normals.shape == (5, 3) and np.isnan(none.normals[3:]).all()


def test_full_correction_and_2d_graphs_return_positions_only():
    """``trusted_correction="full"`` (and any 2-D graph) returns the ``[M, D]`` positions
    themselves, the same numbers as the default's ``Prediction.positions``."""
    full = predictor(trusted_correction="full")(1, graph())
    assert isinstance(full, np.ndarray)
    np.testing.assert_array_equal(full, predictor()(1, graph()).positions)
    flat = Graph(graph().positions[:, :2] * 1000, graph().node_mask, graph().adjacency)
    pixels = F.FlowPredictor(flow=still, masks=None)(1, flat)
    assert isinstance(pixels, np.ndarray) and pixels.shape == (5, 2)
    with pytest.raises(ValueError, match="trusted_correction"):
        F.FlowPredictor(flow=still, trusted_correction="tangential")

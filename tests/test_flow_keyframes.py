"""perception.flow: motion measured against a keyframe (FlowPredictor, keyframes=True).

Independent references: a static textured scene seen through per-frame sensor noise (the nodes
must stay within one frame's flow noise of where they started, however many frames), a
rigidly translated texture (the nodes follow the known translation), and an oracle flow with an
occluder (covered nodes come back onto their material when it is seen again).
"""

from typing import NamedTuple

import cv2
import numpy as np
import pytest
from scipy import ndimage

from deformjax.perception import flow as F


class Graph(NamedTuple):
    positions: np.ndarray
    node_mask: np.ndarray
    adjacency: np.ndarray


def texture(shape, seed):
    """Smooth random texture, uint8 (pores at a few pixels' scale)."""
    rng = np.random.default_rng(seed)
    img = ndimage.gaussian_filter(rng.uniform(0, 255, shape), 2.0)
    return ((img - img.min()) / (img.max() - img.min()) * 255).astype(np.uint8)


def grid_nodes(x0, x1, y0, y1, n=5):
    xs, ys = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n))
    uv = np.column_stack([xs.ravel(), ys.ravel()])
    adjacency = np.zeros((len(uv), len(uv)), bool)
    for i in range(len(uv)):  # 4-neighbour grid
        for j in (i + 1, i + n):
            if j < len(uv) and (j != i + 1 or (i + 1) % n):
                adjacency[i, j] = adjacency[j, i] = True
    return uv, adjacency


def chain(predictor, start, adjacency, frames):
    """Call ``predictor`` as ``gng.track`` does (no ADAPTATION): its output is the next state."""
    state = Graph(start.astype(np.float32), np.ones(len(start), bool), adjacency)
    for t in range(1, frames):
        state = state._replace(positions=predictor(t, state))
    return np.asarray(state.positions, np.float64)


def noisy_static_frames(frames=16, sigma=6.0, seed=0, shape=(160, 200)):
    """One still texture seen ``frames`` times through independent Gaussian sensor noise."""
    rng = np.random.default_rng(seed)
    still = texture(shape, seed=5).astype(np.float64)
    noisy = [still + rng.normal(0, sigma, shape) for _ in range(frames)]
    return [np.clip(f, 0, 255).astype(np.uint8) for f in noisy]


def test_still_material_does_not_drift_against_the_keyframe():
    """A static scene, sensor noise on every frame: chained frame to frame, each frame's flow
    error adds up (a random walk); measured against the keyframe, the nodes stay within one
    frame pair's flow noise (the noise floor, measured here on frames 0 -> 1) after 15 frames."""
    frames = noisy_static_frames()
    uv, adjacency = grid_nodes(60, 140, 50, 110)
    floor = F.optical_flow(frames[0], frames[1], F.box_around(uv, frames[0].shape, 24))
    one_pair = np.linalg.norm(floor.sample(uv)[0], axis=1)
    noise_px = float(np.sqrt(np.mean(one_pair**2)))
    assert 0.005 < noise_px < 0.5  # the noise is seen, and is far below a pixel
    end = {}
    for keyframes in (True, False):
        predictor = F.FlowPredictor(frames, keyframes=keyframes)
        got = chain(predictor, uv, adjacency, len(frames))
        end[keyframes] = float(np.sqrt(np.mean(np.sum((got - uv) ** 2, axis=1))))
        # the keyframe carries every node, so no chained flow is computed: one flow a frame
        assert set(predictor.flow_pairs.values()) == {1}
    # 1.5x: the keyframe's own pairs (0 -> t) are one noise draw each, like the floor's
    assert end[True] <= 1.5 * noise_px, (end, noise_px)
    assert end[False] > end[True], end  # the chained walk is what the keyframe removes


def test_nodes_follow_a_rigid_translation_of_the_texture():
    """The texture moves 1.25 px right and 0.5 px down per frame (sub-pixel, bilinear warp):
    after 10 frames (12.5 px) the nodes are within 0.2 px of the known translation, a new
    keyframe taken once the motion since the first grew too large, and the same whether the
    frames come as a list or an iterator (the keyframe's frames pinned)."""
    big = texture((200, 240), seed=7)
    step = np.array([1.25, 0.5])
    frames = []
    for t in range(11):
        shift = np.float64([[1, 0, step[0] * t], [0, 1, step[1] * t]])
        frames.append(cv2.warpAffine(big, shift, (240, 200), flags=cv2.INTER_LINEAR))
    uv, adjacency = grid_nodes(70, 130, 60, 110)
    predictor = F.FlowPredictor(frames, keyframes=True)
    got = chain(predictor, uv, adjacency, len(frames))
    want = uv + step * (len(frames) - 1)
    np.testing.assert_allclose(got, want, atol=0.2)  # Farneback on a smooth texture
    # 1.35 px a frame: frame 5 is 6.7 px from frame 0, beyond KEYFRAME_MAX_PX, so every node
    # takes the chained flow there and frame 5 becomes the keyframe
    assert F.KEYFRAME_MAX_PX < np.hypot(*step) * 5
    assert [predictor.keyframe_at[t] for t in (4, 5, 6, 10)] == [0, 0, 5, 5]
    from_iterator = chain(F.FlowPredictor(iter(frames), keyframes=True), uv, adjacency, len(frames))
    np.testing.assert_array_equal(from_iterator, got)  # the same computation
    shared = F.InOrder(iter(frames))  # one reader behind callables, as `deformjax track` has it
    from_reader = chain(
        F.FlowPredictor(lambda t: shared(t), keyframes=True), uv, adjacency, len(frames)
    )
    np.testing.assert_array_equal(from_reader, got)


def occluded_translation(shape=(120, 160)):
    """An oracle flow source of a material that moves right for 3 frames and back (offsets 0, 2,
    4, 5, 4, 2, 0, 0 px: within ``KEYFRAME_MAX_PX`` of the keyframe), with an occluder over
    x < 60 on frames 2 to 5 (its backward flow disagrees there: the forward-backward check
    fails)."""
    offset = np.array([0.0, 2.0, 4.0, 5.0, 4.0, 2.0, 0.0, 0.0])
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)

    def covered(t):
        return 2 <= t <= 5

    def flow(t0, t1):
        d = offset[t1] - offset[t0]
        forward = np.stack([np.full((h, w), d), np.zeros((h, w))], -1)
        backward = -forward.copy()
        if covered(t0) or covered(t1):
            # the occluder sits over image x < 60 at the second frame
            backward[(x < 60)] = (7.0, 7.0)
        return F.FlowField((0, 0), forward.astype(np.float32)), F.FlowField(
            (0, 0), backward.astype(np.float32)
        )

    return flow, offset


def test_covered_nodes_come_back_onto_their_material_when_seen_again():
    """Four nodes (a component of their own, so no reliable neighbour carries them) are covered
    while the material moves out and back: chained, they keep the place they had when covered
    and end 2 px off; measured against the keyframe (frame 0, which most nodes still pass),
    they come back exactly when the occluder leaves."""
    flow, offset = occluded_translation()
    seen = np.array([[x, y] for x in (80.0, 100.0, 120.0) for y in (40.0, 60.0, 80.0)])
    hidden = np.array([[40.0, 50.0], [40.0, 70.0], [50.0, 50.0], [50.0, 70.0]])
    uv = np.vstack([seen, hidden])
    adjacency = np.zeros((len(uv), len(uv)), bool)
    adjacency[:9, :9] = adjacency[9:, 9:] = True
    np.fill_diagonal(adjacency, False)
    truth = uv + [offset[-1], 0.0]
    got = {}
    for keyframes in (True, False):
        predictor = F.FlowPredictor(flow=flow, keyframes=keyframes)
        got[keyframes] = chain(predictor, uv, adjacency, len(offset))
        if keyframes:
            assert set(predictor.keyframe_at.values()) == {0}  # 9 of 13 passed: kept
            assert predictor.keyframe_fraction[3] == pytest.approx(9 / 13)
            # the chained flow only where the keyframe left nodes: frames 2-5, the covered ones
            assert [predictor.flow_pairs[t] for t in range(1, 8)] == [1, 2, 2, 2, 2, 1, 1]
    np.testing.assert_allclose(got[True], truth, atol=1e-4)  # float32 positions, exact flow
    # chained: covered at offset 2, they stay there while the material goes to 5 and back to 0
    err = np.linalg.norm(got[False][9:] - truth[9:], axis=1)
    np.testing.assert_allclose(err, 2.0, atol=1e-4)
    np.testing.assert_allclose(got[False][:9], truth[:9], atol=1e-4)


def test_a_new_keyframe_is_taken_when_too_few_nodes_pass():
    """With ``keyframe_min_reliable`` above the share of nodes that pass on the covered frames,
    the keyframe moves to the last frame before the check failed."""
    flow, offset = occluded_translation()
    uv, adjacency = grid_nodes(30, 120, 30, 90)
    predictor = F.FlowPredictor(flow=flow, keyframes=True, keyframe_min_reliable=0.99)
    chain(predictor, uv, adjacency, len(offset))
    assert predictor.keyframe_at[2] == 0
    assert max(predictor.keyframe_at.values()) > 0  # refreshed after frame 2 failed
    with pytest.raises(ValueError, match="keyframe_min_reliable"):
        F.FlowPredictor(flow=flow, keyframe_min_reliable=1.5)


def test_adaptation_is_kept_only_for_nodes_the_flow_did_not_carry():
    """``adaptation_kept="unreliable"``: a node moved by its own flow on the last frame starts
    from where the flow put it (ADAPTATION's correction dropped), a covered one (moved by its
    neighbours, or not at all) from where ADAPTATION put it; ``"none"`` drops both."""
    flow, offset = occluded_translation()
    seen = np.array([[x, y] for x in (80.0, 100.0) for y in (40.0, 60.0)])
    hidden = np.array([[40.0, 50.0], [40.0, 70.0]])
    uv = np.vstack([seen, hidden])
    adjacency = np.zeros((6, 6), bool)
    adjacency[:4, :4] = adjacency[4:, 4:] = True
    np.fill_diagonal(adjacency, False)
    correction = np.array([0.5, -0.25])  # what ADAPTATION did on frame 2, to every node
    got = {}
    for kept in ("unreliable", "none"):
        predictor = F.FlowPredictor(flow=flow, keyframes=False, adaptation_kept=kept)
        state = Graph(uv.astype(np.float32), np.ones(6, bool), adjacency)
        for t in (1, 2):
            state = state._replace(positions=predictor(t, state))
        placed = np.asarray(state.positions, np.float64)
        assert predictor.reliable_nodes[2].tolist() == [True] * 4 + [False] * 2
        state = state._replace(positions=(placed + correction).astype(np.float32))
        got[kept] = predictor(3, state) - placed
    step = [offset[3] - offset[2], 0.0]
    np.testing.assert_allclose(got["unreliable"][:4], np.tile(step, (4, 1)), atol=1e-4)
    np.testing.assert_allclose(got["unreliable"][4:], np.tile(correction, (2, 1)), atol=1e-4)
    np.testing.assert_allclose(got["none"][:4], np.tile(step, (4, 1)), atol=1e-4)
    np.testing.assert_allclose(got["none"][4:], 0.0, atol=1e-4)

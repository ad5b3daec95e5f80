"""The observe stage runs perception's own sequence loop; the loop hands each frame's mask to
``on_mask`` (the stage scores it against the simulator's mask), in frame order, exactly the mask
the cloud was made from."""

from __future__ import annotations

import numpy as np

from deformjax.perception.sequence import observe_rgbd

K = np.array([[100.0, 0, 16], [0, 100.0, 12], [0, 0, 1]])


class _Squares:
    """A segmenter whose mask of frame t is a square of side t + 2 (pixels t + 2 squared)."""

    def __init__(self):
        self.t = 0

    def __call__(self, rgb, depth):
        mask = np.zeros(depth.shape, bool)
        side = self.t + 2
        mask[2 : 2 + side, 3 : 3 + side] = True
        self.t += 1
        return mask


def test_on_mask_gets_every_frame_s_mask_in_order():
    T = 5
    frames = [(np.zeros((24, 32, 3), np.uint8), np.full((24, 32), 500, np.uint16))] * T
    seen: list[tuple[int, np.ndarray]] = []
    obs = observe_rgbd(
        frames,
        _Squares(),
        K,
        0.001,
        dt=1 / 30,
        max_points=64,
        markers=None,
        on_mask=lambda t, mask: seen.append((t, mask.copy())),
    )
    assert [t for t, _ in seen] == list(range(T))
    sizes = [int(m.sum()) for _, m in seen]
    assert sizes == [(t + 2) ** 2 for t in range(T)]
    np.testing.assert_array_equal(obs.mask_pixels, sizes)  # the masks the clouds came from
    # every point of frame t's cloud lies in its square: 0.5 m deep, pixels 3.. and 2.. from K
    for t in range(T):
        pts = obs.points[t][obs.points_mask[t]]
        u = pts[:, 0] / pts[:, 2] * K[0, 0] + K[0, 2]
        assert len(pts) == min(64, sizes[t])
        assert (u >= 3 - 1e-6).all() and (u <= 3 + t + 1 + 1e-6).all()

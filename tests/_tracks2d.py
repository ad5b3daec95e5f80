"""2-D presses made in the tests: object nodes in pixels and one pusher coming down into them,
as the real side-view recordings give (``deformjax.tracks.Tracks`` with the pusher as the only
fingertip), and the NumPy reference of the pusher ball (``dynamics.constraints.OutsidePusher``).

Shared by the tests of the rollout's constraints, of the push spread to the neighbours and of
the real preset's constraints; each test file lays out its own nodes and pusher path.
"""

import numpy as np

from deformjax.tracks import Tracks


def pusher_tracks(
    positions: np.ndarray,
    node_mask: np.ndarray,
    adjacency: np.ndarray,
    pusher: np.ndarray,
    *,
    dt: float,
    contact_radius: float,
    ball_radius: float | None = None,
) -> Tracks:
    """The tracks of a press in px: ``positions [T, N, 2]`` (cast to float32), ``node_mask
    [T, N]``, ``adjacency [T, N, N]`` and the pusher's centre ``[T, 2]``, seen in every frame;
    a tracker that converged at once (QE 0, no iterations), named BC-GNG. ``ball_radius``: the
    pusher ball's own radius (``extra["pusher_radius_px"]``, as the real recordings store it);
    None leaves it out."""
    frames = len(positions)
    return Tracks(
        positions=np.asarray(positions, np.float32),
        node_mask=np.asarray(node_mask, bool),
        adjacency=np.asarray(adjacency, bool),
        qe=np.zeros(frames),
        iterations=np.zeros(frames, np.int32),
        fingertips=np.asarray(pusher, np.float32)[:, None],
        fingertip_valid=np.ones((frames, 1), bool),
        dt=dt,
        method="bcgng",
        units="px",
        contact_radius=contact_radius,
        extra={} if ball_radius is None else {"pusher_radius_px": np.float64(ball_radius)},
    )


def chain_adjacency(frames: int, capacity: int, nodes: int, *, closed: bool) -> np.ndarray:
    """``[frames, capacity, capacity]``: nodes ``0 .. nodes-1`` joined in order, node i to i+1
    (a row), and with ``closed`` the last to the first (a ring); every frame the same."""
    adj = np.zeros((frames, capacity, capacity), bool)
    i = np.arange(nodes if closed else nodes - 1)
    adj[:, i, (i + 1) % nodes] = adj[:, (i + 1) % nodes, i] = True
    return adj


def ball_np(x, centre, radius):
    """The pusher ball in float64: each node of ``x [N, 2]`` closer than ``radius`` to
    ``centre`` moved radially onto the circle (a node at the centre goes up, -y: image rows
    grow downwards); the others untouched."""
    out = np.array(x, np.float64)
    d = out - centre
    n = np.linalg.norm(d, axis=-1)
    inside = n < radius
    unit = np.where(n[:, None] > 0, d / np.where(n > 0, n, 1.0)[:, None], [0.0, -1.0])
    out[inside] = centre + radius * unit[inside]
    return out

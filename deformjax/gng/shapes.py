"""A built-in squeezed-cuboid point-cloud sequence with material ground truth.

``squeezed_cuboid`` samples ``material_points`` on the visible surface of a box (its top face and
four sides, as an overhead RGB-D camera sees a sponge on a palm; z is up, the bottom face z=0 is
hidden), then squeezes it along x and releases it: at squeeze s(t) in [0, ``squeeze``]

    x' = x (1 - s),   y' = y (1 + 0.5 s b),   z' = z (1 + 0.5 s b),   b = 1 - (2x / L_x)^2,

a smooth, roughly volume-preserving bulge that is largest in the middle. s(t) ramps up over the
first 40 % of the frames (smoothstep), holds for 20 % and ramps back down. Each frame observes
``n_points`` of the material points drawn at random (a different subset per frame, like a depth
sensor's sampling), with Gaussian noise ``noise_m`` and a fraction ``dropout`` masked out.
Everything is a pure function of ``seed``. Use it for demos, tests and benchmarks; the ground
truth (``material_ids``, ``material_positions``) lets :func:`node_drift` score region
correspondence.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class SqueezeSequence(NamedTuple):
    """A point-cloud sequence and its ground truth (all float32 m, z up, box centred on x=y=0).

    Attributes:
      frames: [T, N, 3] observed points.
      masks: [T, N] bool, valid points.
      material_ids: [T, N] int32, which material point each observed point is (index into P).
      material_rest: [P, 3] material point positions at rest.
      material_positions: [T, P, 3] true positions of every material point at every frame.
      squeeze: [T] squeeze fraction s(t).
      dt: frame period (s).
    """

    frames: np.ndarray
    masks: np.ndarray
    material_ids: np.ndarray
    material_rest: np.ndarray
    material_positions: np.ndarray
    squeeze: np.ndarray
    dt: float


def box_surface(
    n: int, size_m=(0.07, 0.07, 0.04), seed: int = 0, faces: str = "top+sides"
) -> np.ndarray:
    """``n`` points uniform (by area) on a box's top face and four sides (``faces="all"`` adds the
    bottom).
    """
    lx, ly, lz = size_m
    rng = np.random.default_rng(seed)
    # (area, fixed axis, fixed value); the box spans x, y in [-L/2, L/2], z in [0, lz]
    spec = [
        (lx * ly, 2, lz),
        (ly * lz, 0, lx / 2),
        (ly * lz, 0, -lx / 2),
        (lx * lz, 1, ly / 2),
        (lx * lz, 1, -ly / 2),
    ]
    if faces == "all":
        spec.append((lx * ly, 2, 0.0))
    areas = np.array([a for a, _, _ in spec])
    face = rng.choice(len(spec), size=n, p=areas / areas.sum())
    pts = np.column_stack(
        [rng.uniform(-lx / 2, lx / 2, n), rng.uniform(-ly / 2, ly / 2, n), rng.uniform(0.0, lz, n)]
    )
    for f, (_, axis, value) in enumerate(spec):
        pts[face == f, axis] = value
    return pts.astype(np.float32)


def squeeze_profile(frames: int, squeeze: float) -> np.ndarray:
    """s(t): smoothstep up over 40 % of the frames, hold 20 %, smoothstep down."""
    u = np.linspace(0.0, 1.0, frames)
    up = np.clip(u / 0.4, 0, 1)
    down = np.clip((1.0 - u) / 0.4, 0, 1)
    ramp = np.minimum(up, down)
    return (squeeze * ramp * ramp * (3 - 2 * ramp)).astype(np.float32)


def deform(rest: np.ndarray, s: float, size_m=(0.07, 0.07, 0.04)) -> np.ndarray:
    """The squeeze map of the module docstring applied to rest positions ``[P, 3]``."""
    lx = size_m[0]
    bulge = 1.0 - (2.0 * rest[:, 0] / lx) ** 2
    out = np.empty_like(rest)
    out[:, 0] = rest[:, 0] * (1.0 - s)
    out[:, 1] = rest[:, 1] * (1.0 + 0.5 * s * bulge)
    out[:, 2] = rest[:, 2] * (1.0 + 0.5 * s * bulge)
    return out


def squeezed_cuboid(
    frames: int = 60,
    n_points: int = 2000,
    seed: int = 0,
    *,
    size_m=(0.07, 0.07, 0.04),
    squeeze: float = 0.3,
    noise_m: float = 0.0005,
    dropout: float = 0.05,
    material_points: int | None = None,
    dt: float = 1.0 / 30.0,
) -> SqueezeSequence:
    """The squeezed small-sponge-like sequence (see the module docstring) as a
    :class:`SqueezeSequence`.

    ``frames`` T, ``n_points`` N observed per frame, ``material_points`` P (default 2 N).
    """
    if frames < 1 or n_points < 2:
        raise ValueError(
            f"squeezed_cuboid needs frames >= 1 and n_points >= 2, got {frames}, {n_points}"
        )
    if not 0 <= squeeze < 1 or not 0 <= dropout < 1 or noise_m < 0:
        raise ValueError("squeeze and dropout must be in [0, 1) and noise_m >= 0")
    p = material_points or 2 * n_points
    if p < n_points:
        raise ValueError(f"material_points ({p}) must be >= n_points ({n_points})")
    rng = np.random.default_rng(seed)
    rest = box_surface(p, size_m, seed=int(rng.integers(2**31)))
    s = squeeze_profile(frames, squeeze)
    material = np.stack([deform(rest, st, size_m) for st in s]).astype(np.float32)
    ids = np.stack([rng.choice(p, size=n_points, replace=False) for _ in range(frames)]).astype(
        np.int32
    )
    obs = np.take_along_axis(material, ids[:, :, None].astype(np.int64), axis=1)
    obs = obs + rng.normal(0.0, noise_m, size=obs.shape)
    masks = rng.uniform(size=(frames, n_points)) >= dropout
    masks[:, :2] = True  # every frame keeps at least two points
    return SqueezeSequence(obs.astype(np.float32), masks, ids, rest, material, s, float(dt))


def node_drift(
    positions: np.ndarray, node_mask: np.ndarray, material_positions: np.ndarray
) -> np.ndarray:
    """[T, M] how far each node has drifted from the material it sat on in frame 0 (m; NaN
    off-mask).

    Each node is anchored at frame 0 to its nearest material point plus the offset between them;
    the drift at frame t is the distance between the node and that anchor carried by the true
    motion. A tracker with perfect region correspondence has zero drift.
    """
    positions = np.asarray(positions, np.float64)
    node_mask = np.asarray(node_mask, bool)
    material = np.asarray(material_positions, np.float64)
    d = np.linalg.norm(positions[0][:, None, :] - material[0][None, :, :], axis=-1)
    anchor = np.argmin(d, axis=1)
    offset = positions[0] - material[0][anchor]
    target = material[:, anchor, :] + offset[None]
    drift = np.linalg.norm(positions - target, axis=-1)
    return np.where(node_mask & node_mask[0][None], drift, np.nan)

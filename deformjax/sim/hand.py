"""A simplified Barrett BH8-280: three fingers, four motors, coupled distal links, trajectories.

Layout: geometry constants (:class:`HandGeometry`), forward kinematics (:func:`finger_boxes`:
``jax.numpy`` on JAX arrays, so the solver evaluates it per substep inside ``lax.scan``; plain
NumPy on NumPy arrays), marker poses (:func:`marker_poses`), and the trajectory generator of
thesis Section 3.2.2 (:func:`make_trajectory`).

The hand (world frame: palm centre on the palm surface, z up)
------------------------------------------------------------
* Palm: a flat disc of radius 0.09 m, the object rests on it (contact treated as the plane z=0).
* Fingers 1, 2, 3 have their flexion ("base") joints on a circle of radius 0.075 m at the palm
  surface (the knuckles sit at the palm's rim). Finger 3 sits at azimuth 180 deg and is fixed;
  fingers 1 and 2 sit side by side at azimuth +-12 deg (y = +-0.0156 m, 7 mm apart) and, as on
  the BH8-280, close in parallel vertical planes straight toward finger 3 (along -x) at zero
  spread; the spread motor turns their closing planes symmetrically about their knuckles by
  +-spread * 4/45 (at most 4 deg, so the two fingertips never touch). Each flexion axis is
  horizontal and perpendicular to the finger's closing direction. Why parallel: fingers closing
  radially from +-36 deg met a box's corners and pressed them down (12-15 % width loss); facing
  the flat side, fingers 1-2 and 3 squeeze the same lattice rows from both sides.
* Each finger is two rigid boxes: inner link 0.045 m, outer link 0.045 m, both 0.024 m wide
  and 0.021 m thick (links shorter than the BH8-280's ~0.070/0.056 m, so that the fingertips meet
  the side of a 3-4 cm tall object on the palm instead of closing over its top and hiding it).
  The outer (distal) joint is driven through a fixed coupling, theta_distal = 110 deg +
  theta_base / 3 (the BH8's one-motor-per-finger linkage ratio, without its breakaway).
  Why these numbers: the squeeze depth is limited by the fingertip meeting the palm. With a
  0.035 m inner link, a 100 deg coupling offset and 0.018 m thick links the pads pressed the
  sponge's upper edge at a slant and the small sponge lost ~18 % of its width; the longer inner
  link with the more downward distal link (and slightly thicker pads) presses the side and the
  sponges lose 25-30 % (ball 23-28 %) and still return to rest (``tests/test_sim.py``). Pulling
  the knuckles inward instead made the pads press the sponge's top (permanent set), and raising
  them lost reach. With this coupling the fingertips meet the palm 2.5-3.5 mm into the low
  towel and toy (3 cm tall), so objects lower than ``LOW_OBJECT_M`` get their own closing path
  (:func:`geometry_for`, ``LOW_PATH_DEG``): the distal angle follows a piecewise-linear path in
  the base angle, so the fingers come down to the object's mid-height and then close sideways
  over the palm, the fingertips pressing the object's side (towel and toy lose 22-33 % of their
  width; the distal links stay above the palm).
* The marker (ArUco 5x5, 1.8 cm) sits on the back (outer) face of the distal link, 0.0225 m from
  the distal joint, on a 0.022 m white patch: it faces the overhead camera once the finger is
  closed and is seen edge-on when the finger is open, as in thesis Figure 4.5.

Four motors, in order: ``[spread, base_1, base_2, base_3]`` (radians); base 0 = inner link upright,
positive = closing (toward finger 3 for fingers 1 and 2, toward +x for finger 3).

Trajectories (thesis Section 3.2.2): a seeded random final configuration with the base joints in
(-90, 90) deg and the spread in (-45, 45) deg, mapped onto this hand: the spread to the
closing-plane turn above, each base value to how deep that finger goes into the object's rest shape
(from ``depth_min_frac`` to ``depth_max_frac`` of the object's half-extent along the finger, capped
at 0.035 m; for low objects ``low_depth_min_frac`` to ``low_depth_max_frac``: pressed at
mid-height, their whole cross-section gives way), which is solved for the base angle along the
finger's closing path, over the angles that keep the distal links ``palm_clearance_m`` above the
palm; where that depth is out of reach (the fingertip would meet the palm first: about 1.4-1.6 cm
for the sponges, 2 cm for the ball) the finger closes to its deepest reachable angle. Then a
50-point linear interpolation
from the open rest pose, holding each point for a dwell, a hold at the final configuration, the
same path back (release), and rest.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from deformjax.sim.objects import ObjectSpec, rest_sdf

N_FINGERS = 3
N_MOTORS = 4


@dataclass(frozen=True)
class HandGeometry:
    """Dimensions of the simplified BH8-280 (metres, radians). See the module docstring."""

    palm_radius_m: float = 0.09
    knuckle_radius_m: float = 0.075
    knuckle_height_m: float = 0.0
    inner_length_m: float = 0.045
    outer_length_m: float = 0.045
    link_width_m: float = 0.024
    link_thickness_m: float = 0.021
    coupling_offset_rad: float = float(np.radians(110.0))
    coupling_ratio: float = 1.0 / 3.0
    # A closing path other than the linear coupling: the distal link's angle from the vertical
    # (rad) at base angles (rad), linearly interpolated, both increasing from the rest pose;
    # None = theta_distal = offset + ratio x theta_base (see geometry_for).
    distal_path: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    finger_azimuth_rad: tuple[float, float, float] = (  # where the knuckles sit
        float(np.radians(12.0)),
        float(np.radians(-12.0)),
        float(np.radians(180.0)),
    )
    closing_azimuth_rad: tuple[float, float, float] = (  # which way each finger closes
        0.0,
        0.0,
        float(np.radians(180.0)),
    )
    spread_scale: float = 4.0 / 45.0  # thesis spread (-45, 45) deg -> closing turn (-4, 4) deg
    marker_offset_m: float = 0.0225  # marker centre from the distal joint, along the link
    marker_side_m: float = 0.018
    marker_patch_m: float = 0.022
    rest_base_rad: float = float(np.radians(-45.0))  # open rest pose (no contact)
    max_base_rad: float = float(np.radians(135.0))


HAND = HandGeometry()
LOW_OBJECT_M = 0.035  # objects lower than this get the low closing path (geometry_for)
# The low closing path (geometry_for): base angle (deg) -> the distal link's angle from the
# vertical (deg). Open at rest as the BH8 coupling; coming down until the fingertip is at mid-
# height of a 3 cm object (8 deg); then, the distal link slanting down-inward, the tip moves
# inward at that height (the two-link inverse kinematics of a tip at 15 mm, 40 to 64 mm from the
# knuckle, gives 131 deg at base 8 deg and 120 deg at 34 deg), and on at that slope.
LOW_PATH_DEG = ((-45.0, 0.0, 8.0, 34.0, 135.0), (50.0, 100.0, 131.0, 120.0, 77.0))


def geometry_for(spec: ObjectSpec, geom: HandGeometry = HAND) -> HandGeometry:
    """The hand that squeezes ``spec``: ``geom`` itself for objects at least ``LOW_OBJECT_M``
    tall; for lower ones (towel, toy) the low closing path ``LOW_PATH_DEG``: the fingers come
    down to the object's mid-height, then close sideways over the palm, the fingertips pressing
    the object's side.

    Departure: a BH8-280 has one coupling (a distal link closes with its inner link; with its
    breakaway clutch, on past a blocked inner link). Position-controlled here, the low path
    stands for a grasp that sets the distal joints apart: with the BH8 coupling the fingertips
    of this shorter-linked hand meet the palm 2.5-3.5 mm into a 3 cm tall object.
    """
    if spec.size_m[2] >= LOW_OBJECT_M:
        return geom
    base, distal = (tuple(float(np.radians(v)) for v in row) for row in LOW_PATH_DEG)
    return dataclasses.replace(geom, distal_path=(base, distal))


def _xp(a):
    """NumPy for NumPy input (no per-shape op compilation on the host), jax.numpy otherwise."""
    return np if isinstance(a, (np.ndarray, float, int, list, tuple)) else jnp


def finger_azimuths(spread, geom: HandGeometry = HAND):
    """Closing azimuths [..., 3] of fingers 1, 2, 3 for spread motor angles [...] (radians).

    A finger at closing azimuth ``a`` moves its links in the vertical plane through its knuckle
    along ``-(cos a, sin a, 0)``. Fingers 1 and 2 close parallel to the x axis (azimuth 0, toward
    finger 3) at zero spread and turn by +-``spread_scale * spread`` about their knuckles; finger 3
    (azimuth 180 deg) is fixed.
    """
    xp = _xp(spread)
    spread = xp.asarray(spread)
    off = geom.spread_scale * spread
    a = geom.closing_azimuth_rad
    return xp.stack([a[0] + off, a[1] - off, xp.full_like(off, a[2])], axis=-1)


def knuckle_positions(geom: HandGeometry = HAND) -> np.ndarray:
    """Flexion-joint (knuckle) centres [3, 3] in the world frame (m): on the knuckle circle at
    ``finger_azimuth_rad``, ``knuckle_height_m`` above the palm surface."""
    a = np.asarray(geom.finger_azimuth_rad)
    r = geom.knuckle_radius_m
    return np.stack([r * np.cos(a), r * np.sin(a), np.full(3, geom.knuckle_height_m)], -1).astype(
        np.float32
    )


def finger_boxes(joints, geom: HandGeometry = HAND):
    """Oriented boxes of the six links for motor angles ``joints [..., 4]``.

    Returns ``(centres [..., 3, 2, 3], rotations [..., 3, 2, 3, 3], half_sizes [2, 3])``: finger,
    link (0 inner, 1 outer). Rotation columns are the link's local axes in the world frame:
    column 0 = width axis (tangent), column 1 = along the link (base to tip), column 2 = the
    link's outer normal (its back, where the marker is). ``half_sizes`` are (width/2, length/2,
    thickness/2) per link.
    """
    xp = _xp(joints)
    joints = xp.asarray(joints, xp.float32)
    az = finger_azimuths(joints[..., 0], geom)  # [..., 3]
    base = joints[..., 1:4]  # [..., 3]
    if geom.distal_path is None:
        distal = base + geom.coupling_offset_rad + geom.coupling_ratio * base
    else:
        knots, values = (xp.asarray(v, xp.float32) for v in geom.distal_path)
        distal = xp.interp(base, knots, values)
    inward = xp.stack([-xp.cos(az), -xp.sin(az), xp.zeros_like(az)], -1)  # [...,3,3]
    up = xp.broadcast_to(xp.asarray([0.0, 0.0, 1.0], xp.float32), inward.shape)
    tangent = xp.cross(up, inward)  # width axis
    knuckle = xp.broadcast_to(xp.asarray(knuckle_positions(geom)), inward.shape)

    def link_frame(angle):
        along = inward * xp.sin(angle)[..., None] + up * xp.cos(angle)[..., None]
        outer = -inward * xp.cos(angle)[..., None] + up * xp.sin(angle)[..., None]
        return along, outer

    along1, outer1 = link_frame(base)
    along2, outer2 = link_frame(distal)
    elbow = knuckle + along1 * geom.inner_length_m
    c1 = knuckle + along1 * (geom.inner_length_m / 2)
    c2 = elbow + along2 * (geom.outer_length_m / 2)
    r1 = xp.stack([tangent, along1, outer1], axis=-1)
    r2 = xp.stack([tangent, along2, outer2], axis=-1)
    centres = xp.stack([c1, c2], axis=-2)
    rots = xp.stack([r1, r2], axis=-3)
    half = xp.asarray(
        [
            [geom.link_width_m / 2, geom.inner_length_m / 2, geom.link_thickness_m / 2],
            [geom.link_width_m / 2, geom.outer_length_m / 2, geom.link_thickness_m / 2],
        ],
        xp.float32,
    )
    return centres, rots, half


def marker_poses_world(joints, geom: HandGeometry = HAND):
    """Marker centres [..., 3, 3] and frames [..., 3, 3, 3] (columns x, y, z) in the world frame.

    The marker frame is OpenCV's: x right, y up (along the distal link toward the tip), z out of
    the marker (the link's outer normal), centred on the back face of the distal link.
    """
    centres, rots, half = finger_boxes(joints, geom)
    c2, r2 = centres[..., 1, :], rots[..., 1, :, :]
    along, outer = r2[..., 1], r2[..., 2]
    centre = (
        c2
        + along * (geom.marker_offset_m - geom.outer_length_m / 2)
        + outer * (geom.link_thickness_m / 2)
    )
    y = along
    z = outer
    xp = _xp(centre)
    x = xp.cross(y, z)
    return centre, xp.stack([x, y, z], axis=-1)


# --------------------------------------------------------------------------- trajectories
def _finger_surface_samples(geom: HandGeometry, n: int = 7) -> np.ndarray:
    """Points [S, 3] on the inner face and tip face of a link box, in its local unit frame."""
    a = np.linspace(-1, 1, n)
    w, l = np.meshgrid(a, a, indexing="ij")
    inner = np.stack([w.ravel(), l.ravel(), -np.ones(w.size)], -1)
    w2, t2 = np.meshgrid(a, a, indexing="ij")
    tip = np.stack([w2.ravel(), np.ones(w2.size), t2.ravel()], -1)
    return np.concatenate([inner, tip])


def finger_penetration(
    spec: ObjectSpec, joints: np.ndarray, geom: HandGeometry = HAND
) -> np.ndarray:
    """How deep [..., 3] (m, >= 0) each finger's links reach into the object's rest shape."""
    centres, rots, half = (np.asarray(v) for v in finger_boxes(joints, geom))
    s = _finger_surface_samples(geom)  # [S, 3]
    local = s[None, :, :] * half[:, None, :]  # [2, S, 3]
    pts = centres[..., None, :] + np.einsum("...lij,lsj->...lsi", rots, local)
    return np.maximum(-rest_sdf(spec, pts).min(axis=(-1, -2)), 0.0)


def _half_extent_along(spec: ObjectSpec, azimuth: float) -> float:
    hx, hy = spec.size_m[0] / 2, spec.size_m[1] / 2
    c, s = abs(np.cos(azimuth)), abs(np.sin(azimuth))
    if spec.shape == "box":
        return float(min(hx / max(c, 1e-9), hy / max(s, 1e-9)))
    return float(1.0 / np.sqrt((c / hx) ** 2 + (s / hy) ** 2))


def _above_palm_count(bases: np.ndarray, spread: float, geom: HandGeometry, clearance_m: float):
    """How many of the increasing base angles ``bases``, from the first on, keep every finger's
    distal link (all eight box corners) at least ``clearance_m`` above the palm plane."""
    joints = np.zeros((bases.size, N_MOTORS))
    joints[:, 0] = spread
    joints[:, 1:] = bases[:, None]
    centres, rots, half = finger_boxes(joints, geom)
    unit = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    corners = centres[:, :, 1, None, :] + np.einsum("kj,nfij->nfki", unit * half[1], rots[:, :, 1])
    low = corners[..., 2].min(axis=(-1, -2))  # [N]
    bad = np.nonzero(low < clearance_m)[0]
    return int(bad[0]) if bad.size else bases.size


@dataclass(frozen=True)
class TrajectoryConfig:
    """Section 3.2.2 trajectory settings. Phases are fractions of the trajectory's frames."""

    n_points: int = 50
    dwell_frac: float = 0.5  # part of each point's time spent holding it
    rest_frac: float = 0.04
    close_frac: float = 0.55
    hold_frac: float = 0.08
    release_frac: float = 0.20  # the rest of the frames: open, recovering
    depth_min_frac: float = 0.50  # shallowest squeeze, fraction of the half-extent
    depth_max_frac: float = 0.80  # deepest squeeze
    palm_clearance_m: float = 0.5e-3  # the distal links stay this far above the palm
    # Low objects (geometry_for): pressed from the side at mid-height, the whole cross-section
    # gives way, so a shallower push squeezes as much as the deep one into a sponge.
    low_depth_min_frac: float = 0.28
    low_depth_max_frac: float = 0.40


def final_configuration(
    spec: ObjectSpec,
    seed: int,
    geom: HandGeometry = HAND,
    cfg: TrajectoryConfig = TrajectoryConfig(),
) -> tuple[np.ndarray, np.ndarray]:
    """Seeded final motor angles [4] and the thesis-range sample [4] (degrees) it came from."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 3_2_2]))
    thesis_deg = np.concatenate([rng.uniform(-45, 45, 1), rng.uniform(-90, 90, 3)])
    spread = np.radians(thesis_deg[0])
    az = np.asarray(finger_azimuths(spread, geom))
    bases = np.linspace(geom.rest_base_rad, geom.max_base_rad, 321)
    bases = bases[: _above_palm_count(bases, spread, geom, cfg.palm_clearance_m)]
    final = np.zeros(N_MOTORS)
    final[0] = spread
    for f in range(N_FINGERS):
        frac = (thesis_deg[1 + f] + 90) / 180
        # Deep pushes along a long side are capped at the short sides' scale (0.035 m).
        lo, hi = cfg.depth_min_frac, cfg.depth_max_frac
        if spec.size_m[2] < LOW_OBJECT_M:
            lo, hi = cfg.low_depth_min_frac, cfg.low_depth_max_frac
        target = min(_half_extent_along(spec, az[f]), 0.035) * (lo + frac * (hi - lo))
        joints = np.zeros((bases.size, N_MOTORS))
        joints[:, 0] = spread
        joints[:, 1 + f] = bases
        depth = finger_penetration(spec, joints, geom)[:, f]
        reach = np.nonzero(depth >= target)[0]
        # Out of reach (a low object seen end-on): go as deep as the path allows.
        final[1 + f] = bases[reach[0]] if reach.size else bases[int(np.argmax(depth))]
    return final, thesis_deg


def make_trajectory(
    spec: ObjectSpec,
    seed: int,
    frames: int,
    geom: HandGeometry = HAND,
    cfg: TrajectoryConfig = TrajectoryConfig(),
) -> np.ndarray:
    """Motor angles [frames, 4] (radians), thesis Section 3.2.2 (see module docstring).

    50 waypoints linearly interpolated from the rest pose to the seeded final configuration;
    within each waypoint's slot the hand moves for ``1 - dwell_frac`` of the time and holds for
    the rest (the quasistatic pauses). Release runs the same waypoints backwards.
    """
    if frames < 10:
        raise ValueError(f"frames={frames} is too short for a squeeze-and-release; use >= 10")
    final, _ = final_configuration(spec, seed, geom, cfg)
    rest = np.array([0.0, geom.rest_base_rad, geom.rest_base_rad, geom.rest_base_rad])
    rest[0] = final[0]  # spread is set while open (no contact), as the BH8 would
    # The open rest after release lasts at least 20 frames (2/3 s) when the trajectory allows,
    # so short trajectories still show the recovery; the other phases share the remaining frames.
    after_frac = 1.0 - cfg.rest_frac - cfg.close_frac - cfg.hold_frac - cfg.release_frac
    n_after = max(int(round(after_frac * frames)), min(20, frames // 3))
    left = frames - n_after
    scale = left / (frames * (1.0 - after_frac))
    n_rest = max(1, int(round(cfg.rest_frac * frames * scale)))
    n_hold = max(1, int(round(cfg.hold_frac * frames * scale)))
    n_release = max(2, int(round(cfg.release_frac * frames * scale)))
    n_close = left - n_rest - n_hold - n_release

    def stepped(n: int) -> np.ndarray:
        # progress s in [0,1] over n frames: per waypoint slot, move then dwell.
        t = (np.arange(n) + 1) / n * cfg.n_points  # waypoint time
        k = np.floor(t - 1e-9)
        frac = np.clip((t - k) / max(1e-6, 1 - cfg.dwell_frac), 0, 1)
        return np.clip((k + frac) / cfg.n_points, 0, 1)

    s = np.concatenate(
        [
            np.zeros(n_rest),
            stepped(n_close),
            np.ones(n_hold),
            1 - stepped(n_release),
            np.zeros(n_after),
        ]
    )
    return (rest[None] + s[:, None] * (final - rest)[None]).astype(np.float32)

"""The synthetic manipulation world: ``simulate`` and ``stream`` (the public entry points).

A trajectory is: seed -> hand motor trajectory (:mod:`~deformjax.sim.hand`, thesis Section
3.2.2) -> soft-body particles (:mod:`~deformjax.sim.softbody`, one jitted ``lax.scan`` per chunk)
-> RGB-D frames + ground truth (:mod:`~deformjax.sim.render`, one jitted ``lax.map`` per chunk).
:func:`stream` yields :class:`Trajectory` chunks of ``chunk`` frames, so 800 frames never sit in
memory at once; :func:`simulate` concatenates them. Same seed, same trajectory (every random
draw is keyed by the seed and the frame index).

Everything a :class:`Trajectory` holds is in the OpenCV camera frame (metres) unless its name
says ``world``. Before frame 0 the object settles on the palm with the hand open (``SETTLE_FRAMES``
rounded up to whole chunks), so frame 0 is at rest. Same seed and same ``chunk``: bit-identical
trajectory (a different chunk changes the settling length by < 1 chunk, i.e. by float noise).
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass, field, fields
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from deformjax.geometry import rotation_to_quaternion
from deformjax.sim import hand as hand_mod
from deformjax.sim import render as render_mod
from deformjax.sim import softbody
from deformjax.sim.camera import CAMERA, DEPTH_SCALE_M
from deformjax.sim.markers import MARKER_IDS, MARKER_SIDE_M
from deformjax.sim.objects import OBJECTS, ObjectSpec, get_spec, rest_positions
from deformjax.sim.texture import surface_material

DT_S = 1.0 / 30.0
SUBSTEPS = 10
SETTLE_FRAMES = 45
N_CLOUD = 4096


@dataclass
class Trajectory:
    """One trajectory (or a chunk of one). Shapes with T frames, P particles, N cloud slots.

    rgb [T, 480, 640, 3] uint8 and depth [T, 480, 640] uint16 (``depth_scale`` m per unit, 0 =
    missing) are ``None`` when rendering was off or the file stored no images. ``intrinsics``
    [3, 3]; ``dt`` (s); ``particles`` [T, P, 3] material particles (same ids over time);
    ``object_mask`` [T, 480, 640] bool, visible object pixels only; ``fingertips`` [T, 3, 7]
    marker poses (centre, quaternion w, x, y, z of OpenCV's marker frame); ``contact`` [T, 3];
    ``joints`` [T, 4] motor angles (spread, base 1-3; rad); ``cloud`` [T, N, 3] visible-surface
    ground-truth points + ``cloud_mask`` [T, N]; ``frame_ids`` [T]; ``meta``: scene facts a
    perception stage needs (see :func:`scene_metadata`).
    """

    object_name: str
    seed: int
    dt: float
    depth_scale: float
    intrinsics: np.ndarray
    particles: np.ndarray
    fingertips: np.ndarray
    contact: np.ndarray
    joints: np.ndarray
    frame_ids: np.ndarray
    cloud: np.ndarray | None = None
    cloud_mask: np.ndarray | None = None
    object_mask: np.ndarray | None = None
    rgb: np.ndarray | None = None
    depth: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.particles.shape[0])

    @property
    def points(self) -> np.ndarray | None:
        """Alias of ``cloud`` (the visible-surface ground-truth points)."""
        return self.cloud

    @property
    def depth_m(self) -> np.ndarray | None:
        """Depth in metres (float32, NaN where missing)."""
        if self.depth is None:
            return None
        d = self.depth.astype(np.float32) * self.depth_scale
        return np.where(self.depth > 0, d, np.nan)


def concatenate(chunks: list[Trajectory]) -> Trajectory:
    """Join chunks (in order) into one :class:`Trajectory` (a single chunk is returned as is,
    not copied: its rendered frames are most of its memory)."""
    if len(chunks) == 1:
        return chunks[0]
    first = chunks[0]
    out = {}
    for f in fields(Trajectory):
        v = getattr(first, f.name)
        if isinstance(v, np.ndarray) and f.name != "intrinsics":
            out[f.name] = np.concatenate([getattr(c, f.name) for c in chunks])
        else:
            out[f.name] = v
    return Trajectory(**out)


def fingertip_poses(joints: np.ndarray, hand: hand_mod.HandGeometry = hand_mod.HAND) -> np.ndarray:
    """Marker poses [T, 3, 7] (camera frame: centre m, quaternion w, x, y, z) for joints [T, 4]
    of the hand ``hand``."""
    centre_w, frame_w = (
        np.asarray(a, np.float64) for a in hand_mod.marker_poses_world(joints, hand)
    )
    flip = np.diag([1.0, -1.0, -1.0])
    centre = (centre_w - CAMERA.position_world) @ flip
    frame = np.einsum("ij,...jk->...ik", flip, frame_w)
    return np.concatenate([centre, rotation_to_quaternion(frame)], -1).astype(np.float32)


def scene_metadata(object_name: str) -> dict:
    """What a perception stage needs without guessing (plain Python/NumPy values).

    object_rgb / object_hsv (OpenCV HSV: H 0-179, S, V 0-255) of the object color (the base its
    texture modulates in brightness);
    depth_range_m (near, far): a depth crop that keeps the object and drops the palm (3 mm above
    it) and the table; box_cam_m: [2, 3] camera-frame box (min, max corner) the object stays
    in; palm_depth_m; marker facts; camera pose (world -> camera rotation and camera position);
    hand_coupling: the distal-joint coupling of the hand that squeezes this object
    (:func:`deformjax.sim.hand.geometry_for`: a closing path's knots, or offset and ratio).
    """
    import cv2

    spec = get_spec(object_name)
    rgb = np.array(spec.color_rgb, np.uint8)
    hsv = cv2.cvtColor(rgb[None, None], cv2.COLOR_RGB2HSV)[0, 0]
    palm = CAMERA.height_m
    top = spec.size_m[2]
    half_xy = np.array(spec.size_m[:2]) / 2 + 0.02
    lo_w = np.array([-half_xy[0], -half_xy[1], 0.003])
    hi_w = np.array([half_xy[0], half_xy[1], top + 0.02])
    corners = np.stack([lo_w, hi_w])
    cam = (corners - CAMERA.position_world) * np.array([1.0, -1.0, -1.0])
    return {
        "object_name": object_name,
        "object_rgb": rgb.tolist(),
        "object_hsv": hsv.astype(int).tolist(),
        "depth_range_m": (float(palm - top - 0.03), float(palm - 0.003)),
        "box_cam_m": np.stack([cam.min(0), cam.max(0)]).tolist(),
        "palm_depth_m": float(palm),
        "marker_ids": list(MARKER_IDS),
        "marker_side_m": MARKER_SIDE_M,
        "marker_dictionary": "DICT_5X5_50",
        "camera_rotation_world_to_camera": CAMERA.rotation_world_to_camera.tolist(),
        "camera_position_world_m": CAMERA.position_world.tolist(),
        "hand_coupling": _coupling(hand_mod.geometry_for(spec)),
        "n_particles": int(np.prod(spec.lattice)),
        "lattice": list(spec.lattice),
    }


def _coupling(geom: hand_mod.HandGeometry) -> dict:
    """The distal-joint coupling as plain values: the closing path's knots (base angles and
    distal angles, rad) where it has one, else the linear coupling's offset and ratio."""
    if geom.distal_path is not None:
        return {"distal_path_rad": [list(geom.distal_path[0]), list(geom.distal_path[1])]}
    return {"offset_rad": geom.coupling_offset_rad, "ratio": geom.coupling_ratio}


def _uses_volume(spec) -> bool:
    return spec.material.volume_compliance is not None


class ObjectData(NamedTuple):
    """Everything static about one object's world: its spec, solver data, render scene, raster
    tile (px), textured-shading window (width, height px) and the hand that squeezes it."""

    spec: ObjectSpec
    params: softbody.SolverParams
    scene: render_mod.Scene
    tile: int
    window: tuple[int, int]
    hand: hand_mod.HandGeometry


@functools.cache
def object_data(object_name: str) -> ObjectData:
    """The :class:`ObjectData` of ``object_name`` (built once per process)."""
    spec = get_spec(object_name)
    params = softbody.make_params(spec)
    # The rendered surface: the lattice's faces less the bottom one (it lies on the palm and is
    # never seen from above), with the object's texture.
    material = surface_material(spec)
    scene = render_mod.make_scene(material, spec.color_rgb, spec.flying_pixel_rate)
    rest = rest_positions(spec).reshape(-1, 3)
    tile = render_mod.tile_size(rest, material.triangles)
    window = render_mod.shade_window(rest)
    return ObjectData(spec, params, scene, tile, window, hand_mod.geometry_for(spec))


@functools.lru_cache(maxsize=8)
def _settled(object_name: str, rest_joints: tuple, chunk: int) -> softbody.SoftBodyState:
    """The object after settling on the palm with the hand open: ``SETTLE_FRAMES`` rounded up to
    whole chunks, so settling reuses the chunk's compiled solver (one compilation per object)."""
    data = object_data(object_name)
    spec, params = data.spec, data.params
    state = softbody.initial_state(params)
    j = jnp.asarray(rest_joints, jnp.float32)
    for _ in range(-(-SETTLE_FRAMES // chunk)):
        state, _, _ = softbody.simulate_frames(
            state,
            jnp.tile(j, (chunk, 1)),
            j,
            params,
            spec.lattice,
            SUBSTEPS,
            DT_S,
            _uses_volume(spec),
            hand=data.hand,
        )
    return state


def _check(object_name: str, frames: int, chunk: int) -> None:
    if object_name not in OBJECTS:
        raise ValueError(
            f"object_name={object_name!r} is not a known object; choose one of {', '.join(OBJECTS)}"
        )
    if int(frames) < 10:
        raise ValueError(f"frames={frames}: a squeeze-and-release needs at least 10 frames")
    if int(chunk) < 1:
        raise ValueError(f"chunk={chunk} must be >= 1 frame")


def stream(
    object_name: str,
    seed: int = 0,
    frames: int = 800,
    chunk: int = 40,
    render: bool = True,
    noise: bool = True,
    n_cloud: int = N_CLOUD,
    shading: str = "textured",
) -> Iterator[Trajectory]:
    """Yield the trajectory as :class:`Trajectory` chunks of ``chunk`` frames (the last may be
    shorter).

    ``render=False`` skips images, masks and clouds (physics and poses only). ``noise=False``
    renders the noise-free sensor (for tests and for reference depth). ``shading``: "textured"
    (the object's material texture, smooth Lambert + specular lighting) or "flat" (its uniform
    colour, one shade per triangle: the untextured reference; see
    :func:`deformjax.sim.render.render_frame`).
    """
    _check(object_name, frames, chunk)
    if shading not in render_mod.SHADINGS:
        raise ValueError(f"shading={shading!r}; choose one of {', '.join(render_mod.SHADINGS)}")
    data = object_data(object_name)
    spec, params, scene = data.spec, data.params, data.scene
    joints = hand_mod.make_trajectory(spec, seed, frames, data.hand)
    state = _settled(object_name, tuple(float(v) for v in joints[0]), int(chunk))
    key = jax.random.key(np.uint32(seed))
    tips = fingertip_poses(joints, data.hand)
    meta = scene_metadata(object_name)
    flip = np.array([1.0, -1.0, -1.0], np.float32)
    prev = jnp.asarray(joints[0])
    for start in range(0, frames, chunk):
        n = min(chunk, frames - start)
        j = joints[start : start + n]
        j_pad = np.concatenate([j, np.repeat(j[-1:], chunk - n, 0)]) if n < chunk else j
        j_pad = jnp.asarray(j_pad)
        new_state, pos, contact = softbody.simulate_frames(
            state,
            j_pad,
            prev,
            params,
            spec.lattice,
            SUBSTEPS,
            DT_S,
            _uses_volume(spec),
            hand=data.hand,
        )
        if n < chunk:  # re-run the real frames only, so the padded tail never advances the state
            new_state = None
        pos_np = np.asarray(pos)[:n]
        out = dict(
            object_name=object_name,
            seed=int(seed),
            dt=DT_S,
            depth_scale=DEPTH_SCALE_M,
            intrinsics=CAMERA.intrinsics.copy(),
            particles=((pos_np - CAMERA.position_world.astype(np.float32)) * flip).astype(
                np.float32
            ),
            fingertips=tips[start : start + n],
            contact=np.asarray(contact)[:n],
            joints=j.astype(np.float32),
            frame_ids=np.arange(start, start + n),
            meta=meta,
        )
        if render:
            keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(start, start + chunk))
            fr = render_mod.render_frames(
                pos,
                j_pad,
                keys,
                scene,
                noise,
                data.tile,
                shading,
                window=data.window,
                hand=data.hand,
            )
            surface = np.asarray(fr.surface_depth)[:n]
            clouds = [
                render_mod.visible_cloud(
                    surface[i], n_cloud, np.random.default_rng([int(seed), start + i, 7])
                )
                for i in range(n)
            ]
            out.update(
                rgb=np.asarray(fr.rgb)[:n],
                depth=np.asarray(fr.depth)[:n],
                object_mask=np.asarray(fr.object_mask)[:n],
                cloud=np.stack([c[0] for c in clouds]),
                cloud_mask=np.stack([c[1] for c in clouds]),
            )
        yield Trajectory(**out)
        state = new_state if new_state is not None else state
        prev = j_pad[n - 1]


def simulate(
    object_name: str,
    seed: int = 0,
    frames: int = 800,
    render: bool = True,
    chunk: int = 40,
    noise: bool = True,
    n_cloud: int = N_CLOUD,
    shading: str = "textured",
) -> Trajectory:
    """Simulate (and render) one squeeze-and-release trajectory of ``object_name``.

    Returns a :class:`Trajectory` (see its docstring for fields and units). 800 rendered frames
    take ~1.8 GB; use :func:`stream` to process them chunk by chunk.
    """
    return concatenate(
        list(stream(object_name, seed, frames, chunk, render, noise, n_cloud, shading))
    )

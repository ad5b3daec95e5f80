"""Z-buffered RGB-D renderer: textured object mesh, finger boxes with ArUco markers, palm and
table, sensor noise.

Everything runs in one jitted function per frame (``render_frame``; ``render_frames`` maps it over
a chunk with ``lax.map``). The pieces:

* Object geometry: :func:`deformjax.sim.raster.rasterize`, a watertight, perspective-correct
  z-buffer of the lattice's surface mesh drawn in sub-tiles (its module says how).
* Object appearance (:func:`_shade_textured`, ``shading="textured"``): each pixel's
  perspective-correct barycentric weights in its winning triangle interpolate the corners' rest
  texture coordinates and smooth normals; the texture atlas (:mod:`deformjax.sim.texture`: pores,
  weave, print, mottle, each with a gloss) is sampled bilinearly, so a pixel's colour is that of
  the material point it shows and moves with it. Lighting: one white directional light
  ``LIGHT_CAM`` from the upper left, Lambert on the deformed surface's normals
  (``AMBIENT + DIFFUSE * max(n.l, 0)``) plus a Blinn-Phong highlight whose strength is the
  texel's gloss. Shaded inside a static window (:func:`shade_window`) that follows the object.
  ``shading="flat"`` is the untextured reference: the object's uniform colour, one Lambert shade
  per triangle.
* Fingers: :func:`deformjax.sim.fingers.composite_fingers`, six oriented boxes ray-cast in
  static windows, the ArUco marker patch textured on each distal link, z-buffered into the same
  packed [H, W, 4] frame as the object.
* Palm (dark disc, r = 0.09 m, at the palm plane) and table (0.11 m below the palm, a beige
  texture with slate-blue patches whose hues overlap the towel's a little): static, precomputed.
* Sensor model (SR305-like): color noise (sigma ``COLOR_NOISE_DN`` = 2.5 DN), depth noise
  sigma(z) = 0.4 mm + 3 mm * (z / 1 m)^2 (:func:`depth_noise_sigma_m`), quantisation to
  0.125 mm, missing pixels at depth edges (> 8 mm jumps; ``EDGE_MISSING_RATE`` of the non-flying
  ones), flying pixels at those edges (a per-object rate, highest for the towel), sparse
  dropouts (``DROPOUT_RATE``). The per-frame noise is a randomly shifted window of precomputed
  Gaussian and uniform banks.

Ground truth comes from the same pass, before noise: ``object_mask`` (object pixels that won the
z-buffer, so occluded pixels are not in it) and the noise-free object depth, from which
:func:`visible_cloud` takes the visible-surface cloud (mask pixels back-projected, randomly
subsampled to ``n_points``, padded + mask) in NumPy.

Departures from a production renderer: no shadows, one light, no anti-aliasing (the object's
silhouette is binary per pixel), no mip-mapping (see :mod:`deformjax.sim.texture`).
"""

from __future__ import annotations

import functools
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from deformjax.sim import hand as hand_mod
from deformjax.sim.camera import CAMERA, DEPTH_SCALE_M, LIGHT_CAM, Camera
from deformjax.sim.fingers import composite_fingers, window_sizes
from deformjax.sim.markers import marker_textures
from deformjax.sim.raster import TILE, rasterize, tile_size, to_camera, window_origin, zbuffer_bits
from deformjax.sim.texture import SurfaceMaterial

__all__ = [  # the renderer's API; the mesh raster and the fingers live in their own modules
    "LIGHT_CAM",
    "SHADINGS",
    "TILE",
    "Frame",
    "Scene",
    "background",
    "depth_noise_sigma_m",
    "make_scene",
    "rasterize",
    "render_frame",
    "render_frames",
    "shade_window",
    "shade_window_origin",
    "tile_size",
    "visible_cloud",
    "window_sizes",
    "zbuffer_bits",
]

TABLE_DROP_M = 0.11
PALM_RGB = np.array([72.0, 72.0, 78.0])
DEPTH_EDGE_M = 0.008
NOISE_PAD = 64
AMBIENT, DIFFUSE, SPECULAR = 0.35, 0.65, 0.6  # object lighting (white light, unit strength)
SHADINGS = ("textured", "flat")
# Sensor model (SR305-like): see the module docstring.
COLOR_NOISE_DN = 2.5
DEPTH_NOISE_M = (0.0004, 0.003)  # sigma(z) = a + b (z / 1 m)^2
EDGE_MISSING_RATE = 0.4  # of the non-flying depth-edge pixels
DROPOUT_RATE = 0.002


def depth_noise_sigma_m(depth_m):
    """The sensor's depth noise sigma (m) at depth ``depth_m`` (m): 0.4 mm + 3 mm (z / 1 m)^2."""
    return DEPTH_NOISE_M[0] + DEPTH_NOISE_M[1] * depth_m**2


class Scene(NamedTuple):
    """Static per-object render data. bg_depth [H, W] (m), bg_rgb [H, W, 3] (0-255),
    marker_tex [3, M, M] (1 = white), triangles [F, 3], object_rgb [3] (the flat colour),
    flying_rate [], the surface material (:mod:`deformjax.sim.texture`: corner_uv [F, 3, 2],
    tri_face [F], tri_group [F], atlas [K, Ht, Wt, 4], shininess []), and the noise banks: per
    frame the renderer takes a randomly shifted window of each (drawing fresh full-frame Gaussian
    noise on a CPU costs more than the whole render)."""

    bg_depth: jax.Array
    bg_rgb: jax.Array
    marker_tex: jax.Array
    triangles: jax.Array
    object_rgb: jax.Array
    flying_rate: jax.Array
    normal_bank: jax.Array  # [H + pad, W + pad, 4] standard normal (3 color channels, depth)
    uniform_bank: jax.Array  # [H + pad, W + pad, 4] uniform [0, 1)
    corner_uv: jax.Array
    tri_face: jax.Array
    tri_group: jax.Array
    atlas: jax.Array
    shininess: jax.Array


def _smooth_noise(rng, shape, scale_px):
    import cv2

    small = rng.standard_normal((shape[0] // scale_px + 2, shape[1] // scale_px + 2)).astype(
        np.float32
    )
    big = cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return big / (big.std() + 1e-9)


def background(camera: Camera = CAMERA, palm_radius_m: float = hand_mod.HAND.palm_radius_m):
    """Static palm + table depth [H, W] (m) and color [H, W, 3] (fixed texture seed)."""
    h, w = camera.height, camera.width
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    xr, yr = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
    z_palm = camera.height_m
    on_palm = (xr * z_palm) ** 2 + (yr * z_palm) ** 2 < palm_radius_m**2
    depth = np.where(on_palm, z_palm, z_palm + TABLE_DROP_M).astype(np.float32)
    rng = np.random.default_rng(12345)
    grain = _smooth_noise(rng, (h, w), 6)
    patches = _smooth_noise(rng, (h, w), 90)
    beige = np.array([176.0, 160.0, 132.0])
    slate = np.array([96.0, 116.0, 142.0])
    blend = np.clip((patches - 0.6) * 1.2, 0, 1)[..., None]
    table = (1 - blend) * beige + blend * slate + 6.0 * grain[..., None]
    palm = PALM_RGB + 4.0 * grain[..., None]
    rgb = np.where(on_palm[..., None], palm, table)
    return depth, rgb.astype(np.float32)


def make_scene(
    material: SurfaceMaterial,
    object_rgb,
    flying_rate: float,
    camera: Camera = CAMERA,
    noise_seed: int = 2024,
) -> Scene:
    """The :class:`Scene` of one object (its rendered surface ``material``) seen by ``camera``."""
    depth, rgb = background(camera)
    rng = np.random.default_rng(noise_seed)
    shape = (camera.height + NOISE_PAD, camera.width + NOISE_PAD, 4)
    return Scene(
        jnp.asarray(depth),
        jnp.asarray(rgb),
        jnp.asarray(marker_textures(8)),
        jnp.asarray(material.triangles, jnp.int32),
        jnp.asarray(object_rgb, jnp.float32),
        jnp.float32(flying_rate),
        jnp.asarray(rng.standard_normal(shape, np.float32)),
        jnp.asarray(rng.random(shape, np.float32)),
        jnp.asarray(material.corner_uv, jnp.float32),
        jnp.asarray(material.face, jnp.int32),
        jnp.asarray(material.group, jnp.int32),
        jnp.asarray(material.atlas, jnp.float32),
        jnp.float32(material.shininess),
    )


def shade_window(rest_world: np.ndarray, camera: Camera = CAMERA) -> tuple[int, int]:
    """Static (width, height) px of the window the textured shading is computed in: the object's
    projected extent at rest, x 1.5 for squeezing (which widens it) and lifting (nearer the
    camera), + 16 px on each side, rounded up to 16 and clipped to the frame. The window follows
    the object's projected bounding box every frame; object pixels outside it (never seen with
    the five objects' trajectories, and tested) would fall back to flat shading."""
    uv = camera.project(camera.world_to_camera(np.asarray(rest_world, np.float64)))
    ext = uv.max(0) - uv.min(0)
    size = np.ceil((1.5 * ext + 32) / 16) * 16
    return int(min(size[0], camera.width)), int(min(size[1], camera.height))


def shade_window_origin(verts_cam, window: tuple[int, int], camera: Camera = CAMERA):
    """Top-left pixel (u0, v0) of the shading window: centred on the projected vertices'
    bounding box, inside the frame."""
    z = verts_cam[:, 2]
    u = camera.fx * verts_cam[:, 0] / z + camera.cx
    v = camera.fy * verts_cam[:, 1] / z + camera.cy
    return window_origin(u, v, window, camera)


def _edge_map(depth):
    """Pixels next to a depth jump > DEPTH_EDGE_M (4-neighbourhood), and the local min/max."""
    h, w = depth.shape
    pad = jnp.pad(depth, 1, mode="edge")
    shifted = [
        depth,
        pad[0:h, 1 : w + 1],
        pad[2 : h + 2, 1 : w + 1],
        pad[1 : h + 1, 0:w],
        pad[1 : h + 1, 2 : w + 2],
    ]
    lo = functools.reduce(jnp.minimum, shifted)
    hi = functools.reduce(jnp.maximum, shifted)
    return (hi - lo) > DEPTH_EDGE_M, lo, hi


def _bank_offsets(key):
    """Two random (row, column) offsets into the noise banks (one threefry call)."""
    bits = jax.random.bits(key, (4,), jnp.uint32)
    return (bits % NOISE_PAD).astype(jnp.int32)


def _bank(bank, oy, ox):
    """The [H, W, ...] window at (oy, ox) of a precomputed noise bank (cheap per-frame noise)."""
    start = (oy, ox) + (0,) * (bank.ndim - 2)
    return jax.lax.dynamic_slice(
        bank, start, (bank.shape[0] - NOISE_PAD, bank.shape[1] - NOISE_PAD) + bank.shape[2:]
    )


class Frame(NamedTuple):
    rgb: jax.Array  # [H, W, 3] uint8
    depth: jax.Array  # [H, W] uint16, 0.125 mm units
    object_mask: jax.Array  # [H, W] bool
    surface_depth: jax.Array  # [H, W] float32 noise-free object depth (m), 0 outside the mask


def _corner_normals(verts_cam, scene: Scene):
    """Smooth normals [F, 3, 3] at each triangle's corners: at every vertex, the area-weighted
    sum of the normals of the triangles of the same smoothing group that share it, unit length."""
    tris = scene.triangles
    va, vb, vc = verts_cam[tris[:, 0]], verts_cam[tris[:, 1]], verts_cam[tris[:, 2]]
    face_n = jnp.cross(vb - va, vc - va)  # length = 2 x area: area weighting
    n_verts = verts_cam.shape[0]
    slot = scene.tri_group[:, None] * n_verts + tris  # [F, 3]: (group, vertex)
    acc = jax.ops.segment_sum(
        jnp.broadcast_to(face_n[:, None, :], (tris.shape[0], 3, 3)).reshape(-1, 3),
        slot.ravel(),
        num_segments=scene.atlas.shape[0] * n_verts,
    )
    n = acc[slot]
    return n / (jnp.linalg.norm(n, axis=-1, keepdims=True) + 1e-20)


def _shade_textured(verts_cam, tri, scene: Scene, camera: Camera, window: tuple[int, int]):
    """Colour [wh, ww, 3] of the object's surface in the shading window (``window`` = (ww, wh)
    px, at :func:`shade_window_origin`; returned with the origin) where ``tri`` [H, W] >= 0.

    The pixel's perspective-correct barycentric weights in its winning triangle interpolate the
    corners' rest texture coordinates (so the colour belongs to the material point shown) and
    smooth normals (:func:`_corner_normals`); the atlas is sampled bilinearly. Lighting: one
    white directional light ``LIGHT_CAM``, Lambert (``AMBIENT + DIFFUSE * max(n.l, 0)``) plus a
    Blinn-Phong highlight ``SPECULAR * gloss * max(n.h, 0)^shininess`` (gloss from the texture).
    """
    tris = scene.triangles
    z = verts_cam[:, 2]
    uv = jnp.stack(
        [camera.fx * verts_cam[:, 0] / z + camera.cx, camera.fy * verts_cam[:, 1] / z + camera.cy],
        -1,
    )
    pa, pb, pc = uv[tris[:, 0]], uv[tris[:, 1]], uv[tris[:, 2]]
    area = (pb[:, 0] - pa[:, 0]) * (pc[:, 1] - pa[:, 1]) - (pb[:, 1] - pa[:, 1]) * (
        pc[:, 0] - pa[:, 0]
    )
    inv_area = 1.0 / jnp.where(jnp.abs(area) > 1e-9, area, 1.0)
    edges = [(pb, pc), (pc, pa), (pa, pb)]
    # Screen weights relative to corner a (weights there: 1, 0, 0), affine in (x - a_x, y - a_y);
    # times 1/z_k they are affine too, and normalised they are the perspective-correct weights.
    grad_x = jnp.stack([-(p1[:, 1] - p0[:, 1]) * inv_area for p0, p1 in edges], -1)
    grad_y = jnp.stack([(p1[:, 0] - p0[:, 0]) * inv_area for p0, p1 in edges], -1)
    iz = 1.0 / z[tris]  # [F, 3]
    n_tri = tris.shape[0]
    packed = jnp.concatenate(
        [
            pa,
            grad_x,
            grad_y,
            iz,
            scene.corner_uv.reshape(n_tri, 6),
            _corner_normals(verts_cam, scene).reshape(n_tri, 9),
            scene.tri_face[:, None].astype(jnp.float32),
        ],
        -1,
    )  # [F, 27]: one gather per pixel
    ww, wh = window
    u0, v0 = shade_window_origin(verts_cam, window, camera)
    d = packed[jnp.maximum(jax.lax.dynamic_slice(tri, (v0, u0), (wh, ww)), 0).ravel()]
    x = jnp.tile(jnp.arange(ww, dtype=jnp.float32), wh) + u0.astype(jnp.float32)
    y = jnp.repeat(jnp.arange(wh, dtype=jnp.float32), ww) + v0.astype(jnp.float32)
    dx, dy = x - d[:, 0], y - d[:, 1]
    screen = jnp.array([1.0, 0.0, 0.0]) + d[:, 2:5] * dx[:, None] + d[:, 5:8] * dy[:, None]
    q = screen * d[:, 8:11]
    b = q / jnp.where(jnp.abs(q.sum(-1, keepdims=True)) > 0, q.sum(-1, keepdims=True), 1.0)
    # Weighted sums written out: as batched tiny matmuls (einsum) XLA's CPU backend is slow.
    tex = sum(b[:, k, None] * d[:, 11 + 2 * k : 13 + 2 * k] for k in range(3))
    normal = sum(b[:, k, None] * d[:, 17 + 3 * k : 20 + 3 * k] for k in range(3))
    normal = normal / (jnp.linalg.norm(normal, axis=-1, keepdims=True) + 1e-12)
    # Bilinear atlas lookup: one 2 x 2 texel block per pixel (a single gather of blocks; four
    # separate texel gathers cost XLA's CPU backend over ten times as much).
    n_face, th, tw = scene.atlas.shape[:3]
    rows = scene.atlas.reshape(n_face * th, tw, 4)
    col = jnp.clip(tex[:, 0], 0.0, tw - 1.001)
    row = jnp.clip(tex[:, 1], 0.0, th - 1.001)
    c0, r0 = jnp.floor(col), jnp.floor(row)
    fc, fr = (col - c0)[:, None], (row - r0)[:, None]
    r_start = d[:, 26].astype(jnp.int32) * th + r0.astype(jnp.int32)
    block = jax.vmap(lambda r, c: jax.lax.dynamic_slice(rows, (r, c, 0), (2, 2, 4)))(
        r_start, c0.astype(jnp.int32)
    )  # [N, 2, 2, 4]: (row, column)
    texel = (
        block[:, 0, 0] * (1 - fc) * (1 - fr)
        + block[:, 0, 1] * fc * (1 - fr)
        + block[:, 1, 0] * (1 - fc) * fr
        + block[:, 1, 1] * fc * fr
    )
    light = jnp.asarray(LIGHT_CAM, jnp.float32)
    ray = jnp.stack(
        [(x - camera.cx) / camera.fx, (y - camera.cy) / camera.fy, jnp.ones_like(x)], -1
    )
    view = -ray / jnp.linalg.norm(ray, axis=-1, keepdims=True)
    half = light + view
    half = half / jnp.linalg.norm(half, axis=-1, keepdims=True)
    n_dot_l = jnp.sum(normal * light, -1)
    n_dot_h = jnp.maximum(jnp.sum(normal * half, -1), 0.0)
    spec = jnp.where(n_dot_l > 0, SPECULAR * texel[:, 3] * n_dot_h**scene.shininess, 0.0)
    rgb = texel[:, :3] * (AMBIENT + DIFFUSE * jnp.maximum(n_dot_l, 0.0))[:, None]
    return (rgb + 255.0 * spec[:, None]).reshape(wh, ww, 3), (u0, v0)


STATIC = ("noise", "tile", "shading", "camera", "window", "hand")


@partial(jax.jit, static_argnames=STATIC)
def render_frame(
    positions_world,
    joints,
    key,
    scene: Scene,
    noise: bool = True,
    tile: int = TILE,
    shading: str = "textured",
    camera: Camera = CAMERA,
    window: tuple[int, int] | None = None,
    hand: hand_mod.HandGeometry = hand_mod.HAND,
) -> Frame:
    """Render one frame: particles [P, 3] (world, m), motor angles [4], a PRNG key.

    Returns RGB, depth (uint16), the visible object mask and the noise-free object depth
    (m, float32, 0 outside the mask: the ground-truth surface the cloud is taken from).
    ``shading``: "textured" (the material's texture, smooth normals, Lambert + Blinn-Phong; see
    :func:`_shade_textured`) or "flat" (the object's uniform colour, one Lambert shade per
    triangle: the untextured reference). ``window`` (width, height) px: where the textured
    shading is computed (:func:`shade_window`; None = the whole frame). ``scene`` must have been
    made for ``camera``; ``hand`` is the hand geometry the joints drive
    (:func:`deformjax.sim.hand.geometry_for` the object).
    """
    if shading not in SHADINGS:
        raise ValueError(f"shading={shading!r}; choose one of {', '.join(SHADINGS)}")
    h, w = camera.height, camera.width
    if scene.bg_depth.shape != (h, w):
        raise ValueError(
            f"the scene was made for {scene.bg_depth.shape[1]}x{scene.bg_depth.shape[0]} px, the "
            f"camera is {w}x{h}; build it with make_scene(..., camera=camera)"
        )
    verts = to_camera(positions_world, camera)
    obj_d, tri, normals = rasterize(verts, scene.triangles, camera, tile)
    tri = tri.reshape(h, w)
    tri_shade = AMBIENT + DIFFUSE * jnp.maximum(normals @ jnp.asarray(LIGHT_CAM, jnp.float32), 0.0)
    obj_rgb = scene.object_rgb * tri_shade[jnp.maximum(tri, 0)][..., None]  # flat: [H, W, 3]
    if shading == "textured":
        textured, (u0, v0) = _shade_textured(verts, tri, scene, camera, window or (w, h))
        obj_rgb = jax.lax.dynamic_update_slice(obj_rgb, textured, (v0, u0, 0))
    obj_d = obj_d.reshape(h, w)
    mask = obj_d < scene.bg_depth
    frame = jnp.concatenate(
        [
            jnp.where(mask[..., None], obj_rgb, scene.bg_rgb),
            jnp.where(mask, -obj_d, scene.bg_depth)[..., None],
        ],
        -1,
    )
    frame = composite_fingers(joints, scene.marker_tex, frame, camera, hand)
    color, depth = frame[..., :3], jnp.abs(frame[..., 3])
    mask = frame[..., 3] < 0
    surface = jnp.where(mask, depth, 0.0)
    if noise:
        offs = _bank_offsets(key)
        gauss = _bank(scene.normal_bank, offs[0], offs[1])
        unif = _bank(scene.uniform_bank, offs[2], offs[3])
        color = color + COLOR_NOISE_DN * gauss[..., :3]
        noisy = depth + depth_noise_sigma_m(depth) * gauss[..., 3]
        edge, lo, hi = _edge_map(depth)
        fly = edge & (unif[..., 0] < scene.flying_rate)
        noisy = jnp.where(fly, lo + (hi - lo) * unif[..., 1], noisy)
        missing = (edge & ~fly & (unif[..., 2] < EDGE_MISSING_RATE)) | (unif[..., 3] < DROPOUT_RATE)
        units = jnp.where(missing, 0.0, jnp.round(noisy / DEPTH_SCALE_M))
    else:
        units = jnp.round(depth / DEPTH_SCALE_M)
    rgb = jnp.clip(jnp.round(color), 0, 255).astype(jnp.uint8)
    depth_u16 = jnp.clip(units, 0, 65535).astype(jnp.uint16)
    return Frame(rgb, depth_u16, mask, surface)


@partial(jax.jit, static_argnames=STATIC)
def render_frames(
    positions_world,
    joints,
    keys,
    scene: Scene,
    noise: bool = True,
    tile: int = TILE,
    shading: str = "textured",
    camera: Camera = CAMERA,
    window: tuple[int, int] | None = None,
    hand: hand_mod.HandGeometry = hand_mod.HAND,
) -> Frame:
    """``render_frame`` over a chunk: positions [T, P, 3], joints [T, 4], keys [T] (``lax.map``)."""
    return jax.lax.map(
        lambda a: render_frame(a[0], a[1], a[2], scene, noise, tile, shading, camera, window, hand),
        (positions_world, joints, keys),
    )


def visible_cloud(
    surface_depth: np.ndarray, n_points: int, rng: np.random.Generator, camera: Camera = CAMERA
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth visible-surface cloud from one frame's noise-free object depth [H, W] (m, 0 =
    not object): a random subset of at most ``n_points`` mask pixels back-projected to the camera
    frame, padded. Returns points [n_points, 3] float32 and valid [n_points] bool."""
    idx = np.flatnonzero(surface_depth.ravel() > 0)
    if idx.size > n_points:
        idx = np.sort(rng.choice(idx, n_points, replace=False))
    rows, cols = np.divmod(idx, camera.width)
    z = surface_depth.ravel()[idx]
    pts = np.zeros((n_points, 3), np.float32)
    pts[: idx.size] = np.stack(
        [(cols - camera.cx) / camera.fx * z, (rows - camera.cy) / camera.fy * z, z], -1
    )
    valid = np.zeros(n_points, bool)
    valid[: idx.size] = True
    return pts, valid

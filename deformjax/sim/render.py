"""Z-buffered RGB-D renderer: object mesh, finger boxes with ArUco markers, palm and table, noise.

Everything runs in one jitted function per frame (``render_frame``; ``render_frames`` maps it over
a chunk with ``lax.map``). The pieces:

* Object: the lattice's surface mesh (less the bottom face, which lies on the palm), rasterised
  with fixed-size tiles: each triangle tests the ``tile x tile`` pixels from its bounding box's
  corner (``tile_size``: the largest triangle at rest + 30 %),
  inside = screen-space edge functions, depth = perspective-correct barycentric interpolation of
  1/z (exact for a planar triangle), back faces culled, and a scatter-min z-buffer on the key
  ``(depth in 0.01 mm) << 13 | triangle``. Flat (per-triangle) Lambert shading.
* Fingers: six oriented boxes, ray-cast (slab method) inside a fixed window around each box's
  projected bounding box; the marker patch on the back of each distal link is textured from the
  ``cv2.aruco`` marker image with 4 rays per pixel (box-filtered, perspective-correct).
* Palm (dark disc, r = 0.09 m, at the palm plane) and table (0.11 m below the palm, a beige
  texture with slate-blue patches whose hues overlap the towel's a little): static, precomputed.
* Sensor model (SR305-like): color noise (sigma 2.5 DN), depth noise sigma(z) = 0.4 mm +
  3 mm * (z / 1 m)^2, quantisation to 0.125 mm, missing pixels at depth edges (> 8 mm jumps),
  flying pixels at those edges (a per-object rate, highest for the towel), sparse dropouts.

Ground truth comes from the same pass, before noise: ``object_mask`` (object pixels that won the
z-buffer, so occluded pixels are not in it) and the noise-free object depth, from which
:func:`visible_cloud` takes the visible-surface cloud (mask pixels back-projected, randomly
subsampled to ``n_points``, padded + mask) in NumPy.
"""

from __future__ import annotations

import functools
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from deformjax.sim import hand as hand_mod
from deformjax.sim.camera import CAMERA, DEPTH_SCALE_M, Camera
from deformjax.sim.markers import MARKER_SIDE_M, marker_textures

TILE = 16
WINDOW = 144
TABLE_DROP_M = 0.11
LIGHT_CAM = np.array([-0.3, -0.45, -1.0]) / np.linalg.norm([-0.3, -0.45, -1.0])
FINGER_RGB = np.array([52.0, 54.0, 60.0])
PALM_RGB = np.array([72.0, 72.0, 78.0])
DEPTH_EDGE_M = 0.008
NOISE_PAD = 64


class Scene(NamedTuple):
    """Static per-object render data. bg_depth [H, W] (m), bg_rgb [H, W, 3] (0-255),
    marker_tex [3, M, M] (1 = white), triangles [F, 3], object_rgb [3], flying_rate [], and the
    noise banks: per frame the renderer takes a randomly shifted window of each (drawing fresh
    full-frame Gaussian noise on a CPU costs more than the whole render)."""

    bg_depth: jax.Array
    bg_rgb: jax.Array
    marker_tex: jax.Array
    triangles: jax.Array
    object_rgb: jax.Array
    flying_rate: jax.Array
    normal_bank: jax.Array      # [H + pad, W + pad, 4] standard normal (3 color channels, depth)
    uniform_bank: jax.Array     # [H + pad, W + pad, 4] uniform [0, 1)


def _smooth_noise(rng, shape, scale_px):
    import cv2
    small = rng.standard_normal((shape[0] // scale_px + 2, shape[1] // scale_px + 2)).astype(np.float32)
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


def make_scene(triangles: np.ndarray, object_rgb, flying_rate: float, camera: Camera = CAMERA,
               noise_seed: int = 2024) -> Scene:
    depth, rgb = background(camera)
    rng = np.random.default_rng(noise_seed)
    shape = (camera.height + NOISE_PAD, camera.width + NOISE_PAD, 4)
    return Scene(jnp.asarray(depth), jnp.asarray(rgb), jnp.asarray(marker_textures(8)),
                 jnp.asarray(triangles, jnp.int32), jnp.asarray(object_rgb, jnp.float32),
                 jnp.float32(flying_rate),
                 jnp.asarray(rng.standard_normal(shape, np.float32)),
                 jnp.asarray(rng.random(shape, np.float32)))


def _to_cam(p, camera: Camera):
    return (p - jnp.asarray(camera.position_world, jnp.float32)) * jnp.array([1.0, -1.0, -1.0], jnp.float32)


def tile_size(rest_world: np.ndarray, triangles: np.ndarray, camera: Camera = CAMERA) -> int:
    """Raster tile (px) for an object: its largest triangle's bounding box at rest, + 30 % for
    stretching and lifting, + 1 px."""
    p = camera.world_to_camera(np.asarray(rest_world, np.float64))
    uv = camera.project(p)[triangles]                         # [F, 3, 2]
    extent = (uv.max(axis=1) - uv.min(axis=1)).max()
    return int(np.ceil(extent * 1.3)) + 1


def _raster_object(verts_cam, triangles, camera: Camera, tile: int = TILE):
    """Object depth [H*W] (m, inf = none) and winning triangle [H*W] (-1 = none)."""
    h, w = camera.height, camera.width
    z = verts_cam[:, 2]
    uv = jnp.stack([camera.fx * verts_cam[:, 0] / z + camera.cx,
                    camera.fy * verts_cam[:, 1] / z + camera.cy], -1)
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    pa, pb, pc = uv[a], uv[b], uv[c]                                       # [F, 2]
    va, vb, vc = verts_cam[a], verts_cam[b], verts_cam[c]
    normal = jnp.cross(vb - va, vc - va)
    facing = jnp.sum(normal * va, -1) < 0.0
    lo = jnp.floor(jnp.minimum(jnp.minimum(pa, pb), pc))                   # [F, 2]
    offs = jnp.arange(tile, dtype=jnp.float32)
    px = lo[:, 0, None, None] + offs[None, None, :]                        # [F, 1, T]
    py = lo[:, 1, None, None] + offs[None, :, None]                        # [F, T, 1]

    def edge(p0, p1):
        return ((p1[:, 0] - p0[:, 0])[:, None, None] * (py - p0[:, 1, None, None])
                - (p1[:, 1] - p0[:, 1])[:, None, None] * (px - p0[:, 0, None, None]))

    area = edge(pa, pb)[:, :1, :1] * 0 + ((pb[:, 0] - pa[:, 0]) * (pc[:, 1] - pa[:, 1])
                                          - (pb[:, 1] - pa[:, 1]) * (pc[:, 0] - pa[:, 0]))[:, None, None]
    w0 = edge(pb, pc) / area
    w1 = edge(pc, pa) / area
    w2 = edge(pa, pb) / area
    inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0) & (jnp.abs(area) > 1e-9)
    inv_z = w0 / z[a][:, None, None] + w1 / z[b][:, None, None] + w2 / z[c][:, None, None]
    depth = 1.0 / jnp.maximum(inv_z, 1e-6)
    ok = (inside & facing[:, None, None] & (px >= 0) & (px < w) & (py >= 0) & (py < h)
          & (depth > 0.05) & (depth < 0.6))
    n_tri = triangles.shape[0]
    key = (jnp.round(depth * 1e5).astype(jnp.int32) << 13) + jnp.arange(n_tri, dtype=jnp.int32)[:, None, None]
    flat = (jnp.clip(py, 0, h - 1) * w + jnp.clip(px, 0, w - 1)).astype(jnp.int32)
    big = jnp.int32(2**31 - 1)
    zbuf = jnp.full(h * w, big, jnp.int32).at[jnp.where(ok, flat, h * w).ravel()].min(
        jnp.where(ok, key, big).ravel(), mode="drop")
    hit = zbuf < big
    tri = jnp.where(hit, zbuf & (2**13 - 1), -1)
    dep = jnp.where(hit, (zbuf >> 13).astype(jnp.float32) * 1e-5, jnp.inf)
    unit_n = normal / (jnp.linalg.norm(normal, axis=-1, keepdims=True) + 1e-12)
    return dep, tri, unit_n


def _ray_dirs(u, v, camera: Camera):
    return jnp.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, jnp.ones_like(u)], -1)


def _box_window(c_world, rot_world, hs, tex, textured: bool, camera: Camera):
    """Ray-cast one link box inside a WINDOW x WINDOW window around its projection.

    Returns the window origin (u0, v0), depth [W, W] (m, inf = miss) and color [W, W, 3].
    Written component by component (no tiny matmuls) so XLA fuses it into a few loops; with
    ``textured`` the back face carries the marker patch, sampled with 4 rays per pixel.
    """
    geom = hand_mod.HAND
    h, w = camera.height, camera.width
    flip = jnp.array([1.0, -1.0, -1.0], jnp.float32)
    c = _to_cam(c_world, camera)
    r = rot_world * flip[:, None]                      # columns: local axes in the camera frame
    corners_unit = jnp.asarray(np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T, jnp.float32)
    corners = c + (corners_unit * hs) @ r.T
    cu = camera.fx * corners[:, 0] / corners[:, 2] + camera.cx
    cv = camera.fy * corners[:, 1] / corners[:, 2] + camera.cy
    u0 = jnp.clip(jnp.floor((cu.min() + cu.max()) / 2) - WINDOW // 2, 0, w - WINDOW).astype(jnp.int32)
    v0 = jnp.clip(jnp.floor((cv.min() + cv.max()) / 2) - WINDOW // 2, 0, h - WINDOW).astype(jnp.int32)
    win = jnp.arange(WINDOW, dtype=jnp.float32)
    rx = ((win + u0.astype(jnp.float32) - camera.cx) / camera.fx)[None, :]     # [1, W]
    ry = ((win + v0.astype(jnp.float32) - camera.cy) / camera.fy)[:, None]     # [W, 1]
    o = (-c) @ r                                                                # camera origin, local
    d = [rx * r[0, k] + ry * r[1, k] + r[2, k] for k in range(3)]             # local ray direction
    tl, th = [], []
    for k in range(3):
        inv = 1.0 / jnp.where(jnp.abs(d[k]) < 1e-9, 1e-9, d[k])
        t1 = (-hs[k] - o[k]) * inv
        t2 = (hs[k] - o[k]) * inv
        tl.append(jnp.minimum(t1, t2))
        th.append(jnp.maximum(t1, t2))
    tmin = jnp.maximum(jnp.maximum(tl[0], tl[1]), tl[2])
    tmax = jnp.minimum(jnp.minimum(th[0], th[1]), th[2])
    hit = (tmax >= tmin) & (tmin > 0.0)
    # Entering face: the axis whose slab entry is latest; its outward sign opposes the ray.
    ax0 = tl[0] >= jnp.maximum(tl[1], tl[2])
    ax1 = ~ax0 & (tl[1] >= tl[2])
    ax2 = ~ax0 & ~ax1
    s = [-jnp.sign(d[k]) for k in range(3)]
    light = jnp.asarray(LIGHT_CAM, jnp.float32)
    n_dot_l = sum(jnp.where(ax, s[k], 0.0) * (r[:, k] @ light) for k, ax in enumerate((ax0, ax1, ax2)))
    shade = 0.35 + 0.65 * jnp.maximum(n_dot_l, 0.0)
    col = FINGER_RGB * shade[..., None]
    if textured:
        m = tex.shape[-1]
        y_marker = geom.marker_offset_m - geom.outer_length_m / 2
        px = o[0] + tmin * d[0]
        py = o[1] + tmin * d[1]
        patch = ax2 & (s[2] > 0) & (jnp.abs(px) < geom.marker_patch_m / 2) & (
            jnp.abs(py - y_marker) < geom.marker_patch_m / 2)
        value = 0.0
        for du, dv in ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)):
            sx, sy = rx + du / camera.fx, ry + dv / camera.fy
            ds = [sx * r[0, k] + sy * r[1, k] + r[2, k] for k in range(3)]
            ts = (hs[2] - o[2]) / jnp.where(jnp.abs(ds[2]) < 1e-9, 1e-9, ds[2])
            mx = 0.5 - (o[0] + ts * ds[0]) / MARKER_SIDE_M      # marker x = -local x (x = y cross z)
            my = 0.5 - (o[1] + ts * ds[1] - y_marker) / MARKER_SIDE_M
            inside = (mx >= 0) & (mx < 1) & (my >= 0) & (my < 1)
            ci = jnp.clip((mx * m).astype(jnp.int32), 0, m - 1)
            ri = jnp.clip((my * m).astype(jnp.int32), 0, m - 1)
            value = value + jnp.where(inside, tex[ri, ci], 1.0)
        paper = (30.0 + 205.0 * value / 4.0) * (0.55 + 0.45 * shade)
        col = jnp.where(patch[..., None], paper[..., None], col)
    return u0, v0, jnp.where(hit, tmin, jnp.inf), col   # the ray's z component is 1: t = depth


def _render_fingers(joints, marker_tex, camera: Camera):
    """Finger depth [H, W] (m, inf = none) and color [H, W, 3] for motor angles [4]."""
    h, w = camera.height, camera.width
    centres, rots, half = hand_mod.finger_boxes(joints)
    depth = jnp.full((h, w), jnp.inf, jnp.float32)
    color = jnp.zeros((h, w, 3), jnp.float32)
    layers = []
    for link in range(2):
        fn = jax.vmap(partial(_box_window, textured=link == 1, camera=camera), in_axes=(0, 0, None, 0))
        layers.append(fn(centres[:, link], rots[:, link], half[link], marker_tex))
    for u0s, v0s, ds, cs in layers:
        for f in range(3):
            u0, v0 = u0s[f], v0s[f]
            old_d = jax.lax.dynamic_slice(depth, (v0, u0), (WINDOW, WINDOW))
            old_c = jax.lax.dynamic_slice(color, (v0, u0, 0), (WINDOW, WINDOW, 3))
            front = ds[f] < old_d
            depth = jax.lax.dynamic_update_slice(depth, jnp.where(front, ds[f], old_d), (v0, u0))
            color = jax.lax.dynamic_update_slice(color, jnp.where(front[..., None], cs[f], old_c), (v0, u0, 0))
    return depth, color


def _edge_map(depth):
    """Pixels next to a depth jump > DEPTH_EDGE_M (4-neighbourhood), and the local min/max."""
    h, w = depth.shape
    pad = jnp.pad(depth, 1, mode="edge")
    shifted = [depth, pad[0:h, 1:w + 1], pad[2:h + 2, 1:w + 1], pad[1:h + 1, 0:w], pad[1:h + 1, 2:w + 2]]
    lo = functools.reduce(jnp.minimum, shifted)
    hi = functools.reduce(jnp.maximum, shifted)
    return (hi - lo) > DEPTH_EDGE_M, lo, hi


def _bank(bank, key):
    """A random [H, W, ...] window of a precomputed noise bank (cheap per-frame noise)."""
    ky, kx = jax.random.split(key)
    oy = jax.random.randint(ky, (), 0, NOISE_PAD)
    ox = jax.random.randint(kx, (), 0, NOISE_PAD)
    start = (oy, ox) + (0,) * (bank.ndim - 2)
    return jax.lax.dynamic_slice(bank, start, (bank.shape[0] - NOISE_PAD, bank.shape[1] - NOISE_PAD) + bank.shape[2:])


class Frame(NamedTuple):
    rgb: jax.Array            # [H, W, 3] uint8
    depth: jax.Array          # [H, W] uint16, 0.125 mm units
    object_mask: jax.Array    # [H, W] bool
    surface_depth: jax.Array  # [H, W] float32 noise-free object depth (m), 0 outside the mask


@partial(jax.jit, static_argnames=("noise", "tile"))
def render_frame(positions_world, joints, key, scene: Scene, noise: bool = True, tile: int = TILE) -> Frame:
    """Render one frame: particles [P, 3] (world, m), motor angles [4], a PRNG key.

    Returns RGB, depth (uint16), the visible object mask and the noise-free object depth
    (m, float32, 0 outside the mask: the ground-truth surface the cloud is taken from).
    """
    camera = CAMERA
    h, w = camera.height, camera.width
    verts = _to_cam(positions_world, camera)
    obj_d, tri, normals = _raster_object(verts, scene.triangles, camera, tile)
    obj_d = obj_d.reshape(h, w)
    tri = tri.reshape(h, w)
    fin_d, fin_c = _render_fingers(joints, scene.marker_tex, camera)
    n = normals[jnp.maximum(tri, 0)]
    shade = 0.35 + 0.65 * jnp.maximum(n @ jnp.asarray(LIGHT_CAM, jnp.float32), 0.0)
    obj_c = scene.object_rgb * shade[..., None]
    mask = (obj_d < fin_d) & (obj_d < scene.bg_depth)
    fin_front = (fin_d <= obj_d) & (fin_d < scene.bg_depth)
    depth = jnp.where(mask, obj_d, jnp.where(fin_front, fin_d, scene.bg_depth))
    color = jnp.where(mask[..., None], obj_c, jnp.where(fin_front[..., None], fin_c, scene.bg_rgb))
    surface = jnp.where(mask, obj_d, 0.0)
    if noise:
        k_rgb, k_dn = jax.random.split(key)
        gauss = _bank(scene.normal_bank, k_rgb)
        unif = _bank(scene.uniform_bank, k_dn)
        color = color + 2.5 * gauss[..., :3]
        sigma = 0.0004 + 0.003 * depth**2
        noisy = depth + sigma * gauss[..., 3]
        edge, lo, hi = _edge_map(depth)
        fly = edge & (unif[..., 0] < scene.flying_rate)
        noisy = jnp.where(fly, lo + (hi - lo) * unif[..., 1], noisy)
        missing = (edge & ~fly & (unif[..., 2] < 0.4)) | (unif[..., 3] < 0.002)
        units = jnp.where(missing, 0.0, jnp.round(noisy / DEPTH_SCALE_M))
    else:
        units = jnp.round(depth / DEPTH_SCALE_M)
    rgb = jnp.clip(jnp.round(color), 0, 255).astype(jnp.uint8)
    depth_u16 = jnp.clip(units, 0, 65535).astype(jnp.uint16)
    return Frame(rgb, depth_u16, mask, surface)


@partial(jax.jit, static_argnames=("noise", "tile"))
def render_frames(positions_world, joints, keys, scene: Scene, noise: bool = True, tile: int = TILE) -> Frame:
    """``render_frame`` over a chunk: positions [T, P, 3], joints [T, 4], keys [T] (``lax.map``)."""
    return jax.lax.map(lambda a: render_frame(a[0], a[1], a[2], scene, noise, tile),
                       (positions_world, joints, keys))


def visible_cloud(surface_depth: np.ndarray, n_points: int, rng: np.random.Generator,
                  camera: Camera = CAMERA) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth visible-surface cloud from one frame's noise-free object depth [H, W] (m, 0 =
    not object): a random subset of at most ``n_points`` mask pixels back-projected to the camera
    frame, padded. Returns points [n_points, 3] float32 and valid [n_points] bool."""
    idx = np.flatnonzero(surface_depth.ravel() > 0)
    if idx.size > n_points:
        idx = np.sort(rng.choice(idx, n_points, replace=False))
    rows, cols = np.divmod(idx, camera.width)
    z = surface_depth.ravel()[idx]
    pts = np.zeros((n_points, 3), np.float32)
    pts[: idx.size] = np.stack([(cols - camera.cx) / camera.fx * z, (rows - camera.cy) / camera.fy * z, z], -1)
    valid = np.zeros(n_points, bool)
    valid[: idx.size] = True
    return pts, valid

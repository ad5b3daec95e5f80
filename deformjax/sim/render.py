"""Z-buffered RGB-D renderer: textured object mesh, finger boxes with ArUco markers, palm and
table, sensor noise.

Everything runs in one jitted function per frame (``render_frame``; ``render_frames`` maps it over
a chunk with ``lax.map``). The pieces:

* Object geometry (:func:`rasterize`): the lattice's surface mesh (less the bottom face, which
  lies on the palm), rasterised in ``SUB x SUB`` (8 px) sub-tiles: back faces and off-screen
  triangles are culled first, each remaining triangle's bounding box (clipped to the frame) is
  cut into sub-tiles, those that cannot overlap the triangle are dropped (conservative
  edge-function test), and only the kept ones are drawn, ``BLOCK`` at a time in a
  ``while_loop`` (so the cost follows the visible, front-facing area, not the triangle count
  times a fixed tile). A triangle may span up to ``2 * tile_size`` px per axis (``tile_size``:
  the largest triangle at rest + 30 %). Inside = screen-space edge functions, each evaluated in
  a canonical orientation (lower to higher vertex id) so that neighbours sharing an edge get
  exactly opposite values (watertight: no pixel on a shared edge is dropped by both); depth =
  perspective-correct interpolation of 1/z (affine in screen space, exact for a planar
  triangle), drawn between the camera's ``near_m`` and ``far_m``; a scatter-min z-buffer on one
  int32 key, ``depth level << triangle bits | triangle`` (:func:`zbuffer_bits`: the triangle id
  takes ceil(log2 F) bits, depth the other 31 - ceil(log2 F), quantised over [near, far]; a mesh
  too large for 12 depth bits is refused with a ValueError).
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
* Fingers: six oriented boxes, ray-cast (slab method) inside a window around each box's
  projected bounding box. The window sizes are static, from :func:`window_sizes`: the largest
  projected box over the whole joint range of the object's hand (sampled from
  ``hand.finger_boxes``) + a margin. The marker patch on the back of each distal link is
  textured from the ``cv2.aruco`` marker image with 4 rays per pixel (box-filtered,
  perspective-correct), only inside a window around the projected patch. The boxes are
  z-buffered into one packed [H, W, 4] frame (color, signed depth: negative = object pixel) so
  each box is one in-place window update.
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
from deformjax.sim.camera import CAMERA, DEPTH_SCALE_M, Camera
from deformjax.sim.markers import MARKER_SIDE_M, marker_textures
from deformjax.sim.texture import SurfaceMaterial

TILE = 16
TABLE_DROP_M = 0.11
LIGHT_CAM = np.array([-0.3, -0.45, -1.0]) / np.linalg.norm([-0.3, -0.45, -1.0])
FINGER_RGB = np.array([52.0, 54.0, 60.0])
PALM_RGB = np.array([72.0, 72.0, 78.0])
DEPTH_EDGE_M = 0.008
NOISE_PAD = 64
SUB = 8  # raster sub-tile side (px)
BLOCK = 256  # sub-tiles per raster step
SAMPLE_MARGIN_PX = 4  # finger windows: margin around the largest sampled box (px)
MIN_DEPTH_BITS = 12  # z-buffer: depth levels kept at the largest mesh (see zbuffer_bits)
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


def _to_cam(p, camera: Camera):
    return (p - jnp.asarray(camera.position_world, jnp.float32)) * jnp.array(
        [1.0, -1.0, -1.0], jnp.float32
    )


def tile_size(rest_world: np.ndarray, triangles: np.ndarray, camera: Camera = CAMERA) -> int:
    """Raster tile (px) for an object: its largest triangle's bounding box at rest, + 30 % for
    stretching and lifting, + 1 px."""
    p = camera.world_to_camera(np.asarray(rest_world, np.float64))
    uv = camera.project(p)[triangles]  # [F, 3, 2]
    extent = (uv.max(axis=1) - uv.min(axis=1)).max()
    return int(np.ceil(extent * 1.3)) + 1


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
    return _window_origin(u, v, window, camera)


def zbuffer_bits(n_triangles: int) -> tuple[int, int]:
    """(triangle bits, depth bits) of the z-buffer key for a mesh of ``n_triangles``.

    The key is one int32, ``depth level << triangle bits | triangle``: the triangle id takes
    ceil(log2 F) bits and depth the rest of 31, quantised over the camera's [near_m, far_m]. A
    mesh so large that fewer than ``MIN_DEPTH_BITS`` are left is refused (ValueError).
    """
    n = int(n_triangles)
    if n < 1:
        raise ValueError(f"the mesh has {n} triangles; rasterize needs at least one")
    tri_bits = max(1, int(np.ceil(np.log2(n))))
    depth_bits = 31 - tri_bits
    if depth_bits < MIN_DEPTH_BITS:
        raise ValueError(
            f"the mesh has {n} triangles, more than the renderer's z-buffer holds "
            f"({2 ** (31 - MIN_DEPTH_BITS)}: its 31-bit key keeps at least {MIN_DEPTH_BITS} bits "
            "for depth); render a coarser lattice or split the mesh"
        )
    return tri_bits, depth_bits


def rasterize(verts_cam, triangles, camera: Camera = CAMERA, tile: int = TILE):
    """Z-buffer a triangle mesh: vertices [P, 3] (camera frame, m), triangles [F, 3] (outward).

    Returns the nearest front-facing surface's depth [H*W] (m, inf = none), the winning triangle
    [H*W] (-1 = none) and unit face normals [F, 3]. Drawn: depth in (``camera.near_m``,
    ``camera.far_m``), quantised to (far - near) / (2^depth bits - 2) (:func:`zbuffer_bits`;
    ties go to the lower triangle id). ``tile`` (px): see :func:`tile_size`.
    """
    h, w = camera.height, camera.width
    n_tri = triangles.shape[0]
    tri_bits, depth_bits = zbuffer_bits(n_tri)
    levels = 2**depth_bits - 2  # the largest key stays below the empty-pixel sentinel
    near, far = camera.near_m, camera.far_m
    depth_step = (far - near) / levels
    m = max(2, -(-2 * tile // SUB))  # sub-tiles per axis a triangle may use
    z = verts_cam[:, 2]
    uv = jnp.stack(
        [camera.fx * verts_cam[:, 0] / z + camera.cx, camera.fy * verts_cam[:, 1] / z + camera.cy],
        -1,
    )
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    pa, pb, pc = uv[a], uv[b], uv[c]  # [F, 2]
    va, vb, vc = verts_cam[a], verts_cam[b], verts_cam[c]
    normal = jnp.cross(vb - va, vc - va)
    facing = jnp.sum(normal * va, -1) < 0.0
    area = (pb[:, 0] - pa[:, 0]) * (pc[:, 1] - pa[:, 1]) - (pb[:, 1] - pa[:, 1]) * (
        pc[:, 0] - pa[:, 0]
    )
    inv_area = 1.0 / jnp.where(jnp.abs(area) > 1e-9, area, 1.0)
    # Barycentric weight of the vertex opposite edge (p0, p1):
    # w = (e_x (y - p0_y) - e_y (x - p0_x)) / area, affine in (x, y) with gradient
    # (-e_y, e_x) / area; 1/z is the same combination of the 1/z_i.
    edges = [(pb, pc), (pc, pa), (pa, pb)]
    grad_x = jnp.stack([-(p1[:, 1] - p0[:, 1]) * inv_area for p0, p1 in edges], -1)  # [F, 3]
    grad_y = jnp.stack([(p1[:, 0] - p0[:, 0]) * inv_area for p0, p1 in edges], -1)
    iz = jnp.stack([1.0 / z[a], 1.0 / z[b], 1.0 / z[c]], -1)  # [F, 3]
    lo = jnp.floor(jnp.minimum(jnp.minimum(pa, pb), pc))
    hi = jnp.floor(jnp.maximum(jnp.maximum(pa, pb), pc))
    lo = jnp.maximum(lo, 0.0)  # off-screen pixels are never drawn
    hi = jnp.minimum(hi, jnp.array([w - 1.0, h - 1.0], jnp.float32))
    usable = (
        facing
        & (jnp.abs(area) > 1e-9)
        & jnp.all(hi >= lo, -1)
        & jnp.all(jnp.isfinite(uv[triangles]), (-1, -2))
    )

    def weights_at(x, y, f):
        """Barycentric weights [..., 3] of triangles f at pixels (x, y) (difference form)."""
        out = []
        for p0, p1 in edges:
            e = (p1[f, 0] - p0[f, 0]) * (y - p0[f, 1]) - (p1[f, 1] - p0[f, 1]) * (x - p0[f, 0])
            out.append(e * inv_area[f])
        return jnp.stack(out, -1)

    # Candidate sub-tiles: the m x m grid from each bounding box's corner, kept where the
    # sub-tile lies inside the box and may overlap the triangle (all three edge functions
    # reach >= 0 somewhere on it: conservative).
    sub = jnp.arange(m, dtype=jnp.float32) * SUB
    x0 = lo[:, 0, None, None] + sub[None, None, :]  # [F, 1, m]
    y0 = lo[:, 1, None, None] + sub[None, :, None]  # [F, m, 1]
    f_idx = jnp.arange(n_tri)[:, None, None]
    w_org = weights_at(x0, y0, f_idx)  # [F, m, m, 3]
    reach = (
        w_org + (SUB - 1) * (jnp.maximum(grad_x, 0.0) + jnp.maximum(grad_y, 0.0))[:, None, None, :]
    )
    cand = (
        usable[:, None, None]
        & (x0 <= hi[:, 0, None, None])
        & (y0 <= hi[:, 1, None, None])
        & jnp.all(reach >= -1e-4, -1)
    )
    n_cand = -(-n_tri * m * m // BLOCK) * BLOCK  # capacity: every candidate (never drops)
    n_items = jnp.sum(cand)
    (items,) = jnp.nonzero(cand.ravel(), size=n_cand, fill_value=0)
    item_tri = (items // (m * m)).astype(jnp.int32)
    item_x0 = lo[item_tri, 0] + (items % m).astype(jnp.float32) * SUB
    item_y0 = lo[item_tri, 1] + ((items // m) % m).astype(jnp.float32) * SUB
    item_w = weights_at(item_x0, item_y0, item_tri)  # [N, 3]
    item_iz = jnp.sum(item_w * iz[item_tri], -1)
    item_izx = jnp.sum(grad_x[item_tri] * iz[item_tri], -1)
    item_izy = jnp.sum(grad_y[item_tri] * iz[item_tri], -1)
    # Inside test: each edge's function in a canonical orientation (from its lower to its higher
    # vertex id), so two triangles sharing an edge compute exactly opposite values and a pixel on
    # the edge is never dropped by both (watertight); the sign makes "inside" >= 0.
    q0s, qds, sgns = [], [], []
    area_sign = jnp.sign(area)
    for i0, i1 in ((b, c), (c, a), (a, b)):
        swap = i0 > i1
        q0 = jnp.where(swap[:, None], uv[i1], uv[i0])
        q1 = jnp.where(swap[:, None], uv[i0], uv[i1])
        q0s.append(q0)
        qds.append(q1 - q0)
        sgns.append(jnp.where(swap, -area_sign, area_sign))
    edge_q0 = jnp.stack(q0s, 1)[item_tri]  # [N, 3, 2]
    edge_d = jnp.stack(qds, 1)[item_tri]
    edge_s = jnp.stack(sgns, 1)[item_tri]  # [N, 3]

    offs = jnp.arange(SUB, dtype=jnp.float32)
    dx, dy = offs[None, None, :], offs[None, :, None]
    big = jnp.int32(2**31 - 1)

    def step(carry):
        i, zbuf = carry
        s = i * BLOCK

        def take(arr):
            return jax.lax.dynamic_slice_in_dim(arr, s, BLOCK)

        t, ix, iy, q0, qd, sg = (
            take(item_tri),
            take(item_x0),
            take(item_y0),
            take(edge_q0),
            take(edge_d),
            take(edge_s),
        )
        izo, izx, izy = take(item_iz), take(item_izx), take(item_izy)
        px = ix[:, None, None] + dx  # integers: exact
        py = iy[:, None, None] + dy
        live = (s + jnp.arange(BLOCK)) < n_items
        inside = live[:, None, None]
        for k in range(3):
            e = qd[:, k, 0, None, None] * (py - q0[:, k, 1, None, None]) - qd[
                :, k, 1, None, None
            ] * (px - q0[:, k, 0, None, None])
            inside = inside & (sg[:, k, None, None] * e >= 0)
        inv_z = izo[:, None, None] + izx[:, None, None] * dx + izy[:, None, None] * dy
        depth = 1.0 / jnp.maximum(inv_z, 1e-6)
        ok = inside & (px < w) & (py < h) & (depth > near) & (depth < far)
        level = jnp.round((jnp.clip(depth, near, far) - near) / depth_step).astype(jnp.int32)
        key = (level << tri_bits) + t[:, None, None]
        flat = (jnp.minimum(py, h - 1) * w + jnp.minimum(px, w - 1)).astype(jnp.int32)
        zbuf = zbuf.at[jnp.where(ok, flat, h * w).ravel()].min(
            jnp.where(ok, key, big).ravel(), mode="drop"
        )
        return i + 1, zbuf

    n_steps = (n_items + BLOCK - 1) // BLOCK
    _, zbuf = jax.lax.while_loop(
        lambda cz: cz[0] < n_steps, step, (jnp.int32(0), jnp.full(h * w, big, jnp.int32))
    )
    hit = zbuf < big
    tri = jnp.where(hit, zbuf & (2**tri_bits - 1), -1)
    dep = jnp.where(hit, near + (zbuf >> tri_bits).astype(jnp.float32) * depth_step, jnp.inf)
    unit_n = normal / (jnp.linalg.norm(normal, axis=-1, keepdims=True) + 1e-12)
    return dep, tri, unit_n


_UNIT_CORNERS = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T.astype(np.float32)


def _patch_corners_local(half_outer):
    """Marker-patch corners [4, 3] in the distal link's local frame (on its back face)."""
    geom = hand_mod.HAND
    y_marker = geom.marker_offset_m - geom.outer_length_m / 2
    p = geom.marker_patch_m / 2
    return np.array(
        [[sx * p, y_marker + sy * p, half_outer[2]] for sx in (-1, 1) for sy in (-1, 1)], np.float32
    )


@functools.cache
def window_sizes(
    camera: Camera = CAMERA, hand: hand_mod.HandGeometry = hand_mod.HAND
) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
    """Static ray-cast window sizes (width, height) in px: inner links, distal links, marker patch.

    The largest projected bounding box over the whole joint range (spread +-90 deg, every base
    angle from below the open rest pose to the fully closed one, from ``hand.finger_boxes``, so
    the windows follow the hand geometry), + SAMPLE_MARGIN_PX on each side for the sampling
    between grid points, rounded up to a multiple of 8.
    """
    geom = hand
    base = np.linspace(min(geom.rest_base_rad, 0.0) - 0.2, geom.max_base_rad + 0.2, 241)
    spread = np.linspace(-np.pi / 2, np.pi / 2, 13)
    sb, bb = np.meshgrid(spread, base, indexing="ij")
    joints = np.stack([sb.ravel(), bb.ravel(), bb.ravel(), bb.ravel()], -1)
    centres, rots, half = hand_mod.finger_boxes(joints, geom)  # [N, 3, 2, 3], [N, 3, 2, 3, 3]
    out = []
    local = [_UNIT_CORNERS * half[0], _UNIT_CORNERS * half[1], _patch_corners_local(half[1])]
    for link, pts in ((0, local[0]), (1, local[1]), (1, local[2])):
        world = centres[:, :, link, None, :] + np.einsum("kj,nfij->nfki", pts, rots[:, :, link])
        uv = camera.project(camera.world_to_camera(world))
        ext = (uv.max(-2) - uv.min(-2)).reshape(-1, 2).max(0)
        size = np.ceil((ext + 2 * SAMPLE_MARGIN_PX + 2) / 8) * 8
        out.append((int(min(size[0], camera.width)), int(min(size[1], camera.height))))
    return tuple(out)


def _window_origin(cu, cv, size, camera: Camera):
    """Top-left corner (u0, v0) of a size = (width, height) window centred on the points' box."""
    wu, wv = size
    u0 = jnp.clip(jnp.floor((cu.min() + cu.max()) / 2) - wu // 2, 0, camera.width - wu).astype(
        jnp.int32
    )
    v0 = jnp.clip(jnp.floor((cv.min() + cv.max()) / 2) - wv // 2, 0, camera.height - wv).astype(
        jnp.int32
    )
    return u0, v0


def _project_local(pts_local, c, r, camera: Camera):
    p = c + pts_local @ r.T
    return camera.fx * p[:, 0] / p[:, 2] + camera.cx, camera.fy * p[:, 1] / p[:, 2] + camera.cy


def _window_rays(u0, v0, size, camera: Camera):
    wu, wv = size
    rx = ((jnp.arange(wu, dtype=jnp.float32) + u0.astype(jnp.float32) - camera.cx) / camera.fx)[
        None, :
    ]  # [1, wu]
    ry = ((jnp.arange(wv, dtype=jnp.float32) + v0.astype(jnp.float32) - camera.cy) / camera.fy)[
        :, None
    ]  # [wv, 1]
    return rx, ry


def _box_window(c_world, rot_world, hs, size, camera: Camera):
    """Ray-cast one link box inside a ``size`` window around its projection.

    Returns the window origin (u0, v0), depth [wv, wu] (m, inf = miss), color [wv, wu, 3] and
    the box in the camera frame (centre, rotation). Written component by component (no tiny
    matmuls) so XLA fuses it into a few loops.
    """
    flip = jnp.array([1.0, -1.0, -1.0], jnp.float32)
    c = _to_cam(c_world, camera)
    r = rot_world * flip[:, None]  # columns: local axes in the camera frame
    cu, cv = _project_local(jnp.asarray(_UNIT_CORNERS) * hs, c, r, camera)
    u0, v0 = _window_origin(cu, cv, size, camera)
    rx, ry = _window_rays(u0, v0, size, camera)
    o = (-c) @ r  # camera origin, local
    d = [rx * r[0, k] + ry * r[1, k] + r[2, k] for k in range(3)]  # local ray direction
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
    light = jnp.asarray(LIGHT_CAM, jnp.float32)
    n_dot_l = sum(
        jnp.where(ax, -jnp.sign(d[k]), 0.0) * (r[:, k] @ light)
        for k, ax in enumerate((ax0, ax1, ax2))
    )
    shade = 0.35 + 0.65 * jnp.maximum(n_dot_l, 0.0)
    col = FINGER_RGB * shade[..., None]
    return u0, v0, jnp.where(hit, tmin, jnp.inf), col, c, r  # the ray's z component is 1: t = depth


def _marker_patch(c, r, hs, tex, u0, v0, size, psize, camera: Camera):
    """The marker patch of a distal link inside its box window (origin u0, v0; ``size``).

    Returns the patch sub-window's offset in the box window (du, dv), the patch mask [pv, pu] and
    its color [pv, pu]. The patch lies on the box's back face (local z = +hs[2]): a pixel shows it
    when the camera is on that face's outer side and the ray meets the face's plane inside the
    patch (on a convex box that is the entry point). The marker texture is sampled with 4 rays
    per pixel (box-filtered, perspective-correct), only in this ``psize`` sub-window.
    """
    geom = hand_mod.HAND
    m = tex.shape[-1]
    y_marker = geom.marker_offset_m - geom.outer_length_m / 2
    corners = jnp.asarray(_patch_corners_local(np.zeros(3))).at[:, 2].set(hs[2])
    pcu, pcv = _project_local(corners, c, r, camera)
    pu0, pv0 = _window_origin(pcu, pcv, psize, camera)
    du = jnp.clip(pu0 - u0, 0, size[0] - psize[0])
    dv = jnp.clip(pv0 - v0, 0, size[1] - psize[1])
    rx, ry = _window_rays(u0 + du, v0 + dv, psize, camera)
    o = (-c) @ r
    light = jnp.asarray(LIGHT_CAM, jnp.float32)
    shade = 0.35 + 0.65 * jnp.maximum(r[:, 2] @ light, 0.0)  # the back face's shade

    def plane_hit(sx, sy):
        ds = [sx * r[0, k] + sy * r[1, k] + r[2, k] for k in range(3)]
        ts = (hs[2] - o[2]) / jnp.where(jnp.abs(ds[2]) < 1e-9, 1e-9, ds[2])
        return o[0] + ts * ds[0], o[1] + ts * ds[1], ts

    px, py, ts = plane_hit(rx, ry)
    patch = (
        (o[2] > hs[2])
        & (ts > 0)
        & (jnp.abs(px) < geom.marker_patch_m / 2)
        & (jnp.abs(py - y_marker) < geom.marker_patch_m / 2)
    )
    value = 0.0
    for su, sv in ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)):
        qx, qy, _ = plane_hit(rx + su / camera.fx, ry + sv / camera.fy)
        mx = 0.5 - qx / MARKER_SIDE_M  # marker x = -local x (x = y cross z)
        my = 0.5 - (qy - y_marker) / MARKER_SIDE_M
        inside = (mx >= 0) & (mx < 1) & (my >= 0) & (my < 1)
        ci = jnp.clip((mx * m).astype(jnp.int32), 0, m - 1)
        ri = jnp.clip((my * m).astype(jnp.int32), 0, m - 1)
        value = value + jnp.where(inside, tex[ri, ci], 1.0)
    paper = (30.0 + 205.0 * value / 4.0) * (0.55 + 0.45 * shade)
    return du, dv, patch, paper


def _composite_fingers(joints, marker_tex, frame, camera: Camera, hand: hand_mod.HandGeometry):
    """Z-buffer the six finger boxes into ``frame`` [H, W, 4] (r, g, b, signed depth: negative =
    object pixel) window by window. A finger pixel wins over the object on a tie (the object mask
    is object < finger), over an earlier finger only when strictly nearer. One packed buffer, so
    each box is one in-place window update (separate depth / color / mask buffers made XLA copy
    all three full frames per box)."""
    centres, rots, half = hand_mod.finger_boxes(joints, hand)
    sizes = window_sizes(camera, hand)
    for link in range(2):
        size = sizes[link]
        fn = jax.vmap(partial(_box_window, size=size, camera=camera), in_axes=(0, 0, None))
        u0s, v0s, ds, cs, cc, rr = fn(centres[:, link], rots[:, link], half[link])
        if link == 1:
            pfn = jax.vmap(
                partial(_marker_patch, size=size, psize=sizes[2], camera=camera),
                in_axes=(0, 0, None, 0, 0, 0),
            )
            dus, dvs, patches, papers = pfn(cc, rr, half[link], marker_tex, u0s, v0s)
            pw, ph = sizes[2]

            def paint(fc, du, dv, patch, paper, pw=pw, ph=ph):  # the patch, into its box window
                sub = jax.lax.dynamic_slice(fc, (dv, du, 0), (ph, pw, 3))
                return jax.lax.dynamic_update_slice(
                    fc, jnp.where(patch[..., None], paper[..., None], sub), (dv, du, 0)
                )

            cs = jax.vmap(paint)(cs, dus, dvs, patches, papers)
        layer = jnp.concatenate([cs, ds[..., None]], -1)  # [3, wv, wu, 4]
        wu, wv = size

        def put(f, frame, layer=layer, u0s=u0s, v0s=v0s, wu=wu, wv=wv):
            # A loop, not unrolled: the windows are materialised before it, so each update is a
            # cheap in-place copy (unrolled, XLA fused the ray cast into the scalar update loop).
            old = jax.lax.dynamic_slice(frame, (v0s[f], u0s[f], 0), (wv, wu, 4))
            new = layer[f]
            front = jnp.where(
                old[..., 3] < 0, new[..., 3] <= -old[..., 3], new[..., 3] < old[..., 3]
            )
            return jax.lax.dynamic_update_slice(
                frame, jnp.where(front[..., None], new, old), (v0s[f], u0s[f], 0)
            )

        frame = jax.lax.fori_loop(0, 3, put, frame)
    return frame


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
    verts = _to_cam(positions_world, camera)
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
    frame = _composite_fingers(joints, scene.marker_tex, frame, camera, hand)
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

"""The object mesh's z-buffer: triangles rasterised in sub-tiles, in one jitted pass.

:func:`rasterize` draws the lattice's surface mesh (less the bottom face, which lies on the
palm) in ``SUB x SUB`` (8 px) sub-tiles: back faces and off-screen triangles are culled first,
each remaining triangle's bounding box (clipped to the frame) is cut into sub-tiles, those that
cannot overlap the triangle are dropped (conservative edge-function test), and only the kept ones
are drawn, ``BLOCK`` at a time in a ``while_loop`` (so the cost follows the visible, front-facing
area, not the triangle count times a fixed tile). A triangle may span up to ``2 * tile_size`` px
per axis (:func:`tile_size`: the largest triangle at rest + 30 %). Inside = screen-space edge
functions, each evaluated in a canonical orientation (lower to higher vertex id) so that
neighbours sharing an edge get exactly opposite values (watertight: no pixel on a shared edge is
dropped by both); depth = perspective-correct interpolation of 1/z (affine in screen space, exact
for a planar triangle), drawn between the camera's ``near_m`` and ``far_m``; a scatter-min
z-buffer on one int32 key, ``depth level << triangle bits | triangle`` (:func:`zbuffer_bits`: the
triangle id takes ceil(log2 F) bits, depth the other 31 - ceil(log2 F), quantised over [near,
far]; a mesh too large for ``MIN_DEPTH_BITS`` depth bits is refused with a ValueError).

Also here: the world-to-camera map in JAX (:func:`to_camera`) and the origin of a static window
centred on projected points (:func:`window_origin`), which the shading and the fingers' ray cast
(:mod:`deformjax.sim.fingers`) both use. No anti-aliasing: a pixel is inside or outside.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from deformjax.sim.camera import CAMERA, Camera

TILE = 16  # default raster tile (px); objects pass their own (tile_size)
SUB = 8  # raster sub-tile side (px)
BLOCK = 256  # sub-tiles per raster step
MIN_DEPTH_BITS = 12  # z-buffer: depth levels kept at the largest mesh (see zbuffer_bits)


def to_camera(p, camera: Camera):
    """World points [..., 3] (m) in the camera frame (jnp; :class:`Camera`'s extrinsics)."""
    return (p - jnp.asarray(camera.position_world, jnp.float32)) * jnp.array(
        [1.0, -1.0, -1.0], jnp.float32
    )


def window_origin(cu, cv, size, camera: Camera):
    """Top-left corner (u0, v0) of a size = (width, height) window centred on the points' box."""
    wu, wv = size
    u0 = jnp.clip(jnp.floor((cu.min() + cu.max()) / 2) - wu // 2, 0, camera.width - wu).astype(
        jnp.int32
    )
    v0 = jnp.clip(jnp.floor((cv.min() + cv.max()) / 2) - wv // 2, 0, camera.height - wv).astype(
        jnp.int32
    )
    return u0, v0


def tile_size(rest_world: np.ndarray, triangles: np.ndarray, camera: Camera = CAMERA) -> int:
    """Raster tile (px) for an object: its largest triangle's bounding box at rest, + 30 % for
    stretching and lifting, + 1 px."""
    p = camera.world_to_camera(np.asarray(rest_world, np.float64))
    uv = camera.project(p)[triangles]  # [F, 3, 2]
    extent = (uv.max(axis=1) - uv.min(axis=1)).max()
    return int(np.ceil(extent * 1.3)) + 1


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

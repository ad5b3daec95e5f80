"""The hand's fingers in the rendered frame: six oriented boxes with ArUco markers, ray-cast.

Each link box is ray-cast (slab method) inside a window around its projected bounding box
(:func:`_box_window`). The window sizes are static, from :func:`window_sizes`: the largest
projected box over the whole joint range of the object's hand (sampled from
``hand.finger_boxes``) + ``SAMPLE_MARGIN_PX``. The marker patch on the back of each distal link
(:func:`_marker_patch`) is textured from the ``cv2.aruco`` marker image with 4 rays per pixel
(box-filtered, perspective-correct), only inside a window around the projected patch.
:func:`composite_fingers` z-buffers the boxes into one packed [H, W, 4] frame (colour, signed
depth: negative = object pixel), so each box is one in-place window update. Shading: Lambert
from the scene's light ``LIGHT_CAM`` on the entering face, flat grey ``FINGER_RGB``.
"""

from __future__ import annotations

import functools
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from deformjax.sim import hand as hand_mod
from deformjax.sim.camera import CAMERA, LIGHT_CAM, Camera
from deformjax.sim.markers import MARKER_SIDE_M
from deformjax.sim.raster import to_camera, window_origin

FINGER_RGB = np.array([52.0, 54.0, 60.0])
SAMPLE_MARGIN_PX = 4  # finger windows: margin around the largest sampled box (px)


_UNIT_CORNERS = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T.astype(np.float32)


def patch_corners_local(half_outer):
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
    local = [_UNIT_CORNERS * half[0], _UNIT_CORNERS * half[1], patch_corners_local(half[1])]
    for link, pts in ((0, local[0]), (1, local[1]), (1, local[2])):
        world = centres[:, :, link, None, :] + np.einsum("kj,nfij->nfki", pts, rots[:, :, link])
        uv = camera.project(camera.world_to_camera(world))
        ext = (uv.max(-2) - uv.min(-2)).reshape(-1, 2).max(0)
        size = np.ceil((ext + 2 * SAMPLE_MARGIN_PX + 2) / 8) * 8
        out.append((int(min(size[0], camera.width)), int(min(size[1], camera.height))))
    return tuple(out)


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
    c = to_camera(c_world, camera)
    r = rot_world * flip[:, None]  # columns: local axes in the camera frame
    cu, cv = _project_local(jnp.asarray(_UNIT_CORNERS) * hs, c, r, camera)
    u0, v0 = window_origin(cu, cv, size, camera)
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
    corners = jnp.asarray(patch_corners_local(np.zeros(3))).at[:, 2].set(hs[2])
    pcu, pcv = _project_local(corners, c, r, camera)
    pu0, pv0 = window_origin(pcu, pcv, psize, camera)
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


def composite_fingers(joints, marker_tex, frame, camera: Camera, hand: hand_mod.HandGeometry):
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

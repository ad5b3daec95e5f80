"""Nodes moved by a flow field: one frame's predicted node positions, from arrays.

Beyond the thesis (its graphs follow the silhouette, not the material): the step
:class:`~deformjax.perception.flow.FlowPredictor` runs for every frame, on the flow fields of
:mod:`deformjax.perception.flow_field`. How the file is organised:

* :func:`fill_from_neighbours` -- nodes with no reliable motion of their own (failed check, off
  the new mask, no depth) take the mean displacement of their graph neighbours that have one,
  repeated hop by hop, so a covered region moves with the material around it; a component with
  no reliable node keeps its place (the thesis' step).
* 2-D graphs (pixels): :func:`carry_pixels` -- each node's pixel carried by the flow, checked
  (crop, forward-backward, the new mask), the rest filled from neighbours; optionally
  :func:`snap_to_mask`: a node still off the new frame's mask moves to the nearest object
  pixel, so the graph keeps no node on the finger or the background.
* 3-D graphs (camera-frame metres): :func:`carry_points` -- the node's pixel (:func:`project`)
  is carried by the flow and moved by the surface's 3-D displacement between the two pixels,
  the node keeping its offset from the surface. :func:`surface_depth` reads the object
  surface's depth at a sub-pixel point: a plane fitted to the object's depth pixels around it
  (mask, gate around their median), so neither one pixel's sensor noise nor a depth edge
  (finger in front, background behind a silhouette) enters the node's 3-D motion;
  :func:`surface_normals` gives the plane's normal.
* :func:`view_cosine` and :func:`fingertip_motion` -- two optional rules for nodes whose own
  flow is doubtful, both off by default because neither helped on the synthetic world
  (``docs/flow_tracking.md``): a node whose surface is seen edge-on moves with its neighbours;
  a covered node near a fingertip moves with the fingertip.

Node positions are never rounded: the flow is sampled bilinearly, the depth read from a plane
at the sub-pixel point. Departure from the plain carry ("flow at the node's pixel, depth at the
new pixel"), measured on the synthetic world with ground-truth material motion
(``experiments/flow_attribution.py``, ``docs/flow_tracking.md``): the depth is read from the
fitted surface at both ends of the motion rather than from single pixels.
"""

from __future__ import annotations

import numpy as np

from deformjax.perception.flow_field import FlowField, box_around, flow_reliable


def fill_from_neighbours(
    displacement: np.ndarray,
    reliable: np.ndarray,
    node_mask: np.ndarray,
    adjacency: np.ndarray,
) -> np.ndarray:
    """``[M, D]`` displacements where every active node without a reliable one takes the mean of
    its graph neighbours' that have one, hop by hop (a node filled at hop k is a source at hop
    k + 1); a node no reliable node reaches gets 0 (it keeps its place).
    """
    disp = np.where(reliable[:, None], np.asarray(displacement, np.float64), 0.0)
    known = np.asarray(reliable, bool) & np.asarray(node_mask, bool)
    adj = np.asarray(adjacency, bool) & node_mask[None, :] & node_mask[:, None]
    todo = node_mask & ~known
    while todo.any():
        counts = adj[todo] @ known.astype(np.float64)
        ready = counts > 0
        if not ready.any():
            break
        sums = adj[todo][ready].astype(np.float64) @ np.where(known[:, None], disp, 0.0)
        idx = np.flatnonzero(todo)[ready]
        disp[idx] = sums / counts[ready][:, None]
        known[idx] = True
        todo[idx] = False
    return np.where(node_mask[:, None], disp, 0.0).astype(np.float32)


def _on_mask(mask: np.ndarray | None, uv: np.ndarray) -> np.ndarray:
    if mask is None:
        return np.ones(uv.shape[0], bool)
    h, w = mask.shape
    ij = np.rint(np.nan_to_num(uv, nan=-1.0)).astype(int)
    inside = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < w) & (ij[:, 1] < h)
    out = np.zeros(uv.shape[0], bool)
    out[inside] = mask[ij[inside, 1], ij[inside, 0]]
    return out


def _pixel_motion(uv, node_mask, forward, backward, next_mask):
    """Flow at the nodes' pixels and whether to trust it (in the crop, forward-backward, mask)."""
    disp, reliable = forward.sample(uv)
    if backward is not None:
        back, back_inside = backward.sample(uv + disp)
        reliable &= back_inside & flow_reliable(disp, back)
    reliable &= _on_mask(next_mask, uv + disp)
    return disp, reliable & node_mask


def snap_to_mask(uv: np.ndarray, node_mask: np.ndarray, mask: np.ndarray, margin_px: float = 8.0):
    """``uv [M, 2]`` with every active node whose pixel is off ``mask [H, W]`` moved to the
    nearest mask pixel (exact Euclidean, ``scipy.ndimage.distance_transform_edt``, on the nodes'
    bounding box plus ``margin_px``); nodes with no mask pixel in that box stay."""
    from scipy import ndimage

    uv = np.array(uv, np.float64)
    off = node_mask & ~_on_mask(mask, uv)
    if not off.any():
        return uv
    x0, y0, x1, y1 = box_around(uv[node_mask], mask.shape, margin_px)
    crop = np.asarray(mask, bool)[y0:y1, x0:x1]
    if not crop.any():
        return uv
    _, (rows, cols) = ndimage.distance_transform_edt(~crop, return_indices=True)
    ij = np.rint(uv[off]).astype(int)
    c = np.clip(ij[:, 0] - x0, 0, crop.shape[1] - 1)
    r = np.clip(ij[:, 1] - y0, 0, crop.shape[0] - 1)
    uv[off] = np.column_stack([cols[r, c] + x0, rows[r, c] + y0])
    return uv


def carry_pixels(
    uv: np.ndarray,
    node_mask: np.ndarray,
    adjacency: np.ndarray,
    forward: FlowField,
    backward: FlowField | None = None,
    next_mask: np.ndarray | None = None,
    snap: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """One frame's prediction for a 2-D graph in pixels -> ``(predicted [M, 2], reliable [M])``.

    ``uv [M, 2]`` node pixels on the first frame, ``forward`` the flow first -> second,
    ``backward`` second -> first (``None`` skips the forward-backward check), ``next_mask`` the
    object mask ``[H, W]`` of the second frame (``None`` skips the check that the carried pixel
    lands on the object). Unreliable nodes move with their neighbours
    (:func:`fill_from_neighbours`). ``snap`` (needs ``next_mask``): a node that still ends off
    the object moves to its nearest object pixel (:func:`snap_to_mask`), so no node is left on
    the background or the finger for ADAPTATION, which may not run when QE is within QE_max.
    """
    uv = np.asarray(uv, np.float64)
    node_mask = np.asarray(node_mask, bool)
    disp, reliable = _pixel_motion(uv, node_mask, forward, backward, next_mask)
    return _fill_pixels(uv, node_mask, adjacency, disp, reliable, next_mask, snap), reliable


def _fill_pixels(uv, node_mask, adjacency, disp, reliable, next_mask, snap):
    """The 2-D prediction from the nodes' own displacements ``disp [M, 2]`` where ``reliable``:
    the rest filled from their neighbours, then (``snap``) moved onto ``next_mask``."""
    disp = fill_from_neighbours(disp, reliable, node_mask, adjacency)
    predicted = uv + disp
    if snap and next_mask is not None:
        predicted = snap_to_mask(predicted, node_mask, next_mask)
    return predicted.astype(np.float32)


def project(xyz: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera-frame points ``[K, 3]`` (m, z forward) to pixels ``[K, 2]``."""
    k = np.asarray(intrinsics, np.float64)
    z = np.where(xyz[:, 2] > 0, xyz[:, 2], np.nan)
    return np.stack([k[0, 0] * xyz[:, 0] / z + k[0, 2], k[1, 1] * xyz[:, 1] / z + k[1, 2]], axis=1)


LIFTS = ("surface", "pixel")
"""How :func:`carry_points` reads the surface's depth at a pixel: ``"surface"`` (default) fits a
plane to the object's depth around it (:func:`surface_depth`); ``"pixel"`` reads the one nearest
depth pixel, noise, dropouts, the finger and the background behind a silhouette included."""

SURFACE_WINDOW_PX = 7
SURFACE_GATE_M = 0.01
SURFACE_MIN_PIXELS = 6


def _pixel_depth(uv, depth, depth_scale):
    """Depth (m) of the pixel nearest to each of ``uv [K, 2]``; NaN off the image or missing."""
    h, w = depth.shape
    ij = np.rint(np.nan_to_num(uv, nan=-1.0)).astype(int)
    inside = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < w) & (ij[:, 1] < h)
    z = np.full(uv.shape[0], np.nan)
    z[inside] = depth[ij[inside, 1], ij[inside, 0]].astype(np.float64) * depth_scale
    z[z <= 0] = np.nan
    return z


def surface_depth(
    uv: np.ndarray,
    depth: np.ndarray,
    depth_scale: float,
    mask: np.ndarray | None = None,
    window_px: int = SURFACE_WINDOW_PX,
    gate_m: float = SURFACE_GATE_M,
    min_pixels: int = SURFACE_MIN_PIXELS,
    slope: bool = False,
) -> np.ndarray:
    """The object surface's depth (m) at sub-pixel points ``uv [K, 2]`` -> ``[K]`` (NaN: none);
    with ``slope``, ``[K, 3]``: the depth and its slopes ``dz/du, dz/dv`` (m per px).

    In the ``window_px`` square around each point, the depth pixels that are valid (non-zero),
    on the object (``mask [H, W]``, when given) and within ``gate_m`` of their median (so a
    finger in front of the surface or the background behind a silhouette is left out) are
    fitted with a plane ``z = a + b du + c dv`` by least squares, evaluated at the point itself;
    with fewer than ``min_pixels`` such pixels there is no depth. A single depth pixel would put
    its sensor noise, its rounding to the pixel grid and every depth edge into the motion; the
    plane averages the noise over the window and follows the surface's slope to the sub-pixel.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be one frame [H, W], got shape {depth.shape}")
    if mask is not None and np.shape(mask) != depth.shape:
        raise ValueError(
            f"the object mask is {np.shape(mask)} but the depth frame {depth.shape}: pass the "
            "mask of the same (aligned) frame"
        )
    h, w = depth.shape
    uv = np.asarray(uv, np.float64)
    r = int(window_px) // 2
    off = np.arange(-r, r + 1)
    dv, du = (g.ravel() for g in np.meshgrid(off, off, indexing="ij"))  # [W2]
    centre = np.rint(np.nan_to_num(uv, nan=-1e6, posinf=-1e6, neginf=-1e6)).astype(np.int64)
    cols, rows = centre[:, :1] + du[None], centre[:, 1:] + dv[None]  # [K, W2]
    ok = (cols >= 0) & (rows >= 0) & (cols < w) & (rows < h)
    ok &= np.all(np.isfinite(uv), axis=1)[:, None]
    cc, rr = np.clip(cols, 0, w - 1), np.clip(rows, 0, h - 1)
    z = depth[rr, cc].astype(np.float64) * depth_scale
    ok &= z > 0
    if mask is not None:
        ok &= np.asarray(mask, bool)[rr, cc]
    # a window with no object depth: NaN, no depth (its rows left out of nanmedian, which warns
    # on an all-NaN row; a warnings filter is process-wide, not safe in tracks built in threads)
    med = np.full(z.shape[0], np.nan)
    any_ok = ok.any(axis=1)
    if any_ok.any():
        med[any_ok] = np.nanmedian(np.where(ok[any_ok], z[any_ok], np.nan), axis=1)
    with np.errstate(invalid="ignore"):
        ok &= np.abs(z - med[:, None]) <= gate_m
    # weighted least squares of the plane, in coordinates centred on the point itself
    x = np.where(ok, cols - np.nan_to_num(uv[:, :1]), 0.0)
    y = np.where(ok, rows - np.nan_to_num(uv[:, 1:]), 0.0)
    wgt = ok.astype(np.float64)
    basis = np.stack([np.ones_like(x), x, y], axis=-1)  # [K, W2, 3]
    ata = np.einsum("kni,kn,knj->kij", basis, wgt, basis)
    atb = np.einsum("kni,kn,kn->ki", basis, wgt, np.where(ok, z, 0.0))
    count = ok.sum(axis=1)
    solvable = (count >= min_pixels) & (np.abs(np.linalg.det(ata)) > 1e-9)
    out = np.full((uv.shape[0], 3), np.nan)  # z, dz/du, dz/dv
    if solvable.any():
        out[solvable] = np.linalg.solve(ata[solvable], atb[solvable][..., None])[..., 0]
    # a window whose pixels lie on one line (a one-pixel-wide sliver) has no plane: its mean
    flat = (count >= min_pixels) & ~solvable
    out[flat, 0] = np.where(ok[flat], z[flat], 0.0).sum(1) / count[flat]
    return out if slope else out[:, 0]


def surface_normals(uv, plane, intrinsics) -> np.ndarray:
    """Unit normals ``[K, 3]`` (camera frame) of the surface planes ``plane [K, 3]`` (``z, dz/du,
    dz/dv`` from :func:`surface_depth` with ``slope=True``) at pixels ``uv [K, 2]``: the cross
    product of the lifted surface's tangents along u and v. NaN where there is no plane."""
    k = np.asarray(intrinsics, np.float64)
    z, bu, bv = plane[:, 0], plane[:, 1], plane[:, 2]
    xu, yv = (uv[:, 0] - k[0, 2]) / k[0, 0], (uv[:, 1] - k[1, 2]) / k[1, 1]
    tu = np.stack([z / k[0, 0] + xu * bu, yv * bu, bu], axis=1)
    tv = np.stack([xu * bv, z / k[1, 1] + yv * bv, bv], axis=1)
    n = np.cross(tu, tv)
    with np.errstate(invalid="ignore", divide="ignore"):
        return n / np.linalg.norm(n, axis=1, keepdims=True)


def view_cosine(uv, plane, intrinsics) -> np.ndarray:
    """``[K]`` |cos| of the angle between the surface normal (:func:`surface_normals` of
    ``plane``) and the view ray through each pixel of ``uv [K, 2]``: 1 facing the camera, 0
    edge-on (a silhouette); NaN where there is no plane."""
    k = np.asarray(intrinsics, np.float64)
    ray = np.stack(
        [(uv[:, 0] - k[0, 2]) / k[0, 0], (uv[:, 1] - k[1, 2]) / k[1, 1], np.ones(len(uv))], 1
    )
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    return np.abs(np.sum(surface_normals(uv, plane, intrinsics) * ray, axis=1))


def _lift(uv, z, intrinsics):
    """Camera-frame points ``[K, 3]`` at pixels ``uv [K, 2]`` with depths ``z [K]`` (m)."""
    k = np.asarray(intrinsics, np.float64)
    x = (uv[:, 0] - k[0, 2]) * z / k[0, 0]
    y = (uv[:, 1] - k[1, 2]) * z / k[1, 1]
    return np.stack([x, y, z], axis=1)


FINGERTIP_RADIUS_M = 0.03
"""How far from a fingertip (its marker's centre, on the back of the fingertip) a covered node
still moves with it: the fingertips are about 2 cm thick, and the material they press lies
against their front."""


def fingertip_motion(xyz, motion, candidates, first, second, radius_m=FINGERTIP_RADIUS_M):
    """``(motion [M, 3], pressed [M] bool)``: every ``candidates`` node within ``radius_m`` of
    a fingertip ``first [F, 3]`` (camera frame, m) takes the nearest fingertip's displacement
    ``second - first``; other rows unchanged. Fingertips with a non-finite position are
    ignored (a marker not seen)."""
    first, second = np.asarray(first, np.float64), np.asarray(second, np.float64)
    if first.shape != second.shape or first.ndim != 2 or first.shape[1] != 3:
        raise ValueError(
            f"fingertips must be two [F, 3] arrays (camera frame, m), got {first.shape} and "
            f"{second.shape}"
        )
    motion = np.array(motion, np.float64)
    seen = np.all(np.isfinite(first), 1) & np.all(np.isfinite(second), 1)
    pressed = np.zeros(len(xyz), bool)
    if not seen.any() or not np.any(candidates):
        return motion, pressed
    d = np.linalg.norm(np.asarray(xyz, np.float64)[:, None] - first[seen][None], axis=-1)
    near = np.argmin(d, axis=1)
    pressed = np.asarray(candidates, bool) & (d[np.arange(len(xyz)), near] <= radius_m)
    motion[pressed] = (second[seen] - first[seen])[near[pressed]]
    return motion, pressed


def carry_points(
    xyz: np.ndarray,
    node_mask: np.ndarray,
    adjacency: np.ndarray,
    forward: FlowField,
    backward: FlowField | None,
    depth_first: np.ndarray,
    depth_second: np.ndarray,
    intrinsics: np.ndarray,
    depth_scale: float,
    next_mask: np.ndarray | None = None,
    first_mask: np.ndarray | None = None,
    lift: str = "surface",
    grazing_cos: float = 0.0,
    fingertips: tuple[np.ndarray, np.ndarray] | None = None,
    fingertip_radius_m: float = FINGERTIP_RADIUS_M,
) -> tuple[np.ndarray, np.ndarray]:
    """One frame's prediction for a 3-D graph (camera frame, m) -> ``(predicted [M, 3],
    reliable [M])``.

    Each node is projected to its pixel ``uv``, carried by the flow to ``uv'``, and moved by the
    3-D displacement of the surface between the two pixels, ``lift(uv', z_second) - lift(uv,
    z_first)`` (so a node keeps its offset from the surface). ``lift="surface"`` (default) reads
    ``z`` as a plane fitted to the object's depth around the pixel (:func:`surface_depth`, on
    ``first_mask`` / ``next_mask`` when given); ``"pixel"`` from the one nearest depth pixel at
    each end, which lets every frame's sensor noise and every depth edge (a finger in front, the
    background behind a silhouette) into the motion. A node without depth at either end, or
    whose surface moves more than ``SURFACE_GATE_M`` in depth between the frames, is
    unreliable and moves with its neighbours, like one that fails the flow checks.

    ``grazing_cos > 0`` (surface lift only): a node whose surface, seen at its first pixel, is
    nearly edge-on (the cosine between the fitted plane's normal and the view ray below
    ``grazing_cos``) is unreliable too and moves with its neighbours: near a silhouette the image
    motion is the contour's, foreshortened, not the material's.

    ``fingertips = (first [F, 3], second [F, 3])``: the manipulator's fingertip positions
    (camera frame, m) on the two frames. A node without reliable motion of its own within
    ``fingertip_radius_m`` of a fingertip on the first frame moves with that fingertip's
    displacement (the fingertip presses the material under it, which the finger covers from the
    camera) before the rest are filled from their neighbours, which do not dent with it.
    """
    xyz = np.asarray(xyz, np.float64)
    node_mask = np.asarray(node_mask, bool)
    motion, reliable = _surface_motion(
        xyz, node_mask, forward, backward, depth_first, depth_second, intrinsics, depth_scale,
        next_mask, first_mask, lift, grazing_cos,
    )  # fmt: skip
    return _fill_points(
        xyz, node_mask, adjacency, motion, reliable, fingertips, fingertip_radius_m
    ), reliable


def _surface_motion(
    xyz, node_mask, forward, backward, depth_first, depth_second, intrinsics, depth_scale,
    next_mask, first_mask, lift, grazing_cos,
):  # fmt: skip
    """Each node's own 3-D motion ``[M, 3]`` and whether to trust it (:func:`carry_points`)."""
    if lift not in LIFTS:
        raise ValueError(f"lift must be one of {LIFTS}, got {lift!r}")
    uv = project(xyz, intrinsics)
    disp_px, reliable = _pixel_motion(uv, node_mask, forward, backward, next_mask)
    if lift == "pixel":
        z0 = _pixel_depth(uv, np.asarray(depth_first), depth_scale)
        z1 = _pixel_depth(uv + disp_px, np.asarray(depth_second), depth_scale)
    else:
        plane = surface_depth(uv, depth_first, depth_scale, first_mask, slope=True)
        z0 = plane[:, 0]
        z1 = surface_depth(uv + disp_px, depth_second, depth_scale, next_mask)
        if grazing_cos > 0:
            reliable &= ~(view_cosine(uv, plane, intrinsics) < grazing_cos)
        with np.errstate(invalid="ignore"):
            reliable &= np.abs(z1 - z0) <= SURFACE_GATE_M
    motion = _lift(uv + disp_px, z1, intrinsics) - _lift(uv, z0, intrinsics)
    reliable &= np.all(np.isfinite(motion), axis=1)
    return motion, reliable


def _fill_points(xyz, node_mask, adjacency, motion, reliable, fingertips, fingertip_radius_m):
    """The 3-D prediction from the nodes' own motion ``[M, 3]`` where ``reliable``: covered nodes
    near a fingertip moved with it (``fingertips``), the rest filled from their neighbours."""
    known = reliable
    if fingertips is not None:
        motion, pressed = fingertip_motion(
            xyz, motion, node_mask & ~reliable, *fingertips, radius_m=fingertip_radius_m
        )
        known = reliable | pressed
    motion = fill_from_neighbours(np.nan_to_num(motion), known, node_mask, adjacency)
    return (xyz + motion).astype(np.float32)

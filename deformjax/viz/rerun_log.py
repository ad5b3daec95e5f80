"""A :class:`~deformjax.viz.scene.Scene` as a Rerun recording (``.rrd``), one frame at a time.

Timelines: ``frame`` (the frame index) and ``time`` (seconds, ``frame * dt``). Everything is in
the camera frame, which is the 3-D space's root (``world``, x right, y down, z forward: OpenCV's
convention, ``ViewCoordinates.RDF``). Entities:

=====================================  =========================================================
``world/camera``                       the pinhole model (intrinsics, image size), static
``world/camera/image``                 the colour frame, JPEG-compressed (``jpeg_quality``)
``world/depth_camera/depth``           the depth frame (PNG, 16 bit), every ``depth_stride``-th
                                       pixel in mm steps of ``depth_step_mm``, under its own
                                       pinhole (the colour camera's, scaled by the stride)
``world/camera/mask``                  the object mask (segmentation image, class 1 = object)
``world/camera/image/graph/<track>``   the graph in the image: 2-D tracks as they are, 3-D
                                       tracks projected with the pinhole model
``world/camera/image/finger``,
``world/camera/image/labels``          real recordings: the finger's ball, the contour labels
``world/cloud``                        the object's point cloud (subsampled to ``max_points``)
``world/material``                     the material ground truth (synthetic particles)
``world/graph/<track>/nodes|edges``    the graph: nodes coloured by slot id (a stable palette,
                                       :mod:`deformjax.viz.palette`), edges as line strips
``world/fingertips/<k>``               fingertip marker poses (transform + axes) and the
                                       2.3 cm contact spheres
``world/contacts/<track>``             contact edges: fingertip -> object node within the radius
``world/rollout/<model>/T<T>``         a model's predicted nodes beside the observed graph
                                       (a 2-D rollout: ``world/camera/image/rollout/...``)
``metrics/...``                        per-frame scalars: QE, node count, rollout RMSE (mm for
                                       3-D tracks, px for 2-D ones: ``rollout_rmse_px``)
=====================================  =========================================================

The slot palette is logged once as an annotation context on ``world`` (class id = slot id), so
the viewer names each node ("slot 12") and colours it the same in every frame and every view.

Sizes (departures from logging the raw frames, all in the viewer's interest): colour frames go
in as JPEG; depth as PNG after two reductions, since a rendered depth frame's sensor noise makes a
full-resolution, full-precision PNG about 10 times the JPEG (an 800-frame trajectory would be
~240 MB of depth alone): every second pixel (``depth_stride=2``, nearest, so object and
background depths never mix at the silhouette) in 1 mm steps (``depth_step_mm=1``). Geometry is
never reduced: the cloud (subsampled to ``max_points``) carries the measurement at full
precision. ``depth_stride=1, depth_step_mm=0`` logs the depth frame as it is. Clouds and
particles are subsampled by a seeded random choice (the same particles every frame). An
800-frame 640x480 trajectory with every frame then stays under 100 MB.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from deformjax.tracks import Tracks
from deformjax.viz.palette import slot_colors
from deformjax.viz.scene import Scene

INSTALL_HINT = 'pip install -e ".[viz]"  (or: pip install "rerun-sdk>=0.46")'


class VizUnavailable(ImportError):
    """The optional ``viz`` extra (rerun-sdk) is not installed; the message says what to run."""


def require_rerun():
    """``import rerun``, or :class:`VizUnavailable` saying how to install it."""
    try:
        import rerun as rr
    except ImportError as err:
        raise VizUnavailable(
            f"writing Rerun recordings needs the optional extra 'viz' (rerun-sdk): {INSTALL_HINT}"
        ) from err
    return rr


def project(points: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of camera-frame ``points [..., 3]`` (m) to pixels ``[..., 2]`` and
    whether each point is in front of the camera (z > 0)."""
    p = np.asarray(points, np.float64)
    z = p[..., 2]
    front = z > 1e-9
    zs = np.where(front, z, 1.0)
    K = np.asarray(intrinsics, np.float64)
    u = K[0, 0] * p[..., 0] / zs + K[0, 2]
    v = K[1, 1] * p[..., 1] / zs + K[1, 2]
    return np.stack([u, v], -1), front


def graph_edges(adjacency: np.ndarray, node_mask: np.ndarray) -> np.ndarray:
    """``[E, 2]`` slot pairs (i < j) of the edges between present nodes."""
    on = np.asarray(node_mask, bool)
    adj = np.asarray(adjacency, bool) & on[:, None] & on[None, :]
    return np.argwhere(np.triu(adj, 1))


def contact_pairs(
    fingertips: np.ndarray, valid: np.ndarray, positions: np.ndarray, node_mask, radius_m: float
) -> np.ndarray:
    """``[C, 2]`` (fingertip k, node slot i) with node i inside fingertip k's contact sphere: the
    directed contact edges fingertip -> object of the dynamics graph (thesis Section 4.2)."""
    tips = np.asarray(fingertips, np.float64)[:, :3]
    d = np.linalg.norm(tips[:, None, :] - np.asarray(positions, np.float64)[None], axis=-1)
    hit = (d < radius_m) & np.asarray(valid, bool)[:, None] & np.asarray(node_mask, bool)[None]
    return np.argwhere(hit)


def _subsample(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    return np.arange(n) if n <= k else np.sort(rng.choice(n, k, replace=False))


def _strips(pos: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    return (
        np.stack([pos[pairs[:, 0]], pos[pairs[:, 1]]], axis=1)
        if len(pairs)
        else np.zeros((0, 2, pos.shape[-1]))
    )


class RerunLogger:
    """Writes a scene into one recording stream (file sink; optional viewer / web viewer)."""

    def __init__(
        self,
        rec,
        scene: Scene,
        max_points: int,
        jpeg_quality: int,
        seed: int,
        depth_stride: int = 2,
        depth_step_mm: float = 1.0,
    ):
        self.rr = require_rerun()
        self.rec, self.scene = rec, scene
        self.max_points, self.jpeg_quality = int(max_points), int(jpeg_quality)
        self.depth_stride, self.depth_step_mm = int(depth_stride), float(depth_step_mm)
        if self.depth_stride < 1 or self.depth_step_mm < 0:
            raise ValueError("depth_stride must be >= 1 and depth_step_mm >= 0")
        self.rng = np.random.default_rng(seed)

    # -- static content ------------------------------------------------------------------------
    def log_static(self) -> None:
        rr, rec, s = self.rr, self.rec, self.scene
        rec.log("world", rr.ViewCoordinates.RDF, static=True)
        M = max([t.positions.shape[1] for t in s.tracks.values()] + [0])
        if M:
            colors = slot_colors(M)
            rec.log(
                "world",
                rr.AnnotationContext(
                    [
                        rr.AnnotationInfo(id=i, label=f"slot {i}", color=tuple(colors[i]))
                        for i in range(M)
                    ]
                ),
                static=True,
            )
        if s.intrinsics is not None and s.image_size is not None:
            rec.log(
                "world/camera",
                rr.Pinhole(
                    image_from_camera=np.asarray(s.intrinsics, np.float32),
                    resolution=[int(s.image_size[0]), int(s.image_size[1])],
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=0.1,
                ),
                static=True,
            )
            k = self.depth_stride
            K = np.asarray(s.intrinsics, np.float64).copy()
            K[:2] /= k  # pixel u' = u / k of the strided image
            rec.log(
                "world/depth_camera",
                rr.Pinhole(
                    image_from_camera=K.astype(np.float32),
                    resolution=[-(-int(s.image_size[0]) // k), -(-int(s.image_size[1]) // k)],
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=0.1,
                ),
                static=True,
            )
        rec.log(
            "world/camera/mask",
            rr.AnnotationContext(
                [
                    rr.AnnotationInfo(id=0, label="background", color=(0, 0, 0, 0)),
                    rr.AnnotationInfo(id=1, label="object", color=(255, 0, 255, 110)),
                ]
            ),
            static=True,
        )
        for label in s.tracks:
            rec.log(f"metrics/qe/{label}", rr.SeriesLines(names=f"QE {label}"), static=True)
            rec.log(f"metrics/nodes/{label}", rr.SeriesLines(names=f"nodes {label}"), static=True)
        for r in s.rollouts:
            path, _, unit = _rmse_series(s, r)
            rec.log(
                path, rr.SeriesLines(names=f"{r.model} T={r.period} RMSE ({unit})"), static=True
            )

    # -- per frame -----------------------------------------------------------------------------
    def set_frame(self, t: int) -> None:
        self.rec.set_time("frame", sequence=int(t))
        self.rec.set_time("time", duration=float(t) * self.scene.dt)

    def log_images(self, t: int, rgb: np.ndarray, depth: np.ndarray | None) -> None:
        import cv2

        rr, rec, s = self.rr, self.rec, self.scene
        self.set_frame(t)
        ok, jpg = cv2.imencode(
            ".jpg",
            cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR),
            [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality],
        )
        if ok:
            rec.log(
                "world/camera/image",
                rr.EncodedImage(contents=jpg.tobytes(), media_type="image/jpeg"),
            )
        if depth is not None and s.depth_scale and s.intrinsics is not None:
            d = np.asarray(depth, np.uint16)[:: self.depth_stride, :: self.depth_stride]
            units_per_m = 1.0 / s.depth_scale
            if self.depth_step_mm > 0:
                step = self.depth_step_mm * 1e-3 / s.depth_scale  # depth units per step
                d = np.round(d / step).astype(np.uint16)  # 0 (no measurement) stays 0
                units_per_m /= step
            ok, png = cv2.imencode(".png", d)
            if ok:
                rec.log(
                    "world/depth_camera/depth",
                    rr.EncodedDepthImage(
                        blob=png.tobytes(), media_type="image/png", meter=units_per_m
                    ),
                )

    def log_frame(self, t: int) -> None:
        rr, rec, s = self.rr, self.rec, self.scene
        self.set_frame(t)
        if s.object_mask is not None:
            m = s.object_mask(t)
            if m is not None:
                rec.log("world/camera/mask", rr.SegmentationImage(np.asarray(m, np.uint8)))
        if s.cloud is not None:
            pts = np.asarray(s.cloud[t])[np.asarray(s.cloud_mask[t], bool)]
            pts = pts[_subsample(len(pts), self.max_points, self.rng)]
            rec.log("world/cloud", rr.Points3D(pts, radii=0.0008, colors=(150, 150, 150)))
        if s.particles is not None:
            p = np.asarray(s.particles[t])
            if not hasattr(self, "_particle_ids"):
                # the same particles every frame, so a particle's motion can be followed
                self._particle_ids = _subsample(len(p), self.max_points, self.rng)
            rec.log(
                "world/material",
                rr.Points3D(p[self._particle_ids], radii=0.0006, colors=(90, 160, 255)),
            )
        if s.fingertips is not None:
            self._log_fingertips(t)
        for label, tracks in s.tracks.items():
            self._log_graph(t, label, tracks)
        for r in s.rollouts:
            self._log_rollout(t, r)
        if s.finger_px is not None:
            rec.log(
                "world/camera/image/finger",
                rr.Points2D(
                    s.finger_px[t : t + 1],
                    radii=float(s.finger_radius_px or 5.0),
                    colors=(255, 60, 60, 90),
                    labels="finger",
                ),
            )
        if s.labels_px is not None:
            poly = np.asarray(s.labels_px[t])
            rec.log(
                "world/camera/image/labels",
                rr.LineStrips2D([np.concatenate([poly, poly[:1]])], colors=(255, 255, 255)),
            )

    def _log_fingertips(self, t: int) -> None:
        rr, rec, s = self.rr, self.rec, self.scene
        tips = np.asarray(s.fingertips[t], np.float64)
        valid = np.ones(3, bool) if s.fingertip_valid is None else np.asarray(s.fingertip_valid[t])
        for k in range(tips.shape[0]):
            w, x, y, z = tips[k, 3:7]
            rec.log(
                f"world/fingertips/{k + 1}",
                rr.Transform3D(
                    translation=tips[k, :3], quaternion=rr.Quaternion(xyzw=[x, y, z, w])
                ),
                rr.TransformAxes3D(0.015),
            )
        rec.log(
            "world/fingertips/contact_region",
            rr.Ellipsoids3D(
                centers=tips[valid, :3],
                half_sizes=np.full((int(valid.sum()), 3), s.contact_radius_m),
                colors=(255, 200, 0, 60),
                fill_mode="majorwireframe",
                labels=[f"finger {k + 1}" for k in np.flatnonzero(valid)],
            ),
        )
        for label, tracks in s.tracks.items():
            if tracks.positions.shape[2] != 3:
                continue
            pos = tracks.positions[t]
            pairs = contact_pairs(tips, valid, pos, tracks.node_mask[t], s.contact_radius_m)
            strips = np.stack([tips[pairs[:, 0], :3], pos[pairs[:, 1]]], 1) if len(pairs) else []
            rec.log(
                f"world/contacts/{label}",
                rr.LineStrips3D(strips, colors=(255, 200, 0), radii=0.0004),
            )

    def _log_graph(self, t: int, label: str, tracks: Tracks) -> None:
        rr, rec, s = self.rr, self.rec, self.scene
        on = np.asarray(tracks.node_mask[t], bool)
        ids = np.flatnonzero(on)
        pos = np.asarray(tracks.positions[t], np.float64)
        pairs = graph_edges(tracks.adjacency[t], on)
        if pos.shape[1] == 3:
            rec.log(
                f"world/graph/{label}/nodes",
                rr.Points3D(pos[ids], class_ids=ids, radii=0.0018),
            )
            rec.log(
                f"world/graph/{label}/edges",
                rr.LineStrips3D(_strips(pos, pairs), colors=(230, 230, 230), radii=0.0004),
            )
            if s.intrinsics is not None:
                px, front = project(pos, s.intrinsics)
                ids = ids[front[ids]]
                pairs = pairs[front[pairs[:, 0]] & front[pairs[:, 1]]]
                pos = px
            else:
                pos = None
        if pos is not None:
            rec.log(
                f"world/camera/image/graph/{label}/nodes",
                rr.Points2D(pos[ids], class_ids=ids, radii=3.0),
            )
            rec.log(
                f"world/camera/image/graph/{label}/edges",
                rr.LineStrips2D(_strips(pos, pairs), colors=(255, 255, 0), radii=0.8),
            )
        rec.log(f"metrics/qe/{label}", rr.Scalars(float(tracks.qe[t])))
        rec.log(f"metrics/nodes/{label}", rr.Scalars(float(on.sum())))

    def _log_rollout(self, t: int, r) -> None:
        rr, rec, s = self.rr, self.rec, self.scene
        if r.rmse_m is not None and t < len(r.rmse_m) and np.isfinite(r.rmse_m[t]):
            path, scale, _ = _rmse_series(s, r)
            rec.log(path, rr.Scalars(scale * float(r.rmse_m[t])))
        if r.positions is None or t >= len(r.positions):
            return
        pos = np.asarray(r.positions[t], np.float64)
        src = s.tracks.get(r.source) if r.source else None
        on = (
            np.asarray(src.node_mask[t][: pos.shape[0]], bool)
            if src is not None
            else np.isfinite(pos).all(1)
        )
        ids = np.flatnonzero(on & np.isfinite(pos).all(1))
        planar = pos.shape[1] == 2  # a 2-D track's rollout, in the image's pixels
        path = f"world/{'camera/image/' if planar else ''}rollout/{r.model}/T{r.period}"
        points, strips = (
            (rr.Points2D, rr.LineStrips2D) if planar else (rr.Points3D, rr.LineStrips3D)
        )
        node_r, edge_r = (2.5, 0.8) if planar else (0.0014, 0.0003)
        rec.log(f"{path}/nodes", points(pos[ids], class_ids=ids, radii=node_r))
        if src is not None:
            pairs = graph_edges(src.adjacency[t][: pos.shape[0], : pos.shape[0]], on)
            pairs = pairs[np.isfinite(pos[pairs]).all((1, 2))] if len(pairs) else pairs
            rec.log(
                f"{path}/edges",
                strips(_strips(pos, pairs), colors=(255, 140, 0), radii=edge_r),
            )


def _rmse_series(scene: Scene, r) -> tuple[str, float, str]:
    """The metrics entity, the scale and the unit of a rollout's RMSE curve: millimetres for a
    track in metres, the track's own unit (pixels) for a 2-D one."""
    src = scene.tracks.get(r.source) if r.source else None
    units = src.units if src is not None else ("m" if r.positions is None else None)
    if units is None and r.positions is not None:
        units = "m" if np.asarray(r.positions).shape[-1] == 3 else "px"
    if units in (None, "m"):
        return f"metrics/rollout_rmse_mm/{r.model}/T{r.period}", 1e3, "mm"
    return f"metrics/rollout_rmse_{units}/{r.model}/T{r.period}", 1.0, units


def log_scene(
    scene: Scene,
    out: str | os.PathLike,
    *,
    max_points: int = 2048,
    jpeg_quality: int = 80,
    depth_stride: int = 2,
    depth_step_mm: float = 1.0,
    seed: int = 0,
    spawn: bool = False,
    serve: bool = False,
    web_port: int | None = None,
    progress: bool = True,
) -> Any:
    """Write ``scene`` to the Rerun recording ``out`` (``.rrd``); with ``spawn`` also stream it
    to a native viewer (started if needed), with ``serve`` to a gRPC server on localhost that the
    web viewer it serves (``web_port``) shows. Returns the recording stream: with ``serve``, the
    server lives as long as the caller holds it."""
    rr = require_rerun()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("deformjax", recording_id=f"deformjax-{scene.name}")
    sinks = [rr.FileSink(os.fspath(out))]
    if spawn:
        rr.spawn(connect=False)
        sinks.append(rr.GrpcSink())
    if serve:
        server = rr.GrpcServerSink(bind_ip="127.0.0.1")  # localhost only
        sinks.append(server)
    rec.set_sinks(*sinks)  # one call: set_sinks replaces the sinks it is not given
    if serve:
        from urllib.parse import quote

        rr.serve_web_viewer(connect_to=server.uri, open_browser=False, web_port=web_port)
        print(
            f"web viewer: http://localhost:{web_port or 9090}/?url={quote(server.uri, safe='')}",
            file=sys.stderr,
        )
    logger = RerunLogger(rec, scene, max_points, jpeg_quality, seed, depth_stride, depth_step_mm)
    logger.log_static()
    for note in scene.notes:
        rec.log("notes", rr.TextLog(note), static=True)
    frames = scene.frames() if scene.frames is not None else iter(())
    pending = next(frames, None)
    bar = _bar(scene.num_frames, progress, f"view {scene.name}")
    for t in range(scene.num_frames):
        while pending is not None and pending[0] <= t:
            if pending[0] == t:
                logger.log_images(*pending)
            pending = next(frames, None)
        logger.log_frame(t)
        bar.update(1)
    bar.close()
    rec.flush()
    if not serve:
        rec.disconnect()
    return rec


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _bar(total: int, progress: bool, desc: str):
    if not progress:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame")

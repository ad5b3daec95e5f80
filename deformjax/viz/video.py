"""Overlay videos: graphs drawn on the colour frames, written one frame at a time.

* :func:`draw_overlay` draws one frame: the object's outline (when a mask is given), the GNG
  edges, the nodes in their slot colours (:mod:`deformjax.viz.palette`, so a node that stays on
  its material keeps one colour on one patch), the fingertips (ring + number; on the real
  side-view recordings the finger's ball) and a label. 3-D graphs are projected with the
  camera's pinhole model; 2-D tracks (pixels) are drawn as they are.
* :func:`write_overlay_video` streams a :class:`~deformjax.viz.scene.Scene`'s frames through
  :func:`draw_overlay` (one panel per track, side by side) into :class:`OverlayWriter`;
  :func:`write_track_video` is that for a recording + its track file (``track --video``,
  ``track-video --video``). A scene without stored frames (a track file, a synthetic file saved
  without images, a run folder) is drawn on a black canvas of the camera's size with the point
  cloud projected in grey.
* :func:`write_rollout_video` -- a rollout beside its observation, one panel per model and T
  (``rollout --video``); :func:`write_run_videos` -- the videos of a ``reproduce`` run's figure
  groups that show motion (``reproduce --videos``).

Writer: ``cv2.VideoWriter`` with MPEG-4 part 2 (``mp4v``), which OpenCV's pip wheels ship, so no
extra codec library is needed (H.264 would need ``imageio-ffmpeg``); the frame rate is the
recording's. No frame is kept after it is written.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np

from deformjax.viz.palette import slot_colors
from deformjax.viz.scene import Scene

FOURCC = "mp4v"


class OverlayWriter:
    """``cv2.VideoWriter`` for RGB frames of one size; a context manager. Raises ``ValueError``
    naming the file when OpenCV cannot open it, and when a frame's size differs."""

    def __init__(self, path: str | os.PathLike, fps: float, size: tuple[int, int]):
        self.path = Path(path)
        if self.path.suffix.lower() not in (".mp4", ".m4v", ".mov"):
            raise ValueError(f"--video {self.path}: give an .mp4 file (MPEG-4, codec mp4v)")
        if not fps > 0:
            raise ValueError(f"--video {self.path}: frame rate must be positive, got {fps}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.size = (int(size[0]), int(size[1]))
        self.writer = cv2.VideoWriter(
            os.fspath(self.path), cv2.VideoWriter_fourcc(*FOURCC), float(fps), self.size
        )
        if not self.writer.isOpened():
            raise ValueError(
                f"OpenCV cannot write {self.path} with codec {FOURCC!r} (check the folder is "
                f"writable; this OpenCV build may lack its FFmpeg backend)"
            )
        self.frames = 0

    def write(self, rgb: np.ndarray) -> None:
        h, w = rgb.shape[:2]
        if (w, h) != self.size:
            raise ValueError(
                f"{self.path}: frame {self.frames} is {w}x{h}, the video is "
                f"{self.size[0]}x{self.size[1]}"
            )
        self.writer.write(cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR))
        self.frames += 1

    def close(self) -> None:
        self.writer.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _pt(p) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def draw_overlay(
    rgb: np.ndarray,
    positions_px: np.ndarray | None,
    node_mask: np.ndarray | None,
    adjacency: np.ndarray | None,
    *,
    fingertips_px: np.ndarray | None = None,
    finger_radius_px: float | None = None,
    mask: np.ndarray | None = None,
    contour: np.ndarray | None = None,
    label: str | None = None,
) -> np.ndarray:
    """A copy of ``rgb [H,W,3]`` with the graph (``positions_px [M,2]``, ``node_mask [M]``,
    ``adjacency [M,M]``; slot colours), the fingertips (``fingertips_px [K,2]``: rings numbered
    1..K, of ``finger_radius_px`` when given), the mask's outline, a ``contour [P,2]`` polygon
    and a ``label`` (top left)."""
    img = np.ascontiguousarray(np.asarray(rgb, np.uint8).copy())
    scale = max(1, int(round(img.shape[0] / 480)))  # line widths that read at any resolution
    if mask is not None:
        cs, _ = cv2.findContours(
            np.asarray(mask, np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
        )
        cv2.drawContours(img, cs, -1, (255, 0, 255), scale)
    if contour is not None and len(contour):
        poly = np.round(np.asarray(contour)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [poly], True, (255, 255, 255), scale, cv2.LINE_AA)
    if positions_px is not None:
        pos = np.asarray(positions_px, np.float64)
        on = np.asarray(node_mask, bool) & np.isfinite(pos).all(1)
        if adjacency is not None:
            adj = np.asarray(adjacency, bool) & on[:, None] & on[None, :]
            for i, j in np.argwhere(np.triu(adj, 1)):
                cv2.line(img, _pt(pos[i]), _pt(pos[j]), (235, 235, 235), scale, cv2.LINE_AA)
        colors = slot_colors(len(pos))
        r = 3 * scale
        for i in np.flatnonzero(on):
            c = tuple(int(v) for v in colors[i])
            cv2.circle(img, _pt(pos[i]), r + 1, (0, 0, 0), -1, cv2.LINE_AA)
            cv2.circle(img, _pt(pos[i]), r, c, -1, cv2.LINE_AA)
    if fingertips_px is not None:
        rad = int(round(finger_radius_px)) if finger_radius_px else 8 * scale
        for k, p in enumerate(np.asarray(fingertips_px, np.float64)):
            if not np.isfinite(p).all():
                continue
            cv2.circle(img, _pt(p), rad, (255, 40, 40), 2 * scale, cv2.LINE_AA)
            cv2.putText(
                img,
                str(k + 1),
                (_pt(p)[0] + rad + 2, _pt(p)[1] - rad),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.5 * scale,
                (255, 40, 40),
                scale,
                cv2.LINE_AA,
            )
    if label:
        for color, width in (((0, 0, 0), 3 * scale), ((255, 255, 255), scale)):
            cv2.putText(
                img,
                label,
                (8, 22 * scale),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.6 * scale,
                color,
                width,
                cv2.LINE_AA,
            )
    return img


def _canvas(scene: Scene, t: int) -> np.ndarray:
    """A black frame of the camera's size with the frame's cloud projected in grey."""
    from deformjax.viz.rerun_log import project

    w, h = scene.image_size
    img = np.zeros((h, w, 3), np.uint8)
    if scene.cloud is not None and scene.intrinsics is not None:
        px, front = project(
            np.asarray(scene.cloud[t])[np.asarray(scene.cloud_mask[t], bool)], scene.intrinsics
        )
        px = np.round(px[front]).astype(int)
        ok = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        img[px[ok, 1], px[ok, 0]] = 110
    return img


def frame_overlay(scene: Scene, t: int, rgb: np.ndarray, track: str | None) -> np.ndarray:
    """Frame ``t`` of ``scene`` drawn with :func:`draw_overlay` (graph ``track``, default the
    first of the scene's tracks)."""
    from deformjax.viz.rerun_log import project

    tr = scene.tracks.get(track) if track else next(iter(scene.tracks.values()), None)
    pos = mask_ = adj = None
    if tr is not None:
        pos, mask_, adj = tr.positions[t], tr.node_mask[t], tr.adjacency[t]
        if pos.shape[1] == 3:
            if scene.intrinsics is None:
                raise ValueError("a 3-D track needs the camera's intrinsics to be drawn on frames")
            px, front = project(pos, scene.intrinsics)
            pos, mask_ = px, np.asarray(mask_, bool) & front
    tips = radius = None
    if scene.finger_px is not None:
        tips, radius = scene.finger_px[t : t + 1], scene.finger_radius_px
    elif scene.fingertips is not None and scene.intrinsics is not None:
        px, front = project(np.asarray(scene.fingertips[t])[:, :3], scene.intrinsics)
        valid = front & (
            np.ones(3, bool) if scene.fingertip_valid is None else scene.fingertip_valid[t]
        )
        tips = np.where(valid[:, None], px, np.nan)
    return draw_overlay(
        rgb,
        pos,
        mask_,
        adj,
        fingertips_px=tips,
        finger_radius_px=radius,
        mask=scene.object_mask(t) if scene.object_mask is not None else None,
        contour=None if scene.labels_px is None else scene.labels_px[t],
        label=f"{scene.name}  {track + '  ' if track else ''}frame {t}",
    )


def write_overlay_video(
    scene: Scene,
    path: str | os.PathLike,
    *,
    tracks: list[str] | None = None,
    fps: float | None = None,
    progress: bool = True,
) -> Path:
    """Write ``scene`` as an overlay video at ``path`` (every frame, at ``1 / scene.dt`` fps
    unless ``fps``), one panel side by side per track in ``tracks`` (default: the scene's first
    track); frames the scene does not store are drawn on a black canvas. Returns the path."""
    if scene.image_size is None:
        raise ValueError(
            f"{scene.name}: no frame size is known (no frames, masks or camera intrinsics) to "
            f"draw a video on; give the recording with --track"
        )
    labels = list(tracks) if tracks else [next(iter(scene.tracks), None)]
    for label in labels:
        if label is not None and label not in scene.tracks:
            raise ValueError(f"{scene.name} has no track {label!r} (it has {list(scene.tracks)})")
    # preview frames between black canvases would flicker: draw every frame on the canvas then
    frames = scene.frames() if scene.frames is not None and not scene.sparse_frames else iter(())
    pending = next(frames, None)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=scene.num_frames, desc=f"video {Path(path).name}", unit="frame")
    w, h = scene.image_size
    with OverlayWriter(path, fps or 1.0 / scene.dt, (w * len(labels), h)) as out:
        for t in range(scene.num_frames):
            while pending is not None and pending[0] < t:
                pending = next(frames, None)
            rgb = pending[1] if pending is not None and pending[0] == t else _canvas(scene, t)
            panels = [frame_overlay(scene, t, rgb, label) for label in labels]
            out.write(panels[0] if len(panels) == 1 else np.concatenate(panels, axis=1))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return Path(path)


def write_track_video(
    recording: str | os.PathLike,
    track: str | os.PathLike,
    path: str | os.PathLike,
    *,
    fps: float | None = None,
    progress: bool = True,
) -> Path:
    """The overlay video of ``track`` on ``recording``'s colour frames (what ``--video`` of
    ``deformjax track`` and ``track-video`` writes): :func:`write_overlay_video` of their scene."""
    from deformjax.viz.scene import load_scene

    return write_overlay_video(load_scene(recording, track), path, fps=fps, progress=progress)


def _orthographic(points: np.ndarray, size_px: int = 480, margin: float = 0.1):
    """A function mapping camera-frame ``[..., 3]`` points (m) to pixels of a ``size_px`` square
    front view (x right, y down: the camera's own axes, depth dropped), fitted to ``points``."""
    xy = np.asarray(points, np.float64)[..., :2].reshape(-1, 2)
    xy = xy[np.isfinite(xy).all(1)]
    lo, hi = (xy.min(0), xy.max(0)) if len(xy) else (np.zeros(2), np.ones(2))
    span = max(float((hi - lo).max()), 1e-6) * (1 + 2 * margin)
    centre = (lo + hi) / 2

    def to_px(p):
        return (np.asarray(p, np.float64)[..., :2] - centre) / span * size_px + size_px / 2

    return to_px


def write_rollout_video(
    path: str | os.PathLike,
    observed: np.ndarray | Mapping[str, np.ndarray],
    predicted: dict[str, np.ndarray],
    dt: float,
    *,
    rmse_m: dict[str, np.ndarray] | None = None,
    node_mask: np.ndarray | Mapping[str, np.ndarray] | None = None,
    intrinsics: np.ndarray | None = None,
    image_size: tuple[int, int] | None = None,
    progress: bool = True,
) -> Path:
    """A rollout beside its observation: one panel per ``predicted [T, M, 3]`` (label -> nodes),
    each showing the observed nodes ``observed [T, M, 3]`` as white rings and the predicted ones
    in their slot colours, joined by the error (red); slots outside ``node_mask [T, M]`` (when
    given) are not drawn. ``observed`` and ``node_mask`` may be ``label -> array`` instead, for
    panels rolled out on different tracks (models that learned from different tracks). Projected
    with ``intrinsics`` onto an ``image_size`` canvas when given, else one orthographic front
    view (x right, y down) fitted to every observation. Written at ``1 / dt`` fps, one frame at
    a time."""
    from deformjax.viz.rerun_log import project

    labels = list(predicted)
    observed_of = observed if isinstance(observed, Mapping) else dict.fromkeys(labels, observed)
    mask_of = node_mask if isinstance(node_mask, Mapping) else dict.fromkeys(labels, node_mask)
    obs_of, on_of = {}, {}
    for label in labels:
        obs = np.asarray(observed_of[label], np.float64)
        mask = mask_of.get(label)
        on = np.ones(obs.shape[:2], bool) if mask is None else np.asarray(mask, bool)
        on_of[label] = on[:, : obs.shape[1]]
        obs_of[label] = np.where(on_of[label][..., None], obs, np.nan)
    T = min(len(o) for o in obs_of.values())
    M = max(o.shape[1] for o in obs_of.values())
    if intrinsics is not None and image_size is not None:
        w, h = int(image_size[0]), int(image_size[1])

        def to_px(p):
            return project(p, intrinsics)[0]
    else:
        w = h = 480
        to_px = _orthographic(np.concatenate([o.reshape(-1, 3) for o in obs_of.values()]), 480)
    colors = slot_colors(M)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=T, desc=f"video {Path(path).name}", unit="frame")
    with OverlayWriter(path, 1.0 / dt, (w * len(labels), h)) as out:
        for t in range(T):
            panels = []
            for label in labels:
                img = np.zeros((h, w, 3), np.uint8)
                o, on = to_px(obs_of[label][t]), on_of[label][t]
                p = to_px(np.where(on[:, None], np.asarray(predicted[label][t], float), np.nan))
                ok_o, ok_p = np.isfinite(o).all(1), np.isfinite(p).all(1)
                for i in np.flatnonzero(ok_o & ok_p):
                    cv2.line(img, _pt(o[i]), _pt(p[i]), (255, 60, 60), 1, cv2.LINE_AA)
                for i in np.flatnonzero(ok_o):
                    cv2.circle(img, _pt(o[i]), 5, (255, 255, 255), 1, cv2.LINE_AA)
                for i in np.flatnonzero(ok_p):
                    cv2.circle(img, _pt(p[i]), 3, tuple(int(v) for v in colors[i]), -1, cv2.LINE_AA)
                text = f"{label}  frame {t}"
                if rmse_m is not None and label in rmse_m and np.isfinite(rmse_m[label][t]):
                    text += f"  RMSE {1e3 * float(rmse_m[label][t]):.2f} mm"
                cv2.putText(
                    img,
                    text,
                    (8, 22),
                    cv2.FONT_HERSHEY_SIMPLEX,
                    0.5,
                    (255, 255, 255),
                    1,
                    cv2.LINE_AA,
                )
                panels.append(img)
            out.write(np.concatenate(panels, axis=1))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return Path(path)


def write_run_videos(
    run: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    seconds: float = 5.0,
    progress: bool = True,
) -> list[Path]:
    """The videos of a ``reproduce`` run's figure groups that show motion, on the first test
    trajectory's first ``seconds``: ``sequences.mp4`` (Figures 3.10-3.12 and 3.16-3.18: its
    GNG, C-GNG and BC-GNG graphs side by side over the projected cloud) and ``rollout.mp4``
    (Figure 4.9: each trained model's rollout beside the observation, for the run's smallest and
    largest observation interval T, re-run on those frames, each model on the tracks it learned
    from). Returns the paths written."""
    from deformjax.viz import run_folder
    from deformjax.viz import scene as S

    first = run_folder.from_run(run)
    frames = max(2, min(first.num_frames, int(round(seconds / first.dt))))
    scene = run_folder.from_run(run, frames=frames)
    out_dir = Path(out_dir)
    written = []
    if scene.tracks:
        written.append(
            write_overlay_video(
                scene, out_dir / "sequences.mp4", tracks=sorted(scene.tracks), progress=progress
            )
        )
    obj = scene.name.split(":", 1)[1].split("/")[0]
    models = run_folder.run_models(run, obj)
    periods = sorted({r.period for r in scene.rollouts})
    if models and periods and any(r.source for r in scene.rollouts):
        shown = sorted({min(min(periods), frames), min(max(periods), frames)})
        S.add_rollouts(scene, models, shown, run_folder.model_tracks(scene, models))
        done = {f"{r.model} T={r.period}": r for r in scene.rollouts if r.positions is not None}
        written.append(
            write_rollout_video(
                out_dir / "rollout.mp4",
                {  # each panel beside the tracks its model learned from
                    k: scene.tracks[r.source].positions[:, : r.positions.shape[1]]
                    for k, r in done.items()
                },
                {k: r.positions for k, r in done.items()},
                scene.dt,
                rmse_m={k: r.rmse_m for k, r in done.items()},
                node_mask={k: scene.tracks[r.source].node_mask for k, r in done.items()},
                progress=progress,  # a front view fitted to the object, not the whole camera
            )
        )
    return written

"""Stage ``observe``: simulate one trajectory and stream its frames through perception.

:func:`observe` writes ``observation.npz`` (the per-frame padded object cloud, fingertip poses,
the ground truth: material particles, fingertip poses, contacts; no frame is stored) under
``OUT/stages/observe/<object>/<seed>/<key>/``. The frames go through perception's own sequence
loop (:func:`deformjax.perception.sequence.observe_rgbd`, the loop ``deformjax track`` runs), fed
chunk by chunk from the simulator (:func:`deformjax.sim.stream`); the stage adds only what a
synthetic world can score: each mask against the simulator's visible-object mask, each fingertip
pose against the simulator's marker pose.

:class:`RenderedFrames` renders a trajectory's frames again, in order, for the flow-guided
tracking (the observation keeps no frame).

Departure from a recording's path: a finger whose marker is never seen in a trajectory falls back
to its ground-truth pose (with ``fingertips="perception"``), so a hidden marker does not stop the
dynamics experiments; ``fingers_never_seen`` in the stage's info says which, and the report lists
them.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from deformjax.pipeline.context import Context, require
from deformjax.pipeline.stages import (
    StageError,
    StageResult,
    code_hash,
    load_npz,
    save_npz_atomic,
)

OBSERVE_VERSION = 1

OBSERVATION_KEYS = (
    "points",
    "points_mask",
    "particles",
    "fingertips",
    "fingertips_gt",
    "fingertip_valid",
    "contact",
    "dt",
    "iou",
    "intrinsics",
    "depth_scale",
)


def _validate_observation(path: Path) -> None:
    d = load_npz(path / "observation.npz", OBSERVATION_KEYS)
    T = d["points"].shape[0]
    if d["points"].ndim != 3 or d["points"].shape[2] != 3:
        raise ValueError(f"points has shape {d['points'].shape}, expected [T,N,3]")
    for k, shape in (
        ("points_mask", d["points"].shape[:2]),
        ("fingertips", (T, 3, 7)),
        ("fingertip_valid", (T, 3)),
    ):
        if d[k].shape != shape:
            raise ValueError(f"{k} has shape {d[k].shape}, expected {shape}")
    if d["particles"].shape[0] != T or not np.isfinite(d["particles"]).all():
        raise ValueError("particles are not [T,P,3] finite")
    if (
        not np.isfinite(d["points"][d["points_mask"]]).all()
        or not np.isfinite(d["fingertips"]).all()
    ):
        raise ValueError("non-finite points or fingertip poses")


def synthetic_segmenter(rgb0, depth0, gt_mask0, depth_scale, K, meta):
    """Section 3.2.2's segmentation set-up for a synthetic trajectory, as a user would make it:
    an ROI inside the object on the first frame (the central half of the ground-truth mask's
    bounding box) and the depth crop from the simulator's suggested range, else from the first
    frame (``perception.sequence.make_segmenter``, the same set-up ``deformjax track`` uses).
    Returns (segmenter, roi, depth range)."""
    sequence = require("deformjax.perception.sequence", "observe", "perception")
    ys, xs = np.nonzero(gt_mask0)
    if xs.size < 50:
        raise StageError(
            "stage 'observe': the object is not visible in frame 0 of the synthetic trajectory "
            f"({xs.size} mask pixels); the simulator's camera set-up looks wrong"
        )
    x0, x1, y0, y1 = xs.min(), xs.max(), ys.min(), ys.max()
    roi = (
        int(x0 + (x1 - x0) // 4),
        int(y0 + (y1 - y0) // 4),
        max(4, int(x1 - x0) // 2),
        max(4, int(y1 - y0) // 2),
    )
    meta = {k: v for k, v in meta.items() if k in ("depth_range_m", "depth_range", "box_m")}
    seg = sequence.make_segmenter(
        rgb0, depth0, roi=roi, depth_scale=depth_scale, intrinsics=K, meta=meta
    )
    return seg, roi, seg.depth_range


def trajectory_meta(traj) -> dict:
    """The metadata a simulated chunk carries (depth range, crop box, object name and colour)."""
    meta = {}
    for name in ("meta", "scene"):
        v = getattr(traj, name, None)
        if isinstance(v, dict):
            meta.update(v)
    for key in ("depth_range_m", "box_m", "object_name", "object_color"):
        if getattr(traj, key, None) is not None:
            meta[key] = getattr(traj, key)
    return meta


def _timed(items: Iterable, seconds: list[float]) -> Iterator:
    """``items``, adding the time spent producing each one to ``seconds[0]``."""
    it = iter(items)
    while True:
        t0 = time.perf_counter()
        try:
            item = next(it)
        except StopIteration:
            return
        seconds[0] += time.perf_counter() - t0
        yield item


def observe(ctx: Context, obj: str, seed: int) -> StageResult:
    """Simulate trajectory ``seed`` of ``obj`` and stream it through perception (never storing a
    frame): per-frame padded object cloud, fingertip poses (ArUco + PnP, gaps filled), and the
    ground truth (particles, fingertip poses, contacts). ``observation.npz`` holds them."""
    p = ctx.preset
    chunk_frames = min(p.chunk, p.frames)  # frames are simulated and rendered chunk by chunk
    settings = {
        "version": OBSERVE_VERSION,
        "object": obj,
        "seed": seed,
        "frames": p.frames,
        "chunk": chunk_frames,
        "max_points": p.max_points,
        "fingertips": p.fingertips,
        "code": code_hash(
            "deformjax.sim", "deformjax.perception", observe, synthetic_segmenter, trajectory_meta
        ),
    }

    def build(out: Path):
        sim = require("deformjax.sim", "observe", "the synthetic world")
        perception = require("deformjax.perception", "observe", "perception")
        sequence = require("deformjax.perception.sequence", "observe", "perception")
        t_start, sim_seconds = time.perf_counter(), [0.0]
        chunks = _timed(
            sim.stream(obj, seed=seed, frames=p.frames, chunk=chunk_frames, render=True),
            sim_seconds,
        )
        first = next(chunks)
        K, scale = np.asarray(first.intrinsics, np.float64), float(first.depth_scale)
        seg, roi, depth_range = synthetic_segmenter(
            np.asarray(first.rgb)[0],
            np.asarray(first.depth)[0],
            np.asarray(first.object_mask[0], bool),
            scale,
            K,
            trajectory_meta(first),
        )
        truth: dict[str, list[np.ndarray]] = {"particles": [], "fingertips": [], "contact": []}
        gt_masks: dict[int, np.ndarray] = {}
        ious: list[float] = []

        def frames():
            t = 0
            for chunk in itertools.chain([first], chunks):
                truth["particles"].append(np.asarray(chunk.particles, np.float32))
                truth["fingertips"].append(np.asarray(chunk.fingertips, np.float32))
                truth["contact"].append(np.asarray(chunk.contact, bool))
                rgb, depth = np.asarray(chunk.rgb), np.asarray(chunk.depth)
                gt = np.asarray(chunk.object_mask, bool)
                for i in range(rgb.shape[0]):
                    gt_masks[t] = gt[i]
                    yield rgb[i], depth[i]
                    t += 1

        def score_mask(t: int, mask: np.ndarray) -> None:
            ious.append(perception.iou(mask, gt_masks.pop(t)))

        seen_obs = sequence.observe_rgbd(
            frames(),
            seg,
            K,
            scale,
            dt=float(first.dt),
            max_points=p.max_points,
            on_missing="zeros",  # a never-seen finger falls back to the ground truth below
            total=p.frames,
            progress=ctx.progress,
            on_mask=score_mask,
        )
        per_seconds = time.perf_counter() - t_start - sim_seconds[0]
        tips_gt = np.concatenate(truth["fingertips"])
        seen, filled = seen_obs.fingertip_seen, seen_obs.fingertips
        never = ~seen.any(axis=0)
        if p.fingertips == "ground_truth":
            tips_used = tips_gt
        else:
            tips_used = np.where(never[None, :, None], tips_gt, filled).astype(np.float32)
        err = np.linalg.norm(filled[..., :3].astype(np.float64) - tips_gt[..., :3], axis=-1)
        save_npz_atomic(
            out / "observation.npz",
            points=seen_obs.points,
            points_mask=seen_obs.points_mask,
            particles=np.concatenate(truth["particles"]),
            fingertips=tips_used,
            fingertips_gt=tips_gt,
            fingertip_valid=seen,
            contact=np.concatenate(truth["contact"]),
            dt=np.float64(seen_obs.dt),
            iou=np.asarray(ious, np.float32),
            intrinsics=K,
            depth_scale=np.float64(scale),
        )
        T = seen_obs.points.shape[0]
        return {
            "frames": T,
            "sim_seconds": sim_seconds[0],
            "perception_seconds": per_seconds,
            "perception_ms_per_frame": 1e3 * per_seconds / T,
            "sim_ms_per_frame": 1e3 * sim_seconds[0] / T,
            "iou_mean": float(np.mean(ious)),
            "points_mean": float(seen_obs.points_mask.sum(1).mean()),
            "fingertip_seen_fraction": float(seen.mean()),
            "fingertip_error_mm_median": float(np.median(err[seen]) * 1e3) if seen.any() else None,
            "fingers_never_seen": [int(f) for f in np.flatnonzero(never)],
            "roi": list(roi),
            "depth_range_m": list(depth_range),
        }

    return ctx.runner.run(
        f"observe/{obj}/{seed:03d}", settings, build, validate=_validate_observation
    )


def load_observation(result: StageResult) -> dict[str, np.ndarray]:
    return load_npz(result.file("observation.npz"), OBSERVATION_KEYS)


class RenderedFrames:
    """The colour, depth and segmentation mask of frame t of a synthetic trajectory, rendered
    again in order (``advance(t)``; the frames t - 1 and t stay available), for the flow."""

    def __init__(self, ctx: Context, obj: str, seed: int):
        sim = require("deformjax.sim", "track", "the synthetic world")
        p = ctx.preset
        self._chunks = sim.stream(
            obj, seed=seed, frames=p.frames, chunk=min(p.chunk, p.frames), render=True
        )
        self._frames: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._next = 0
        self._seg = None

    def advance(self, t: int) -> None:
        while self._next <= t:
            chunk = next(self._chunks)
            rgb, depth = np.asarray(chunk.rgb), np.asarray(chunk.depth)
            if self._seg is None:  # the observe stage's segmenter, built the same way
                K, scale = np.asarray(chunk.intrinsics, np.float64), float(chunk.depth_scale)
                gt0 = np.asarray(chunk.object_mask[0], bool)
                meta = trajectory_meta(chunk)
                self._seg = synthetic_segmenter(rgb[0], depth[0], gt0, scale, K, meta)[0]
            for i in range(rgb.shape[0]):
                mask = self._seg(rgb[i], depth[i])
                self._frames[self._next] = (rgb[i], depth[i], mask)
                self._next += 1
        for old in [k for k in self._frames if k < t - 1]:
            del self._frames[old]

    def _get(self, t: int, i: int) -> np.ndarray:
        self.advance(t)
        return self._frames[t][i]

    def rgb(self, t: int) -> np.ndarray:
        return self._get(t, 0)

    def depth(self, t: int) -> np.ndarray:
        return self._get(t, 1)

    def mask(self, t: int) -> np.ndarray:
        return self._get(t, 2)

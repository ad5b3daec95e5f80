"""The real preset's tracking stages (:mod:`deformjax.pipeline.real`, stages 1, 2, 3 and 5 of
its overview), each a cached unit of :class:`~deformjax.pipeline.stages.Runner`:
``frames/<recording>`` (every ``step``-th frame resized by ``scale``, with the pusher's track),
``track/<recording>`` (``deformjax track-video`` on those frames, the command a user runs),
``mask0/<recording>`` (frame 0's object mask as the track stage segmented it:
:func:`first_frame_mask`) and ``flow/<recording>`` (the frame-0 labels carried by Farneback
flow, the flow floor); and the ball's radius measured while tracking where the recording's
is only assumed (:func:`with_measured_radius`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from deformjax.pipeline.real_preset import RealPreset
from deformjax.pipeline.real_recordings import label_roi
from deformjax.pipeline.real_scores import kept_frames, resize_to_tracked, to_tracked_px
from deformjax.pipeline.stages import Runner, code_hash


def _build_frames(rec, preset: RealPreset, out: Path) -> dict:
    import cv2

    from deformjax.io.real import iter_frames

    frames_dir = out / "frames"
    frames_dir.mkdir()
    size = None
    for i, rgb in enumerate(iter_frames(rec, step=preset.step)):
        small = resize_to_tracked(rgb, preset.scale)  # one scale on both axes (to_full_px's)
        size = (small.shape[1], small.shape[0])
        cv2.imwrite(str(frames_dir / f"frame{i}.png"), cv2.cvtColor(small, cv2.COLOR_RGB2BGR))
    if rec.finger_xy_px is not None:
        xy = to_tracked_px(rec.finger_xy_px[kept_frames(rec, preset.step)], preset.scale)
        np.savetxt(out / "finger_position.txt", xy, fmt="%.2f")
    return {"frames": len(kept_frames(rec, preset.step)), "size": list(size)}


def frames_stage(runner: Runner, rec, preset: RealPreset):
    stat = (rec.video_path or rec.image_paths[0]).stat()
    settings = {
        "recording": rec.name,
        "source_size": stat.st_size,
        "source_mtime": stat.st_mtime,
        "step": preset.step,
        "scale": preset.scale,
        "code": code_hash("deformjax.io.real", _build_frames),
    }
    return runner.run(
        f"frames/{rec.name}", settings, lambda out: _build_frames(rec, preset, Path(out))
    )


def _build_track(rec, preset: RealPreset, frames, out: Path, progress: bool) -> dict:
    import contextlib
    import io

    from deformjax.cli import main as cli

    roi = [int(round(v * preset.scale)) for v in label_roi(rec)]
    argv = [
        "track-video",
        str(frames.file("frames")),
        "--roi",
        ",".join(str(v) for v in roi),
        "--out",
        str(out / "track.npz"),
        "--fps",
        repr(rec.fps / preset.step),
        "--max-points",
        str(preset.max_points),
        "--seed",
        str(preset.seed),
        "--plot-frames",
        "4",
    ]
    if frames.file("finger_position.txt").is_file():
        argv += ["--pusher-file", str(frames.file("finger_position.txt"))]
        if rec.finger_radius_source != "assumed":  # else measured from the ball's colour
            argv += ["--pusher-radius", repr(rec.finger_radius_px * preset.scale)]
    if not progress:
        argv.append("--no-progress")
    log = io.StringIO()
    with contextlib.redirect_stderr(log) if not progress else contextlib.nullcontext():
        rc = cli(argv)
    if rc != 0:
        raise RuntimeError(f"deformjax {' '.join(argv)} exited with {rc}: {log.getvalue()[-500:]}")
    return {"argv": argv}


def track_stage(runner: Runner, rec, preset: RealPreset, frames, progress: bool):
    settings = {
        "recording": rec.name,
        "roi": label_roi(rec),
        "max_points": preset.max_points,
        "seed": preset.seed,
        "finger_radius_px": (
            "measured" if rec.finger_radius_source == "assumed" else rec.finger_radius_px
        ),
        # the stage writes no --video: the viewer (and the dynamics it can roll out) is not run
        "code": code_hash(
            "deformjax.commands.track_video", _build_track, exclude=("deformjax.viz",)
        ),
    }
    return runner.run(
        f"track/{rec.name}",
        settings,
        lambda out: _build_track(rec, preset, frames, Path(out), progress),
        inputs=[frames],
    )


def with_measured_radius(rec, tracks, scale: float):
    """``rec`` with the ball's radius ``track-video`` measured by colour (the track file's
    ``extra["pusher_radius_px"]``, tracked pixels at ``scale``) where the recording's radius is
    only assumed (``finger_radius_source == "assumed"``, :mod:`deformjax.io.real`); ``rec`` as
    it is otherwise, or where the track has no pusher."""
    radius = tracks.extra.get("pusher_radius_px")
    if rec.finger_radius_source != "assumed" or radius is None or not float(radius) > 0:
        return rec
    return dataclasses.replace(
        rec, finger_radius_px=float(radius) / scale, finger_radius_source="measured"
    )


def first_frame_mask(argv: list[str]) -> np.ndarray:
    """``bool [H,W]`` frame 0's object mask as ``deformjax track-video argv`` segments it (the
    same segmenter built from the same arguments on the same first frame: the mask the track's
    frame-0 graph was fitted to)."""
    import argparse

    from deformjax import io, perception
    from deformjax.commands import track_video

    parser = argparse.ArgumentParser()
    track_video.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    first = next(track_video.read_recording(args, io).frames()).rgb
    if args.segmentation == "grabcut":
        seg = perception.GraphCutSegmenter.from_roi(
            first,
            args.roi,
            pusher_color=args.pusher_color,
            pusher_rod=None if args.pusher_rod == "none" else args.pusher_rod,
        )
    else:
        seg = perception.Segmenter.from_roi(first, roi=args.roi)
    return np.asarray(seg(first, None), bool)


def mask0_stage(runner: Runner, rec, track):
    """Frame 0's object mask (tracks' pixels) as the track stage ``track`` segmented it, cached:
    the observation the carried silhouette
    (:func:`~deformjax.evaluation.real.carried_silhouette_scores`) starts from."""
    argv = list(track.info["argv"])

    def build(out):
        np.save(Path(out) / "mask0.npy", first_frame_mask(argv))
        return {}

    settings = {
        "recording": rec.name,
        "code": code_hash(
            "deformjax.commands.track_video",
            "deformjax.perception.graphcut",
            first_frame_mask,
            exclude=("deformjax.viz",),
        ),
    }
    return runner.run(f"mask0/{rec.name}", settings, build, inputs=[track])


def _build_flow(rec, out: Path) -> dict:
    from deformjax.evaluation.real import flow_carried_points
    from deformjax.io.real import iter_frames

    frames = list(iter_frames(rec))
    carried = flow_carried_points(frames, rec.labels_px[0])
    np.save(out / "carried.npy", carried.astype(np.float64))
    return {"frames": len(frames)}


def flow_stage(runner: Runner, rec):
    stat = (rec.video_path or rec.image_paths[0]).stat()
    settings = {
        "recording": rec.name,
        "source_size": stat.st_size,
        "source_mtime": stat.st_mtime,
        "code": code_hash("deformjax.evaluation.real", _build_flow),
    }
    return runner.run(f"flow/{rec.name}", settings, lambda out: _build_flow(rec, Path(out)))

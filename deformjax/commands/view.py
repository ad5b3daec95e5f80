"""Look at a run: write a Rerun recording (.rrd) of PATH on a frame timeline, and an overlay video.

PATH is a synthetic trajectory file (``deformjax simulate``), a track file (``deformjax track``),
a recording (ROS bag, RGB-D folder, video, image folder, a real side-view folder of
``shared/real``) with ``--track`` its track file, or a ``deformjax reproduce`` output folder
(``--trajectory OBJECT/SEED`` picks one; default its first test trajectory). The recording holds
the colour and depth frames with the camera's pinhole model, the object mask, the point cloud,
the graph (nodes coloured by slot id, edges as line strips), the fingertip poses and contact
edges, the material ground truth (synthetic) and the rollouts beside the observation (per model
and T; ``--model`` rolls a trained model out over the track; in a run folder each model over
the tracks it learned from). ``--spawn`` opens the Rerun viewer,
``--serve`` serves the web viewer on localhost; ``--video out.mp4`` writes the graph drawn on the
colour frames. Needs the optional extra ``viz``: ``pip install -e ".[viz]"``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import zipfile
import zlib
from pathlib import Path

from deformjax.commands._safety import (
    UsageError,
    add_force_argument,
    add_video_argument,
    check_outputs,
    check_video_output,
    int_at_least,
    int_in_range,
    seed_int,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "path", help="trajectory file, track file, recording (with --track) or reproduce folder"
    )
    p.add_argument("--track", default=None, help="the track file of a recording (.npz)")
    p.add_argument(
        "--out",
        default=None,
        help="Rerun recording to write (default: PATH's name + .rrd in the current folder)",
    )
    add_video_argument(p)
    p.add_argument("--no-rrd", action="store_true", help="write only the --video, no .rrd")
    p.add_argument(
        "--trajectory", default=None, metavar="OBJECT/SEED", help="run folders: which trajectory"
    )
    p.add_argument(
        "--model",
        nargs="+",
        default=[],
        metavar="DIR",
        help="trained model folders (deformjax train) to roll out over the track; in a run "
        "folder its own trained models are rolled out when --period is given",
    )
    p.add_argument(
        "-T",
        "--period",
        type=int_at_least(1, "frames between observations"),
        nargs="+",
        default=None,
        help="observation intervals T of the rollouts (default with --model: 1 and the length)",
    )
    p.add_argument(
        "--frames", type=int_at_least(1, "frames"), default=None, help="show at most N frames"
    )
    p.add_argument(
        "--max-points",
        type=int_at_least(1, "points"),
        default=2048,
        help="cloud and particle points logged per frame",
    )
    p.add_argument(
        "--jpeg-quality",
        type=int_at_least(1, "JPEG quality, 1..100"),
        default=80,
        help="JPEG quality of the colour frames (1..100)",
    )
    p.add_argument(
        "--depth-stride",
        type=int_at_least(1, "pixels"),
        default=2,
        help="log every N-th depth pixel (1: full resolution)",
    )
    p.add_argument(
        "--depth-step-mm",
        type=float,
        default=1.0,
        help="depth logged in steps of this many mm (0: the recording's own units)",
    )
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the cloud subsampling")
    viewer = p.add_mutually_exclusive_group()
    viewer.add_argument("--spawn", action="store_true", help="open the Rerun viewer as well")
    viewer.add_argument(
        "--serve",
        action="store_true",
        help="serve the web viewer on localhost (until Ctrl-C)",
    )
    p.add_argument("--web-port", type=_port, default=9090, help="port of the web viewer (--serve)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_force_argument(p)


_port = int_in_range(1, 65535, "a port")  # an argparse type: a TCP port


def _default_out(path: str) -> Path:
    """``NAME.rrd`` in the current folder (never beside the data: a data folder may be shared)."""
    p = Path(path.rstrip("/"))
    return Path((p.name if p.is_dir() else p.stem) + ".rrd")


def _check(args, out: Path | None) -> None:
    inputs = [args.path, args.track]
    if out is None and (args.serve or args.spawn):
        raise UsageError("--serve and --spawn show the recording: leave --no-rrd out")
    if args.jpeg_quality > 100:
        raise UsageError(f"--jpeg-quality must be in 1..100, got {args.jpeg_quality}")
    if not args.depth_step_mm >= 0:
        raise UsageError(f"--depth-step-mm must be >= 0, got {args.depth_step_mm}")
    if out is not None:
        if out.suffix != ".rrd":
            raise UsageError(f"--out {str(out)!r}: a Rerun recording file ends in .rrd")
        check_outputs([out], [i for i in inputs if i is not None], force=args.force, flag="--out")
    check_video_output(args.video, inputs, args.force)


def _models(args, scene) -> dict[str, str]:
    """``name -> model folder`` to roll out: ``--model``, else a run folder's own with ``-T``."""
    from deformjax.viz import run_folder

    models = {Path(m).name: m for m in args.model}
    if not models and args.period and Path(args.path, "stages").is_dir():
        obj = scene.name.split(":", 1)[1].split("/")[0]
        models = {k: str(v) for k, v in run_folder.run_models(args.path, obj).items()}
    return models


def _model_tracks(args, scene, models) -> dict[str, str] | None:
    """In a run folder, the track each model rolls out on: the one it learned from (models of
    one run may learn from different tracks); elsewhere the scene's own (``None``)."""
    if not Path(args.path, "stages").is_dir():
        return None
    from deformjax.viz import run_folder

    return run_folder.model_tracks(scene, models)


@contextlib.contextmanager
def _written(path: Path):
    """A temporary name beside ``path`` (with its suffix, which picks the container) for the
    block to write, renamed to ``path`` once the block is done; removed if the block fails, so
    no half-written output is left under the output's name."""
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.partial{path.suffix}")
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def main(args: argparse.Namespace) -> int:
    import cv2

    from deformjax.viz import scene as scene_mod

    if not args.no_rrd:
        from deformjax.viz.rerun_log import VizUnavailable, require_rerun

        try:
            require_rerun()
        except VizUnavailable as err:
            print(f"deformjax view: {err}", file=sys.stderr)
            return 1
    elif args.video is None:
        print("deformjax view: --no-rrd needs --video (nothing to write)", file=sys.stderr)
        return 2
    out = None if args.no_rrd else Path(args.out) if args.out else _default_out(args.path)
    try:
        _check(args, out)
    except UsageError as err:
        print(f"deformjax view: {err}", file=sys.stderr)
        return 2
    try:
        scene = scene_mod.load_scene(args.path, args.track, args.frames, args.trajectory)
        models = _models(args, scene)
        if models:
            periods = args.period or sorted({1, scene.num_frames})
            scene_mod.add_rollouts(scene, models, periods, _model_tracks(args, scene, models))
        for note in scene.notes:
            print(f"note: {note}", file=sys.stderr)
        if out is not None:
            from deformjax.viz.rerun_log import log_scene

            with _written(out) as tmp:
                stream = log_scene(  # held: the --serve server lives as long as the stream
                    scene,
                    tmp,
                    max_points=args.max_points,
                    jpeg_quality=args.jpeg_quality,
                    depth_stride=args.depth_stride,
                    depth_step_mm=args.depth_step_mm,
                    seed=args.seed,
                    spawn=args.spawn,
                    serve=args.serve,
                    web_port=args.web_port,
                    progress=not args.no_progress,
                )
            print(f"wrote {out} ({scene.num_frames} frames, {out.stat().st_size / 1e6:.1f} MB)")
        if args.video:
            from deformjax.viz.video import write_overlay_video

            with _written(Path(args.video)) as tmp:
                write_overlay_video(scene, tmp, progress=not args.no_progress)
            print(f"wrote {args.video}")
    except (ValueError, FileNotFoundError) as err:
        print(f"deformjax view: {err}", file=sys.stderr)
        return 1
    except (zipfile.BadZipFile, KeyError, OSError, zlib.error, cv2.error) as err:
        named = " with ".join(repr(str(p)) for p in (args.path, args.track) if p is not None)
        print(
            f"deformjax view: cannot read {named} or write the output "
            f"({type(err).__name__}: {err}); a damaged file is made again by the command that "
            f"wrote it (simulate, track)",
            file=sys.stderr,
        )
        return 1
    if args.serve:
        print("serving the web viewer (the address above; Ctrl-C to stop)", file=sys.stderr)
        try:
            import time

            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
        stream.disconnect()
    return 0

"""Track an object's silhouette in a color video or image folder (2-D, pixel units) with BC-GNG.

The object is segmented by the color of ``--roi`` (a rectangle inside the object on the first
frame; HSV back-projection, Section 3.2.2 without depth), its mask's pixels become 2-D points
(deterministically subsampled to ``--max-points``), and BC-GNG (or C-GNG/GNG) tracks them with
QE_max in pixels. Writes OUT.npz (a track file: positions [T,M,2] px, node_mask, adjacency, qe, and
the masks' pixel counts as ``extra mask_pixels``) and OUT.png, an overlay strip of a few frames.
Works from any viewpoint (e.g. a side camera); parts of other colors (a finger) are not the object.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from deformjax.commands.track import (
    _ints,
    add_gng_arguments,
    gng_config,
    output_paths,
    plot_frames,
    run_gng,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", help="video file or folder of images (natural sort)")
    p.add_argument(
        "--roi",
        type=_ints(4),
        required=True,
        metavar="X,Y,W,H",
        help="rectangle inside the object on the first frame (pixels)",
    )
    p.add_argument("--out", required=True, help="output track file (.npz) or folder")
    add_gng_arguments(p, 3.0, "pixels")
    p.add_argument(
        "--fps", type=float, default=None, help="frame rate (default: the video's, images 30)"
    )


def main(args: argparse.Namespace) -> int:
    from deformjax import gng, io, perception
    from deformjax.perception.overlay import draw_graph, save_strip
    from deformjax.tracks import Tracks, save_tracks

    track_path, png_path = output_paths(args.out)
    try:
        rec = (
            io.read_video(args.path, fps=args.fps)
            if not __import__("os").path.isdir(args.path)
            else io.read_image_folder(args.path, fps=args.fps or 30.0)
        )
        first = next(rec.frames(), None)
        if first is None:
            raise ValueError(f"{rec.source}: no frame could be decoded")
        seg = perception.Segmenter.from_roi(first.rgb, roi=args.roi)
        T = rec.num_frames if args.frames is None else min(rec.num_frames, args.frames)
        ids = plot_frames(T, args.plot_frames)
        # only --frames limits the frames: num_frames is an estimate for some readers (RealSense,
        # video containers), so limiting by it could drop the last frames; T sizes the progress bar.
        obs = perception.observe_color(
            rec.frames(limit=args.frames),
            seg,
            dt=rec.dt,
            max_points=args.max_points,
            keep=ids,
            total=T,
            progress=not args.no_progress,
        )
    except (ValueError, FileNotFoundError) as err:
        print(f"deformjax track-video: {err}", file=sys.stderr)
        return 1
    if not obs.points_mask.any():
        print(
            f"deformjax track-video: the ROI's color is found in no frame of {args.path}",
            file=sys.stderr,
        )
        return 1
    cfg = gng_config(gng, args)
    states, infos = run_gng(gng, obs.points, obs.points_mask, cfg, args.seed)
    T = obs.points.shape[0]
    tips = np.zeros((T, 3, 7), np.float32)
    tips[..., 3] = 1.0
    tracks = Tracks(
        positions=states.positions,
        node_mask=states.node_mask,
        adjacency=states.adjacency,
        qe=infos.qe,
        iterations=infos.iterations,
        fingertips=tips,
        fingertip_valid=np.zeros((T, 3), bool),
        dt=obs.dt,
        method=args.method,
        extra={
            "mask_pixels": obs.mask_pixels,
            "empty": np.asarray(infos.empty),
            "roi": np.asarray(args.roi, np.int32),
            "units": np.array("pixels"),
        },
    )
    save_tracks(track_path, tracks)
    ids = [i for i in ids if i < T]
    tiles = [
        draw_graph(
            obs.kept_frames[i],
            tracks.positions[i],
            tracks.node_mask[i],
            tracks.adjacency[i],
            mask=seg(obs.kept_frames[i]),
        )
        for i in ids
    ]
    save_strip(png_path, tiles, labels=[f"frame {i}" for i in ids])
    print(
        f"wrote {track_path} ({T} frames, mean QE {float(np.nanmean(infos.qe)):.2f} px, "
        f"{int(tracks.node_mask[-1].sum())} nodes) and {png_path}"
    )
    return 0

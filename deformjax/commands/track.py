"""Track a recording in 3-D: segmentation, point clouds, fingertip poses and BC-GNG (or C-GNG/GNG).

RECORDING is a synthetic trajectory (``deformjax simulate``'s output), a ROS1 ``.bag`` or ROS2 bag
folder (realsense2_camera topics by default), a RealSense SDK ``.bag`` (needs pyrealsense2), or an
RGB-D folder (color/ + depth/ PNGs + intrinsics.json). ``--demo`` tracks the built-in squeezed
cuboid instead (no recording needed). Writes OUT (a ``.npz`` track file, or OUT/tracks.npz when OUT
is a folder) and a PNG of a few frames beside it; either is replaced only with ``--force``, and
never when it is the recording or lies inside the recording's folder.

The object is segmented by the color of ``--roi`` (a rectangle inside the object on the first
frame); without it, by the color the recording's metadata names (the synthetic world's object
color) or ``--color``. The depth crop is ``--depth-range`` or set around the object on frame 1.

``--motion flow`` (the default for recordings with colour frames; beyond the thesis) moves the
nodes with the optical flow between frames before each ADAPTATION, lifted to 3-D with the depth
at the new pixel (:mod:`deformjax.perception.flow`); ``--motion none`` is the thesis' tracking.
``--bridging-edges drop`` (default with ``--motion flow``; beyond the thesis) leaves the edges
whose projection crosses the background out of each frame's graph
(:class:`~deformjax.perception.segmentation.MaskEdgeFilter`); ``keep`` is the thesis' graph.

The command reads its input in :mod:`~deformjax.commands._track_inputs` (the demo, a recording
through perception, a stored cloud) and shares its GNG flags, outputs and ``gng.track`` call
with ``track-video`` (:mod:`~deformjax.commands._tracking`); here are its own flags and
:func:`main`: check, read, track, write the track file and the PNG, report.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from deformjax.commands._safety import (
    UsageError,
    add_force_argument,
    add_video_argument,
    check_video_output,
    gng_warnings,
    int_at_least,
    positive_float,
)
from deformjax.commands._track_inputs import demo, recording, segmentation_flags
from deformjax.commands._tracking import (
    add_gng_arguments,
    color_rgb,
    depth_range_m,
    gng_config,
    marker_ids,
    plot_frames,
    prepare_outputs,
    resolve_bridging,
    resolve_motion,
    roi_px,
    run_gng,
)
from deformjax.pipeline.presets import THESIS_OBJECTS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "recording",
        nargs="?",
        help="synthetic trajectory, ROS1/ROS2 bag, RealSense .bag or RGB-D folder",
    )
    p.add_argument("--demo", action="store_true", help="track the built-in squeezed cuboid instead")
    p.add_argument("--out", required=True, help="output track file (.npz) or folder")
    add_force_argument(p)
    add_video_argument(p)
    add_gng_arguments(p, 0.005, "m")
    p.add_argument(
        "--roi",
        type=roi_px,
        default=None,
        metavar="X,Y,W,H",
        help="rectangle inside the object on the first frame (pixels); default: the recording's "
        "metadata",
    )
    p.add_argument(
        "--color",
        type=color_rgb,
        default=None,
        metavar="R,G,B",
        help="object color (0-255) instead of --roi",
    )
    p.add_argument(
        "--depth-range",
        type=depth_range_m,
        default=None,
        metavar="NEAR,FAR",
        help="depth crop (m); default: the metadata's, else around the object on frame 1",
    )
    p.add_argument(
        "--marker-dict",
        default="DICT_5X5_50",
        help="cv2.aruco predefined dictionary of the markers",
    )
    p.add_argument(
        "--marker-length", type=positive_float("m"), default=0.018, help="marker side (m)"
    )
    p.add_argument(
        "--border-bits",
        type=int_at_least(1, "bits"),
        default=1,
        help="marker border width (bits)",
    )
    p.add_argument(
        "--finger-ids",
        type=marker_ids,
        default=(0, 1, 2),
        metavar="I,J,K",
        help="marker ids of fingers 1,2,3",
    )
    p.add_argument(
        "--allow-missing-fingers",
        action="store_true",
        help="a finger whose marker is never seen gets position 0, identity orientation, "
        "valid=False (instead of an error)",
    )
    p.add_argument(
        "--no-markers",
        action="store_true",
        help="skip fingertip poses (position 0, identity orientation, valid=False)",
    )
    bag = p.add_argument_group("ROS bags")
    bag.add_argument(
        "--depth-scale",
        type=positive_float("m per depth unit"),
        default=0.001,
        help="metres per depth unit (bags carry none)",
    )
    bag.add_argument("--color-topic", default=None, help="default /camera/color/image_raw")
    bag.add_argument(
        "--depth-topic", default=None, help="default /camera/aligned_depth_to_color/image_raw"
    )
    bag.add_argument("--info-topic", default=None, help="default /camera/color/camera_info")
    bag.add_argument("--joint-topic", default=None, help="default /joint_states")


def main(args: argparse.Namespace) -> int:
    from deformjax import gng
    from deformjax.tracks import Tracks, save_tracks

    if args.demo == (args.recording is not None):
        print("deformjax track: give a RECORDING or --demo (one of the two)", file=sys.stderr)
        return 2
    try:
        cfg = gng_config(gng, args)
        if args.demo and args.video:
            raise UsageError("--video needs a recording: the demo has no camera or frames")
        if args.roi is not None and args.color is not None:
            raise UsageError("give --roi or --color (the object's colour), not both")
        given = segmentation_flags(args)
        if args.demo and given:
            raise UsageError(
                f"{' and '.join(given)}: the demo has no frames to segment (it is point clouds "
                f"already); leave {' and '.join(given)} out"
            )
        if args.demo:
            resolve_bridging(args, resolve_motion(args, has_frames=False), has_masks=False)
        track_path, png_path = prepare_outputs(args, [] if args.demo else [args.recording])
        check_video_output(args.video, [args.recording, track_path], args.force)
        points, masks, tips, tips_valid, dt, extra, name = (
            demo(args) if args.demo else recording(args)
        )
    except UsageError as err:
        print(f"deformjax track: {err}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, ImportError) as err:
        print(f"deformjax track: {err}", file=sys.stderr)
        return 1
    recorded = str(extra.get("object_name", ""))
    if args.object is None and recorded in THESIS_OBJECTS:
        cfg = cfg.replace(object_name=recorded)  # its thesis settings (the towel's sigma)
    if not args.no_progress:
        print(
            f"tracking {points.shape[0]} frames with {args.method} (QE_max {args.qe_max} m) ...",
            file=sys.stderr,
        )
    predictor = extra.pop("motion_predictor", None)
    edge_filter = extra.pop("edge_filter", None)
    try:
        states, infos = run_gng(
            gng, points, masks, cfg, args.seed, predicted=predictor, edge_filter=edge_filter
        )
    except ValueError as err:  # the second, in-order read of the frames for the flow
        print(f"deformjax track: --motion flow: {err}", file=sys.stderr)
        return 1
    extra.setdefault("motion", np.array("none"))
    extra.setdefault("bridging_edges", np.array("keep"))
    extra["empty"] = np.asarray(infos.empty)
    extra["converged"] = np.asarray(infos.converged)
    extra["points_count"] = masks.sum(1).astype(np.int32)
    tracks = Tracks(
        positions=states.positions,
        node_mask=states.node_mask,
        adjacency=states.adjacency,
        qe=infos.qe,
        iterations=infos.iterations,
        fingertips=tips,
        fingertip_valid=tips_valid,
        dt=dt,
        method=args.method,
        extra=extra,
    )
    save_tracks(track_path, tracks)
    from deformjax.gng import plot

    ids = plot_frames(points.shape[0], args.plot_frames)
    plot.plot_graph_sequence(
        png_path,
        tracks.positions,
        tracks.node_mask,
        tracks.adjacency,
        ids,
        points=points,
        points_mask=masks,
        title=f"{name}: {args.method}, QE_max {args.qe_max} m",
    )
    print(
        f"wrote {track_path} ({points.shape[0]} frames, mean QE "
        f"{float(np.nanmean(infos.qe)):.4f} m, {int(tracks.node_mask[-1].sum())} nodes) and "
        f"{png_path}"
    )
    for warning in gng_warnings(infos, args.qe_max, cfg.capacity, "m", args.method):
        print(f"deformjax track: warning: {warning}", file=sys.stderr)
    if args.video:
        from deformjax.viz.video import write_track_video

        try:
            write_track_video(args.recording, track_path, args.video, progress=not args.no_progress)
        except (ValueError, FileNotFoundError) as err:
            print(f"deformjax track: --video: {err}", file=sys.stderr)
            return 1
        print(f"wrote {args.video}")
    return 0

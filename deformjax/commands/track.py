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
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from deformjax.commands._safety import (
    UsageError,
    add_force_argument,
    add_video_argument,
    check_outputs,
    check_video_output,
    gng_warnings,
    int_at_least,
    positive_float,
)
from deformjax.pipeline.presets import THESIS_OBJECTS


def _floats(n):
    def parse(text):
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {n} comma-separated numbers, got {text!r}"
            ) from None
        if len(values) != n:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
        return values

    return parse


def _ints(n):
    parse_f = _floats(n)

    def parse(text):
        values = parse_f(text)
        if any(v != int(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated integers, got {text!r}")
        return tuple(int(v) for v in values)

    return parse


def add_gng_arguments(
    p: argparse.ArgumentParser,
    qe_default: float | None,
    qe_unit: str,
    qe_help: str | None = None,
) -> None:
    p.add_argument(
        "--method", choices=("bcgng", "cgng", "gng"), default="bcgng", help="GNG variant"
    )
    p.add_argument(
        "--qe-max",
        type=positive_float(qe_unit),
        default=qe_default,
        help=qe_help or f"QE_max, the Eq. 3.1 target ({qe_unit})",
    )
    p.add_argument(
        "--capacity",
        type=int_at_least(3, "node slots"),
        default=None,
        help="node slots M (None: the GNG config's)",
    )
    p.add_argument(
        "--settle-iters",
        type=int,
        default=0,
        metavar="N",
        help="beyond the thesis: at least N ADAPTATION iterations on frame 1 (C-GNG/BC-GNG), so "
        "the grown graph does not creep over the first frames; 300 for tracks that feed "
        "the dynamics (BC-GNG's batch ADAPTATION has converged by then; 0: the thesis)",
    )
    p.add_argument(
        "--min-iters",
        type=int_at_least(0, "ADAPTATION iterations per frame"),
        default=0,
        metavar="N",
        help="ADAPTATION iterations every frame runs at least (0: the thesis, which adapts a "
        "frame only while its QE is above QE_max; 1 or more, beyond the thesis: the graph also "
        "follows motion smaller than QE_max, and creeps on a resting object)",
    )
    p.add_argument(
        "--object",
        choices=THESIS_OBJECTS,
        default=None,
        help="the object's thesis settings (the towel: outlier sigma 0.6 x QE_max for C-GNG and "
        "BC-GNG, the others 4); default: the object a synthetic recording names, else 4",
    )
    p.add_argument(
        "--max-points",
        type=int_at_least(2, "points per frame"),
        default=2048,
        help="points per frame (deterministic subsampling)",
    )
    p.add_argument(
        "--frames",
        type=int_at_least(1, "frames"),
        default=None,
        help="track at most this many frames",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of GNG")
    p.add_argument(
        "--motion",
        choices=("flow", "none"),
        default=None,
        help="flow (beyond the thesis): before each frame's ADAPTATION the nodes move with the "
        "dense optical flow between the two frames (Farneback, at the nodes' pixels; nodes "
        "without trustworthy flow move with their graph neighbours), so they follow the "
        "material; none: the thesis' tracking. Default: flow where colour frames exist and the "
        "method is continual (bcgng, cgng), else none",
    )
    p.add_argument(
        "--bridging-edges",
        choices=("drop", "keep"),
        default=None,
        help="drop (beyond the thesis): after each frame's ADAPTATION, the edges whose points "
        "(a quarter, half and three quarters along, projected into the image) leave the "
        "object's mask -- across the pressing finger or a slit -- are left out of that frame's "
        "graph; keep: the thesis' edges, removed only by age. Default: drop with --motion flow, "
        "keep with --motion none",
    )
    p.add_argument("--plot-frames", type=int, default=5, help="frames shown in the PNG")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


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
        type=_ints(4),
        default=None,
        metavar="X,Y,W,H",
        help="rectangle inside the object on the first frame (pixels); default: the recording's "
        "metadata",
    )
    p.add_argument(
        "--color",
        type=_floats(3),
        default=None,
        metavar="R,G,B",
        help="object color (0-255) instead of --roi",
    )
    p.add_argument(
        "--depth-range",
        type=_floats(2),
        default=None,
        metavar="NEAR,FAR",
        help="depth crop (m); default: the metadata's, else around the object on frame 1",
    )
    p.add_argument(
        "--marker-dict",
        default="DICT_5X5_50",
        help="cv2.aruco predefined dictionary of the markers",
    )
    p.add_argument("--marker-length", type=float, default=0.018, help="marker side (m)")
    p.add_argument("--border-bits", type=int, default=1, help="marker border width (bits)")
    p.add_argument(
        "--finger-ids",
        type=_ints(3),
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
        "--depth-scale", type=float, default=0.001, help="metres per depth unit (bags carry none)"
    )
    bag.add_argument("--color-topic", default=None, help="default /camera/color/image_raw")
    bag.add_argument(
        "--depth-topic", default=None, help="default /camera/aligned_depth_to_color/image_raw"
    )
    bag.add_argument("--info-topic", default=None, help="default /camera/color/camera_info")
    bag.add_argument("--joint-topic", default=None, help="default /joint_states")


def output_paths(out: str) -> tuple[Path, Path]:
    """``(track file, png)``: OUT.npz + OUT.png, or OUT/tracks.npz + OUT/tracks.png for a folder.
    Creates nothing; an existing file that is not ``.npz`` is a ``UsageError``."""
    out = Path(out)
    if out.suffix == ".npz":
        return out, out.with_suffix(".png")
    if out.exists() and not out.is_dir():
        raise UsageError(
            f"--out {str(out)!r} is an existing file, neither a .npz track file nor a folder; "
            f"give OUT.npz or a folder"
        )
    return out / "tracks.npz", out / "tracks.png"


def prepare_outputs(args, inputs) -> tuple[Path, Path]:
    """:func:`output_paths` checked against ``inputs`` and ``--force``
    (:func:`~deformjax.commands._safety.check_outputs`), with the output folder created."""
    track_path, png_path = output_paths(args.out)
    check_outputs((track_path, png_path), inputs, force=args.force)
    track_path.parent.mkdir(parents=True, exist_ok=True)
    return track_path, png_path


def gng_config(gng, args):
    overrides = {
        "qe_max": float(args.qe_max),
        "settle_iters": int(args.settle_iters),
        "min_iters": int(args.min_iters),
        "object_name": args.object,
    }
    if args.capacity is not None:
        overrides["capacity"] = int(args.capacity)
    return gng.Config.thesis(args.method, **overrides)


def resolve_motion(args, has_frames: bool) -> str:
    """``--motion`` for this run: its default (flow where colour frames exist and the method is
    continual), or the user's choice checked against the method and the input."""
    if args.motion is None:
        return "flow" if has_frames and args.method != "gng" else "none"
    if args.motion == "flow" and args.method == "gng":
        raise UsageError(
            "--motion flow moves the previous frame's nodes, but --method gng grows every frame "
            "from scratch: use --method bcgng or cgng, or --motion none"
        )
    if args.motion == "flow" and not has_frames:
        raise UsageError(
            "--motion flow needs colour frames to measure the image motion, and this input has "
            "none (the demo, a stored cloud): use --motion none"
        )
    return args.motion


def resolve_bridging(args, motion: str, has_masks: bool) -> str:
    """``--bridging-edges`` for this run: drop with flow, keep without, or the user's choice
    checked against the input (dropping needs each frame's object mask)."""
    if args.bridging_edges is None:
        return "drop" if motion == "flow" and has_masks else "keep"
    if args.bridging_edges == "drop" and not has_masks:
        raise UsageError(
            "--bridging-edges drop checks each edge against the frame's object mask, and this "
            "input has no frames to segment (the demo, a stored cloud): use --bridging-edges keep"
        )
    return args.bridging_edges


def run_gng(gng, points, masks, cfg, seed, predicted=None, edge_filter=None):
    """``gng.track`` on host arrays -> numpy states and infos; ``predicted`` is its callback
    (e.g. a :class:`~deformjax.perception.flow.FlowPredictor` for ``--motion flow``), and
    ``edge_filter`` its other one (e.g. a
    :class:`~deformjax.perception.segmentation.MaskEdgeFilter` for ``--bridging-edges drop``)."""
    import jax
    import jax.numpy as jnp

    states, infos = gng.track(
        jnp.asarray(points),
        jnp.asarray(masks),
        cfg,
        jax.random.key(seed),
        predicted=predicted,
        edge_filter=edge_filter,
    )
    return jax.tree_util.tree_map(np.asarray, states), jax.tree_util.tree_map(np.asarray, infos)


def plot_frames(T: int, n: int) -> np.ndarray:
    return np.unique(np.linspace(0, T - 1, max(1, min(n, T))).round().astype(int))


def _demo(args):
    from deformjax.gng import shapes

    kwargs = {"seed": args.seed}
    if args.frames is not None:
        kwargs["frames"] = args.frames
    seq = shapes.squeezed_cuboid(n_points=args.max_points, **kwargs)
    frames, masks = np.asarray(seq.frames, np.float32), np.asarray(seq.masks, bool)
    extra = {
        k: np.asarray(getattr(seq, k)) for k in seq._fields if k not in ("frames", "masks", "dt")
    }
    T = frames.shape[0]
    fingertips = np.zeros((T, 3, 7), np.float32)
    fingertips[..., 3] = 1.0  # identity orientation; valid=False: the demo has no hand
    return (
        frames,
        masks,
        fingertips,
        np.zeros((T, 3), bool),
        float(seq.dt),
        extra,
        "squeezed cuboid (demo)",
    )


def _aruco_dictionary(name: str) -> int:
    import cv2

    value = getattr(cv2.aruco, name, None)
    if not name.startswith("DICT_") or not isinstance(value, int):
        known = ", ".join(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise ValueError(f"--marker-dict {name!r} is not a cv2.aruco dictionary; one of: {known}")
    return value


def _recording(args):
    from deformjax import io, perception

    bag_options = {
        k: v
        for k, v in (
            ("color_topic", args.color_topic),
            ("depth_topic", args.depth_topic),
            ("info_topic", args.info_topic),
            ("joint_topic", args.joint_topic),
        )
        if v
    }
    if io.is_bag(args.recording):
        bag_options["depth_scale"] = float(args.depth_scale)  # bags carry no depth scale
    try:
        rec = io.open_recording(args.recording, **bag_options)
    except io.NoImagesError as err:
        return _stored_cloud(args, err)
    rec.require_depth("3-D tracking")
    first = next(rec.frames(), None)
    if first is None:
        raise ValueError(f"{rec.source}: the recording has no frames")
    seg = perception.make_segmenter(
        first.rgb,
        first.depth,
        roi=args.roi,
        color_rgb=args.color,
        depth_range=args.depth_range,
        depth_scale=rec.depth_scale,
        intrinsics=rec.intrinsics,
        meta=rec.meta,
    )
    motion = resolve_motion(args, has_frames=True)
    bridging = resolve_bridging(args, motion, has_masks=True)
    if motion == "flow" or bridging == "drop":
        from deformjax.perception.flow import MaskLog

        seg = MaskLog(seg)  # the flow and the edge filter check against each frame's mask
    markers = (
        None
        if args.no_markers
        else perception.MarkerConfig(
            dictionary=_aruco_dictionary(args.marker_dict),
            marker_length_m=args.marker_length,
            finger_ids=tuple(args.finger_ids),
            border_bits=args.border_bits,
        )
    )
    T = rec.num_frames if args.frames is None else min(rec.num_frames, args.frames)
    # only --frames limits the frames: num_frames is an estimate for some readers (RealSense,
    # video containers), so limiting by it could drop the last frames; T sizes the progress bar.
    obs = perception.observe_rgbd(
        rec.frames(limit=args.frames),
        seg,
        rec.intrinsics,
        rec.depth_scale,
        dt=rec.dt,
        max_points=args.max_points,
        markers=markers,
        on_missing="zeros" if args.allow_missing_fingers else "raise",
        total=T,
        progress=not args.no_progress,
    )
    T = obs.points.shape[0]
    extra = {
        "motion": np.array(motion),
        "bridging_edges": np.array(bridging),
        "mask_pixels": obs.mask_pixels,
        "fingertips_raw": obs.fingertips_raw,
        "fingertips_source": np.array("none" if markers is None else "markers"),
        "intrinsics": np.asarray(rec.intrinsics),
        "depth_scale": np.float64(rec.depth_scale),
    }
    for key in ("particles", "fingertips", "contact"):
        if key in rec.meta:
            extra[f"{key}_gt" if key != "particles" else key] = np.asarray(rec.meta[key])[:T]
    if "object_mask" in rec.meta:
        extra["object_mask_pixels"] = np.asarray(rec.meta["object_mask"])[:T].reshape(T, -1).sum(1)
    if "object_name" in rec.meta:
        extra["object_name"] = np.array(str(rec.meta["object_name"]))
    if rec.joint_states:
        extra["joint_names"] = np.array(list(rec.joint_states))
        extra["joint_positions"] = np.stack([v[:T] for v in rec.joint_states.values()], axis=1)
    if not obs.points_mask.any():
        raise ValueError(
            f"{rec.source}: the object was not found in any frame; check --roi/--color and "
            f"--depth-range"
        )
    if motion == "flow":  # read the frames a second time, in order, while tracking
        from deformjax.perception.flow import FlowPredictor, InOrder

        frames = InOrder(rec.frames(limit=args.frames))
        extra["motion_predictor"] = FlowPredictor(
            lambda t: frames(t).rgb,
            masks=seg,
            depths=lambda t: frames(t).depth,
            intrinsics=rec.intrinsics,
            depth_scale=rec.depth_scale,
        )
    if bridging == "drop":
        extra["edge_filter"] = perception.segmentation.MaskEdgeFilter(
            seg, intrinsics=np.asarray(rec.intrinsics)
        )
    return (
        obs.points,
        obs.points_mask,
        obs.fingertips,
        obs.fingertip_seen,
        obs.dt,
        extra,
        Path(str(args.recording)).name,
    )


def _stored_cloud(args, err):
    """A synthetic file saved without images: track its stored visible-surface cloud, with the
    ground-truth fingertip poses (there are no frames to run perception on)."""
    from deformjax import io
    from deformjax.perception import subsample_indices

    traj = io.load_synthetic(args.recording)
    if traj.cloud is None:
        raise err
    given = [
        flag
        for flag, value in (
            ("--roi", args.roi),
            ("--color", args.color),
            ("--depth-range", args.depth_range),
        )
        if value is not None
    ]
    if given:
        raise UsageError(
            f"{err}, so {' and '.join(given)} (which act on its frames) cannot apply; its stored "
            f"surface cloud is tracked as it is: leave {' and '.join(given)} out"
        )
    resolve_bridging(args, resolve_motion(args, has_frames=False), has_masks=False)
    print(
        f"note: {err}; tracking its stored surface cloud and ground-truth fingertip poses instead",
        file=sys.stderr,
    )
    T = traj.cloud.shape[0] if args.frames is None else min(args.frames, traj.cloud.shape[0])
    points = np.zeros((T, args.max_points, 3), np.float32)
    masks = np.zeros((T, args.max_points), bool)
    for t in range(T):
        valid = np.asarray(traj.cloud[t])[np.asarray(traj.cloud_mask[t], bool)]
        keep = subsample_indices(valid.shape[0], args.max_points)
        points[t, : keep.size] = valid[keep]
        masks[t, : keep.size] = True
    extra = {
        "particles": np.asarray(traj.particles)[:T],
        "fingertips_gt": np.asarray(traj.fingertips)[:T],
        "contact_gt": np.asarray(traj.contact)[:T],
        "fingertips_source": np.array("ground_truth"),
        "object_name": np.array(str(traj.object_name)),
    }
    return (
        points,
        masks,
        np.asarray(traj.fingertips, np.float32)[:T],
        np.ones((T, 3), bool),
        float(traj.dt),
        extra,
        Path(str(args.recording)).name,
    )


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
        if args.demo:
            resolve_bridging(args, resolve_motion(args, has_frames=False), has_masks=False)
        track_path, png_path = prepare_outputs(args, [] if args.demo else [args.recording])
        check_video_output(args.video, [args.recording, track_path], args.force)
        points, masks, tips, tips_valid, dt, extra, name = (
            _demo(args) if args.demo else _recording(args)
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

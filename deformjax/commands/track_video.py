"""Track an object's silhouette in a color video or image folder (2-D, pixel units) with BC-GNG.

The object is segmented by the color of ``--roi`` (a rectangle inside the object on the first
frame): ``--segmentation grabcut`` (default) learns a two-class colour model there and follows the
object with a graph cut propagated from frame to frame, cutting the red fingertip ball out
(:mod:`deformjax.perception.graphcut`); ``--segmentation hsv`` is the thesis' HSV back-projection
(Section 3.2.2 without depth). The mask's pixels become 2-D points
(deterministically subsampled to ``--max-points``), and BC-GNG (or C-GNG/GNG) tracks them with
QE_max in pixels (by default set from the object's size on the first frame, see
:func:`auto_qe_max`). Writes OUT.npz (a track file: positions [T,M,2] px, node_mask, adjacency,
qe, the masks' pixel counts as ``extra mask_pixels``, the tracked frames' size as ``extra
image_width_px`` / ``image_height_px``) and OUT.png, an overlay strip of a few
frames.
Works from any viewpoint (e.g. a side camera); parts of other colors (a finger) are not the object.
``--motion flow`` (default for the continual methods; beyond the thesis) moves the nodes with the
optical flow between frames before each ADAPTATION (:mod:`deformjax.perception.flow`), so they
follow the material; ``--motion none`` is the thesis' tracking. ``--bridging-edges drop``
(default with ``--motion flow``; beyond the thesis) leaves the edges that cross the background
(around the pressing finger, across a slit) out of each frame's graph
(:class:`~deformjax.perception.segmentation.MaskEdgeFilter`); ``keep`` (default with
``--motion none``) is the thesis' graph, whose edges go only by age. ``--pusher-contact on``
(default with ``--motion flow``; beyond the thesis) keeps the flow's predicted nodes out of the
pusher's ball and rod and moves a node left far off the mask onto it
(:class:`~deformjax.perception.contact.PusherContact`); ``off`` uses the flow as it is.

The pusher's track is written beside the graph (the dynamics' contact node, the 2-D analogue of the
thesis' fingertip markers, Section 4.3.1): found by the colour of its ball
(``--pusher-color``, :func:`~deformjax.perception.pusher.track_pusher`) or read from a text file
of ``x y`` rows (``--pusher-file``, the ``finger_position.txt`` format; a recording folder's own
``finger_position.txt`` where neither option is given). The track file then has
``fingertips [T,C,2]`` px (C = 1: the ball's centre; C = 0 without a pusher),
``fingertip_valid [T,C]``, ``units`` = ``"px"`` and ``contact_radius`` px, the radius of the
contact edges: the ball's radius plus :data:`CONTACT_MARGIN_X_QE` x QE_max (see there).

Departure: the thesis gives QE_max in metres (5 mm) for clouds in metric units; a pixel target
depends on the camera's resolution and distance, so one fixed default in pixels would be far too
fine for one recording and coarse for another.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np

from deformjax.commands._safety import (
    UsageError,
    add_force_argument,
    add_video_argument,
    check_video_output,
    gng_warnings,
    positive_float,
)
from deformjax.commands._tracking import (
    add_gng_arguments,
    gng_config,
    plot_frames,
    prepare_outputs,
    resolve_bridging,
    resolve_motion,
    roi_px,
    run_gng,
)

# QE_max / sqrt(silhouette area). M nodes quantize a uniform region of area A with a mean distance
# of about 0.4 sqrt(A / M) (0.377 for the ideal hexagonal cells), so this target needs about 65
# nodes: the default 128 slots leave room for a silhouette that doubles its area under the press.
AUTO_QE_FRACTION = 0.05


CONTACT_MARGIN_X_QE = 2.0
"""``contact_radius`` = ball radius + this x QE_max (px). Neighbouring nodes lie about
2.5 QE_max apart (the mean quantisation distance 0.4 sqrt(A / M) is QE_max), so the first layer of
nodes under the ball sits about half that from its surface, plus the few pixels segmentation cuts
out around the ball: a margin of 2 QE_max reaches that layer and not the next. The thesis' 2.3 cm
contact sphere around a 1.8 cm marker leaves a margin of the same order (1.4 cm, 2.8 x its 5 mm
QE_max)."""


def contact_radius_px(ball_radius_px: float, qe_max_px: float) -> float:
    """The contact edges' radius (px) for a pusher ball of ``ball_radius_px`` and QE_max."""
    return float(ball_radius_px) + CONTACT_MARGIN_X_QE * float(qe_max_px)


def auto_qe_max(mask_pixels: int) -> float:
    """The default QE_max (px) for a silhouette of ``mask_pixels`` pixels on the first frame."""
    return AUTO_QE_FRACTION * float(np.sqrt(mask_pixels))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "path",
        help="video file, folder of images (natural sort), or a recording folder laid out like "
        "../shared/real/<name>/ (its video.mp4, else its images/)",
    )
    p.add_argument(
        "--roi",
        type=roi_px,
        default=None,
        metavar="X,Y,W,H",
        help="rectangle inside the object on the first frame (pixels); needed, unless PATH is a "
        "recording folder with a roi.txt (x y w h)",
    )
    p.add_argument(
        "--segmentation",
        choices=("grabcut", "hsv"),
        default="grabcut",
        help="grabcut: two-class colour model + graph cut propagated frame to frame, the red "
        "fingertip ball cut out (holds on shaded real frames); hsv: the thesis' HSV "
        "back-projection of the ROI's colour",
    )
    p.add_argument(
        "--pusher-color",
        type=_pusher_color,
        action=_GivenColor,
        default="red",
        metavar="NAME|R,G,B|none",
        help="colour of the pusher's fingertip ball, cut out of the object by --segmentation "
        "grabcut: a name (red, orange, yellow, green, cyan, blue, magenta), an R,G,B sample of a "
        "ball pixel, or none (default red)",
    )
    p.add_argument(
        "--pusher-rod",
        choices=("up", "down", "left", "right", "none"),
        default="up",
        help="direction in the image in which the rod holding the ball leaves it; the rod is cut "
        "out with the ball by --segmentation grabcut (default up: a finger pressing from above)",
    )
    p.add_argument(
        "--pusher-file",
        default=None,
        metavar="finger_position.txt",
        help="read the pusher's track (written beside the graph as its contact node) from a text "
        "file of 'x y' pixel rows, one per frame, instead of finding its ball by --pusher-color "
        "in every frame; default: a recording folder's finger_position.txt where neither this "
        "nor --pusher-color is given",
    )
    p.set_defaults(pusher_color_given=False)
    p.add_argument(
        "--pusher-radius",
        type=positive_float("pixels"),
        default=None,
        metavar="PX",
        help="the pusher ball's radius (px); default: a recording folder's "
        "finger_radius_px.txt, else measured from its colour (the median over the frames it is "
        "found in)",
    )
    p.add_argument("--out", required=True, help="output track file (.npz) or folder")
    add_force_argument(p)
    add_video_argument(p)
    add_gng_arguments(
        p,
        None,
        "px",
        qe_help=f"QE_max, the Eq. 3.1 target (px); default {AUTO_QE_FRACTION:g} x the square root "
        f"of the object's area on the first frame (in pixels), which the default 128 node slots "
        f"reach",
    )
    p.add_argument(
        "--fps",
        type=positive_float("frames per second"),
        default=None,
        help="frame rate (default: the video's; a recording folder's images/ 40, the rate of "
        "the dataset's videos; other image folders 30)",
    )
    p.add_argument(
        "--pusher-contact",
        choices=("on", "off"),
        default=None,
        help="on (beyond the thesis; --motion flow only): a node the flow predicts inside the "
        "pusher's ball or its rod is moved out to its boundary, and one left more than "
        f"{CONTACT_SNAP_X_QE:g} x QE_max off the object's mask moves to the nearest object pixel. "
        "Default: on with --motion flow and a pusher (--pusher-color or --pusher-file)",
    )
    p.add_argument(
        "--on-bad-frame",
        choices=("error", "skip"),
        default="error",
        help="a damaged (truncated, undecodable) image in a folder: stop with an error naming it, "
        "or skip it with a warning (the other frames keep their times); a video that decodes "
        "fewer frames than it lists is said in the summary either way",
    )


CONTACT_SNAP_X_QE = 0.25
"""``--pusher-contact``'s snap tolerance in QE_max: a node farther than this from the object's
mask moves onto it (nearer ones keep the flow's position; see ``docs/segmentation.md``)."""


class _GivenColor(argparse.Action):
    """Stores ``--pusher-color`` and notes that it was given: a pusher found by a colour the user
    chose is not replaced by a recording folder's ``finger_position.txt``."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        namespace.pusher_color_given = True


def _pusher_color(text: str):
    from deformjax.perception.pusher import NAMED_HUES_DEG, BallColor

    text = text.strip().lower()
    if text == "none":
        return None
    if text in NAMED_HUES_DEG:
        return text
    try:
        rgb = tuple(int(v) for v in text.split(","))
    except ValueError:
        rgb = ()
    if len(rgb) != 3:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a colour name ({', '.join(NAMED_HUES_DEG)}), an R,G,B sample in "
            f"0..255 or none"
        )
    try:
        BallColor.of(rgb)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return rgb


def read_recording(args, io):
    """The recording at ``args.path``: a video, a folder of images, or a folder laid out like
    ``shared/real/<name>/`` (no images of its own: its ``video.mp4``, which the labels and the
    finger track index, else its ``images/``, at :data:`deformjax.io.real.IMAGES_FPS` unless
    ``--fps`` says otherwise, the rate :func:`deformjax.io.real.read_real` and the real preset
    give it)."""
    from deformjax.io.real import IMAGES_DIR, IMAGES_FPS, VIDEO_FILE

    path, fps = args.path, args.fps or 30.0
    if is_recording_folder(path):
        if os.path.isfile(os.path.join(path, VIDEO_FILE)):
            return io.read_video(os.path.join(path, VIDEO_FILE), fps=args.fps)
        path, fps = os.path.join(path, IMAGES_DIR), args.fps or IMAGES_FPS
    if os.path.isdir(path):
        return io.read_image_folder(path, fps=fps, on_bad_frame=args.on_bad_frame)
    return io.read_video(path, fps=args.fps)


def is_recording_folder(path: str) -> bool:
    """Whether ``path`` is a folder laid out like ``shared/real/<name>/``: no images of its own,
    a ``video.mp4`` or an ``images/`` folder."""
    from deformjax.io.images import list_images
    from deformjax.io.real import IMAGES_DIR, VIDEO_FILE

    return (
        os.path.isdir(path)
        and not list_images(path)
        and (
            os.path.isfile(os.path.join(path, VIDEO_FILE))
            or os.path.isdir(os.path.join(path, IMAGES_DIR))
        )
    )


def recording_defaults(args) -> list[str]:
    """For a recording folder (``shared/real/<name>/``'s layout: a ``video.mp4`` or an
    ``images/`` folder, no images of its own), the options left out that its files give:
    ``--roi`` from its ``roi.txt``, ``--pusher-radius`` from its ``finger_radius_px.txt``, and
    ``--pusher-file`` its ``finger_position.txt`` where neither ``--pusher-file`` nor
    ``--pusher-color`` is given (:mod:`deformjax.io.real`; the real preset reads the pusher from
    that file too), each file read only for the option it gives. Sets them on ``args`` and
    returns what was taken, one line each. ``UsageError`` where ``--roi`` is left out and no
    ``roi.txt`` gives it, or the file read is malformed. A plain folder of images gives none."""
    from deformjax.io import real as R

    path = args.path
    folder = is_recording_folder(path)
    roi_file = os.path.join(path, R.ROI_FILE)
    radius_file = os.path.join(path, R.FINGER_RADIUS_FILE)
    taken = []
    if args.roi is None:
        if not (folder and os.path.isfile(roi_file)):
            raise UsageError(
                "--roi X,Y,W,H is needed: a rectangle inside the object on the first frame "
                f"(pixels); a recording folder may give it in its {R.ROI_FILE} (x y w h)"
            )
        try:  # the rectangle's place in the first frame is checked as --roi's is
            args.roi = R.read_roi(Path(roi_file))
        except (OSError, ValueError) as err:
            raise UsageError(str(err)) from None
        taken.append(f"--roi {','.join(map(str, args.roi))} from {roi_file}")
    if args.pusher_radius is None and folder and os.path.isfile(radius_file):
        try:
            args.pusher_radius = R.read_finger_radius(Path(radius_file))
        except ValueError as err:
            raise UsageError(str(err)) from None
        taken.append(f"--pusher-radius {args.pusher_radius:g} from {radius_file}")
    finger_file = os.path.join(path, R.FINGER_FILE)
    chosen = args.pusher_file is not None or args.pusher_color_given
    if folder and not chosen and os.path.isfile(finger_file):
        args.pusher_file = finger_file
        taken.append(
            f"--pusher-file {finger_file}, the folder's pusher track (give --pusher-color to "
            "find the ball by its colour instead)"
        )
    return taken


def _pusher_file(args):
    """The ``--pusher-file`` track (radius still unknown: NaN), checked before any frame is read;
    ``None`` without the option."""
    if args.pusher_file is None:
        return None
    from deformjax.perception.pusher import read_pusher

    if not os.path.isfile(args.pusher_file):
        raise UsageError(f"--pusher-file {args.pusher_file!r} does not exist")
    if args.pusher_radius is None and args.pusher_color is None:
        raise UsageError(
            "--pusher-file gives the ball's centre only: give its radius with --pusher-radius PX "
            "(or a --pusher-color to measure it by)"
        )
    track = read_pusher(args.pusher_file, radius_px=args.pusher_radius or 1.0)
    if not np.isfinite(track.xy_px).all():
        raise UsageError(f"--pusher-file {args.pusher_file!r} holds NaN or infinite positions")
    return track


def _pusher(args, rec, T: int, from_file, stamps: list):
    """The pusher's :class:`~deformjax.perception.pusher.PusherTrack` over the T tracked frames,
    or ``None`` (with the reason, a warning) where there is none. ``stamps``: the tracked frames'
    time stamps (s); a ``--pusher-file``'s row of a frame is its index in the recording (stamp /
    frame interval), so the rows of skipped frames (``--on-bad-frame skip``) are left out too."""
    import dataclasses

    from deformjax.perception.pusher import track_pusher

    if from_file is not None:
        rows = np.rint(np.asarray(stamps[:T], np.float64) / rec.dt).astype(int)
        if len(rows) < T or (T and rows[-1] >= len(from_file.xy_px)):
            last = int(rows[-1]) + 1 if len(rows) else T
            raise ValueError(
                f"--pusher-file {args.pusher_file!r} has {len(from_file.xy_px)} rows but the "
                f"tracked frames reach frame {max(last, T)}; it needs one 'x y' row per frame of "
                f"the recording"
            )
        from_file = dataclasses.replace(
            from_file, xy_px=from_file.xy_px[rows], valid=from_file.valid[rows]
        )
    radius = args.pusher_radius
    if args.pusher_color is None and from_file is None:
        return None, None
    if from_file is None or radius is None:
        try:
            found = track_pusher(
                (f.rgb for f in rec.frames(limit=T)), args.pusher_color, radius_px=radius
            )
        except ValueError as err:
            if from_file is None:
                return None, f"{err}; the track file has no pusher"
            raise ValueError(f"{err}; or give --pusher-radius PX") from None
        if from_file is None:
            return dataclasses.replace(found, xy_px=found.xy_px[:T], valid=found.valid[:T]), None
        radius = found.radius_px
    return (
        dataclasses.replace(
            from_file, xy_px=from_file.xy_px[:T], valid=from_file.valid[:T], radius_px=radius
        ),
        None,
    )


def pusher_fields(T: int, pusher, qe_max_px: float) -> tuple[dict, dict]:
    """``(fields, extra)`` of a 2-D track file (:class:`~deformjax.tracks.Tracks`) for the
    pusher's track: ``fingertips [T,C,2]``, ``fingertip_valid [T,C]``, ``units`` and
    ``contact_radius`` (px; ``None`` without a pusher), and the ball's radius in ``extra``."""
    C = 0 if pusher is None else 1
    xy = np.zeros((T, C, 2), np.float32)
    valid = np.zeros((T, C), bool)
    radius = None  # no pusher, no contact region
    if pusher is not None:
        xy[:, 0] = pusher.xy_px[:T]
        valid[:, 0] = pusher.valid[:T]
        radius = contact_radius_px(pusher.radius_px, qe_max_px)
    extra = {} if pusher is None else {"pusher_radius_px": np.float64(pusher.radius_px)}
    fields = dict(fingertips=xy, fingertip_valid=valid, units="px", contact_radius=radius)
    return fields, extra


def _stamped(frames, stamps: list):
    """``frames``, appending each one's time stamp to ``stamps`` as it passes."""
    for frame in frames:
        stamps.append(frame.stamp_s)
        yield frame


def main(args: argparse.Namespace) -> int:
    from deformjax import gng, io, perception
    from deformjax.io.images import DamagedImageError, FrameSkippedWarning
    from deformjax.perception.flow import FlowPredictor, MaskLog
    from deformjax.perception.overlay import draw_graph, save_strip
    from deformjax.tracks import IMAGE_HEIGHT_KEY, IMAGE_WIDTH_KEY, Tracks, save_tracks

    skipped, stamps = [], []
    qe_max = args.qe_max
    try:
        # validated before any frame is read; an automatic QE_max is set from the first frame
        cfg = gng_config(gng, argparse.Namespace(**{**vars(args), "qe_max": qe_max or 1.0}))
        motion = resolve_motion(args, has_frames=True)
        if args.pusher_contact == "on" and motion != "flow":
            raise UsageError(
                "--pusher-contact on constrains the flow's predicted nodes, and --motion none "
                "predicts none: use --motion flow, or leave --pusher-contact out"
            )
        for line in recording_defaults(args):
            print(f"track-video: {line}")
        from_file = _pusher_file(args)
        track_path, png_path = prepare_outputs(args, [args.path])
        check_video_output(args.video, [args.path, track_path, png_path], args.force)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", FrameSkippedWarning)
            rec = read_recording(args, io)
            first = next(rec.frames(), None)
            if first is None:
                raise ValueError(f"{rec.source}: no frame could be decoded")
            if args.segmentation == "grabcut":
                seg = perception.GraphCutSegmenter.from_roi(
                    first.rgb,
                    args.roi,
                    pusher_color=args.pusher_color,
                    pusher_rod=None if args.pusher_rod == "none" else args.pusher_rod,
                )
            else:
                seg = perception.Segmenter.from_roi(first.rgb, roi=args.roi)
            if args.qe_max is None:
                area = int(np.count_nonzero(seg(first.rgb)))
                if area == 0:
                    raise ValueError(
                        f"the ROI's color selects no pixel of the first frame of {args.path}; "
                        f"check --roi"
                    )
                qe_max = auto_qe_max(area)
                cfg = cfg.replace(qe_max=qe_max)
                if isinstance(seg, perception.GraphCutSegmenter):
                    seg.reset()  # it propagates its mask: start the sequence from frame 0 again
            T = rec.num_frames if args.frames is None else min(rec.num_frames, args.frames)
            ids = plot_frames(T, args.plot_frames)
            # only --frames limits the frames: num_frames is an estimate for some readers
            # (video containers), so limiting by it could drop the last frames; T sizes the bar.
            bridging = resolve_bridging(args, motion, has_masks=True)
            if motion == "flow" or bridging == "drop":  # keep every mask: flow and edges use them
                seg = MaskLog(seg)
            obs = perception.observe_color(
                _stamped(rec.frames(limit=args.frames), stamps),
                seg,
                dt=rec.dt,
                max_points=args.max_points,
                keep=ids,
                total=T,
                progress=not args.no_progress,
            )
        for w in caught:
            if issubclass(w.category, FrameSkippedWarning):
                if str(w.message) not in skipped:  # the first frame is read twice
                    skipped.append(str(w.message))
            else:
                warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    except UsageError as err:
        print(f"deformjax track-video: {err}", file=sys.stderr)
        return 2
    except DamagedImageError as err:
        print(
            f"deformjax track-video: {err}; replace it, or pass --on-bad-frame skip",
            file=sys.stderr,
        )
        return 1
    except (ValueError, FileNotFoundError) as err:
        print(f"deformjax track-video: {err}", file=sys.stderr)
        return 1
    if not obs.points_mask.any():
        print(
            f"deformjax track-video: the ROI's color is found in no frame of {args.path}",
            file=sys.stderr,
        )
        return 1
    T = obs.points.shape[0]
    try:  # before tracking: the contact constraint needs the pusher's track
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FrameSkippedWarning)
            pusher, no_pusher = _pusher(args, rec, T, from_file, stamps)
    except ValueError as err:
        print(f"deformjax track-video: pusher: {err}", file=sys.stderr)
        return 1
    if no_pusher:
        skipped.append(no_pusher)
    if args.pusher_contact == "on" and pusher is None:
        print(
            "deformjax track-video: --pusher-contact on needs the pusher's track, and none was "
            "found: give --pusher-color or --pusher-file, or pass --pusher-contact off",
            file=sys.stderr,
        )
        return 1
    predictor = edge_filter = None
    contact = "off"
    if motion == "flow":  # the frames are read a second time, in order, while tracking
        predictor = FlowPredictor((f.rgb for f in rec.frames(limit=args.frames)), masks=seg)
        if pusher is not None and args.pusher_contact != "off":
            from deformjax.perception.contact import PusherContact

            predictor = PusherContact(
                predictor,
                pusher.xy_px,
                pusher.radius_px,
                rod="up" if args.pusher_rod == "none" else args.pusher_rod,
                rod_half_width_px=0.0 if args.pusher_rod == "none" else None,
                masks=seg,
                snap_tolerance_px=CONTACT_SNAP_X_QE * qe_max,
            )
            contact = "on"
    if bridging == "drop":
        edge_filter = perception.segmentation.MaskEdgeFilter(seg)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FrameSkippedWarning)  # reported on the first read
            states, infos = run_gng(
                gng,
                obs.points,
                obs.points_mask,
                cfg,
                args.seed,
                predicted=predictor,
                edge_filter=edge_filter,
            )
    except ValueError as err:
        print(f"deformjax track-video: --motion flow: {err}", file=sys.stderr)
        return 1
    fields, pusher_extra = pusher_fields(T, pusher, qe_max)
    tracks = Tracks(
        positions=states.positions,
        node_mask=states.node_mask,
        adjacency=states.adjacency,
        qe=infos.qe,
        iterations=infos.iterations,
        dt=obs.dt,
        method=args.method,
        extra={
            "mask_pixels": obs.mask_pixels,
            "empty": np.asarray(infos.empty),
            "converged": np.asarray(infos.converged),
            "stamp_s": np.asarray(stamps, np.float64),  # with skipped frames, not t * dt
            "roi": np.asarray(args.roi, np.int32),
            "segmentation": np.array(args.segmentation),
            "motion": np.array(motion),
            "bridging_edges": np.array(bridging),
            "pusher_contact": np.array(contact),
            "qe_max": np.float64(qe_max),
            IMAGE_WIDTH_KEY: np.int32(first.rgb.shape[1]),  # one pixel size per dataset
            IMAGE_HEIGHT_KEY: np.int32(first.rgb.shape[0]),
            **pusher_extra,
        },
        **fields,
    )
    save_tracks(track_path, tracks)
    ids = [i for i in ids if i < T]
    tiles = [
        draw_graph(
            obs.kept_frames[i],
            tracks.positions[i],
            tracks.node_mask[i],
            tracks.adjacency[i],
            mask=obs.kept_masks[i],
        )
        for i in ids
    ]
    if pusher is not None:  # the contact radius around the pusher's centre, in magenta
        for tile, i in zip(tiles, ids, strict=True):
            centre = tuple(int(v) for v in np.round(pusher.xy_px[i]))
            r = int(round(contact_radius_px(pusher.radius_px, qe_max)))
            cv2.circle(tile, centre, r, (255, 0, 255), 1, cv2.LINE_AA)
    save_strip(png_path, tiles, labels=[f"frame {i}" for i in ids])
    found = (
        "no pusher"
        if pusher is None
        else f"the pusher in {int(pusher.valid.sum())} of {T} frames (ball radius "
        f"{pusher.radius_px:.1f} px, contact radius "
        f"{contact_radius_px(pusher.radius_px, qe_max):.1f} px)"
    )
    print(
        f"wrote {track_path} ({T} frames, mean QE {float(np.nanmean(infos.qe)):.2f} px against "
        f"QE_max {qe_max:.3g} px{'' if args.qe_max else ' (auto)'}, "
        f"{int(tracks.node_mask[-1].sum())} nodes, {found}) and {png_path}"
    )
    for warning in skipped + gng_warnings(infos, qe_max, cfg.capacity, "px", args.method):
        print(f"deformjax track-video: warning: {warning}", file=sys.stderr)
    if args.video:
        from deformjax.viz.video import write_track_video

        try:
            write_track_video(
                args.path, track_path, args.video, fps=args.fps, progress=not args.no_progress
            )
        except (ValueError, FileNotFoundError) as err:
            print(f"deformjax track-video: --video: {err}", file=sys.stderr)
            return 1
        print(f"wrote {args.video}")
    return 0

"""The point clouds ``deformjax track`` tracks, from one of three inputs: the built-in demo
(:func:`demo`), a recording run through perception (:func:`recording`: segmentation, point
clouds, fingertip markers, thesis Section 3.2.2 and 4.3.1), or a synthetic file saved without
images, whose stored surface cloud and ground-truth fingertip poses are tracked as they are
(:func:`stored_cloud`). Each gives :class:`Clouds`.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

from deformjax.commands._safety import UsageError
from deformjax.commands._tracking import resolve_bridging, resolve_motion


class Clouds(NamedTuple):
    """What a tracking run reads from its input.

    points [T, N, 3] m and masks [T, N]: the padded clouds; fingertips [T, 3, 7] (position,
    quaternion) and fingertip_valid [T, 3]; dt: seconds per frame; extra: arrays written into
    the track file as they are (ground truth, perception's own records), plus the optional
    ``motion_predictor`` and ``edge_filter`` callbacks of ``gng.track``; name: the input's name
    in the PNG's title."""

    points: np.ndarray
    masks: np.ndarray
    fingertips: np.ndarray
    fingertip_valid: np.ndarray
    dt: float
    extra: dict
    name: str


def demo(args) -> Clouds:
    """The built-in squeezed cuboid (:func:`deformjax.gng.shapes.squeezed_cuboid`): its clouds
    and no hand (every fingertip invalid)."""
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
    return Clouds(
        frames,
        masks,
        fingertips,
        np.zeros((T, 3), bool),
        float(seq.dt),
        extra,
        "squeezed cuboid (demo)",
    )


def aruco_dictionary(name: str) -> int:
    """``cv2.aruco``'s predefined dictionary ``name`` (``DICT_5X5_50``)."""
    import cv2

    value = getattr(cv2.aruco, name, None)
    if not name.startswith("DICT_") or not isinstance(value, int):
        known = ", ".join(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise ValueError(f"--marker-dict {name!r} is not a cv2.aruco dictionary; one of: {known}")
    return value


def recording(args) -> Clouds:
    """A recording through perception: each frame segmented by colour and depth
    (:func:`deformjax.perception.make_segmenter`), deprojected to a cloud, and the fingertip
    markers' poses (:func:`deformjax.perception.observe_rgbd`); with ``--motion flow`` and
    ``--bridging-edges drop``, the flow predictor and the edge filter in ``extra`` (popped by the
    caller). A synthetic file saved without images: :func:`stored_cloud`."""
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
        return stored_cloud(args, err)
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
            dictionary=aruco_dictionary(args.marker_dict),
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
    return Clouds(
        obs.points,
        obs.points_mask,
        obs.fingertips,
        obs.fingertip_seen,
        obs.dt,
        extra,
        Path(str(args.recording)).name,
    )


def segmentation_flags(args) -> list[str]:
    """The segmentation options given (``--roi``, ``--color``, ``--depth-range``): they act on a
    recording's frames, so inputs without frames refuse them."""
    options = (("--roi", args.roi), ("--color", args.color), ("--depth-range", args.depth_range))
    return [flag for flag, value in options if value is not None]


def stored_cloud(args, err) -> Clouds:
    """A synthetic file saved without images: track its stored visible-surface cloud, with the
    ground-truth fingertip poses (there are no frames to run perception on)."""
    from deformjax import io
    from deformjax.perception import subsample_indices

    traj = io.load_synthetic(args.recording)
    if traj.cloud is None:
        raise err
    given = segmentation_flags(args)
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
    return Clouds(
        points,
        masks,
        np.asarray(traj.fingertips, np.float32)[:T],
        np.ones((T, 3), bool),
        float(traj.dt),
        extra,
        Path(str(args.recording)).name,
    )

"""RealSense SDK recordings (``.bag``, or ``.db3`` from librealsense >= 2.57, written by
``rs.config.enable_record_to_file``, ``rs.recorder`` or the RealSense Viewer), played back with
``pyrealsense2`` (optional extra ``deformjax[realsense]``; it needs the system's libusb).
``pyrealsense2`` is imported only when a recording is read.

Depth is aligned to color with ``rs.align(rs.stream.color)`` (as the realsense2_camera node's
``aligned_depth_to_color`` topic, which the thesis used, Section 3.2.2); the depth scale comes from
the recorded device's depth sensor and the intrinsics from the color stream. Playback is not real
time, so no frame is dropped.
"""

from __future__ import annotations

import os

import numpy as np

from deformjax.io.recording import Frame, Recording


def _import_pyrealsense2():
    try:
        import pyrealsense2 as rs
    except ImportError as err:
        raise ImportError(
            "reading RealSense recordings needs pyrealsense2, which is not installed: "
            "pip install 'deformjax[realsense]' (it needs the system's libusb, e.g. "
            "apt-get install libusb-1.0-0). Alternatively read the .bag with rosbags: "
            "deformjax.io.read_bag(path, color_topic=..., depth_topic=...)"
        ) from err
    return rs


# Playback is polled every _WAIT_MS; _GIVE_UP_MS without a frame from a file that is still
# playing ends the read (a damaged file that stalls) instead of hanging.
_WAIT_MS, _GIVE_UP_MS = 500, 30_000


def read_realsense(path: str | os.PathLike, max_frames: int | None = None) -> Recording:
    """A :class:`~deformjax.io.recording.Recording` of a RealSense ``.bag``/``.db3`` recording."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"RealSense recording {path!r} does not exist")
    rs = _import_pyrealsense2()

    def start():
        # First ask for RGB8 color and Z16 depth (the SDK converts, e.g. from YUYV); some
        # recordings only play back their streams as recorded: then take those, convert here.
        err = None
        for request_formats in (True, False):
            pipeline = rs.pipeline()
            config = rs.config()
            rs.config.enable_device_from_file(config, path, repeat_playback=False)
            if request_formats:
                config.enable_stream(rs.stream.color, rs.format.rgb8)
                config.enable_stream(rs.stream.depth, rs.format.z16)
            try:
                profile = pipeline.start(config)
            except RuntimeError as e:
                err = e
                continue
            kinds = {s.stream_type() for s in profile.get_streams()}
            if not {rs.stream.color, rs.stream.depth} <= kinds:
                pipeline.stop()
                raise ValueError(
                    f"RealSense recording {path!r} lacks a color or depth stream "
                    f"(has {sorted(str(k) for k in kinds)})"
                )
            profile.get_device().as_playback().set_real_time(False)
            return pipeline, profile
        raise ValueError(
            f"cannot play back {path!r} with pyrealsense2 ({err}); does it hold color "
            f"and depth streams?"
        ) from err

    def to_rgb(color) -> np.ndarray:
        img = np.asanyarray(color.get_data()).copy()
        fmt = color.get_profile().format()
        if fmt == rs.format.rgb8:
            return img
        if fmt == rs.format.bgr8:
            return np.ascontiguousarray(img[..., ::-1])
        raise ValueError(f"{path!r}: color format {fmt} is not rgb8/bgr8; record color as rgb8")

    pipeline, profile = start()
    try:
        depth_scale = profile.get_device().first_depth_sensor().get_depth_scale()
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        K = np.array([[intr.fx, 0, intr.ppx], [0, intr.fy, intr.ppy], [0, 0, 1]], np.float64)
        fps = profile.get_stream(rs.stream.color).fps() or 30
        duration_s = profile.get_device().as_playback().get_duration().total_seconds()
    finally:
        pipeline.stop()
    n = int(round(duration_s * fps))
    if max_frames is not None:
        n = min(n, max_frames)

    def frames():
        pipeline, _ = start()
        align = rs.align(rs.stream.color)
        playback = pipeline.get_active_profile().get_device().as_playback()
        t, waited_ms = 0, 0
        try:
            while max_frames is None or t < max_frames:
                ok, fs = pipeline.try_wait_for_frames(_WAIT_MS)
                if not ok:
                    # The end of the file, or a machine too busy to decode in time: only the
                    # first ends the recording (a busy machine would otherwise lose frames).
                    waited_ms += _WAIT_MS
                    stopped = playback.current_status() == rs.playback_status.stopped
                    if stopped or waited_ms >= _GIVE_UP_MS:
                        break
                    continue
                waited_ms = 0
                fs = align.process(fs)
                color, depth = fs.get_color_frame(), fs.get_depth_frame()
                if not color or not depth:
                    continue
                yield Frame(to_rgb(color), np.asanyarray(depth.get_data()).copy(), t / fps)
                t += 1
        finally:
            pipeline.stop()

    return Recording(
        source=path,
        num_frames=n,
        dt=1.0 / fps,
        frame_fn=frames,
        intrinsics=K,
        depth_scale=float(depth_scale),
        meta={"frame_count_estimated": True},
    )

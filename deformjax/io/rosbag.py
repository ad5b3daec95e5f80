"""ROS1 (``.bag``) and ROS2 (folder with ``metadata.yaml``, ``.db3``/``.mcap``) bags, read with
``rosbags`` (no ROS install) and images decoded with ``rosbags-image``.

:func:`read_bag` returns a :class:`~deformjax.io.recording.Recording` of the color image, the
aligned depth image, the camera info's intrinsics and ``/joint_states`` matched by joint name.
Topic defaults are the ``realsense2_camera`` node's (the thesis' sensor driver, Section 3.2.1;
its ROS2 4.x layout ``/camera/camera/...`` is found too); every topic is an argument. How it works:

1. One pass over the bag's index reads the record timestamps of color, depth and joint messages
   (no image is decoded) and the first camera info.
2. Each color frame is paired with the depth frame nearest in time (within ``max_sync_s``; the
   driver stamps depth before or after color) and the joint state nearest in time; pairing is by
   stamp, never by message count, so a dropped message shifts no other pair. Color frames without
   a depth partner are dropped and counted (``meta["dropped_color_frames"]``). A color, depth or
   camera info topic that the bag declares but holds no message on is a ``ValueError`` naming it.
3. ``rec.frames()`` decodes the pairs lazily in a second pass.

Bags do not carry the depth scale: ``depth_scale`` is an argument (ROS ``16UC1`` depth images are
millimetres by convention, so 0.001; ``32FC1`` depth in metres is converted to ``uint16`` with it).
Compressed color (``sensor_msgs/CompressedImage``) is decoded; ``compressedDepth`` is not supported.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from deformjax.io.recording import Frame, Recording

COLOR_TOPIC = "/camera/color/image_raw"
DEPTH_TOPIC = "/camera/aligned_depth_to_color/image_raw"
INFO_TOPIC = "/camera/color/camera_info"
JOINT_TOPIC = "/joint_states"
# realsense2_camera 4.x on ROS2 publishes under /camera/camera/...: tried when a default is missing.
ROS2_DRIVER_PREFIX = "/camera/camera/"


def _import_rosbags():
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.image import message_to_cvimage
        from rosbags.typesys import Stores, get_typestore
    except ImportError as err:  # pragma: no cover - rosbags is in the test extra
        raise ImportError(
            "reading ROS bags needs rosbags and rosbags-image: pip install 'deformjax[ros]'"
        ) from err
    return AnyReader, message_to_cvimage, get_typestore(Stores.ROS2_HUMBLE)


def is_bag(path: str | os.PathLike) -> bool:
    """A ROS1 ``.bag`` file or a ROS2 bag folder (``metadata.yaml``) / ``.db3`` / ``.mcap`` file."""
    p = Path(path)
    return (p.is_file() and p.suffix in (".bag", ".db3", ".mcap")) or (
        p.is_dir() and (p / "metadata.yaml").exists()
    )


def _bag_path(path: Path) -> Path:
    # rosbags opens a ROS2 bag by its folder.
    return path.parent if path.suffix in (".db3", ".mcap") else path


def _nearest(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Index into ``dst`` (sorted) of the nearest value to each of ``src``."""
    j = np.clip(np.searchsorted(dst, src), 1, len(dst) - 1)
    return np.where(np.abs(dst[j - 1] - src) <= np.abs(dst[j] - src), j - 1, j)


def _intrinsics(msg) -> np.ndarray:
    k = getattr(msg, "k", None)
    if k is None:
        k = msg.K
    return np.asarray(k, np.float64).reshape(3, 3)


def read_bag(
    path: str | os.PathLike,
    *,
    color_topic: str = COLOR_TOPIC,
    depth_topic: str | None = DEPTH_TOPIC,
    info_topic: str = INFO_TOPIC,
    joint_topic: str | None = JOINT_TOPIC,
    joint_names: list[str] | None = None,
    depth_scale: float = 0.001,
    max_sync_s: float = 0.02,
) -> Recording:
    """Read a ROS1/ROS2 bag (see the module docstring). ``depth_topic=None`` reads color only;
    ``joint_topic=None`` skips joints (a missing default ``/joint_states`` is not an error; a
    missing ``joint_names`` entry, or a missing joint topic named explicitly, is). A missing
    image/info topic
    raises ``ValueError`` listing the bag's topics."""
    AnyReader, message_to_cvimage, typestore = _import_rosbags()
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"bag {str(path)!r} does not exist")
    bag = _bag_path(path)
    try:
        reader = AnyReader([bag], default_typestore=typestore)
        reader.open()
    except Exception as err:
        raise ValueError(
            f"cannot open {str(path)!r} as a ROS1 or ROS2 bag ({type(err).__name__}: {err})"
        ) from err
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}

        def conns(topic):
            return _connections(reader, topic)

        def missing(what, topic):
            listing = "\n  ".join(f"{t} ({m})" for t, m in sorted(topics.items()))
            hint = (
                " (this looks like a RealSense SDK recording: read it with read_realsense)"
                if any(t.startswith("/device_0/") for t in topics)
                else ""
            )
            return ValueError(
                f"bag {str(path)!r} has no {what} topic {topic!r}{hint}; pass the right topic "
                f"name. Topics in the bag:\n  {listing}"
            )

        def resolve(topic, default):
            if topic == default and topic not in topics:
                alt = ROS2_DRIVER_PREFIX + topic[len("/camera/") :]
                if alt in topics:
                    return alt
            return topic

        color_topic = resolve(color_topic, COLOR_TOPIC)
        info_topic = resolve(info_topic, INFO_TOPIC)
        depth_topic = resolve(depth_topic, DEPTH_TOPIC) if depth_topic else depth_topic
        for what, topic in (("color", color_topic), ("camera info", info_topic)) + (
            (("depth", depth_topic),) if depth_topic else ()
        ):
            if topic not in topics:
                raise missing(what, topic)

        def stamps(topic):
            return np.array(
                [ts for _, ts, _ in reader.messages(connections=conns(topic))], np.int64
            )

        def no_messages(what, topic, arg, extra=""):
            # A declared topic with no messages: a driver that crashed or a recording cut short.
            return ValueError(
                f"bag {str(path)!r}: {what} topic {topic!r} has no messages; pass the topic that "
                f"carries them ({arg}=..., --{arg.replace('_', '-')} on the command line){extra}"
            )

        color_ns = stamps(color_topic)
        if color_ns.size == 0:
            raise no_messages("color", color_topic, "color_topic")
        info_msg = None
        for c, _, raw in reader.messages(connections=conns(info_topic)):
            info_msg = reader.deserialize(raw, c.msgtype)
            break
        if info_msg is None:
            raise no_messages("camera info", info_topic, "info_topic")
        K = _intrinsics(info_msg)

        keep = np.arange(color_ns.size)
        depth_index = None
        if depth_topic:
            depth_ns = stamps(depth_topic)
            if depth_ns.size == 0:
                raise no_messages(
                    "depth", depth_topic, "depth_topic", "; depth_topic=None reads color only"
                )
            j = _nearest(color_ns, depth_ns) if depth_ns.size > 1 else np.zeros(color_ns.size, int)
            close = np.abs(depth_ns[j] - color_ns) <= max_sync_s * 1e9
            if not close.any():
                raise ValueError(
                    f"bag {str(path)!r}: no depth frame within {max_sync_s} s of any color frame; "
                    f"raise max_sync_s or check the topics"
                )
            keep, depth_index = keep[close], j[close]

        joint_states = None
        if joint_topic and joint_topic in topics:
            names, pos, jt = None, [], []
            for c, ts, raw in reader.messages(connections=conns(joint_topic)):
                msg = reader.deserialize(raw, c.msgtype)
                if names is None:
                    names = list(joint_names) if joint_names else list(msg.name)
                lookup = dict(zip(msg.name, np.asarray(msg.position, np.float64)))
                absent = [n for n in names if n not in lookup]
                if absent:
                    raise ValueError(
                        f"bag {str(path)!r}: {joint_topic} has no joints {absent} "
                        f"(its joints: {list(msg.name)})"
                    )
                pos.append([lookup[n] for n in names])
                jt.append(ts)
            if jt:
                jt, pos = np.asarray(jt, np.int64), np.asarray(pos)
                ji = _nearest(color_ns[keep], jt) if jt.size > 1 else np.zeros(keep.size, int)
                joint_states = {n: pos[ji, k] for k, n in enumerate(names)}
        elif joint_names or (joint_topic and joint_topic != JOINT_TOPIC):
            # Only the default /joint_states may be absent silently; a topic the caller named
            # (or joints asked for by name) that the bag lacks is a mistake worth reporting.
            raise missing("joint state", joint_topic)
    finally:
        reader.close()

    t0 = color_ns[keep[0]]
    n = keep.size
    dt = float(np.median(np.diff(color_ns[keep])) * 1e-9) if n > 1 else 1 / 30

    def decode_depth(msg) -> np.ndarray:
        img = np.asarray(message_to_cvimage(msg))
        if img.dtype == np.uint16:
            return img
        if img.dtype in (np.float32, np.float64):  # 32FC1 metres
            img = np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0)
            return np.clip(np.round(img / depth_scale), 0, 65535).astype(np.uint16)
        raise ValueError(
            f"bag {str(path)!r}: depth encoding {msg.encoding!r} is not 16UC1 or 32FC1"
        )

    def frames():
        reader = AnyReader([bag], default_typestore=typestore)
        reader.open()
        try:
            want_color = {int(c): k for k, c in enumerate(keep)}
            want_depth: dict[int, list[int]] = {}
            if depth_index is not None:
                for k, d in enumerate(depth_index):
                    want_depth.setdefault(int(d), []).append(k)
            colors: dict[int, np.ndarray] = {}
            depths: dict[int, np.ndarray] = {}
            counters = {color_topic: 0, depth_topic: 0}
            next_k = 0
            selected = _connections(reader, color_topic) + (
                _connections(reader, depth_topic) if depth_topic else []
            )
            for c, _, raw in reader.messages(connections=selected):
                i = counters[c.topic]
                counters[c.topic] += 1
                if c.topic == color_topic and i in want_color:
                    colors[want_color[i]] = np.asarray(
                        message_to_cvimage(reader.deserialize(raw, c.msgtype), "rgb8")
                    )
                elif c.topic == depth_topic and i in want_depth:
                    d = decode_depth(reader.deserialize(raw, c.msgtype))
                    for k in want_depth[i]:
                        depths[k] = d
                while next_k in colors and (depth_index is None or next_k in depths):
                    yield Frame(
                        colors.pop(next_k),
                        depths.pop(next_k, None),
                        float((color_ns[keep[next_k]] - t0) * 1e-9),
                    )
                    next_k += 1
        finally:
            reader.close()

    return Recording(
        source=os.fspath(path),
        num_frames=n,
        dt=dt,
        frame_fn=frames,
        intrinsics=K,
        depth_scale=float(depth_scale) if depth_topic else None,
        joint_states=joint_states,
        meta={"dropped_color_frames": int(color_ns.size - n)},
    )


def _connections(reader, topic):
    return [c for c in reader.connections if c.topic == topic]

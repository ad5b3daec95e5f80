"""ROS1 and ROS2 bags written here with rosbags' own writers read back to identical arrays.

The bags are stamped as a driver stamps them, not on a grid: depth arrives a few milliseconds
before or after its color frame (the jitter alternates in sign) and the joint states at 60 Hz start
before the color frame, so only pairing by nearest time gives back the written pairs ("first at or
after", "last at or before" and pairing by message count each pick another frame or none)."""

import numpy as np
import pytest

from deformjax import io

rosbags = pytest.importorskip("rosbags")
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

K = np.array([[615.0, 0, 321.5], [0, 614.0, 239.5], [0, 0, 1]])
JOINTS = ["bh_j11_joint", "bh_j12_joint", "bh_j22_joint", "bh_j32_joint"]


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(5)
    T = 3
    return {
        "rgb": rng.integers(0, 256, (T, 24, 32, 3), dtype=np.uint8),
        "depth": rng.integers(0, 4000, (T, 24, 32), dtype=np.uint16),
        "joints": rng.normal(size=(T * 2, len(JOINTS))),
    }


# Depth stamp minus color stamp per frame (cycled), ns: both signs, all within max_sync_s (20 ms),
# and each more than 20 ms from the neighbouring color frames.
DEPTH_JITTER_NS = (-6_000_000, 7_000_000, -4_000_000, 5_000_000, -7_000_000)
# The first joint state of a frame comes 3 ms before its color image, the second 13.7 ms after:
# the nearest is the first.
JOINT_LEAD_NS = -3_000_000
FRAME_NS = 33_333_333
T0_NS = 1_700_000_000 * 10**9


def _messages(ts, ros1, data, color_topic, depth_topic, K=K, skip=()):
    """(topic, msgtype, stamp_ns, message) in time order: 30 Hz images with jittered depth stamps,
    60 Hz joint states. ``skip``: ``(topic, frame)`` pairs left out (a dropped message)."""
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    Image, Info = ts.types["sensor_msgs/msg/Image"], ts.types["sensor_msgs/msg/CameraInfo"]
    Joint, Roi = (
        ts.types["sensor_msgs/msg/JointState"],
        ts.types["sensor_msgs/msg/RegionOfInterest"],
    )

    def header(ns):
        stamp = Time(sec=ns // 10**9, nanosec=ns % 10**9)
        return (
            Header(seq=0, stamp=stamp, frame_id="camera")
            if ros1
            else Header(stamp=stamp, frame_id="camera")
        )

    T, h, w = data["depth"].shape
    out = []
    for t in range(T):
        ns = T0_NS + t * FRAME_NS
        out.append(
            (
                color_topic,
                "sensor_msgs/msg/Image",
                ns,
                Image(
                    header=header(ns),
                    height=h,
                    width=w,
                    encoding="rgb8",
                    is_bigendian=0,
                    step=w * 3,
                    data=data["rgb"][t].reshape(-1),
                ),
            )
        )
        out.append(
            (
                depth_topic,
                "sensor_msgs/msg/Image",
                ns + DEPTH_JITTER_NS[t % len(DEPTH_JITTER_NS)],
                Image(
                    header=header(ns),
                    height=h,
                    width=w,
                    encoding="16UC1",
                    is_bigendian=0,
                    step=w * 2,
                    data=data["depth"][t].view(np.uint8).reshape(-1),
                ),
            )
        )
        arrays = {
            ("D" if ros1 else "d"): np.zeros(5),
            ("K" if ros1 else "k"): K.reshape(-1),
            ("R" if ros1 else "r"): np.eye(3).reshape(-1),
            ("P" if ros1 else "p"): np.zeros(12),
        }
        out.append(
            (
                "/camera/color/camera_info",
                "sensor_msgs/msg/CameraInfo",
                ns + 2_000_000,
                Info(
                    header=header(ns),
                    height=h,
                    width=w,
                    distortion_model="plumb_bob",
                    binning_x=0,
                    binning_y=0,
                    roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
                    **arrays,
                ),
            )
        )
        for k in range(2):
            jns = ns + k * 16_666_666 + JOINT_LEAD_NS
            # Joint order in the message differs from JOINTS: the reader must match by name.
            order = [2, 0, 3, 1]
            out.append(
                (
                    "/joint_states",
                    "sensor_msgs/msg/JointState",
                    jns,
                    Joint(
                        header=header(jns),
                        name=[JOINTS[i] for i in order],
                        position=data["joints"][2 * t + k][order],
                        velocity=np.zeros(4),
                        effort=np.zeros(4),
                    ),
                )
            )
    frame_of = {}
    for m in out:
        frame_of.setdefault(m[0], []).append(m)
    kept = [
        m
        for topic, ms in frame_of.items()
        for t, m in enumerate(ms)
        if (topic, t if topic != "/joint_states" else t // 2) not in skip
    ]
    return sorted(kept, key=lambda m: m[2])


def write_bag(
    path,
    data,
    version,
    color_topic="/camera/color/image_raw",
    depth_topic="/camera/aligned_depth_to_color/image_raw",
    K=K,
    skip=(),
    empty=(),
):
    """A realsense2_camera-like bag of ``data`` (rgb [T,H,W,3], depth [T,H,W] u16, joints [2T,4]).

    ``skip``: ``(topic, frame)`` messages left out; ``empty``: topics whose connection is in the
    bag but none of whose messages are."""
    ros1 = version == 1
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    writer = Writer1(path) if ros1 else Writer2(path, version=9)
    messages = _messages(ts, ros1, data, color_topic, depth_topic, K, skip)
    with writer:
        conns = {}
        for topic, msgtype, _, _ in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
        for topic, msgtype, ns, msg in messages:
            if topic in empty:
                continue
            raw = ts.serialize_ros1(msg, msgtype) if ros1 else ts.serialize_cdr(msg, msgtype)
            writer.write(conns[topic], ns, raw)


@pytest.mark.parametrize("version", [1, 2])
def test_bag_round_trip(tmp_path, data, version):
    path = tmp_path / ("rec.bag" if version == 1 else "rec2")
    write_bag(path, data, version)
    rec = io.open_recording(path, joint_names=JOINTS)
    assert rec.num_frames == 3 and rec.depth_scale == 0.001
    assert rec.dt == pytest.approx(1 / 30, rel=1e-3)
    np.testing.assert_array_equal(rec.intrinsics, K)
    rgb, depth = rec.load()
    np.testing.assert_array_equal(rgb, data["rgb"])
    np.testing.assert_array_equal(depth, data["depth"])
    # Joint states: matched by name, the nearest in time to each color frame (the first of each
    # pair).
    for j, name in enumerate(JOINTS):
        np.testing.assert_array_equal(rec.joint_states[name], data["joints"][0::2, j])


def test_ros2_driver_topic_layout_is_found(tmp_path, data):
    """realsense2_camera 4.x (ROS2) publishes under /camera/camera/...; the defaults find it."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Writer2(tmp_path / "bag", version=9) as writer:
        conns = {}
        for topic, msgtype, ns, msg in _messages(
            ts, False, data, "/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw"
        ):
            topic = topic.replace("/camera/", "/camera/camera/", 1)
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conns[topic], ns, ts.serialize_cdr(msg, msgtype))
    rgb, depth = io.read_bag(tmp_path / "bag").load()
    np.testing.assert_array_equal(rgb, data["rgb"])
    np.testing.assert_array_equal(depth, data["depth"])


def test_bag_missing_topic_lists_topics(tmp_path, data):
    path = tmp_path / "rec.bag"
    write_bag(path, data, 1, depth_topic="/camera/depth/image_rect_raw")
    with pytest.raises(
        ValueError,
        match=r"(?s)no depth topic '/camera/aligned_depth_to_color/image_raw'.*"
        r"/camera/depth/image_rect_raw \(sensor_msgs/msg/Image\)",
    ):
        io.read_bag(path)
    # Overriding the topic reads it.
    rec = io.read_bag(path, depth_topic="/camera/depth/image_rect_raw")
    np.testing.assert_array_equal(rec.load()[1], data["depth"])
    with pytest.raises(ValueError, match="no joints"):
        io.read_bag(path, depth_topic="/camera/depth/image_rect_raw", joint_names=["nope"])
    # A joint topic named explicitly but absent is reported (only the default may be missing).
    with pytest.raises(
        ValueError, match=r"(?s)no joint state topic '/hand/joint_states'.*/joint_states"
    ):
        io.read_bag(
            path, depth_topic="/camera/depth/image_rect_raw", joint_topic="/hand/joint_states"
        )


def test_compressed_color_and_float_depth(tmp_path, data):
    """CompressedImage (PNG, lossless) color and 32FC1 depth in metres read back to the same
    arrays."""
    import cv2

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    Image, Compressed = (
        ts.types["sensor_msgs/msg/Image"],
        ts.types["sensor_msgs/msg/CompressedImage"],
    )
    msgs = [
        m for m in _messages(ts, False, data, "/c", "/d") if m[0] == "/camera/color/camera_info"
    ]
    T, h, w = data["depth"].shape
    for t in range(T):
        ns = 10**9 + t * 33_333_333
        header = Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="camera")
        png = cv2.imencode(".png", cv2.cvtColor(data["rgb"][t], cv2.COLOR_RGB2BGR))[1].reshape(-1)
        msgs.append(
            (
                "/camera/color/image_raw/compressed",
                "sensor_msgs/msg/CompressedImage",
                ns,
                Compressed(header=header, format="bgr8; png compressed bgr8", data=png),
            )
        )
        metres = (data["depth"][t] * 0.001).astype(np.float32)
        msgs.append(
            (
                "/camera/aligned_depth_to_color/image_raw",
                "sensor_msgs/msg/Image",
                ns + 10**6,
                Image(
                    header=header,
                    height=h,
                    width=w,
                    encoding="32FC1",
                    is_bigendian=0,
                    step=w * 4,
                    data=metres.view(np.uint8).reshape(-1),
                ),
            )
        )
    with Writer2(tmp_path / "bag", version=9) as writer:
        conns = {}
        for topic, msgtype, ns, msg in sorted(msgs, key=lambda m: m[2]):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conns[topic], ns, ts.serialize_cdr(msg, msgtype))
    rec = io.read_bag(
        tmp_path / "bag", color_topic="/camera/color/image_raw/compressed", max_sync_s=0.005
    )
    rgb, depth = rec.load()
    np.testing.assert_array_equal(rgb, data["rgb"])
    np.testing.assert_array_equal(depth, data["depth"])
    assert rec.joint_states is None


@pytest.fixture(scope="module")
def data5():
    """Five frames: enough that one dropped frame leaves the median frame interval at 1/30 s."""
    rng = np.random.default_rng(6)
    T = 5
    return {
        "rgb": rng.integers(0, 256, (T, 12, 16, 3), dtype=np.uint8),
        "depth": rng.integers(1, 4000, (T, 12, 16), dtype=np.uint16),
        "joints": rng.normal(size=(T * 2, len(JOINTS))),
    }


COLOR = "/camera/color/image_raw"
DEPTH = "/camera/aligned_depth_to_color/image_raw"
INFO = "/camera/color/camera_info"


def _stamps_s(rec):
    return np.array([f.stamp_s for f in rec.frames()])


@pytest.mark.parametrize("version", [1, 2])
def test_dropped_color_frame_keeps_its_neighbours_pairs(tmp_path, data5, version):
    """Color frame 1 is missing (the driver dropped it): the others keep their own depth and joints,
    their stamps, and the frame interval (median of the kept color stamps)."""
    path = tmp_path / ("rec.bag" if version == 1 else "rec2")
    write_bag(path, data5, version, skip={(COLOR, 1)})
    rec = io.read_bag(path, joint_names=JOINTS)
    kept = [0, 2, 3, 4]
    assert rec.num_frames == 4 and rec.meta["dropped_color_frames"] == 0
    rgb, depth = rec.load()
    np.testing.assert_array_equal(rgb, data5["rgb"][kept])
    np.testing.assert_array_equal(depth, data5["depth"][kept])
    for j, name in enumerate(JOINTS):
        np.testing.assert_array_equal(rec.joint_states[name], data5["joints"][0::2, j][kept])
    # Stamps are whole nanoseconds apart; 1e-9 s covers float64 rounding of ~0.1 s values.
    np.testing.assert_allclose(_stamps_s(rec), np.array(kept) * FRAME_NS * 1e-9, atol=1e-9)
    assert rec.dt == pytest.approx(FRAME_NS * 1e-9, abs=1e-9)


@pytest.mark.parametrize("version", [1, 2])
def test_color_frame_without_depth_partner_is_dropped_and_counted(tmp_path, data5, version):
    """Depth frame 3 is missing: color frame 3 has no depth within max_sync_s (its neighbours'
    depth is 26 ms and 37 ms away), so it is dropped and counted, never paired with another
    frame's depth."""
    path = tmp_path / ("rec.bag" if version == 1 else "rec2")
    write_bag(path, data5, version, skip={(DEPTH, 3)})
    rec = io.read_bag(path, joint_names=JOINTS)
    kept = [0, 1, 2, 4]
    assert rec.num_frames == 4 and rec.meta["dropped_color_frames"] == 1
    rgb, depth = rec.load()
    np.testing.assert_array_equal(rgb, data5["rgb"][kept])
    np.testing.assert_array_equal(depth, data5["depth"][kept])
    np.testing.assert_allclose(_stamps_s(rec), np.array(kept) * FRAME_NS * 1e-9, atol=1e-9)
    # A wider max_sync_s pairs it with the nearest depth frame (frame 4's, 26 ms away).
    wide = io.read_bag(path, max_sync_s=0.03)
    assert wide.num_frames == 5 and wide.meta["dropped_color_frames"] == 0
    np.testing.assert_array_equal(wide.load()[1], data5["depth"][[0, 1, 2, 4, 4]])


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize(
    "topic, message",
    [
        (COLOR, r"color topic '/camera/color/image_raw' has no messages"),
        (DEPTH, r"depth topic '/camera/aligned_depth_to_color/image_raw' has no messages"),
        (INFO, r"camera info topic '/camera/color/camera_info' has no messages"),
    ],
)
def test_topic_without_messages_is_a_clear_error(tmp_path, data5, version, topic, message):
    """A topic the bag declares but never wrote to (a driver that crashed, a recording cut short)
    is named in a ValueError that says what to pass instead."""
    path = tmp_path / ("rec.bag" if version == 1 else "rec2")
    write_bag(path, data5, version, empty={topic})
    with pytest.raises(ValueError, match=message + r".*pass"):
        io.read_bag(path)


@pytest.mark.parametrize("version", [1, 2])
def test_empty_depth_topic_reads_color_only_when_asked(tmp_path, data5, version):
    path = tmp_path / ("rec.bag" if version == 1 else "rec2")
    write_bag(path, data5, version, empty={DEPTH})
    rec = io.read_bag(path, depth_topic=None)
    assert rec.num_frames == 5 and rec.depth_scale is None
    rgb, depth = rec.load()
    np.testing.assert_array_equal(rgb, data5["rgb"])
    assert depth is None

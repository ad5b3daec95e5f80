"""ROS1 and ROS2 bags written here with rosbags' own writers read back to identical arrays."""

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


def _messages(ts, ros1, data, color_topic, depth_topic, K=K):
    """(topic, msgtype, stamp_ns, message) in time order: 30 Hz images, 60 Hz joint states."""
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
    t0 = 1_700_000_000 * 10**9
    for t in range(T):
        ns = t0 + t * 33_333_333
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
                ns + 1_000_000,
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
            jns = ns + k * 16_666_666 + 3_000_000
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
    return sorted(out, key=lambda m: m[2])


def write_bag(
    path,
    data,
    version,
    color_topic="/camera/color/image_raw",
    depth_topic="/camera/aligned_depth_to_color/image_raw",
    K=K,
):
    """A realsense2_camera-like bag of ``data`` (rgb [T,H,W,3], depth [T,H,W] u16, joints [2T,4])."""
    ros1 = version == 1
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    writer = Writer1(path) if ros1 else Writer2(path, version=9)
    with writer:
        conns = {}
        for topic, msgtype, ns, msg in _messages(ts, ros1, data, color_topic, depth_topic, K):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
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
    # Joint states: matched by name, the nearest in time to each color frame (the first of each pair).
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
    """CompressedImage (PNG, lossless) color and 32FC1 depth in metres read back to the same arrays."""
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

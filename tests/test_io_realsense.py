"""RealSense playback through pyrealsense2 (optional extra; skipped when it is not importable).

A recording is made with the SDK's own ``rs.software_device`` + ``rs.recorder`` (no camera needed):
color and depth (already aligned: same intrinsics, identity extrinsics) are read back."""

import time

import numpy as np
import pytest

from deformjax import io

try:
    import pyrealsense2 as rs
except ImportError:  # the package, or the system's libusb, is missing
    rs = None

pytestmark = pytest.mark.skipif(
    rs is None, reason="pyrealsense2 (deformjax[realsense]) is not importable"
)
W, H, T = 64, 48, 6


def record(path, rgb, depth):
    sdev = rs.software_device()
    ds, cs = sdev.add_sensor("Depth"), sdev.add_sensor("Color")

    def stream(kind, uid, bpp, fmt):
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = W, H, 50.0, 51.0, 31.5, 23.5
        intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
        v = rs.video_stream()
        v.type, v.index, v.uid, v.width, v.height, v.fps, v.bpp, v.fmt = (
            kind,
            0,
            uid,
            W,
            H,
            30,
            bpp,
            fmt,
        )
        v.intrinsics = intr
        return v

    dp = ds.add_video_stream(stream(rs.stream.depth, 0, 2, rs.format.z16))
    cp = cs.add_video_stream(stream(rs.stream.color, 1, 3, rs.format.rgb8))
    ds.add_read_only_option(rs.option.depth_units, 0.001)
    ext = rs.extrinsics()
    ext.rotation, ext.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0, 0]
    dp.register_extrinsics_to(cp, ext)
    sdev.create_matcher(rs.matchers.default)
    recorder = rs.recorder(str(path), sdev)
    ds.open(dp)
    cs.open(cp)
    queue = rs.frame_queue(100)
    ds.start(queue)
    cs.start(queue)
    for t in range(len(rgb)):
        for sensor, prof, arr, bpp in ((ds, dp, depth[t], 2), (cs, cp, rgb[t], 3)):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = np.ascontiguousarray(arr), bpp, W * bpp
            f.timestamp, f.domain, f.frame_number = (
                t * 1000 / 30,
                rs.timestamp_domain.hardware_clock,
                t,
            )
            f.profile = prof.as_video_stream_profile()
            sensor.on_video_frame(f)
        time.sleep(0.05)
    time.sleep(0.3)  # let the recorder write the last frames before the sensors stop
    ds.stop(), cs.stop(), ds.close(), cs.close()
    del recorder


def test_realsense_recording_reads_back(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8)
    v, u = np.mgrid[0:H, 0:W]
    depth = np.stack(
        [(400 + 2 * u + v + 5 * t).astype(np.uint16) for t in range(T)]
    )  # a smooth tilted plane
    version = tuple(int(x) for x in rs.__version__.split(".")[:2])
    path = tmp_path / ("rec.db3" if version >= (2, 57) else "rec.bag")  # the SDK's own format
    record(path, rgb, depth)
    rec = io.open_recording(path)
    assert rec.depth_scale == pytest.approx(0.001)
    np.testing.assert_allclose(rec.intrinsics, [[50, 0, 31.5], [0, 51, 23.5], [0, 0, 1]])
    r, d = rec.load()
    # The software device + recorder (not the reader) drop some frames on a loaded machine, and
    # the matcher may drop an incomplete first frameset: what comes back is in order and exact.
    assert r.shape[0] >= 2
    idx = [int(np.argmax([(x == y).all() for y in rgb])) for x in r]
    assert idx == sorted(set(idx))
    np.testing.assert_array_equal(r, rgb[idx])
    # rs.align re-projects depth onto color (splatting): most pixels come back exactly.
    assert (d == depth[idx]).mean() > 0.85

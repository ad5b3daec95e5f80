"""The RealSense reader's playback loop against a stand-in for ``pyrealsense2`` (no SDK needed):
a frame that is late (the SDK's wait times out while the file still plays, as on a busy machine)
is waited for, not taken for the end of the recording; the end is the file's stopped status; a
file that stalls ends the read instead of hanging."""

import types

import numpy as np
import pytest

from deformjax.io import realsense

W, H = 4, 3


def fake_rs(script, clock):
    """A ``pyrealsense2`` stand-in whose pipeline answers ``try_wait_for_frames`` from ``script``:
    an int i is frame i, ``None`` a wait that times out while the file plays; after the script
    the file has stopped. ``clock`` counts the waits' milliseconds."""
    stream = types.SimpleNamespace(color="color", depth="depth")
    fmt = types.SimpleNamespace(rgb8="rgb8", bgr8="bgr8", z16="z16")
    status = types.SimpleNamespace(playing="playing", stopped="stopped")

    class Frame:
        def __init__(self, data, form):
            self.data, self.form = data, form

        def get_data(self):
            return self.data

        def get_profile(self):
            return types.SimpleNamespace(format=lambda: self.form)

    class Frames:
        def __init__(self, i):
            self.i = i

        def get_color_frame(self):
            return Frame(np.full((H, W, 3), self.i, np.uint8), fmt.rgb8)

        def get_depth_frame(self):
            return Frame(np.full((H, W), 100 + self.i, np.uint16), fmt.z16)

    class Pipeline:
        def __init__(self):
            self.left = list(script)

        def start(self, config):
            return profile

        def stop(self):
            pass

        def get_active_profile(self):
            return profile

        def try_wait_for_frames(self, timeout_ms):
            clock["ms"] += timeout_ms
            if not self.left:
                playback.status = status.stopped
                return False, None
            item = self.left.pop(0)
            return (False, None) if item is None else (True, Frames(item))

    class Playback:
        def __init__(self):
            self.status = status.playing

        def set_real_time(self, on):
            pass

        def current_status(self):
            return self.status

        def get_duration(self):
            return types.SimpleNamespace(total_seconds=lambda: len(script) / 30)

    playback = Playback()
    intr = types.SimpleNamespace(fx=50.0, fy=51.0, ppx=1.5, ppy=1.0)
    video = types.SimpleNamespace(get_intrinsics=lambda: intr)
    device = types.SimpleNamespace(
        as_playback=lambda: playback,
        first_depth_sensor=lambda: types.SimpleNamespace(get_depth_scale=lambda: 0.001),
    )
    profile = types.SimpleNamespace(
        get_streams=lambda: [
            types.SimpleNamespace(stream_type=lambda: stream.color),
            types.SimpleNamespace(stream_type=lambda: stream.depth),
        ],
        get_device=lambda: device,
        get_stream=lambda kind: types.SimpleNamespace(
            as_video_stream_profile=lambda: video, fps=lambda: 30
        ),
    )

    class Config:
        @staticmethod
        def enable_device_from_file(config, path, repeat_playback=True):
            pass

        def enable_stream(self, *a):
            pass

    return types.SimpleNamespace(
        stream=stream,
        format=fmt,
        playback_status=status,
        pipeline=Pipeline,
        config=Config,
        align=lambda to: types.SimpleNamespace(process=lambda fs: fs),
    )


@pytest.fixture
def recording(tmp_path, monkeypatch):
    """``read_realsense`` of a file played by :func:`fake_rs` with the given script."""
    path = tmp_path / "rec.bag"
    path.write_bytes(b"")

    def play(script):
        clock = {"ms": 0}
        monkeypatch.setattr(realsense, "_import_pyrealsense2", lambda: fake_rs(script, clock))
        return realsense.read_realsense(path).load(), clock

    return play


def test_late_frames_are_waited_for_until_the_file_stops(recording):
    (rgb, depth), _ = recording([0, None, None, None, 1, 2, None, 3])
    assert rgb.shape[0] == 4  # every frame: the timed-out waits did not end the playback
    np.testing.assert_array_equal(rgb[:, 0, 0, 0], [0, 1, 2, 3])
    np.testing.assert_array_equal(depth[:, 0, 0], [100, 101, 102, 103])


def test_a_stalled_file_ends_the_read(recording):
    stall = realsense._GIVE_UP_MS // realsense._WAIT_MS
    (rgb, _), clock = recording([0, 1] + [None] * (stall + 5) + [2])
    assert rgb.shape[0] == 2  # given up after the stall, not hung on it
    assert clock["ms"] == (stall + 2) * realsense._WAIT_MS

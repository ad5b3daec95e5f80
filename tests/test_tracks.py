import numpy as np
import pytest

from deformjax.tracks import Tracks, load_tracks, save_tracks


def _tracks(T=4, M=5):
    rng = np.random.default_rng(0)
    adj = rng.random((T, M, M)) < 0.3
    adj = adj | adj.transpose(0, 2, 1)
    return Tracks(
        rng.normal(size=(T, M, 3)),
        rng.random((T, M)) < 0.8,
        adj,
        rng.random(T),
        rng.integers(1, 5, T),
        rng.normal(size=(T, 3, 7)),
        rng.random((T, 3)) < 0.9,
        1 / 30,
        "bcgng",
        extra={"particles": rng.normal(size=(T, 7, 3))},
    )


def test_round_trip(tmp_path):
    t = _tracks()
    save_tracks(tmp_path / "a.npz", t)
    u = load_tracks(tmp_path / "a.npz")
    for k in (
        "positions",
        "node_mask",
        "adjacency",
        "qe",
        "iterations",
        "fingertips",
        "fingertip_valid",
    ):
        np.testing.assert_array_equal(getattr(u, k), getattr(t, k))
    assert u.dt == 1 / 30 and u.method == "bcgng"
    np.testing.assert_array_equal(u.extra["particles"], t.extra["particles"])


def test_wrong_shape_names_the_field():
    t = _tracks()
    with pytest.raises(ValueError, match="adjacency"):
        Tracks(
            t.positions,
            t.node_mask,
            t.adjacency[:, :3],
            t.qe,
            t.iterations,
            t.fingertips,
            t.fingertip_valid,
            t.dt,
            t.method,
        )


def test_corrupt_and_missing_files_are_named(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz"):
        load_tracks(bad)
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        load_tracks(tmp_path / "nope.npz")


def test_old_3d_file_reads_as_metres_with_three_fingertips(tmp_path):
    t = _tracks()
    save_tracks(tmp_path / "a.npz", t)
    with np.load(tmp_path / "a.npz") as f:  # a file written before units existed
        old = {k: f[k] for k in f.files if k not in ("units", "contact_radius")}
    np.savez(tmp_path / "old.npz", **old)
    u = load_tracks(tmp_path / "old.npz")
    assert (u.units, u.dim, u.num_contact, u.contact_radius) == ("m", 3, 3, None)


def test_units_and_radius_round_trip_and_are_checked(tmp_path):
    t = _tracks()
    t.contact_radius = 0.02
    save_tracks(tmp_path / "a.npz", t)
    u = load_tracks(tmp_path / "a.npz")
    assert (u.units, u.contact_radius) == ("m", 0.02)
    with pytest.raises(ValueError, match="units must be one of"):
        Tracks(**{**_fields(t), "units": "mm"})
    with pytest.raises(ValueError, match="contact_radius must be a positive"):
        Tracks(**{**_fields(t), "contact_radius": -1.0})
    with pytest.raises(ValueError, match=r"fingertips must have shape \(T, C, 7\)"):
        Tracks(**{**_fields(t), "fingertips": t.fingertips[..., :2]})  # 2-D points, 3-D nodes


def _fields(t):
    names = ("positions", "node_mask", "adjacency", "qe", "iterations", "fingertips")
    return {k: getattr(t, k) for k in (*names, "fingertip_valid", "dt", "method")}


def test_frames_selects_every_per_frame_field_and_scales_dt():
    t = _tracks(T=6)
    t.extra["mask_pixels"] = np.arange(6)
    sub = t.frames(slice(1, None, 2))
    assert sub.num_frames == 3 and sub.dt == pytest.approx(2 * t.dt)
    np.testing.assert_array_equal(sub.positions, t.positions[1::2])
    np.testing.assert_array_equal(sub.adjacency, t.adjacency[1::2])
    np.testing.assert_array_equal(sub.fingertip_valid, t.fingertip_valid[1::2])
    assert (sub.units, sub.contact_radius, sub.method) == (t.units, t.contact_radius, t.method)
    assert sub.extra == {}  # per-frame diagnostics are left out
    with pytest.raises(ValueError, match="step must be >= 1"):
        t.frames(slice(None, None, -1))


def test_frames_keep_extra_cuts_per_frame_entries_and_keeps_the_rest():
    t = _tracks(T=6)
    t.units, t.contact_radius = "m", 0.02
    t.extra.update(qe_max=np.float64(0.005), joint_names=np.array(["a", "b"]))
    sub = t.frames(slice(0, 4), keep_extra=True)
    assert sub.num_frames == 4 and sub.dt == pytest.approx(t.dt)
    np.testing.assert_array_equal(sub.extra["particles"], t.extra["particles"][:4])
    assert float(sub.extra["qe_max"]) == 0.005  # a scalar is kept whole
    np.testing.assert_array_equal(sub.extra["joint_names"], ["a", "b"])  # not per frame
    assert (sub.units, sub.contact_radius) == ("m", 0.02)

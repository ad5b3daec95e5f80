"""The dynamics in 2-D with one contact node: a disc's contour, in pixels, pressed by a pusher.

The track files are made here (the contour of a disc of 60 px, its nodes pushed in by a moving
point with a Gaussian falloff, as a finger presses a sponge filmed from the side), saved with
``units="px"`` and the pusher's ``contact_radius``; the dataset is built from the files, a tiny
model trained a few epochs and rolled out. Mixing units, dimensions or contact counts is refused.
"""

import dataclasses

import jax
import numpy as np
import pytest

from deformjax import cli, dynamics
from deformjax.dynamics import data as D
from deformjax.tracks import Tracks, load_tracks, save_tracks

T, M, CAP = 40, 12, 16  # frames, contour nodes, slots
RADIUS_PX = 25.0  # the pusher ball's radius plus a margin


def pressed_disc(seed: int, units="px", contact_radius=RADIUS_PX, **over) -> Tracks:
    """A ring of M contour nodes (centre (320, 240) px, radius 60 px, ring edges) pressed from
    above by one pusher that comes down 25 px and goes back up; each node follows the press
    weighted by a Gaussian of its rest distance to the contact point (sigma 30 px)."""
    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, M, endpoint=False) + rng.uniform(0, 0.2)
    rest = np.stack([320 + 60 * np.cos(ang), 240 - 60 * np.sin(ang)], axis=1)
    top = np.array([320.0 + rng.uniform(-10, 10), 180.0])
    t = np.arange(T)
    depth = rng.uniform(15, 25) * np.sin(np.pi * np.clip((t - 5) / 30, 0, 1)) ** 2  # [T]
    pusher = top[None] + np.stack([np.zeros(T), depth - 10.0], axis=1)  # ball centre, px
    w = np.exp(-np.sum((rest - top) ** 2, axis=1) / (2 * 30.0**2))  # [M]
    indent = np.clip(depth - 10.0, 0, None)  # the ball touches the contour after 10 px
    pos = np.zeros((T, CAP, 2), np.float32)
    pos[:, :M] = rest[None] + (indent[:, None, None] * w[None, :, None]) * np.array([0.0, 1.0])
    mask = np.zeros((T, CAP), bool)
    mask[:, :M] = True
    adj = np.zeros((T, CAP, CAP), bool)
    i = np.arange(M)
    adj[:, i, (i + 1) % M] = adj[:, (i + 1) % M, i] = True
    fields = dict(
        positions=pos,
        node_mask=mask,
        adjacency=adj,
        qe=np.zeros(T),
        iterations=np.zeros(T, np.int32),
        fingertips=pusher[:, None].astype(np.float32),  # [T, 1, 2]: one contact node
        fingertip_valid=np.ones((T, 1), bool),
        dt=1 / 30,
        method="bcgng",
        units=units,
        contact_radius=contact_radius,
    )
    fields.update(over)
    return Tracks(**fields)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("tracks2d")
    paths = []
    for s in range(3):
        paths.append(d / f"press_{s}.npz")
        save_tracks(paths[-1], pressed_disc(s))
    return paths


@pytest.fixture(scope="module")
def dataset(files):
    return dynamics.build_dataset(files, split={"train": [0], "val": [1], "test": [2]})


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("run2d")
    # the IN (L = 1) at a quarter of ModelConfig.small's widths: the least there is to compile
    sizes = dict(node_encoder=(16,), relation_encoder=(16, 16), effect=16, decoder_hidden=(16,))
    cfg = dynamics.ModelConfig.small("in", **sizes).fitted_to(dataset.layout)
    tcfg = dynamics.TrainConfig(
        epochs=2, learning_rate=3e-3, normalisation="standard", steps_per_call=8
    )
    res = dynamics.train(dataset, cfg, tcfg, out, progress=False)
    return res, dynamics.load_model(out)


def test_track_file_keeps_units_radius_and_contact_points(files):
    t = load_tracks(files[0])
    assert (t.units, t.dim, t.num_contact, t.contact_radius) == ("px", 2, 1, RADIUS_PX)
    assert t.fingertips.shape == (T, 1, 2)


def test_dataset_layout_is_2d_with_one_contact_node(dataset):
    lay = dataset.layout
    assert (lay.dim, lay.num_contact, lay.units, lay.contact_radius) == (2, 1, "px", RADIUS_PX)
    # [x 2, v 2, 5 past velocities 10, one-hot 2]
    assert lay.num_features == 16 == dataset.nodes.shape[-1]
    assert dataset.targets.shape[-1] == 2
    # the press brings the pusher within the radius of some contour nodes: contact edges exist,
    # all of them sent by the single contact node (row M_pad) to object rows
    contact = dataset.edge_mask & (dataset.senders >= lay.num_object)
    assert contact.any()
    assert set(np.unique(dataset.senders[contact])) == {lay.num_object}
    assert (dataset.receivers[contact] < M).all()


def test_dataset_round_trips_its_layout(dataset, tmp_path):
    D.save_dataset(tmp_path / "ds.npz", dataset)
    back = D.load_dataset(tmp_path / "ds.npz")
    assert back.layout == dataset.layout and back.units == "px"
    np.testing.assert_array_equal(back.trajectories[2].positions, dataset.trajectories[2].positions)


def test_training_loss_is_finite_and_decreases(trained):
    res, _ = trained
    mse = [h["train_mse"] for h in res.history]
    assert all(np.isfinite(mse)) and all(np.isfinite([h["val_mse"] for h in res.history]))
    assert mse[-1] < mse[0]


def test_rollout_five_frames_in_pixels(trained, files):
    _, model = trained
    first = load_tracks(files[2])
    cut = {k: getattr(first, k)[:6] for k in ("positions", "node_mask", "adjacency", "qe")}
    cut.update(iterations=first.iterations[:6], fingertips=first.fingertips[:6])
    six = dataclasses.replace(first, **cut, fingertip_valid=first.fingertip_valid[:6])
    r = dynamics.rollout(
        model.model_cfg, model.params, model.normalisation, six, T=800, graph_cfg=model.graph_cfg
    )
    assert r.positions.shape == (6, CAP, 2) and r.units == "px"
    assert np.isfinite(r.rmse).all() and r.rmse[0] == 0.0
    s = r.summary()
    assert s["units"] == "px" and "rmse_mean_px" in s and "rmse_mean_m" not in s
    assert s["threshold_px"] == 1.0


def _refusal(items, match):
    with pytest.raises(ValueError, match=match):
        dynamics.build_dataset(items, names=[f"t{i}" for i in range(len(items))])


def test_mixed_units_dimensions_and_contact_counts_are_refused():
    px = [pressed_disc(s) for s in range(2)]
    _refusal([*px, pressed_disc(2, units="m", contact_radius=0.02)], "differ in units.*t2")
    _refusal([*px, D.demo_tracks(seed=0, frames=T)], "differ in point dimension")
    two = pressed_disc(2)
    two = dataclasses.replace(
        two,
        fingertips=np.repeat(two.fingertips, 2, axis=1),
        fingertip_valid=np.ones((T, 2), bool),
    )
    _refusal([*px, two], "differ in number of contact nodes")
    _refusal([*px, pressed_disc(2, contact_radius=10.0)], "differ in contact radius")


def test_pixel_tracks_need_a_radius_and_2d_files_a_unit(tmp_path):
    _refusal([pressed_disc(0, contact_radius=None)], "t0.*contact radius.*--contact-radius")
    # an explicit radius (in the files' units) is enough
    ds = dynamics.build_dataset(
        [pressed_disc(s, contact_radius=None) for s in range(3)],
        dynamics.GraphConfig(contact_radius=20.0),
    )
    assert ds.layout.contact_radius == 20.0
    # a 2-D file without units still loads (a viewer draws it in its image) but builds nothing
    save_tracks(tmp_path / "no_unit.npz", pressed_disc(0, units=None))
    no_unit = load_tracks(tmp_path / "no_unit.npz")
    assert no_unit.units is None
    with pytest.raises(ValueError, match="no_unit.npz has 2-D positions in no stated unit"):
        dynamics.build_dataset([tmp_path / "no_unit.npz"])
    with pytest.raises(ValueError, match="in no stated unit"):
        dynamics.graph.trajectory_from_tracks(no_unit)


def test_contour_file_with_placeholder_poses_is_refused(tmp_path):
    # how track-video wrote 2-D files before the pusher's track: 3-D poses of nobody
    old = pressed_disc(
        0,
        units=None,
        contact_radius=None,
        fingertips=np.zeros((T, 3, 7), np.float32),
        fingertip_valid=np.zeros((T, 3), bool),
        extra={"units": np.array("pixels")},
    )
    save_tracks(tmp_path / "old.npz", old)
    t = load_tracks(tmp_path / "old.npz")
    assert t.units == "px" and "units" not in t.extra
    with pytest.raises(ValueError, match="no contact node positions"):
        dynamics.build_dataset([t], dynamics.GraphConfig(contact_radius=20.0), names=["old"])


def test_build_dataset_command_names_the_files_that_differ(files, tmp_path, capsys):
    metre = tmp_path / "metre.npz"
    save_tracks(metre, pressed_disc(5, units="m", contact_radius=0.02))
    out = tmp_path / "x.npz"
    code = cli.main(["build-dataset", str(files[0]), str(files[1]), str(metre), "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 1 and "units" in err and "metre.npz" in err and "press_0.npz" in err
    assert not out.exists()


def test_relational_model_rolls_out_in_2d(dataset):
    # edges carry a 2-D displacement and relative velocity: 2 + 1 + 2 + 2 = 7 inputs
    from deformjax.dynamics import models, relational

    sizes = dict(node_encoder=(16, 16), relation_encoder=(16, 16), effect=16, decoder_hidden=(16,))
    cfg = dynamics.ModelConfig.small("relational", **sizes).fitted_to(dataset.layout)
    params = models.init_params(cfg, jax.random.key(0))
    assert params["edge_encoder_0"]["kernel"].shape == (relational.edge_inputs(2), 16) == (7, 16)
    fd = relational.with_finite_differences(dynamics.graph.stack_trajectories(dataset.trajectories))
    norm = relational.fit_normalisation(fd, "velocity")
    test = dataset.trajectories[2]
    short = test.replace(**{k: v[:6] for k, v in test.arrays().items() if k != "dt_s"})
    r = dynamics.rollout(cfg, params, norm, short, T=800, graph_cfg=dataset.graph_cfg)
    assert r.positions.shape == (6, CAP, 2) and np.isfinite(r.rmse).all()

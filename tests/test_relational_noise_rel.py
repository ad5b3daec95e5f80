"""The relational model's random-walk noise given relative to the data
(``TrainConfig.velocity_noise_rel``): the velocity scale it is a fraction of against a NumPy
computation from the positions, the std that reaches the training samples, the settings' errors,
the ``deformjax train`` flag, and (slow) a relative run against the same noise in units/s."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deformjax import cli, dynamics
from deformjax.dynamics import data as D
from deformjax.dynamics import models, relational
from deformjax.dynamics import relational_samples as RS
from deformjax.dynamics import relational_training as RT
from deformjax.dynamics.train_config import TrainConfig

M = 12
MODEL = models.ModelConfig.small("relational", contact_motion="next")


@pytest.fixture(scope="module")
def ds():
    ds = D.build_dataset(
        [D.demo_tracks(seed=s, frames=30, num_nodes=10, capacity=M) for s in range(3)],
        split={"train": [0, 1], "val": [2], "test": []},
    )
    # two nodes of the first training trajectory present only in every other frame, and one
    # that leaves for frames 10-12: their velocities in the frames after a gap have no past, so
    # none may count
    tr = ds.trajectories[0]
    mask = np.asarray(tr.node_mask).copy()
    mask[1::2, 3:5] = False
    mask[10:13, 6] = False
    trajs = list(ds.trajectories)
    trajs[0] = tr.replace(node_mask=mask)
    return dataclasses.replace(ds, trajectories=trajs)


def _numpy_rms(ds, with_zeros: bool = False) -> float:
    """Root mean square of the object nodes' backward differences (x(t) - x(t-1)) / dt over the
    training trajectories, where the node is present at t and t-1, every axis pooled (float64).
    ``with_zeros``: also count, as zeros, the frames present at t but not at t-1 (a wrong
    scale, which the test tells from the right one)."""
    squares = []
    for i in ds.split["train"]:
        tr = ds.trajectories[i]
        n = int(tr.layout.num_object)
        x = np.asarray(tr.positions, np.float64)[:, :n]
        present = np.asarray(tr.node_mask, bool)[:, :n]
        v = np.diff(x, axis=0) / float(np.asarray(tr.dt_s))
        both = present[1:] & present[:-1]
        squares.append(v[both].ravel() ** 2)
        if with_zeros:
            squares.append(np.zeros(int((present[1:] & ~both).sum()) * v.shape[-1]))
    return float(np.sqrt(np.mean(np.concatenate(squares))))


def test_velocity_rms_against_numpy(ds):
    trajs = RT._stack(ds, "train", MODEL)
    want = _numpy_rms(ds)
    assert want > 0
    # the stacked velocities are float32 finite differences of float32 positions: a relative
    # error of a few float32 epsilons of the positions over their differences (1e-4 is ample)
    got = relational.velocity_rms(trajs)
    assert got == pytest.approx(want, rel=1e-4)
    # the frames without a past are left out, not counted as zeros (about 2 % apart here)
    assert got != pytest.approx(_numpy_rms(ds, with_zeros=True), rel=5e-3)
    # the fingertips are not counted: moving them changes nothing
    pos = np.asarray(trajs.positions).copy()
    pos[:, :, trajs.layout.num_object :] *= 3.0
    moved = relational.with_finite_differences(trajs.replace(positions=pos), "next")
    assert relational.velocity_rms(moved) == pytest.approx(want, rel=1e-4)


def test_noise_std_and_the_std_that_reaches_the_samples(ds):
    trajs = RT._stack(ds, "train", MODEL)
    rms = _numpy_rms(ds)
    rel = 0.5
    noise = RT.noise_std(TrainConfig(velocity_noise_rel=rel), trajs)
    assert noise == pytest.approx(rel * rms, rel=1e-4)
    assert RT.noise_std(TrainConfig(velocity_noise_mps=2e-3), trajs) == 2e-3
    assert RT.noise_std(TrainConfig(), trajs) == 0.0
    # the samples the training step draws (relational_samples.samples_of): the newest velocity
    # slot of each present object node moves by the whole walk, std = noise
    B, T = trajs.positions.shape[:2]
    ii, tt = np.meshgrid(np.arange(B), np.arange(1, T - 1), indexing="ij")
    ii, tt = jnp.asarray(ii.ravel()), jnp.asarray(tt.ravel())
    aug = RS.Augmentation()

    @jax.jit  # the trajectories are arguments, as in the step; one compile for both draws
    def draw(sigma, tr):
        return RS.samples_of(MODEL, sigma, tr, ii, tt, jax.random.key(4), aug)[0]

    noisy, clean = draw(noise, trajs), draw(0.0, trajs)
    layout = trajs.layout
    newest = slice(layout.dim, 2 * layout.dim)  # after the position: v(t)
    diff = np.asarray(noisy.nodes[..., newest], np.float64) - np.asarray(
        clean.nodes[..., newest], np.float64
    )
    obj = np.asarray(clean.node_mask) & (np.arange(clean.nodes.shape[1]) < layout.num_object)
    d = diff[obj].ravel()
    n = d.size
    assert n > 1000
    # a sample std's own std is ~ sigma / sqrt(2n): 6 of those either side
    assert abs(d.std() / noise - 1.0) < 6.0 / np.sqrt(2 * n), (d.std(), noise)
    np.testing.assert_array_equal(diff[~obj], 0.0)  # fingertips and empty slots: untouched


def test_settings_errors_round_trip_and_refusal():
    with pytest.raises(ValueError, match="--velocity-noise-rel.*two ways to give the same noise"):
        TrainConfig(velocity_noise_mps=1e-3, velocity_noise_rel=0.2)
    with pytest.raises(ValueError, match="must be >= 0"):
        TrainConfig(velocity_noise_rel=-0.1)
    cfg = TrainConfig(velocity_noise_rel=0.17, epochs=3)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    old = {k: v for k, v in cfg.to_dict().items() if k != "velocity_noise_rel"}
    assert TrainConfig.from_dict(old).velocity_noise_rel == 0.0  # saved before the field: off
    assert "for the relational model" in cfg.refusal("propnet")
    assert cfg.refusal("relational") is None


def test_train_flag_reaches_the_config_and_both_noises_are_refused(
    ds, tmp_path, capsys, monkeypatch
):
    path = tmp_path / "ds.npz"
    D.save_dataset(path, ds)
    seen = {}

    def stub(dataset, model_cfg, train_cfg, out_dir, **kw):
        seen["train"] = train_cfg
        raise ValueError("training was reached")

    monkeypatch.setattr(dynamics, "train", stub)
    args = ["train", str(path), "-o", str(tmp_path / "run"), "--model", "relational", "--small"]
    assert cli.main([*args, "--velocity-noise-rel", "0.25"]) == 1
    assert seen["train"].velocity_noise_rel == 0.25 and seen["train"].velocity_noise_mps == 0.0
    capsys.readouterr()
    seen.clear()
    assert cli.main([*args, "--velocity-noise-rel", "0.25", "--velocity-noise", "0.001"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("train: ") and "two ways to give the same noise" in err
    assert "Traceback" not in err and not seen  # refused before training


@pytest.mark.slow  # two 1-epoch trainings of the small model, one compile: ~20 s on 2 cores
def test_a_relative_run_is_the_same_noise_in_units(ds, tmp_path):
    rel = TrainConfig(epochs=1, batch_size=4, velocity_noise_rel=0.3)
    noise = RT.noise_std(rel, RT._stack(ds, "train", MODEL))
    absolute = dataclasses.replace(rel, velocity_noise_rel=0.0, velocity_noise_mps=noise)
    RT._make_chunk.cache_clear()
    a = dynamics.train(ds, MODEL, rel, tmp_path / "rel", progress=False)
    b = dynamics.train(ds, MODEL, absolute, tmp_path / "abs", progress=False)
    assert RT._make_chunk.cache_info().misses == 1  # both compile the same step
    jax.tree.map(np.testing.assert_array_equal, a.params, b.params)
    meta = json.loads((tmp_path / "rel" / "config.json").read_text())
    assert meta["velocity_noise_std"] == pytest.approx(0.3 * _numpy_rms(ds), rel=1e-4)
    assert meta["train_cfg"]["velocity_noise_rel"] == 0.3

"""Training (deformjax.dynamics.training): plateau rule, learning, resume, corrupt checkpoints,
sharding.
"""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from deformjax.dynamics import data as D
from deformjax.dynamics import models
from deformjax.dynamics.training import (
    TrainConfig,
    _init_optimizer,
    _plateau_update,
    _step_settings,
    evaluate,
    load_model,
    train,
)

MODEL = models.ModelConfig.small("propnet")
CFG = TrainConfig(epochs=3, batch_size=4, steps_per_call=32, eval_batch_size=32, seed=0)


@pytest.fixture(scope="module")
def dataset():
    return D.build_dataset(
        [D.demo_tracks(seed=s, frames=40, num_nodes=10, capacity=12) for s in range(5)], seed=0
    )


@pytest.fixture(scope="module")
def uninterrupted(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    return train(dataset, MODEL, CFG, out, progress=False)


def _pytorch_reduce_on_plateau(values, factor, patience, threshold):
    """PyTorch's ReduceLROnPlateau(mode='min', threshold_mode='rel', cooldown=0), step by step."""
    best, bad, lr, out = float("inf"), 0, 1.0, []
    for v in values:
        if v < best * (1 - threshold):
            best, bad = v, 0
        else:
            bad += 1
        if bad > patience:
            lr, bad = lr * factor, 0
        out.append(lr)
    return out


@given(st.lists(st.floats(0.5, 1.5), min_size=30, max_size=30))
def test_plateau_matches_pytorch_rule(steps):
    values = np.cumprod(steps)  # random walks: improvements, plateaus, relapses
    cfg = _step_settings(CFG)
    state = _init_optimizer(cfg, {"w": jnp.zeros(2)})["plateau"]
    scales = []
    for v in values:
        state = _plateau_update(cfg, state, np.float32(v))
        scales.append(float(state.scale))
    np.testing.assert_allclose(
        scales, _pytorch_reduce_on_plateau(values.astype(np.float32), 0.8, 3, 1e-4), rtol=1e-6
    )


def test_plateau_matches_torch_itself_when_installed():
    torch = pytest.importorskip("torch")
    values = [
        1.0,
        0.9,
        0.95,
        0.91,
        0.92,
        0.93,
        0.94,
        0.8,
        0.85,
        0.86,
        0.87,
        0.88,
        0.89,
        0.9,
        0.95,
        0.96,
    ]
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.8, patience=3)
    cfg = _step_settings(CFG)
    state = _init_optimizer(cfg, {"w": jnp.zeros(2)})["plateau"]
    for v in values:
        sched.step(v)
        state = _plateau_update(cfg, state, np.float32(v))
        assert float(state.scale) == pytest.approx(opt.param_groups[0]["lr"], rel=1e-6)


def test_short_training_lowers_validation_loss(dataset, uninterrupted):
    init = models.init_params(MODEL, jax.random.key(CFG.seed))
    before = evaluate(MODEL, init, dataset.normalisation, dataset, "val", CFG.eval_batch_size)[
        "mse"
    ]
    hist = uninterrupted.history
    assert [h["epoch"] for h in hist] == [1, 2, 3]
    assert hist[-1]["val_mse"] < 0.5 * before
    assert hist[-1]["train_mse"] < hist[0]["train_mse"]
    assert all(h["seconds"] > 0 for h in hist)  # wall time per epoch, for the training budget
    # physical units: normalised MSE times the squared velocity span
    span = np.asarray(dataset.normalisation.target_max - dataset.normalisation.target_min)
    assert hist[-1]["val_mse_phys"] < hist[-1]["val_mse"] * float(np.max(span)) ** 2 + 1e-30
    out = uninterrupted.out_dir
    assert [h["val_mse"] for h in json.load(open(os.path.join(out, "history.json")))] == [
        h["val_mse"] for h in hist
    ]
    assert os.path.getsize(os.path.join(out, "history.png")) > 1000
    model = load_model(out)
    assert model.best_epoch == int(np.argmin([h["val_mse"] for h in hist])) + 1
    assert model.model_cfg == MODEL and model.graph_cfg == dataset.graph_cfg


def test_killed_and_resumed_run_ends_where_uninterrupted_ends(
    dataset, uninterrupted, tmp_path, monkeypatch
):
    from deformjax.dynamics import checkpoints

    def kill_after_two(record):
        if record["epoch"] == 2:
            raise KeyboardInterrupt

    closed = []
    close = checkpoints.RunLog.close
    monkeypatch.setattr(checkpoints.RunLog, "close", lambda self: closed.append(close(self)))
    with pytest.raises(KeyboardInterrupt):
        train(dataset, MODEL, CFG, tmp_path, progress=False, on_epoch_end=kill_after_two)
    assert len(closed) == 1  # the checkpoint manager is closed on Ctrl-C too
    with pytest.raises(ValueError, match="resume"):
        train(dataset, MODEL, CFG, tmp_path, progress=False)
    resumed = train(dataset, MODEL, CFG, tmp_path, progress=False, resume=True)
    assert [h["epoch"] for h in resumed.history] == [1, 2, 3]
    for a, b in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(uninterrupted.params)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(
        [h["val_mse"] for h in resumed.history],
        [h["val_mse"] for h in uninterrupted.history],
        rtol=1e-5,
    )


def test_a_failing_close_does_not_replace_the_error_that_stops_a_run(tmp_path, capsys):
    """``RunLog`` closes its checkpoint manager when a run stops on an error or Ctrl-C; a close
    that fails then is said, and the stopping error is what the caller gets. Without an error a
    failing close is the error."""
    from deformjax.dynamics import checkpoints

    log = checkpoints.RunLog(str(tmp_path), {}, [], CFG, progress=False, on_epoch_end=None)
    log.mngr.close()

    def broken():
        raise RuntimeError("disk gone")

    log.close = broken
    with pytest.raises(KeyboardInterrupt):
        with log:
            raise KeyboardInterrupt
    assert "closing the checkpoint manager failed: disk gone" in capsys.readouterr().err
    with pytest.raises(RuntimeError, match="disk gone"):
        with log:
            pass


def _garble(step_dir) -> None:
    for root, _, files in os.walk(step_dir):
        for f in files:
            with open(os.path.join(root, f), "wb") as fh:
                fh.write(b"\x00garbage")


def test_a_damaged_latest_checkpoint_is_refused_by_a_reader_and_set_aside_by_resume(
    dataset, uninterrupted, tmp_path
):
    """load_model (a reader) names the damaged checkpoint and moves nothing; train(resume=True),
    the run's writer, sets it aside, continues from the previous one and ends where the
    uninterrupted run ended."""
    import shutil

    from deformjax.dynamics.checkpoints import DamagedCheckpoint

    out = tmp_path / "run"
    shutil.copytree(uninterrupted.out_dir, out)
    latest = out / "checkpoints" / "3"
    _garble(latest)
    with pytest.raises(DamagedCheckpoint, match=r"epoch 3 at .*checkpoints/3 is damaged"):
        load_model(out, which="last")
    assert latest.is_dir() and not (out / "corrupt_checkpoints").exists()
    with pytest.warns(RuntimeWarning, match=r"epoch 3 .* damaged.*set it aside as .*/3.*epoch 2"):
        resumed = train(dataset, MODEL, CFG, out, progress=False, resume=True)
    assert (out / "corrupt_checkpoints" / "3").is_dir()
    for a, b in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(uninterrupted.params)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


def test_a_second_damaged_checkpoint_does_not_replace_the_first_set_aside(
    dataset, uninterrupted, tmp_path
):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(uninterrupted.out_dir, out)
    earlier = out / "corrupt_checkpoints" / "3"
    earlier.mkdir(parents=True)
    (earlier / "kept").write_text("set aside by an earlier run")
    _garble(out / "checkpoints" / "3")
    with pytest.warns(RuntimeWarning, match="corrupt_checkpoints/3.1"):
        train(dataset, MODEL, CFG, out, progress=False, resume=True)
    assert (earlier / "kept").read_text() == "set aside by an earlier run"
    assert (out / "corrupt_checkpoints" / "3.1").is_dir()


def test_an_error_that_is_not_damage_propagates_and_moves_nothing(
    uninterrupted, tmp_path, monkeypatch
):
    """Only what a damaged directory raises marks a checkpoint corrupt; a bug (here a TypeError
    while reading the stored config) propagates and leaves every checkpoint where it is."""
    import shutil

    out = tmp_path / "run"
    shutil.copytree(uninterrupted.out_dir, out)

    def broken(d):
        raise TypeError("a bug, not damage")

    monkeypatch.setattr(models.ModelConfig, "from_dict", staticmethod(broken))
    with pytest.raises(TypeError, match="a bug"):
        load_model(out, which="last")
    assert (out / "checkpoints" / "3").is_dir()
    assert not (out / "corrupt_checkpoints").exists()


def test_refused_runs_leave_the_checkpoints_alone(dataset, uninterrupted, tmp_path):
    """Another model into an existing run: a clear error, and the run still loads (its config.json
    is
    not overwritten, its checkpoints are not taken for corrupt ones and moved aside)."""
    import shutil

    out = tmp_path / "run"
    shutil.copytree(uninterrupted.out_dir, out)
    config = (out / "config.json").read_text()
    other = models.ModelConfig.small("in", effect=16)
    with pytest.raises(ValueError, match="resume"):
        train(dataset, other, CFG, out, progress=False)
    with pytest.raises(ValueError, match="checkpoints .* are of model"):
        train(dataset, other, CFG, out, progress=False, resume=True)
    assert (out / "config.json").read_text() == config
    assert not (out / "corrupt_checkpoints").exists()
    model = load_model(out, which="last")
    assert model.epoch == 3 and model.model_cfg == MODEL


_SHARDED = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    from deformjax.dynamics import data as D, models, train as _
    from deformjax.dynamics import training as T
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    assert len(jax.devices()) == 4, jax.devices()
    ds = D.build_dataset(
        [D.demo_tracks(seed=s, frames=20, num_nodes=8, capacity=10) for s in range(3)]
    )
    mc = models.ModelConfig.small()
    cfg = T.TrainConfig(batch_size=4)
    st = T._init_state(mc, cfg)
    norm = type(ds.normalisation)(*[jax.numpy.asarray(x) for x in ds.normalisation])
    chunk = T.make_train_chunk(mc, cfg, ds.layout, ds.dt_s)
    idx = np.arange(8).reshape(2, 4)
    out = {}
    for groups in (1, 4):
        mesh = Mesh(np.array(jax.devices()[:groups]), ("data",))
        b = jax.device_put(T._gather(ds, idx, groups), NamedSharding(mesh, P(None, "data")))
        rep = NamedSharding(mesh, P())
        assert len(b.targets.sharding.device_set) == groups
        p, o, losses, _ = chunk(
            jax.device_put(st.params, rep), jax.device_put(st.opt_state, rep),
            np.float32(1), norm, b, np.ones(2, bool), np.int32(1), np.int32(0),
        )
        out[groups] = {"losses": np.asarray(losses).tolist(),
                       "param": np.asarray(p["decoder_2"]["kernel"]).ravel()[:20].tolist()}
    print(json.dumps(out))
""")


@pytest.mark.slow
def test_four_cpu_devices_give_the_loss_of_one():
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu"
    )
    res = subprocess.run(
        [sys.executable, "-c", _SHARDED], capture_output=True, text=True, env=env, timeout=300
    )
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    np.testing.assert_allclose(out["4"]["losses"], out["1"]["losses"], rtol=1e-5)
    np.testing.assert_allclose(out["4"]["param"], out["1"]["param"], rtol=1e-4, atol=1e-7)


@pytest.mark.slow
def test_noise_and_multi_step_options_train(dataset, tmp_path):
    cfg = TrainConfig(
        epochs=2, batch_size=4, steps_per_call=32, velocity_noise_mps=1e-4, multi_step=3
    )
    res = train(dataset, MODEL, cfg, tmp_path, progress=False)
    init = models.init_params(MODEL, jax.random.key(cfg.seed))
    before = evaluate(MODEL, init, dataset.normalisation, dataset, "val", 32)["mse"]
    assert res.history[-1]["val_mse"] < before


def test_standard_normalisation_is_refitted_on_the_training_split_and_saved(dataset, tmp_path):
    cfg = TrainConfig(
        epochs=1, batch_size=4, steps_per_call=32, eval_batch_size=32, normalisation="standard"
    )
    res = train(dataset, MODEL, cfg, tmp_path, progress=False)
    idx = dataset.indices("train")
    x = dataset.nodes[idx][dataset.node_mask[idx]].astype(np.float64)
    y = dataset.targets[idx][dataset.target_mask[idx]].astype(np.float64)
    for got, want in zip(
        res.normalisation, (x.mean(0), x.mean(0) + x.std(0), y.mean(0), y.mean(0) + y.std(0))
    ):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    loaded = load_model(tmp_path)  # rollouts read the normalisation the model saw
    for a, b in zip(loaded.normalisation, res.normalisation):
        np.testing.assert_array_equal(a, b)
    assert loaded.train_cfg.normalisation == "standard"
    assert not np.allclose(res.normalisation.target_max, dataset.normalisation.target_max)
    with pytest.raises(ValueError, match="normalisation"):
        TrainConfig(normalisation="z")


@pytest.mark.slow
def test_init_from_starts_at_the_source_parameters_and_keeps_its_normalisation(
    dataset, uninterrupted, tmp_path
):
    src = load_model(uninterrupted.out_dir)
    frozen = TrainConfig(
        epochs=1, batch_size=4, steps_per_call=32, eval_batch_size=32, learning_rate=0.0
    )
    res = train(dataset, MODEL, frozen, tmp_path / "a", progress=False, init_from=src)
    for a, b in zip(jax.tree.leaves(res.params), jax.tree.leaves(src.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    want = evaluate(MODEL, src.params, src.normalisation, dataset, "val", 32)["mse"]
    np.testing.assert_allclose(res.history[0]["val_mse"], want, rtol=1e-5)
    with open(tmp_path / "a" / "config.json") as f:
        assert json.load(f)["init_from"]["out_dir"] == os.fspath(uninterrupted.out_dir)
    with pytest.raises(ValueError, match="normalisation"):
        train(
            dataset,
            MODEL,
            TrainConfig(epochs=1, normalisation="standard"),
            tmp_path / "b",
            progress=False,
            init_from=src,
        )
    bf = models.ModelConfig.small(
        "propnet", matmul_dtype="bfloat16"
    )  # same parameters, other products
    assert train(dataset, bf, frozen, tmp_path / "d", progress=False, init_from=src).history
    with pytest.raises(ValueError, match="init_from is a model"):
        train(
            dataset,
            models.ModelConfig.small("in"),
            frozen,
            tmp_path / "c",
            progress=False,
            init_from=src,
        )


DRIFT = 20.0  # normalised units added to the decoder's x output


def test_multi_step_loss_feeds_back_predicted_state(dataset, monkeypatch):
    """k=2: the second frame's graph is built as a rollout builds it, here in NumPy: object rows
    x + dt v_hat and [v_hat, v(t), ..., v(t-4)], the first frame's object edges, fingertips
    observed,
    contact edges from the predicted positions (fingertip -> object node within the radius)."""
    from deformjax.dynamics import graph as G
    from deformjax.dynamics import training as T
    from deformjax.dynamics.training import _gather, loss_terms

    params = models.init_params(MODEL, jax.random.key(5))
    # a large constant velocity (~2 cm per frame along x) so the predicted positions' contacts
    # differ from the observed frame's (checked below): a window built from the latter fails
    params["decoder_2"]["bias"] = params["decoder_2"]["bias"] + jnp.asarray([DRIFT, 0.0, 0.0])
    norm = G.Normalisation(*[jnp.asarray(x) for x in dataset.normalisation])
    M, r = 12, dataset.graph_cfg.contact_radius_m
    train_rows = np.flatnonzero(
        np.isin(dataset.trajectory, dataset.split["train"]) & (dataset.frame < 30)
    )
    contacts = [int((dataset.senders[i][dataset.edge_mask[i]] >= M).sum()) for i in train_rows]
    i = int(train_rows[int(np.argmax(contacts))])  # a frame with fingertip contacts
    assert max(contacts) > 0 and dataset.trajectory[i + 1] == dataset.trajectory[i]
    batch = jax.tree.map(lambda a: a[0], _gather(dataset, np.array([[i]]), 1, k=2))
    mse, _, cnt = jax.jit(
        lambda p, n, b: loss_terms(
            MODEL, p, n, b, layout=dataset.layout, multi_step=2, dt_s=dataset.dt_s
        )
    )(params, norm, batch)
    seen = []  # the graphs the model is applied to, one group run eagerly (concrete arrays)
    apply_ = models.apply
    monkeypatch.setattr(
        models, "apply", lambda c, p, g: seen.append(jax.tree.map(np.asarray, g)) or apply_(c, p, g)
    )
    group = jax.tree.map(lambda a: jnp.asarray(a[0]), batch)
    T._unrolled_sse(
        MODEL,
        params,
        norm,
        group.graphs,
        group.targets,
        group.target_mask,
        dataset.layout,
        dataset.dt_s,
    )
    monkeypatch.setattr(models, "apply", apply_)  # the reference below traces the real one
    g0, y0, m0 = dataset.graphs([i])
    g1, y1, m1 = dataset.graphs([i + 1])
    apply = jax.jit(lambda p, g: models.apply(MODEL, p, G.normalise_graph(norm, g)))
    predict = lambda g: np.asarray(apply(params, g))
    first = jax.tree.map(lambda a: a[0], g0)
    p0 = predict(first)
    v0 = np.asarray(G.denormalise_targets(norm, p0))
    nodes = g1.nodes[0].copy()
    nodes[:M, :3] = g0.nodes[0, :M, :3] + dataset.dt_s * v0[:M]
    nodes[:M, 3:6] = v0[:M]
    nodes[:M, 6:21] = g0.nodes[0, :M, 3:18]
    node_mask = np.concatenate([g0.node_mask[0, :M], g1.node_mask[0, M:]])
    edges = [
        (a, b) for a, b, k in zip(g0.senders[0], g0.receivers[0], g0.edge_mask[0]) if k and a < M
    ]
    edges += [
        (M + f, n)
        for f in range(3)
        for n in range(M)
        if node_mask[n] and np.linalg.norm(nodes[M + f, :3] - nodes[n, :3]) < r
    ]
    observed = {
        (int(a), int(b))
        for a, b, k in zip(g1.senders[0], g1.receivers[0], g1.edge_mask[0])
        if k and a >= M
    }
    assert {e for e in edges if e[0] >= M} != observed  # the drift moved nodes in or out of contact
    assert len(seen) == 2  # one forward pass per frame
    used = {
        (int(a), int(b))
        for a, b, k in zip(seen[1].senders, seen[1].receivers, seen[1].edge_mask)
        if k
    }
    assert used == set(edges)
    s_, r_ = np.array(edges, np.int32).T
    p1 = predict(
        G.Graph(
            jnp.asarray(nodes),
            jnp.asarray(s_),
            jnp.asarray(r_),
            jnp.asarray(node_mask),
            jnp.ones(len(edges), bool),
        )
    )
    err = lambda p, y, m: (
        ((p - np.asarray(G.normalise_targets(norm, y[0]))) ** 2) * m[0][:, None]
    ).sum()
    expected = (err(p0, y0, m0) + err(p1, y1, m1)) / (3 * (m0.sum() + m1.sum()))
    assert float(cnt) == 3 * (m0.sum() + m1.sum())
    np.testing.assert_allclose(float(mse), expected, rtol=1e-4)


@pytest.mark.slow
def test_train_chunk_skips_inactive_steps_and_matches_plain_adam(dataset):
    """The jitted chunk (a lax.scan whose inactive steps leave params and Adam state alone, via a
    conditional) equals plain optax Adam over the active steps."""
    from deformjax.dynamics import training as T

    cfg = TrainConfig(batch_size=2, seed=0)
    state = T._init_state(MODEL, cfg)
    norm = T.G.Normalisation(*[jnp.asarray(x) for x in dataset.normalisation])
    idx = dataset.indices("train")[:8].reshape(4, 2)
    batches = T._gather(dataset, idx, 1)
    active = np.array([True, False, True, False])
    chunk = T.make_train_chunk(MODEL, cfg, dataset.layout, 1 / 30)
    params, opt_state, losses, _ = chunk(
        state.params,
        state.opt_state,
        np.float32(0.5),
        norm,
        batches,
        active,
        np.int32(1),
        np.int32(0),
    )
    opt = T.adam(cfg)
    p, o = state.params, state.opt_state
    for k in np.flatnonzero(active):
        b = jax.tree.map(lambda a: a[k], batches)
        g = jax.grad(lambda q: T.loss_terms(MODEL, q, norm, b)[0])(p)
        u, o = opt.update(g, o, p)
        p = jax.tree.map(lambda a, d: a + 0.5 * d, p, u)
    for a, b in zip(jax.tree.leaves((params, opt_state)), jax.tree.leaves((p, o))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    assert np.all(np.isfinite(np.asarray(losses)))


@given(st.integers(1, 2000), st.integers(1, 128))
def test_an_epoch_is_cut_into_as_few_equal_chunks_as_steps_per_call_allows(steps, per_call):
    from deformjax.dynamics.train_step import chunk_length

    K = chunk_length(steps, per_call)
    calls = -(-steps // K)
    assert 1 <= K <= min(steps, per_call)
    assert calls == -(-steps // per_call)  # no more dispatches than steps_per_call's own cut
    assert 0 <= calls * K - steps < calls  # under one padded step per chunk


def test_steps_per_call_changes_no_result(dataset, uninterrupted, tmp_path):
    """CFG's 32 steps a call against 5 (other chunk lengths and padding): the same losses and
    parameters. Each chunk is a lax.scan of its own length, which XLA may unroll and fuse
    differently, so float32 rounding may differ: rtol 1e-5 over three epochs."""
    other = train(
        dataset, MODEL, dataclasses.replace(CFG, steps_per_call=5), tmp_path, progress=False
    )
    for key in ("train_mse", "val_mse"):
        np.testing.assert_allclose(
            [h[key] for h in other.history], [h[key] for h in uninterrupted.history], rtol=1e-5
        )
    for a, b in zip(jax.tree.leaves(other.params), jax.tree.leaves(uninterrupted.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)


@pytest.mark.slow
def test_select_by_validation_horizon_keeps_the_epoch_with_the_longest_rollout(
    dataset, tmp_path, monkeypatch
):
    """select_by='val_horizon': every record holds the mean 1 mm horizon on the validation
    trajectories, the best epoch is its argmax (ties to the lower validation MSE), and the saved
    best
    parameters roll out to that horizon again."""
    from deformjax.dynamics import rollouts

    cfg = TrainConfig(
        epochs=3, batch_size=4, steps_per_call=32, eval_batch_size=32, select_by="val_horizon"
    )
    res = train(dataset, MODEL, cfg, tmp_path, progress=False)
    h = [r["val_horizon_frames"] for r in res.history]
    want = min(range(3), key=lambda e: (-h[e], res.history[e]["val_mse"])) + 1
    assert res.best_epoch == want
    best = load_model(tmp_path)
    assert best.best_epoch == want
    frames = []
    for i in dataset.split["val"]:
        r = rollouts.rollout(
            MODEL,
            best.params,
            best.normalisation,
            dataset.trajectories[i],
            10_000,
            dataset.graph_cfg,
        )
        frames.append(len(r.rmse_m) if r.horizon_frames is None else r.horizon_frames)
    assert np.mean(frames) == h[want - 1]
    # the rule itself, on horizons that disagree with the validation MSE (which falls every epoch
    # here)
    from deformjax.dynamics import training as T

    for fake, expect in (([30.0, 10.0, 20.0], 1), ([10.0, 20.0, 20.0], 3)):
        seq = iter(fake)
        monkeypatch.setattr(T, "_validation_horizon", lambda *a, **k: next(seq))
        r = train(dataset, MODEL, cfg, tmp_path / f"fake{expect}", progress=False)
        assert [x["val_horizon_frames"] for x in r.history] == fake
        assert r.history[2]["val_mse"] < r.history[1]["val_mse"] < r.history[0]["val_mse"]
        assert r.best_epoch == expect
    with pytest.raises(ValueError, match="select_by"):
        TrainConfig(select_by="val_loss")
    no_val = dataclasses.replace(dataset, split={**dataset.split, "val": []})
    with pytest.raises(ValueError, match="validation split is empty"):  # before any training
        train(no_val, MODEL, cfg, tmp_path / "noval", progress=False)


def test_resume_refuses_other_settings_and_keeps_the_trained_normalisation(
    dataset, uninterrupted, tmp_path
):
    """Resuming with another learning rate / normalisation / selection rule, or on another split, is
    refused (the run would be neither the old one nor a new one); changing only the epoch count or
    the chunking is allowed, and the normalisation recorded stays the one the run trained with."""
    import shutil

    out = tmp_path / "run"
    shutil.copytree(uninterrupted.out_dir, out)
    for change in (
        dict(learning_rate=0.5),
        dict(normalisation="standard"),
        dict(select_by="val_horizon"),
        dict(seed=1),
    ):
        with pytest.raises(ValueError, match="other settings.*" + next(iter(change))):
            train(
                dataset,
                MODEL,
                dataclasses.replace(CFG, epochs=4, **change),
                out,
                progress=False,
                resume=True,
            )
    other_split = dataclasses.replace(dataset, split={"train": [0, 1, 2], "val": [4], "test": [3]})
    with pytest.raises(ValueError, match="another split"):
        train(
            other_split, MODEL, dataclasses.replace(CFG, epochs=4), out, progress=False, resume=True
        )
    moved = dataset.trajectories[0]
    moved = dataclasses.replace(moved, positions=moved.positions + 1e-3)  # same split, new data
    other_data = dataclasses.replace(dataset, trajectories=[moved, *dataset.trajectories[1:]])
    with pytest.raises(ValueError, match=r"other trajectories \(trajectories \[0\] differ"):
        train(
            other_data, MODEL, dataclasses.replace(CFG, epochs=4), out, progress=False, resume=True
        )
    wider = dataclasses.replace(
        dataset, graph_cfg=dataclasses.replace(dataset.graph_cfg, contact_radius=0.05)
    )
    with pytest.raises(ValueError, match="other graph settings.*contact_radius"):
        train(wider, MODEL, dataclasses.replace(CFG, epochs=4), out, progress=False, resume=True)
    saved = json.loads((out / "config.json").read_text())["normalisation"]
    more = train(
        dataset,
        MODEL,
        dataclasses.replace(CFG, epochs=4, steps_per_call=8, eval_batch_size=16),
        out,
        progress=False,
        resume=True,
    )
    assert [h["epoch"] for h in more.history] == [1, 2, 3, 4]
    assert json.loads((out / "config.json").read_text())["normalisation"] == saved
    model = load_model(out, which="last")
    np.testing.assert_allclose(
        model.normalisation.target_max, uninterrupted.normalisation.target_max
    )


def test_rollout_command_refuses_a_test_split_the_model_trained_on(
    dataset, uninterrupted, tmp_path, capsys
):
    """`deformjax rollout --dataset` scores the dataset's test split; a dataset whose split differs
    from the model's (rebuilt with another seed) would score trajectories the model trained on."""
    from deformjax import cli

    same, other = tmp_path / "same.npz", tmp_path / "other.npz"
    D.save_dataset(same, dataset)
    trained = json.loads((Path(uninterrupted.out_dir) / "config.json").read_text())["split"]
    swapped = {"train": trained["test"] + trained["val"], "val": [], "test": trained["train"][:1]}
    D.save_dataset(other, dataclasses.replace(dataset, split=swapped))
    out = tmp_path / "roll"
    assert (
        cli.main(
            ["rollout", uninterrupted.out_dir, "--dataset", str(same), "-T", "40", "-o", str(out)]
        )
        == 0
    )
    assert (out / "rollout.json").exists()
    capsys.readouterr()
    assert (
        cli.main(
            ["rollout", uninterrupted.out_dir, "--dataset", str(other), "-T", "40", "-o", str(out)]
        )
        == 1
    )
    assert "used to train or select this model" in capsys.readouterr().err


@pytest.mark.parametrize(
    "split, match",
    [
        ({"train": [0, 1, 2], "val": [2], "test": [3]}, "more than one split"),
        ({"train": [0, 1, 2], "val": [3], "test": [7]}, r"names trajectories \[7\]"),
        ({"val": [0], "test": [1]}, "keys 'train'"),
    ],
)
def test_build_dataset_refuses_an_inconsistent_split(split, match):
    tracks = [D.demo_tracks(seed=s, frames=12, num_nodes=6, capacity=6) for s in range(4)]
    with pytest.raises(ValueError, match=match):
        D.build_dataset(tracks, split=split)


def test_unrolled_graph_takes_contacts_from_predicted_positions(dataset):
    """Frame j of a multi-step window: contact edges from the model's positions (a node moved onto a
    fingertip gets that fingertip's edge, nodes moved away lose theirs), object edges of frame 0."""
    from deformjax.dynamics.training import _unrolled_graph

    M, H = 12, dataset.graph_cfg.history
    g0, _, _ = dataset.graphs([3])
    gj, _, _ = dataset.graphs([4])
    g0, gj = jax.tree.map(jnp.asarray, g0), jax.tree.map(jnp.asarray, gj)
    pos = np.asarray(gj.nodes[:, :, :3]).copy()
    pos[0, :M] = pos[0, M + 1] + 1.0  # every object node far from every fingertip ...
    n = int(np.flatnonzero(np.asarray(g0.node_mask[0, :M]))[0])
    pos[0, n] = pos[0, M + 1] + 0.001  # ... but node n, 1 mm from fingertip 1
    hist = np.zeros((1, M + 3, H + 1, 3), np.float32)
    g = _unrolled_graph(g0, gj, jnp.asarray(pos), jnp.asarray(hist), dataset.layout)
    s, r, k = (np.asarray(a[0]) for a in (g.senders, g.receivers, g.edge_mask))
    contacts = {(int(a), int(b)) for a, b, m in zip(s, r, k) if m and a >= M}
    assert contacts == {(M + 1, n)}
    obj = {(int(a), int(b)) for a, b, m in zip(s, r, k) if m and a < M}
    obj0 = {
        (int(a), int(b))
        for a, b, m in zip(*(np.asarray(x[0]) for x in (g0.senders, g0.receivers, g0.edge_mask)))
        if m and a < M
    }
    assert obj == obj0 and len(obj) > 0
    np.testing.assert_array_equal(np.asarray(g.nodes[0, :M, :3]), pos[0, :M])
    np.testing.assert_array_equal(
        np.asarray(g.nodes[0, M:]), np.asarray(gj.nodes[0, M:])
    )  # fingertips observed

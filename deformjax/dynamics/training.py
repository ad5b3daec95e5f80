"""Training of IN / PropNet on a graph dataset (thesis Section 4.4): the loop.

The pieces, each in its own module (LagrangeBench's split):

* :mod:`~deformjax.dynamics.train_config` -- :class:`TrainConfig`, every default in one place
  (the thesis' settings), Adam and the PyTorch-like reduce-on-plateau;
* :mod:`~deformjax.dynamics.objectives` -- the loss (Eq. 4.1) and the evaluation of a split;
* :mod:`~deformjax.dynamics.batches` -- host batching, grouped per device (data-parallel with
  ``jax.sharding``);
* :mod:`~deformjax.dynamics.train_step` -- the :class:`TrainState` pytree and the jitted
  ``lax.scan`` over a chunk of optimizer steps;
* :mod:`~deformjax.dynamics.checkpoints` -- orbax checkpoints, resume checks, history files;
* this module -- :func:`train` (start or resume, then per epoch: train, validate, step the
  plateau, select, checkpoint) and :func:`load_model`.

Beyond the thesis (off by default): ``velocity_noise_mps`` adds Gaussian
noise to the object nodes' velocity history in the inputs (as learned particle simulators do, so
the model learns to cope with its own errors in rollouts); ``multi_step`` > 1 unrolls the model
over that many consecutive frames of a trajectory, feeding back its predicted positions and
velocities (contact nodes observed, object edges of the first frame, contact edges from the
predicted positions, as in a rollout), and averages the loss;
``normalisation="standard"`` scales features and labels by their z-score instead of min-max
(``graph.Normalisation`` says why); ``train(init_from=...)`` fine-tunes another run's model;
``select_by="val_horizon"`` keeps the epoch with the longest free-running validation horizon.
What each does to the 1 mm horizon on the synthetic small sponge is in
``docs/dynamics_experiments.md``: the combination that works there is the z-score, lr 1e-4 and
velocity noise 1e-3 m/s, on tracks whose first graph was settled (``gng.Config.settle_iters``).
Any point dimension and unit: the losses are in the dataset's (units/s)^2 and the run records
its ``units`` and graph ``layout``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from deformjax.dynamics import graph as G
from deformjax.dynamics import models
from deformjax.dynamics.batches import Batch, devices_for, gather, window_starts
from deformjax.dynamics.checkpoints import (
    RESUME_MAY_CHANGE,
    check_resumable,
    manager,
    restore_latest,
    save_checkpoint,
    write_history,
)
from deformjax.dynamics.data import Dataset, trajectory_digest
from deformjax.dynamics.objectives import (
    _group_sse,
    _noisy,
    _unrolled_graph,
    _unrolled_sse,
    evaluate,
    loss_terms,
    make_eval,
)
from deformjax.dynamics.train_config import SELECT_BY, TrainConfig, adam, plateau, step_settings
from deformjax.dynamics.train_step import (
    TrainState,
    _init_optimizer,
    init_state,
    make_train_chunk,
    plateau_update,
    start_state,
)

# the names these pieces had when they lived here (tests, experiments and notebooks use them)
_step_settings, _plateau_update, _restore_latest, _check_resumable = (
    step_settings,
    plateau_update,
    restore_latest,
    check_resumable,
)
_manager, _write_history, _gather, _window_starts, _devices_for = (
    manager,
    write_history,
    gather,
    window_starts,
    devices_for,
)
_init_state = init_state
__all__ = [
    "RESUME_MAY_CHANGE",
    "SELECT_BY",
    "Batch",
    "TrainConfig",
    "TrainResult",
    "TrainState",
    "TrainedModel",
    "adam",
    "check_fits",
    "evaluate",
    "load_model",
    "loss_terms",
    "make_eval",
    "make_train_chunk",
    "plateau",
    "train",
    "_group_sse",
    "_init_optimizer",
    "_noisy",
    "_unrolled_graph",
    "_unrolled_sse",
]


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns. history: one dict per epoch with ``epoch``, ``train_mse``,
    ``val_mse`` (normalised), ``train_mse_phys``, ``val_mse_phys`` ((units/s)^2 of the dataset:
    m^2/s^2 for metre tracks, px^2/s^2 for pixel tracks), ``lr_scale``."""

    params: dict
    best_params: dict
    best_epoch: int
    history: list[dict]
    normalisation: G.Normalisation
    model_cfg: models.ModelConfig
    train_cfg: TrainConfig
    graph_cfg: G.GraphConfig
    out_dir: str


def _validation_horizon(model_cfg, params, norm, dataset: Dataset) -> float:
    """Mean free-running 1 mm horizon (frames from frame 0) over the validation trajectories; a
    rollout that never exceeds 1 mm counts as its length. For ``select_by="val_horizon"``."""
    from deformjax.dynamics import rollouts  # rollouts imports models, not training

    frames = []
    for i in dataset.split["val"]:
        traj = dataset.trajectories[i]
        r = rollouts.rollout(
            model_cfg, params, norm, traj, int(traj.positions.shape[0]), dataset.graph_cfg
        )
        frames.append(len(r.rmse_m) if r.horizon_frames is None else r.horizon_frames)
    return float(np.mean(frames))  # train() refuses an empty split


def _normalisation(dataset: Dataset, kind: str) -> G.Normalisation:
    """The dataset's own (min-max) normalisation, or the z-score refitted on its training split."""
    if kind == "minmax":
        norm = dataset.normalisation
    else:
        idx = dataset.indices("train")
        norm = G.fit_normalisation(
            dataset.nodes[idx],
            dataset.node_mask[idx],
            dataset.targets[idx],
            dataset.target_mask[idx],
            kind=kind,
        )
    return G.Normalisation(*[jnp.asarray(x) for x in norm])


def check_fits(model_cfg: models.ModelConfig, layout: G.GraphLayout) -> None:
    """Refuse a model whose input / output sizes are not the dataset's (2D + HD + 2 features,
    D-dimensional velocities), saying which sizes it needs (:meth:`ModelConfig.fitted_to`)."""
    if (model_cfg.node_features, model_cfg.out_features) != (layout.num_features, layout.dim):
        raise ValueError(
            f"model_cfg has node_features={model_cfg.node_features}, out_features="
            f"{model_cfg.out_features} but the dataset's graphs have {layout.num_features} "
            f"features of {layout.dim}-D points; build the model with node_features="
            f"{layout.num_features}, out_features={layout.dim} (ModelConfig.fitted_to(layout))"
        )


class Selection(NamedTuple):
    """Which epoch is the best so far: its number, validation MSE and score (lower is better:
    ``(val_mse,)``, or ``(-horizon, val_mse)`` with ``select_by="val_horizon"``)."""

    epoch: int = 0
    val_mse: float = float("inf")
    score: tuple = (float("inf"),)


class _Start(NamedTuple):
    """Where a run starts: fresh, fine-tuned from another run, or resumed from its checkpoints."""

    state: TrainState
    norm: G.Normalisation
    epoch: int  # epochs already trained
    history: list
    selection: Selection
    init_record: dict | None
    finished: bool  # resumed a run that has trained all its epochs


def _refuse_empty_validation(dataset: Dataset) -> None:
    if not dataset.split.get("val"):
        sizes = {k: len(v) for k, v in dataset.split.items()}
        raise ValueError(
            f"the dataset's validation split is empty (split sizes {sizes}): no epoch could be "
            f"selected; build the dataset from at least 3 trajectories, or give it validation "
            f"trajectories"
        )


def _fine_tuned(init_from, model_cfg, train_cfg) -> tuple[TrainState, G.Normalisation]:
    """The state and normalisation of a run starting from ``init_from``'s model."""
    if dataclasses.replace(init_from.model_cfg, matmul_dtype=model_cfg.matmul_dtype) != model_cfg:
        raise ValueError(
            f"init_from is a model {init_from.model_cfg.to_dict()}, not {model_cfg.to_dict()}"
        )
    if init_from.train_cfg.normalisation != train_cfg.normalisation:
        raise ValueError(
            f"init_from was trained with normalisation={init_from.train_cfg.normalisation!r}; "
            f"fine-tune with the same (got {train_cfg.normalisation!r})"
        )
    state = start_state(train_cfg, jax.tree.map(jnp.asarray, init_from.params))
    return state, G.Normalisation(*[jnp.asarray(x) for x in init_from.normalisation])


def _starting_point(dataset, model_cfg, train_cfg, out_dir, resume, init_from) -> _Start:
    """The run's start (see :func:`train` for what is refused)."""
    ckpt_dir = os.path.join(out_dir, "checkpoints")
    norm = _normalisation(dataset, train_cfg.normalisation)
    state = init_state(model_cfg, train_cfg)
    if init_from is not None:
        state, norm = _fine_tuned(init_from, model_cfg, train_cfg)
    init_record = (
        None
        if init_from is None
        else {"out_dir": init_from.out_dir, "train_cfg": init_from.train_cfg.to_dict()}
    )
    fresh = _Start(state, norm, 0, [], Selection(), init_record, False)
    existing = os.path.isdir(ckpt_dir) and any(n.isdigit() for n in os.listdir(ckpt_dir))
    if existing and not resume:
        raise ValueError(
            f"{out_dir} already holds checkpoints; pass resume=True (--resume) to continue "
            f"them or choose another output directory"
        )
    if not existing:
        return fresh
    restored = restore_latest(ckpt_dir, train_cfg.keep_checkpoints, state._asdict(), model_cfg)
    if restored is None:
        warnings.warn(
            f"no readable checkpoint in {ckpt_dir}; starting from scratch",
            RuntimeWarning,
            stacklevel=3,
        )
        return fresh
    step, saved, meta = restored
    if models.ModelConfig.from_dict(meta["model_cfg"]) != model_cfg:
        raise ValueError(
            f"the checkpoints in {ckpt_dir} are of model {meta['model_cfg']}, not "
            f"{model_cfg.to_dict()}; use another output directory"
        )
    check_resumable(ckpt_dir, meta, train_cfg, dataset)
    if step > train_cfg.epochs:
        raise ValueError(
            f"the run in {out_dir} has trained {step} epochs; epochs={train_cfg.epochs} "
            f"would train none (a run cannot be shortened): resume with more than {step} "
            f"epochs to extend it, or train into another output directory"
        )
    finished = step == train_cfg.epochs
    if finished:
        warnings.warn(
            f"the run in {out_dir} has trained all its {step} epochs; nothing to do "
            f"(resume with more epochs to extend it)",
            RuntimeWarning,
            stacklevel=3,
        )
    best_val = meta["best_val"]
    selection = Selection(meta["best_epoch"], best_val, tuple(meta.get("best_score", (best_val,))))
    norm = G.Normalisation(
        *[jnp.asarray(x) for x in G.Normalisation.from_dict(meta["normalisation"])]
    )
    # the run's own start, whatever init_from says now
    return _Start(
        TrainState(**saved), norm, step, list(meta["history"]), selection,
        meta.get("init_from"), finished,
    )  # fmt: skip


def _run_meta(dataset: Dataset, model_cfg, train_cfg, norm, init_record) -> dict:
    """The run's resolved settings, saved in config.json and beside every checkpoint, so a result
    can be traced to them (the normalisation is the one the parameters were trained with)."""
    layout = dataset.layout
    return {
        "model_cfg": model_cfg.to_dict(),
        "train_cfg": train_cfg.to_dict(),
        "graph_cfg": dataset.graph_cfg.to_dict(),
        "normalisation": G.Normalisation(*map(np.asarray, norm)).to_dict(),
        "dt_s": float(dataset.dt_s),
        "num_object": layout.num_object,
        "layout": layout.to_dict(),
        "units": layout.units,
        "sources": dataset.sources,
        # content of each trajectory, so rollout can tell a renamed copy of a training trajectory
        "trajectory_digests": [trajectory_digest(tr) for tr in dataset.trajectories],
        "split": dataset.split,
        "init_from": init_record,
    }


def _training_samples(dataset: Dataset, train_cfg: TrainConfig) -> np.ndarray:
    """The training split's samples (window starts for a multi-step loss), or a seeded subset of
    ``max_train_samples`` of them."""
    idx = window_starts(dataset, dataset.indices("train"), train_cfg.multi_step)
    if train_cfg.max_train_samples is not None and len(idx) > train_cfg.max_train_samples:
        sub = np.random.default_rng([train_cfg.seed, 7]).choice(
            len(idx), train_cfg.max_train_samples, replace=False
        )
        idx = np.sort(idx[sub])
    if len(idx) == 0:
        raise ValueError(
            "no training samples (is the training split empty, or multi_step longer than a "
            "trajectory?)"
        )
    return idx


def _selection_score(model_cfg, train_cfg, params, norm, dataset, val_mse) -> tuple[tuple, dict]:
    """The epoch's score for :class:`Selection` and what the epoch's record gains by it (the
    validation horizon with ``select_by="val_horizon"``)."""
    if train_cfg.select_by == "val_horizon":
        frames = _validation_horizon(model_cfg, params, norm, dataset)
        return (-frames, val_mse), {"val_horizon_frames": frames}
    return (val_mse,), {}


def _progress_bar(total: int, desc: str, enabled: bool):
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        return None
    return tqdm(total=total, desc=desc, disable=not enabled, file=sys.stderr, leave=False)


def _train_epoch(chunk_fn, state: TrainState, norm, dataset, samples, epoch, cfg, shard, bar):
    """One epoch of optimizer steps over ``samples`` in a seeded order, in chunks of
    ``steps_per_call`` (the last one padded with inactive steps). Returns the state and the
    per-step normalised and physical MSEs."""
    B, k = cfg.batch_size, cfg.multi_step
    groups, per_group = shard
    steps_per_epoch = math.ceil(len(samples) / B)
    order = samples[np.random.default_rng([cfg.seed, epoch]).permutation(len(samples))]
    padded = np.full(steps_per_epoch * B, -1, np.int64)
    padded[: len(order)] = order
    steps = padded.reshape(steps_per_epoch, B)
    scale = jnp.asarray(state.plateau.scale, jnp.float32)
    params, opt_state = state.params, state.opt_state
    losses, phys = [], []
    K = min(cfg.steps_per_call, steps_per_epoch)
    for c0 in range(0, steps_per_epoch, K):
        sl = steps[c0 : c0 + K]
        n_real = len(sl)
        if n_real < K:  # pad the last chunk with inactive steps (no recompilation)
            sl = np.concatenate([sl, np.full((K - n_real, B), -1, np.int64)])
        batches = jax.device_put(gather(dataset, sl, groups, k), per_group)
        params, opt_state, l, lp = chunk_fn(
            params, opt_state, scale, norm, batches, np.arange(K) < n_real, np.int32(epoch),
            np.int32(c0),
        )  # fmt: skip
        losses.append(np.asarray(l)[:n_real])
        phys.append(np.asarray(lp)[:n_real])
        if bar is not None:
            bar.update(n_real)
            bar.set_postfix(mse=f"{float(np.mean(losses[-1])):.3g}")
    state = state._replace(params=params, opt_state=opt_state)
    return state, np.concatenate(losses), np.concatenate(phys)


def _print_epoch(record: dict, units: str) -> None:
    r, u = record, units
    print(
        f"epoch {r['epoch']}: train MSE {r['train_mse']:.4g} ({r['train_mse_phys']:.3g} "
        f"{u}^2/s^2), validation MSE {r['val_mse']:.4g} ({r['val_mse_phys']:.3g} {u}^2/s^2), "
        f"lr x{r['lr_scale']:.3g}",
        file=sys.stderr,
    )


def train(
    dataset: Dataset,
    model_cfg: models.ModelConfig,
    train_cfg: TrainConfig = TrainConfig(),
    out_dir: str | os.PathLike = "runs/train",
    *,
    resume: bool = False,
    progress: bool = True,
    on_epoch_end: Callable[[dict], None] | None = None,
    init_from: TrainedModel | None = None,
) -> TrainResult:
    """Train ``model_cfg`` on ``dataset``'s training split; select on its validation split.

    Writes under ``out_dir``: ``checkpoints/<epoch>/`` (orbax; params, best params, Adam and plateau
    state, and as JSON the resolved configs, normalisation and history), ``history.json`` and
    ``history.png`` (train/validation MSE per epoch), ``config.json``. With ``resume=True`` it
    continues from the newest readable checkpoint, so an interruption loses at most the epoch in
    progress; without it an ``out_dir`` that already has checkpoints is an error.
    ``on_epoch_end(record)`` is called after each epoch's checkpoint is written.
    ``init_from`` (a :func:`load_model` result of the same model configuration, the products'
    ``matmul_dtype`` aside) starts from its parameters and keeps its normalisation, with a fresh
    optimizer: fine-tuning, e.g. a few epochs of multi-step loss after single-step training
    (``train --init-from``).

    Refused before any work: a dataset with an empty validation split (no epoch could be selected
    and the plateau schedule would have nothing to watch), and resuming a run with fewer epochs
    than it has trained (it cannot be shortened). Resuming a run that has trained all its epochs
    trains nothing, says so with a ``RuntimeWarning`` and leaves its files as they are.

    A ``ModelConfig(kind="relational")`` is trained by
    :func:`deformjax.dynamics.relational_training.train` (same outputs; no ``init_from``).
    """
    _refuse_empty_validation(dataset)
    if model_cfg.kind != "relational" and train_cfg.lr_schedule != "constant":
        raise ValueError(
            f"lr_schedule={train_cfg.lr_schedule!r} is for the relational model; IN / PropNet "
            "train with the thesis' constant rate and its plateau (lr_schedule='constant')"
        )
    if model_cfg.kind != "relational" and (
        train_cfg.contact_fraction is not None or train_cfg.multi_step_epochs is not None
    ):
        raise ValueError(
            "contact_fraction and multi_step_epochs are for the relational model; IN / PropNet "
            "draw every sample once per epoch and unroll every epoch when multi_step > 1"
        )
    if model_cfg.kind != "relational" and (
        train_cfg.rotation_augment_deg > 0 or train_cfg.mirror_augment
    ):
        raise ValueError(
            "rotation_augment_deg and mirror_augment are for the relational model; IN / "
            "PropNet see absolute camera-frame positions and train on the dataset's samples as "
            "they are (rotation_augment_deg=0, mirror_augment=False)"
        )
    if model_cfg.kind == "relational":
        from deformjax.dynamics import relational_training  # it imports this module

        if init_from is not None:
            raise ValueError("init_from (fine-tuning) is for IN / PropNet runs")
        return relational_training.train(
            dataset,
            model_cfg,
            train_cfg,
            out_dir,
            resume=resume,
            progress=progress,
            on_epoch_end=on_epoch_end,
        )
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    layout = dataset.layout
    check_fits(model_cfg, layout)
    start = _starting_point(dataset, model_cfg, train_cfg, out_dir, resume, init_from)
    meta_base = _run_meta(dataset, model_cfg, train_cfg, start.norm, start.init_record)
    # Written only once the run is accepted: a refused call must not overwrite the config that
    # load_model reads to restore the existing checkpoints (a wrong template reads them as corrupt).
    if not start.finished:
        with open(os.path.join(out_dir, "config.json"), "w") as f:
            json.dump(meta_base, f, indent=1)

    samples = _training_samples(dataset, train_cfg)
    groups = devices_for(train_cfg.batch_size, train_cfg.data_parallel)
    mesh = Mesh(np.array(jax.devices()[:groups]), ("data",))
    replicated = NamedSharding(mesh, P())
    shard = (groups, NamedSharding(mesh, P(None, "data")))
    chunk_fn = make_train_chunk(model_cfg, train_cfg, layout, float(dataset.dt_s))
    ev = make_eval(model_cfg)
    state = start.state._replace(
        params=jax.device_put(start.state.params, replicated),
        opt_state=jax.device_put(start.state.opt_state, replicated),
    )
    norm = jax.device_put(start.norm, replicated)
    history, selection = list(start.history), start.selection
    steps_per_epoch = math.ceil(len(samples) / train_cfg.batch_size)
    mngr = manager(os.path.join(out_dir, "checkpoints"), train_cfg.keep_checkpoints)
    for epoch in range(start.epoch + 1, train_cfg.epochs + 1):
        t_epoch = time.perf_counter()
        bar = _progress_bar(steps_per_epoch, f"epoch {epoch}/{train_cfg.epochs}", progress)
        lr_scale = float(state.plateau.scale)
        state, losses, phys = _train_epoch(
            chunk_fn, state, norm, dataset, samples, epoch, train_cfg, shard, bar
        )
        if bar is not None:
            bar.close()
        train_mse = float(np.mean(losses))
        if not math.isfinite(train_mse):
            raise FloatingPointError(
                f"training loss became non-finite in epoch {epoch}; lower the learning rate"
            )
        val = evaluate(
            model_cfg, state.params, norm, dataset, "val", train_cfg.eval_batch_size, _ev=ev
        )
        val_mse = val["mse"] if val["count"] else train_mse
        # plateau: fed the validation loss once per epoch; its scale applies from the next epoch on
        state = state._replace(
            plateau=plateau_update(step_settings(train_cfg), state.plateau, np.float32(val_mse))
        )
        score, extra = _selection_score(
            model_cfg, train_cfg, state.params, start.norm, dataset, val_mse
        )
        if score < selection.score:
            selection = Selection(epoch, val_mse, score)
            state = state._replace(best_params=state.params)
        record = {
            "epoch": epoch,
            "train_mse": train_mse,
            "val_mse": val["mse"],
            "train_mse_phys": float(np.mean(phys)),
            "val_mse_phys": val["mse_phys"],
            "lr_scale": lr_scale,
            "next_lr_scale": float(state.plateau.scale),
            **extra,
            "seconds": round(time.perf_counter() - t_epoch, 2),
        }  # training + validation (1st: + compiling)
        history.append(record)
        meta = dict(
            meta_base,
            history=history,
            best_epoch=selection.epoch,
            best_val=selection.val_mse,
            best_score=list(selection.score),
            epoch=epoch,
        )
        save_checkpoint(mngr, epoch, state, meta)
        write_history(out_dir, history, layout.units, figure=epoch == train_cfg.epochs)
        if progress:
            _print_epoch(record, layout.units)
        if on_epoch_end is not None:
            on_epoch_end(record)
    mngr.close()
    to_host = lambda t: jax.tree.map(np.asarray, t)
    return TrainResult(
        to_host(state.params),
        to_host(state.best_params),
        selection.epoch,
        history,
        G.Normalisation(*[np.asarray(x) for x in start.norm]),
        model_cfg,
        train_cfg,
        dataset.graph_cfg,
        out_dir,
    )


@dataclasses.dataclass
class TrainedModel:
    """A model restored by :func:`load_model`."""

    model_cfg: models.ModelConfig
    params: dict
    normalisation: G.Normalisation
    graph_cfg: G.GraphConfig
    train_cfg: TrainConfig
    history: list[dict]
    epoch: int
    best_epoch: int
    meta: dict
    out_dir: str = ""


def load_model(out_dir: str | os.PathLike, which: str = "best") -> TrainedModel:
    """The model of the newest readable checkpoint under ``out_dir`` (written by :func:`train`).

    which: ``"best"`` (lowest validation MSE so far, the thesis' model selection) or ``"last"``.
    """
    out_dir = os.fspath(out_dir)
    ckpt_dir = os.path.join(out_dir, "checkpoints")
    if not os.path.isdir(ckpt_dir):
        raise FileNotFoundError(
            f"{out_dir} has no checkpoints/ directory; train a model with `deformjax train`"
        )
    if which not in ("best", "last"):
        raise ValueError(f"which must be 'best' or 'last', got {which!r}")
    with open(os.path.join(out_dir, "config.json")) as f:
        meta0 = json.load(f)
    model_cfg = models.ModelConfig.from_dict(meta0["model_cfg"])
    train_cfg = TrainConfig.from_dict(meta0["train_cfg"])
    template = init_state(model_cfg, train_cfg)._asdict()
    restored = restore_latest(ckpt_dir, train_cfg.keep_checkpoints, template, model_cfg)
    if restored is None:
        raise ValueError(f"no readable checkpoint in {ckpt_dir}; retrain with `deformjax train`")
    step, state, meta = restored
    return TrainedModel(
        models.ModelConfig.from_dict(meta["model_cfg"]),
        jax.tree.map(np.asarray, state["best_params" if which == "best" else "params"]),
        G.Normalisation.from_dict(meta["normalisation"]),
        G.GraphConfig.from_dict(meta["graph_cfg"]),
        TrainConfig.from_dict(meta["train_cfg"]),
        meta["history"],
        step,
        meta["best_epoch"],
        meta,
        out_dir,
    )

"""Training of IN / PropNet on a graph dataset (thesis Section 4.4): the loop.

The pieces, each in its own module (LagrangeBench's split):

* :mod:`~deformjax.dynamics.train_config` -- :class:`TrainConfig`, every default in one place
  (the thesis' settings), Adam and the PyTorch-like reduce-on-plateau;
* :mod:`~deformjax.dynamics.objectives` -- the loss (Eq. 4.1) and the evaluation of a split;
* :mod:`~deformjax.dynamics.batches` -- host batching, grouped per device (data-parallel with
  ``jax.sharding``);
* :mod:`~deformjax.dynamics.train_step` -- the :class:`TrainState` pytree and the jitted
  ``lax.scan`` over a chunk of optimizer steps;
* :mod:`~deformjax.dynamics.train_start` -- where a run starts (fresh, fine-tuned or resumed) and
  the resolved settings it records;
* :mod:`~deformjax.dynamics.checkpoints` -- orbax checkpoints, where a run resumes and what it
  refuses, the epoch kept (:class:`~deformjax.dynamics.checkpoints.Selection`), the per-epoch
  record and files (:class:`~deformjax.dynamics.checkpoints.RunLog`), :func:`load_model`;
* this module -- :func:`train`: refuse what the model kind does not read, hand the relational
  model to :mod:`~deformjax.dynamics.relational_training`, start (fresh, fine-tuned or resumed),
  then per epoch (:func:`_epoch`) train, validate, step the plateau, select, and record and save
  the epoch (``RunLog.end_epoch``).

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
import math
import os
import sys
import time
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
    RunLog,
    Selection,
    TrainedModel,
    load_model,
    select_epoch,
    write_config,
)
from deformjax.dynamics.data import Dataset
from deformjax.dynamics.objectives import (
    _noisy,
    _unrolled_graph,
    _unrolled_sse,
    evaluate,
    loss_terms,
    make_eval,
)
from deformjax.dynamics.train_config import SELECT_BY, TrainConfig, adam, plateau, step_settings
from deformjax.dynamics.train_start import Start, run_meta, starting_point
from deformjax.dynamics.train_step import (
    TrainState,
    _init_optimizer,
    chunk_length,
    init_state,
    make_train_chunk,
    plateau_update,
)

# the names these pieces had when they lived here (tests and experiments use them)
_step_settings, _plateau_update, _gather, _init_state = (
    step_settings, plateau_update, gather, init_state,
)  # fmt: skip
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
    "finite_mean",
    "load_model",
    "loss_terms",
    "make_eval",
    "make_train_chunk",
    "plateau",
    "refuse_options",
    "train",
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

    @classmethod
    def at_end(
        cls, state: TrainState, selection: Selection, history, norm, model_cfg, train_cfg,
        graph_cfg, out_dir,
    ) -> TrainResult:  # fmt: skip
        """The result of a run that ended in ``state``, on the host."""
        params, best = jax.tree.map(np.asarray, (state.params, state.best_params))
        norm = G.Normalisation(*[np.asarray(x) for x in norm])
        return cls(
            params, best, selection.epoch, history, norm, model_cfg, train_cfg, graph_cfg,
            out_dir,
        )  # fmt: skip


def refuse_options(
    model_cfg: models.ModelConfig, train_cfg: TrainConfig, init_from: TrainedModel | None = None
) -> None:
    """Refuse, before any work, training options the model kind does not read: those of the
    relational model for IN / PropNet (:meth:`TrainConfig.refusal`), fine-tuning for the
    relational model."""
    why = train_cfg.refusal(model_cfg.kind)
    if why is not None:
        raise ValueError(why)
    if model_cfg.kind == "relational" and init_from is not None:
        raise ValueError("init_from (fine-tuning) is for IN / PropNet runs")


def finite_mean(losses: np.ndarray, epoch: int) -> float:
    """The epoch's mean training loss, refused when it is not finite."""
    mean = float(np.mean(losses))
    if not math.isfinite(mean):
        raise FloatingPointError(
            f"training loss became non-finite in epoch {epoch}; lower the learning rate"
        )
    return mean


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
    and the plateau schedule would have nothing to watch), options the model kind does not read
    (:func:`refuse_options`), and resuming a run with fewer epochs than it has trained (it cannot
    be shortened). Resuming a run that has trained all its epochs trains nothing, says so with a
    ``RuntimeWarning`` and leaves its files as they are.

    A ``ModelConfig(kind="relational")`` is trained by
    :func:`deformjax.dynamics.relational_training.train` (same outputs; no ``init_from``).
    """
    _refuse_empty_validation(dataset)
    refuse_options(model_cfg, train_cfg, init_from)
    if model_cfg.kind == "relational":
        from deformjax.dynamics import relational_training  # it imports this module

        return relational_training.train(
            dataset, model_cfg, train_cfg, out_dir,
            resume=resume, progress=progress, on_epoch_end=on_epoch_end,
        )  # fmt: skip
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    check_fits(model_cfg, dataset.layout)
    start = starting_point(dataset, model_cfg, train_cfg, out_dir, resume, init_from)
    meta = run_meta(dataset, model_cfg, train_cfg, start.norm, start.init_record)
    if not start.finished:  # a refused or finished call leaves the config load_model reads
        write_config(out_dir, meta)
    loop = _set_up(dataset, model_cfg, train_cfg, start)
    state, selection = loop.place(start.state), start.selection
    with RunLog(
        out_dir, meta, start.history, train_cfg, progress=progress, on_epoch_end=on_epoch_end
    ) as log:
        for epoch in range(start.epoch + 1, train_cfg.epochs + 1):
            state, selection, record = _epoch(loop, state, selection, epoch, progress)
            log.end_epoch(
                epoch, state, record, selection, _epoch_line(record, dataset.layout.units)
            )
    return TrainResult.at_end(
        state, selection, log.history, start.norm, model_cfg, train_cfg, dataset.graph_cfg,
        out_dir,
    )  # fmt: skip


def _refuse_empty_validation(dataset: Dataset) -> None:
    if not dataset.split.get("val"):
        sizes = {k: len(v) for k, v in dataset.split.items()}
        raise ValueError(
            f"the dataset's validation split is empty (split sizes {sizes}): no epoch could be "
            f"selected; build the dataset from at least 3 trajectories, or give it validation "
            f"trajectories"
        )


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


# -- one epoch ---------------------------------------------------------------------------------


class _Loop(NamedTuple):
    """What every epoch of a run uses: the compiled step and evaluation, the training samples,
    the data-parallel placement and the normalisation (placed, and as the run started with it)."""

    dataset: Dataset
    model_cfg: models.ModelConfig
    train_cfg: TrainConfig
    samples: np.ndarray
    chunk_fn: Callable
    eval_fn: Callable
    groups: int  # device groups each batch is split over
    replicated: NamedSharding
    per_group: NamedSharding
    norm: G.Normalisation  # placed on the devices
    start_norm: G.Normalisation

    def place(self, state: TrainState) -> TrainState:
        """The state with its parameters and Adam's state replicated over the devices."""
        return state._replace(
            params=jax.device_put(state.params, self.replicated),
            opt_state=jax.device_put(state.opt_state, self.replicated),
        )

    @property
    def steps_per_epoch(self) -> int:
        return math.ceil(len(self.samples) / self.train_cfg.batch_size)


def _set_up(dataset: Dataset, model_cfg, train_cfg: TrainConfig, start: Start) -> _Loop:
    """The samples, the device mesh (data-parallel over ``TrainConfig.data_parallel`` devices),
    the compiled chunk of steps and the compiled evaluation."""
    samples = _training_samples(dataset, train_cfg)
    groups = devices_for(train_cfg.batch_size, train_cfg.data_parallel)
    mesh = Mesh(np.array(jax.devices()[:groups]), ("data",))
    replicated = NamedSharding(mesh, P())
    chunk_fn = make_train_chunk(model_cfg, train_cfg, dataset.layout, float(dataset.dt_s))
    return _Loop(
        dataset, model_cfg, train_cfg, samples, chunk_fn, make_eval(model_cfg), groups,
        replicated, NamedSharding(mesh, P(None, "data")), jax.device_put(start.norm, replicated),
        start.norm,
    )  # fmt: skip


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


def _epoch(loop: _Loop, state: TrainState, selection: Selection, epoch: int, progress: bool):
    """One epoch: train, validate, step the plateau, select. Returns ``(state, selection,
    record)``."""
    cfg, t_epoch = loop.train_cfg, time.perf_counter()
    lr_scale = float(state.plateau.scale)
    bar = _progress_bar(loop.steps_per_epoch, f"epoch {epoch}/{cfg.epochs}", progress)
    state, losses, phys = _train_epoch(loop, state, epoch, bar)
    if bar is not None:
        bar.close()
    train_mse = finite_mean(losses, epoch)
    val = evaluate(
        loop.model_cfg, state.params, loop.norm, loop.dataset, "val", cfg.eval_batch_size,
        _ev=loop.eval_fn,
    )  # fmt: skip
    val_mse = val["mse"] if val["count"] else train_mse
    # plateau: fed the validation loss once per epoch; its scale applies from the next epoch on
    state = state._replace(
        plateau=plateau_update(step_settings(cfg), state.plateau, np.float32(val_mse))
    )
    score, extra = _selection_score(loop, state.params, val_mse)
    state, selection = select_epoch(state, selection, epoch, score, val_mse)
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
    return state, selection, record


def _train_epoch(loop: _Loop, state: TrainState, epoch: int, bar):
    """One epoch of optimizer steps over the samples in a seeded order, in chunks of
    :func:`~deformjax.dynamics.train_step.chunk_length` (the last one padded with inactive
    steps). Returns the state and the
    per-step normalised and physical MSEs."""
    cfg, samples = loop.train_cfg, loop.samples
    B, k, steps_per_epoch = cfg.batch_size, cfg.multi_step, loop.steps_per_epoch
    order = samples[np.random.default_rng([cfg.seed, epoch]).permutation(len(samples))]
    padded = np.full(steps_per_epoch * B, -1, np.int64)
    padded[: len(order)] = order
    steps = padded.reshape(steps_per_epoch, B)
    scale = jnp.asarray(state.plateau.scale, jnp.float32)
    params, opt_state = state.params, state.opt_state
    losses, phys = [], []
    K = chunk_length(steps_per_epoch, cfg.steps_per_call)
    for c0 in range(0, steps_per_epoch, K):
        sl = steps[c0 : c0 + K]
        n_real = len(sl)
        if n_real < K:  # pad the last chunk with inactive steps (no recompilation)
            sl = np.concatenate([sl, np.full((K - n_real, B), -1, np.int64)])
        batches = jax.device_put(gather(loop.dataset, sl, loop.groups, k), loop.per_group)
        params, opt_state, l, lp = loop.chunk_fn(
            params, opt_state, scale, loop.norm, batches, np.arange(K) < n_real,
            np.int32(epoch), np.int32(c0),
        )  # fmt: skip
        losses.append(np.asarray(l)[:n_real])
        phys.append(np.asarray(lp)[:n_real])
        if bar is not None:
            bar.update(n_real)
            bar.set_postfix(mse=f"{float(np.mean(losses[-1])):.3g}")
    state = state._replace(params=params, opt_state=opt_state)
    return state, np.concatenate(losses), np.concatenate(phys)


def _selection_score(loop: _Loop, params, val_mse: float) -> tuple[tuple, dict]:
    """The epoch's score for :class:`Selection` and what the epoch's record gains by it (the
    validation horizon with ``select_by="val_horizon"``)."""
    if loop.train_cfg.select_by == "val_horizon":
        frames = _validation_horizon(loop.model_cfg, params, loop.start_norm, loop.dataset)
        return (-frames, val_mse), {"val_horizon_frames": frames}
    return (val_mse,), {}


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


def _progress_bar(total: int, desc: str, enabled: bool):
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        return None
    return tqdm(total=total, desc=desc, disable=not enabled, file=sys.stderr, leave=False)


def _epoch_line(record: dict, units: str) -> str:
    r, u = record, units
    return (
        f"epoch {r['epoch']}: train MSE {r['train_mse']:.4g} ({r['train_mse_phys']:.3g} "
        f"{u}^2/s^2), validation MSE {r['val_mse']:.4g} ({r['val_mse_phys']:.3g} {u}^2/s^2), "
        f"lr x{r['lr_scale']:.3g}"
    )

"""Training of IN / PropNet on a graph dataset (thesis Section 4.4).

How the file is organised:

* :class:`TrainConfig` -- every training default in one place (the thesis' settings: MSE on the
  next-frame object-node velocity, Eq. 4.1; Adam lr 1e-3, betas 0.9/0.9999; reduce-on-plateau
  factor 0.8, patience 3; 20 epochs; batch 1).
* :func:`plateau` -- ``optax.contrib.reduce_on_plateau`` configured to behave like PyTorch's
  ``ReduceLROnPlateau(factor=0.8, patience=3)`` (see its docstring for the off-by-one).
* :func:`loss_terms`, :func:`make_train_chunk` -- the loss and a jitted ``lax.scan`` over a chunk
  of optimizer steps (one dispatch per chunk, so batch-1 training is not dominated by Python);
  data-parallel over devices with ``jax.sharding``: a batch is split into one group per device,
  each group a concatenated graph, gradients all-reduced by XLA.
* :func:`train` -- epochs, validation, plateau, orbax checkpoints after every epoch (resolved
  config, normalisation, optimizer and plateau state, history), ``resume``, JSON + PNG history.
* :func:`load_model` -- the trained model back from an output directory.

Beyond the thesis (off by default): ``velocity_noise_mps`` adds Gaussian
noise to the object nodes' velocity history in the inputs (as learned particle simulators do, so
the model learns to cope with its own errors in rollouts); ``multi_step`` > 1 unrolls the model
over that many consecutive frames of a trajectory, feeding back its predicted positions and
velocities (fingertips observed, object edges of the first frame, contact edges from the predicted
positions, as in a rollout), and averages the loss;
``normalisation="standard"`` scales features and labels by their z-score instead of min-max
(``graph.Normalisation`` says why); ``train(init_from=...)`` fine-tunes another run's model;
``select_by="val_horizon"`` keeps the epoch with the longest free-running validation horizon.
What each does to the 1 mm horizon on the synthetic small sponge is in
``docs/dynamics_experiments.md``: the combination that works there is the z-score, lr 1e-4 and
velocity noise 1e-3 m/s, on tracks whose first graph was settled (``gng.Config.settle_iters``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import shutil
import sys
import time
import warnings
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import optax.contrib
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from deformjax.dynamics import graph as G
from deformjax.dynamics import models
from deformjax.dynamics.data import Dataset, trajectory_digest

SELECT_BY = ("val_mse", "val_horizon")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training settings (defaults: thesis Section 4.4).

    plateau_patience follows PyTorch's meaning (bad epochs tolerated before a reduction).
    steps_per_call: optimizer steps per jitted ``lax.scan`` call (speed only; results identical).
    max_train_samples: use a seeded random subset of the training split (quick runs).
    normalisation: ``"minmax"`` uses the dataset's min-max normalisation (thesis); ``"standard"``
      refits the z-score on the training split (beyond the thesis, see ``graph.Normalisation``).
    data_parallel: number of devices to split each batch over (default: the most of
      ``jax.devices()`` that divides batch_size).
    select_by: which epoch's parameters are kept as the best. ``"val_mse"`` (thesis): the lowest
      single-step validation MSE. ``"val_horizon"`` (beyond the thesis): the longest free-running
      1 mm horizon on the validation trajectories (mean over them, from frame 0, as
      :func:`deformjax.dynamics.rollout` measures it; ties go to the lower validation MSE). The
      single-step loss does not see the stability of the model's own feedback, and the horizon of
      successive epochs can differ several-fold; this costs one rollout per validation trajectory
      per epoch. Each epoch's record then holds ``val_horizon_frames``.
    """

    epochs: int = 20
    batch_size: int = 1
    learning_rate: float = 1e-3
    adam_b1: float = 0.9
    adam_b2: float = 0.9999
    plateau_factor: float = 0.8
    plateau_patience: int = 3
    plateau_threshold: float = 1e-4
    seed: int = 0
    steps_per_call: int = 64
    eval_batch_size: int = 64
    velocity_noise_mps: float = 0.0
    multi_step: int = 1
    normalisation: str = "minmax"
    max_train_samples: int | None = None
    data_parallel: int | None = None
    keep_checkpoints: int = 3
    select_by: str = "val_mse"

    def __post_init__(self):
        if self.epochs < 1 or self.batch_size < 1 or self.steps_per_call < 1 or self.multi_step < 1:
            raise ValueError(
                "TrainConfig: epochs, batch_size, steps_per_call and multi_step must be >= 1 "
                f"({self})"
            )
        if self.normalisation not in G.NORMALISATIONS:
            raise ValueError(
                f"TrainConfig.normalisation must be one of {G.NORMALISATIONS}, got "
                f"{self.normalisation!r}"
            )
        if self.select_by not in SELECT_BY:
            raise ValueError(
                f"TrainConfig.select_by must be one of {SELECT_BY}, got {self.select_by!r}"
            )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        return cls(**d)


def plateau(cfg: TrainConfig) -> optax.GradientTransformationExtraArgs:
    """Reduce-on-plateau that matches PyTorch's ``ReduceLROnPlateau(mode='min',
    threshold_mode='rel')``.

    PyTorch counts bad epochs and reduces once ``num_bad_epochs > patience``, i.e. on the
    (patience+1)-th bad epoch in a row; optax's ``reduce_on_plateau`` reduces when its count
    *reaches* ``patience``. So optax gets ``patience + 1``. Both reset the count after a reduction,
    compare against ``best * (1 - threshold)`` and start from best = inf; with cooldown 0 the
    sequences of scales agree (a test replays PyTorch's rule). It is fed the validation loss once
    per epoch (accumulation_size=1), never the per-step training loss, and its scale multiplies
    Adam's updates (= scaling the learning rate, as PyTorch does).
    """
    return optax.contrib.reduce_on_plateau(
        factor=cfg.plateau_factor,
        patience=cfg.plateau_patience + 1,
        rtol=cfg.plateau_threshold,
        atol=0.0,
        cooldown=0,
        accumulation_size=1,
    )


def adam(cfg: TrainConfig) -> optax.GradientTransformation:
    return optax.adam(cfg.learning_rate, b1=cfg.adam_b1, b2=cfg.adam_b2)


# ----------------------------------------------------------------------------------------------
# Loss


class Batch(NamedTuple):
    """Raw samples, grouped per device: every leaf has leading axes [groups, per_group, ...].

    For ``multi_step`` k the samples gain an axis after per_group: frames t, t+1, ..., t+k-1.
    """

    graphs: G.Graph
    targets: jax.Array
    target_mask: jax.Array


def _group_sse(
    model_cfg, params, norm, graphs: G.Graph, targets, tmask, *, with_velocities: bool = False
):
    """Sum of squared errors (normalised and m^2/s^2) and label count of one concatenated group
    (and, with ``with_velocities``, the predicted velocities [B, N, D] in units/s)."""
    g = G.concatenate_graphs(graphs)
    y = targets.reshape(-1, targets.shape[-1])
    m = tmask.reshape(-1).astype(jnp.float32)[:, None]
    pred = models.apply(model_cfg, params, G.normalise_graph(norm, g))
    err = (pred - G.normalise_targets(norm, y)) * m
    phys = err * G.target_scale(norm)
    sums = jnp.sum(err * err), jnp.sum(phys * phys), jnp.sum(m) * y.shape[-1]
    return (
        (*sums, G.denormalise_targets(norm, pred).reshape(targets.shape))
        if with_velocities
        else sums
    )


def _noisy(graphs: G.Graph, key, sigma: float, layout: G.GraphLayout):
    """Gaussian noise (std ``sigma`` units/s) on the object nodes' velocity history features."""
    sl = layout.velocities
    nodes = graphs.nodes
    N = nodes.shape[-2]
    is_obj = (jnp.arange(N) < layout.num_object)[:, None]
    noise = sigma * jax.random.normal(key, nodes[..., sl].shape, nodes.dtype) * is_obj
    return graphs._replace(nodes=nodes.at[..., sl].add(noise))


def _unrolled_graph(g0: G.Graph, gj: G.Graph, pos, hist, layout: G.GraphLayout) -> G.Graph:
    """The graph of frame j of a multi-step window, built as a rollout builds it
    (``rollouts._observe``, with the same :func:`graph.assemble_graph`): object rows from the
    model's own state (positions ``pos`` [B, N, D], velocity history ``hist`` [B, N, H+1, D])
    with the object edges and presence of the window's first (observed) frame, contact rows
    observed at frame j, and contact edges recomputed from those positions.

    g0, gj: raw graphs [B, N, ...] of frames 0 and j. The result has the object edge slots of g0
    (its contact edges masked off) followed by the C * M contact candidates."""
    M = layout.num_object
    is_obj = jnp.arange(gj.nodes.shape[-2]) < M
    x = jnp.where(is_obj[None, :, None], pos, gj.nodes[..., layout.position])
    h = jnp.where(
        is_obj[None, :, None, None], hist, gj.nodes[..., layout.velocities].reshape(hist.shape)
    )
    mask = jnp.where(is_obj[None], g0.node_mask, gj.node_mask)
    build = lambda x, h, m, s, r, e: G.assemble_graph(x, h, m, s, r, e, layout)
    return jax.vmap(build)(x, h, mask, g0.senders, g0.receivers, g0.edge_mask & (g0.senders < M))


def _unrolled_sse(model_cfg, params, norm, graphs: G.Graph, targets, tmask, layout, dt_s):
    """Multi-step loss of one group: graphs [B, k, N, ...] are k consecutive frames; the model's
    predicted object positions/velocities replace the observed ones from the second frame on."""
    k = graphs.nodes.shape[1]
    H, D = layout.history, layout.dim
    pos0 = graphs.nodes[:, 0, :, layout.position]
    hist0 = graphs.nodes[:, 0, :, layout.velocities].reshape(*pos0.shape[:2], H + 1, D)
    sse = sse_p = cnt = 0.0
    pos, hist = pos0, hist0
    g0 = jax.tree.map(lambda a: a[:, 0], graphs)
    for j in range(k):
        g = jax.tree.map(lambda a: a[:, j], graphs)
        if j > 0:
            g = _unrolled_graph(g0, g, pos, hist, layout)
        a, b, c, v = _group_sse(
            model_cfg, params, norm, g, targets[:, j], tmask[:, j], with_velocities=True
        )
        sse, sse_p, cnt = sse + a, sse_p + b, cnt + c
        if j + 1 < k:  # Eq. 4.2 on the prediction just scored (one forward pass per frame)
            pos = pos + dt_s * v
            hist = jnp.concatenate([v[:, :, None], hist[:, :, :-1]], axis=2)
    return sse, sse_p, cnt


def loss_terms(
    model_cfg,
    params,
    norm,
    batch: Batch,
    *,
    key=None,
    noise_mps: float = 0.0,
    layout: G.GraphLayout | None = None,
    multi_step: int = 1,
    dt_s: float = 1 / 30,
):
    """(normalised MSE, MSE in units^2/s^2, label count) over a grouped batch (Eq. 4.1).

    Groups are evaluated with ``vmap`` (one per device when sharded); each group is one
    concatenated graph. The MSE averages over all labelled object nodes and components of the
    whole batch, so it does not depend on how the batch is split over devices. ``layout`` (the
    dataset's) is needed for velocity noise and multi-step losses.
    """
    graphs = batch.graphs
    if (noise_mps > 0 or multi_step > 1) and layout is None:
        raise ValueError("loss_terms: velocity noise and multi-step losses need the layout")
    if noise_mps > 0:
        graphs = _noisy(graphs, key, noise_mps, layout)
    if multi_step > 1:
        fn = lambda g, y, m: _unrolled_sse(model_cfg, params, norm, g, y, m, layout, dt_s)
    else:
        fn = lambda g, y, m: _group_sse(model_cfg, params, norm, g, y, m)
    sse, sse_p, cnt = jax.vmap(fn)(graphs, batch.targets, batch.target_mask)
    n = jnp.maximum(jnp.sum(cnt), 1.0)
    return jnp.sum(sse) / n, jnp.sum(sse_p) / n, jnp.sum(cnt)


def _step_settings(train_cfg: TrainConfig) -> TrainConfig:
    """The fields a compiled step depends on (others reset), so runs that differ only in epochs,
    checkpoints, ... share one compiled function."""
    return dataclasses.replace(
        train_cfg,
        epochs=1,
        steps_per_call=1,
        eval_batch_size=1,
        max_train_samples=None,
        data_parallel=None,
        keep_checkpoints=1,
        batch_size=1,
    )


def make_train_chunk(
    model_cfg: models.ModelConfig, train_cfg: TrainConfig, layout: G.GraphLayout, dt_s: float
):
    return _make_train_chunk(model_cfg, _step_settings(train_cfg), layout, float(dt_s))


@functools.lru_cache(maxsize=16)
def _make_train_chunk(
    model_cfg: models.ModelConfig, train_cfg: TrainConfig, layout: G.GraphLayout, dt_s: float
):
    """A jitted function running a chunk of optimizer steps as one ``lax.scan``.

    ``chunk(params, opt_state, scale, norm, batches, active, epoch, first_step) -> (params,
    opt_state, losses [K], phys_losses [K])`` where ``batches`` is a :class:`Batch` with a leading
    step axis K, ``active`` [K] bool marks real steps (inactive ones leave params and Adam state
    untouched, so the last, shorter chunk of an epoch reuses the compiled function),
    ``scale`` the plateau scale applied to Adam's updates, and the noise keys derive from
    (seed, epoch, step index), so a resumed run draws the same noise.
    """
    opt = adam(train_cfg)

    def step(carry, xs):
        params, opt_state, scale, norm = carry
        batch, key, active = xs

        def f(p):
            mse, mse_p, _ = loss_terms(
                model_cfg,
                p,
                norm,
                batch,
                key=key,
                noise_mps=train_cfg.velocity_noise_mps,
                layout=layout,
                multi_step=train_cfg.multi_step,
                dt_s=dt_s,
            )
            return mse, mse_p

        (loss, loss_p), grads = jax.value_and_grad(f, has_aux=True)(params)

        def update(operands):
            grads, opt_state, params = operands
            updates, opt_state = opt.update(grads, opt_state, params)
            updates = jax.tree.map(lambda u: scale * u, updates)
            return optax.apply_updates(params, updates), opt_state

        # An inactive step keeps params and Adam state as they are. A conditional rather than
        # jnp.where(active, new, old): the select made XLA copy the whole carry (params + Adam
        # moments, 6 MB) in every step and read both versions; the conditional updates in place.
        params, opt_state = jax.lax.cond(
            active, update, lambda ops: (ops[2], ops[1]), (grads, opt_state, params)
        )
        return (params, opt_state, scale, norm), (loss, loss_p)

    @jax.jit
    def chunk(params, opt_state, scale, norm, batches, active, epoch, first_step):
        K = batches.targets.shape[0]
        base = jax.random.fold_in(jax.random.key(train_cfg.seed), epoch)
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(first_step + jnp.arange(K))
        (params, opt_state, _, _), (losses, phys) = jax.lax.scan(
            step, (params, opt_state, scale, norm), (batches, keys, active)
        )
        return params, opt_state, losses, phys

    return chunk


def _init_state(model_cfg: models.ModelConfig, train_cfg: TrainConfig):
    params = models.init_params(model_cfg, jax.random.key(train_cfg.seed))
    return {
        "params": params,
        "best_params": params,
        **_init_optimizer(_step_settings(train_cfg), params),
    }


@functools.partial(jax.jit, static_argnums=0)
def _init_optimizer(train_cfg: TrainConfig, params):
    return {"opt_state": adam(train_cfg).init(params), "plateau": plateau(train_cfg).init(params)}


@functools.partial(jax.jit, static_argnums=0)
def _plateau_update(train_cfg: TrainConfig, plateau_state, value):
    _, new = plateau(train_cfg).update({"x": jnp.zeros(())}, plateau_state, value=value)
    return new


@functools.lru_cache(maxsize=16)
def make_eval(model_cfg: models.ModelConfig):
    """Jitted ``(params, norm, batch) -> (sse_normalised, sse_phys, count)`` for one grouped
    batch.
    """

    @jax.jit
    def ev(params, norm, batch: Batch):
        mse, mse_p, cnt = loss_terms(model_cfg, params, norm, batch)
        return mse * jnp.maximum(cnt, 1.0), mse_p * jnp.maximum(cnt, 1.0), cnt

    return ev


# ----------------------------------------------------------------------------------------------
# Batching on the host


def _window_starts(ds: Dataset, idx: np.ndarray, k: int) -> np.ndarray:
    """Samples whose next k-1 samples are consecutive frames of the same trajectory."""
    if k == 1:
        return idx
    ok = []
    for i in idx:
        j = i + k - 1
        if (
            j < ds.num_samples
            and ds.trajectory[j] == ds.trajectory[i]
            and ds.frame[j] == ds.frame[i] + k - 1
        ):
            ok.append(i)
    return np.asarray(ok, dtype=np.int64)


def _gather(ds: Dataset, idx: np.ndarray, groups: int, k: int = 1) -> Batch:
    """Host arrays of samples idx [steps, batch] as a Batch [steps, groups, batch/groups, (k,) ...].

    Entries -1 are padding (a copy of sample 0 with no labels)."""
    steps, B = idx.shape
    pad = idx < 0
    flat = np.where(pad, 0, idx)
    if k > 1:
        flat = flat[..., None] + np.arange(k)
    g, y, m = ds.graphs(flat)
    m = m & ~(pad[..., None, None] if k > 1 else pad[..., None])
    shape = lambda a: a.reshape(steps, groups, B // groups, *a.shape[2:])
    return Batch(jax.tree.map(shape, g), shape(y), shape(m))


def _devices_for(batch_size: int, requested: int | None) -> int:
    n = len(jax.devices())
    if requested is not None:
        if requested > n or batch_size % requested:
            raise ValueError(
                f"data_parallel={requested} needs at most {n} devices and must divide "
                f"batch_size={batch_size}"
            )
        return requested
    return max(d for d in range(1, n + 1) if batch_size % d == 0)


# ----------------------------------------------------------------------------------------------
# Training loop with checkpoints


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns. history: one dict per epoch with ``epoch``, ``train_mse``,
    ``val_mse`` (normalised), ``train_mse_phys``, ``val_mse_phys`` (m^2/s^2), ``lr_scale``."""

    params: dict
    best_params: dict
    best_epoch: int
    history: list[dict]
    normalisation: G.Normalisation
    model_cfg: models.ModelConfig
    train_cfg: TrainConfig
    graph_cfg: G.GraphConfig
    out_dir: str


class _ModelMismatch(ValueError):
    """Checkpoints of another model configuration (not corrupt: never moved aside)."""


def _manager(ckpt_dir: str, keep: int) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        os.path.abspath(ckpt_dir),
        options=ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=False
        ),
        item_names=("state", "meta"),
    )


def _restore_latest(
    ckpt_dir: str, keep: int, template, model_cfg: models.ModelConfig | None = None
) -> tuple[int, dict, dict] | None:
    """Newest readable checkpoint (epoch, state, meta); unreadable ones are moved to
    ``<out>/corrupt_checkpoints`` with a warning naming them, and the previous one is used.

    With ``model_cfg`` the checkpoint's own config (its JSON meta, read first) must match it, else
    ``ValueError``: a template of another model would fail to restore and wrongly mark good
    checkpoints as corrupt."""
    mngr = _manager(ckpt_dir, keep)
    for step in sorted(mngr.all_steps(), reverse=True):
        try:
            meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
            stored = models.ModelConfig.from_dict(meta["model_cfg"])
            if model_cfg is not None and stored != model_cfg:
                mngr.close()
                raise _ModelMismatch(
                    f"the checkpoints in {ckpt_dir} are of model {meta['model_cfg']}, not "
                    f"{model_cfg.to_dict()}; use the same model settings or another output "
                    f"directory"
                )
            r = mngr.restore(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(template), meta=ocp.args.JsonRestore()
                ),
            )
            jax.tree.map(lambda a: np.asarray(a).sum(), r["state"])  # force a full read
            mngr.close()
            return step, r["state"], r["meta"]
        except _ModelMismatch:
            raise
        except Exception as err:  # orbax raises many kinds for a damaged directory
            bad = os.path.join(ckpt_dir, str(step))
            aside = os.path.join(
                os.path.dirname(os.path.abspath(ckpt_dir)), "corrupt_checkpoints", str(step)
            )
            warnings.warn(
                f"checkpoint of epoch {step} at {bad} is unreadable ({type(err).__name__}: "
                f"{str(err)[:200]}); moved it to {aside} and falling back to the previous "
                "checkpoint",
                RuntimeWarning,
                stacklevel=2,
            )
            os.makedirs(os.path.dirname(aside), exist_ok=True)
            if os.path.exists(aside):
                shutil.rmtree(aside)
            shutil.move(bad, aside)
            mngr.close()
            mngr = _manager(ckpt_dir, keep)
    mngr.close()
    return None


# Settings a resumed run may change: they do not change what is computed (or, epochs, how long).
RESUME_MAY_CHANGE = (
    "epochs",
    "steps_per_call",
    "eval_batch_size",
    "data_parallel",
    "keep_checkpoints",
)


def _check_resumable(ckpt_dir: str, meta: dict, train_cfg: TrainConfig, dataset: Dataset) -> None:
    """Refuse to resume checkpoints written with other training settings or on another dataset
    split.

    Resuming continues the optimizer state and the epoch count; with another learning rate,
    normalisation, selection rule, ... the run would be neither the old one nor a new one (and its
    best epoch would compare scores of different kinds)."""
    old = TrainConfig.from_dict(meta["train_cfg"]).to_dict()
    new = train_cfg.to_dict()
    changed = [
        f"{k}: {old[k]!r} -> {new[k]!r}"
        for k in new
        if k not in RESUME_MAY_CHANGE and old.get(k) != new[k]
    ]
    if changed:
        raise ValueError(
            f"the checkpoints in {ckpt_dir} were trained with other settings "
            f"({'; '.join(changed)}); "
            "resume with the run's own settings (config.json) or train into another output "
            "directory"
        )
    as_ints = lambda split: {k: [int(i) for i in v] for k, v in split.items()}
    if meta.get("split") is not None and as_ints(meta["split"]) != as_ints(dataset.split):
        raise ValueError(
            f"the checkpoints in {ckpt_dir} were trained on another split of the trajectories "
            f"({meta['split']}, now {dataset.split}); resume on the run's own dataset"
        )


def _write_history(out_dir: str, history: list[dict]) -> None:
    with open(os.path.join(out_dir, "history.json"), "w") as f:
        json.dump(history, f, indent=1)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    ep = [h["epoch"] for h in history]
    for ax, suffix, unit in ((axes[0], "", "normalised"), (axes[1], "_phys", "m$^2$/s$^2$")):
        ax.semilogy(ep, [h["train_mse" + suffix] for h in history], "o-", label="train")
        ax.semilogy(ep, [h["val_mse" + suffix] for h in history], "s-", label="validation")
        ax.set_xlabel("epoch")
        ax.set_ylabel(f"velocity MSE ({unit})")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "history.png"), dpi=110)
    plt.close(fig)


def evaluate(
    model_cfg, params, norm, ds: Dataset, split: str, batch_size: int = 64, _ev=None
) -> dict:
    """Velocity MSE of ``split`` (Eq. 4.1), normalised and in m^2/s^2."""
    idx = ds.indices(split)
    if len(idx) == 0:
        return {"mse": float("nan"), "mse_phys": float("nan"), "count": 0}
    ev = _ev or make_eval(model_cfg)
    nb = math.ceil(len(idx) / batch_size)
    padded = np.full(nb * batch_size, -1, np.int64)
    padded[: len(idx)] = idx
    sse = sse_p = cnt = 0.0
    for b in range(nb):
        bt = _gather(ds, padded[b * batch_size : (b + 1) * batch_size][None], 1)
        bt = jax.tree.map(lambda a: a[0], bt)
        a, p, c = ev(params, norm, bt)
        sse, sse_p, cnt = sse + float(a), sse_p + float(p), cnt + float(c)
    return {"mse": sse / max(cnt, 1), "mse_phys": sse_p / max(cnt, 1), "count": int(cnt)}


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
    if not dataset.split.get("val"):
        sizes = {k: len(v) for k, v in dataset.split.items()}
        raise ValueError(
            f"the dataset's validation split is empty (split sizes {sizes}): no epoch could be "
            f"selected; build the dataset from at least 3 trajectories, or give it validation "
            f"trajectories"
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
    ckpt_dir = os.path.join(out_dir, "checkpoints")
    layout = dataset.layout
    check_fits(model_cfg, layout)
    norm = _normalisation(dataset, train_cfg.normalisation)
    gcfg = dataset.graph_cfg
    num_object = layout.num_object
    dt_s = float(dataset.dt_s)
    k = train_cfg.multi_step
    groups = _devices_for(train_cfg.batch_size, train_cfg.data_parallel)
    mesh = Mesh(np.array(jax.devices()[:groups]), ("data",))
    replicated = NamedSharding(mesh, P())
    per_group = NamedSharding(mesh, P(None, "data"))

    state = _init_state(model_cfg, train_cfg)
    if init_from is not None:
        if (
            dataclasses.replace(init_from.model_cfg, matmul_dtype=model_cfg.matmul_dtype)
            != model_cfg
        ):
            raise ValueError(
                f"init_from is a model {init_from.model_cfg.to_dict()}, not {model_cfg.to_dict()}"
            )
        if init_from.train_cfg.normalisation != train_cfg.normalisation:
            raise ValueError(
                f"init_from was trained with normalisation={init_from.train_cfg.normalisation!r}; "
                f"fine-tune with the same (got {train_cfg.normalisation!r})"
            )
        start = jax.tree.map(jnp.asarray, init_from.params)
        state = {
            "params": start,
            "best_params": start,
            **_init_optimizer(_step_settings(train_cfg), start),
        }
        norm = G.Normalisation(*[jnp.asarray(x) for x in init_from.normalisation])
    history: list[dict] = []
    start_epoch, best_epoch, best_val, best_score = 0, 0, float("inf"), (float("inf"),)
    init_record = (
        None
        if init_from is None
        else {"out_dir": init_from.out_dir, "train_cfg": init_from.train_cfg.to_dict()}
    )

    finished = False
    existing = os.path.isdir(ckpt_dir) and any(n.isdigit() for n in os.listdir(ckpt_dir))
    if existing and not resume:
        raise ValueError(
            f"{out_dir} already holds checkpoints; pass resume=True (--resume) to continue "
            f"them or choose another output directory"
        )
    if existing:
        restored = _restore_latest(ckpt_dir, train_cfg.keep_checkpoints, state, model_cfg)
        if restored is None:
            warnings.warn(
                f"no readable checkpoint in {ckpt_dir}; starting from scratch",
                RuntimeWarning,
                stacklevel=2,
            )
        else:
            step, state, meta = restored
            if models.ModelConfig.from_dict(meta["model_cfg"]) != model_cfg:
                raise ValueError(
                    f"the checkpoints in {ckpt_dir} are of model {meta['model_cfg']}, not "
                    f"{model_cfg.to_dict()}; use another output directory"
                )
            _check_resumable(ckpt_dir, meta, train_cfg, dataset)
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
                    stacklevel=2,
                )
            history = list(meta["history"])
            start_epoch, best_epoch, best_val = step, meta["best_epoch"], meta["best_val"]
            best_score = tuple(meta.get("best_score", (best_val,)))
            norm = G.Normalisation.from_dict(meta["normalisation"])
            norm = G.Normalisation(*[jnp.asarray(x) for x in norm])
            init_record = meta.get("init_from")  # the run's own start, whatever init_from says now
    # built after a restore: the normalisation recorded is the one the parameters were trained with
    meta_base = {
        "model_cfg": model_cfg.to_dict(),
        "train_cfg": train_cfg.to_dict(),
        "graph_cfg": gcfg.to_dict(),
        "normalisation": G.Normalisation(*map(np.asarray, norm)).to_dict(),
        "dt_s": dt_s,
        "num_object": num_object,
        "layout": layout.to_dict(),
        "units": layout.units,
        "sources": dataset.sources,
        # content of each trajectory, so rollout can tell a renamed copy of a training trajectory
        "trajectory_digests": [trajectory_digest(tr) for tr in dataset.trajectories],
        "split": dataset.split,
        "init_from": init_record,
    }
    # Written only once the run is accepted: a refused call must not overwrite the config that
    # load_model reads to restore the existing checkpoints (a wrong template reads them as corrupt).
    if not finished:
        with open(os.path.join(out_dir, "config.json"), "w") as f:
            json.dump(meta_base, f, indent=1)

    train_idx = _window_starts(dataset, dataset.indices("train"), k)
    if train_cfg.max_train_samples is not None and len(train_idx) > train_cfg.max_train_samples:
        sub = np.random.default_rng([train_cfg.seed, 7]).choice(
            len(train_idx), train_cfg.max_train_samples, replace=False
        )
        train_idx = np.sort(train_idx[sub])
    if len(train_idx) == 0:
        raise ValueError(
            "no training samples (is the training split empty, or multi_step longer than a "
            "trajectory?)"
        )
    B = train_cfg.batch_size
    steps_per_epoch = math.ceil(len(train_idx) / B)
    chunk_fn = make_train_chunk(model_cfg, train_cfg, layout, dt_s)
    ev = make_eval(model_cfg)

    params = jax.device_put(state["params"], replicated)
    opt_state = jax.device_put(state["opt_state"], replicated)
    plat_state = state["plateau"]
    best_params = state["best_params"]
    norm_r = jax.device_put(norm, replicated)
    mngr = _manager(ckpt_dir, train_cfg.keep_checkpoints)
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    for epoch in range(start_epoch + 1, train_cfg.epochs + 1):
        t_epoch = time.perf_counter()
        order = train_idx[
            np.random.default_rng([train_cfg.seed, epoch]).permutation(len(train_idx))
        ]
        padded = np.full(steps_per_epoch * B, -1, np.int64)
        padded[: len(order)] = order
        steps = padded.reshape(steps_per_epoch, B)
        losses, phys = [], []
        bar = (
            tqdm(
                total=steps_per_epoch,
                desc=f"epoch {epoch}/{train_cfg.epochs}",
                disable=not progress,
                file=sys.stderr,
                leave=False,
            )
            if tqdm
            else None
        )
        scale = jnp.asarray(plat_state.scale, jnp.float32)
        K = min(train_cfg.steps_per_call, steps_per_epoch)
        for c0 in range(0, steps_per_epoch, K):
            sl = steps[c0 : c0 + K]
            n_real = len(sl)
            if n_real < K:  # pad the last chunk with inactive steps (no recompilation)
                sl = np.concatenate([sl, np.full((K - n_real, B), -1, np.int64)])
            active = np.arange(K) < n_real
            batches = jax.device_put(_gather(dataset, sl, groups, k), per_group)
            params, opt_state, l, lp = chunk_fn(
                params, opt_state, scale, norm_r, batches, active, np.int32(epoch), np.int32(c0)
            )
            losses.append(np.asarray(l)[:n_real])
            phys.append(np.asarray(lp)[:n_real])
            if bar is not None:
                bar.update(n_real)
                bar.set_postfix(mse=f"{float(np.mean(losses[-1])):.3g}")
        if bar is not None:
            bar.close()
        train_mse = float(np.mean(np.concatenate(losses)))
        train_mse_p = float(np.mean(np.concatenate(phys)))
        if not math.isfinite(train_mse):
            raise FloatingPointError(
                f"training loss became non-finite in epoch {epoch}; lower the learning rate"
            )
        val = evaluate(model_cfg, params, norm_r, dataset, "val", train_cfg.eval_batch_size, _ev=ev)
        val_mse = val["mse"] if val["count"] else train_mse
        # plateau: fed the validation loss once per epoch; its scale applies from the next epoch on
        plat_state = _plateau_update(_step_settings(train_cfg), plat_state, np.float32(val_mse))
        extra = {}
        if train_cfg.select_by == "val_horizon":
            extra["val_horizon_frames"] = _validation_horizon(model_cfg, params, norm, dataset)
            score = (-extra["val_horizon_frames"], val_mse)
        else:
            score = (val_mse,)
        if score < best_score:
            best_score, best_val, best_epoch, best_params = score, val_mse, epoch, params
        record = {
            "epoch": epoch,
            "train_mse": train_mse,
            "val_mse": val["mse"],
            "train_mse_phys": train_mse_p,
            "val_mse_phys": val["mse_phys"],
            "lr_scale": float(scale),
            "next_lr_scale": float(plat_state.scale),
            **extra,
            "seconds": round(time.perf_counter() - t_epoch, 2),
        }  # training + validation (1st: + compiling)
        history.append(record)
        meta = dict(
            meta_base,
            history=history,
            best_epoch=best_epoch,
            best_val=best_val,
            best_score=list(best_score),
            epoch=epoch,
        )
        host = jax.tree.map(
            np.asarray,
            {
                "params": params,
                "best_params": best_params,
                "opt_state": opt_state,
                "plateau": plat_state,
            },
        )
        mngr.save(
            epoch,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(host), meta=ocp.args.JsonSave(meta)
            ),
        )
        mngr.wait_until_finished()
        _write_history(out_dir, history)
        if progress:
            print(
                f"epoch {epoch}: train MSE {train_mse:.4g} ({train_mse_p:.3g} m^2/s^2), "
                "validation MSE "
                f"{val['mse']:.4g} ({val['mse_phys']:.3g} m^2/s^2), lr x{float(scale):.3g}",
                file=sys.stderr,
            )
        if on_epoch_end is not None:
            on_epoch_end(record)
    mngr.close()
    to_host = lambda t: jax.tree.map(np.asarray, t)
    return TrainResult(
        to_host(params),
        to_host(best_params),
        best_epoch,
        history,
        G.Normalisation(*[np.asarray(x) for x in norm]),
        model_cfg,
        train_cfg,
        gcfg,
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
    template = _init_state(model_cfg, train_cfg)
    restored = _restore_latest(ckpt_dir, train_cfg.keep_checkpoints, template, model_cfg)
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

"""Training of the relational model (:mod:`deformjax.dynamics.relational`), beyond the thesis.

``training.train`` hands a ``ModelConfig(kind="relational")`` here. What differs from IN /
PropNet's training, and why:

* samples are built inside the jitted step from the dataset's trajectories with finite-difference
  velocities (:func:`relational.noisy_sample`), not read from the dataset's precomputed
  Savitzky-Golay graphs, so every step draws fresh random-walk noise on the positions; its std
  is ``TrainConfig.velocity_noise_mps`` or, given relative to the data
  (``velocity_noise_rel``), that fraction of the training trajectories' velocity rms
  (:func:`noise_std`, saved as ``velocity_noise_std`` in ``config.json``);
* the features and the target are z-scored on the training trajectories
  (:func:`relational.fit_normalisation`) whatever ``TrainConfig.normalisation`` says: the
  normalisation is part of the model;
* the epoch kept is the one whose validation rollouts (a fresh observation every
  ``VAL_PERIOD_FRAMES`` frames, the rollout of :func:`deformjax.dynamics.rollout`) have the
  lowest mean RMSE; ``TrainConfig.select_by`` does not apply. The plateau is fed the single-step
  validation MSE, as in the thesis.

* beyond the thesis' plateau, an optional learning-rate schedule over the whole run
  (``TrainConfig.lr_schedule``: warm-up, then cosine or exponential decay, as GNS trains; see
  ``train_config.lr_multipliers``), handed to the step as a multiplier per step beside the
  plateau's scale;
* optionally a fixed share of contact windows in every epoch (``TrainConfig.contact_fraction``,
  :func:`contact_windows`, ``batches.drawn_windows``): the same number of steps, the contact
  windows drawn more often than once;
* ``TrainConfig.multi_step`` k > 1 trains (the last ``multi_step_epochs`` epochs, or all) on
  k-step unrolls of the model's own predictions (``relational_samples.unrolled_loss``), where
  the thesis' path unrolls its Savitzky-Golay graphs (``objectives``): each step's velocities
  are finite differences of the model's own positions, as in a rollout;
* optionally more samples from a symmetry (``TrainConfig.rotation_augment_deg``,
  ``mirror_augment``): an isotropic material on a horizontal table under gravity moves the same
  when the whole scene is turned about the vertical, or mirrored through a vertical plane, and
  the overhead camera's z axis is the vertical (``deformjax.sim.camera``), so its tracking errors
  turn nearly with the scene (the turn is about its optical axis). The relational model's edges
  carry camera-frame displacements, translation- but not rotation-invariant, so each sample is
  turned by its own draw (:mod:`~deformjax.dynamics.relational_samples`: nodes and
  fingertips, velocity history and target alike) from a key folded from the step's, inside the
  jitted step: no extra steps per epoch, the same seed the same draws, and the noise the
  unaugmented run draws. The per-axis z-score's deviations in the x-y plane are those of the
  augmented samples (``relational_samples.augmented_normalisation``;
  ``TrainConfig.rotation_scale``). Departure: the validation rollouts and every score stay on
  the unturned trajectories.

The rest is shared with ``training``: Adam with the plateau scale, a ``lax.scan`` over a chunk of
steps per call, the resume rules (:func:`~deformjax.dynamics.checkpoints.resume_point`), the
epoch kept (:class:`~deformjax.dynamics.checkpoints.Selection`), and after every epoch the
record, an orbax checkpoint in the layout ``training.load_model`` reads (so ``deformjax rollout``
and the pipeline load a relational run like any other) and the history files
(:class:`~deformjax.dynamics.checkpoints.RunLog`). :func:`train` reads as the loop: check, start,
set up (:func:`_set_up`), then per epoch (:func:`_epoch`) train, validate, select, record, save.

Cost: the compiled step, the validation MSE and the validation rollout are cached per model
configuration (and the step's few training fields, :func:`_step_key`), with the seed, the epoch,
the schedule and the plateau's scale as arguments, so the runs of one process (seeds, schedules,
lengths) compile once; the loss-curve figure is drawn once, after the last epoch
(``history.json`` is written after every one).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from deformjax.dynamics import graph as G
from deformjax.dynamics import models, relational, rollouts, scoring
from deformjax.dynamics import relational_samples as RS
from deformjax.dynamics import training as TR
from deformjax.dynamics.batches import drawn_windows
from deformjax.dynamics.checkpoints import (
    RunLog,
    Selection,
    resume_point,
    select_epoch,
    write_config,
)
from deformjax.dynamics.train_config import adam, lr_multipliers, step_settings
from deformjax.dynamics.train_start import Start, run_meta
from deformjax.dynamics.train_step import TrainState, chunk_length, init_state, plateau_update

VAL_PERIOD_FRAMES = 50  # frames between fresh observations in the validation rollouts


def _stack(dataset, split: str, model_cfg: models.ModelConfig) -> G.Trajectory:
    """The split's trajectories as the model sees them (:func:`relational.model_view`: finite
    differences, its contact radius), stacked [B, T, N, ...]."""
    trajs = [dataset.trajectories[i] for i in dataset.split[split]]
    shapes = {tuple(a.shape for a in tr.arrays().values()) for tr in trajs}
    if len(shapes) != 1:
        raise ValueError(
            f"the relational model trains on trajectories of one shape; the {split} split has "
            f"{len(shapes)} different ones (frames, node slots or edge capacity differ)"
        )
    return relational.model_view(G.stack_trajectories(trajs), model_cfg)


def _step_key(train_cfg: TR.TrainConfig) -> TR.TrainConfig:
    """The training fields the compiled step depends on: :func:`step_settings` without the seed
    and the learning-rate schedule (arguments of the step), so every seed, schedule and length
    of a run shares one compiled function in a process."""
    return dataclasses.replace(
        step_settings(train_cfg),
        seed=0,
        lr_schedule="constant",
        warmup_steps=0,
        final_lr_fraction=TR.TrainConfig.final_lr_fraction,
        contact_rule=TR.TrainConfig.contact_rule,
        rotation_scale=TR.TrainConfig.rotation_scale,
    )


@functools.lru_cache(maxsize=8)
def _make_chunk(model_cfg, train_cfg):
    """Jitted ``chunk(state, scale, norm, trajs, ii, tt, active, seed, epoch, first_step) ->
    (state, losses [K], phys [K])``: K optimizer steps as one ``lax.scan`` (inactive steps change
    nothing), step k's Adam update multiplied by ``scale[k]`` (the plateau's scale times the
    learning-rate schedule); noise keys from (seed, epoch, step), so a resumed run draws the
    same noise. ``train_cfg``: :func:`_step_key`'s fields (cached on them); its ``multi_step``
    k > 1 trains on k-step unrolls (``relational_samples.unrolled_loss``)."""
    opt = adam(train_cfg)
    noise = float(train_cfg.velocity_noise_mps)
    rigid = float(train_cfg.rigid_noise_share)
    k = train_cfg.multi_step
    aug = RS.augmentation(train_cfg)

    def step(carry, xs):
        state, norm, trajs = carry
        ii, tt, key, active, scale = xs

        def loss(p):
            if k > 1:
                mse, mse_p, _ = RS.unrolled_loss(
                    model_cfg, noise, k, p, norm, trajs, ii, tt, key, aug, rigid
                )
            else:
                mse, mse_p, _ = RS.batch_loss(
                    model_cfg, noise, p, norm, trajs, ii, tt, key, aug, rigid
                )
            return mse, mse_p

        (mse, mse_p), grads = jax.value_and_grad(loss, has_aux=True)(state.params)

        def update(state):
            updates, opt_state = opt.update(grads, state.opt_state, state.params)
            updates = jax.tree.map(lambda u: scale * u, updates)
            return state._replace(
                params=optax.apply_updates(state.params, updates), opt_state=opt_state
            )

        state = jax.lax.cond(active, update, lambda s: s, state)
        return (state, norm, trajs), (mse, mse_p)

    @jax.jit
    def chunk(state, scale, norm, trajs, ii, tt, active, seed, epoch, first_step):
        base = jax.random.fold_in(jax.random.key(seed), epoch)
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(first_step + jnp.arange(len(active)))
        (state, *_), (losses, phys) = jax.lax.scan(
            step, (state, norm, trajs), (ii, tt, keys, active, scale)
        )
        return state, losses, phys

    return chunk


@functools.lru_cache(maxsize=8)
def _make_evaluate(model_cfg):
    """Jitted ``evaluate(params, norm, trajs, ii, tt)``: ``relational_samples.batch_loss`` without
    noise."""
    return jax.jit(
        lambda p, n, tr, ii, tt: RS.batch_loss(model_cfg, 0.0, p, n, tr, ii, tt, jax.random.key(0))
    )


def _samples(trajs: G.Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """(trajectory, frame) of every sample: frames 0..T-2 of each stacked trajectory."""
    B, T = trajs.positions.shape[:2]
    ii, tt = np.meshgrid(np.arange(B), np.arange(T - 1), indexing="ij")
    return ii.ravel(), tt.ravel()


def contact_windows(dataset, split: str, model_cfg: models.ModelConfig, rule: str) -> np.ndarray:
    """[n] bool in :func:`_samples`' order: whether the frame window t predicts (t+1) of each of
    the split's trajectories is a contact frame by ``rule`` (``TrainConfig.contact_rule``):
    ``"scoring"``, :func:`scoring.contact_frames` with the dataset's radius (the phases the
    scores use); ``"touching"``, a fingertip within the model's contact radius
    (:func:`relational.model_view`) of a present object node, moving or not."""
    flags = []
    for i in dataset.split[split]:
        traj = dataset.trajectories[i]
        if rule == "touching":
            view = relational.model_view(traj, model_cfg)
            cfg = dataclasses.replace(dataset.graph_cfg, contact_radius=None)
            frames = scoring.contact_frames(view, cfg, moving_mps=math.inf)
        else:
            frames = scoring.contact_frames(traj, dataset.graph_cfg)
        flags.append(frames[1:])
    return np.concatenate(flags)


def _validation(model_cfg, params, norm, trajs, evaluate) -> tuple[dict, float]:
    """Single-step validation MSE (no noise) and the mean RMSE (m) of validation rollouts with a
    fresh observation every ``VAL_PERIOD_FRAMES`` frames."""
    ii, tt = _samples(trajs)
    mse, mse_p, _ = evaluate(params, norm, trajs, jnp.asarray(ii), jnp.asarray(tt))
    T = trajs.positions.shape[1]
    period = min(VAL_PERIOD_FRAMES, T - 1)
    rmse = [  # one trajectory at a time: the compiled rollout is the one rollout() uses later
        rollouts.rollout_trajectory(
            rollouts.ModelVelocity(model_cfg),
            (params, norm),
            jax.tree.map(lambda a, i=i: a[i], trajs),
            period,
        )[1]
        for i in range(trajs.positions.shape[0])
    ]
    return {"mse": float(mse), "mse_phys": float(mse_p)}, float(np.mean(np.asarray(rmse)[:, 1:]))


def noise_std(train_cfg: TR.TrainConfig, train_trajs: G.Trajectory) -> float:
    """The std (units/s) of the random walk's newest slot: ``velocity_noise_mps``, or
    ``velocity_noise_rel`` times :func:`relational.velocity_rms` of the stacked training
    trajectories (:func:`_stack`)."""
    if train_cfg.velocity_noise_rel > 0:
        return train_cfg.velocity_noise_rel * relational.velocity_rms(train_trajs)
    return float(train_cfg.velocity_noise_mps)


def _length(value: float, units: str) -> str:
    """A length for the progress line: mm for metre tracks, px for pixel tracks."""
    return f"{value * 1e3:.3g} mm" if units == "m" else f"{value:.3g} {units}"


def _check(model_cfg: models.ModelConfig, train_cfg: TR.TrainConfig, dataset) -> None:
    if model_cfg.contact_orientation:
        bare = [
            src
            for tr, src in zip(dataset.trajectories, dataset.sources)
            if tr.contact_normals is None
        ]
        if bare:
            raise ValueError(
                f"ModelConfig.contact_orientation needs fingertip orientations, and "
                f"{len(bare)} trajectories have none (first: {bare[0]}); build the dataset "
                f"from track files with 3-D fingertip poses [T, C, 7] (a 2-D pusher has no "
                f"orientation) or train with contact_orientation=False"
            )
    if train_cfg.rotation_augment_deg > 0 and dataset.layout.dim != 3:
        raise ValueError(
            f"TrainConfig.rotation_augment_deg turns the samples about the camera's z axis, "
            f"the vertical of an overhead camera; these tracks have {dataset.layout.dim}-D "
            f"points (a side view: its vertical lies in the image, so no rotation in the "
            f"image keeps gravity); train with rotation_augment_deg=0 (mirror_augment=True "
            f"mirrors x -> -x, valid in a side view too)"
        )
    for split in ("train", "val"):
        if not dataset.split.get(split):
            raise ValueError(
                f"the relational model needs {split} trajectories (the split is empty)"
            )


def train(
    dataset,
    model_cfg: models.ModelConfig,
    train_cfg: TR.TrainConfig,
    out_dir,
    *,
    resume: bool = False,
    progress: bool = True,
    on_epoch_end=None,
) -> TR.TrainResult:
    """Train the relational model on ``dataset``'s training trajectories (see the module
    docstring); same outputs under ``out_dir``, same resume rules
    (:func:`~deformjax.dynamics.checkpoints.resume_point`) and same return value as
    ``training.train``."""
    _check(model_cfg, train_cfg, dataset)
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    TR.check_fits(model_cfg, dataset.layout)
    train_trajs, val_trajs = (_stack(dataset, split, model_cfg) for split in ("train", "val"))
    start = _starting_point(dataset, model_cfg, train_cfg, train_trajs, out_dir, resume)
    noise = noise_std(train_cfg, train_trajs)
    meta = dict(
        run_meta(dataset, model_cfg, train_cfg, start.norm, None),
        selected_by=f"validation rollout RMSE, fresh observation every {VAL_PERIOD_FRAMES}",
        velocity_noise_std=noise,
    )
    if not start.finished:  # a refused or finished call leaves the config load_model reads
        write_config(out_dir, meta)
    loop = _set_up(dataset, model_cfg, train_cfg, train_trajs, val_trajs, start.norm, noise)
    state, selection = start.state, start.selection
    with RunLog(
        out_dir, meta, start.history, train_cfg, progress=progress, on_epoch_end=on_epoch_end
    ) as log:
        for epoch in range(start.epoch + 1, train_cfg.epochs + 1):
            state, selection, record = _epoch(loop, state, selection, epoch)
            log.end_epoch(epoch, state, record, selection, _epoch_line(record, dataset.units))
    return TR.TrainResult.at_end(
        state, selection, log.history, start.norm, model_cfg, train_cfg, dataset.graph_cfg,
        out_dir,
    )  # fmt: skip


def _starting_point(dataset, model_cfg, train_cfg, train_trajs, out_dir, resume) -> Start:
    """A fresh start (the z-score fitted on the training trajectories) or the run's newest
    checkpoint, with its own normalisation and selection."""
    norm = relational.fit_normalisation(train_trajs, model_cfg.target, model_cfg.rest_strain)
    if train_cfg.rotation_scale == "augmented":
        norm = RS.augmented_normalisation(norm, train_trajs.layout, RS.augmentation(train_cfg))
    state = init_state(model_cfg, train_cfg)
    restored = resume_point(out_dir, resume, state._asdict(), model_cfg, train_cfg, dataset)
    if restored is None:  # scores (validation rollout RMSE, validation MSE)
        return Start(state, _on_device(norm), 0, [], Selection(score=(math.inf,) * 2), None, False)
    step, saved, meta = restored
    norm = G.Normalisation.from_dict(meta["normalisation"])
    return Start(
        TrainState(**saved), _on_device(norm), step, list(meta["history"]),
        Selection.from_meta(meta), None, step == train_cfg.epochs,
    )  # fmt: skip


def _on_device(norm) -> G.Normalisation:
    return G.Normalisation(*[jnp.asarray(x) for x in norm])


class _Loop(NamedTuple):
    """What every epoch of a run uses: the stacked trajectories, the normalisation, the training
    windows (trajectory ``ii``, frame ``tt``, whether a contact window), the compiled chunks
    (single steps; k-step unrolls from epoch ``first_unrolled`` on), the compiled validation and
    the learning-rate schedule of the whole run (one multiplier per step)."""

    model_cfg: models.ModelConfig
    train_cfg: TR.TrainConfig
    train_trajs: G.Trajectory
    val_trajs: G.Trajectory
    norm: G.Normalisation
    ii: np.ndarray
    tt: np.ndarray
    is_contact: np.ndarray
    steps: int  # optimizer steps per epoch
    single: Callable
    unrolled: Callable
    first_unrolled: int
    evaluate: Callable
    schedule: np.ndarray


def _set_up(dataset, model_cfg, train_cfg, train_trajs, val_trajs, norm, noise) -> _Loop:
    """The run's :class:`_Loop`; ``noise``: :func:`noise_std`, compiled into the step as
    ``velocity_noise_mps`` (so a relative noise and the same noise in units/s share one
    compile)."""
    ii_all, tt_all = _samples(train_trajs)
    is_contact = (
        contact_windows(dataset, "train", model_cfg, train_cfg.contact_rule)
        if train_cfg.contact_fraction is not None
        else np.zeros(len(ii_all), bool)
    )
    if train_cfg.max_train_samples is not None and len(ii_all) > train_cfg.max_train_samples:
        sub = np.sort(
            np.random.default_rng([train_cfg.seed, 7]).choice(
                len(ii_all), train_cfg.max_train_samples, replace=False
            )
        )
        ii_all, tt_all, is_contact = ii_all[sub], tt_all[sub], is_contact[sub]
    steps = math.ceil(len(ii_all) / train_cfg.batch_size)
    step_key = dataclasses.replace(
        _step_key(train_cfg), velocity_noise_mps=float(noise), velocity_noise_rel=0.0
    )
    single = _make_chunk(model_cfg, dataclasses.replace(step_key, multi_step=1))
    unrolled = _make_chunk(model_cfg, step_key) if train_cfg.multi_step > 1 else single
    first_unrolled = train_cfg.epochs + 1 - (train_cfg.multi_step_epochs or train_cfg.epochs)
    return _Loop(
        model_cfg, train_cfg, train_trajs, val_trajs, norm, ii_all, tt_all, is_contact, steps,
        single, unrolled, first_unrolled, _make_evaluate(model_cfg),
        lr_multipliers(train_cfg, train_cfg.epochs * steps),
    )  # fmt: skip


def _epoch(loop: _Loop, state: TrainState, selection: Selection, epoch: int):
    """One epoch: train, validate (single-step MSE and rollouts), step the plateau, select.
    Returns ``(state, selection, record)``."""
    cfg, steps, t0 = loop.train_cfg, loop.steps, time.perf_counter()
    chunk = loop.unrolled if epoch >= loop.first_unrolled else loop.single
    scale = np.float32(state.plateau.scale)
    state, losses, phys = _train_epoch(loop, chunk, state, epoch, scale)
    train_mse = TR.finite_mean(losses, epoch)
    t1 = time.perf_counter()
    val, val_rmse = _validation(
        loop.model_cfg, state.params, loop.norm, loop.val_trajs, loop.evaluate
    )
    plateau = plateau_update(step_settings(cfg), state.plateau, np.float32(val["mse"]))
    state = state._replace(plateau=plateau)
    score = (val_rmse if math.isfinite(val_rmse) else math.inf, val["mse"])
    state, selection = select_epoch(state, selection, epoch, score, val["mse"])
    units = loop.train_trajs.layout.units
    record = {
        "epoch": epoch,
        "multi_step": cfg.multi_step if chunk is loop.unrolled else 1,
        "train_mse": train_mse,
        "val_mse": val["mse"],
        "train_mse_phys": float(np.mean(phys)),
        "val_mse_phys": val["mse_phys"],
        "lr_scale": float(scale),
        "lr_schedule": [
            float(loop.schedule[(epoch - 1) * steps]),
            float(loop.schedule[epoch * steps - 1]),
        ],
        "next_lr_scale": float(plateau.scale),
        f"val_rollout_rmse_{units}": val_rmse,
        "seconds": round(time.perf_counter() - t0, 2),
        "seconds_steps": round(t1 - t0, 2),  # the first epoch's include the compilation
    }
    return state, selection, record


def _train_epoch(loop: _Loop, chunk, state: TrainState, epoch: int, scale: np.float32):
    """The epoch's optimizer steps over its drawn windows (:func:`batches.drawn_windows`; the
    last batch filled up with repeats), in chunks of ``train_step.chunk_length`` (the last one
    padded with inactive steps). Returns the state and the per-step normalised and physical
    MSEs."""
    cfg, steps = loop.train_cfg, loop.steps
    B, K = cfg.batch_size, chunk_length(steps, cfg.steps_per_call)
    order = drawn_windows(loop.is_contact, cfg.contact_fraction, cfg.seed, epoch)
    pad = steps * B - len(order)
    order = np.concatenate([order, order[:pad]])  # the last batch is filled up with repeats
    ii, tt = loop.ii[order].reshape(steps, B), loop.tt[order].reshape(steps, B)
    losses, phys = [], []
    for c0 in range(0, steps, K):
        n = min(K, steps - c0)
        ii_k, tt_k = (
            np.concatenate([a[c0 : c0 + n], np.zeros((K - n, B), a.dtype)]) for a in (ii, tt)
        )
        at = (epoch - 1) * steps + c0
        lr_k = np.concatenate([loop.schedule[at : at + n], np.zeros(K - n, np.float32)])
        state, l, p = chunk(
            state, scale * lr_k, loop.norm, loop.train_trajs, ii_k, tt_k, np.arange(K) < n,
            np.int32(cfg.seed), np.int32(epoch), np.int32(c0),
        )  # fmt: skip
        losses.append(np.asarray(l)[:n])
        phys.append(np.asarray(p)[:n])
    return state, np.concatenate(losses), np.concatenate(phys)


def _epoch_line(record: dict, units: str) -> str:
    r = record
    return (
        f"epoch {r['epoch']}: train MSE {r['train_mse']:.4g}, validation MSE "
        f"{r['val_mse']:.4g}, validation rollout RMSE "
        f"{_length(r[f'val_rollout_rmse_{units}'], units)}, lr x{r['lr_scale']:.3g}"
    )

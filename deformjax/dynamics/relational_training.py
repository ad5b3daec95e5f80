"""Training of the relational model (:mod:`deformjax.dynamics.relational`), beyond the thesis.

``training.train`` hands a ``ModelConfig(kind="relational")`` here. What differs from IN /
PropNet's training, and why:

* samples are built inside the jitted step from the dataset's trajectories with finite-difference
  velocities (:func:`relational.noisy_sample`), not read from the dataset's precomputed
  Savitzky-Golay graphs, so every step draws fresh random-walk noise on the positions;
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
steps per call, orbax checkpoints after every epoch in the layout ``training.load_model`` reads
(so ``deformjax rollout`` and the pipeline load a relational run like any other), ``resume``.

Cost: the compiled step, the validation MSE and the validation rollout are cached per model
configuration (and the step's few training fields, :func:`_step_key`), with the seed, the epoch,
the schedule and the plateau's scale as arguments, so the runs of one process (seeds, schedules,
lengths) compile once; the loss-curve figure is drawn once, after the last epoch
(``history.json`` is written after every one).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import sys
import time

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
    check_resumable,
    manager,
    restore_latest,
    save_checkpoint,
    write_history,
)
from deformjax.dynamics.train_config import adam, lr_multipliers, step_settings
from deformjax.dynamics.train_step import TrainState, init_state, plateau_update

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
    k = train_cfg.multi_step
    aug = RS.augmentation(train_cfg)

    def step(carry, xs):
        state, norm, trajs = carry
        ii, tt, key, active, scale = xs

        def loss(p):
            if k > 1:
                mse, mse_p, _ = RS.unrolled_loss(
                    model_cfg, noise, k, p, norm, trajs, ii, tt, key, aug
                )
            else:
                mse, mse_p, _ = RS.batch_loss(model_cfg, noise, p, norm, trajs, ii, tt, key, aug)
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
    docstring); same outputs under ``out_dir`` and same return value as ``training.train``."""
    _check(model_cfg, train_cfg, dataset)
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    ckpt_dir = os.path.join(out_dir, "checkpoints")
    TR.check_fits(model_cfg, dataset.layout)
    gcfg = dataset.graph_cfg
    num_object = dataset.layout.num_object
    train_trajs, val_trajs = (_stack(dataset, split, model_cfg) for split in ("train", "val"))
    norm = relational.fit_normalisation(train_trajs, model_cfg.target, model_cfg.rest_strain)
    if train_cfg.rotation_scale == "augmented":
        norm = RS.augmented_normalisation(norm, train_trajs.layout, RS.augmentation(train_cfg))
    state = init_state(model_cfg, train_cfg)
    history, start, best_epoch, best_score = [], 0, 0, (math.inf, math.inf)

    existing = os.path.isdir(ckpt_dir) and any(n.isdigit() for n in os.listdir(ckpt_dir))
    if existing and not resume:
        raise ValueError(
            f"{out_dir} already holds checkpoints; pass resume=True (--resume) to continue "
            f"them or choose another output directory"
        )
    restored = (
        restore_latest(ckpt_dir, train_cfg.keep_checkpoints, state._asdict(), model_cfg)
        if existing
        else None
    )
    if restored is not None:
        start, saved, meta = restored
        check_resumable(ckpt_dir, meta, train_cfg, dataset)
        if train_cfg.lr_schedule != "constant" and meta["train_cfg"]["epochs"] != train_cfg.epochs:
            raise ValueError(
                f"the checkpoints in {ckpt_dir} follow a {train_cfg.lr_schedule} learning-rate "
                f"schedule laid over {meta['train_cfg']['epochs']} epochs; resume with "
                f"epochs={meta['train_cfg']['epochs']} or train into another output directory"
            )
        state = TrainState(**saved)
        history, best_epoch = list(meta["history"]), meta["best_epoch"]
        best_score = tuple(meta["best_score"])
        norm = G.Normalisation.from_dict(meta["normalisation"])
    norm = G.Normalisation(*[jnp.asarray(x) for x in norm])
    meta_base = {
        "model_cfg": model_cfg.to_dict(),
        "train_cfg": train_cfg.to_dict(),
        "graph_cfg": gcfg.to_dict(),
        "normalisation": G.Normalisation(*map(np.asarray, norm)).to_dict(),
        "dt_s": float(dataset.dt_s),
        "num_object": num_object,
        "layout": dataset.layout.to_dict(),
        "units": dataset.units,
        "sources": dataset.sources,
        "split": dataset.split,
        "init_from": None,
        "selected_by": f"validation rollout RMSE, fresh observation every {VAL_PERIOD_FRAMES}",
    }
    with open(os.path.join(out_dir, "config.json"), "w") as f:
        json.dump(meta_base, f, indent=1)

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
    B = train_cfg.batch_size
    steps = math.ceil(len(ii_all) / B)
    K = min(train_cfg.steps_per_call, steps)
    step_key = _step_key(train_cfg)
    single = _make_chunk(model_cfg, dataclasses.replace(step_key, multi_step=1))
    unrolled = _make_chunk(model_cfg, step_key) if train_cfg.multi_step > 1 else single
    first_unrolled = train_cfg.epochs + 1 - (train_cfg.multi_step_epochs or train_cfg.epochs)
    evaluate = _make_evaluate(model_cfg)
    schedule = lr_multipliers(train_cfg, train_cfg.epochs * steps)
    step_cfg = step_settings(train_cfg)
    mngr = manager(ckpt_dir, train_cfg.keep_checkpoints)
    for epoch in range(start + 1, train_cfg.epochs + 1):
        t0 = time.perf_counter()
        chunk = unrolled if epoch >= first_unrolled else single
        order = drawn_windows(is_contact, train_cfg.contact_fraction, train_cfg.seed, epoch)
        pad = steps * B - len(order)
        order = np.concatenate([order, order[:pad]])  # the last batch is filled up with repeats
        ii, tt = ii_all[order].reshape(steps, B), tt_all[order].reshape(steps, B)
        scale = np.float32(state.plateau.scale)
        losses, phys = [], []
        for c0 in range(0, steps, K):
            n = min(K, steps - c0)
            ii_k, tt_k = (
                np.concatenate([a[c0 : c0 + n], np.zeros((K - n, B), a.dtype)]) for a in (ii, tt)
            )
            at = (epoch - 1) * steps + c0
            lr_k = np.concatenate([schedule[at : at + n], np.zeros(K - n, np.float32)])
            state, l, p = chunk(
                state,
                scale * lr_k,
                norm,
                train_trajs,
                ii_k,
                tt_k,
                np.arange(K) < n,
                np.int32(train_cfg.seed),
                np.int32(epoch),
                np.int32(c0),
            )
            losses.append(np.asarray(l)[:n])
            phys.append(np.asarray(p)[:n])
        train_mse = float(np.mean(np.concatenate(losses)))
        if not math.isfinite(train_mse):
            raise FloatingPointError(
                f"training loss became non-finite in epoch {epoch}; lower the learning rate"
            )
        t1 = time.perf_counter()
        val, val_rmse = _validation(model_cfg, state.params, norm, val_trajs, evaluate)
        plateau = plateau_update(step_cfg, state.plateau, np.float32(val["mse"]))
        state = state._replace(plateau=plateau)
        score = (val_rmse if math.isfinite(val_rmse) else math.inf, val["mse"])
        if score < best_score:
            best_score, best_epoch = score, epoch
            state = state._replace(best_params=state.params)
        record = {
            "epoch": epoch,
            "multi_step": train_cfg.multi_step if chunk is unrolled else 1,
            "train_mse": train_mse,
            "val_mse": val["mse"],
            "train_mse_phys": float(np.mean(np.concatenate(phys))),
            "val_mse_phys": val["mse_phys"],
            "lr_scale": float(scale),
            "lr_schedule": [
                float(schedule[(epoch - 1) * steps]),
                float(schedule[epoch * steps - 1]),
            ],
            "next_lr_scale": float(plateau.scale),
            f"val_rollout_rmse_{dataset.units}": val_rmse,
            "seconds": round(time.perf_counter() - t0, 2),
            "seconds_steps": round(t1 - t0, 2),  # the first epoch's include the compilation
        }
        history.append(record)
        meta = dict(
            meta_base,
            history=history,
            best_epoch=best_epoch,
            best_val=best_score[1],
            best_score=list(best_score),
            epoch=epoch,
        )
        save_checkpoint(mngr, epoch, state, meta)
        write_history(out_dir, history, dataset.units, figure=epoch == train_cfg.epochs)
        if progress:
            print(
                f"epoch {epoch}: train MSE {train_mse:.4g}, validation MSE {val['mse']:.4g}, "
                f"validation rollout RMSE {_length(val_rmse, dataset.units)}, "
                f"lr x{float(scale):.3g}",
                file=sys.stderr,
            )
        if on_epoch_end is not None:
            on_epoch_end(record)
    mngr.close()
    params, best_params = jax.tree.map(np.asarray, (state.params, state.best_params))
    return TR.TrainResult(
        params,
        best_params,
        best_epoch,
        history,
        G.Normalisation(*[np.asarray(x) for x in norm]),
        model_cfg,
        train_cfg,
        gcfg,
        out_dir,
    )

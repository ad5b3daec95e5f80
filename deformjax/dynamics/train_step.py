"""The jitted optimizer step: :class:`TrainState` and a chunk of steps as one ``lax.scan``.

One dispatch per chunk of at most ``TrainConfig.steps_per_call`` steps, so batch-1 training is not
dominated by Python; an epoch is cut into chunks of equal length (:func:`chunk_length`), and
inactive steps (the padding of an epoch's last chunk) change nothing, so the last, shorter chunk
reuses the compiled function. The noise keys derive from (seed, epoch, step),
so a resumed run draws the same noise.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from deformjax.dynamics import graph as G
from deformjax.dynamics import models
from deformjax.dynamics.objectives import loss_terms
from deformjax.dynamics.train_config import TrainConfig, adam, plateau, step_settings


def chunk_length(steps: int, steps_per_call: int) -> int:
    """The length K of the jitted chunks an epoch of ``steps`` optimizer steps is cut into: as few
    chunks as ``steps_per_call`` allows, of equal length, so the padding is under one step per
    chunk (108 steps at 64 a call: 2 chunks of 54, not 64 + 44 and 20 padded steps). A padded
    step computes its loss and gradient like any other (only its update is skipped)."""
    calls = -(-steps // steps_per_call)
    return -(-steps // calls)


class TrainState(NamedTuple):
    """What a checkpoint holds: the parameters, the best epoch's parameters, Adam's state and the
    plateau's state (saved as the dict of these four names, the layout every checkpoint has)."""

    params: dict
    best_params: dict
    opt_state: optax.OptState
    plateau: optax.OptState


def init_state(model_cfg: models.ModelConfig, train_cfg: TrainConfig) -> TrainState:
    """Fresh parameters drawn from ``train_cfg.seed`` (best = current) and fresh optimizers."""
    params = models.init_params(model_cfg, jax.random.key(train_cfg.seed))
    return start_state(train_cfg, params)


def start_state(train_cfg: TrainConfig, params) -> TrainState:
    """A state starting from ``params`` (fine-tuning: another run's model) with fresh optimizers."""
    opt = _init_optimizer(step_settings(train_cfg), params)
    return TrainState(params, params, opt["opt_state"], opt["plateau"])


@functools.partial(jax.jit, static_argnums=0)
def _init_optimizer(train_cfg: TrainConfig, params):
    return {"opt_state": adam(train_cfg).init(params), "plateau": plateau(train_cfg).init(params)}


@functools.partial(jax.jit, static_argnums=0)
def plateau_update(train_cfg: TrainConfig, plateau_state, value):
    _, new = plateau(train_cfg).update({"x": jnp.zeros(())}, plateau_state, value=value)
    return new


def make_train_chunk(
    model_cfg: models.ModelConfig, train_cfg: TrainConfig, layout: G.GraphLayout, dt_s: float
):
    return _make_train_chunk(model_cfg, step_settings(train_cfg), layout, float(dt_s))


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

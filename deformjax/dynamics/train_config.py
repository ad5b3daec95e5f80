"""Every training default in one place (thesis Section 4.4), and the optimizers they configure.

* :class:`TrainConfig` -- the thesis' settings (MSE on the next-frame object-node velocity,
  Eq. 4.1; Adam lr 1e-3, betas 0.9/0.9999; reduce-on-plateau factor 0.8, patience 3; 20 epochs;
  batch 1) and the options beyond it (velocity noise, multi-step loss, z-score, selection by
  validation rollouts).
* :func:`adam`, :func:`plateau` -- the optax transformations; :func:`plateau` is
  ``optax.contrib.reduce_on_plateau`` configured to behave like PyTorch's
  ``ReduceLROnPlateau(factor=0.8, patience=3)`` (see its docstring for the off-by-one).
* :func:`step_settings` -- the fields a compiled step depends on, so runs that differ only in
  epochs or checkpoints share one compiled function.
"""

from __future__ import annotations

import dataclasses

import optax
import optax.contrib

from deformjax.dynamics import graph as G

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


def step_settings(train_cfg: TrainConfig) -> TrainConfig:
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

"""Every training default in one place (thesis Section 4.4), and the optimizers they configure.

* :class:`TrainConfig` -- the thesis' settings (MSE on the next-frame object-node velocity,
  Eq. 4.1; Adam lr 1e-3, betas 0.9/0.9999; reduce-on-plateau factor 0.8, patience 3; 20 epochs;
  batch 1) and the options beyond it (velocity noise, multi-step loss, z-score, selection by
  validation rollouts, learning-rate schedules, contact-aware sampling of the training windows,
  rotations and mirror images of the training samples about the vertical).
* :func:`adam`, :func:`plateau` -- the optax transformations; :func:`plateau` is
  ``optax.contrib.reduce_on_plateau`` configured to behave like PyTorch's
  ``ReduceLROnPlateau(factor=0.8, patience=3)`` (see its docstring for the off-by-one).
* :func:`lr_multipliers` -- the learning-rate schedule beyond the thesis (linear warm-up, then
  cosine or exponential decay, as learned particle simulators train), as one multiplier per step.
* :func:`step_settings` -- the fields a compiled step depends on, so runs that differ only in
  epochs or checkpoints share one compiled function.
* :meth:`TrainConfig.refusal` -- which options a model kind does not read (``RELATIONAL_ONLY``:
  IN / PropNet refuse the relational model's options rather than ignore them).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import optax
import optax.contrib

from deformjax.dynamics import graph as G

SELECT_BY = ("val_mse", "val_horizon")
LR_SCHEDULES = ("constant", "cosine", "exponential")
CONTACT_RULES = ("scoring", "touching")
ROTATION_SCALES = ("augmented", "data")
# the fields only the relational model's training reads (TrainConfig.refusal: IN / PropNet refuse
# them at any value but the default)
RELATIONAL_ONLY = (
    "velocity_noise_rel",
    "rigid_noise_share",
    "lr_schedule",
    "warmup_steps",
    "final_lr_fraction",
    "contact_fraction",
    "contact_rule",
    "multi_step_epochs",
    "rotation_augment_deg",
    "mirror_augment",
    "rotation_scale",
)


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
    velocity_noise_rel: beyond the thesis, for the relational model only: the random-walk
      noise of ``velocity_noise_mps`` (the std of its newest slot) given relative to the data,
      as a fraction of the training trajectories' velocity scale
      (:func:`deformjax.dynamics.relational.velocity_rms`: the root mean square of the present
      object nodes' finite-difference velocities, all axes pooled), computed once per run; the
      std it resolves to is saved in the run's ``config.json`` (``velocity_noise_std``). A
      noise fixed in m/s drowns slow trajectories and barely touches fast ones; a relative one
      fits both. 0 (default): off. Set at most one of the two.
    rigid_noise_share: beyond the thesis (and GNS), for the relational model only: the share,
      in [0, 1], of the random walk's variance drawn once per sample for all its object nodes
      (a rigid motion of the whole object) instead of independently per node
      (:func:`deformjax.dynamics.relational.noisy_sample`); each node's noise keeps its std.
      0 (default): GNS's per-node walk. Needs a velocity noise to share.
    lr_schedule: ``"constant"`` (thesis: ``learning_rate`` throughout, scaled by the plateau
      only) or, beyond the thesis and for the relational model only, a schedule laid over the
      whole run (:func:`lr_multipliers`): ``warmup_steps`` of linear warm-up from 0, then
      ``"cosine"`` or ``"exponential"`` decay to ``final_lr_fraction`` times ``learning_rate``
      at the last step. The plateau's scale still multiplies it.
    weight_decay: beyond the thesis, decoupled weight decay (AdamW, Loshchilov & Hutter 2019:
      ``optax.adamw``, the decay scaled by the learning rate as Adam's step is); 0 (the default)
      is the thesis' Adam.
    contact_fraction: beyond the thesis, for the relational model only: the share of each
      epoch's training windows (frame t -> t+1) drawn from the *contact* windows, those whose
      predicted frame t+1 is a contact frame by ``contact_rule``; ``None`` (default): every
      window once per epoch in a random order, as the thesis draws its samples. The epoch keeps
      its number of windows (so its step count and the learning-rate schedule); each group (contact,
      rest) is drawn from a stream of seeded permutations of its windows that runs on from epoch
      to epoch, so every window is drawn once in every pass over its group
      (:func:`deformjax.dynamics.batches.drawn_windows`).
    contact_rule: which windows are contact windows, decided on the training trajectories alone:
      ``"scoring"``, the phases the scores use (:func:`deformjax.dynamics.scoring.
      contact_frames`: a fingertip within the dataset's contact radius of the object or moving);
      ``"touching"``, a fingertip within the model's own contact radius (its contact edges
      active; ``ModelConfig.contact_radius_factor`` times the dataset's), moving or not.
    multi_step_epochs: with ``multi_step`` k > 1 on the relational model, the number of the
      run's last epochs that train on k-step unrolls of the model's own predictions (the epochs
      before them: single steps); ``None``: every epoch.
    rotation_augment_deg: beyond the thesis, for the relational model on 3-D tracks only: each
      training sample is turned about the camera's z axis (the overhead camera's optical axis,
      the world's vertical) by an angle drawn uniformly in ``[-rotation_augment_deg,
      rotation_augment_deg]`` (at most 180), object nodes, fingertips, velocity history and
      target alike (:func:`deformjax.dynamics.relational_samples.augmentation`); 0 (default):
      no rotation.
    mirror_augment: beyond the thesis, for the relational model only: each training sample is
      also mirrored (x -> -x, before the rotation) with probability 1/2.
    rotation_scale: with either augmentation, the per-axis z-score's deviations of the vector
      features and the target: ``"augmented"`` (default), those of the augmented samples (the
      x and y deviations mixed as the rotation mixes the axes,
      :func:`deformjax.dynamics.relational_samples.augmented_normalisation`); ``"data"``,
      those of the training trajectories as they are.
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
    velocity_noise_rel: float = 0.0
    rigid_noise_share: float = 0.0
    multi_step: int = 1
    normalisation: str = "minmax"
    max_train_samples: int | None = None
    data_parallel: int | None = None
    keep_checkpoints: int = 3
    select_by: str = "val_mse"
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    final_lr_fraction: float = 0.01
    weight_decay: float = 0.0
    contact_fraction: float | None = None
    contact_rule: str = "scoring"
    multi_step_epochs: int | None = None
    rotation_augment_deg: float = 0.0
    mirror_augment: bool = False
    rotation_scale: str = "augmented"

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

        if self.velocity_noise_mps < 0 or self.velocity_noise_rel < 0:
            raise ValueError(
                "TrainConfig: velocity_noise_mps and velocity_noise_rel must be >= 0 (got "
                f"{self.velocity_noise_mps}, {self.velocity_noise_rel})"
            )
        if self.velocity_noise_mps > 0 and self.velocity_noise_rel > 0:
            raise ValueError(
                "TrainConfig: velocity_noise_mps (in the data's units per second) and "
                "velocity_noise_rel (a fraction of the training velocities' rms; the flags "
                "--velocity-noise and --velocity-noise-rel) are two ways to give the same noise; "
                f"set one and leave the other 0 (got "
                f"{self.velocity_noise_mps} and {self.velocity_noise_rel})"
            )
        if not 0.0 <= self.rigid_noise_share <= 1.0:
            raise ValueError(
                "TrainConfig.rigid_noise_share (the share of the input noise common to an "
                f"object's nodes) must lie in [0, 1], got {self.rigid_noise_share}"
            )
        if self.rigid_noise_share > 0 and self.velocity_noise_mps == self.velocity_noise_rel == 0:
            raise ValueError(
                f"TrainConfig.rigid_noise_share={self.rigid_noise_share} shares a velocity noise "
                "between the nodes, and there is none; give velocity_noise_mps or "
                "velocity_noise_rel too (or leave rigid_noise_share at 0)"
            )
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(
                f"TrainConfig.lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}"
            )
        if self.weight_decay < 0:
            raise ValueError(f"TrainConfig.weight_decay must be >= 0, got {self.weight_decay}")
        if self.warmup_steps < 0 or not 0.0 < self.final_lr_fraction <= 1.0:
            raise ValueError(
                "TrainConfig: warmup_steps must be >= 0 and final_lr_fraction in (0, 1] (got "
                f"{self.warmup_steps}, {self.final_lr_fraction})"
            )

        if self.contact_fraction is not None and not 0.0 < self.contact_fraction < 1.0:
            raise ValueError(
                "TrainConfig.contact_fraction must be None (every window once) or in (0, 1), got "
                f"{self.contact_fraction}"
            )
        if self.contact_rule not in CONTACT_RULES:
            raise ValueError(
                f"TrainConfig.contact_rule must be one of {CONTACT_RULES}, got "
                f"{self.contact_rule!r}"
            )
        if not 0.0 <= self.rotation_augment_deg <= 180.0:
            raise ValueError(
                "TrainConfig.rotation_augment_deg (the largest rotation about the vertical, "
                f"degrees) must lie in [0, 180], got {self.rotation_augment_deg}"
            )
        if self.rotation_scale not in ROTATION_SCALES:
            raise ValueError(
                f"TrainConfig.rotation_scale must be one of {ROTATION_SCALES}, got "
                f"{self.rotation_scale!r}"
            )
        if self.multi_step_epochs is not None and not (
            self.multi_step > 1 and 1 <= self.multi_step_epochs <= self.epochs
        ):
            raise ValueError(
                "TrainConfig.multi_step_epochs (the last epochs trained on multi-step unrolls) "
                f"needs multi_step > 1 and must lie in 1..epochs (got {self.multi_step_epochs} "
                f"with multi_step={self.multi_step}, epochs={self.epochs})"
            )

    def refusal(self, kind: str) -> str | None:
        """Why a model of ``kind`` (``ModelConfig.kind``) cannot train with these settings, or
        None. The options beyond the thesis that only the relational model's training reads
        (``RELATIONAL_ONLY``) are refused for IN / PropNet rather than ignored."""
        if kind == "relational":
            return None
        if self.velocity_noise_rel != 0:
            return (
                f"velocity_noise_rel={self.velocity_noise_rel} (the noise relative to the "
                "training velocities) is for the relational model; IN / PropNet take their noise "
                "in m/s (velocity_noise_mps)"
            )
        if self.rigid_noise_share != 0:
            return (
                f"rigid_noise_share={self.rigid_noise_share} (the share of the random-walk "
                "noise common to the object's nodes) is for the relational model; IN / PropNet "
                "take Gaussian noise per node (rigid_noise_share=0)"
            )
        if self.lr_schedule != "constant":
            return (
                f"lr_schedule={self.lr_schedule!r} is for the relational model; IN / PropNet "
                "train with the thesis' constant rate and its plateau (lr_schedule='constant')"
            )
        if self.warmup_steps != 0 or self.final_lr_fraction != TrainConfig.final_lr_fraction:
            return (
                f"warmup_steps={self.warmup_steps} and final_lr_fraction="
                f"{self.final_lr_fraction} shape an lr_schedule, which is for the relational "
                "model; IN / PropNet train with the thesis' constant rate and its plateau "
                "(warmup_steps=0, final_lr_fraction=0.01)"
            )
        if self.contact_fraction is not None or self.multi_step_epochs is not None:
            return (
                "contact_fraction and multi_step_epochs are for the relational model; IN / "
                "PropNet draw every sample once per epoch and unroll every epoch when "
                "multi_step > 1"
            )
        if self.rotation_augment_deg > 0 or self.mirror_augment:
            return (
                "rotation_augment_deg and mirror_augment are for the relational model; IN / "
                "PropNet see absolute camera-frame positions and train on the dataset's samples "
                "as they are (rotation_augment_deg=0, mirror_augment=False)"
            )
        if self.contact_rule != "scoring" or self.rotation_scale != "augmented":
            return (
                f"contact_rule={self.contact_rule!r} and rotation_scale={self.rotation_scale!r} "
                "are for the relational model (they qualify contact_fraction and the rotation / "
                "mirror augmentation); IN / PropNet train with the defaults "
                "(contact_rule='scoring', rotation_scale='augmented')"
            )
        return None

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
    """Adam with the thesis' betas; AdamW where ``cfg.weight_decay`` > 0."""
    if cfg.weight_decay > 0:
        return optax.adamw(
            cfg.learning_rate, b1=cfg.adam_b1, b2=cfg.adam_b2, weight_decay=cfg.weight_decay
        )
    return optax.adam(cfg.learning_rate, b1=cfg.adam_b1, b2=cfg.adam_b2)


def lr_multipliers(cfg: TrainConfig, total_steps: int) -> np.ndarray:
    """The learning rate of each of the run's ``total_steps`` optimizer steps over
    ``cfg.learning_rate``, float32 [total_steps] (all 1 for ``"constant"``).

    ``"cosine"``: ``optax.warmup_cosine_decay_schedule`` (linear warm-up from 0 over
    ``warmup_steps``, half a cosine down to ``final_lr_fraction`` at the last step);
    ``"exponential"``: ``optax.warmup_exponential_decay_schedule`` (the same warm-up, then a
    constant rate that reaches ``final_lr_fraction`` at the last step, the shape of GNS's decay,
    Sanchez-Gonzalez et al. 2020). Given as multipliers of Adam's updates (Adam's step is
    proportional to its learning rate), so the compiled step does not depend on the run's length.
    """
    steps = np.arange(total_steps)
    if cfg.lr_schedule == "constant":
        return np.ones(total_steps, np.float32)
    warmup = min(cfg.warmup_steps, max(total_steps - 1, 0))
    decay = max(total_steps - 1 - warmup, 1)
    if cfg.lr_schedule == "cosine":
        schedule = optax.warmup_cosine_decay_schedule(
            0.0, 1.0, warmup, warmup + decay, end_value=cfg.final_lr_fraction
        )
    else:
        schedule = optax.warmup_exponential_decay_schedule(
            0.0, 1.0, warmup, decay, cfg.final_lr_fraction, end_value=cfg.final_lr_fraction
        )
    return np.asarray(schedule(steps), np.float32)


def step_settings(train_cfg: TrainConfig) -> TrainConfig:
    """The fields a compiled step depends on (others reset), so runs that differ only in epochs,
    checkpoints, the draw of their windows, ... share one compiled function."""
    return dataclasses.replace(
        train_cfg,
        epochs=1,
        steps_per_call=1,
        eval_batch_size=1,
        max_train_samples=None,
        data_parallel=None,
        keep_checkpoints=1,
        batch_size=1,
        contact_fraction=None,
        multi_step_epochs=None,
    )

"""Checkpoints of a training run (orbax ``CheckpointManager``) and its history files.

A checkpoint per epoch under ``<out>/checkpoints/<epoch>/`` holds the :class:`~deformjax.dynamics.
train_step.TrainState` (as a dict of its four fields) and, as JSON, the resolved configurations,
normalisation, history and selection state. Unreadable checkpoints are moved aside and the
previous one is used; checkpoints of another model configuration, other training settings or
another split are refused with a message saying what differs.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings

import jax
import numpy as np
import orbax.checkpoint as ocp

from deformjax.dynamics import models
from deformjax.dynamics.data import Dataset
from deformjax.dynamics.train_config import TrainConfig


class _ModelMismatch(ValueError):
    """Checkpoints of another model configuration (not corrupt: never moved aside)."""


def manager(ckpt_dir: str, keep: int) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        os.path.abspath(ckpt_dir),
        options=ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=False
        ),
        item_names=("state", "meta"),
    )


def _free_path(path: str) -> str:
    """``path``, or ``path.1``, ``path.2``, ... if it exists: nothing moved aside is overwritten."""
    candidate, n = path, 0
    while os.path.exists(candidate):
        n += 1
        candidate = f"{path}.{n}"
    return candidate


def restore_latest(
    ckpt_dir: str, keep: int, template, model_cfg: models.ModelConfig | None = None
) -> tuple[int, dict, dict] | None:
    """Newest readable checkpoint (epoch, state, meta); unreadable ones are moved to
    ``<out>/corrupt_checkpoints/<epoch>`` (``<epoch>.1``, ... when an earlier one was moved there)
    with a warning naming them, and the previous one is used.

    With ``model_cfg`` the checkpoint's own config (its JSON meta, read first) must match it, else
    ``ValueError``: a template of another model would fail to restore and wrongly mark good
    checkpoints as corrupt."""
    mngr = manager(ckpt_dir, keep)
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
        except (OSError, ValueError, LookupError) as err:
            # what orbax and tensorstore raise for a damaged directory: a missing file
            # (FileNotFoundError), an unparsable one (JSONDecodeError, ValueError), a missing
            # item (KeyError); anything else is a bug and propagates, leaving the checkpoint
            bad = os.path.join(ckpt_dir, str(step))
            aside = _free_path(
                os.path.join(
                    os.path.dirname(os.path.abspath(ckpt_dir)), "corrupt_checkpoints", str(step)
                )
            )
            warnings.warn(
                f"checkpoint of epoch {step} at {bad} is unreadable ({type(err).__name__}: "
                f"{str(err)[:200]}); moved it to {aside} and falling back to the previous "
                "checkpoint",
                RuntimeWarning,
                stacklevel=2,
            )
            os.makedirs(os.path.dirname(aside), exist_ok=True)
            shutil.move(bad, aside)
            mngr.close()
            mngr = manager(ckpt_dir, keep)
    mngr.close()
    return None


def save_checkpoint(mngr: ocp.CheckpointManager, epoch: int, state, meta: dict) -> None:
    """Write epoch ``epoch``'s state (a :class:`TrainState`) and meta, synchronously."""
    host = jax.tree.map(np.asarray, state._asdict())
    mngr.save(
        epoch,
        args=ocp.args.Composite(state=ocp.args.StandardSave(host), meta=ocp.args.JsonSave(meta)),
    )
    mngr.wait_until_finished()


# Settings a resumed run may change: they do not change what is computed (or, epochs, how long).
RESUME_MAY_CHANGE = (
    "epochs",
    "steps_per_call",
    "eval_batch_size",
    "data_parallel",
    "keep_checkpoints",
)


def check_resumable(ckpt_dir: str, meta: dict, train_cfg: TrainConfig, dataset: Dataset) -> None:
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


def write_history(
    out_dir: str, history: list[dict], units: str = "m", *, figure: bool = True
) -> None:
    """``history.json`` (the records as they are) and, with ``figure``, ``history.png``: the
    project's loss-curve figure (:func:`deformjax.pipeline.figures.plot_loss_curves`) with two
    panels, the normalised velocity MSE the model is trained on and the MSE in ``units``^2/s^2
    (drawing it costs more than a small model's epoch, so a loop may draw it once at the end)."""
    with open(os.path.join(out_dir, "history.json"), "w") as f:
        json.dump(history, f, indent=1)
    if not figure:
        return
    from deformjax.pipeline.figures import plot_loss_curves  # matplotlib only when drawing

    series = lambda key: [np.nan if h[key] is None else h[key] for h in history]
    panels = {"normalised": "", f"physical ({units})": "_phys"}
    plot_loss_curves(
        os.path.join(out_dir, "history.png"),
        {
            name: {"train": series("train_mse" + sfx), "val": series("val_mse" + sfx)}
            for name, sfx in panels.items()
        },
        panels="model",
        title="Training and validation velocity MSE per epoch",
        ylabel={
            "normalised": "velocity MSE (normalised)",
            f"physical ({units})": f"velocity MSE ({units}$^2$/s$^2$)",
        },
    )

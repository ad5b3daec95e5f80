"""What a training run writes and reads back: orbax checkpoints, its history files, the epoch kept.

A checkpoint per epoch under ``<out>/checkpoints/<epoch>/`` holds the :class:`~deformjax.dynamics.
train_step.TrainState` (as a dict of its four fields) and, as JSON, the resolved configurations,
normalisation, history and selection state. A damaged checkpoint is refused by a reader
(:func:`load_model`), which never moves or changes a run's files, with a message naming it and
what to do; a run continued in its own folder (:func:`resume_point`) sets it aside, says so,
and continues from the previous one. Checkpoints of another model configuration are refused
with a message saying what differs, and so is a run continued with other training settings or
on other data (:func:`check_resumable`: the one check of a resumed run's settings and data,
also made by ``deformjax train --resume`` on a run's ``config.json`` before its first
checkpoint).

Shared by both training loops (``training`` for IN / PropNet, ``relational_training``):
:func:`resume_point` (where a run starts: fresh or its newest checkpoint, and what is refused),
:class:`Selection` and :func:`select_epoch` (the epoch kept), :class:`RunLog` (after every
epoch: the record, the checkpoint, the history files, the progress line, the callback); and
:func:`load_model`, which restores a run of either.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import shutil
import sys
import threading
import warnings
from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp

from deformjax.dynamics import graph as G
from deformjax.dynamics import models
from deformjax.dynamics.data import Dataset
from deformjax.dynamics.train_config import TrainConfig
from deformjax.dynamics.train_step import init_state


class _ModelMismatch(ValueError):
    """Checkpoints of another model configuration (not damaged: never set aside)."""


class DamagedCheckpoint(ValueError):
    """A checkpoint that cannot be read (a file missing, cut short or garbled); the message names
    its folder and what to do. Raised by readers, which never move or change a run's files."""


def manager(ckpt_dir: str, keep: int, *, read_only: bool = False) -> ocp.CheckpointManager:
    """The run's orbax manager; ``read_only`` for a reader (creates, deletes and saves nothing)."""
    return ocp.CheckpointManager(
        os.path.abspath(ckpt_dir),
        options=ocp.CheckpointManagerOptions(
            max_to_keep=keep,
            create=not read_only,
            read_only=read_only,
            enable_async_checkpointing=False,
        ),
        item_names=("state", "meta"),
    )


def _free_path(path: str) -> str:
    """``path``, or ``path.1``, ``path.2``, ... if it exists: nothing set aside is overwritten."""
    candidate, n = path, 0
    while os.path.exists(candidate):
        n += 1
        candidate = f"{path}.{n}"
    return candidate


def _damage(err: BaseException) -> BaseException | None:
    """The error that says a checkpoint's files are damaged, or None for any other (a bug, which
    propagates). Damage is what orbax and tensorstore raise for a missing file
    (FileNotFoundError), an unparsable one (JSONDecodeError, ValueError), a missing item
    (KeyError), or a cut-short array, which orbax wraps in a bare ``Exception`` whose cause is
    tensorstore's ValueError."""
    if isinstance(err, (OSError, ValueError, LookupError)):
        return err
    if type(err) is Exception and isinstance(err.__cause__, (OSError, ValueError)):
        return err.__cause__
    return None


_QUIET = {"depth": 0, "level": logging.NOTSET}
_QUIET_LOCK = threading.Lock()


@contextlib.contextmanager
def _orbax_quiet():
    """Orbax logs each unparsable metadata file at ERROR level (with its bytes) before raising;
    the caller's one message names the checkpoint instead. Counted, so that readers in threads
    side by side restore absl's level once, when the last of them ends."""
    absl = logging.getLogger("absl")
    with _QUIET_LOCK:
        if _QUIET["depth"] == 0:
            _QUIET["level"] = absl.level
            absl.setLevel(logging.CRITICAL)
        _QUIET["depth"] += 1
    try:
        yield
    finally:
        with _QUIET_LOCK:
            _QUIET["depth"] -= 1
            if _QUIET["depth"] == 0:
                absl.setLevel(_QUIET["level"])


def restore_latest(
    ckpt_dir: str,
    keep: int,
    template,
    model_cfg: models.ModelConfig | None = None,
    *,
    set_aside: bool = False,
) -> tuple[int, dict, dict] | None:
    """The newest checkpoint (epoch, state, meta); None where ``ckpt_dir`` holds none.

    A damaged newest checkpoint is refused (:class:`DamagedCheckpoint`, naming its folder and
    what to do) and nothing is moved: a reader never changes a run's files. Only the run's own
    writer, a training run continuing in ``ckpt_dir``, passes ``set_aside``: a damaged checkpoint
    is then moved to ``<out>/corrupt_checkpoints/<epoch>`` (``<epoch>.1``, ... when an earlier
    one was moved there) with a ``RuntimeWarning`` naming both folders, and the previous one is
    used (the run trains the lost epochs again).

    With ``model_cfg`` the checkpoint's own config (its JSON meta, read first) must match it, else
    ``ValueError``: a template of another model would fail to restore and wrongly mark good
    checkpoints as damaged."""
    with _orbax_quiet():
        return _restore_newest(ckpt_dir, keep, template, model_cfg, set_aside)


def _restore_newest(ckpt_dir, keep, template, model_cfg, set_aside):
    """:func:`restore_latest`'s loop, newest checkpoint first."""
    mngr = manager(ckpt_dir, keep, read_only=not set_aside)
    steps = sorted(mngr.all_steps(), reverse=True)
    try:
        for i, step in enumerate(steps):
            try:
                return step, *_restore(mngr, step, template, model_cfg, ckpt_dir)
            except _ModelMismatch:
                raise
            except Exception as err:
                cause = _damage(err)
                if cause is None:
                    raise
                bad = os.path.join(ckpt_dir, str(step))
                why = _reason(cause)
                if not set_aside:
                    raise DamagedCheckpoint(
                        _damaged_message(ckpt_dir, step, why, steps[i + 1 :])
                    ) from None
                out = os.path.dirname(os.path.normpath(ckpt_dir)) or "."
                aside = _free_path(os.path.join(out, "corrupt_checkpoints", str(step)))
                goes_on = (
                    f"trying the previous checkpoint (epoch {steps[i + 1]})"
                    if i + 1 < len(steps)
                    else "no earlier checkpoint is left"
                )
                warnings.warn(
                    f"the checkpoint of epoch {step} at {bad} is damaged ({why}); set it aside as "
                    f"{aside} (delete it when you no longer need it); {goes_on}",
                    RuntimeWarning,
                    stacklevel=3,
                )
                mngr.close()
                os.makedirs(os.path.dirname(aside), exist_ok=True)
                shutil.move(bad, aside)
                mngr = manager(ckpt_dir, keep)
        return None
    finally:
        mngr.close()


def _reason(err: BaseException, limit: int = 300) -> str:
    """``"Type: first line of the message"``, cut at ``limit`` characters (tensorstore's run on
    for pages)."""
    text = (str(err).splitlines() or [""])[0]
    return f"{type(err).__name__}: {text[:limit] + '...' if len(text) > limit else text}"


_CHECKPOINT_FILES = ("meta/metadata", "state/_METADATA", "state/manifest.ocdbt")
"""The files of every checkpoint :func:`save_checkpoint` writes (orbax's layout: the meta's JSON,
the state's tree metadata and its OCDBT manifest)."""


def _restore(mngr, step: int, template, model_cfg, ckpt_dir: str) -> tuple[dict, dict]:
    """Checkpoint ``step``'s (state, meta), its meta's model configuration checked first.

    The files every checkpoint holds are looked for first: orbax, missing one of them, fails in
    its reader threads, which print their own tracebacks."""
    for name in _CHECKPOINT_FILES:
        path = os.path.join(ckpt_dir, str(step), name)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path} is missing")
    meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    if not isinstance(meta, dict):
        raise ValueError(f"its meta is a JSON {type(meta).__name__}, not an object")
    stored = models.ModelConfig.from_dict(meta["model_cfg"])
    if model_cfg is not None and stored != model_cfg:
        raise _ModelMismatch(
            f"the checkpoints in {ckpt_dir} are of model {meta['model_cfg']}, not "
            f"{model_cfg.to_dict()}; use the same model settings or another output directory"
        )
    r = mngr.restore(
        step,
        args=ocp.args.Composite(
            state=ocp.args.StandardRestore(template), meta=ocp.args.JsonRestore()
        ),
    )
    jax.tree.map(lambda a: np.asarray(a).sum(), r["state"])  # force a full read
    return r["state"], r["meta"]


def _damaged_message(ckpt_dir: str, step: int, why: str, older: list[int]) -> str:
    """A reader's refusal of the damaged checkpoint ``step``: what is wrong and what to do."""
    bad = os.path.join(ckpt_dir, str(step))
    out = os.path.dirname(os.path.normpath(ckpt_dir)) or "."
    previous = (
        f"delete that folder to use the previous checkpoint (epoch {older[0]}), or "
        if older
        else ""
    )
    return (
        f"the checkpoint of epoch {step} at {bad} is damaged ({why}); nothing was moved or "
        f"changed. To go on: {previous}continue the run with `deformjax train DATASET -o {out} "
        "--resume`, which sets the damaged checkpoint aside and trains again from the newest "
        "readable one (or retrain into another output folder)"
    )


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


class ResumeRefused(ValueError):
    """A run asked to continue with other settings or on other data than its own: the caller's
    choice to change, never a damaged file (the command line reports it as a usage error)."""


def check_resumable(
    out_dir: str,
    meta: dict,
    train_cfg: TrainConfig,
    dataset: Dataset,
    *,
    dataset_name: str | None = None,
) -> None:
    """Refuse to continue the run in ``out_dir`` with other training settings or on other data
    than its ``meta`` records (a checkpoint's meta, or before the first checkpoint the run's
    ``config.json``, which holds the same keys): ``ResumeRefused`` names each difference, the
    run's value and what to do.

    Compared, each where the run records it (runs written before a key was recorded lack it):
    the training settings but :data:`RESUME_MAY_CHANGE`; the split; the trajectories by content
    (``data.trajectory_digest``, in order); the graph settings the dataset was built with
    (contact radius, Savitzky-Golay window and order, history: the same tracks with other
    contact edges or velocities). ``dataset_name`` names the dataset in the messages (e.g. its
    file).

    Resuming continues the optimizer state and the epoch count; with another learning rate,
    normalisation, selection rule, ... the run would be neither the old one nor a new one (and its
    best epoch would compare scores of different kinds)."""
    run, name = f"the run in {out_dir}", dataset_name or "the dataset"
    own_data = "resume on the run's own dataset or train into another output directory"
    own = TrainConfig.from_dict(meta["train_cfg"]).to_dict()
    changed = _differences(own, train_cfg.to_dict(), may_change=RESUME_MAY_CHANGE)
    if changed:
        raise ResumeRefused(
            f"{run} was trained with other settings ({'; '.join(changed)}); resume with the "
            "run's own settings (config.json) or train into another output directory"
        )
    as_ints = lambda split: {k: [int(i) for i in v] for k, v in split.items()}
    if meta.get("split") is not None and as_ints(meta["split"]) != as_ints(dataset.split):
        raise ResumeRefused(
            f"{run} was trained on another split of the trajectories (the run's "
            f"{as_ints(meta['split'])}, {name}'s {as_ints(dataset.split)}); {own_data}"
        )
    saved = meta.get("trajectory_digests")
    if saved is not None:
        from deformjax.dynamics.data import trajectory_digest

        now = [trajectory_digest(tr) for tr in dataset.trajectories]
        differ = [i for i, (a, b) in enumerate(zip(saved, now, strict=False)) if a != b]
        if len(saved) != len(now) or differ:
            which = (
                f"trajectories {differ} differ in content from {name}'s"
                if differ
                else f"the run's {len(saved)} trajectories, {name} holds {len(now)}"
            )
            raise ResumeRefused(f"{run} was trained on other trajectories ({which}); {own_data}")
    if meta.get("graph_cfg") is not None:
        from deformjax.dynamics.layout import GraphConfig

        old = GraphConfig.from_dict(meta["graph_cfg"]).to_dict()
        changed = _differences(old, dataset.graph_cfg.to_dict())
        if changed:
            flags = " ".join(
                # a setting the run left to the track files (None) has no value to give
                f"--{k.replace('_', '-')} {old[k]}"
                if old.get(k) is not None
                else f"no --{k.replace('_', '-')} (the track files' own)"
                for k, v in dataset.graph_cfg.to_dict().items()
                if old.get(k) != v
            )
            raise ResumeRefused(
                f"{run} was trained on a dataset built with other graph settings than those of "
                f"{name} ({'; '.join(changed)}); resume on the run's own dataset (`deformjax "
                f"build-dataset` with the run's {flags}) or train into another output directory"
            )


def _differences(own: dict, now: dict, may_change: tuple[str, ...] = ()) -> list[str]:
    """``"key: the run's <own>, now <now>"`` for each key of ``now`` but ``may_change`` whose value
    differs from the run's ``own``."""
    return [
        f"{k}: the run's {own.get(k)!r}, now {v!r}"
        for k, v in now.items()
        if k not in may_change and own.get(k) != v
    ]


# matplotlib's text layout is not thread-safe (its mathtext parser is shared): trainings side by
# side in threads (deformjax.pipeline.train.train_models) draw their figures one at a time
_DRAWING = threading.Lock()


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
    with _DRAWING:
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


def write_config(out_dir: str, meta: dict) -> None:
    """``config.json``: the run's resolved settings (what :func:`load_model
    <deformjax.dynamics.training.load_model>` reads to restore its checkpoints)."""
    with open(os.path.join(out_dir, "config.json"), "w") as f:
        json.dump(meta, f, indent=1)


def resume_point(
    out_dir: str, resume: bool, template: dict, model_cfg, train_cfg: TrainConfig, dataset
) -> tuple[int, dict, dict] | None:
    """The newest readable checkpoint a run continues from, ``(epoch, state, meta)``, or None for
    a fresh start (no checkpoints; or none readable, which a ``RuntimeWarning`` says).

    Refused: checkpoints without ``resume`` (they would be overwritten), of another model
    configuration (:func:`restore_latest`), other training settings, split, trajectories or
    graph settings (:func:`check_resumable`), a learning-rate schedule laid over another number
    of epochs, and fewer epochs than the run has trained (a run cannot be shortened). A run that
    has trained all its epochs resumes to nothing, with a ``RuntimeWarning``."""
    ckpt_dir = os.path.join(out_dir, "checkpoints")
    existing = os.path.isdir(ckpt_dir) and any(n.isdigit() for n in os.listdir(ckpt_dir))
    if existing and not resume:
        raise ValueError(
            f"{out_dir} already holds checkpoints; pass resume=True (--resume) to continue "
            f"them or choose another output directory"
        )
    if not existing:
        return None
    restored = restore_latest(
        ckpt_dir, train_cfg.keep_checkpoints, template, model_cfg, set_aside=True
    )
    if restored is None:
        warnings.warn(
            f"no readable checkpoint in {ckpt_dir}; starting from scratch",
            RuntimeWarning,
            stacklevel=4,
        )
        return None
    step, _, meta = restored
    check_resumable(out_dir, meta, train_cfg, dataset)
    if train_cfg.lr_schedule != "constant" and meta["train_cfg"]["epochs"] != train_cfg.epochs:
        raise ValueError(
            f"the checkpoints in {ckpt_dir} follow a {train_cfg.lr_schedule} learning-rate "
            f"schedule laid over {meta['train_cfg']['epochs']} epochs; resume with "
            f"epochs={meta['train_cfg']['epochs']} or train into another output directory"
        )
    if step > train_cfg.epochs:
        raise ValueError(
            f"the run in {out_dir} has trained {step} epochs; epochs={train_cfg.epochs} "
            f"would train none (a run cannot be shortened): resume with more than {step} "
            f"epochs to extend it, or train into another output directory"
        )
    if step == train_cfg.epochs:
        warnings.warn(
            f"the run in {out_dir} has trained all its {step} epochs; nothing to do "
            f"(resume with more epochs to extend it)",
            RuntimeWarning,
            stacklevel=4,
        )
    return restored


class Selection(NamedTuple):
    """The epoch kept so far: its number, its validation MSE and its score, a tuple compared in
    order, lower is better (IN / PropNet: ``(val_mse,)``, or ``(-horizon, val_mse)`` with
    ``select_by="val_horizon"``; the relational model: ``(val_rollout_rmse, val_mse)``).
    Saved in every checkpoint's meta as ``best_epoch``, ``best_val``, ``best_score``."""

    epoch: int = 0
    val_mse: float = float("inf")
    score: tuple = (float("inf"),)

    @classmethod
    def from_meta(cls, meta: dict) -> Selection:
        best_val = meta["best_val"]
        return cls(meta["best_epoch"], best_val, tuple(meta.get("best_score", (best_val,))))

    def to_meta(self) -> dict:
        return {"best_epoch": self.epoch, "best_val": self.val_mse, "best_score": list(self.score)}


def select_epoch(state, selection: Selection, epoch: int, score: tuple, val_mse: float):
    """``(state, selection)`` after epoch ``epoch``: with a lower score than the selection's it
    becomes the selection and its parameters the state's ``best_params``."""
    if score < selection.score:
        return state._replace(best_params=state.params), Selection(epoch, val_mse, score)
    return state, selection


class RunLog:
    """A run's record from epoch to epoch: after every epoch, :meth:`end_epoch` appends its record
    to the history, writes the checkpoint (the state; the run's ``meta``, history, selection and
    epoch as JSON) and ``history.json`` (``history.png`` after the run's last epoch, drawing it
    costs more than a small model's epoch), prints the progress line and calls
    ``on_epoch_end(record)``. A context manager: leaving it closes the checkpoint manager."""

    def __init__(
        self,
        out_dir: str,
        meta: dict,
        history: list[dict],
        train_cfg: TrainConfig,
        *,
        progress: bool,
        on_epoch_end: Callable[[dict], None] | None,
    ):
        self.out_dir, self.meta, self.history = out_dir, meta, list(history)
        self.last_epoch, self.progress, self.on_epoch_end = (
            train_cfg.epochs, progress, on_epoch_end,
        )  # fmt: skip
        self.mngr = manager(os.path.join(out_dir, "checkpoints"), train_cfg.keep_checkpoints)

    def end_epoch(self, epoch: int, state, record: dict, selection: Selection, line: str):
        self.history.append(record)
        meta = dict(self.meta, history=self.history, **selection.to_meta(), epoch=epoch)
        save_checkpoint(self.mngr, epoch, state, meta)
        write_history(
            self.out_dir, self.history, self.meta["units"], figure=epoch == self.last_epoch
        )
        if self.progress:
            print(line, file=sys.stderr)
        if self.on_epoch_end is not None:
            self.on_epoch_end(record)

    def close(self) -> None:
        self.mngr.close()

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, kind, error, tb) -> None:
        """Close the manager on an error or Ctrl-C too (it waits for a save in progress, so the
        run's newest complete checkpoint is on disk); while an error propagates, a failing close
        is logged and the error, not the close's, reaches the caller."""
        if kind is None:
            self.close()
            return
        try:
            self.close()
        except Exception as close_error:  # noqa: BLE001 - the propagating error matters more
            print(f"note: closing the checkpoint manager failed: {close_error}", file=sys.stderr)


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


def read_run_config(path: str) -> tuple[dict | None, str | None]:
    """``(meta, None)`` for a run's ``config.json`` at ``path`` (a JSON object with its
    ``model_cfg`` and ``train_cfg``), else ``(None, why)``: missing or unreadable, not JSON, or
    not a run's settings."""
    try:
        with open(path) as f:
            meta = json.load(f)
    except (OSError, UnicodeDecodeError, ValueError) as err:
        if isinstance(err, OSError):
            return None, err.strerror or str(err)
        return None, f"not readable JSON: {err}"
    if isinstance(meta, dict) and {"model_cfg", "train_cfg"} <= meta.keys():
        return meta, None
    return None, "not the settings of a `deformjax train` run (no model_cfg and train_cfg)"


def load_model(out_dir: str | os.PathLike, which: str = "best") -> TrainedModel:
    """The model of the newest readable checkpoint under ``out_dir`` (written by
    :func:`~deformjax.dynamics.training.train`).

    which: ``"best"`` (lowest validation MSE so far, the thesis' model selection) or ``"last"``.
    """
    out_dir = os.fspath(out_dir)
    ckpt_dir = os.path.join(out_dir, "checkpoints")
    if not os.path.exists(out_dir):
        raise FileNotFoundError(
            f"model folder {out_dir} does not exist; give the output folder of `deformjax train`"
        )
    if not os.path.isdir(ckpt_dir):
        raise FileNotFoundError(
            f"{out_dir} has no checkpoints/ directory; train a model with `deformjax train`"
        )
    if which not in ("best", "last"):
        raise ValueError(f"which must be 'best' or 'last', got {which!r}")
    config = os.path.join(out_dir, "config.json")
    meta0, why = read_run_config(config)
    if meta0 is None:
        raise ValueError(
            f"{config} is not a readable run config ({why}); it is written by `deformjax "
            f"train`: retrain, or copy it back from where the run was trained"
        )
    model_cfg = models.ModelConfig.from_dict(meta0["model_cfg"])
    train_cfg = TrainConfig.from_dict(meta0["train_cfg"])
    template = init_state(model_cfg, train_cfg)._asdict()
    restored = restore_latest(ckpt_dir, train_cfg.keep_checkpoints, template, model_cfg)
    if restored is None:
        raise ValueError(
            f"{ckpt_dir} holds no checkpoint; continue the run with `deformjax train DATASET -o "
            f"{out_dir} --resume`, or retrain into another output folder"
        )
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

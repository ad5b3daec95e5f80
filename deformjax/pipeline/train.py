"""Stage ``train``: one dynamics model (IN, PropNet or the relational simulator) on one object's
graph dataset.

:func:`train` runs ``deformjax.dynamics.training.train`` (Adam, reduce-on-plateau, orbax
checkpoints every epoch) into ``OUT/stages/train/<object>/<model>/<key>/model/``; an interrupted
training continues from its last checkpoint on the next run. :func:`train_models` trains several
side by side, ``Context.jobs`` at a time. :func:`model_config` and :func:`train_config` turn the
preset into the dynamics package's configurations.

Side by side: the trainings run in threads of one process (XLA releases the GIL while it
computes, and the threads share the process's compiled programs); each reads only its dataset
and seed, so its result is the one it has alone, and only its ``train_seconds`` (the wall time
of a training that shared the cores) differ. On 2 cores the quick preset's three trainings take
about three quarters of their time one after another: a training keeps about 1.6 cores busy,
and one compiling (one core) leaves the other to the rest.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from pathlib import Path

import numpy as np

from deformjax.pipeline.context import Context, require
from deformjax.pipeline.dataset import load_dataset
from deformjax.pipeline.stages import StageResult, code_hash

TRAIN_VERSION = 1


def model_config(ctx: Context, model: str):
    models = require("deformjax.dynamics.models", "train", "dynamics")
    make = (
        models.ModelConfig.thesis if ctx.preset.model_size == "thesis" else models.ModelConfig.small
    )
    if model == "relational" and ctx.preset.model_size == "thesis":
        make = lambda _, **kw: models.ModelConfig.relational(**kw)  # noqa: E731 (beyond the thesis)
    return make(model, **ctx.preset.model_fields(model))


def train_config(ctx: Context, model: str | None = None):
    """The preset's ``TrainConfig`` for ``model`` (its ``train_by_model`` fields included)."""
    tr = require("deformjax.dynamics.training", "train", "dynamics")
    return tr.TrainConfig(**ctx.preset.train_fields(model))


def _validate_model(path: Path) -> None:
    with open(path / "model" / "history.json") as f:
        history = json.load(f)
    if not history or not all(np.isfinite(h["train_mse_phys"]) for h in history):
        raise ValueError("training history is empty or non-finite")


def train(
    ctx: Context,
    ds_result: StageResult,
    obj: str,
    model: str,
    on_epoch_end: Callable[[dict], None] | None = None,
) -> StageResult:
    """Train ``model`` ("in", "propnet" or "relational") on ``obj``'s dataset
    (``deformjax.dynamics.training``: Adam, reduce-on-plateau, orbax checkpoints every epoch) with
    the preset's settings for that model (:meth:`Preset.train_fields`). Resumable: an interrupted
    training continues from its last checkpoint on the next run. ``on_epoch_end``: called with
    each epoch's record, instead of the training's own progress bar and epoch lines, and a
    resumed run's notes are left to the caller's ``warnings`` (:func:`train_models`: a warnings
    filter is not per thread)."""
    mcfg, tcfg = model_config(ctx, model), train_config(ctx, model)
    settings = {
        "version": TRAIN_VERSION,
        "model": mcfg.to_dict(),
        "train": tcfg.to_dict(),
        "code": code_hash(
            "deformjax.dynamics.training",
            "deformjax.dynamics.models",
            train,
            model_config,
            train_config,
            load_dataset,
        ),
    }

    def build(out: Path):
        tr = require("deformjax.dynamics.training", "train", "dynamics")
        models = require("deformjax.dynamics.models", "train", "dynamics")
        ds = load_dataset(ds_result)
        work = out / "model"
        resume = (work / "checkpoints").is_dir()
        t0 = time.perf_counter()
        if on_epoch_end is not None:
            res = tr.train(
                ds, mcfg, tcfg, out_dir=work, resume=resume, progress=False,
                on_epoch_end=on_epoch_end,
            )  # fmt: skip
        else:
            with _notes_logged(ctx, f"train/{obj}/{model}"):
                res = tr.train(ds, mcfg, tcfg, out_dir=work, resume=resume, progress=ctx.progress)
        hist = res.history
        idx = ds.indices("val")
        v = ds.targets[idx][ds.target_mask[idx]]
        return {
            "train_seconds": time.perf_counter() - t0,
            "resumed": resume,
            "val_velocity_rms_mps": float(np.sqrt(np.mean(v.astype(np.float64) ** 2)))
            if v.size
            else None,
            "params": int(models.num_params(res.params)),
            "best_epoch": int(res.best_epoch),
            "train_mse": [h["train_mse_phys"] for h in hist],
            "val_mse": [h["val_mse_phys"] for h in hist],
            "train_mse_normalised": [h["train_mse"] for h in hist],
            "val_mse_normalised": [h["val_mse"] for h in hist],
            "lr_scale": [h["lr_scale"] for h in hist],
        }

    return ctx.runner.run(
        f"train/{obj}/{model}",
        settings,
        build,
        inputs=[ds_result],
        validate=_validate_model,
        resumable=True,
    )


@contextlib.contextmanager
def _notes_logged(ctx: Context, what: str):
    """Within it, a training's notes (``RuntimeWarning``: a damaged checkpoint set aside on
    resume) become ``[stage] <what>: note: ...`` log lines; other warnings are shown as usual."""
    caught: list = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            yield
    finally:  # said on a failure too, with the caller's filters back
        for w in caught:
            if issubclass(w.category, RuntimeWarning):
                ctx.log(f"[stage] {what}: note: {w.message}")
            else:
                warnings.showwarning(w.message, w.category, w.filename, w.lineno)


def train_models(ctx: Context, items: Sequence[tuple[str, str, StageResult]]) -> list[StageResult]:
    """:func:`train` of every ``(object, model, dataset)`` of ``items``, ``ctx.jobs`` at a time
    side by side (module docstring), the most epochs first, one progress bar over all their
    epochs; the results in the order of ``items``. On a failure or Ctrl-C no queued training
    starts and the running ones stop after their next epoch's checkpoint (resumable, as a
    training interrupted one after another); the first failure in ``items`` order is raised
    once every training has ended, the others are logged."""
    jobs = min(ctx.jobs, len(items))
    if jobs <= 1:
        return [train(ctx, ds, obj, model) for obj, model, ds in items]
    epochs = [train_config(ctx, model).epochs for _, model, _ in items]
    bar = _SharedBar(ctx, sum(epochs), f"train ({jobs} at a time)")
    seen = [0] * len(items)
    stop = threading.Event()  # set on Ctrl-C or a failure: the others end at their next epoch

    def one(i: int) -> StageResult:
        obj, model, ds = items[i]

        def epoch_done(record: dict) -> None:
            seen[i] += 1
            bar.update(1, f"{obj}/{model} {_epoch_summary(record, epochs[i])}")
            if stop.is_set():  # the epoch's checkpoint is written: the next run resumes here
                raise KeyboardInterrupt

        result = train(ctx, ds, obj, model, on_epoch_end=epoch_done)
        bar.skip(epochs[i] - seen[i])  # a cached or resumed training's epochs not run
        return result

    pool = ThreadPoolExecutor(jobs)
    try:
        with _notes_logged(ctx, "train"):
            # the longest budgets first (the quick preset's relational 30 epochs beside IN's and
            # PropNet's 6 one after the other), so the last to finish is not a long one alone
            order = sorted(range(len(items)), key=lambda i: -epochs[i])
            futures = {i: pool.submit(one, i) for i in order}
            wait(futures.values(), return_when=FIRST_EXCEPTION)
            if any(_failure(f) is not None for f in futures.values()):
                stop.set()
                pool.shutdown(wait=True, cancel_futures=True)  # every training has ended now
                # the errors, less the stops the first one caused, in the order of items
                errors = [_failure(futures[i]) for i in range(len(items))]
                errors = [e for e in errors if not isinstance(e, (type(None), KeyboardInterrupt))]
                for err in errors[1:]:  # the first is raised; the others are said
                    ctx.log(f"[stage] train: also failed: {err}")
                raise errors[0]
            return [futures[i].result() for i in range(len(items))]
    except BaseException:  # Ctrl-C in the main thread: no queued training starts
        stop.set()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        pool.shutdown(wait=True)
        bar.close()


def _failure(future) -> BaseException | None:
    """The error a finished training raised (``None`` while it runs, once it succeeded, or if it
    was cancelled before it started)."""
    if not future.done() or future.cancelled():
        return None
    return future.exception()


def _epoch_summary(record: dict, epochs: int) -> str:
    """``epoch e/E: train MSE ..., validation MSE ...`` (normalised, as the training's own epoch
    lines) and the validation rollouts' RMSE where the model has them (the relational model)."""
    text = (
        f"epoch {record['epoch']}/{epochs}: train MSE {record['train_mse']:.4g}, "
        f"validation MSE {record['val_mse']:.4g}"
    )
    rollout = next((k for k in record if k.startswith("val_rollout_rmse_")), None)
    if rollout is not None and record[rollout] is not None:
        units = rollout.removeprefix("val_rollout_rmse_")
        value = record[rollout] * (1e3 if units == "m" else 1.0)
        text += f", validation rollout RMSE {value:.3g} {'mm' if units == 'm' else units}"
    return text


class _SharedBar:
    """One tqdm bar that threads update, opened at the first epoch run (trainings all cached
    show none); ``skip`` counts epochs that will not run (cached or already trained)."""

    def __init__(self, ctx: Context, total: int, desc: str):
        self.ctx, self.total, self.desc = ctx, total, desc
        self._bar, self._skipped, self._lock = None, 0, threading.Lock()

    def update(self, n: int, line: str | None = None) -> None:
        """Count ``n`` epochs run; ``line``, if given, is printed above the bar."""
        if not self.ctx.progress:
            return
        with self._lock:
            if self._bar is None:
                from tqdm import tqdm

                self._bar = tqdm(
                    total=self.total, initial=self._skipped, desc=self.desc, unit="epoch"
                )
            if line is not None:
                self._bar.write(line)
            self._bar.update(n)

    def skip(self, n: int) -> None:
        with self._lock:
            if self._bar is None:
                self._skipped += max(0, n)
                return
        self.update(max(0, n))

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()

"""Stage ``train``: one dynamics model (IN, PropNet or the relational simulator) on one object's
graph dataset.

:func:`train` runs ``deformjax.dynamics.training.train`` (Adam, reduce-on-plateau, orbax
checkpoints every epoch) into ``OUT/stages/train/<object>/<model>/<key>/model/``; an interrupted
training continues from its last checkpoint on the next run. :func:`model_config` and
:func:`train_config` turn the preset into the dynamics package's configurations.
"""

from __future__ import annotations

import json
import time
import warnings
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


def train(ctx: Context, ds_result: StageResult, obj: str, model: str) -> StageResult:
    """Train ``model`` ("in", "propnet" or "relational") on ``obj``'s dataset
    (``deformjax.dynamics.training``: Adam, reduce-on-plateau, orbax checkpoints every epoch) with
    the preset's settings for that model (:meth:`Preset.train_fields`). Resumable: an interrupted
    training continues from its last checkpoint on the next run."""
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
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            res = tr.train(ds, mcfg, tcfg, out_dir=work, resume=resume, progress=ctx.progress)
        for w in caught:  # a resumed run's notes (a damaged checkpoint set aside) as log lines
            if issubclass(w.category, RuntimeWarning):
                ctx.log(f"[stage] train/{obj}/{model}: note: {w.message}")
            else:
                warnings.showwarning(w.message, w.category, w.filename, w.lineno)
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

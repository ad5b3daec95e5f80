"""Train an Interaction Network or PropNet on a graph dataset (thesis Section 4.4).

Defaults are the thesis' settings: Adam (lr 1e-3, betas 0.9/0.9999), reduce-on-plateau (factor 0.8,
patience 3) on the validation loss, 20 epochs, batch size 1, and the 491,003-parameter model. A
checkpoint is written after every epoch; `--resume` continues after an interruption, losing at most
the epoch in progress, with the run's own settings (flags given must agree with them, except
`--epochs`, which may extend the run but never shorten it). The dataset needs validation
trajectories (they select the best epoch). The per-epoch train/validation MSE goes to history.json
and history.png.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings

from deformjax.commands._safety import (
    UsageError,
    int_at_least,
    nonnegative_float,
    positive_float,
)

# The training flags and the TrainConfig fields they set. A flag left out takes, with --resume,
# the run's own value (its config.json), else TrainConfig's default (the thesis'); so resuming
# needs only the dataset, -o and --resume. (The help texts spell the defaults out so that --help
# does not import JAX.)
_FIELDS = {
    "epochs": "epochs",
    "batch_size": "batch_size",
    "lr": "learning_rate",
    "seed": "seed",
    "max_train_samples": "max_train_samples",
    "velocity_noise": "velocity_noise_mps",
    "multi_step": "multi_step",
    "normalisation": "normalisation",
    "select_by": "select_by",
    "lr_schedule": "lr_schedule",
    "warmup_steps": "warmup_steps",
    "final_lr_fraction": "final_lr_fraction",
    "weight_decay": "weight_decay",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="dataset file from `deformjax build-dataset`")
    parser.add_argument(
        "-o", "--output", required=True, help="output folder (checkpoints, history)"
    )
    parser.add_argument(
        "--model",
        choices=("propnet", "in", "relational"),
        default=None,
        help="default propnet; relational: the relative-geometry learned simulator (beyond the "
        "thesis: translation-invariant edges, finite-difference velocities, z-score, random-walk "
        "noise from --velocity-noise, the epoch kept by validation rollouts)",
    )
    parser.add_argument(
        "--target",
        choices=("velocity", "acceleration"),
        default=None,
        help="relational model: predict v(t+1) (default) or v(t+1) - v(t)",
    )
    parser.add_argument(
        "--message-steps",
        type=int,
        default=None,
        help="relational model: message-passing steps (default 5)",
    )
    parser.add_argument(
        "--small", action="store_true", help="a small model of the same layout (quick runs)"
    )
    parser.add_argument(
        "--matmul-dtype",
        choices=("float32", "bfloat16"),
        default=None,
        help="operands of the model's matrix products (default float32; beyond the thesis: "
        "bfloat16 is faster on CPUs with AMX/AVX512-BF16 and on GPUs; accumulation stays "
        "float32)",
    )
    parser.add_argument("--epochs", type=int_at_least(1, "epochs"), default=None, help="default 20")
    parser.add_argument(
        "--batch-size", type=int_at_least(1, "graphs per step"), default=None, help="default 1"
    )
    parser.add_argument(
        "--lr",
        type=positive_float("Adam's learning rate"),
        default=None,
        help="Adam's learning rate (default 1e-3)",
    )
    parser.add_argument("--seed", type=int, default=None, help="default 0")
    parser.add_argument(
        "--lr-schedule",
        choices=("constant", "cosine", "exponential"),
        default=None,
        help="relational model: learning rate over the whole run (default constant, the "
        "thesis'; cosine / exponential: --warmup-steps of linear warm-up, then a decay to "
        "--final-lr-fraction of --lr at the last step, as learned particle simulators train)",
    )
    parser.add_argument(
        "--warmup-steps",
        type=int_at_least(0, "warm-up steps"),
        default=None,
        help="steps of linear warm-up from 0 before a --lr-schedule decay (default 0)",
    )
    parser.add_argument(
        "--final-lr-fraction",
        type=positive_float("fraction of --lr"),
        default=None,
        help="the learning rate at the last step of a --lr-schedule decay, as a fraction of --lr "
        "(default 0.01; at most 1)",
    )
    parser.add_argument(
        "--weight-decay",
        type=nonnegative_float("weight decay"),
        default=None,
        help="decoupled weight decay (AdamW; default 0, plain Adam; beyond the thesis)",
    )
    parser.add_argument(
        "--max-train-samples",
        type=int_at_least(1, "training samples"),
        default=None,
        help="train on a random subset",
    )
    parser.add_argument(
        "--velocity-noise",
        type=nonnegative_float("m/s"),
        default=None,
        help="std (m/s) of noise on the input velocity history (default 0; beyond the thesis)",
    )
    parser.add_argument(
        "--multi-step",
        type=int_at_least(1, "frames"),
        default=None,
        help="frames unrolled in the loss (default 1; beyond the thesis)",
    )
    parser.add_argument(
        "--normalisation",
        choices=("minmax", "standard"),
        default=None,
        help="feature/label scaling: min-max to [0, 1] (thesis, default) or the z-score (beyond "
        "the thesis; the tracker's rare velocity jumps make min-max squeeze the typical "
        "velocities into a few hundredths of the range)",
    )
    parser.add_argument(
        "--select-by",
        choices=("val_mse", "val_horizon"),
        default=None,
        help="which epoch is kept as the best: lowest single-step validation MSE (thesis, "
        "default) or longest free-running 1 mm horizon on the validation trajectories "
        "(beyond the thesis; one rollout per validation trajectory per epoch)",
    )
    parser.add_argument(
        "--init-from",
        default=None,
        metavar="RUN",
        help="start from the best parameters (and the normalisation) of another `deformjax "
        "train` output of the same model, with a fresh optimizer (fine-tuning, e.g. a few "
        "--multi-step epochs after single-step training)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue from the newest checkpoint in OUTPUT; settings not given are the run's own",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _settings(args: argparse.Namespace, TrainConfig) -> tuple[str, str, dict, dict | None]:
    """Model kind, matmul dtype and TrainConfig fields: the flags given, else (with --resume) the
    run's own, else the defaults; and the run's saved model configuration when resuming one."""
    saved_model, saved_train = None, {}
    config = os.path.join(args.output, "config.json")
    if args.resume and os.path.exists(config):
        with open(config) as f:
            meta = json.load(f)
        saved_model, saved_train = meta["model_cfg"], meta["train_cfg"]

    def pick(given, saved, default):
        return given if given is not None else (saved if saved is not None else default)

    kind = pick(args.model, saved_model and saved_model["kind"], "propnet")
    dtype = pick(args.matmul_dtype, saved_model and saved_model["matmul_dtype"], "float32")
    default = TrainConfig()
    fields = {
        f: pick(getattr(args, flag), saved_train.get(f), getattr(default, f))
        for flag, f in _FIELDS.items()
    }
    return kind, dtype, fields, saved_model


def _check_paths(args) -> None:
    """The output must be a folder (new or a run's) and not the dataset; before any work."""
    out = os.path.abspath(args.output)
    if os.path.exists(out) and not os.path.isdir(out):
        raise UsageError(
            f"-o {args.output!r} is an existing file; -o names the run's output folder"
        )
    if os.path.exists(args.dataset) and os.path.isdir(out):
        if os.path.samefile(out, args.dataset):
            raise UsageError(f"-o {args.output!r} is the dataset; choose an output folder")
    if args.init_from and os.path.abspath(args.init_from) == out:
        raise UsageError(
            f"--init-from {args.init_from!r} is the output folder; fine-tune into another one"
        )


def _new_model(args: argparse.Namespace, kind: str, dtype: str, layout, ModelConfig):
    """The ModelConfig of a new run: the thesis' sizes (or --small); the relational model's own
    defaults with --target / --message-steps; inputs and outputs sized for the dataset's graphs
    (``layout``: 2D + HD + 2 features, D-dimensional velocities)."""
    given = {"target": args.target, "propagation_steps": args.message_steps}
    given = {k: v for k, v in given.items() if v is not None}
    if kind != "relational":
        if given:
            raise ValueError("--target and --message-steps are options of --model relational")
        make = ModelConfig.small if args.small else ModelConfig.thesis
        return make(kind, matmul_dtype=dtype).fitted_to(layout)
    if args.small:
        return ModelConfig.small(kind, matmul_dtype=dtype, **given).fitted_to(layout)
    return ModelConfig.relational(matmul_dtype=dtype, **given).fitted_to(layout)


def main(args: argparse.Namespace) -> int:
    from deformjax.dynamics import ModelConfig, TrainConfig, load_dataset, load_model, train

    try:
        _check_paths(args)
        ds = load_dataset(args.dataset)
        kind, dtype, fields, saved_model = _settings(args, TrainConfig)
        if (
            saved_model is not None and not args.small
        ):  # the run's own sizes; kind/dtype as resolved
            model_cfg = ModelConfig.from_dict({**saved_model, "kind": kind, "matmul_dtype": dtype})
        else:
            model_cfg = _new_model(args, kind, dtype, ds.layout, ModelConfig)
        cfg = TrainConfig(**fields)
        init = load_model(args.init_from, "best") if args.init_from else None
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            result = train(
                ds,
                model_cfg,
                cfg,
                args.output,
                resume=args.resume,
                progress=not args.no_progress,
                init_from=init,
            )
        for w in caught:
            if issubclass(w.category, RuntimeWarning):
                print(f"train: note: {w.message}", file=sys.stderr)
            else:
                warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    except UsageError as err:
        print(f"train: {err}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, FloatingPointError) as err:
        print(f"train: {err}", file=sys.stderr)
        return 1
    # the *_phys MSEs are in (units/s)^2 of the dataset: m for metre tracks, px for pixel tracks
    summary = {"best_epoch": result.best_epoch, "units": ds.units, "history": result.history}
    print(json.dumps(summary, indent=1))
    return 0

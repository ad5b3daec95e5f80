"""Train an Interaction Network or PropNet on a graph dataset (thesis Section 4.4).

Defaults are the thesis' settings: Adam (lr 1e-3, betas 0.9/0.9999), reduce-on-plateau (factor 0.8,
patience 3) on the validation loss, 20 epochs, batch size 1, and the 491,003-parameter model. A
checkpoint is written after every epoch; `--resume` continues after an interruption, losing at most
the epoch in progress, with the run's own settings (flags given must agree with them, except
`--epochs`, which may extend the run). The per-epoch train/validation MSE goes to history.json and
history.png.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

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
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="dataset file from `deformjax build-dataset`")
    parser.add_argument(
        "-o", "--output", required=True, help="output folder (checkpoints, history)"
    )
    parser.add_argument("--model", choices=("propnet", "in"), default=None, help="default propnet")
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
    parser.add_argument("--epochs", type=int, default=None, help="default 20")
    parser.add_argument("--batch-size", type=int, default=None, help="default 1")
    parser.add_argument(
        "--lr", type=float, default=None, help="Adam's learning rate (default 1e-3)"
    )
    parser.add_argument("--seed", type=int, default=None, help="default 0")
    parser.add_argument(
        "--max-train-samples", type=int, default=None, help="train on a random subset"
    )
    parser.add_argument(
        "--velocity-noise",
        type=float,
        default=None,
        help="std (m/s) of noise on the input velocity history (default 0; beyond the thesis)",
    )
    parser.add_argument(
        "--multi-step",
        type=int,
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
    pick = lambda given, saved, default: (
        given if given is not None else (saved if saved is not None else default)
    )
    kind = pick(args.model, saved_model and saved_model["kind"], "propnet")
    dtype = pick(args.matmul_dtype, saved_model and saved_model["matmul_dtype"], "float32")
    default = TrainConfig()
    fields = {
        f: pick(getattr(args, flag), saved_train.get(f), getattr(default, f))
        for flag, f in _FIELDS.items()
    }
    return kind, dtype, fields, saved_model


def main(args: argparse.Namespace) -> int:
    from deformjax.dynamics import ModelConfig, TrainConfig, load_dataset, load_model, train

    try:
        ds = load_dataset(args.dataset)
        kind, dtype, fields, saved_model = _settings(args, TrainConfig)
        if (
            saved_model is not None and not args.small
        ):  # the run's own sizes; kind/dtype as resolved
            model_cfg = ModelConfig.from_dict({**saved_model, "kind": kind, "matmul_dtype": dtype})
        else:
            make = ModelConfig.small if args.small else ModelConfig.thesis
            model_cfg = make(kind, node_features=ds.graph_cfg.num_features, matmul_dtype=dtype)
        cfg = TrainConfig(**fields)
        init = load_model(args.init_from, "best") if args.init_from else None
        result = train(
            ds,
            model_cfg,
            cfg,
            args.output,
            resume=args.resume,
            progress=not args.no_progress,
            init_from=init,
        )
    except (ValueError, FileNotFoundError) as err:
        print(f"train: {err}", file=sys.stderr)
        return 1
    print(json.dumps({"best_epoch": result.best_epoch, "history": result.history}, indent=1))
    return 0

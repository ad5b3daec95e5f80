"""Train an Interaction Network or PropNet on a graph dataset (thesis Section 4.4).

Defaults are the thesis' settings: Adam (lr 1e-3, betas 0.9/0.9999), reduce-on-plateau (factor 0.8,
patience 3) on the validation loss, 20 epochs, batch size 1, and the 491,003-parameter model. A
checkpoint is written after every epoch; `--resume` continues after an interruption, losing at most
the epoch in progress, with the run's own settings (flags given must agree with them, except
`--epochs`, which may extend the run). The per-epoch train/validation MSE goes to history.json and history.png.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


# The training settings and their defaults (the thesis'); with --resume a flag left out takes the
# run's own value (its config.json) instead, so resuming needs only the dataset, -o and --resume.
DEFAULTS = {"model": "propnet", "matmul_dtype": "float32", "epochs": 20, "batch_size": 1, "lr": 1e-3, "seed": 0,
            "max_train_samples": None, "velocity_noise": 0.0, "multi_step": 1, "normalisation": "minmax",
            "select_by": "val_mse"}
_SAVED = {"epochs": "epochs", "batch_size": "batch_size", "lr": "learning_rate", "seed": "seed",
          "max_train_samples": "max_train_samples", "velocity_noise": "velocity_noise_mps",
          "multi_step": "multi_step", "normalisation": "normalisation", "select_by": "select_by"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="dataset file from `deformjax build-dataset`")
    parser.add_argument("-o", "--output", required=True, help="output folder (checkpoints, history)")
    parser.add_argument("--model", choices=("propnet", "in"), default=None, help="default propnet")
    parser.add_argument("--small", action="store_true", help="a small model of the same layout (quick runs)")
    parser.add_argument("--matmul-dtype", choices=("float32", "bfloat16"), default=None,
                        help="operands of the model's matrix products (default float32; beyond the thesis: "
                             "bfloat16 is faster on CPUs with AMX/AVX512-BF16 and on GPUs; accumulation stays "
                             "float32)")
    parser.add_argument("--epochs", type=int, default=None, help="default 20")
    parser.add_argument("--batch-size", type=int, default=None, help="default 1")
    parser.add_argument("--lr", type=float, default=None, help="Adam's learning rate (default 1e-3)")
    parser.add_argument("--seed", type=int, default=None, help="default 0")
    parser.add_argument("--max-train-samples", type=int, default=None, help="train on a random subset")
    parser.add_argument("--velocity-noise", type=float, default=None,
                        help="std (m/s) of noise on the input velocity history (default 0; beyond the thesis)")
    parser.add_argument("--multi-step", type=int, default=None,
                        help="frames unrolled in the loss (default 1; beyond the thesis)")
    parser.add_argument("--normalisation", choices=("minmax", "standard"), default=None,
                        help="feature/label scaling: min-max to [0, 1] (thesis, default) or the z-score (beyond "
                             "the thesis; the tracker's rare velocity jumps make min-max squeeze the typical "
                             "velocities into a few hundredths of the range)")
    parser.add_argument("--select-by", choices=("val_mse", "val_horizon"), default=None,
                        help="which epoch is kept as the best: lowest single-step validation MSE (thesis, "
                             "default) or longest free-running 1 mm horizon on the validation trajectories "
                             "(beyond the thesis; one rollout per validation trajectory per epoch)")
    parser.add_argument("--init-from", default=None, metavar="RUN",
                        help="start from the best parameters (and the normalisation) of another `deformjax "
                             "train` output of the same model, with a fresh optimizer (fine-tuning, e.g. a few "
                             "--multi-step epochs after single-step training)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the newest checkpoint in OUTPUT; settings not given are the run's own")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _settings(args: argparse.Namespace) -> tuple[dict, dict | None]:
    """The training settings: the flags given, else (with --resume) the run's own, else the defaults.
    Also the run's saved model configuration, when resuming one."""
    saved_model, saved_train = None, {}
    config = os.path.join(args.output, "config.json")
    if args.resume and os.path.exists(config):
        with open(config) as f:
            meta = json.load(f)
        saved_model, saved_train = meta["model_cfg"], meta["train_cfg"]
    out = {}
    for k, default in DEFAULTS.items():
        given = getattr(args, k)
        if given is not None:
            out[k] = given
        elif saved_model is not None and k in ("model", "matmul_dtype"):
            out[k] = saved_model["kind" if k == "model" else "matmul_dtype"]
        elif k in _SAVED and _SAVED[k] in saved_train:
            out[k] = saved_train[_SAVED[k]]
        else:
            out[k] = default
    return out, saved_model


def main(args: argparse.Namespace) -> int:
    from deformjax.dynamics import ModelConfig, TrainConfig, load_dataset, load_model, train

    try:
        ds = load_dataset(args.dataset)
        a, saved_model = _settings(args)
        if saved_model is not None and not args.small:   # the run's own sizes; kind/dtype as resolved
            model_cfg = ModelConfig.from_dict({**saved_model, "kind": a["model"], "matmul_dtype": a["matmul_dtype"]})
        else:
            make = ModelConfig.small if args.small else ModelConfig.thesis
            model_cfg = make(a["model"], node_features=ds.graph_cfg.num_features, matmul_dtype=a["matmul_dtype"])
        cfg = TrainConfig(epochs=a["epochs"], batch_size=a["batch_size"], learning_rate=a["lr"], seed=a["seed"],
                          max_train_samples=a["max_train_samples"], velocity_noise_mps=a["velocity_noise"],
                          multi_step=a["multi_step"], normalisation=a["normalisation"], select_by=a["select_by"])
        init = load_model(args.init_from, "best") if args.init_from else None
        result = train(ds, model_cfg, cfg, args.output, resume=args.resume, progress=not args.no_progress,
                       init_from=init)
    except (ValueError, FileNotFoundError) as err:
        print(f"train: {err}", file=sys.stderr)
        return 1
    print(json.dumps({"best_epoch": result.best_epoch, "history": result.history}, indent=1))
    return 0

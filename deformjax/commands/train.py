"""Train an Interaction Network or PropNet on a graph dataset (thesis Section 4.4).

Defaults are the thesis' settings: Adam (lr 1e-3, betas 0.9/0.9999), reduce-on-plateau (factor 0.8,
patience 3) on the validation loss, 20 epochs, batch size 1, and the 491,003-parameter model. A
checkpoint is written after every epoch; `--resume` continues after an interruption, losing at most
the epoch in progress. The per-epoch train/validation MSE goes to history.json and history.png.
"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="dataset file from `deformjax build-dataset`")
    parser.add_argument("-o", "--output", required=True, help="output folder (checkpoints, history)")
    parser.add_argument("--model", choices=("propnet", "in"), default="propnet")
    parser.add_argument("--small", action="store_true", help="a small model of the same layout (quick runs)")
    parser.add_argument("--matmul-dtype", choices=("float32", "bfloat16"), default="float32",
                        help="operands of the model's matrix products (beyond the thesis: bfloat16 is faster "
                             "on CPUs with AMX/AVX512-BF16 and on GPUs; accumulation stays float32)")
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-train-samples", type=int, default=None, help="train on a random subset")
    parser.add_argument("--velocity-noise", type=float, default=0.0,
                        help="std (m/s) of noise on the input velocity history (beyond the thesis)")
    parser.add_argument("--multi-step", type=int, default=1, help="frames unrolled in the loss (beyond the thesis)")
    parser.add_argument("--normalisation", choices=("minmax", "standard"), default="minmax",
                        help="feature/label scaling: min-max to [0, 1] (thesis) or the z-score (beyond the "
                             "thesis; the tracker's rare velocity jumps make min-max squeeze the typical "
                             "velocities into a few hundredths of the range)")
    parser.add_argument("--select-by", choices=("val_mse", "val_horizon"), default="val_mse",
                        help="which epoch is kept as the best: lowest single-step validation MSE (thesis) or "
                             "longest free-running 1 mm horizon on the validation trajectories (beyond the "
                             "thesis; one rollout per validation trajectory per epoch)")
    parser.add_argument("--init-from", default=None, metavar="RUN",
                        help="start from the best parameters (and the normalisation) of another `deformjax "
                             "train` output of the same model, with a fresh optimizer (fine-tuning, e.g. a few "
                             "--multi-step epochs after single-step training)")
    parser.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in OUTPUT")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    from deformjax.dynamics import ModelConfig, TrainConfig, load_dataset, load_model, train

    try:
        ds = load_dataset(args.dataset)
        make = ModelConfig.small if args.small else ModelConfig.thesis
        model_cfg = make(args.model, node_features=ds.graph_cfg.num_features, matmul_dtype=args.matmul_dtype)
        cfg = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, learning_rate=args.lr, seed=args.seed,
                          max_train_samples=args.max_train_samples, velocity_noise_mps=args.velocity_noise,
                          multi_step=args.multi_step, normalisation=args.normalisation,
                          select_by=args.select_by)
        init = load_model(args.init_from, "best") if args.init_from else None
        result = train(ds, model_cfg, cfg, args.output, resume=args.resume, progress=not args.no_progress,
                       init_from=init)
    except (ValueError, FileNotFoundError) as err:
        print(f"train: {err}", file=sys.stderr)
        return 1
    print(json.dumps({"best_epoch": result.best_epoch, "history": result.history}, indent=1))
    return 0

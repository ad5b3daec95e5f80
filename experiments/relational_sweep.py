"""What helps the relational model: target, message-passing steps, noise (prints JSON).

Trains one relational model per variant on a dataset (``deformjax reproduce --preset quick``
builds one under ``--out/stages/dataset``), rolls each out on the test trajectories with a fresh
observation every ``--period`` frames and free-running, and scores them by contact / rest phase
beside v = 0 (:mod:`deformjax.dynamics.scoring`); with ``--observations`` (the observe stage's
folder of the same trajectories) also against the material.

    nice -n 10 python experiments/relational_sweep.py DATASET.npz --out runs/sweep \\
        [--observations runs/quick/stages/observe/small_sponge] [--epochs 8] \\
        [--variant base --variant target=acceleration --variant propagation_steps=2 ...]

A variant is ``name`` or comma-separated ``field=value`` pairs over ``ModelConfig.relational``
fields (``propagation_steps``, ``target``, ``effect``: the latent size, ``contact_motion``,
``contact_radius_factor``) and the training's ``velocity_noise_mps`` / ``learning_rate`` /
``batch_size``; ``base`` is ``ModelConfig.relational()`` as it is.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import sys
import time

import numpy as np

TRAIN_FIELDS = ("velocity_noise_mps", "learning_rate", "batch_size")


def parse_variant(text: str) -> tuple[dict, dict]:
    """``"a=1,b=x"`` -> (model overrides, training overrides); ``"base"`` -> ({}, {})."""
    model, train = {}, {}
    if text == "base":
        return model, train
    for pair in text.split(","):
        key, _, value = pair.partition("=")
        try:
            value = int(value) if value.isdigit() else float(value)
        except ValueError:
            pass
        (train if key in TRAIN_FIELDS else model)[key] = value
    if "effect" in model:
        L = int(model["effect"])
        model.update(node_encoder=(L, L), relation_encoder=(L, L), decoder_hidden=(L,))
    return model, train


def particles_of(observations: str | None, sources: list[str]) -> list | None:
    """Particles [T, P, 3] of each trajectory from the observe stage; a source is the track
    stage's file ``.../track/<object>/<seed>/<method>/<hash>/tracks.npz`` or ``<object>/<seed>``."""
    if observations is None:
        return None
    out = []
    for name in sources:
        parts = name.split("/")
        seed = parts[parts.index("track") + 2] if "track" in parts else parts[-1]
        files = glob.glob(os.path.join(observations, seed, "*", "observation.npz"))
        if not files:
            raise FileNotFoundError(f"no observation.npz for {name} under {observations}")
        out.append(np.load(files[0])["particles"])
    return out


def run_variant(ds, text, args, particles) -> dict:
    from deformjax import dynamics
    from deformjax.dynamics import scoring

    model_over, train_over = parse_variant(text)
    model_cfg = dynamics.ModelConfig.relational(**model_over)
    train_cfg = dynamics.TrainConfig(
        epochs=args.epochs, batch_size=8, seed=args.seed, **{"learning_rate": 1e-3, **train_over}
    )
    out = os.path.join(args.out, text.replace(",", "_").replace("=", "-"))
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    dynamics.train(ds, model_cfg, train_cfg, out, progress=False)
    seconds = time.perf_counter() - t0
    model = dynamics.load_model(out)
    test = [ds.trajectories[i] for i in ds.split["test"]]
    parts = None if particles is None else [particles[i] for i in ds.split["test"]]
    T = test[0].positions.shape[0]
    row = {"variant": text, "train_seconds": round(seconds, 1), "best_epoch": model.best_epoch}
    for period in (args.period, T):
        res = dynamics.rollout_dataset(
            model.model_cfg, model.params, model.normalisation, ds, "test", period
        )
        s = scoring.score_rollouts(res, test, period, ds.graph_cfg, parts, args.k)
        key = "free" if period == T else f"T{period}"
        row[key] = s
        row[f"{key}_horizon_1mm_frames"] = [r.horizon_frames for r in res]
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--out", required=True)
    ap.add_argument("--observations", default=None)
    ap.add_argument("--variant", action="append", default=None)
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--period", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--k", type=int, default=8, help="particles per material anchor")
    args = ap.parse_args(argv)
    from deformjax import dynamics

    ds = dynamics.load_dataset(args.dataset)
    particles = particles_of(args.observations, ds.sources)
    rows = []
    for text in args.variant or ["base"]:
        rows.append(run_variant(ds, text, args, particles))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    print(json.dumps({"dataset": args.dataset, "epochs": args.epochs, "variants": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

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
``contact_radius_factor``, ``contact_orientation=True``, the rest shape's ``rest_geometry=True``,
``rest_displacement=True``, ``rest_strain=True``) and the training's ``TRAIN_FIELDS``
(``velocity_noise_mps``, ``velocity_noise_rel``, ``learning_rate``, ``batch_size``,
``epochs``, ``lr_schedule``, ``warmup_steps``, ``final_lr_fraction``, ``weight_decay``,
``contact_fraction``, ``contact_rule``, ``multi_step``, ``multi_step_epochs``,
``rotation_augment_deg``, ``mirror_augment``, ``rotation_scale``); ``base`` is
``ModelConfig.relational()`` as it is. With ``--seeds 0 1 2`` every variant is trained once
per seed (initialisation, sample order and noise) and its row gives the mean, min and max of
the scores over the seeds (``summary``): one seed's epoch selection on one validation
trajectory moves the contact skill by about 0.1. The runs share one compiled training step, so
``train_seconds`` of a process's first run includes the compilation.

``--score-on`` says which trajectories score the variants: ``test`` (default), ``validation``
(a recipe chosen without looking at the test trajectories; the validation trajectories also
select each run's epoch, so their scores are mildly optimistic for every variant alike) or
``both`` (the validation scores under keys starting with ``val_``, the test ones as with
``test``).

``--from-tracks`` rebuilds the dataset from the track files it names (its ``sources``, with its
graph settings and split) instead of using its stored trajectories: a dataset written before
trajectories kept the fingertips' pressing directions has none, and
``contact_orientation=True`` needs them (the rebuild takes about a second).
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import shutil
import sys
import time

import numpy as np

TRAIN_FIELDS = (
    "velocity_noise_mps",
    "velocity_noise_rel",
    "rigid_noise_share",
    "learning_rate",
    "batch_size",
    "epochs",
    "lr_schedule",
    "warmup_steps",
    "final_lr_fraction",
    "weight_decay",
    "contact_fraction",
    "contact_rule",
    "multi_step",
    "multi_step_epochs",
    "rotation_augment_deg",
    "mirror_augment",
    "rotation_scale",
)


def parse_variant(text: str) -> tuple[dict, dict]:
    """``"a=1,b=x"`` -> (model overrides, training overrides); ``"base"`` -> ({}, {})."""
    model, train = {}, {}
    if text == "base":
        return model, train
    for pair in text.split(","):
        key, _, value = pair.partition("=")
        if value in ("True", "False"):
            value = value == "True"
        else:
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


def rebuilt(ds):
    """``ds`` built again from its track files (same graph settings, split and object edge
    capacity), checked to hold the same trajectories (:func:`dynamics.data.trajectory_digest`)."""
    from deformjax.dynamics import data

    missing = [s for s in ds.sources if not os.path.exists(s)]
    if missing:
        raise SystemExit(
            f"--from-tracks: the dataset's track file {missing[0]} does not exist (run from the "
            f"folder the dataset was built in, or rebuild the tracks)"
        )
    cap = ds.trajectories[0].object_senders.shape[-1]
    new = data.build_dataset(ds.sources, ds.graph_cfg, split=ds.split, edge_capacity=None)
    new_cap = new.trajectories[0].object_senders.shape[-1]
    same = [
        data.trajectory_digest(a) == data.trajectory_digest(b)
        for a, b in zip(ds.trajectories, new.trajectories, strict=True)
    ]
    if not all(same) or new_cap != cap:
        raise SystemExit("--from-tracks: the track files no longer give the dataset's trajectories")
    return new


def run_variant(ds, text, args, particles, seed: int) -> dict:
    from deformjax import dynamics
    from deformjax.dynamics import scoring

    model_over, train_over = parse_variant(text)
    model_cfg = dynamics.ModelConfig.relational(**model_over)
    train_cfg = dynamics.TrainConfig(
        **{
            "epochs": args.epochs,
            "batch_size": 8,
            "learning_rate": 1e-3,
            **train_over,
            "seed": seed,
        }
    )
    name = text.replace(",", "_").replace("=", "-")
    out = os.path.join(args.out, f"{name}_seed{seed}")
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    dynamics.train(ds, model_cfg, train_cfg, out, progress=False)
    seconds = time.perf_counter() - t0
    model = dynamics.load_model(out)
    row = {
        "variant": text,
        "seed": seed,
        "train_seconds": round(seconds, 1),
        "best_epoch": model.best_epoch,
    }
    for split in scored_splits(args.score_on):
        trajs = [ds.trajectories[i] for i in ds.split[split]]
        parts = None if particles is None else [particles[i] for i in ds.split[split]]
        T = trajs[0].positions.shape[0]
        for period in (args.period, T):
            res = dynamics.rollout_dataset(
                model.model_cfg, model.params, model.normalisation, ds, split, period
            )
            s = scoring.score_rollouts(res, trajs, period, ds.graph_cfg, parts, args.k)
            key = PREFIX[split] + ("free" if period == T else f"T{period}")
            row[key] = s
            # a rollout that never leaves 1 mm holds it for its whole trajectory (as the
            # segment horizons count it), not None: the summary's mean stays defined
            row[f"{key}_horizon_1mm_frames"] = [
                r.horizon_frames if r.horizon_frames is not None else tr.positions.shape[0]
                for r, tr in zip(res, trajs, strict=True)
            ]
    return row


PREFIX = {"test": "", "val": "val_"}  # row and summary keys of each scored split


def scored_splits(score_on: str) -> tuple[str, ...]:
    """The dataset splits ``--score-on`` names: ``"test"``, ``"validation"`` or ``"both"``."""
    return {"test": ("test",), "validation": ("val",), "both": ("val", "test")}[score_on]


SUMMARY = {  # name -> (row key, phase, score)
    "contact_skill": ("T", "contact", "skill"),
    "contact_skill_material": ("T", "contact", "skill_material"),
    "rest_skill": ("T", "rest", "skill"),
    "free_contact_skill": ("free", "contact", "skill"),
}


def _or_nan(value) -> float:
    return math.nan if value is None else float(value)


def summary(rows: list[dict], period: int, splits: tuple[str, ...] = ("test",)) -> dict:
    """Mean, min and max over the seeds' ``rows`` of the headline scores (T = ``period`` and
    free-running) of each scored split (the validation split's names start with ``val_``), the
    free-running 1 mm horizon, the training seconds and the kept epoch."""
    values = {}
    for split in splits:
        pre = PREFIX[split]
        for name, (key, phase, score) in SUMMARY.items():
            key = pre + (f"T{period}" if key == "T" else key)
            # a score a run lacks (no particles: no material scores; no rest frames) is NaN
            values[pre + name] = [_or_nan(r[key][phase].get(score)) for r in rows]
        values[pre + "free_horizon_1mm_frames"] = [
            np.mean(r[pre + "free_horizon_1mm_frames"]) for r in rows
        ]
    values["train_seconds"] = [r["train_seconds"] for r in rows]
    values["best_epoch"] = [r["best_epoch"] for r in rows]
    out = {"seeds": [r["seed"] for r in rows]}
    for name, v in values.items():
        v = np.asarray(v, float)
        out[name] = {"mean": float(v.mean()), "min": float(v.min()), "max": float(v.max())}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--out", required=True)
    ap.add_argument("--observations", default=None)
    ap.add_argument("--variant", action="append", default=None)
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--period", type=int, default=50)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--k", type=int, default=8, help="particles per material anchor")
    ap.add_argument(
        "--score-on",
        choices=("test", "validation", "both"),
        default="test",
        help="which trajectories score the variants: test (default), validation (choose a "
        "recipe without looking at the test trajectories; the validation trajectories also "
        "select each run's epoch) or both",
    )
    ap.add_argument(
        "--from-tracks",
        action="store_true",
        help="rebuild the dataset from the track files it names (adds fingertip orientations)",
    )
    args = ap.parse_args(argv)
    from deformjax import dynamics

    ds = dynamics.load_dataset(args.dataset)
    if args.from_tracks:
        ds = rebuilt(ds)
    particles = particles_of(args.observations, ds.sources)
    rows = []
    for text in args.variant or ["base"]:
        runs = []
        for seed in args.seeds:
            runs.append(run_variant(ds, text, args, particles, seed))
            print(json.dumps(runs[-1]), file=sys.stderr, flush=True)
        scores = summary(runs, args.period, scored_splits(args.score_on))
        rows.append({"variant": text, "summary": scores, "runs": runs})
        print(json.dumps({text: rows[-1]["summary"]}), file=sys.stderr, flush=True)
    out = {"dataset": args.dataset, "epochs": args.epochs, "score_on": args.score_on}
    print(json.dumps({**out, "variants": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

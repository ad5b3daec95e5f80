"""Where the error comes from: the relational model trained on the thesis' BC-GNG tracks, on
flow-guided tracks and on the material itself (prints JSON; thesis Section 4.5's open question).

The same trajectories three times, the same model and training settings:

* (a) ``bcgng``: the thesis' BC-GNG tracks (what ``deformjax reproduce`` builds its dataset from);
* (b) ``bcgng_flow``: BC-GNG with the nodes carried by the optical flow before each frame's
  adaptation (the quick preset tracks its first trajectory so; the others are tracked here through
  the pipeline's own ``track`` stage, cached beside the rest under ``--stages``);
* (c) ``material``: for every node present on frame 0 of the BC-GNG tracks the ground-truth
  particle nearest to it there, followed through the trajectory, with the tracker's frame-0 graph
  as the edges (held) and the same fingertips, so the graph construction is the same and only the
  reference changes;
* ``material_true_fingertips`` (a diagnosis, not in the default ``--sources``): the material with
  the simulator's fingertip poses instead of the marker estimates, to see what the estimates'
  jitter costs.

Each dataset is built from the track files with the same graph settings and split as the
run's own dataset (``dynamics.build_dataset``; the thesis preset's 16/2/2), trained with
``ModelConfig.relational()`` at batch 8 (or ``--variant``: the overrides of
``experiments/relational_sweep.py``), and scored on its own test trajectories by contact / rest
phase beside v = 0 on its own nodes and against the material anchors
(:mod:`deformjax.dynamics.scoring`), with a fresh observation every ``--period`` frames and
free-running; for each, also the mean RMSE against the material over all frames beside v = 0's
and whether every prediction is finite (:func:`all_frames`). The same scores on the validation
trajectories (``"val"`` in each row) are what variants are chosen on; the test ones are the
result. ``--table JSON`` prints both as markdown from a finished run's output.

    nice -n 10 python experiments/material_vs_tracks.py --stages runs/quick/stages \\
        --object small_sponge --out runs/material [--epochs 6] [--variant base] > out.json
    python experiments/material_vs_tracks.py --table out.json
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

SOURCES = ("bcgng", "bcgng_flow", "material", "material_true_fingertips")


def _one(pattern: str) -> str:
    files = sorted(glob.glob(pattern))
    if not files:
        raise FileNotFoundError(f"nothing matches {pattern}; run `deformjax reproduce` first")
    return files[0]


def material_tracks(tracks, particles: np.ndarray, fingertips: np.ndarray | None = None):
    """``tracks`` with each frame-0 node replaced by its nearest particle, carried along (and,
    with ``fingertips`` [T, C, 7], the fingertip poses replaced by them)."""
    from deformjax.tracks import Tracks

    present = np.flatnonzero(tracks.node_mask[0])
    d2 = ((tracks.positions[0, present, None] - particles[0, None]) ** 2).sum(-1)
    pos = np.zeros_like(tracks.positions)
    pos[:, present] = particles[:, d2.argmin(axis=1)]
    mask = np.zeros_like(tracks.node_mask)
    mask[:, present] = True
    adj = np.broadcast_to(
        tracks.adjacency[0] & mask[0][:, None] & mask[0][None], mask.shape + mask.shape[1:]
    )
    fields = {f.name: getattr(tracks, f.name) for f in dataclasses.fields(Tracks)}
    new = {"positions": pos, "node_mask": mask, "adjacency": adj.copy()}
    if fingertips is not None:
        new["fingertips"] = np.asarray(fingertips, np.float32)
    return Tracks(**{**fields, **new})


def flow_track_files(stages: str, obj: str, seeds: list[str], qe_max: float) -> list[str]:
    """The ``bcgng_flow`` track file of every seed, tracked through the pipeline's ``track``
    stage (with the settings of the run's ``preset.json`` beside ``stages``) where missing."""
    from deformjax.pipeline.context import Context
    from deformjax.pipeline.observe import observe
    from deformjax.pipeline.presets import get_preset
    from deformjax.pipeline.track import track

    run = Path(stages).parent
    settings = json.loads((run / "preset.json").read_text())
    ctx = Context.create(get_preset(**settings), run, progress=False, log=lambda _: None)
    files = []
    for s in seeds:
        found = glob.glob(f"{stages}/track/{obj}/{s}/bcgng_flow-qe{qe_max}/*/tracks.npz")
        if not found:
            print(f"tracking {obj}/{s} with bcgng_flow ...", file=sys.stderr, flush=True)
            res = track(ctx, observe(ctx, obj, int(s)), obj, int(s), "bcgng_flow", qe_max)
            found = [str(res.file("tracks.npz"))]
        files.append(sorted(found)[0])
    return files


def flow_guided_dataset(stages: str, obj: str, qe_max: float):
    """The flow-guided dataset of a run's stages: the ``bcgng_flow`` tracks of every observed
    seed (:func:`flow_track_files`) built with the graph settings and split of the stage's own
    dataset (raises ``FileNotFoundError`` where the stages lack it)."""
    from deformjax import dynamics
    from deformjax.tracks import load_tracks

    tracked = dynamics.load_dataset(_one(f"{stages}/dataset/{obj}/*/dataset.npz"))
    seeds = sorted(os.listdir(f"{stages}/observe/{obj}"))
    tracks = [load_tracks(f) for f in flow_track_files(stages, obj, seeds, qe_max)]
    return dynamics.build_dataset(tracks, tracked.graph_cfg, split=tracked.split)


def all_frames(results, trajectories, particles: list, period: int, k: int = 8) -> dict:
    """Over every frame after the first, pooled over ``trajectories``: the mean RMSE of the
    rollouts ``results`` and of v = 0 against the material (the nodes' k-particle anchors,
    :func:`deformjax.dynamics.scoring.material_reference`) and whether every predicted position
    is finite. With ``period`` the trajectory's length this is the free-running score the
    issue's 1 mm target on the material is set on (no contact / rest split)."""
    from deformjax.dynamics import scoring

    model, still, finite = [], [], True
    for res, traj, parts in zip(results, trajectories, particles, strict=True):
        M = int(traj.num_object)
        pred = np.asarray(getattr(res, "positions", res), np.float64)
        obs = np.asarray(traj.positions[:, :M], np.float64)
        mask = np.asarray(traj.node_mask[:, :M], bool)
        finite &= bool(np.isfinite(pred[mask]).all())
        ref = scoring.material_reference(obs, mask, parts, period, k)
        v0 = obs[scoring.segment_starts(len(obs), period)]
        model.append(scoring.rmse_per_frame(pred, ref, mask, period)[1:])
        still.append(scoring.rmse_per_frame(v0, ref, mask, period)[1:])
    return {
        "rmse_material_m": float(np.mean(np.concatenate(model))),
        "rmse_material_v0_m": float(np.mean(np.concatenate(still))),
        "finite": finite,
    }


def score(ds, model_dir: str, particles: list, periods, split: str = "test") -> dict:
    """Contact / rest scores of the trained model on ``ds``'s ``split``, per period, and over
    all frames against the material (:func:`all_frames`)."""
    from deformjax import dynamics
    from deformjax.dynamics import scoring

    model = dynamics.load_model(model_dir)
    trajs = [ds.trajectories[i] for i in ds.split[split]]
    parts = [particles[i] for i in ds.split[split]]
    row = {"best_epoch": int(model.best_epoch)}
    for period in periods:
        res = dynamics.rollout_dataset(
            model.model_cfg, model.params, model.normalisation, ds, split, period
        )
        row[str(period)] = scoring.score_rollouts(res, trajs, period, ds.graph_cfg, parts)
        row[str(period)]["all"] = all_frames(res, trajs, parts, period)
        row[f"{period}_horizon_1mm_frames"] = [r.horizon_frames for r in res]
    return row


def _mm(x) -> str:
    return "-" if x is None else f"{1e3 * x:.2f}"


def _f(x, fmt: str = ".3f") -> str:
    return "-" if x is None else format(x, fmt)


def markdown(result: dict, split: str = "test") -> list[str]:
    """The table of a run's JSON output (``result``), one row per source, every score beside
    v = 0's: contact skill on the source's own nodes and against the material (the shortest
    period; with the model's and v = 0's mean contact RMSE), the contact 1 mm horizons, the
    free-running mean RMSE against the material over all frames and over the contact frames,
    finiteness and the kept epoch. ``split="val"``: the same on the validation trajectories
    (what variants are chosen on)."""
    head = (
        "| trained and scored on | contact skill, own nodes (RMSE mm / v = 0's) | vs material "
        "| contact 1 mm horizon (v = 0) | vs material (v = 0) "
        "| free-running RMSE vs material, all frames mm (v = 0) | contact frames mm (v = 0) "
        "| finite | kept epoch |"
    )
    lines = [head, "|" + "---|" * 9]
    for name, row in result["trained_on"].items():
        if "error" in row:
            lines.append(f"| {name} | {row['error']} |" + " |" * 7)
            continue
        row = row if split == "test" else row[split]
        periods = sorted(int(k) for k in row if k.isdigit())
        c = row[str(periods[0])]["contact"]
        free = row[str(periods[-1])]
        fc = free["contact"]
        cells = [
            name,
            f"{_f(c['skill'])} ({_mm(c['rmse_m'])} / {_mm(c['rmse_v0_m'])})",
            f"{_f(c.get('skill_material'))} "
            f"({_mm(c.get('rmse_material_m'))} / {_mm(c.get('rmse_material_v0_m'))})",
            f"{_f(c['horizon_1mm_frames'], '.1f')} ({_f(c['horizon_1mm_frames_v0'], '.1f')})",
            f"{_f(c.get('horizon_material_1mm_frames'), '.1f')} "
            f"({_f(c.get('horizon_material_1mm_frames_v0'), '.1f')})",
            f"{_mm(free['all']['rmse_material_m'])} ({_mm(free['all']['rmse_material_v0_m'])})",
            f"{_mm(fc.get('rmse_material_m'))} ({_mm(fc.get('rmse_material_v0_m'))})",
            "yes" if free["all"]["finite"] else "**no**",
            str(row["best_epoch"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stages", help="a reproduce run's stages/ folder (required to train)")
    ap.add_argument("--object", default="small_sponge")
    ap.add_argument("--qe-max", type=float, default=0.005, help="the tracks' QE_max (m)")
    ap.add_argument("--sources", nargs="+", choices=SOURCES, default=list(SOURCES[:3]))
    ap.add_argument("--out", help="folder of the trained models (required to train)")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--period", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--variant", default="base", help="model / training overrides (relational_sweep.py)"
    )
    ap.add_argument(
        "--trained",
        action="append",
        default=[],
        metavar="SOURCE=DIR",
        help="score the model already trained in DIR (a `dynamics.train` folder, never changed) "
        "on SOURCE's tracks instead of training one; repeatable",
    )
    ap.add_argument(
        "--table",
        metavar="JSON",
        help="print the markdown tables (test, then validation) of a finished run's JSON output "
        "and exit; trains nothing",
    )
    args = ap.parse_args(argv)
    if args.table:
        try:
            result = json.loads(Path(args.table).read_text())
        except (OSError, ValueError) as err:
            ap.error(f"--table {args.table}: cannot read this run's JSON output ({err})")
        for split in ("test", "val"):
            print(f"\n{split}:\n" + "\n".join(markdown(result, split)))
        return 0
    if not (args.stages and args.out):
        ap.error("--stages and --out are required to train (or give --table JSON)")
    trained = dict(t.partition("=")[::2] for t in args.trained)
    for name, folder in trained.items():
        if name not in args.sources or not os.path.isfile(os.path.join(folder, "config.json")):
            ap.error(
                f"--trained {name}={folder}: give one of --sources {' '.join(args.sources)} and "
                "the folder of a finished `dynamics.train` run (it holds config.json)"
            )
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from relational_sweep import parse_variant

    from deformjax import dynamics
    from deformjax.tracks import load_tracks

    stages, obj, qe = args.stages, args.object, args.qe_max
    tracked = dynamics.load_dataset(_one(f"{stages}/dataset/{obj}/*/dataset.npz"))
    seeds = sorted(os.listdir(f"{stages}/observe/{obj}"))
    observations = [np.load(_one(f"{stages}/observe/{obj}/{s}/*/observation.npz")) for s in seeds]
    particles = [o["particles"] for o in observations]
    bcgng = [
        load_tracks(_one(f"{stages}/track/{obj}/{s}/bcgng-qe{qe}/*/tracks.npz")) for s in seeds
    ]
    tracks = {
        "bcgng": lambda: bcgng,
        "bcgng_flow": lambda: [load_tracks(f) for f in flow_track_files(stages, obj, seeds, qe)],
        "material": lambda: [material_tracks(t, p) for t, p in zip(bcgng, particles, strict=True)],
        "material_true_fingertips": lambda: [
            material_tracks(t, o["particles"], o["fingertips_gt"])
            for t, o in zip(bcgng, observations, strict=True)
        ],
    }
    model_over, train_over = parse_variant(args.variant)
    model_cfg = dynamics.ModelConfig.relational(**model_over)
    train_cfg = dynamics.TrainConfig(
        **{"epochs": args.epochs, "batch_size": 8, "seed": args.seed, "learning_rate": 1e-3}
        | train_over
    )
    rows = {}
    for name in args.sources:
        try:
            source = tracks[name]()
        except Exception as err:  # a track stage that fails leaves its row empty, not the table
            rows[name] = {"error": f"{type(err).__name__}: {err}"}
            print(json.dumps({name: rows[name]}), file=sys.stderr, flush=True)
            continue
        ds = dynamics.build_dataset(source, tracked.graph_cfg, split=tracked.split)
        if name in trained:
            out = trained[name]
            row = {"trained": out}
        else:
            out = os.path.join(args.out, name)
            shutil.rmtree(out, ignore_errors=True)
            t0 = time.perf_counter()
            dynamics.train(ds, model_cfg, train_cfg, out, progress=False)
            row = {"train_seconds": round(time.perf_counter() - t0, 1)}
        periods = (args.period, ds.trajectories[0].num_frames)
        row.update(score(ds, out, particles, periods))
        row["val"] = score(ds, out, particles, periods, "val")  # for choosing variants
        rows[name] = row
        print(json.dumps({name: row}), file=sys.stderr, flush=True)
    result = {
        "epochs": args.epochs,
        "stages": stages,
        "variant": args.variant,
        "model_cfg": model_cfg.to_dict(),
        "trained_on": rows,
    }
    print(json.dumps(result, indent=1))
    print("\n".join(markdown(result)), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

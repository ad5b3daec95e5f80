"""Relational models rolled out with and without the rest calibration, scored where the hand
moves and free-running against the material (prints JSON).

The rest calibration (``ModelConfig.rest_calibration``, :class:`deformjax.dynamics.rollouts.
RestCalibrated`) subtracts from every velocity a model predicts in a rollout the velocity it
predicts for frame 0's object at rest (the present object nodes at their frame-0 places, a zero
velocity history, no contact edge), computed once per trajectory. The trained weights are the
same either way: each model is rolled out with its configuration's ``rest_calibration`` set off
(``base``) and on (``calibrated``), nothing else changed.

Per model, split and rollout, pooled over the split's trajectories
(:func:`deformjax.dynamics.scoring.score_rollouts`, beside v = 0 on the same frames):

* with a fresh observation every ``--period`` frames (the thesis' T; 100 at its size, 50 on the
  quick preset): the contact skill against the tracked nodes and against the material, and the
  rest skill;
* free-running (T = the trajectory's length; the object observed once, at frame 0, the
  fingertips in every frame): the same scores, the mean RMSE against the material over frames
  1..T-1 (mean over trajectories) beside v = 0's, the first frame whose RMSE against the
  material exceeds 1 mm per trajectory (None: never) beside v = 0's, and whether every predicted
  position is finite.

Per split, the rest bias itself (:func:`deformjax.dynamics.rollouts.rest_bias`) per trajectory:
the mean over present object nodes of its norm and the norm of its mean over them (the rigid
part), in mm/s.

The material is the nodes' k = 8 particle anchors (:func:`deformjax.dynamics.scoring.
material_reference`), from the observe stage's particles (``--observations``, or the stages'
``observe/<object>``); without particles the material scores are None.

    nice -n 10 python experiments/rest_calibration.py --stages runs/thesis_ss/stages \\
        --object small_sponge --method bcgng_flow --period 100 \\
        --trained 0.5mm/s=runs/s24_h1_noise0.0005/bcgng_flow > out.json
    nice -n 10 python experiments/rest_calibration.py --dataset DATASET.npz \\
        --observations runs/quick/stages/observe/small_sponge --period 50 \\
        --trained seed0=MODEL_DIR > out.json
    python experiments/rest_calibration.py --table out.json
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROLLOUTS = ("base", "calibrated")


def rest_bias_norms(model, traj) -> dict:
    """The rest bias of ``model`` on ``traj`` (a model trajectory): the mean over present object
    nodes of its norm and the norm of its mean over them, in mm/s."""
    import jax.numpy as jnp

    from deformjax.dynamics import graph as G
    from deformjax.dynamics import rollouts

    cfg = dataclasses.replace(model.model_cfg, rest_calibration=False)
    norm = G.Normalisation(*[jnp.asarray(x) for x in model.normalisation])
    bias = np.asarray(rollouts.rest_bias(rollouts.ModelVelocity(cfg), (model.params, norm), traj))
    M = traj.layout.num_object
    present = np.asarray(traj.node_mask[0, :M], bool)
    b = bias[:M][present].astype(np.float64)
    return {
        "bias_mmps": 1e3 * float(np.linalg.norm(b, axis=-1).mean()),
        "bias_rigid_mmps": 1e3 * float(np.linalg.norm(b.mean(axis=0))),
    }


def free_run_material(preds, trajs, particles, k: int = 8) -> dict:
    """Free runs ``preds`` ([T, M, 3] per trajectory of ``trajs``, observed at frame 0 only)
    against the material of ``particles`` (None: every value None): the mean RMSE over frames
    1..T-1 (mean over trajectories) in mm and the first frame over 1 mm per trajectory, the
    same for v = 0 (frame 0 held) beside them."""
    from deformjax.dynamics import scoring
    from deformjax.dynamics.rollouts import horizon  # the first frame over 1 mm, NaN counted

    free = {"model": [], "v0": []}
    for pred, tr, parts in zip(preds, trajs, particles or [], strict=particles is not None):
        M = int(tr.num_object)
        obs = np.asarray(tr.positions[:, :M], np.float64)
        mask = np.asarray(tr.node_mask[:, :M], bool)
        T = len(obs)
        ref = scoring.material_reference(obs, mask, parts, T, k)
        still = obs[scoring.segment_starts(T, T)]  # v = 0: frame 0 held
        free["model"].append(scoring.rmse_per_frame(pred, ref, mask, T))
        free["v0"].append(scoring.rmse_per_frame(still, ref, mask, T))
    out = {}
    for name, suffix in (("model", ""), ("v0", "_v0")):
        r = free[name]
        out[f"free_rmse_material{suffix}_mm"] = (
            1e3 * float(np.mean([x[1:].mean() for x in r])) if r else None
        )
        out[f"free_leave_1mm_material{suffix}"] = [horizon(x) for x in r] if r else None
    return out


def score_rollout(model_cfg, model, trajs, particles, period: int, graph_cfg, k: int) -> dict:
    """One rollout of ``model`` with ``model_cfg`` on the model trajectories ``trajs``: the
    scores at ``period`` and free-running (module docstring)."""
    import jax.numpy as jnp

    from deformjax.dynamics import graph as G
    from deformjax.dynamics import rollouts, scoring

    velocity = rollouts.ModelVelocity(model_cfg)
    norm = G.Normalisation(*[jnp.asarray(x) for x in model.normalisation])
    T = int(trajs[0].positions.shape[0])
    out, preds = {}, {}
    for key, p in (("contact_period", period), ("free", T)):
        preds[key] = [
            np.asarray(rollouts.rollout_trajectory(velocity, (model.params, norm), tr, p)[0])
            for tr in trajs
        ]
        out[key] = scoring.score_rollouts(preds[key], trajs, p, graph_cfg, particles, k)
        out[f"{key}_finite"] = bool(all(np.isfinite(x).all() for x in preds[key]))
    out.update(free_run_material(preds["free"], trajs, particles, k))
    return out


def score_model(model, dataset, particles, splits, period: int, k: int) -> dict:
    """Per split: the trajectories, their rest biases and both rollouts (module docstring)."""
    from deformjax.dynamics import rollouts

    base = dataclasses.replace(model.model_cfg, rest_calibration=False)
    cfgs = {"base": base, "calibrated": dataclasses.replace(base, rest_calibration=True)}
    out = {}
    for split in splits:
        ids = [int(i) for i in dataset.split[split]]
        trajs = [rollouts.model_trajectory(base, dataset.trajectories[i]) for i in ids]
        parts = None if particles is None else [particles[i] for i in ids]
        row = {"trajectories": ids, "bias": [rest_bias_norms(model, tr) for tr in trajs]}
        for name, cfg in cfgs.items():
            row[name] = score_rollout(cfg, model, trajs, parts, period, dataset.graph_cfg, k)
            print(f"  {split} {name} done", file=sys.stderr, flush=True)
        out[split] = row
    return out


def _f(x, fmt: str = ".4f") -> str:
    """``x`` in ``fmt``, a diverged value (|x| >= 1e4) in 3 significant digits, None as -."""
    if x is None:
        return "-"
    return format(x, ".3g") if abs(x) >= 1e4 else format(x, fmt)


def markdown(result: dict) -> list[str]:
    """One table per split: a row per model and rollout."""
    P = result["period"]
    lines = []
    splits = list(dict.fromkeys(s for m in result["models"].values() for s in m["splits"]))
    for split in splits:
        lines += [
            f"\n{split} (contact skill and rest skill with a fresh observation every {P} "
            "frames; free run: the object observed at frame 0 only):\n",
            f"| model | rollout | contact skill (material), T = {P} | contact 1 mm horizon, "
            "frames (v = 0) | rest skill | free-run contact skill (material) | free-run RMSE vs "
            "material mm (v = 0) | leaves 1 mm vs material at frame (v = 0) | rest bias mm/s "
            "(rigid) | finite |",
            "|" + "---|" * 10,
        ]
        for name, m in result["models"].items():
            s = m["splits"].get(split)
            if s is None:
                continue
            bias = f"{np.mean([b['bias_mmps'] for b in s['bias']]):.3f} ("
            bias += f"{np.mean([b['bias_rigid_mmps'] for b in s['bias']]):.3f})"
            for rollout in ROLLOUTS:
                r = s[rollout]
                c, f = r["contact_period"]["contact"], r["free"]["contact"]
                lines.append(
                    f"| {name} | {rollout} | {_f(c['skill'])} ({_f(c.get('skill_material'))}) "
                    f"| {_f(c['horizon_1mm_frames'], '.1f')} "
                    f"({_f(c['horizon_1mm_frames_v0'], '.1f')}) "
                    f"| {_f(r['contact_period']['rest']['skill'])} "
                    f"| {_f(f['skill'])} ({_f(f.get('skill_material'))}) "
                    f"| {_f(r['free_rmse_material_mm'], '.3f')} "
                    f"({_f(r['free_rmse_material_v0_mm'], '.3f')}) "
                    f"| {r['free_leave_1mm_material']} ({r['free_leave_1mm_material_v0']}) "
                    f"| {bias} | {'yes' if r['free_finite'] else 'no'} |"
                )
    return lines


def _particles(observations: str, sources: list[str], n: int) -> list[np.ndarray]:
    """Particles [T, P, 3] of each of the ``n`` trajectories: by the seed named in each source
    (``relational_sweep.particles_of``), or, for a built dataset whose sources name no seed, the
    observe stage's seed folders in sorted order (the order the dataset was built in)."""
    from relational_sweep import particles_of

    if all(s.startswith("trajectory_") for s in sources):
        seeds = sorted(d for d in os.listdir(observations) if not d.startswith("."))
        files = [
            sorted(glob.glob(os.path.join(observations, s, "*", "observation.npz"))) for s in seeds
        ]
        if len(seeds) != n or not all(files):
            raise FileNotFoundError(
                f"{observations} holds {len(seeds)} seed folders ({sum(map(bool, files))} with an "
                f"observation.npz) but the dataset has {n} trajectories; give the observe stage "
                "the dataset was built from"
            )
        return [np.load(f[0])["particles"] for f in files]
    return particles_of(observations, sources)


def load_dataset(args, ap):
    """The dataset of ``--dataset``, or of ``--stages`` (the flow-guided one built from the
    stages' ``bcgng_flow`` tracks as ``free_run_phases.py`` builds it, or the stage's own)."""
    from deformjax import dynamics

    if args.dataset:
        try:
            return dynamics.load_dataset(args.dataset)
        except (OSError, ValueError, KeyError) as err:
            ap.error(f"--dataset {args.dataset}: cannot read it as a dynamics dataset ({err})")
    from material_vs_tracks import _one, flow_guided_dataset

    stages, obj = args.stages, args.object
    try:
        if args.method == "bcgng":
            return dynamics.load_dataset(_one(f"{stages}/dataset/{obj}/*/dataset.npz"))
        return flow_guided_dataset(stages, obj, args.qe_max)
    except (FileNotFoundError, NotADirectoryError) as err:
        ap.error(f"--stages {stages} --object {obj}: {err}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n\n".join(__doc__.split("\n\n")[-1:]),
    )
    src = ap.add_argument_group("dataset (one of)")
    src.add_argument("--dataset", help="a `dataset.npz` (dynamics.save_dataset)")
    src.add_argument("--stages", help="a reproduce run's stages/ folder")
    ap.add_argument("--object", default="small_sponge", help="with --stages (default %(default)s)")
    ap.add_argument(
        "--method",
        default="bcgng_flow",
        choices=["bcgng_flow", "bcgng"],
        help="with --stages: the flow-guided tracks (built as free_run_phases.py does) or the "
        "stage's BC-GNG dataset (default %(default)s)",
    )
    ap.add_argument("--qe-max", type=float, default=0.005, help="the tracks' QE_max (m)")
    ap.add_argument(
        "--observations",
        help="the observe stage's <object> folder, for the material (default with --stages: "
        "STAGES/observe/OBJECT; without: no material scores)",
    )
    ap.add_argument(
        "--trained",
        action="append",
        default=[],
        metavar="NAME=DIR",
        help="a finished `dynamics.train` folder of a relational model trained on this "
        "dataset's kind of tracks; repeatable",
    )
    ap.add_argument("--splits", nargs="+", default=["val", "test"], choices=["val", "test"])
    ap.add_argument(
        "--period",
        type=int,
        default=100,
        help="frames between fresh observations of the "
        "contact scores (thesis size 100, quick preset 50; default %(default)s)",
    )
    ap.add_argument("--k", type=int, default=8, help="particles per material anchor")
    ap.add_argument("--table", metavar="JSON", help="print the markdown of a finished run")
    args = ap.parse_args(argv)
    if args.table:
        try:
            result = json.loads(Path(args.table).read_text())
            lines = markdown(result)
        except (OSError, ValueError) as err:
            ap.error(f"--table {args.table}: cannot read this run's JSON output ({err})")
        except (KeyError, TypeError) as err:
            ap.error(f"--table {args.table}: not this script's JSON output (no {err})")
        print("\n".join(lines))
        return 0
    if bool(args.dataset) == bool(args.stages):
        ap.error("give one of --dataset DATASET.npz or --stages DIR (or --table JSON)")
    trained = {}
    for t in args.trained:
        name, sep, folder = t.partition("=")
        if not sep or not name or not folder:
            ap.error(f"--trained {t}: expected NAME=DIR")
        if name in trained:
            ap.error(f"--trained {t}: the name {name} is given twice")
        if not os.path.isfile(os.path.join(folder, "config.json")):
            ap.error(f"--trained {t}: {folder} is not a finished `dynamics.train` folder")
        trained[name] = folder
    if not trained:
        ap.error("give at least one --trained NAME=DIR")
    if args.period < 1 or args.k < 1:
        ap.error(f"--period and --k must be >= 1, got {args.period} and {args.k}")
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

    from deformjax import dynamics
    from deformjax.dynamics import rollouts

    t0 = time.perf_counter()
    ds = load_dataset(args, ap)
    T = {int(t.positions.shape[0]) for t in ds.trajectories}
    if len(T) != 1:
        ap.error(f"the dataset's trajectories have {sorted(T)} frames; one length is needed")
    (T,) = T
    if args.period >= T:
        ap.error(f"--period {args.period}: the trajectories have {T} frames; give one < {T}")
    for split in args.splits:
        if not len(ds.split[split]):
            ap.error(f"--splits {split}: the dataset's {split} split is empty")
    observations = args.observations
    if observations is None and args.stages:
        observations = f"{args.stages}/observe/{args.object}"
    particles = None
    if observations is not None:
        try:
            particles = _particles(observations, list(ds.sources), len(ds.trajectories))
        except (FileNotFoundError, NotADirectoryError) as err:
            ap.error(f"--observations {observations}: {err}")
    models = {}
    for name, folder in trained.items():
        model = dynamics.load_model(folder)
        cfg = model.model_cfg
        if cfg.kind != "relational":
            ap.error(
                f"--trained {name}={folder}: a {cfg.kind!r} model; the rest calibration is "
                "the relational model's (ModelConfig.rest_calibration)"
            )
        layout = rollouts.model_trajectory(cfg, ds.trajectories[0]).layout
        try:
            rollouts.check_model_fits(cfg, layout, f"--trained {name}: the dataset")
        except ValueError as err:
            ap.error(str(err))
        models[name] = model
    result = {
        "dataset": args.dataset or f"{args.stages} {args.object} {args.method}",
        "observations": observations,
        "period": args.period,
        "frames": T,
        "k": args.k,
        "models": {},
    }
    for name, model in models.items():
        print(f"{name}", file=sys.stderr, flush=True)
        result["models"][name] = {
            "dir": trained[name],
            "best_epoch": int(model.best_epoch),
            "splits": score_model(model, ds, particles, args.splits, args.period, args.k),
        }
    result["wall_seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(result, indent=1))
    print("\n".join(markdown(result)), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

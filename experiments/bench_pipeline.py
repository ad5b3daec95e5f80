"""Project the wall time of `deformjax reproduce --preset thesis` from one measured trajectory.

Runs the thesis preset's own stages on ONE full trajectory (800 frames, 5,000 points, M = 128) of
one object -- simulate + render + perception, then BC-GNG (the dataset tracker), and a short GNG and
C-GNG run at each QE_max of the runtime study -- and times thesis-size IN/PropNet training steps at
batch size 1 on that trajectory's graphs. It then multiplies out the thesis preset:

    5 objects x 20 trajectories x (observe + BC-GNG track)
    + (GNG, C-GNG, BC-GNG) x 3 QE_max on one trajectory per object (runtime and tracking figures)
    + 5 objects x 2 models x 20 epochs x 12,800 training graphs x step time (+ validation passes)
    + rollouts (small)

and prints JSON (seconds per unit and the projection in hours). Numbers are from a shared 2-core
machine and only as good as that; the projection assumes per-frame costs do not depend on the
object (the objects' particle counts differ by less than 2x).

    python experiments/bench_pipeline.py --out /tmp/bench_pipeline [--object small_sponge]
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import time

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="/tmp/bench_pipeline")
    ap.add_argument("--object", default="small_sponge")
    ap.add_argument("--frames", type=int, default=800)
    ap.add_argument(
        "--gng-frames", type=int, default=40, help="frames of the GNG/C-GNG runtime probe"
    )
    ap.add_argument(
        "--train-steps", type=int, default=256, help="timed batch-1 training steps per model"
    )
    args = ap.parse_args(argv)

    from deformjax.pipeline import presets, run
    from deformjax.pipeline.stages import save_npz_atomic

    thesis = presets.PRESETS["thesis"]
    p = dataclasses.replace(
        thesis,
        name="bench",
        objects=(args.object,),
        trajectories=3,
        split=(1, 1, 1),
        frames=args.frames,
        eval_trajectories=1,
    )
    ctx = run.Context.create(p, args.out, progress=False)
    out: dict = {
        "object": args.object,
        "frames": args.frames,
        "max_points": p.max_points,
        "capacity": p.capacity,
    }

    t0 = time.perf_counter()
    obs = run.observe(ctx, args.object, p.seed)
    out["observe_first_s"] = obs.build_seconds  # includes compiling the simulator and renderer
    obs2 = run.observe(ctx, args.object, p.seed + 1)
    out["observe_s"] = obs2.build_seconds  # a later trajectory: what the other 99 cost
    out["observe_info"] = {
        k: obs.info[k]
        for k in ("sim_ms_per_frame", "perception_ms_per_frame", "iou_mean", "points_mean")
    }
    tr = run.track(ctx, obs, args.object, p.seed, "bcgng", p.qe_max)
    out["track_bcgng_s"] = tr.build_seconds
    out["track_bcgng_ms_per_frame"] = tr.info["ms_per_frame"]
    out["bcgng_nodes_mean"] = tr.info["nodes_mean"]

    # GNG and C-GNG at each QE_max on the first frames only: their per-frame cost is about
    # constant (Fig. 3.13)
    d = run.load_observation(obs)
    short = run.Context.create(
        dataclasses.replace(p, frames=args.gng_frames), args.out + "/short", progress=False
    )

    def short_obs(build_dir):
        save_npz_atomic(
            build_dir / "observation.npz",
            **{
                k: (v[: args.gng_frames] if np.ndim(v) and len(v) == args.frames else v)
                for k, v in d.items()
            },
        )

    sobs = short.runner.run("observe/short", {"n": args.gng_frames, "src": obs.key}, short_obs)
    probe = {}
    for method in ("gng", "cgng", "bcgng"):
        for qe in p.qe_sweep:
            r = run.track(short, sobs, args.object, p.seed, method, qe)
            probe[f"{method}@{qe:g}"] = {
                "ms_per_frame": r.info["ms_per_frame"],
                "build_s": r.build_seconds,
                "nodes_mean": r.info["nodes_mean"],
            }
    out["runtime_probe"] = probe

    # training step time at batch 1, thesis-size models, on this trajectory's graphs
    data = importlib.import_module("deformjax.dynamics.data")
    train_mod = importlib.import_module("deformjax.dynamics.training")
    models = importlib.import_module("deformjax.dynamics.models")
    # validation needs a trajectory of its own (a split may not share one): the second one
    tr2 = run.track(ctx, obs2, args.object, p.seed + 1, "bcgng", p.qe_max)
    out["track_bcgng_second_s"] = tr2.build_seconds
    ds = data.build_dataset(
        [run.load_track(tr), run.load_track(tr2)], split={"train": [0], "val": [1], "test": []}
    )
    steps = {}
    for model in ("in", "propnet"):
        cfg = models.ModelConfig.thesis(model)
        n = args.train_steps
        tcfg = train_mod.TrainConfig(epochs=1, batch_size=1, max_train_samples=n, steps_per_call=64)
        warm = dataclasses.replace(tcfg, max_train_samples=64)  # compile outside the timed runs
        train_mod.train(
            ds, cfg, warm, out_dir=f"{args.out}/train_probe_{model}_warm", progress=False
        )
        t1 = time.perf_counter()
        train_mod.train(
            ds, cfg, tcfg, out_dir=f"{args.out}/train_probe_{model}_{n}", progress=False
        )
        first = time.perf_counter() - t1
        t1 = time.perf_counter()
        tcfg2 = dataclasses.replace(tcfg, max_train_samples=2 * n)
        train_mod.train(
            ds, cfg, tcfg2, out_dir=f"{args.out}/train_probe_{model}_{2 * n}", progress=False
        )
        second = time.perf_counter() - t1
        # the difference of two runs removes compilation and set-up; validation covers the
        # second trajectory's graphs in both
        steps[model] = {
            "ms_per_step_b1": 1e3 * (second - first) / n,
            "setup_s": max(0.0, 2 * first - second),
            "run_s": [first, second],
        }
    out["train_probe"] = steps

    objects, trajs, samples = len(thesis.objects), thesis.trajectories, 16 * (thesis.frames - 1)
    per_traj = out["observe_s"] + out["track_bcgng_s"]
    runtime_study = sum(v["ms_per_frame"] for v in probe.values()) / 1e3 * thesis.frames
    train_s = sum(
        objects * thesis.epochs * samples * s["ms_per_step_b1"] / 1e3 + objects * s["setup_s"]
        for s in steps.values()
    )
    val_s = (
        0.1 * train_s
    )  # 2 x 799 validation graphs per epoch in batches of 64: small beside training
    proj = {
        "observe_and_track_s": objects * trajs * per_traj,
        "runtime_study_s": objects * runtime_study,
        "training_s": train_s + val_s,
    }
    proj["total_h"] = sum(proj.values()) / 3600
    out["thesis_projection"] = proj
    out["bench_wall_s"] = time.perf_counter() - t0
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

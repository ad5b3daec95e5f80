"""Where the error comes from: the relational model trained on the tracked nodes vs on the material
(prints JSON; thesis Section 4.5's open question).

The same trajectories twice: (a) the tracked BC-GNG nodes (the dataset ``deformjax reproduce``
builds) and (c) the material itself: for every node present on frame 0 the ground-truth particle
nearest to it there, followed through the trajectory, with the tracker's frame-0 graph as the
edges (held) and the same fingertips, so the graph construction is the same and only the reference
changes. Each is trained with the same settings and scored on its own test trajectory by contact /
rest phase beside v = 0 (:mod:`deformjax.dynamics.scoring`), the tracked one also against the
material.

    nice -n 10 python experiments/material_vs_tracks.py --stages runs/quick/stages \\
        --object small_sponge --out runs/material [--epochs 30]
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import shutil

import numpy as np


def _one(pattern: str) -> str:
    files = sorted(glob.glob(pattern))
    if not files:
        raise FileNotFoundError(f"nothing matches {pattern}; run `deformjax reproduce` first")
    return files[0]


def material_tracks(tracks, particles: np.ndarray):
    """``tracks`` with each frame-0 node replaced by its nearest particle, carried along."""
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
    return Tracks(**{**fields, "positions": pos, "node_mask": mask, "adjacency": adj.copy()})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--stages", required=True, help="a reproduce run's stages/ folder")
    ap.add_argument("--object", default="small_sponge")
    ap.add_argument("--method", default="bcgng-qe0.005")
    ap.add_argument("--out", required=True)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--period", type=int, default=50)
    args = ap.parse_args(argv)
    from deformjax import dynamics
    from deformjax.dynamics import scoring
    from deformjax.tracks import load_tracks

    tracked = dynamics.load_dataset(_one(f"{args.stages}/dataset/{args.object}/*/dataset.npz"))
    seeds = sorted(os.listdir(f"{args.stages}/observe/{args.object}"))
    particles = [
        np.load(_one(f"{args.stages}/observe/{args.object}/{s}/*/observation.npz"))["particles"]
        for s in seeds
    ]
    tracks = [
        load_tracks(_one(f"{args.stages}/track/{args.object}/{s}/{args.method}/*/tracks.npz"))
        for s in seeds
    ]
    material = dynamics.build_dataset(
        [material_tracks(t, p) for t, p in zip(tracks, particles, strict=True)],
        tracked.graph_cfg,
        split=tracked.split,
    )
    rows = {}
    for name, ds in (("tracked", tracked), ("material", material)):
        out = os.path.join(args.out, name)
        shutil.rmtree(out, ignore_errors=True)
        cfg = dynamics.TrainConfig(epochs=args.epochs, batch_size=8)
        dynamics.train(ds, dynamics.ModelConfig.relational(), cfg, out, progress=False)
        model = dynamics.load_model(out)
        test = [ds.trajectories[i] for i in ds.split["test"]]
        parts = [particles[i] for i in ds.split["test"]]
        row = {}
        for period in (args.period, test[0].positions.shape[0]):
            res = dynamics.rollout_dataset(
                model.model_cfg, model.params, model.normalisation, ds, "test", period
            )
            row[str(period)] = scoring.score_rollouts(res, test, period, ds.graph_cfg, parts)
            row[f"{period}_horizon_1mm_frames"] = [r.horizon_frames for r in res]
        rows[name] = row
    print(json.dumps({"epochs": args.epochs, "stages": args.stages, "trained_on": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""1 mm horizons of a trained model beside two model-free references (prints JSON).

The thesis' horizon (Section 4.4.1, Figure 4.9) is the frame at which a free-running rollout from
frame 0 first leaves 1 mm RMSE. On tracked data that number also measures the tracker: while its
nodes still settle on the resting object, the graph moves although the object does not. This
script puts the model's horizons next to those of

* ``zero``: every node stays where it was last observed (v = 0), and
* ``labels``: the labels themselves integrated with Eq. 4.2 (the floor: the difference between
  the Savitzky-Golay velocities and the observed positions),

per segment: with observation period T the rollout restarts from the observed graph at frames
0, T, 2T, ...; each segment's horizon is the number of frames after its observation until the
RMSE first exceeds 1 mm (``">n"``: never within the segment). Test trajectories by default.

    python experiments/rollout_horizons.py MODEL_DIR DATASET.npz [--split test] [-T 100 800]
    [--which last]
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from deformjax.dynamics.rollouts import THRESHOLD_M, horizon


def segment_horizons(rmse_m: np.ndarray, period: int) -> list:
    """Per segment of ``period`` frames: frames after the observation until RMSE > 1 mm."""
    r = np.asarray(rmse_m, np.float64)
    out = []
    for start in range(0, len(r) - 1, period):
        seg = r[start : start + period + 1]  # seg[0]: the observed frame
        h = horizon(np.concatenate([[0.0], seg[1:]]), THRESHOLD_M)
        out.append(h if h is not None else f">{len(seg) - 1}")
    return out


def reference_rmse(traj, period: int, kind: str) -> np.ndarray:
    """RMSE per frame [T] of a model-free rollout (``zero`` or ``labels``) against the
    observations.
    """
    x = np.asarray(traj.positions, np.float64)
    v = np.asarray(traj.velocities, np.float64)
    mask = np.asarray(traj.node_mask, bool)
    M, dt = int(traj.num_object), float(traj.dt_s)
    pred = np.empty_like(x[:, :M])
    pred[0] = x[0, :M]
    for t in range(len(x) - 1):  # frame t predicts frame t+1
        state = x[t, :M] if t % period == 0 else pred[t]  # a fresh observation every T frames
        pred[t + 1] = state if kind == "zero" else state + dt * v[t + 1, :M]  # labels: Eq. 4.2
    present = mask[:, :M] & mask[(np.maximum(np.arange(len(x)) - 1, 0) // period) * period, :M]
    err = ((pred - x[:, :M]) ** 2).sum(-1) * present
    return np.sqrt(err.sum(1) / np.maximum(present.sum(1), 1))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", help="output folder of `deformjax train`")
    p.add_argument("dataset", help="dataset file of `deformjax build-dataset`")
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument("-T", "--period", type=int, nargs="+", default=[100, 800])
    p.add_argument(
        "--which",
        default="best",
        choices=("best", "last"),
        help="checkpoint: lowest validation MSE (the thesis' selection) or the last epoch",
    )
    a = p.parse_args(argv)

    from deformjax.dynamics import load_dataset, load_model, rollout

    model = load_model(a.model, a.which)
    ds = load_dataset(a.dataset)
    out = {
        "model": a.model,
        "which": a.which,
        "epoch": model.best_epoch if a.which == "best" else model.epoch,
        "dataset": a.dataset,
        "split": a.split,
        "threshold_m": THRESHOLD_M,
        "trajectories": [],
    }
    for i in ds.split[a.split]:
        traj = ds.trajectories[i]
        entry = {"source": ds.sources[i], "by_period": {}}
        for T in a.period:
            r = rollout(
                model.model_cfg,
                model.params,
                model.normalisation,
                traj,
                T=T,
                graph_cfg=model.graph_cfg,
            )
            if T == 1:  # every segment is one frame long
                entry["by_period"]["1"] = {
                    "model_rmse_mean_m": float(np.nanmean(r.rmse_m[1:])),
                    "zero_rmse_mean_m": float(reference_rmse(traj, 1, "zero")[1:].mean()),
                    "labels_rmse_mean_m": float(reference_rmse(traj, 1, "labels")[1:].mean()),
                }
                continue
            entry["by_period"][str(T)] = {
                "model": segment_horizons(r.rmse_m, T),
                "zero": segment_horizons(reference_rmse(traj, T, "zero"), T),
                "labels": segment_horizons(reference_rmse(traj, T, "labels"), T),
                "model_rmse_mean_m": float(np.nanmean(r.rmse_m[1:])),
                "model_diverged_frame": r.diverged_frame,
            }
        out["trajectories"].append(entry)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

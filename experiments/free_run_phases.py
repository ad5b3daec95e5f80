"""Where a free run leaves the material: the relational model's 800-frame free run split by
phase of the hand, rigid drift against deformation, and what moves a still object (prints JSON).

A free run observes the object once, at frame 0, and the fingertips in every frame (thesis
Section 4.4.1 with T = the trajectory's length). Its error against the material (the nodes'
k = 8 particle anchors from frame 0, :func:`deformjax.dynamics.scoring.material_reference`) is
split by the frame's phase of the hand, decided on the observed trajectory:

* ``still``: before any fingertip moves (Savitzky-Golay speed above ``scoring.MOVING_MPS``) or
  comes within the dataset's contact radius (the thesis' 2.3 cm) of a present node;
* ``approach``: a fingertip has moved, none has yet come within the radius;
* ``contact``: from the first frame a fingertip is within the radius to the last;
* ``release``: after the last such frame.

Per phase, pooled over a split's trajectories (``--table`` prints them as markdown):

* the mean RMSE against the material beside v = 0's, and its growth over the phase (the RMSE at
  the phase's last frame minus that at the frame before its first, mean over trajectories);
* the *rigid* part of the error: the norm of the nodes' mean error (the predicted centroid minus
  the material's) and, per frame, its share of the squared RMSE (RMSE^2 = |mean error|^2 +
  the deformation's mean square, exactly); the material's centroid displacement from frame 0
  beside the model's;
* the predicted speed: the mean over nodes of |x(t) - x(t-1)| / dt in the free run, and the
  magnitude of the nodes' mean velocity (the rigid part), beside the material anchors' speed;
  the one-step speed (a fresh observation every frame, so on the observed inputs: whether a
  still object's prediction is a bias of the model or the free run's own feedback); the frames
  of the approach with an active contact edge of the model (its radius,
  ``ModelConfig.contact_radius_factor`` times the dataset's, from the free run's positions);
* the model on the still object's state (:func:`velocity_gains`): its velocity with a zero
  history (a bias), how much of a rigid velocity and of one drawn per node written into the
  history it carries on, and how it answers a rigid shift of the whole object from its rest
  place (pulled back or pushed on);
* ``no_contact_edges`` / ``radius_1x``: the same free run with the model's contact radius
  shrunk to nothing, or to the dataset's, at rollout time (the trained weights unchanged): if
  the still and approach error goes with the contact edges, the edges drive it.

    nice -n 10 python experiments/free_run_phases.py --stages runs/thesis_ss/stages \\
        --object small_sponge --trained 0.5mm/s=runs/s24_h1_noise0.0005/bcgng_flow \\
        --trained 0.3mm/s=runs/s24_h1_thesis/bcgng_flow > out.json
    python experiments/free_run_phases.py --table out.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

PHASES = ("still", "approach", "contact", "release")
COUNTERFACTUALS = {"no_contact_edges": 1e-9, "radius_1x": None}  # None: the dataset's radius


def phases(traj, graph_cfg) -> tuple[np.ndarray, dict]:
    """[T] phase index (into :data:`PHASES`; frame 0: -1) and the phase boundaries of the
    observed trajectory ``traj`` (module docstring)."""
    from deformjax.dynamics import graph as G
    from deformjax.dynamics import scoring

    layout = traj.layout.with_settings(graph_cfg)
    M, C = layout.num_object, layout.num_contact
    pos, mask = np.asarray(traj.positions, np.float64), np.asarray(traj.node_mask, bool)
    tips = pos[:, M : M + C]
    d2 = np.sum((tips[:, :, None] - pos[:, None, :M]) ** 2, axis=-1)
    touching = ((d2 < layout.contact_radius**2) & mask[:, None, :M]).any(axis=(1, 2))
    speed = np.linalg.norm(G.savgol_velocities(tips, float(traj.dt_s), graph_cfg), axis=-1)
    moving = (speed > scoring.MOVING_MPS).any(axis=1)
    T = len(pos)
    first_touch = int(np.argmax(touching)) if touching.any() else T
    last_touch = int(T - 1 - np.argmax(touching[::-1])) if touching.any() else T
    first_move = int(np.argmax(moving | touching)) if (moving | touching).any() else T
    t = np.arange(T)
    phase = np.select(
        [t < first_move, t < first_touch, t <= last_touch], [0, 1, 2], default=3
    ).astype(int)
    phase[0] = -1
    bounds = {"first_move": first_move, "first_touch": first_touch, "last_touch": last_touch}
    return phase, bounds


def frame_errors(pred: np.ndarray, ref: np.ndarray, scored: np.ndarray) -> dict:
    """Per frame [T]: RMSE, the norm of the mean error (rigid) over the ``scored`` nodes [T, M]
    of ``pred`` against ``ref`` [T, M, D]."""
    err = np.where(scored[..., None], pred - ref, 0.0)
    n = np.maximum(scored.sum(axis=1), 1)[:, None]
    rmse = np.sqrt((err**2).sum(axis=(1, 2)) / n[:, 0])
    mean_err = err.sum(axis=1) / n
    return {"rmse": rmse, "rigid": np.linalg.norm(mean_err, axis=-1)}


def centroid_drift(x: np.ndarray, scored: np.ndarray) -> np.ndarray:
    """[T] the norm of the scored nodes' mean displacement from frame 0."""
    d = np.where(scored[..., None], x - x[:1], 0.0)
    return np.linalg.norm(d.sum(axis=1) / np.maximum(scored.sum(axis=1), 1)[:, None], axis=-1)


def speeds(x: np.ndarray, scored: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """[T] the mean node speed |x(t) - x(t-1)| / dt and the norm of the mean velocity over the
    nodes scored at t and t-1 (frame 0: 0)."""
    v = np.zeros_like(x)
    v[1:] = (x[1:] - x[:-1]) / dt_s
    ok = scored.copy()
    ok[1:] &= scored[:-1]
    ok[0] = False
    n = np.maximum(ok.sum(axis=1), 1)
    v = np.where(ok[..., None], v, 0.0)
    return np.linalg.norm(v, axis=-1).sum(axis=1) / n, np.linalg.norm(
        v.sum(axis=1) / n[:, None], axis=-1
    )


def contact_edge_frames(pred, traj, radius: float) -> np.ndarray:
    """[T] bool: frames where a fingertip lies within ``radius`` of a predicted node."""
    M = int(traj.num_object)
    tips = np.asarray(traj.positions[:, M:], np.float64)
    mask = np.asarray(traj.node_mask[:, :M], bool)
    d2 = np.sum((tips[:, :, None] - pred[:, None]) ** 2, axis=-1)
    return ((d2 < radius**2) & mask[:, None]).any(axis=(1, 2))


def velocity_gains(model, traj, graph_cfg, frame: int = 10, speed_mps: float = 5e-4, seed=0):
    """What the model does with a still object's state, on the observed graph of ``frame``
    (before the fingers move), with every history slot of every present object node set to a
    velocity u and every object node moved by a displacement d from its observed position
    (the rest shape stays the observed one):

    * ``bias_mps``: the norm of the nodes' mean predicted velocity with u = 0, d = 0;
    * ``rigid`` / ``per_node``: the change of the prediction from u = 0 projected on u, over
      |u|^2 (1: a motion in the history is kept, 0: dropped, < 0: turned back); ``rigid``: one
      u of ``speed_mps`` along each axis in turn (the mean of the three), ``per_node``: an
      independent Gaussian u per node (std ``speed_mps`` per axis, seeded), pooled over nodes;
    * ``displacement_per_s``: the change of the nodes' mean predicted velocity when the whole
      object is moved rigidly by d (1 mm along each axis in turn), projected on d, over |d|^2
      (1/s; < 0: pulled back to the rest place, > 0: pushed further from it)."""
    import jax.numpy as jnp

    from deformjax.dynamics import graph as G
    from deformjax.dynamics import rollouts

    cfg = model.model_cfg
    view = rollouts.model_trajectory(cfg, rollouts._as_trajectory(traj, graph_cfg))
    M, T, D = view.layout.num_object, view.num_frames, view.layout.dim
    fresh = rollouts._fresh(view, frame)
    present = np.asarray(fresh.node_mask[:M], bool)
    velocity = rollouts.ModelVelocity(cfg)
    norm = G.Normalisation(*[jnp.asarray(x) for x in model.normalisation])
    args = velocity.prepare((model.params, norm))

    def predict(u, d=np.zeros(3)):  # u [M, D]: the object nodes' history, every slot
        hist = np.array(fresh.history)
        hist[:M] = np.where(present[:, None, None], u[:, None, :], 0.0)
        pos = np.array(fresh.positions)
        pos[:M] += d
        state = fresh._replace(history=jnp.asarray(hist), positions=jnp.asarray(pos))
        _, g = rollouts._observe(state, frame, view, T)
        return np.asarray(velocity(args, g, frame), np.float64)[:M][present]

    zero = np.zeros((M, D))
    v0 = predict(zero)
    rigid, shifted = [], []
    for axis in range(D):
        u = np.zeros((M, D))
        u[:, axis] = speed_mps
        rigid.append(float((predict(u) - v0).mean(axis=0)[axis] / speed_mps))
        d = np.zeros(D)
        d[axis] = 1e-3
        shifted.append(float((predict(zero, d) - v0).mean(axis=0)[axis] / 1e-3))
    u = np.random.default_rng(seed).normal(0.0, speed_mps, (M, D))
    dv = predict(u) - v0
    return {
        "bias_mps": float(np.linalg.norm(v0.mean(axis=0))),
        "rigid": float(np.mean(rigid)),
        "rigid_axes": rigid,
        "per_node": float(np.sum(dv * u[present]) / np.sum(u[present] ** 2)),
        "displacement_per_s": float(np.mean(shifted)),
        "displacement_axes": shifted,
    }


def trajectory_frames(model, traj, parts, graph_cfg) -> dict:
    """Every per-frame series of one trajectory (module docstring)."""
    from deformjax import dynamics
    from deformjax.dynamics import scoring

    T = traj.num_frames
    M = int(traj.num_object)
    dt = float(traj.dt_s)
    obs = np.asarray(traj.positions[:, :M], np.float64)
    mask = np.asarray(traj.node_mask[:, :M], bool)
    scored = mask & mask[:1]
    ref = scoring.material_reference(obs, mask, parts, T, 8)
    cfg = model.model_cfg

    def run(model_cfg, period):
        res = dynamics.rollout(
            model_cfg, model.params, model.normalisation, traj, period, graph_cfg
        )
        return np.asarray(res.positions, np.float64)

    free = run(cfg, T)
    one = run(cfg, 1)
    phase, bounds = phases(traj, graph_cfg)
    e = frame_errors(free, ref, scored)
    e0 = frame_errors(np.broadcast_to(obs[:1], obs.shape), ref, scored)
    sp, sp_rigid = speeds(free, scored, dt)
    sp_mat, sp_mat_rigid = speeds(ref, scored, dt)
    # one step from the observation of frame t-1: x(t) - obs(t-1)
    one_v = np.zeros(T)
    step_ok = mask[1:] & mask[:-1]
    d = np.linalg.norm(one[1:] - obs[:-1], axis=-1) / dt
    one_v[1:] = np.where(step_ok, d, 0).sum(axis=1) / np.maximum(step_ok.sum(axis=1), 1)
    radius = traj.layout.with_settings(graph_cfg).contact_radius * cfg.contact_radius_factor
    out = {
        "phase": phase,
        "bounds": bounds,
        "rmse": e["rmse"],
        "rigid": e["rigid"],
        "rmse_v0": e0["rmse"],
        "drift": centroid_drift(free, scored),
        "drift_material": centroid_drift(ref, scored),
        "speed": sp,
        "speed_rigid": sp_rigid,
        "speed_material": sp_mat,
        "speed_material_rigid": sp_mat_rigid,
        "speed_one_step": one_v,
        "model_edges": contact_edge_frames(free, traj, radius),
    }
    out["gains"] = velocity_gains(model, traj, graph_cfg)
    for name, factor in COUNTERFACTUALS.items():
        f = factor if factor is not None else 1.0
        cf = run(dataclasses.replace(cfg, contact_radius_factor=f), T)
        out[name] = frame_errors(cf, ref, scored)["rmse"]
    return out


def summarise(rows: list[dict]) -> dict:
    """Per phase, pooled over the trajectories ``rows`` (:func:`trajectory_frames`)."""
    mm = 1e3
    out = {"bounds": [r["bounds"] for r in rows]}
    for k, name in enumerate(PHASES):
        sel = [r["phase"] == k for r in rows]
        n = int(sum(s.sum() for s in sel))
        if not n:
            out[name] = {"frames": 0}
            continue

        def mean(key, sel=sel):
            return float(np.mean(np.concatenate([r[key][s] for r, s in zip(rows, sel)])))

        growth = []
        for r, s in zip(rows, sel):
            idx = np.flatnonzero(s)
            if len(idx):
                growth.append(r["rmse"][idx[-1]] - r["rmse"][idx[0] - 1])
        rm2 = np.concatenate([r["rmse"][s] ** 2 for r, s in zip(rows, sel)])
        rg2 = np.concatenate([r["rigid"][s] ** 2 for r, s in zip(rows, sel)])
        edges = np.concatenate([r["model_edges"][s] for r, s in zip(rows, sel)])
        out[name] = {
            "frames": n,
            "rmse_mm": mm * mean("rmse"),
            "rmse_v0_mm": mm * mean("rmse_v0"),
            "growth_mm": mm * float(np.mean(growth)),
            "rigid_mm": mm * mean("rigid"),
            "rigid_share": float(rg2.sum() / max(rm2.sum(), 1e-30)),
            "drift_mm": mm * mean("drift"),
            "drift_material_mm": mm * mean("drift_material"),
            "speed_mmps": mm * mean("speed"),
            "speed_rigid_mmps": mm * mean("speed_rigid"),
            "speed_material_mmps": mm * mean("speed_material"),
            "speed_material_rigid_mmps": mm * mean("speed_material_rigid"),
            "speed_one_step_mmps": mm * mean("speed_one_step"),
            "model_edge_frames": float(edges.mean()),
        }
        for cf in COUNTERFACTUALS:
            out[name][f"rmse_{cf}_mm"] = mm * mean(cf)
    allf = [np.arange(len(r["rmse"])) > 0 for r in rows]
    out["all"] = {
        k: 1e3 * float(np.mean(np.concatenate([r[key][s] for r, s in zip(rows, allf)])))
        for k, key in [("rmse_mm", "rmse"), ("rmse_v0_mm", "rmse_v0")]
        + [(f"rmse_{cf}_mm", cf) for cf in COUNTERFACTUALS]
    }
    out["velocity_gain_rigid"] = float(np.mean([r["gains"]["rigid"] for r in rows]))
    out["velocity_gain_per_node"] = float(np.mean([r["gains"]["per_node"] for r in rows]))
    out["bias_at_rest_mmps"] = 1e3 * float(np.mean([r["gains"]["bias_mps"] for r in rows]))
    out["displacement_gain_per_s"] = float(
        np.mean([r["gains"]["displacement_per_s"] for r in rows])
    )
    out["gains"] = [r["gains"] for r in rows]
    first = [r["speed"][1:6] for r in rows]
    out["speed_frames_1_5_mmps"] = (1e3 * np.mean(first, axis=0)).round(4).tolist()
    out["leave_1mm_frame"] = [
        int(np.argmax(r["rmse"] > 1e-3)) if (r["rmse"] > 1e-3).any() else None for r in rows
    ]
    return out


def markdown(result: dict) -> list[str]:
    """One table per model and split: a row per phase."""
    lines = []
    for model, splits in result["models"].items():
        for split, s in splits.items():
            lines += [
                f"\n{model}, {split} (phase bounds {s['bounds']}; leaves 1 mm at "
                f"{s['leave_1mm_frame']}; first 5 frames' speed {s['speed_frames_1_5_mmps']} "
                f"mm/s; all frames {s['all']['rmse_mm']:.2f} mm, v = 0 "
                f"{s['all']['rmse_v0_mm']:.2f}, no contact edges "
                f"{s['all']['rmse_no_contact_edges_mm']:.2f}, radius 1x "
                f"{s['all']['rmse_radius_1x_mm']:.2f}; velocity gain at rest, rigid "
                f"{s.get('velocity_gain_rigid', float('nan')):.2f}, per node "
                f"{s.get('velocity_gain_per_node', float('nan')):.2f}, bias "
                f"{s.get('bias_at_rest_mmps', float('nan')):.3f} mm/s, rigid displacement "
                f"{s.get('displacement_gain_per_s', float('nan')):+.2f} /s):\n",
                "| phase | frames | RMSE mm (v = 0) | growth mm | rigid mm (share of MSE) "
                "| centroid drift mm (material) | speed mm/s, rigid (material) | one-step "
                "speed mm/s | model edges active | RMSE no contact edges / radius 1x |",
                "|" + "---|" * 10,
            ]
            for name in PHASES:
                p = s[name]
                if not p["frames"]:
                    lines.append(f"| {name} | 0 |" + " |" * 8)
                    continue
                lines.append(
                    f"| {name} | {p['frames']} | {p['rmse_mm']:.2f} ({p['rmse_v0_mm']:.2f}) "
                    f"| {p['growth_mm']:+.2f} | {p['rigid_mm']:.2f} ({p['rigid_share']:.2f}) "
                    f"| {p['drift_mm']:.2f} ({p['drift_material_mm']:.2f}) "
                    f"| {p['speed_mmps']:.2f}, {p['speed_rigid_mmps']:.2f} "
                    f"({p['speed_material_mmps']:.2f}, {p['speed_material_rigid_mmps']:.2f}) "
                    f"| {p['speed_one_step_mmps']:.2f} | {p['model_edge_frames']:.2f} "
                    f"| {p['rmse_no_contact_edges_mm']:.2f} / {p['rmse_radius_1x_mm']:.2f} |"
                )
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stages", help="a reproduce run's stages/ folder")
    ap.add_argument("--object", default="small_sponge")
    ap.add_argument("--qe-max", type=float, default=0.005, help="the tracks' QE_max (m)")
    ap.add_argument(
        "--trained",
        action="append",
        default=[],
        metavar="NAME=DIR",
        help="a finished `dynamics.train` folder trained on the flow-guided tracks; repeatable",
    )
    ap.add_argument("--splits", nargs="+", default=["val", "test"], choices=["val", "test"])
    ap.add_argument(
        "--rest-calibration",
        action="store_true",
        help="roll every model out calibrated at rest (ModelConfig.rest_calibration; the "
        "trained weights unchanged)",
    )
    ap.add_argument("--table", metavar="JSON", help="print the markdown of a finished run")
    args = ap.parse_args(argv)
    if args.table:
        try:
            result = json.loads(Path(args.table).read_text())
        except (OSError, ValueError) as err:
            ap.error(f"--table {args.table}: cannot read this run's JSON output ({err})")
        print("\n".join(markdown(result)))
        return 0
    trained = dict(t.partition("=")[::2] for t in args.trained)
    if not args.stages or not trained:
        ap.error("give --stages and at least one --trained NAME=DIR (or --table JSON)")
    for name, folder in trained.items():
        if not os.path.isfile(os.path.join(folder, "config.json")):
            ap.error(f"--trained {name}={folder}: not a finished `dynamics.train` folder")
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from material_vs_tracks import _one, flow_guided_dataset

    from deformjax import dynamics

    t0 = time.perf_counter()
    stages, obj = args.stages, args.object
    try:
        seeds = sorted(os.listdir(f"{stages}/observe/{obj}"))
        particles = [
            np.load(_one(f"{stages}/observe/{obj}/{s}/*/observation.npz"))["particles"]
            for s in seeds
        ]
        ds = flow_guided_dataset(stages, obj, args.qe_max)
    except FileNotFoundError as err:
        ap.error(f"--stages {stages} --object {obj}: {err}")
    result = {"stages": stages, "object": obj, "rest_calibration": args.rest_calibration}
    result["models"] = {}
    for name, folder in trained.items():
        model = dynamics.load_model(folder)
        if args.rest_calibration:
            cfg = dataclasses.replace(model.model_cfg, rest_calibration=True)
            model = dataclasses.replace(model, model_cfg=cfg)
        result["models"][name] = {}
        for split in args.splits:
            rows = [
                trajectory_frames(model, ds.trajectories[i], particles[i], ds.graph_cfg)
                for i in ds.split[split]
            ]
            result["models"][name][split] = summarise(rows)
            result["models"][name][split]["trajectories"] = [int(i) for i in ds.split[split]]
            print(f"{name} {split} done", file=sys.stderr, flush=True)
    result["wall_seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(result, indent=1))
    print("\n".join(markdown(result)), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

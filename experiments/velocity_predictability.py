"""How predictable is the next frame's velocity at all? Simple predictors on the relational
model's own inputs, tracked nodes and the material (prints JSON).

On the frames t where frame t+1 is a contact frame (:func:`deformjax.dynamics.scoring.
contact_frames`), the target is an object node's finite-difference velocity v(t+1)
(:func:`deformjax.dynamics.relational.with_finite_differences`, as the relational model learns
it). A predictor's score is the fraction of ``E|v(t+1)|^2`` it explains, ``1 - E|v(t+1) -
pred|^2 / E|v(t+1)|^2``: 0 is v = 0, the baseline the rollout scores use. Predictors:

* ``constant_velocity``: v(t);
* ``fingertip_past`` / ``fingertip_next``: a node inside the contact radius moves with its nearest
  fingertip's motion of the last frame (v(t)) or of the next one ((x(t+1) - x(t)) / dt), every
  other node with v(t);
* ``linear_*``: least squares fitted on the training trajectories, scored on the test ones, on a
  node's history v(t) ... v(t-H), its nearest fingertip's offset and distance and the
  fingertip's past motion (``linear_past``) and also its next motion (``linear_next``), each
  also times a Gaussian of the distance (2 cm), so that the fit can localise the push;
* with ``--model DIR`` (a trained relational model): the model's single-step prediction on the
  same frames (noise-free inputs), in the contact motion its configuration says.

Also how spiky the targets are (the share of E|v(t+1)|^2 carried by node-frames faster than
50 mm/s, and the correlation of v(t) with v(t+1)) and what the model's inputs hold on those
frames: the active contact edges per frame (at the dataset's contact radius and at twice it), and
how far the nodes that move (speed above half the RMS) are from the nearest fingertip. The two
sources are the quick preset's BC-GNG dataset and the material built from it
(``experiments/material_vs_tracks.py``).

    python experiments/velocity_predictability.py --stages runs/quick/stages \\
        [--model runs/material/material] [--model-source material]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import numpy as np

SIGMA_M = 0.02  # length of the Gaussian that localises a fingertip's push in the linear fits
SPIKE_MPS = 0.05  # a node faster than this in one frame: the "spikes" of the targets


def _frames(traj):
    """Frames t (0..T-2) whose next frame is a contact frame."""
    from deformjax.dynamics import scoring

    c = scoring.contact_frames(traj)
    return np.flatnonzero(c[1:])


def _features(fd, nxt, ts):
    """Per-node regressors [n, M, F], targets v(t+1) [n, M, D] and the label mask [n, M]."""
    M, H = fd.layout.num_object, fd.layout.history
    pos, vel, mask = (
        np.asarray(a, np.float64) for a in (fd.positions, fd.velocities, fd.node_mask)
    )
    mask = mask.astype(bool)
    tips = pos[:, M:]
    d = np.linalg.norm(pos[ts, :M, None] - tips[ts, None], axis=-1)
    near = d.argmin(-1)[..., None]
    dmin = d.min(-1)[..., None]
    hist = np.concatenate([vel[np.maximum(ts - k, 0), :M] for k in range(H + 1)], -1)
    rel = np.take_along_axis(tips[ts], near, 1) - pos[ts, :M]
    past = np.take_along_axis(vel[ts, M:], near, 1)
    ahead = np.take_along_axis(np.asarray(nxt.velocities, np.float64)[ts, M:], near, 1)
    w = np.exp(-((dmin / SIGMA_M) ** 2))
    one = np.ones_like(dmin)
    feats = {
        "hist": np.concatenate([hist, one], -1),
        "past": np.concatenate([hist, rel, dmin, past, past * w, one], -1),
        "next": np.concatenate([hist, rel, dmin, past, past * w, ahead, ahead * w, one], -1),
    }
    y = vel[ts + 1, :M]
    m = mask[ts, :M] & mask[ts + 1, :M]
    inside = dmin[..., 0] < fd.layout.contact_radius
    simple = {
        "constant_velocity": vel[ts, :M],
        "fingertip_past": np.where(inside[..., None], past, vel[ts, :M]),
        "fingertip_next": np.where(inside[..., None], ahead, vel[ts, :M]),
    }
    return feats, simple, y, m, dmin[..., 0]


def _explained(y, pred, m) -> float:
    return float(1.0 - ((y - pred) ** 2).sum(-1)[m].mean() / (y**2).sum(-1)[m].mean())


def analyse(ds, model=None) -> dict:
    """The predictors' scores on ``ds``'s test trajectories (linear fits on its training ones) and
    the input statistics (module docstring)."""
    from deformjax.dynamics import graph as G
    from deformjax.dynamics import relational

    def parts(split):
        out = []
        for i in ds.split[split]:
            tr = ds.trajectories[i]
            fd = relational.with_finite_differences(tr)
            nxt = relational.with_finite_differences(tr, "next")
            ts = _frames(tr)
            out.append((tr, fd, nxt, ts, *_features(fd, nxt, ts)))
        return out

    train, test = parts("train"), parts("test")
    row = {}
    y = np.concatenate([p[6][p[7]] for p in test])
    row["rms_target_mps"] = float(np.sqrt((y**2).sum(-1).mean()))
    for name in ("constant_velocity", "fingertip_past", "fingertip_next"):
        pred = np.concatenate([p[5][name][p[7]] for p in test])
        row[name] = _explained(y, pred, np.ones(len(y), bool))
    for name in ("hist", "past", "next"):
        X = np.concatenate([p[4][name][p[7]] for p in train])
        Y = np.concatenate([p[6][p[7]] for p in train])
        beta, *_ = np.linalg.lstsq(X, Y, rcond=None)
        Xt = np.concatenate([p[4][name][p[7]] for p in test])
        row[f"linear_{name}"] = _explained(y, Xt @ beta, np.ones(len(y), bool))
    # what the inputs hold on those frames
    tr, fd, nxt, ts, _, _, y_all, m_all, dmin = test[0]
    M, r = tr.layout.num_object, tr.layout.contact_radius

    def contact_edges(factor):
        view = fd.replace(layout=dataclasses.replace(fd.layout, contact_radius=factor * r))
        C = tr.layout.num_candidates
        return [int(np.asarray(G.observed_graph(view, int(t)).edge_mask)[-C:].sum()) for t in ts]

    edges, edges2 = contact_edges(1.0), contact_edges(2.0)
    speed = np.linalg.norm(y_all, axis=-1)
    moving = m_all & (speed > 0.5 * row["rms_target_mps"])
    tipv = np.linalg.norm(np.asarray(fd.velocities)[:, M:], axis=-1)
    ratio = tipv[ts + 1] / np.maximum(tipv[ts], 1e-3)
    v_now = np.asarray(fd.velocities, np.float64)[ts, :M][m_all]
    fast = speed[m_all] > SPIKE_MPS
    row["targets"] = {
        "node_frames_above_50mmps": float(np.mean(fast)),
        "energy_share_above_50mmps": float(
            np.sum(speed[m_all][fast] ** 2) / np.sum(speed[m_all] ** 2)
        ),
        "correlation_v_t_v_t1": float(
            np.sum(v_now * y_all[m_all]) / np.sqrt(np.sum(v_now**2) * np.sum(y_all[m_all] ** 2))
        ),
    }
    row["inputs"] = {
        "contact_radius_m": r,
        "frames": int(len(ts)),
        "frames_with_contact_edges": int(np.sum(np.asarray(edges) > 0)),
        "contact_edges_per_frame_mean": float(np.mean(edges)),
        "moving_nodes": int(moving.sum()),
        "moving_nodes_inside_radius": float(np.mean(dmin[moving] < r)),
        "frames_with_contact_edges_2x_radius": int(np.sum(np.asarray(edges2) > 0)),
        "contact_edges_per_frame_mean_2x_radius": float(np.mean(edges2)),
        "moving_nodes_inside_2x_radius": float(np.mean(dmin[moving] < 2 * r)),
        "moving_node_distance_to_fingertip_m_p10_p50_p90": np.percentile(
            dmin[moving], [10, 50, 90]
        ).tolist(),
        "fingertip_speed_next_over_last_p10_p50_p90": np.percentile(
            ratio[tipv[ts] > 0.005], [10, 50, 90]
        ).tolist(),
    }
    if model is not None:
        row["model_single_step"] = _model_single_step(model, test)
    return row


def _model_single_step(model, test) -> float:
    """Fraction of E|v(t+1)|^2 explained by the model's one-step prediction on the test frames."""
    import jax
    import jax.numpy as jnp

    from deformjax.dynamics import graph as G
    from deformjax.dynamics import models, relational

    cfg, norm = model.model_cfg, G.Normalisation(*map(jnp.asarray, model.normalisation))

    @jax.jit
    def predict(graph):
        pred = models.apply(cfg, model.params, G.normalise_graph(norm, graph))
        return relational.velocity_from_prediction(cfg, norm, graph, pred)

    ys, preds = [], []
    for tr, fd, nxt, ts, _, _, y, m, _ in test:
        seen = nxt if cfg.contact_motion == "next" else fd
        M = tr.layout.num_object
        for j, t in enumerate(ts):
            v = np.asarray(predict(G.observed_graph(seen, int(t))))[:M]
            ys.append(y[j][m[j]])
            preds.append(v[m[j]])
    y, p = np.concatenate(ys), np.concatenate(preds)
    return _explained(y, p, np.ones(len(y), bool))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--stages", required=True, help="a reproduce run's stages/ folder")
    ap.add_argument("--object", default="small_sponge")
    ap.add_argument("--model", default=None, help="a trained relational model's folder")
    ap.add_argument("--model-source", default="material", choices=("bcgng", "material"))
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from material_vs_tracks import _one, material_tracks

    from deformjax import dynamics
    from deformjax.tracks import load_tracks

    st, obj = args.stages, args.object
    tracked = dynamics.load_dataset(_one(f"{st}/dataset/{obj}/*/dataset.npz"))
    seeds = sorted(os.listdir(f"{st}/observe/{obj}"))
    particles = [
        np.load(_one(f"{st}/observe/{obj}/{s}/*/observation.npz"))["particles"] for s in seeds
    ]
    tracks = [load_tracks(_one(f"{st}/track/{obj}/{s}/bcgng-qe0.005/*/tracks.npz")) for s in seeds]
    material = dynamics.build_dataset(
        [material_tracks(t, p) for t, p in zip(tracks, particles, strict=True)],
        tracked.graph_cfg,
        split=tracked.split,
    )
    model = dynamics.load_model(args.model) if args.model else None
    out = {}
    for name, ds in (("bcgng", tracked), ("material", material)):
        out[name] = analyse(ds, model if name == args.model_source else None)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

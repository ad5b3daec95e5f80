"""Figure: the held-out real press, predicted and tracked outlines over the real frames, and the
contour error against frame beside "nothing moves" and the flow floor (JSON on stdout).

Runs the real preset (``deformjax.pipeline.real.reproduce_real``; its stages are cached under
``RUN/stages``, so after ``deformjax reproduce --preset real`` this only scores and draws) and
writes ``RUN/figures/outlines.png`` (first, deepest and last tracked frame of the held-out press:
the label polygon in yellow, the tracked graph's outline in blue, the predicted one in red, and
dashed in the same colours the shape the silhouette IoU is judged on: frame 0's object mask
carried by that graph's motion, :func:`deformjax.evaluation.real.carried_silhouette_scores`) and
``RUN/figures/contour_error.png`` (the graph outline's contour distance and the carried shape's
IoU against frame, with "nothing moves", frame 0's mask held still, and the flow-carried labels
beside them). Prints the held-out press's summary.

``--outline-sweep`` prints instead, for every labelled recording, the contour distance (px) on
frame 0 between the tracked graph's outline and the labels for discs of 1.0, 1.5 and 2.0 x QE_max
around the nodes: how ``deformjax.pipeline.real_scores.OUTLINE_RADIUS_X_QE`` was chosen (on the
training presses' frame 0).

``--loss-by-region`` prints instead, for the held-out press of ``RUN`` (after the preset ran),
where the scored shapes of the tracked graph, the prediction and "nothing moves" lose against
the labels: each region's share of the contour distance and of the IoU loss (the dent under the
finger, the top face, the sides, the table; :func:`region_of`).

``--carry-sweep`` prints instead, for every labelled recording's tracked graph, the carried
shape's IoU and outline distance for each way of carrying frame 0's mask by the nodes' motion
(inverse-distance weights of the 4 nearest nodes; the thin-plate spline at several smoothings):
how ``deformjax.pipeline.real_scores.CARRY_SMOOTHING_X_QE2`` was chosen (on the training
presses).

    python experiments/fig_real_prediction.py                         # ../shared/real, runs/real
    python experiments/fig_real_prediction.py --test-recording plasticine_longside --run runs/real_l
    python experiments/fig_real_prediction.py --outline-sweep
    python experiments/fig_real_prediction.py --carry-sweep
    python experiments/fig_real_prediction.py --loss-by-region --run runs/real
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from deformjax.pipeline import real_scores as S
from deformjax.pipeline.real import reproduce_real
from deformjax.pipeline.real_preset import RealPreset
from deformjax.pipeline.real_recordings import choose_split, default_folder, find_recordings
from deformjax.pipeline.real_stages import frames_stage, mask0_stage, track_stage


def outline_sweep(folder, run: str, factors=(1.0, 1.5, 2.0)) -> dict:
    """Frame-0 contour distance (full-resolution px) of each labelled recording's tracked graph
    for discs of ``factors`` x QE_max (tracks from the preset's cached stages)."""
    from deformjax.evaluation import real as E
    from deformjax.io.real import label_polygon
    from deformjax.pipeline.stages import Runner
    from deformjax.tracks import load_tracks

    preset = RealPreset()
    runner = Runner(f"{run}/stages")
    out = {}
    for rec in find_recordings(folder):
        if rec.labels_px is None:
            continue
        frames = frames_stage(runner, rec, preset)
        tracks = load_tracks(track_stage(runner, rec, preset, frames, False).file("track.npz"))
        pos = S.to_full_px(tracks.positions[0], preset.scale)
        qe = float(tracks.extra["qe_max"]) / preset.scale
        poly = label_polygon(rec, 0)
        out[rec.name] = {
            f"{f:g}": E.contour_distance(
                E.graph_outline(pos, tracks.node_mask[0], tracks.adjacency[0], rec.shape, f * qe),
                poly,
            )
            for f in factors
        }
    return out


CARRY_SMOOTHINGS_X_QE2 = (0.0, 0.05, 0.5, 5.0, 15.0, 50.0)
"""The thin-plate smoothings (x QE_max squared) :func:`carry_sweep` compares."""


def carry_sweep(folder, run: str, smoothings=CARRY_SMOOTHINGS_X_QE2) -> dict:
    """For every labelled recording's tracked graph (every frame seen): the carried shape's
    IoU (mean over frames 1..T-1, deepest press) and its outline's contour distance (px), for
    the inverse-distance weights of the 4 nearest nodes and the thin-plate spline at each of
    ``smoothings`` x QE_max squared, beside frame 0's mask held still ("nothing moves", the
    same under every scheme). How
    :data:`deformjax.pipeline.real_scores.CARRY_SMOOTHING_X_QE2` was chosen (on the training
    presses)."""
    from deformjax.evaluation import real as E
    from deformjax.evaluation.tracking import frozen_graph
    from deformjax.pipeline.stages import Runner
    from deformjax.tracks import load_tracks

    preset = RealPreset()
    runner = Runner(f"{run}/stages")
    keys = ("shape_iou_mean", "shape_iou_deepest", "shape_contour_px_mean")
    out = {}
    for rec in find_recordings(folder):
        if rec.labels_px is None:
            continue
        frames = frames_stage(runner, rec, preset)
        unit = track_stage(runner, rec, preset, frames, False)
        tracks = load_tracks(unit.file("track.npz"))
        mask0 = np.load(mask0_stage(runner, rec, unit).file("mask0.npy"))
        lf = S.label_frames(rec, preset, tracks, mask0)
        deep = S.deepest_index(lf)
        qe2 = (float(tracks.extra["qe_max"]) / preset.scale) ** 2
        schemes = {"idw_k4": E.Carry("idw", k=4)}
        schemes.update(
            {f"thin_plate_{f:g}": E.Carry("thin_plate", smoothing_px2=f * qe2) for f in smoothings}
        )
        row = {}
        for name, how in schemes.items():
            s = E.summarise(
                S.graph_series(lf._replace(carry=how), lf.positions, lf.node_mask, lf.adjacency),
                deep,
            )
            row[name] = {k: s[k] for k in keys}
        held, held_mask = frozen_graph(lf.positions, lf.node_mask)
        adj = np.repeat(lf.adjacency[:1], len(lf.ids), axis=0)
        s = E.summarise(S.graph_series(lf, held, held_mask, adj), deep)
        row["nothing_moves"] = {k: s[k] for k in keys}
        out[rec.name] = row
    return out


REGIONS = ("dent", "top", "sides", "table")


def region_of(points, box, pusher_x: float, ball_r: float) -> np.ndarray:
    """The region of each point ``[n,2]`` (full-resolution px) of a press, from frame 0's label
    polygon's bounding box ``(x0, y0, x1, y1)`` and the pusher's x and ball radius: ``dent``
    within 2 ball radii of the pusher's x in the upper 60 % of the box, else ``table`` in its
    lowest fifth, else ``sides`` in its outer eighths, else ``top``."""
    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    x, y = points[:, 0], points[:, 1]
    out = np.full(len(points), "top", dtype=object)
    out[(x < x0 + 0.12 * w) | (x > x1 - 0.12 * w)] = "sides"
    out[y > y1 - 0.2 * h] = "table"
    out[(np.abs(x - pusher_x) < 2 * ball_r) & (y < y0 + 0.6 * h)] = "dent"
    return out


def loss_by_region(folder, run: str, test: str | None) -> dict:
    """Where the held-out press's scored shapes (:func:`deformjax.pipeline.real_scores.
    scored_shapes`: frame 0's mask carried by each graph, the pusher left out) lose against the
    labels, by :func:`region_of`: each region's share of the contour distance (half the sum
    over the region of both directed distances, over each contour's sample count: the shares add
    up to the frame's contour distance) and of the IoU loss (false-positive and false-negative
    pixels over the union: they add up to 1 - IoU), mean over frames 1..T-1 and at the deepest
    press, for the tracked graph, the prediction (``RUN/predicted.npy``) and "nothing moves"."""
    from deformjax.evaluation import real as E
    from deformjax.evaluation.tracking import frozen_graph
    from deformjax.pipeline.stages import Runner
    from deformjax.tracks import load_tracks

    preset = RealPreset(test_recording=test)
    runner = Runner(f"{run}/stages")
    recs = find_recordings(folder)
    held, _ = choose_split(recs, test)
    if held.labels_px is None:
        raise SystemExit(
            f"fig_real_prediction: {held.name} has no contour labels, so its loss cannot be "
            f"split by region; hold out a labelled press (--test-recording)"
        )
    frames = frames_stage(runner, held, preset)
    unit = track_stage(runner, held, preset, frames, False)
    tracks = load_tracks(unit.file("track.npz"))
    mask0 = np.load(mask0_stage(runner, held, unit).file("mask0.npy"))
    lf = S.label_frames(held, preset, tracks, mask0)
    T, deep = len(lf.ids), S.deepest_index(lf)
    pos0, mask_held = frozen_graph(lf.positions, lf.node_mask)
    graphs = {"tracked": (lf.positions, lf.node_mask), "nothing_moves": (pos0, mask_held)}
    pred_file = Path(run) / "predicted.npy"
    if pred_file.is_file():  # full-resolution px, the first M' slots
        pred = np.load(pred_file)
        pred = np.concatenate([pred, pos0[:, pred.shape[1] :]], axis=1)
        graphs["predicted"] = (pred, np.repeat(lf.node_mask[:1], T, axis=0))
    (bx0, by0), (bx1, by1) = lf.polygons[0].min(0), lf.polygons[0].max(0)
    box = (bx0, by0, bx1, by1)
    out = {"test_recording": held.name, "deepest_frame": int(lf.ids[deep]), "series": {}}
    for name, (p, m) in graphs.items():
        outlines = S.scored_shapes(lf, p, m, range(T))
        per = {f"contour_{r}": np.full(T, np.nan) for r in REGIONS}
        per.update({f"{k}_{r}": np.full(T, np.nan) for k in ("fp", "fn") for r in REGIONS})
        for t in range(1, T):
            fx = lf.finger[t, 0] if lf.finger is not None else 0.5 * (bx0 + bx1)
            lab, got = E.sample_contour(lf.polygons[t]), E.sample_contour(outlines[t])
            d_lab = E.distance_to_contour(lab, outlines[t])
            d_got = E.distance_to_contour(got, lf.polygons[t])
            r_lab = region_of(lab, box, fx, held.finger_radius_px)
            r_got = region_of(got, box, fx, held.finger_radius_px)
            for r in REGIONS:
                per[f"contour_{r}"][t] = 0.5 * (
                    d_lab[r_lab == r].sum() / len(lab) + d_got[r_got == r].sum() / len(got)
                )
            if lf.masks[t] is None:
                continue
            shape = E.contours_pixels(outlines[t], lf.shape)
            wrong_y, wrong_x = np.nonzero(shape ^ lf.masks[t])
            union = (shape | lf.masks[t]).sum()
            where = region_of(np.stack([wrong_x, wrong_y], 1), box, fx, held.finger_radius_px)
            fp = shape[wrong_y, wrong_x]
            for r in REGIONS:
                per[f"fp_{r}"][t] = ((where == r) & fp).sum() / union
                per[f"fn_{r}"][t] = ((where == r) & ~fp).sum() / union
        out["series"][name] = E.summarise(per, deep)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--folder", default=None, help="real recordings (default ../shared/real)")
    p.add_argument("--run", default="runs/real", help="the preset's output folder")
    p.add_argument("--test-recording", default=None, help="the held-out press")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--outline-sweep", action="store_true", help="see the module docstring")
    p.add_argument("--carry-sweep", action="store_true", help="see the module docstring")
    p.add_argument("--loss-by-region", action="store_true", help="see the module docstring")
    args = p.parse_args(argv)
    folder = args.folder or default_folder()
    if args.loss_by_region:
        out = loss_by_region(folder, args.run, args.test_recording)
        print(json.dumps({"experiment": "loss_by_region", **out}, indent=2))
        return 0
    if args.carry_sweep:
        sweep = carry_sweep(folder, args.run)
        print(json.dumps({"experiment": "carry_sweep", "tracked": sweep}, indent=2))
        return 0
    if args.outline_sweep:
        sweep = outline_sweep(folder, args.run)
        print(json.dumps({"experiment": "outline_sweep", "contour_px_frame0": sweep}, indent=2))
        return 0
    metrics = reproduce_real(
        folder,
        args.run,
        RealPreset(test_recording=args.test_recording),
        progress=not args.no_progress,
    )
    held = metrics["test_recording"]
    if held not in metrics["scores"]:
        print(
            f"fig_real_prediction: {held} has no contour labels, so no figure of its scores; "
            f"its report: {args.run}/report.md",
            file=sys.stderr,
        )
        return 2
    out = {
        "experiment": "fig_real_prediction",
        "test_recording": held,
        "train_recordings": metrics["train_recordings"],
        "prediction": metrics["prediction_note"],
        "deepest_frame": metrics["scores"][held]["deepest_frame"],
        "summary": metrics["scores"][held]["summary"],
        "figures": metrics["figures"],
        "wall_seconds": metrics["wall_seconds"],
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Experiment: what improves the free-running prediction of a held-out real press (JSON on
stdout), measured over several training seeds against "nothing moves" on the same frames.

Each variant is a set of :class:`~deformjax.pipeline.real_preset.RealPreset` fields (model size,
mirror augmentation, training noise, epochs, history, ...). For every variant and seed a model
is trained exactly as the real preset trains it
(:func:`~deformjax.pipeline.real_dynamics.training_parts`,
:func:`~deformjax.pipeline.real_dynamics.model_config`,
:func:`~deformjax.pipeline.real_dynamics.train_and_roll_out`: the training presses, whole or
their first three quarters as ``train_whole`` says, with the copies the variant asks for; their
last quarters keep the epoch) and rolled out free-running from frame 0 of a test press, with only
the pusher known.

Folds (``--folds``):

* ``heldout`` -- the preset's split: train on the other presses of the object, test on the
  held-out press (``--test-recording``, default ``plasticine_centre``). Reported, never used to
  choose a variant.
* ``lopo`` -- leave one training press out: train on all training presses but one, test on that
  one (every training press in turn). Only training presses are used: this is the score a
  variant is chosen by.

Each seed trains one model (the preset's ``ensemble`` field is not used here: the spread over
seeds is what is measured). For each (variant, fold, test press) the JSON gives the contour
distance (full-resolution px, mean over frames 1..T-1 and at the deepest press), the graph
silhouette's IoU at the deepest press and, where frame 0's mask is known, the carried shape's
IoU and outline distance (:func:`deformjax.pipeline.real_scores.graph_series`), per seed and as
mean / standard deviation over the seeds, and for the mean of the seeds' rollouts (what the preset
predicts) and, with three seeds or more, their coordinate-wise median, with "nothing moves"
(frame 0's graph held still) beside them and the ratios.
Variants that differ only in the constraints (``CONSTRAINTS``: the table and the pusher's ball,
on the rollout's output or inside its step, the ball's push spread to the neighbours, and rest
without contact) or in the rollout's steps per tracked frame (``substeps``) share their trained
models within one run; a constraint inside the step, or other steps, roll the shared model out
again. ``--ensemble-sizes N ...`` also scores the mean of the first N
seeds' rollouts (an ensemble of N beside that of all the seeds).

The baselines without learning are the variants with ``model=zero`` (:data:`ZERO`): zero
velocities rolled out with the variant's constraints inside the step
(:func:`deformjax.pipeline.real_dynamics.kinematic_rollout`) and scored as a prediction is. With
``table=off,pusher_ball=off`` that is "nothing moves"; with the preset's ball in the step, the
nodes inside the pusher's ball pushed onto its surface every frame (a kinematic plastic dent);
with ``pusher_spread=K`` that push spread to the graph neighbours by K passes. They train
nothing, so every seed gives the same rollout (run them with ``--seeds 0``).
``--contact-check`` prints instead, per recording, whether the contact radius reaches the nodes
the finger pushes (:func:`contact_check`).

Tracks come from the real preset's cached stages (``--run``, as
``deformjax reproduce --preset real`` left them; a stage whose code changed is rebuilt), or
from ``--tracks DIR`` holding ``<recording>.npz`` track files.

    python experiments/real_prediction_study.py --seeds 0 1 2 --folds heldout lopo \\
        --variant preset: --variant no-mirror:mirror=false
    python experiments/real_prediction_study.py --contact-check
    python experiments/real_prediction_study.py --tracks runs/rest_real_tracks --seeds 0 \
        --variant "ball:model=zero" --variant "ball+spread8:model=zero,pusher_spread=8"
    python experiments/real_prediction_study.py --run runs/real_h3 --folds lopo \\
        --variant preset: --variant scale10:scale_by=0.1 --variant rot5:rotate_deg=5
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

import numpy as np

from deformjax.pipeline import real_scores as S
from deformjax.pipeline.real_dynamics import (
    constrained,
    kinematic_rollout,
    model_config,
    prediction_dataset,
    pusher_ball_radius,
    roll_out,
    rollout_constraints,
    tracked_frames,
    train_and_roll_out,
    train_config,
)
from deformjax.pipeline.real_preset import PRESET_MODEL_FIELDS, RealPreset
from deformjax.pipeline.real_recordings import (
    choose_split,
    default_folder,
    find_recordings,
    label_roi,
)
from deformjax.pipeline.real_stages import frames_stage, mask0_stage, track_stage


def parse_variant(text: str) -> tuple[str, dict]:
    """``name:field=value,field=value`` -> ``(name, {field: value})`` for RealPreset fields; a
    :class:`~deformjax.dynamics.ModelConfig` field that the preset does not set itself
    (``rest_strain=true``) goes into ``RealPreset.model_options``."""
    from deformjax.dynamics import ModelConfig

    name, _, body = text.partition(":")
    fields = {f.name for f in dataclasses.fields(RealPreset)} - {"model_options"}
    split = {"test_recording", "train_recordings"}  # the folds' split: --test-recording and
    fields -= split  # --train-recordings, one for every variant
    fields |= set(ROLLOUT_ONLY)
    model_fields = {f.name for f in dataclasses.fields(ModelConfig)} - set(PRESET_MODEL_FIELDS)
    out, options = {}, []
    for item in filter(None, body.split(",")):
        key, _, value = item.partition("=")
        if key in model_fields:
            options.append((key, _typed(getattr(ModelConfig.relational(), key), value)))
            continue
        if key in split:
            raise SystemExit(
                f"--variant {text!r}: {key!r} is the folds' split, the same for every variant: "
                f"give it as --{key.replace('_', '-')}"
            )
        if key not in fields:
            raise SystemExit(
                f"--variant {text!r}: {key!r} is neither a RealPreset field {sorted(fields)} "
                f"nor a ModelConfig field the preset leaves open {sorted(model_fields)}"
            )
        out[key] = _typed(ROLLOUT_ONLY.get(key, getattr(RealPreset(), key, None)), value)
    if options:
        out["model_options"] = tuple(options)
    return name, out


def _typed(default, value: str):
    """``value`` in the type of ``default`` (bool: 1 / true / yes)."""
    if isinstance(default, bool):
        return value.lower() in ("1", "true", "yes")
    if isinstance(default, int):
        return int(value)
    if isinstance(default, float):
        return float(value)
    return value


def load_all_tracks(folder, run: str, tracks_dir: str | None) -> tuple[dict, dict, dict]:
    """``({name: recording}, {name: Tracks}, {name: frame 0's object mask})`` of every tracked
    recording (a mask only where there is one: ``<recording>_mask0.npy`` beside ``--tracks``
    files)."""
    from deformjax.pipeline.stages import Runner
    from deformjax.tracks import load_tracks

    recs = {r.name: r for r in find_recordings(folder)}
    tracks, masks = {}, {}
    if tracks_dir is not None:
        for name in recs:
            path = Path(tracks_dir) / f"{name}.npz"
            if path.is_file():
                tracks[name] = load_tracks(path)
            if (Path(tracks_dir) / f"{name}_mask0.npy").is_file():
                masks[name] = np.load(Path(tracks_dir) / f"{name}_mask0.npy")
        return recs, tracks, masks
    preset, runner = RealPreset(), Runner(f"{run}/stages")
    for name, rec in recs.items():
        try:
            label_roi(rec)
        except ValueError:
            continue
        frames = frames_stage(runner, rec, preset)
        unit = track_stage(runner, rec, preset, frames, False)
        tracks[name] = load_tracks(unit.file("track.npz"))
        masks[name] = np.load(mask0_stage(runner, rec, unit).file("mask0.npy"))
    return recs, tracks, masks


CONSTRAINTS = ("rest_without_contact", "table", "pusher_ball", "pusher_spread", "substeps")
"""RealPreset fields that do not change training
(:func:`deformjax.pipeline.real_dynamics.constrained`,
:func:`deformjax.pipeline.real_dynamics.rollout_constraints`, and the rollout's steps per
tracked frame, :func:`deformjax.pipeline.real_dynamics.slowed`): variants that differ only in
these share their trained models."""
ROLLOUT_ONLY = {"rollout_rest_calibration": False}
"""Keys of a variant that are not RealPreset fields (default beside each):
``rollout_rest_calibration=true`` rolls the trained model out calibrated at rest
(``ModelConfig.rest_calibration``) while training it without (its epoch kept by uncalibrated
validation rollouts), so it shares the trained models of the variant without the key."""
ZERO = "zero"
"""``model=zero``: no model, zero velocities rolled out with the variant's constraints inside
the step (:func:`deformjax.pipeline.real_dynamics.kinematic_rollout`): the baselines without
learning."""
_MODELS: dict = {}  # training key -> the temporary folder holding the trained model
_ROLLOUTS: dict = {}  # (training key, constraints in the step, calibrated) -> positions [T, M, 2]


def predict_once(
    preset: RealPreset, tracks: dict, train: list[str], test: str, calibrated: bool = False
) -> tuple[np.ndarray, float]:
    """One model trained as the preset trains it and rolled out on ``test`` with the preset's
    constraints inside the rollout's step (those on the output not yet applied:
    :func:`deformjax.pipeline.real_dynamics.constrained`): its positions ``[T, M, 2]`` and the
    model's contact radius. A model is trained once per process for the fields that change training
    (``CONSTRAINTS`` do not) and kept in a temporary folder until the process ends; with
    ``model=zero`` (:data:`ZERO`) nothing is trained and the rollout is
    :func:`deformjax.pipeline.real_dynamics.kinematic_rollout`'s. ``calibrated``: the trained
    model rolled out calibrated at rest (:data:`ROLLOUT_ONLY`; its training unchanged)."""
    ds = prediction_dataset(preset, [(n, tracks[n]) for n in train], (test, tracks[test]))
    in_step = rollout_constraints(preset, tracks[test], "step")
    K = preset.substeps
    if preset.model == ZERO:  # no training: the same for every seed
        key = ("zero", test, repr(in_step), K)
        if key not in _ROLLOUTS:
            _ROLLOUTS[key] = tracked_frames(kinematic_rollout(ds, in_step), preset)
        return _ROLLOUTS[key], ds.graph_cfg.contact_radius * preset.contact_radius_factor
    model_cfg = model_config(preset, ds.layout)
    key = json.dumps(
        [{k: v for k, v in preset.to_dict().items() if k not in CONSTRAINTS}, train, test],
        sort_keys=True,
    )
    if key not in _MODELS:
        train_cfg = train_config(preset, preset.seed)
        _MODELS[key] = tempfile.TemporaryDirectory()
        _ROLLOUTS[key, repr(in_step), False, K] = tracked_frames(
            train_and_roll_out(ds, model_cfg, train_cfg, _MODELS[key].name, in_step), preset
        )
    rolled = (key, repr(in_step), calibrated, K)
    if rolled not in _ROLLOUTS:
        folder = _MODELS[key].name
        _ROLLOUTS[rolled] = tracked_frames(
            roll_out(ds, folder, in_step, rest_calibration=calibrated or None), preset
        )
    return _ROLLOUTS[rolled], ds.graph_cfg.contact_radius * model_cfg.contact_radius_factor


def nothing_moves(lf: S.LabelFrames) -> dict:
    """Summaries of frame 0's graph held still, scored like a prediction."""
    from deformjax.evaluation import real as E
    from deformjax.evaluation.tracking import frozen_graph

    pos, mask = frozen_graph(lf.positions, lf.node_mask)
    adj = np.repeat(lf.adjacency[:1], len(lf.ids), axis=0)
    return E.summarise(S.graph_series(lf, pos, mask, adj), S.deepest_index(lf))


KEYS = (
    "contour_px_mean",
    "contour_px_deepest",
    "iou_deepest",
    "shape_contour_px_mean",
    "shape_iou_mean",
    "shape_iou_deepest",
)


def inside_ball(positions, tracks) -> dict | None:
    """How far a rollout ``positions [T, M, 2]`` of ``tracks``' press goes into the pusher's
    ball (tracks' px, frames 1..T-1, the nodes present at frame 0): the fraction of node-frames
    inside it and the deepest a node gets below its surface. ``None`` without a ball radius."""
    try:
        radius = pusher_ball_radius(tracks)
    except ValueError:
        return None
    xy = np.asarray(tracks.fingertips)[1 : len(positions), 0, :2]
    d = np.linalg.norm(np.asarray(positions)[1:] - xy[:, None], axis=-1)
    d = d[:, np.asarray(tracks.node_mask[0])[: d.shape[1]]]  # the rollout's first M' slots
    return {
        "fraction": float(np.mean(d < radius - 1e-3)),
        "deepest_px": float(max(0.0, radius - d.min())),
    }


def contact_check(recs: dict, tracks: dict) -> dict:
    """Per tracked recording, in the tracks' pixels: the pusher's ball radius and contact
    radius, and at the deepest press the object nodes inside the contact radius and the nearest
    node's gap beyond the ball's surface (does the contact radius reach the nodes the finger
    pushes, and only those?)."""
    out = {}
    for name, tr in tracks.items():
        xy, valid, radius = S.contact_nodes(tr)
        if xy.shape[1] == 0 or not valid[:, 0].any():
            continue
        ball = recs[name].finger_radius_px * RealPreset().scale
        deep = int(np.argmax(np.linalg.norm(xy[:, 0] - xy[:1, 0], axis=-1)))
        d = np.linalg.norm(tr.positions[deep] - xy[deep, :1], axis=-1)[tr.node_mask[deep]]
        out[name] = {
            "ball_radius_px": ball,
            "contact_radius_px": radius,
            "deepest_tracked_frame": deep,
            "nodes_in_contact": int((d < radius).sum()),
            "nearest_gap_beyond_ball_px": float(d.min() - ball),
            "node_spacing_px": float(np.median(_edge_lengths(tr, deep))),
        }
    return out


def _edge_lengths(tr, t: int) -> np.ndarray:
    i, j = np.nonzero(np.triu(tr.adjacency[t] & tr.node_mask[t][:, None] & tr.node_mask[t]))
    return np.linalg.norm(tr.positions[t, i] - tr.positions[t, j], axis=-1)


def main(argv=None) -> int:
    from deformjax.evaluation import real as E

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--folder", default=None, help="real recordings (default ../shared/real)")
    p.add_argument("--run", default="runs/real", help="the preset's output folder (its stages)")
    p.add_argument("--tracks", default=None, help="a folder of <recording>.npz track files")
    p.add_argument("--test-recording", default=None, help="the held-out press (labelled)")
    p.add_argument(
        "--train-recordings",
        nargs="+",
        default=None,
        metavar="NAME",
        help="the training presses (default: the preset's choice, as deformjax reproduce "
        "--preset real makes it)",
    )
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--folds", nargs="+", choices=("heldout", "lopo"), default=["heldout", "lopo"])
    p.add_argument(
        "--variant",
        action="append",
        default=None,
        metavar="NAME:FIELD=VALUE,...",
        help="RealPreset fields of a variant (repeatable; default: the preset as it is)",
    )
    p.add_argument(
        "--ensemble-sizes",
        type=int,
        nargs="*",
        default=[],
        help="also score the mean of the first N seeds' rollouts, for each N given",
    )
    p.add_argument("--contact-check", action="store_true", help="see contact_check; no training")
    args = p.parse_args(argv)
    folder = args.folder or default_folder()
    recs, tracks, masks = load_all_tracks(folder, args.run, args.tracks)
    if args.contact_check:
        print(
            json.dumps(
                {"experiment": "contact_check", "recordings": contact_check(recs, tracks)}, indent=1
            )
        )
        return 0
    try:
        held, train = choose_split(list(recs.values()), args.test_recording, args.train_recordings)
    except ValueError as err:
        raise SystemExit(f"real_prediction_study: {err}") from None
    if held.labels_px is None:
        raise SystemExit(
            f"real_prediction_study: {held.name} has no contour labels to score against; "
            f"hold out a labelled press (--test-recording)"
        )
    train = [r.name for r in train if r.name in tracks]
    folds = []
    if "heldout" in args.folds:
        folds.append(("heldout", train, held.name))
    if "lopo" in args.folds and len(train) > 1:
        scored = [t for t in train if recs[t].labels_px is not None]  # a fold is scored
        folds += [("lopo", [n for n in train if n != t], t) for t in scored]
    label_frames = {
        t: S.label_frames(recs[t], RealPreset(), tracks[t], masks.get(t)) for _, _, t in folds
    }
    results = []
    for name, fields in map(parse_variant, args.variant or ["preset:"]):
        for fold, fold_train, test in folds:
            lf = label_frames[test]
            per_seed, raw = [], []
            preset_fields = {k: v for k, v in fields.items() if k not in ROLLOUT_ONLY}
            calibrated = fields.get("rollout_rest_calibration", False)
            for seed in args.seeds:
                preset = RealPreset(**{**preset_fields, "seed": seed})
                pred, radius = predict_once(preset, tracks, fold_train, test, calibrated)
                raw.append(pred)
                pred = constrained(preset, pred, tracks[test], radius)
                s = E.summarise(S.prediction_scores(lf, preset, pred), S.deepest_index(lf))
                per_seed.append({k: s.get(k) for k in KEYS})
            # the preset's prediction: the constrained mean of the seeds' rollouts
            mean = constrained(preset, np.mean(raw, axis=0), tracks[test], radius)
            s = E.summarise(S.prediction_scores(lf, preset, mean), S.deepest_index(lf))
            nm = nothing_moves(lf)
            first_n = {}
            for n in sorted(set(args.ensemble_sizes)):
                if 1 <= n < len(raw):
                    sub = constrained(preset, np.mean(raw[:n], 0), tracks[test], radius)
                    sn = E.summarise(S.prediction_scores(lf, preset, sub), S.deepest_index(lf))
                    first_n[str(n)] = {k: sn.get(k) for k in KEYS}
                    first_n[str(n)]["x_nothing_moves"] = (
                        sn["contour_px_mean"] / nm["contour_px_mean"]
                    )
            median = {}
            if len(raw) >= 3:  # the seeds' coordinate-wise median: robust to one seed that strays
                med = constrained(preset, np.median(raw, axis=0), tracks[test], radius)
                sm = E.summarise(S.prediction_scores(lf, preset, med), S.deepest_index(lf))
                median = {k: sm.get(k) for k in KEYS}
                median["x_nothing_moves"] = sm["contour_px_mean"] / nm["contour_px_mean"]
            row = {
                "variant": name,
                "fields": fields,
                "fold": fold,
                "train": fold_train,
                "test": test,
                "seeds": args.seeds,
                "per_seed": per_seed,
                "mean_of_rollouts": {k: s.get(k) for k in KEYS},
                "nothing_moves": {k: nm.get(k) for k in KEYS},
                "mean_of_first_n_rollouts": first_n,
                "median_of_rollouts": median,
            }
            for k in KEYS:
                v = np.array([np.nan if r[k] is None else r[k] for r in per_seed], np.float64)
                row[f"{k}_mean"] = float(np.nanmean(v)) if np.isfinite(v).any() else None
                row[f"{k}_std"] = float(np.nanstd(v)) if np.isfinite(v).any() else None
            row["contour_mean_x_nothing_moves"] = (
                row["contour_px_mean_mean"] / nm["contour_px_mean"]
            )
            row["mean_of_rollouts_x_nothing_moves"] = s["contour_px_mean"] / nm["contour_px_mean"]
            row["inside_ball"] = inside_ball(mean, tracks[test])
            row["inside_ball_before_output_constraints"] = inside_ball(
                np.mean(raw, 0), tracks[test]
            )
            results.append(row)
            print(json.dumps(row), flush=True)
    print(json.dumps({"experiment": "real_prediction_study", "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``deformjax reproduce --preset real``: the real recordings end to end, cached, scored, reported.

For a folder of real recordings (the layout of ``shared/real``, :mod:`deformjax.io.real`):

1. ``frames/<recording>`` -- every ``step``-th video frame, resized by ``scale``, written as PNG
   files with the pusher's track (``finger_position.txt`` scaled, or none) beside them;
2. ``track/<recording>`` -- ``deformjax track-video`` on those frames (flow-guided BC-GNG, graph-cut
   segmentation, the pusher from the file, else found by colour): the same command a user runs;
3. ``flow/<recording>`` -- the flow floor: the frame-0 contour labels carried by Farneback flow over
   every full-resolution frame (:func:`~deformjax.evaluation.real.flow_carried_points`);
4. ``dataset`` / ``train`` / ``rollout`` -- a 2-D graph dataset split by recording (the test press
   held out), the preset's model (default the relational model, ``ModelConfig.relational()``;
   ``in`` / ``propnet`` the thesis' models, Section 4.2) trained on it and rolled out free-running
   from frame 0 of the held-out press, only the pusher's trajectory known (the thesis' rollout,
   Section 4.4.1). Where the dynamics cannot build a dataset from the track files, these stages
   are skipped and the report says why;
5. ``mask0/<recording>`` -- frame 0's object mask, segmented as the track stage segmented it
   (:func:`~deformjax.pipeline.real_stages.first_frame_mask`): the observation a predicted
   *shape* starts from;
6. scores (:mod:`deformjax.pipeline.real_scores`, on :mod:`deformjax.evaluation.real`) of the
   predicted graph, the tracked graph, "nothing moves" (frame 0's graph held still) and the flow
   floor against the labels, in full-resolution pixels, then ``metrics.json``, ``report.md`` and
   ``figures/`` under the output folder (:mod:`deformjax.pipeline.real_report`). Each graph is
   scored by its outline's contour distance and by the IoU of the shape it predicts: frame 0's
   mask carried by its node motion (the thin-plate spline of the nodes' displacements,
   :data:`~deformjax.pipeline.real_scores.CARRY_SMOOTHING_X_QE2`), the pusher's ball and rod left
   out (:func:`~deformjax.pipeline.real_scores.graph_series`; the graph's own silhouette of
   triangles and node discs is only as fine as its node spacing, and is reported beside it).

Stages are cached under ``OUT/stages`` (:mod:`deformjax.pipeline.stages`): a second run only
scores and reports. Inputs are read, never written.

The code, one idea a module: :mod:`deformjax.pipeline.real_preset` (the settings,
:class:`~deformjax.pipeline.real_preset.RealPreset`, and why its defaults are what they are),
:mod:`deformjax.pipeline.real_recordings` (finding the recordings, the held-out split, their ROIs
and the notes on recordings that cannot be trained together), :mod:`deformjax.pipeline.real_stages`
(the frames, track, mask0 and flow stages), :mod:`deformjax.pipeline.real_dynamics` (the dataset,
training, rollouts, constraints and the baseline without learning: stage 4), then
:mod:`~deformjax.pipeline.real_scores`, :mod:`~deformjax.pipeline.real_report` and
:mod:`~deformjax.pipeline.real_figures`. This module runs them (:func:`reproduce_real`) and is the
command's entry point (:func:`main`).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from deformjax.pipeline.real_dynamics import held_out_dataset, kinematic_prediction, predict
from deformjax.pipeline.real_figures import stage_histories, write_recording_figures
from deformjax.pipeline.real_preset import RealPreset
from deformjax.pipeline.real_recordings import (
    choose_split,
    default_folder,
    find_recordings,
    label_roi,
    no_training_note,
    split_note,
    unlabelled_note,
)
from deformjax.pipeline.real_report import (
    _strict_json,
    write_figures,
    write_report,
    write_unlabelled_figures,
)
from deformjax.pipeline.real_scores import (
    against_tracks_series,
    loop_closure_px,
    recording_preset,
    score_recording,
    seed_spread,
    series_means,
    to_full_px,
)
from deformjax.pipeline.real_stages import (
    flow_stage,
    frames_stage,
    mask0_stage,
    track_stage,
    with_measured_radius,
)
from deformjax.pipeline.stages import Runner, StageError, write_json_atomic


def recordings_metrics(preset: RealPreset, recs, tracked_size: dict) -> dict:
    """``metrics["recordings"]``: frame size, scale, tracked size (``tracked_size[name]``,
    ``[W, H]`` of the frames stage) and ball radius of each recording of ``recs`` that was
    tracked (a name in ``tracked_size``); a skipped one is in ``metrics["skipped"]`` only, so
    that the report compares the sizes of the tracks the run has."""
    return {
        r.name: {
            "frame_size": list(r.frame_size),
            "track_scale": recording_preset(preset, r).scale,
            "tracked_size": tracked_size[r.name],
            "finger_radius_px": r.finger_radius_px,
            "finger_radius_source": r.finger_radius_source,
            "labels_note": getattr(r, "labels_note", None),
        }
        for r in recs
        if r.name in tracked_size
    }


def reproduce_real(
    folder: str | os.PathLike | None,
    out: str | os.PathLike,
    preset: RealPreset = RealPreset(),
    force: tuple[str, ...] = (),
    progress: bool = True,
) -> dict:
    """Run the real preset (module docstring) and write ``out/metrics.json``, ``out/report.md``
    and ``out/figures/``; returns the metrics. ``ValueError`` for a bad folder or split."""
    from deformjax.tracks import load_tracks

    t0 = time.perf_counter()
    folder = default_folder() if folder is None else Path(folder)
    recs = find_recordings(folder)
    held, train = choose_split(recs, preset.test_recording, preset.train_recordings)
    picked = list(train)
    out = Path(out)
    if out.resolve() == folder.resolve() or folder.resolve() in out.resolve().parents:
        raise ValueError(
            f"the output folder {str(out)!r} is inside the input folder; choose another"
        )
    try:
        label_roi(held)
    except ValueError as err:
        raise ValueError(f"the test recording cannot be tracked: {err}") from None
    if not train:  # said before the tracking, which still runs: its scores stand
        print(f"[real] {no_training_note(held, recs, train=picked)}; tracking and scoring only")
    elif split_note(held, train):
        print(f"[real] {split_note(held, train)}")
    for rec in recs:  # a label file that cannot be read as labels: said before any work
        if rec.labels_note:
            print(f"[real] {rec.name}: {rec.labels_note}")
    runner = Runner(out / "stages", force=force, log=print)
    tracks_by_name, track_units, skipped, tracked_size = {}, {}, {}, {}
    for rec in recs:
        try:
            label_roi(rec)
        except ValueError as err:
            skipped[rec.name] = str(err)
            continue
        if progress:
            print(f"[real] {rec.name}: frames and tracking")
        rp = recording_preset(preset, rec)
        frames = frames_stage(runner, rec, rp)
        unit = track_stage(runner, rec, rp, frames, progress)
        tracks_by_name[rec.name] = (unit.file("track.npz"), load_tracks(unit.file("track.npz")))
        track_units[rec.name] = unit
        tracked_size[rec.name] = frames.info.get("size")
    t_track = time.perf_counter() - t0
    # an assumed ball radius replaced by the one measured while tracking (scores, figures)
    recs = [
        with_measured_radius(r, tracks_by_name[r.name][1], recording_preset(preset, r).scale)
        if r.name in tracks_by_name
        else r
        for r in recs
    ]
    by_name = {r.name: r for r in recs}
    held = by_name[held.name]
    held_preset = recording_preset(preset, held)
    train = [by_name[r.name] for r in train if r.name in tracks_by_name]
    predicted, note, seed_rollouts = None, no_training_note(held, recs, skipped, picked), []
    failures = {}
    ds = None
    if train:
        ds, why = held_out_dataset(preset, held, train, tracks_by_name)
        note = why or note
    if ds is not None:
        try:
            predicted, note, seed_rollouts = predict(
                runner, preset, held, train, tracks_by_name, progress, ds
            )
        except StageError as err:  # the rest of the report still stands; the error is in it
            predicted, note = None, f"training or rollout failed: {err}"
            failures["prediction"] = str(err)
            print(f"[real] {note}")
    # the baseline without learning, on the same dataset: it needs no training, so it stands
    # where the prediction failed too
    kinematic = (
        None if ds is None else kinematic_prediction(preset, held, train, tracks_by_name, ds)
    )
    t_dyn = time.perf_counter() - t0 - t_track
    if predicted is not None:  # full-resolution px, every tracked frame of the held-out press
        out.mkdir(parents=True, exist_ok=True)
        np.save(out / "predicted.npy", to_full_px(predicted, held_preset.scale))
    scores, loop_closure, masks0 = {}, {}, {}
    for rec in recs:
        rp = recording_preset(preset, rec)
        if rec.name in tracks_by_name:
            loop_closure[rec.name] = loop_closure_px(tracks_by_name[rec.name][1], rp)
        if rec.labels_px is None or rec.name not in tracks_by_name:
            continue
        flow = np.load(flow_stage(runner, rec).file("carried.npy"))
        pred = predicted if rec.name == held.name else None
        kin = kinematic if rec.name == held.name else None
        if progress:
            print(f"[real] {rec.name}: scores")
        mask0 = np.load(mask0_stage(runner, rec, track_units[rec.name]).file("mask0.npy"))
        masks0[rec.name] = mask0
        scores[rec.name] = score_recording(
            rec, rp, tracks_by_name[rec.name][1], flow, pred, mask0, kinematic=kin
        )
    held_series = (  # the label-free comparison of a press without labels, frame by frame
        None
        if held.labels_px is not None
        else against_tracks_series(tracks_by_name[held.name][1], held_preset, predicted)
    )
    metrics = {
        "preset": "real",
        "folder": str(folder),
        "settings": preset.to_dict(),
        "test_recording": held.name,
        "train_recordings": [r.name for r in train],
        "split_note": split_note(held, train) if ds is not None else None,
        "prediction": None if predicted is None else preset.model,
        "prediction_note": note,
        "predicted_file": None if predicted is None else str(out / "predicted.npy"),
        "skipped": skipped,
        "failures": failures,
        "unscored": {} if held.labels_px is not None else {held.name: unlabelled_note(held)},
        "loop_closure_px": loop_closure,
        "against_tracks": {} if held_series is None else {held.name: series_means(held_series)},
        "seed_spread": seed_spread(
            tracks_by_name[held.name][1],
            held_preset,
            seed_rollouts,
            range(preset.seed, preset.seed + len(seed_rollouts)),
        )
        if len(seed_rollouts) > 1
        else None,
        "scores": scores,
        "recordings": recordings_metrics(preset, recs, tracked_size),
        "stages": runner.history,
        "seconds": {"tracking": t_track, "dynamics": t_dyn},
    }
    t_fig = time.perf_counter()
    metrics["figures"] = (
        write_figures(
            out / "figures",
            held,
            held_preset,
            tracks_by_name[held.name][1],
            scores[held.name],
            predicted,
            masks0.get(held.name),
        )
        if held.name in scores
        else write_unlabelled_figures(
            out / "figures",
            held,
            held_preset,
            tracks_by_name[held.name][1],
            predicted,
            held_series,
        )  # fmt: skip
        if held.name in tracks_by_name
        else []
    )
    metrics["figures"] += write_recording_figures(
        out / "figures", recs, preset, tracks_by_name, held, predicted, stage_histories(runner)
    )
    metrics["seconds"]["figures"] = time.perf_counter() - t_fig
    metrics["seconds"]["total"] = time.perf_counter() - t0
    metrics["wall_seconds"] = metrics["seconds"]["total"]
    write_json_atomic(out / "metrics.json", _strict_json(metrics))
    write_report(out / "report.md", metrics)
    return metrics


# ------------------------------------------------------------------ options, run folders, main


# Options of the synthetic presets that the real preset would otherwise ignore silently.
SYNTHETIC_ONLY = (
    "objects",
    "trajectories",
    "split",
    "frames",
    "only",
    "motion",
    "dynamics_method",
    "settle_iters",
    "min_iters",
    "normalisation",
    "lr",
    "velocity_noise",
    "multi_step",
    "select_by",
    "videos",
    "jobs",  # the real preset's trainings hold the GIL: side by side they gain nothing
)


REAL_STAGES = ("frames", "mask0", "flow", "track", "train_rollout")  # the stages' unit names
REAL_RUN_FILES = ("metrics.json", "report.md", "figures", "stages", "predicted.npy")  # in --out
REAL_RUN_MARK = "no real run's metrics.json, no stages/ of the real preset alone"


def is_real_run(path: Path) -> bool:
    """Whether ``path`` is a real preset run's folder (one it may write into again): its
    ``metrics.json`` names a test recording, or, before the first run finished, its ``stages/``
    holds this preset's stages only."""
    try:
        metrics = json.loads((path / "metrics.json").read_text())
    except (OSError, ValueError):
        metrics = None
    if isinstance(metrics, dict) and "test_recording" in metrics:
        return True
    stages = path / "stages"
    if not stages.is_dir():
        return False
    return {p.name for p in stages.iterdir() if not p.name.startswith(".")} <= set(REAL_STAGES)


def main(args) -> int:
    """``deformjax reproduce --preset real [FOLDER]`` (the arguments of
    :mod:`deformjax.commands.reproduce`)."""
    import sys

    from deformjax.commands._safety import UsageError
    from deformjax.commands.reproduce import check_force, check_out_folder

    given = [
        f"--{n.replace('_', '-')}"
        for n in SYNTHETIC_ONLY
        if getattr(args, n, None) is not None and getattr(args, n) is not False
    ]
    if given:
        print(
            f"deformjax reproduce: {', '.join(given)}: options of the synthetic presets, which "
            f"--preset real does not use; leave them out",
            file=sys.stderr,
        )
        return 2
    folder = Path(args.folder) if args.folder else default_folder()
    if args.folder is None and not folder.is_dir():
        print(
            f"deformjax reproduce: --preset real needs a folder of real recordings; "
            f"{str(folder)} does not exist, so give one: deformjax reproduce --preset real FOLDER",
            file=sys.stderr,
        )
        return 2
    preset = RealPreset(
        test_recording=args.test_recording,
        train_recordings=tuple(args.train_recordings) if args.train_recordings else None,
        model=args.model,
        **({"epochs": args.epochs} if args.epochs else {}),
    )
    out = args.out or "runs/real"
    try:
        check_force(args.force, REAL_STAGES)
        check_out_folder(out, REAL_RUN_FILES, is_real_run, REAL_RUN_MARK)
    except UsageError as err:
        print(f"deformjax reproduce: {err}", file=sys.stderr)
        return 2
    try:
        metrics = reproduce_real(
            folder, out, preset, force=tuple(args.force), progress=not args.no_progress
        )
    except ValueError as err:
        print(f"deformjax reproduce: {err}", file=sys.stderr)
        return 2
    except StageError as err:  # the message names the stage and what to do
        print(f"deformjax reproduce: {err}", file=sys.stderr)
        return 1
    figures = f"  figures: {out}/figures/" if metrics["figures"] else ""
    print(
        f"report: {out}/report.md  metrics: {out}/metrics.json{figures}  "
        f"({metrics['wall_seconds']:.0f} s)"
    )
    for name, msg in metrics["failures"].items():  # reported, and the run is not a success
        print(f"FAILED {name}: {msg}", file=sys.stderr)
    return 1 if metrics["failures"] else 0

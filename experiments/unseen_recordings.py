"""The real preset on presses it has never seen: copies of a plasticine press, scored beside it.

    python experiments/unseen_recordings.py make OUT [--runs RUNS]   # the copies, the sets
    deformjax reproduce --preset real OUT/sets/NAME --test-recording plasticine_NAME \
        --out RUNS/NAME                                     # printed by make, one per copy
    python experiments/unseen_recordings.py summary ORIG_RUN COPY_RUN ...   # JSON
    python experiments/unseen_recordings.py mirror-check ORIG_RUN MIRRORED_FOLDER   # JSON

``make`` writes five copies of ``shared/real/plasticine_centre`` with
``experiments/transform_recording.py`` under ``OUT/recordings`` (``plasticine_centremirrored``:
left to right; ``plasticine_centresmall``: 644x482; ``plasticine_centredark``: gamma 1.6, gain
0.8; ``plasticine_centretrimmed``: video frames 8..77; ``plasticine_centreslow``: every frame
twice, the press at half speed), and for each (and for the original) a
folder ``OUT/sets/NAME`` that links the copy beside the two training presses
(``plasticine_longside``, ``plasticine_shortside``), so that the preset's split (the other
recordings of the same object, the folder name's first word) trains on the same two presses
and holds out the copy. It prints the preset's command for each set, whose run folder is
``RUNS/NAME`` (``--runs``, default ``OUT/runs``).

``summary`` prints, for each run folder, the held-out press's scores (the graph outline's contour
distance, the carried shape's IoU, per point) beside "nothing moves", the kinematic baseline, the
tracked graph and the flow floor, in the held-out recording's pixels and in the original's (a
copy resized by ``f`` has its distances divided by ``f``), the ratio to "nothing moves", and the
run's seconds.

``mirror-check`` takes the original's run (its tracks, trained models and prediction under
``ORIG_RUN/stages``, the units named by the keys of its ``metrics.json["stages"]``, so that a
stage cache shared by several runs gives this run's own) and asks which part of a mirrored
copy's difference is the pipeline's:
(a) the original's tracks and prediction mirrored and scored against the mirrored recording's
labels (the scores must not move: no side is hard-coded in the scoring); (b) the trained models
rolled out on the mirrored tracks against the mirrored rollout (the learned model's own
asymmetry, beside the distance between the seeds' rollouts).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import transform_recording as X  # noqa: E402

SOURCE = "plasticine_centre"
TRAINING = ("plasticine_longside", "plasticine_shortside")
COPIES = {
    "centremirrored": {"mirror": True},
    "centresmall": {"size": (644, 482)},
    "centredark": {"gamma": 1.6, "gain": 0.8},
    "centretrimmed": {"frames": (8, 78)},
    "centreslow": {"slow": 2},
}
"""The copies of :data:`SOURCE` (``plasticine_<name>``) and their transforms."""


def make(out: Path, real_folder: Path, runs: Path | None = None) -> list[str]:
    """The copies and folder sets (module docstring); returns the preset's command for each,
    writing its run to ``runs / NAME`` (default ``out / "runs"``)."""
    out = Path(out)
    runs = out / "runs" if runs is None else Path(runs)
    commands = []
    for name, kwargs in {"orig": None, **COPIES}.items():
        sets = out / "sets" / name
        sets.mkdir(parents=True, exist_ok=True)
        for rec in TRAINING:
            _link(real_folder / rec, sets / rec)
        if kwargs is None:
            held = SOURCE
            _link(real_folder / SOURCE, sets / held)
        else:
            held = f"plasticine_{name}"
            copy = out / "recordings" / held
            if not copy.exists():
                X.transform_recording(real_folder / SOURCE, copy, **kwargs)
            _link(copy, sets / held)
        commands.append(
            f"nice -n 10 deformjax reproduce --preset real {sets} --test-recording {held} "
            f"--out {runs / name}"
        )
    return commands


def _link(target: Path, link: Path) -> None:
    if link.is_symlink() or link.exists():
        return
    os.symlink(Path(target).resolve(), link)


def summary(run: Path) -> dict:
    """The held-out press's scores of a preset run folder (module docstring)."""
    m = json.loads((Path(run) / "metrics.json").read_text())
    held = m["test_recording"]
    s = m["scores"][held]["summary"]
    rec = m.get("recordings", {}).get(held, {})
    record = Path(m["folder"]) / held / "transform.json"
    factor = 1.0
    if record.is_file():  # a resized copy: its pixels are 1 / factor of the original's
        t = json.loads(record.read_text())
        factor = t["size"][0] / t["source_size"][0]
    rows = {}
    for what in ("predicted", "kinematic", "nothing_moves", "tracked", "flow_floor"):
        if what not in s:
            continue
        row = {}
        for k, v in s[what].items():
            row[k] = v
            if "_px_" in k:
                row[k.replace("_px_", "_orig_px_")] = v / factor
        rows[what] = row
    nm, pred = s["nothing_moves"]["contour_px_mean"], s.get("predicted", {})
    return {
        "run": str(run),
        "test_recording": held,
        "frame_size": rec.get("frame_size"),
        "track_scale": rec.get("track_scale", m["settings"]["scale"]),
        "finger_radius_px": rec.get("finger_radius_px"),
        "finger_radius_source": rec.get("finger_radius_source"),
        "deepest_frame": m["scores"][held]["deepest_frame"],
        "tracked_frames": len(m["scores"][held]["frames"]),
        "x_nothing_moves": pred.get("contour_px_mean", np.nan) / nm,
        "tracked_x_nothing_moves": s["tracked"]["contour_px_mean"] / nm,
        "scores": rows,
        "seconds": m["seconds"],
        "prediction_note": m["prediction_note"],
    }


def run_unit(run: Path, name: str) -> Path:
    """The folder of the stage unit ``name`` (e.g. ``"track/plasticine_centre"``) that the run
    ``run`` used: ``run/stages/NAME/KEY`` with the key its ``metrics.json["stages"]`` records
    (several runs may share one stage cache, whose other units are other runs')."""
    stages = json.loads((Path(run) / "metrics.json").read_text()).get("stages", [])
    keys = {st["key"] for st in stages if st.get("name") == name}
    if len(keys) != 1:
        raise ValueError(
            f"{run}/metrics.json records {len(keys)} units of stage {name!r}; expected one "
            f"(a run of deformjax reproduce --preset real on {SOURCE})"
        )
    unit = Path(run) / "stages" / name / keys.pop()
    if not unit.is_dir():
        raise ValueError(f"{unit} (stage {name!r} of {run}) is not there; run the preset again")
    return unit


def mirror_check(orig_run: Path, mirrored_folder: Path) -> dict:
    """(a) and (b) of the module docstring."""
    import dataclasses
    from types import SimpleNamespace

    from deformjax.io import real
    from deformjax.pipeline import real_scores as S
    from deformjax.pipeline.real_dynamics import held_out_dataset, roll_out, rollout_constraints
    from deformjax.pipeline.real_preset import RealPreset
    from deformjax.tracks import load_tracks

    preset = RealPreset()
    folder = Path(json.loads((Path(orig_run) / "metrics.json").read_text())["folder"])
    orig = real.read_real(folder / SOURCE)
    mirrored = real.read_real(mirrored_folder)
    scale = S.recording_preset(preset, orig).scale
    width = round(orig.frame_size[0] * scale)  # the tracked frames' width

    def flip(a):
        a = np.array(a, np.float64)
        a[..., 0] = (width - 1) - a[..., 0]
        return a

    tracks = load_tracks(run_unit(orig_run, f"track/{SOURCE}") / "track.npz")
    flipped = dataclasses.replace(
        tracks,
        positions=flip(tracks.positions).astype(np.asarray(tracks.positions).dtype),
        fingertips=flip(tracks.fingertips).astype(np.asarray(tracks.fingertips).dtype),
    )
    predicted = S.to_tracked_px(np.load(Path(orig_run) / "predicted.npy"), scale)
    mask0 = np.load(run_unit(orig_run, f"mask0/{SOURCE}") / "mask0.npy")
    flow = np.load(run_unit(orig_run, f"flow/{SOURCE}") / "carried.npy")
    flow_m = flow.copy()
    flow_m[..., 0] = (orig.frame_size[0] - 1) - flow[..., 0]
    a = S.score_recording(orig, preset, tracks, flow, predicted, mask0)["summary"]
    b = S.score_recording(mirrored, preset, flipped, flow_m, flip(predicted), mask0[:, ::-1])
    b = b["summary"]
    keys = ("contour_px_mean", "shape_iou_mean", "shape_iou_deepest", "per_point_px_mean")
    scoring = {
        w: {k: [a[w][k], b[w][k]] for k in keys if k in a[w]}
        for w in ("predicted", "tracked", "nothing_moves")
    }
    # (b) the trained models on the mirrored tracks
    by_name = {
        n: (None, load_tracks(run_unit(orig_run, f"track/{n}") / "track.npz")) for n in TRAINING
    }
    train = [SimpleNamespace(name=n) for n in TRAINING]
    seeds = [run_unit(orig_run, f"train_rollout/seed{k}") for k in range(preset.ensemble)]
    nodes = np.asarray(tracks.node_mask)[0]
    rollouts = {}
    for key, tr in (("orig", tracks), ("mirrored", flipped)):
        ds, why = held_out_dataset(
            preset, SimpleNamespace(name="held"), train, {**by_name, "held": (None, tr)}
        )
        if ds is None:
            raise ValueError(why)
        step = rollout_constraints(preset, tr, "step")
        runs = [roll_out(ds, unit, step) for unit in seeds]
        rollouts[key] = [r[:, nodes[: r.shape[1]]] for r in runs]  # frame 0's nodes
    asym = [
        float(np.linalg.norm(m - flip(o), axis=-1).mean())
        for o, m in zip(rollouts["orig"], rollouts["mirrored"], strict=True)
    ]
    o = rollouts["orig"]
    spread = [
        float(np.linalg.norm(o[i] - o[j], axis=-1).mean())
        for i in range(len(o))
        for j in range(i + 1, len(o))
    ]
    motion = float(np.mean([np.linalg.norm(r - r[:1], axis=-1).mean() for r in o]))
    return {
        "scoring_orig_vs_mirrored": scoring,
        "model_mirror_asymmetry_px_per_seed": asym,
        "seed_to_seed_rollout_distance_px": spread,
        "mean_node_motion_px": motion,
        "units": "tracked px (half resolution) for the rollouts; full-resolution px for scores",
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    mk = sub.add_parser("make")
    mk.add_argument("out")
    mk.add_argument("--runs", default=None, help="run folders RUNS/NAME (default OUT/runs)")
    mk.add_argument("--real", default=str(Path(__file__).resolve().parents[2] / "shared" / "real"))
    sm = sub.add_parser("summary")
    sm.add_argument("runs", nargs="+")
    mc = sub.add_parser("mirror-check")
    mc.add_argument("orig_run")
    mc.add_argument("mirrored_folder")
    args = p.parse_args(argv)
    try:
        if args.cmd == "make":
            runs = None if args.runs is None else Path(args.runs)
            out = {"commands": make(Path(args.out), Path(args.real), runs)}
        elif args.cmd == "summary":
            out = {"runs": [summary(Path(r)) for r in args.runs]}
        else:
            out = mirror_check(Path(args.orig_run), Path(args.mirrored_folder))
    except (ValueError, FileNotFoundError) as err:
        print(f"unseen_recordings: {err}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark: what the real preset's figures of every recording cost, drawn from a finished run's
cached stages (:mod:`deformjax.pipeline.real_figures`), beside the held-out press's two figures
the preset drew before them (``outlines.png``, ``contour_error.png``:
:func:`deformjax.pipeline.real_report.write_figures`), measured in the same process.

    nice -n 10 deformjax reproduce --preset real ../shared/real --out runs/real_h4
    nice -n 10 python experiments/bench_real_figures.py --run runs/real_h4

Prints JSON: per figure the median wall and CPU seconds over ``--repeats`` runs after one
warm-up (the CPU seconds are the steadier figure on a shared machine), the sums, and the ratio of
the new figures' sum to the held-out figures'. Figures go to a temporary folder; the run is only
read.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _load(run: Path, folder: Path | None):
    from deformjax.pipeline.real_preset import RealPreset
    from deformjax.pipeline.real_recordings import find_recordings
    from deformjax.pipeline.real_scores import to_tracked_px
    from deformjax.pipeline.stages import Runner
    from deformjax.tracks import load_tracks

    metrics = json.loads((run / "metrics.json").read_text())
    recs = find_recordings(Path(folder or metrics["folder"]))
    held = next(r for r in recs if r.name == metrics["test_recording"])
    stages = {s["name"]: run / "stages" / s["name"] / s["key"] for s in metrics["stages"]}
    tracks = {
        name.split("/", 1)[1]: (path / "track.npz", load_tracks(path / "track.npz"))
        for name, path in stages.items()
        if name.startswith("track/")
    }
    runner = Runner(run / "stages", log=lambda *a: None)
    runner.history = metrics["stages"]
    # what the figures read of the preset (a run's settings may predate other fields)
    figure_fields = ("step", "scale", "contact_radius_factor")
    preset = RealPreset(**{k: metrics["settings"][k] for k in figure_fields})
    predicted = None
    if metrics.get("predicted_file"):
        predicted = to_tracked_px(np.load(run / "predicted.npy"), preset.scale)
    mask0 = stages.get(f"mask0/{held.name}")
    mask0 = None if mask0 is None else np.load(mask0 / "mask0.npy")
    return metrics, recs, held, tracks, runner, preset, predicted, mask0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", default="runs/real_h4", help="a finished real preset run (--out)")
    p.add_argument("--folder", default=None, help="the recordings (default: the run's folder)")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    run = Path(args.run)
    if not (run / "metrics.json").is_file():
        print(
            f"bench_real_figures: {run}/metrics.json not found; run deformjax reproduce "
            f"--preset real ../shared/real --out {run} first",
            file=sys.stderr,
        )
        return 1
    import deformjax.dynamics.graph  # noqa: F401  (loaded in the preset before its figures)
    from deformjax.pipeline import real_figures as F
    from deformjax.pipeline.real_report import write_figures
    from deformjax.pipeline.real_scores import to_full_px

    metrics, recs, held, tracks, runner, preset, predicted, mask0 = _load(run, args.folder)
    out = Path(tempfile.mkdtemp(prefix="bench_real_figures_"))
    histories = F.stage_histories(runner)
    views = {}

    def read_views():
        views["all"] = [F.recording_view(r, preset, tracks[r.name][1]) for r in recs
                        if r.name in tracks]  # fmt: skip
        views["held"] = next(v for v in views["all"] if v.name == held.name)

    units = f"px at {preset.scale:g}x"
    pred_full = None if predicted is None else to_full_px(predicted, preset.scale)
    work = {
        "frames read (every recording)": read_views,
        "real_graphs": lambda: F.plot_graphs(out / "g.png", views["all"]),
        "real_nodes": lambda: F.plot_nodes(out / "n.png", views["all"]),
        "real_contact": lambda: F.plot_contact(out / "c.png", views["all"]),
        "real_training": lambda: F.plot_training(out / "t.png", histories, units),
        "real_displacement": lambda: F.plot_displacement(out / "d.png", views["held"], pred_full),
    }
    reference = {}
    if held.name in metrics["scores"]:
        reference["outlines + contour_error (held out)"] = lambda: write_figures(
            out / "ref", held, preset, tracks[held.name][1], metrics["scores"][held.name],
            predicted, mask0,
        )  # fmt: skip
    wall, cpu = {}, {}
    for _ in range(args.repeats + 1):  # the first is the warm-up
        for name, fn in {**work, **reference}.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall.setdefault(name, []).append(time.perf_counter() - t0)
            cpu.setdefault(name, []).append(time.process_time() - c0)

    def med(d, name):
        return float(np.median(d[name][1:]))

    new_wall, new_cpu = sum(med(wall, n) for n in work), sum(med(cpu, n) for n in work)
    result = {
        "run": str(run),
        "repeats": args.repeats,
        "wall_s": {n: round(med(wall, n), 3) for n in wall},
        "cpu_s": {n: round(med(cpu, n), 3) for n in cpu},
        "new_figures_wall_s": round(new_wall, 3),
        "new_figures_cpu_s": round(new_cpu, 3),
    }
    if reference:
        (ref,) = reference
        result["ratio_cpu_to_held_out_figures"] = round(new_cpu / med(cpu, ref), 3)
        result["ratio_wall_to_held_out_figures"] = round(new_wall / med(wall, ref), 3)
    result["load_average_1min"] = os.getloadavg()[0]  # the machine's load: seconds are bounds
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Run the whole pipeline on the embedded synthetic world and write figures, metrics.json and report.md.

Synthetic squeeze trajectories -> perception (segmentation, point clouds, ArUco fingertip poses) ->
GNG, C-GNG and BC-GNG tracks -> graph datasets -> IN and PropNet training -> rollouts -> one figure
per thesis figure group (Figures 3.10-3.18, 4.6-4.9) under OUT/figures/, every number in
OUT/metrics.json and a report with the thesis' own numbers alongside in OUT/report.md.
Stages are cached under OUT/stages/ keyed by their settings: rerunning skips finished work and an
interrupted run continues where it stopped; a damaged intermediate file is rebuilt.
"""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from deformjax.pipeline.presets import PRESETS

    parser.add_argument("--preset", default="quick", choices=sorted(PRESETS),
                        help="tiny: seconds (the test); quick: the README's main job (<= 10 min on 2 cores); "
                             "thesis: Section 4.4 in full (5 objects x 20 trajectories x 800 frames, hours)")
    parser.add_argument("--objects", nargs="+", default=None, metavar="OBJECT",
                        help="objects to run (ball large_sponge small_sponge towel toy); default: the preset's")
    parser.add_argument("--trajectories", type=int, default=None,
                        help="trajectories per object (then give --split too unless it still sums)")
    parser.add_argument("--split", type=int, nargs=3, default=None, metavar=("TRAIN", "VAL", "TEST"),
                        help="trajectories for training, validation and test")
    parser.add_argument("--frames", type=int, default=None, help="frames per trajectory (30 Hz)")
    parser.add_argument("--epochs", type=int, default=None, help="training epochs")
    parser.add_argument("--only", nargs="+", default=None, metavar="EXPERIMENT",
                        help="run only these experiments (sequences runtime displacement correspondence training rollout)")
    parser.add_argument("--force", nargs="+", default=(), metavar="STAGE",
                        help="rebuild stages whose name starts with these prefixes (observe track dataset train rollout)")
    parser.add_argument("--out", default=None, help="output folder (default runs/<preset>)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def main(args: argparse.Namespace) -> int:
    from deformjax.pipeline.presets import get_preset
    from deformjax.pipeline.run import EXPERIMENTS, reproduce

    try:
        preset = get_preset(args.preset, objects=args.objects, trajectories=args.trajectories,
                            split=args.split, frames=args.frames, epochs=args.epochs)
    except ValueError as err:
        print(f"deformjax reproduce: {err}", file=sys.stderr)
        return 2
    if args.only:
        unknown = sorted(set(args.only) - set(EXPERIMENTS))
        if unknown:
            print(f"deformjax reproduce: unknown experiment(s) {unknown}; choose from {sorted(EXPERIMENTS)}",
                  file=sys.stderr)
            return 2
    out = args.out or f"runs/{preset.name}"
    status, metrics = reproduce(preset, out, force=tuple(args.force), progress=not args.no_progress,
                                only=tuple(args.only) if args.only else None)
    print(f"report: {out}/report.md  metrics: {out}/metrics.json  figures: {out}/figures/  "
          f"({metrics['wall_seconds']:.0f} s)")
    for name, msg in metrics.get("failures", {}).items():
        print(f"FAILED {name}: {msg}", file=sys.stderr)
    return status

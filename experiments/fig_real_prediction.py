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

    python experiments/fig_real_prediction.py                         # ../shared/real, runs/real
    python experiments/fig_real_prediction.py --test-recording plasticine_longside --run runs/real_l
    python experiments/fig_real_prediction.py --outline-sweep
"""

from __future__ import annotations

import argparse
import json

from deformjax.pipeline import real as P
from deformjax.pipeline import real_scores as S
from deformjax.pipeline.real import RealPreset, default_folder, reproduce_real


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
    for rec in P.find_recordings(folder):
        if rec.labels_px is None:
            continue
        frames = P._frames_stage(runner, rec, preset)
        tracks = load_tracks(P._track_stage(runner, rec, preset, frames, False).file("track.npz"))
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--folder", default=None, help="real recordings (default ../shared/real)")
    p.add_argument("--run", default="runs/real", help="the preset's output folder")
    p.add_argument("--test-recording", default=None, help="the held-out press")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--outline-sweep", action="store_true", help="see the module docstring")
    args = p.parse_args(argv)
    folder = args.folder or default_folder()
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

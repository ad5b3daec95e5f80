"""Figure: the held-out real press, predicted and tracked outlines over the real frames, and the
contour error against frame beside "nothing moves" and the flow floor (JSON on stdout).

Runs the real preset (``deformjax.pipeline.real.reproduce_real``; its stages are cached under
``RUN/stages``, so after ``deformjax reproduce --preset real`` this only scores and draws) and
writes ``RUN/figures/outlines.png`` (first, deepest and last tracked frame of the held-out press:
the label polygon in yellow, the tracked graph's outline in blue, the predicted one in red) and
``RUN/figures/contour_error.png`` (contour distance and silhouette IoU against frame, with
"nothing moves" and the flow-carried labels beside them). Prints the held-out press's summary.

    python experiments/fig_real_prediction.py                         # ../shared/real, runs/real
    python experiments/fig_real_prediction.py --test-recording plasticine_longside --run runs/real_l
"""

from __future__ import annotations

import argparse
import json

from deformjax.pipeline.real import RealPreset, default_folder, reproduce_real


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--folder", default=None, help="real recordings (default ../shared/real)")
    p.add_argument("--run", default="runs/real", help="the preset's output folder")
    p.add_argument("--test-recording", default=None, help="the held-out press")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    folder = args.folder or default_folder()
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

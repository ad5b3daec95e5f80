"""Experiment: how well does the flow alone carry a graph through the real sponge press? (JSON)

The nodes of BC-GNG's frame-0 graph on ``shared/real/sponge_shortside`` (QE_max 8 px, 256 slots,
graph-cut segmentation) are carried by ``FlowPredictor`` alone (no ADAPTATION) over every
``--step``-th video frame to frame 99, where the sponge is back at rest: a node that follows its
material returns to where it started. Reported: RMS, median and 90th percentile of the return
error (px) for the raw flow at the node (``object_window_px=1``), the default (object-only
frames and average), the frames as they are (``masked_frames=False``), no backward check, half
resolution (``scale=0.5``) and DIS with and without the backward check; beside them the
baseline "nothing moves" is 0 by construction, so read them against QE_max (8 px).

    python experiments/flow_carry_real.py          # ~5 min on the loaded 2-core machine
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np

from deformjax import gng
from deformjax.io import real
from deformjax.perception.cloud import silhouette_points
from deformjax.perception.flow import FlowPredictor
from deformjax.perception.graphcut import GraphCutSegmenter
from deformjax.pipeline.real_preset import KNOWN_ROIS

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real" / "sponge_shortside"
SPONGE_ROI = KNOWN_ROIS["sponge_shortside"]  # inside the sponge on frame 0 at 1288x964 (x, y, w, h)
VARIANTS = {
    "raw_flow_at_node": dict(object_window_px=1),
    "default": dict(),
    "unmasked_frames": dict(masked_frames=False),
    "forward_only": dict(backward_check=False),
    "half_resolution": dict(scale=0.5),
    "half_resolution_forward_only": dict(scale=0.5, backward_check=False),
    "dis": dict(method="dis"),
    "dis_forward_only": dict(method="dis", backward_check=False),
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--step", type=int, default=2)
    p.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    args = p.parse_args(argv)
    rec = real.read_real(REAL)
    ids = sorted(set(range(0, rec.num_frames, args.step)) | {rec.num_frames - 1})
    frames = [f for t, f in enumerate(real.iter_frames(rec)) if t in ids]
    seg = GraphCutSegmenter.from_roi(frames[0], SPONGE_ROI)
    masks = [np.asarray(seg(f, None), bool) for f in frames]
    cfg = gng.Config.thesis("bcgng", qe_max=8.0, capacity=256)
    start, _ = gng.fit(*silhouette_points(masks[0], max_points=2048), cfg, jax.random.key(0))
    active = np.asarray(start.node_mask)
    out = {"experiment": "flow_carry_real", "frames": len(ids), "qe_max_px": 8.0, "runs": {}}
    for name in args.variants:
        predictor = FlowPredictor(frames, masks=masks, **VARIANTS[name])
        state = start
        for t in range(1, len(frames)):
            state = state._replace(positions=predictor(t, state))
        err = np.linalg.norm(np.asarray(state.positions) - np.asarray(start.positions), axis=1)
        err = err[active]
        out["runs"][name] = {
            "rms_px": float(np.sqrt(np.mean(err**2))),
            "median_px": float(np.median(err)),
            "p90_px": float(np.percentile(err, 90)),
        }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

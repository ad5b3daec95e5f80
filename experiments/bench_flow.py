"""Benchmark: the cost of one flow-guided BC-GNG frame on a real recording (JSON on stdout).

Per frame of ``shared/real/sponge_shortside`` (at its 1288x964 and resized to 640x480): the
segmentation (the thesis' HSV back-projection and, when ``deformjax.perception.graphcut`` is
there, the propagated graph cut), the flow prediction (``FlowPredictor``: the flow on the nodes'
bounding box of the object-only frames, the object-only average, neighbour fill) for each flow
variant of :data:`VARIANTS`, and one jitted BC-GNG ``step`` from the predicted nodes. The
reference, timed in the same run on the same frames: the thesis' frame, HSV segmentation + the
thesis' step (``--motion none``: no flow); beside it Farneback on the whole frame (what the crop
saves). Medians over the timed frames after one warm-up frame (compilation); QE_max 8 px at
1288x964, scaled with the width at 640x480. ``total_ms`` of a variant is segmentation + flow +
step; ``ratio_to_thesis_frame`` divides it by the reference, which is what to compare across
machines (the shared development machine is loaded by others' jobs).

    python experiments/bench_flow.py                # ~2 min on the 2-core machine
    python experiments/bench_flow.py --frames 30 --variants farneback dis_forward
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import time
from pathlib import Path

import cv2
import jax
import numpy as np

from deformjax import gng
from deformjax.io import real
from deformjax.perception.cloud import silhouette_points
from deformjax.perception.flow import FlowPredictor, optical_flow

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real" / "sponge_shortside"
SPONGE_ROI = (540, 300, 140, 260)  # inside the sponge on frame 0 at 1288x964 (x, y, w, h)
TARGET_MS = {"1288x964": 120.0, "640x480": 40.0}


def _segmenter(rgb0, roi, method):
    if method == "grabcut":
        from deformjax.perception.graphcut import GraphCutSegmenter

        return GraphCutSegmenter.from_roi(rgb0, roi)
    from deformjax.perception.segmentation import Segmenter

    return Segmenter.from_roi(rgb0, roi=roi)


def _median_ms(values):
    return float(1e3 * np.median(values))


VARIANTS = {
    "farneback": dict(),
    "farneback_forward": dict(backward_check=False),
    "farneback_half": dict(scale=0.5),
    "farneback_half_forward": dict(scale=0.5, backward_check=False),
    "dis": dict(method="dis"),
    "dis_forward": dict(method="dis", backward_check=False),
}
"""The flow settings timed (``FlowPredictor`` keyword arguments); ``farneback`` is its default."""


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def _segment_all(frames, roi, method):
    seg = _segmenter(frames[0], roi, method)
    masks, seconds = [], []
    for f in frames:
        mask, dt = _timed(lambda f: np.asarray(seg(f, None), bool), f)
        masks.append(mask)
        seconds.append(dt)
    return masks, _median_ms(seconds[1:])


def run(frames, size, segmentations, variants, capacity: int, max_points: int) -> dict:
    scale = size[0] / frames[0].shape[1]
    if size != (frames[0].shape[1], frames[0].shape[0]):
        frames = [cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames]
    roi = tuple(round(v * scale) for v in SPONGE_ROI)
    seg_ms, masks = {}, {}
    for method in segmentations:
        masks[method], seg_ms[method] = _segment_all(frames, roi, method)
    tracked = segmentations[-1]  # the flow and the steps run on the best segmentation there is
    points = [silhouette_points(m, max_points=max_points) for m in masks[tracked]]
    cfg = gng.Config.thesis("bcgng", qe_max=8.0 * scale, capacity=capacity)
    key = jax.random.key(0)
    start, _ = gng.fit(*points[0], cfg, key)
    predictors = {v: FlowPredictor(frames, masks=masks[tracked], **VARIANTS[v]) for v in variants}
    flow_s = {v: [] for v in variants}
    t_step, t_thesis = [], []
    state = start
    for t in range(1, len(frames)):
        guesses = {}
        for v, predictor in predictors.items():  # every variant from the same graph
            guesses[v], dt = _timed(predictor, t, state)
            if t > 1:
                flow_s[v].append(dt)
        new, dt_step = _timed(
            lambda: jax.block_until_ready(
                gng.step(state, *points[t], cfg, key, predicted=guesses[variants[0]])
            )
        )
        _, dt_thesis = _timed(lambda: jax.block_until_ready(gng.step(state, *points[t], cfg, key)))
        if t > 1:  # frame 1 compiles both steps
            t_step.append(dt_step)
            t_thesis.append(dt_thesis)
        state = new[0]
    t_full = [_timed(optical_flow, frames[t - 1], frames[t])[1] for t in range(1, 4)]
    step_ms, thesis_ms = _median_ms(t_step), _median_ms(t_thesis)
    reference = seg_ms["hsv"] + thesis_ms
    name = f"{frames[0].shape[1]}x{frames[0].shape[0]}"
    rows = {}
    for v in variants:
        flow_ms = _median_ms(flow_s[v])
        for method in segmentations:
            total = seg_ms[method] + flow_ms + step_ms
            rows[f"{method}+{v}"] = {
                "segmentation_ms": seg_ms[method],
                "flow_ms": flow_ms,
                "bcgng_step_ms": step_ms,
                "total_ms": total,
                "ratio_to_thesis_frame": total / reference,
                "target_met": bool(name in TARGET_MS and total <= TARGET_MS[name]),
            }
    return {
        "resolution": name,
        "nodes": int(np.asarray(state.node_mask).sum()),
        "tracked_on": tracked,
        "reference_thesis_frame_ms": reference,
        "reference_parts_ms": {"hsv_segmentation": seg_ms["hsv"], "thesis_step": thesis_ms},
        "baseline_full_frame_farneback_ms": _median_ms(t_full),
        "target_total_ms": TARGET_MS.get(name),
        "runs": rows,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=12, help="frames read (the first is warm-up)")
    p.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--capacity", type=int, default=256)
    p.add_argument("--max-points", type=int, default=2048)
    p.add_argument("--recording", default=str(REAL))
    args = p.parse_args(argv)
    segmentations = ["hsv"]
    if importlib.util.find_spec("deformjax.perception.graphcut") is not None:
        segmentations.append("grabcut")
    rec = real.read_real(args.recording)
    frames = list(real.iter_frames(rec, stop=min(args.frames, rec.num_frames)))
    results = [
        run(frames, size, segmentations, args.variants, args.capacity, args.max_points)
        for size in ((frames[0].shape[1], frames[0].shape[0]), (640, 480))
    ]
    out = {
        "benchmark": "flow-guided BC-GNG frame",
        "recording": Path(args.recording).name,
        "machine": f"{platform.machine()} {platform.processor()}".strip(),
        "cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()),
        "jax_backend": jax.default_backend(),
        "timed_frames": len(frames) - 2,
        "capacity": args.capacity,
        "results": results,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

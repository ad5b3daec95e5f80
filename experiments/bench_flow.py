"""Benchmark: the cost of one flow-guided BC-GNG frame on a real recording (JSON on stdout).

Per frame of ``shared/real/sponge_shortside`` (at its 1288x964 and resized to 640x480): the
segmentation (the propagated graph cut when ``deformjax.perception.graphcut`` is there, else the
thesis' HSV back-projection), the flow prediction (``FlowPredictor``: Farneback forward and
backward on the nodes' bounding box, the object-only average, neighbour fill) and one jitted
BC-GNG ``step`` from the predicted nodes. Beside them, in the same run: the thesis' step alone
(``--motion none``: no flow) and Farneback on the whole frame (what the crop saves). Medians over
the timed frames after one warm-up frame (compilation); QE_max 8 px at 1288x964, scaled with the
width at 640x480.

    python experiments/bench_flow.py                # ~1 min on the 2-core machine
    python experiments/bench_flow.py --frames 30 --segmentation hsv
"""

from __future__ import annotations

import argparse
import json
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


def run(frames, size, method: str, capacity: int, max_points: int) -> dict:
    scale = size[0] / frames[0].shape[1]
    if size != (frames[0].shape[1], frames[0].shape[0]):
        frames = [cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames]
    roi = tuple(round(v * scale) for v in SPONGE_ROI)
    seg = _segmenter(frames[0], roi, method)
    masks, t_seg = [], []
    for f in frames:
        t0 = time.perf_counter()
        masks.append(np.asarray(seg(f, None), bool))
        t_seg.append(time.perf_counter() - t0)
    points = [silhouette_points(m, max_points=max_points) for m in masks]
    cfg = gng.Config.thesis("bcgng", qe_max=8.0 * scale, capacity=capacity)
    key = jax.random.key(0)
    state, _ = gng.fit(*points[0], cfg, key)
    predictor = FlowPredictor(frames, masks=masks)
    t_flow, t_step, t_thesis = [], [], []
    for t in range(1, len(frames)):
        t0 = time.perf_counter()
        predicted = predictor(t, state)
        t1 = time.perf_counter()
        new, info = gng.step(state, *points[t], cfg, key, predicted=predicted)
        jax.block_until_ready(new.positions)
        t2 = time.perf_counter()
        thesis, _ = gng.step(state, *points[t], cfg, key)
        jax.block_until_ready(thesis.positions)
        t3 = time.perf_counter()
        if t > 1:  # frame 1 compiles both steps
            t_flow.append(t1 - t0)
            t_step.append(t2 - t1)
            t_thesis.append(t3 - t2)
        state = new
    t_full = []
    for t in range(1, min(len(frames), 4)):
        t0 = time.perf_counter()
        optical_flow(frames[t - 1], frames[t])
        t_full.append(time.perf_counter() - t0)
    seg_ms, flow_ms, step_ms = _median_ms(t_seg[1:]), _median_ms(t_flow), _median_ms(t_step)
    name = f"{frames[0].shape[1]}x{frames[0].shape[0]}"
    total = seg_ms + flow_ms + step_ms
    return {
        "resolution": name,
        "segmentation": method,
        "nodes": int(np.asarray(state.node_mask).sum()),
        "segmentation_ms": seg_ms,
        "flow_ms": flow_ms,
        "bcgng_step_ms": step_ms,
        "total_ms": total,
        "flow_and_step_ms": flow_ms + step_ms,
        "baseline_thesis_step_ms": _median_ms(t_thesis),
        "baseline_full_frame_farneback_ms": _median_ms(t_full),
        "flow_ratio_to_full_frame_farneback": flow_ms / _median_ms(t_full),
        "target_total_ms": TARGET_MS.get(name),
        "target_met": bool(name in TARGET_MS and total <= TARGET_MS[name]),
        "reliable_fraction_mean": float(np.mean(list(predictor.reliable_fraction.values()))),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=12, help="frames read (the first is warm-up)")
    p.add_argument("--segmentation", choices=("grabcut", "hsv"), default=None)
    p.add_argument("--capacity", type=int, default=256)
    p.add_argument("--max-points", type=int, default=2048)
    p.add_argument("--recording", default=str(REAL))
    args = p.parse_args(argv)
    if args.segmentation is None:
        try:
            import deformjax.perception.graphcut  # noqa: F401

            args.segmentation = "grabcut"
        except ImportError:
            args.segmentation = "hsv"
    rec = real.read_real(args.recording)
    frames = list(real.iter_frames(rec, stop=min(args.frames, rec.num_frames)))
    results = [
        run(frames, size, args.segmentation, args.capacity, args.max_points)
        for size in ((frames[0].shape[1], frames[0].shape[0]), (640, 480))
    ]
    print(
        json.dumps(
            {
                "benchmark": "flow-guided BC-GNG frame",
                "recording": Path(args.recording).name,
                "machine": f"{platform.machine()} {platform.processor()}".strip(),
                "jax_backend": jax.default_backend(),
                "timed_frames": len(frames) - 2,
                "capacity": args.capacity,
                "results": results,
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

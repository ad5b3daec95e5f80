"""Benchmark: the cost of one flow-guided BC-GNG frame on a real recording (JSON on stdout).

Per frame of ``shared/real/sponge_shortside`` (at its 1288x964 and resized to 640x480), the
whole per-frame pipeline as a tracker runs it, frame after frame, once per segmentation (the
thesis' HSV back-projection and the propagated graph cut of ``deformjax.perception.graphcut``):
the segmentation, the silhouette points, the flow prediction (``FlowPredictor()``, the default:
Farneback forward and backward on the nodes' bounding box of the object-only frames, the
object-only average, the carry with its neighbour fill) and one jitted BC-GNG ``step`` from the
predicted nodes. Each stage is timed on its own (``stages_ms``) and the frame as a whole
(``total_ms``, the median per-frame time; ``sum_of_stage_medians_ms`` beside it), in wall-clock
and in process CPU time (``cpu_ms``, all threads: on a machine whose cores others' jobs keep
busy, the work a frame costs, which two threads cannot shorten); ``flow_pairs_per_frame`` is
how many frame pairs the predictor computed flow on (two when it also measures against its
keyframe).

The reference, timed in the same run on the same frames: the thesis' frame, HSV segmentation +
points + the thesis' step (``--motion none``: no flow); ``ratio_to_thesis_frame`` divides a
total by it, which is what to compare across machines (the shared development machine is loaded
by others' jobs: ``load_average_before`` and ``load_average_after`` are recorded). Also timed:

* ``flow_stages_ms`` -- the default flow's parts for one frame pair, one after the other on
  the crops ``FlowPredictor`` uses (the object-only frames, Farneback forward, Farneback
  backward, the object-only averages), their serial sum, what ``FlowPredictor`` spends on one
  pair (``predictor_flows_per_pair``: the two directions in two threads) and in the carry per
  frame (sampling, checks, neighbour fill); ``flow_stages_cpu_ms`` the same in CPU time (a
  second thread shortens the wait for a pair when a core is free, not its work);
* ``flow_variants`` -- each setting of :data:`VARIANTS` called on the same graphs, with the
  frame total it would give under either segmentation;
* ``baseline_full_frame_farneback_ms`` -- Farneback on the whole frame (what the crop saves).

Medians over the timed frames, after the first two (the first frame fits the graph, the second
compiles the step). QE_max 8 px at 1288x964, scaled with the width at 640x480.

    nice -n 10 python experiments/bench_flow.py     # ~2-3 min on the loaded 2-core machine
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
from deformjax.perception.flow import (
    FlowField,
    FlowPredictor,
    box_around,
    object_flow,
    object_frame,
    optical_flow,
)
from deformjax.pipeline.real_preset import KNOWN_ROIS

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real" / "sponge_shortside"
SPONGE_ROI = KNOWN_ROIS["sponge_shortside"]  # inside the sponge on frame 0 at 1288x964 (x, y, w, h)
TARGET_MS = {"1288x964": 120.0, "640x480": 40.0}
WARM_UP = 2  # frame 0 fits the graph, frame 1 compiles the step

VARIANTS = {
    "farneback": dict(),
    "farneback_forward": dict(backward_check=False),
    "farneback_half": dict(scale=0.5),
    "farneback_half_forward": dict(scale=0.5, backward_check=False),
    "dis": dict(method="dis"),
    "dis_forward": dict(method="dis", backward_check=False),
}
"""The flow settings timed (``FlowPredictor`` keyword arguments); ``farneback`` is its default."""


def _segmenter(rgb0, roi, method):
    if method == "grabcut":
        from deformjax.perception.graphcut import GraphCutSegmenter

        return GraphCutSegmenter.from_roi(rgb0, roi)
    from deformjax.perception.segmentation import Segmenter

    return Segmenter.from_roi(rgb0, roi=roi)


def _median_ms(values) -> float:
    return float(1e3 * np.median(values[WARM_UP:] if len(values) > WARM_UP else values))


class _Clock:
    """Wall-clock and process CPU seconds spent in a wrapped callable, one entry per call."""

    def __init__(self, fn):
        self.fn, self.seconds, self.cpu = fn, [], []

    def __call__(self, *args):
        t0, c0 = time.perf_counter(), time.process_time()
        out = self.fn(*args)
        self.seconds.append(time.perf_counter() - t0)
        self.cpu.append(time.process_time() - c0)
        return out


def _now() -> np.ndarray:
    """Wall-clock and process CPU seconds (all threads: OpenCV's, XLA's, the second flow's)."""
    return np.array([time.perf_counter(), time.process_time()])


def _pipeline(frames, roi, method, cfg, key, max_points):
    """Seg -> points -> flow -> step, frame after frame; returns the stage times (wall and CPU
    seconds per frame, frame 0 included as 0 where a stage does not run), the graphs each step
    started from, the masks, the thesis' step on the same graphs and points, the seconds spent
    in the predictor's flows and in its carry, and how many frame pairs it computed flow on."""
    seg = _segmenter(frames[0], roi, method)
    masks: list[np.ndarray] = []
    predictor = FlowPredictor(frames, masks=masks)
    flows = predictor._flows = _Clock(predictor._flows)
    stages = ("segmentation", "points", "flow", "bcgng_step", "total")
    times = {k: [] for k in stages}
    cpu = {k: [] for k in stages}
    thesis, graphs, in_flows, in_flows_cpu, pairs, state = [], [], [], [], [], None
    for t, rgb in enumerate(frames):
        c0 = _now()
        masks.append(np.asarray(seg(rgb, None), bool))
        c1 = _now()
        points = silhouette_points(masks[-1], max_points=max_points)
        c2 = _now()
        if state is None:
            state, _ = gng.fit(*points, cfg, key)
            jax.block_until_ready(state)
            c3 = c4 = _now()
        else:
            graphs.append(state)
            calls = len(flows.seconds)
            guess = predictor(t, state)
            c3 = _now()
            in_flows.append(sum(flows.seconds[calls:]))
            in_flows_cpu.append(sum(flows.cpu[calls:]))
            pairs.append(len(flows.seconds) - calls)
            new, _ = jax.block_until_ready(gng.step(state, *points, cfg, key, predicted=guess))
            c4 = _now()
            t5 = time.perf_counter()  # the reference, not part of this pipeline's frame
            jax.block_until_ready(gng.step(state, *points, cfg, key))
            thesis.append(time.perf_counter() - t5)
            state = new
        for k, d in zip(stages, (c1 - c0, c2 - c1, c3 - c2, c4 - c3, c4 - c0), strict=True):
            times[k].append(d[0])
            cpu[k].append(d[1])
    carry = [c - f for c, f in zip(times["flow"][1:], in_flows, strict=True)]
    per_pair = [
        (f / max(n, 1), c / max(n, 1))
        for f, c, n in zip(in_flows, in_flows_cpu, pairs, strict=True)
    ]
    return times, cpu, [0.0, *thesis], graphs, masks, state, per_pair, carry, pairs


def _flow_stages(frames, masks, graphs, margin_px: float = 24.0) -> dict:
    """The default flow's parts one after the other on the crops ``FlowPredictor`` uses."""
    parts = {k: [] for k in ("object_frames", "farneback_forward", "farneback_backward")}
    parts["object_average"] = []
    cpu = {k: [] for k in parts}
    for t, state in enumerate(graphs, start=1):
        uv = np.asarray(state.positions)[np.asarray(state.node_mask)]
        x0, y0, x1, y1 = box_around(uv, masks[t].shape, margin_px)
        crop = (slice(y0, y1), slice(x0, x1))
        c0 = _now()
        a = object_frame(frames[t - 1][crop], masks[t - 1][crop])
        b = object_frame(frames[t][crop], masks[t][crop])
        c1 = _now()
        forward = FlowField((x0, y0), optical_flow(a, b).flow)
        c2 = _now()
        backward = FlowField((x0, y0), optical_flow(b, a).flow)
        c3 = _now()
        object_flow(forward, masks[t - 1])
        object_flow(backward, masks[t])
        c4 = _now()
        for k, d in zip(parts, (c1 - c0, c2 - c1, c3 - c2, c4 - c3), strict=True):
            parts[k].append(d[0])
            cpu[k].append(d[1])
    wall = {k: _median_ms([0.0, *v]) for k, v in parts.items()}
    wall["serial_sum"] = float(sum(wall.values()))
    cpu = {k: _median_ms([0.0, *v]) for k, v in cpu.items()}
    cpu["serial_sum"] = float(sum(cpu.values()))
    return wall, cpu


def run(frames, size, segmentations, variants, capacity: int, max_points: int) -> dict:
    scale = size[0] / frames[0].shape[1]
    if size != (frames[0].shape[1], frames[0].shape[0]):
        frames = [cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames]
    roi = tuple(round(v * scale) for v in SPONGE_ROI)
    cfg = gng.Config.thesis("bcgng", qe_max=8.0 * scale, capacity=capacity)
    key = jax.random.key(0)
    name = f"{frames[0].shape[1]}x{frames[0].shape[0]}"
    pipelines, stage_ms, thesis_ms = {}, {}, None
    for method in segmentations:
        times, cpu, thesis, graphs, masks, state, flows, carry, pairs = _pipeline(
            frames, roi, method, cfg, key, max_points
        )
        stages = {k: _median_ms(v) for k, v in times.items() if k != "total"}
        stage_ms[method] = stages
        if method == "hsv":
            thesis_ms = _median_ms(thesis)
            reference = stages["segmentation"] + stages["points"] + thesis_ms
        total = _median_ms(times["total"])
        pipelines[f"{method}+farneback"] = {
            "stages_ms": stages,
            "total_ms": total,
            "sum_of_stage_medians_ms": float(sum(stages.values())),
            "cpu_ms": {k: _median_ms(v) for k, v in cpu.items()},
            "flow_pairs_per_frame": float(np.median(pairs[WARM_UP - 1 :])),
            "ratio_to_thesis_frame": total / reference,
            "target_met": bool(name in TARGET_MS and total <= TARGET_MS[name]),
            "nodes": int(np.asarray(state.node_mask).sum()),
        }
        if method == segmentations[-1]:  # the flow's parts on the best segmentation there is
            flow_stages, flow_stages_cpu = _flow_stages(frames, masks, graphs)
            flow_stages["predictor_flows_per_pair"] = _median_ms([0.0, *(f[0] for f in flows)])
            flow_stages_cpu["predictor_flows_per_pair"] = _median_ms([0.0, *(f[1] for f in flows)])
            flow_stages["predictor_carry"] = _median_ms([0.0, *carry])
            tracked = (graphs, masks)
    graphs, masks = tracked
    flow_variants = {}
    for v in variants:  # every setting from the same graphs
        predictor = FlowPredictor(frames, masks=masks, **VARIANTS[v])
        seconds = []
        for t, state in enumerate(graphs, start=1):
            t0 = time.perf_counter()
            predictor(t, state)
            seconds.append(time.perf_counter() - t0)
        flow_ms = _median_ms([0.0, *seconds])
        row = {"flow_ms": flow_ms}
        for method, s in stage_ms.items():
            total = s["segmentation"] + s["points"] + flow_ms + s["bcgng_step"]
            row[f"total_with_{method}_ms"] = total
            row[f"ratio_with_{method}"] = total / reference
        flow_variants[v] = row
    t_full = []
    for t in range(1, min(4, len(frames))):
        t0 = time.perf_counter()
        optical_flow(frames[t - 1], frames[t])
        t_full.append(time.perf_counter() - t0)
    return {
        "resolution": name,
        "tracked_on": segmentations[-1],
        "reference_thesis_frame_ms": reference,
        "reference_parts_ms": {
            "hsv_segmentation": stage_ms["hsv"]["segmentation"],
            "points": stage_ms["hsv"]["points"],
            "thesis_step": thesis_ms,
        },
        "target_total_ms": TARGET_MS.get(name),
        "pipelines": pipelines,
        "flow_stages_ms": flow_stages,
        "flow_stages_cpu_ms": flow_stages_cpu,
        "flow_variants": flow_variants,
        "baseline_full_frame_farneback_ms": float(1e3 * np.median(t_full)),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=14, help="frames read (the first 2 warm up)")
    p.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--capacity", type=int, default=256)
    p.add_argument("--max-points", type=int, default=2048)
    p.add_argument("--recording", default=str(REAL))
    args = p.parse_args(argv)
    if args.frames < WARM_UP + 2:
        p.error(f"--frames must be at least {WARM_UP + 2} (the first {WARM_UP} warm up)")
    segmentations = ["hsv"]
    if importlib.util.find_spec("deformjax.perception.graphcut") is not None:
        segmentations.append("grabcut")
    rec = real.read_real(args.recording)
    frames = list(real.iter_frames(rec, stop=min(args.frames, rec.num_frames)))
    load_before = list(os.getloadavg())
    results = [
        run(frames, size, segmentations, args.variants, args.capacity, args.max_points)
        for size in ((frames[0].shape[1], frames[0].shape[0]), (640, 480))
    ]
    out = {
        "benchmark": "flow-guided BC-GNG frame",
        "recording": Path(args.recording).name,
        "machine": f"{platform.machine()} {platform.processor()}".strip(),
        "cpu_count": os.cpu_count(),
        "opencv_threads": cv2.getNumThreads(),
        "load_average_before": load_before,
        "load_average_after": list(os.getloadavg()),
        "jax_backend": jax.default_backend(),
        "timed_frames": len(frames) - WARM_UP,
        "capacity": args.capacity,
        "results": results,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark: segmentation on the real recordings, quality and speed (JSON on stdout).

For each labelled recording of ``shared/real`` (the plasticine presses), both segmentations run
over the frames in order, at the recording's 1288x964 and scaled to 640x480:

* ``grabcut``: :class:`~deformjax.perception.graphcut.GraphCutSegmenter` (two-class colour model,
  graph cut propagated frame to frame, the red fingertip ball cut out);
* ``hsv`` (the reference, measured in the same run): the thesis' HSV back-projection,
  :class:`~deformjax.perception.segmentation.Segmenter` with its defaults.

Quality: silhouette IoU against the label polygon with the fingertip disc removed
(:func:`~deformjax.io.real.scored_label_mask`), on the frames where the polygon is simple: median,
minimum (and its frame), number of frames scored. Targets: median >= 0.95, every frame >= 0.92.
Beside it, at full resolution, how far the label points lie from the mask's outline and the IoU a
mask would score if its outline passed through every label point (the 47-point polygon's chords
cut the object's rounded corners: that score is the reference's own ceiling), and, independent
of any segmentation, how far the label points lie from the image's strongest colour edge along
the polygon's normal and the IoU between the label polygon and the same polygon through the
edge-snapped points (what the labels' placement alone costs a silhouette that follows the
image's edges), with the mask's IoU against that edge-snapped polygon beside.
Speed: per-frame wall time (median over the frames after the first ``--warmup``; the first frame
also learns the colour model) and CPU time of this process (``time.process_time``, closer to the
uncontended cost on a shared machine); OpenCV single-threaded (``cv2.setNumThreads(1)``).
Targets: about 60 ms at 1288x964, 20 ms at 640x480. The unlabelled sponge is timed too.

The ROI (what a user draws inside the object on the first frame) is the middle half of the
frame-0 label polygon's bounding box for the plasticine, and a fixed rectangle on the sponge.

The pusher: :func:`~deformjax.perception.pusher.track_pusher` against ``finger_position.txt`` on
every recording (median / max pixel error), beside "nothing moves" (the file's frame-0 position
held) and the ball radius it measures beside the README's.

    python experiments/bench_segmentation.py [--frames 100] [--pusher-rod up|none] [--png OUT.png]
        [--set iterations=2 --set graph_pixels=20000 ...] [--full-only]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

import cv2
import numpy as np

from deformjax.io import real
from deformjax.perception.contour import outward_normals, snap_contour_to_edges
from deformjax.perception.graphcut import GraphCutSegmenter
from deformjax.perception.pusher import track_pusher
from deformjax.perception.segmentation import Segmenter, iou

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real"
LABELLED = ("plasticine_centre", "plasticine_longside", "plasticine_shortside")
SPONGE_ROI = (560, 330, 100, 200)  # inside the sponge on frame 0 (1288x964)


def label_roi(rec: real.RealRecording) -> tuple[int, int, int, int]:
    """The middle half of the frame-0 label polygon's bounding box."""
    p = rec.labels_px[0]
    lo, hi = p.min(axis=0), p.max(axis=0)
    c, half = (lo + hi) / 2, (hi - lo) / 4
    return (int(c[0] - half[0]), int(c[1] - half[1]), int(2 * half[0]), int(2 * half[1]))


def scaled_truth(rec: real.RealRecording, t: int, size: tuple[int, int]) -> np.ndarray | None:
    """The scored label mask of frame ``t`` at ``size = (w, h)`` (polygon and disc scaled)."""
    poly = real.label_polygon(rec, t)
    if not real.polygon_is_simple(poly):
        return None
    s = np.array([size[0] / rec.frame_size[0], size[1] / rec.frame_size[1]])
    disc = None
    if rec.finger_xy_px is not None:
        cx, cy = rec.finger_xy_px[t] * s
        disc = (cx, cy, rec.finger_radius_px * s.mean())
    return real.polygon_mask(poly * s, (size[1], size[0]), exclude_disc=disc)


def label_agreement(rec: real.RealRecording, masks: list[np.ndarray]) -> dict:
    """How far the labels are from a mask's outline, and what a perfect 47-point polygon scores.

    Per scored frame: each label point's distance to the mask's outer contour (px), and the IoU
    of the mask against the polygon through the contour points nearest to the label points (in
    the labels' order, fingertip disc removed) -- the score a mask would get if it agreed with
    every label point exactly, i.e. what the polygon's chords alone cost.
    """
    from scipy.spatial import cKDTree

    dists, ceilings = [], []
    for t, mask in enumerate(masks):
        poly = real.label_polygon(rec, t)
        if not real.polygon_is_simple(poly) or not mask.any():
            continue
        contours, _ = cv2.findContours(
            mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
        )
        outline = max(contours, key=len)[:, 0].astype(np.float64)
        d, idx = cKDTree(outline).query(poly)
        dists.append(d)
        snapped = outline[idx]
        if real.polygon_is_simple(snapped):
            disc = (*rec.finger_xy_px[t], rec.finger_radius_px)
            ceilings.append(iou(mask, real.polygon_mask(snapped, rec.shape, exclude_disc=disc)))
    d = np.concatenate(dists)
    return {
        "label_to_outline_median_px": round(float(np.median(d)), 2),
        "label_to_outline_p90_px": round(float(np.percentile(d, 90)), 2),
        "iou_if_every_label_point_agreed_median": round(float(np.median(ceilings)), 4),
    }


def snap_labels_to_edges(
    rec: real.RealRecording, t: int, rgb: np.ndarray, reach_px: float = 12.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame ``t``'s label polygon with each point moved along the polygon's outward normal
    (within ``reach_px``) to the strongest colour edge of the image
    (:func:`~deformjax.perception.contour.snap_contour_to_edges`): ``(snapped [P, 2], offset_px
    [P] (positive: the edge lies outside the label point), moved [P] bool)``. Points within the
    fingertip's reach keep their place (the ball's own edge is stronger than the object's)."""
    keep = None
    if rec.finger_xy_px is not None:
        keep = (*rec.finger_xy_px[t], rec.finger_radius_px + 4.0)
    return snap_contour_to_edges(real.label_polygon(rec, t), rgb, reach_px, keep_disc=keep)


def label_edge_bound(rec: real.RealRecording, frames: list[np.ndarray], masks) -> dict:
    """The labels' own placement against the image, independent of any segmentation.

    Each label point is moved to the strongest colour edge along the polygon's normal
    (:func:`snap_labels_to_edges`); per scored frame the IoU between the label polygon and the
    edge-snapped polygon (both fingertip disc removed) is what the labels' placement alone costs
    a silhouette that follows the image's edges (the 47-point chords are the same in both). The
    mask's IoU against the edge-snapped polygon is printed beside its IoU against the labels.
    """
    offsets, bound, mask_vs_snapped = [], [], []
    for t, rgb in enumerate(frames):
        poly = real.label_polygon(rec, t)
        if not real.polygon_is_simple(poly):
            continue
        snapped, off, moved = snap_labels_to_edges(rec, t, rgb)
        if not real.polygon_is_simple(snapped):
            continue
        offsets.append(off[moved])
        disc = None
        if rec.finger_xy_px is not None:
            disc = (*rec.finger_xy_px[t], rec.finger_radius_px)
        label = real.polygon_mask(poly, rec.shape, exclude_disc=disc)
        edge = real.polygon_mask(snapped, rec.shape, exclude_disc=disc)
        bound.append(iou(label, edge))
        mask_vs_snapped.append(iou(masks[t], edge))
    d = np.concatenate(offsets)
    return {
        "label_to_edge_offset_median_px": round(float(np.median(d)), 2),
        "label_to_edge_abs_offset_p90_px": round(float(np.percentile(np.abs(d), 90)), 2),
        "labels_vs_edge_snapped_labels_iou_median": round(float(np.median(bound)), 4),
        "labels_vs_edge_snapped_labels_iou_min": round(float(np.min(bound)), 4),
        "mask_vs_edge_snapped_labels_iou_median": round(float(np.median(mask_vs_snapped)), 4),
        "mask_vs_edge_snapped_labels_iou_min": round(float(np.min(mask_vs_snapped)), 4),
        "edge_snapped_frames": len(bound),
    }


SIDES = ("top", "bottom", "left", "right")


def side_of(normal: np.ndarray) -> np.ndarray:
    """``int [K]`` index into :data:`SIDES` of each outward normal ``[K, 2]`` (image y down):
    top or bottom where the normal is within 45 degrees of vertical, else left or right."""
    vertical = np.abs(normal[:, 1]) >= np.abs(normal[:, 0])
    return np.where(vertical, np.where(normal[:, 1] < 0, 0, 1), np.where(normal[:, 0] < 0, 2, 3))


def error_by_region(rec: real.RealRecording, frames, masks, finger_reach_px: float = 12.0) -> dict:
    """Where a mask's IoU loss against the labels lies, and where the labels lie against the
    image, per side of the object.

    Per scored frame, each false-positive pixel (mask, not label) and false-negative pixel
    (label, not mask) is given to the ``finger`` region when it lies within the fingertip's
    radius + ``finger_reach_px`` of its centre, else to the side (:data:`SIDES`) of the label
    polygon point nearest to it (the polygon sampled every pixel, each sample with its edge's
    outward normal). The IoU loss ``1 - IoU = (FP + FN) / union`` splits into these regions;
    the median over frames of each part is printed, with the median FP and FN pixel counts.
    Beside it, the label points' median offset to the image's strongest edge along the normal
    (:func:`snap_labels_to_edges`, positive: the edge lies outside the label point) per side.
    """
    from scipy.spatial import cKDTree

    regions = (*SIDES, "finger")
    loss = {k: [] for k in regions}
    fp = {k: [] for k in regions}
    fn = {k: [] for k in regions}
    offsets = {k: [] for k in SIDES}
    for t, (rgb, mask) in enumerate(zip(frames, masks, strict=True)):
        truth = real.scored_label_mask(rec, t)
        if truth is None:
            continue
        poly = real.label_polygon(rec, t)
        normal = outward_normals(poly)
        _, off, moved = snap_labels_to_edges(rec, t, rgb)
        for k, o in zip(side_of(normal)[moved], off[moved], strict=True):
            offsets[SIDES[k]].append(o)
        # the polygon's edges sampled every pixel, each sample with its edge's side
        a, b = poly, np.roll(poly, -1, axis=0)
        n_steps = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1))).astype(int)
        edge_normal = np.stack([(b - a)[:, 1], -(b - a)[:, 0]], axis=1)
        outward = np.einsum("ij,ij->i", edge_normal, normal + np.roll(normal, -1, axis=0)) >= 0
        edge_side = side_of(np.where(outward[:, None], edge_normal, -edge_normal))
        samples = np.concatenate(
            [a[i] + np.linspace(0, 1, n, endpoint=False)[:, None] * (b[i] - a[i])
             for i, n in enumerate(n_steps)]
        )  # fmt: skip
        sample_side = np.repeat(edge_side, n_steps)
        tree = cKDTree(samples)
        union = np.count_nonzero(mask | truth)
        fx, fy = rec.finger_xy_px[t] if rec.finger_xy_px is not None else (np.inf, np.inf)
        for wrong, out in ((mask & ~truth, fp), (truth & ~mask, fn)):
            ys, xs = np.nonzero(wrong)
            near = np.hypot(xs - fx, ys - fy) < rec.finger_radius_px + finger_reach_px
            side = np.full(xs.size, len(SIDES))
            if (~near).any():
                _, idx = tree.query(np.column_stack([xs[~near], ys[~near]]))
                side[~near] = sample_side[idx]
            counts = np.bincount(side, minlength=len(regions))
            for k, name in enumerate(regions):
                out[name].append(int(counts[k]))
        for name in regions:
            loss[name].append((fp[name][-1] + fn[name][-1]) / max(union, 1))
    return {
        "iou_loss_by_region_median": {k: round(float(np.median(v)), 4) for k, v in loss.items()},
        "false_positive_px_by_region_median": {k: int(np.median(v)) for k, v in fp.items()},
        "false_negative_px_by_region_median": {k: int(np.median(v)) for k, v in fn.items()},
        "label_to_edge_offset_median_px_by_side": {
            k: round(float(np.median(v)), 2) if v else None for k, v in offsets.items()
        },
    }


def run_method(
    make, frames: list[np.ndarray], truths: list, warmup: int
) -> tuple[dict, list[np.ndarray]]:
    seg = make(frames[0])
    wall, cpu, scores, masks = [], [], [], []
    for t, rgb in enumerate(frames):
        w0, c0 = time.perf_counter(), time.process_time()
        mask = seg(rgb)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        masks.append(mask)
        if truths[t] is not None:
            scores.append((t, iou(mask, truths[t])))
    out = {
        "wall_ms": round(1e3 * float(np.median(wall[warmup:])), 1),
        "cpu_ms": round(1e3 * float(np.median(cpu[warmup:])), 1),
        "first_frame_ms": round(1e3 * wall[0], 1),
    }
    if scores:
        ious = np.array([s for _, s in scores])
        k = int(np.argmin(ious))
        out.update(
            iou_median=round(float(np.median(ious)), 4),
            iou_min=round(float(ious[k]), 4),
            iou_min_frame=int(scores[k][0]),
            frames_scored=len(scores),
            frames_below_0_92=int((ious < 0.92).sum()),
        )
    return out, masks


def grabcut_maker(roi, rod, fields=None):
    return lambda rgb: GraphCutSegmenter.from_roi(rgb, roi, pusher_rod=rod, **(fields or {}))


def field_setting(text: str) -> tuple[str, object]:
    """``NAME=VALUE`` -> ``(name, value)``, the value read as JSON (``iterations=2``)."""
    name, sep, value = text.partition("=")
    fields = {f.name for f in dataclasses.fields(GraphCutSegmenter)}
    if not sep or name not in fields:
        raise argparse.ArgumentTypeError(
            f"{text!r}: give NAME=VALUE with NAME a GraphCutSegmenter field "
            f"({', '.join(sorted(fields))})"
        )
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: VALUE must be a JSON number or string"
        ) from None


def hsv_maker(roi):
    return lambda rgb: Segmenter.from_roi(rgb, roi=roi)


def scale_roi(roi, s):
    return tuple(int(round(v * f)) for v, f in zip(roi, (s[0], s[1], s[0], s[1]), strict=True))


def contour_png(path: Path, frames, masks, ids) -> None:
    tiles = []
    for t in ids:
        vis = np.ascontiguousarray(frames[t])
        cs, _ = cv2.findContours(masks[t].astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(vis, cs, -1, (0, 255, 0), 2)
        cv2.putText(vis, f"frame {t}", (20, 40), cv2.FONT_HERSHEY_SIMPLEX, 1.2, (255, 255, 255), 2)
        tiles.append(vis)
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(tiles, axis=1), cv2.COLOR_RGB2BGR))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--real", type=Path, default=REAL, help="folder of real recordings")
    ap.add_argument("--frames", type=int, default=100, help="frames per recording (from 0)")
    ap.add_argument("--warmup", type=int, default=2, help="frames left out of the timing")
    ap.add_argument(
        "--pusher-rod",
        default="up",
        choices=("up", "down", "left", "right", "none"),
        help="the rod behind the fingertip ball cut out by grabcut (none: the ball only)",
    )
    ap.add_argument("--png", type=Path, default=None, help="sponge mask contours (0, 50, 99)")
    ap.add_argument(
        "--set",
        type=field_setting,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a GraphCutSegmenter field for grabcut (repeatable), e.g. iterations=2",
    )
    ap.add_argument(
        "--full-only", action="store_true", help="only the recordings' own 1288x964, not 640x480"
    )
    args = ap.parse_args()
    if not args.real.is_dir():
        raise SystemExit(f"bench_segmentation: no real recordings at {args.real}")
    cv2.setNumThreads(1)
    report = {
        "machine": platform.processor() or platform.machine(),
        "opencv": cv2.__version__,
        "frames": args.frames,
        "pusher_rod": args.pusher_rod,
        "grabcut_fields": dict(args.set),
        "targets": {"iou_median": 0.95, "iou_min": 0.92, "ms_1288x964": 60, "ms_640x480": 20},
        "segmentation": {},
        "pusher": {},
    }
    for name in (*LABELLED, "sponge_shortside"):
        folder = args.real / name
        if not folder.is_dir():
            continue
        rec = real.read_real(folder)
        frames = list(real.iter_frames(rec, 0, args.frames))
        T = len(frames)
        labelled = rec.labels_px is not None
        roi = label_roi(rec) if labelled else SPONGE_ROI
        entry = {"roi": list(roi)}
        sizes = [(rec.frame_size[0], rec.frame_size[1])] + ([] if args.full_only else [(640, 480)])
        for size in sizes:
            s = (size[0] / rec.frame_size[0], size[1] / rec.frame_size[1])
            fr = (
                frames if s == (1.0, 1.0) else [cv2.resize(f, size, cv2.INTER_AREA) for f in frames]
            )
            truths = [scaled_truth(rec, t, size) if labelled else None for t in range(T)]
            r = scale_roi(roi, s)
            key = f"{size[0]}x{size[1]}"
            rod = None if args.pusher_rod == "none" else args.pusher_rod
            gc, masks = run_method(grabcut_maker(r, rod, dict(args.set)), fr, truths, args.warmup)
            hsv, _ = run_method(hsv_maker(r), fr, truths, args.warmup)
            gc["cpu_ratio_to_hsv"] = round(gc["cpu_ms"] / max(hsv["cpu_ms"], 1e-3), 2)
            if labelled and s == (1.0, 1.0):
                gc.update(label_agreement(rec, masks))
                gc.update(label_edge_bound(rec, frames, masks))
                gc.update(error_by_region(rec, frames, masks))
            entry[key] = {"grabcut": gc, "hsv": hsv}
            if args.png is not None and name == "sponge_shortside" and s == (1.0, 1.0):
                ids = [t for t in (0, 50, T - 1) if t < T]
                contour_png(args.png, frames, masks, ids)
        report["segmentation"][name] = entry
        if rec.finger_xy_px is not None:
            pusher = track_pusher(frames)
            ref = rec.finger_xy_px[:T]
            err = np.linalg.norm(pusher.xy_px - ref, axis=1)
            still = np.linalg.norm(ref[:1] - ref, axis=1)
            report["pusher"][name] = {
                "median_px": round(float(np.median(err)), 2),
                "max_px": round(float(err.max()), 2),
                "max_frame": int(np.argmax(err)),
                "detected_frames": int(pusher.valid.sum()),
                "nothing_moves_median_px": round(float(np.median(still)), 2),
                "nothing_moves_max_px": round(float(still.max()), 2),
                "radius_px": round(pusher.radius_px, 1),
                "readme_radius_px": rec.finger_radius_px,
            }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()

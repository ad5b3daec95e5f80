"""Benchmark: `deformjax view` of a trajectory with its track -- seconds and .rrd size (JSON).

Times, after a warm-up pass (imports, first writes), the median of ``--repeats`` runs of each
part of ``deformjax view TRAJECTORY --track TRACK``: opening the inputs as a scene
(:func:`deformjax.viz.scene.load_scene`; frames and masks are read lazily, later), writing the
Rerun recording (:func:`deformjax.viz.rerun_log.log_scene`, which decodes the frames as it logs
them) and writing the overlay video (:func:`deformjax.viz.video.write_overlay_video`).
``view_s`` is open + recording, the command's work for the target (at most 30 s for 800 frames
on 2 cores); ``view_cpu_s`` is its CPU time (all threads), which contention from other jobs
inflates much less than the wall-clock time. The reference, ``read_s``, is opening the scene
and decoding every frame and mask while logging nothing: what any viewer pays to read the
data; ``ratio_to_read`` is ``view_s / read_s``. Size: the .rrd in MB beside the raw size of
what it holds (the frames, clouds, particles and graphs as uncompressed arrays), the 100 MB
target, and the ratio.
The load average at start and end is printed too: contention from other jobs inflates times.

    python experiments/bench_view.py TRAJ.npz --track TRACKS.npz --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path


def raw_megabytes(scene, max_points: int) -> float:
    """Uncompressed size of what the recording logs: RGB + depth + mask per stored frame, the
    subsampled cloud and particles, the graphs (positions + edge pairs)."""
    n = 0
    if scene.frames is not None:
        for _, rgb, depth in scene.frames():
            n += rgb.nbytes + (0 if depth is None else depth.nbytes)
    if scene.object_mask is not None and scene.image_size is not None:
        n += scene.num_frames * scene.image_size[0] * scene.image_size[1]
    for cloud in (scene.cloud, scene.particles):
        if cloud is not None:
            n += scene.num_frames * min(cloud.shape[1], max_points) * 12
    for tr in scene.tracks.values():
        n += tr.positions.nbytes + 8 * int(tr.adjacency.sum())
    return n / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trajectory")
    ap.add_argument("--track", required=True)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--max-points", type=int, default=2048)
    ap.add_argument("--jpeg-quality", type=int, default=80)
    ap.add_argument("--no-video", action="store_true", help="skip timing the overlay video")
    args = ap.parse_args()

    from deformjax.viz import rerun_log, scene, video

    load0 = os.getloadavg()[0]
    out = Path(tempfile.mkdtemp(prefix="bench_view_"))
    times: dict[str, list[float]] = {
        "read_s": [],
        "load_s": [],
        "rrd_s": [],
        "video_s": [],
        "view_cpu_s": [],
    }
    for k in range(args.repeats + 1):  # pass 0 warms up
        t0 = time.perf_counter()
        s = scene.load_scene(args.trajectory, args.track)
        for t, _, _ in s.frames() if s.frames is not None else ():
            if s.object_mask is not None:
                s.object_mask(t)
        if k:
            times["read_s"].append(time.perf_counter() - t0)
        t0, c0 = time.perf_counter(), time.process_time()
        s = scene.load_scene(args.trajectory, args.track)
        t1 = time.perf_counter()
        rerun_log.log_scene(
            s,
            out / "view.rrd",
            max_points=args.max_points,
            jpeg_quality=args.jpeg_quality,
            progress=False,
        )
        t2, c2 = time.perf_counter(), time.process_time()
        if not args.no_video:
            video.write_overlay_video(s, out / "view.mp4", progress=False)
        t3 = time.perf_counter()
        if k:
            times["load_s"].append(t1 - t0)
            times["rrd_s"].append(t2 - t1)
            times["video_s"].append(t3 - t2)
            times["view_cpu_s"].append(c2 - c0)
    if args.no_video:
        del times["video_s"]
    med = {k: statistics.median(v) for k, v in times.items() if v}
    view_s = med["load_s"] + med["rrd_s"]
    rrd_mb = (out / "view.rrd").stat().st_size / 1e6
    raw_mb = raw_megabytes(s, args.max_points)
    result = {
        "frames": s.num_frames,
        "frames_stored": None if s.frames is None else sum(1 for _ in s.frames()),
        "image_size": list(s.image_size) if s.image_size else None,
        "repeats": args.repeats,
        **{k: round(v, 3) for k, v in med.items()},
        "view_s": round(view_s, 3),
        "ratio_to_read": round(view_s / med["read_s"], 2),
        "target_view_s": 30.0,
        "rrd_mb": round(rrd_mb, 2),
        "raw_mb": round(raw_mb, 1),
        "rrd_over_raw": round(rrd_mb / raw_mb, 4),
        "target_rrd_mb": 100.0,
        "video_mb": None if args.no_video else round((out / "view.mp4").stat().st_size / 1e6, 2),
        "max_points": args.max_points,
        "jpeg_quality": args.jpeg_quality,
        "cpu_count": os.cpu_count(),
        "loadavg_start": round(load0, 2),
        "loadavg_end": round(os.getloadavg()[0], 2),
    }
    for f in out.iterdir():
        f.unlink()
    out.rmdir()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()

"""Benchmark: perception per 640x480 frame (JSON on stdout).

* ``segmentation_deprojection_ms``: ``Segmenter.__call__`` (HSV back-projection, filtering,
  morphology, depth crop) + ``point_cloud`` (cv2.depthTo3d, 4096-point cap). Target <= 10 ms.
  OpenCV runs single-threaded (``cv2.setNumThreads(1)``), as one worker per core would.
* ``markers_ms``: ``detect_fingertips`` (ArUco detection of three markers, IPPE_SQUARE PnP, depth
  plane refinement).
* reference, measured in the same run: ``reference_cvtcolor_ms`` (one RGB->HSV conversion of the
  frame) and ``reference_numpy_deprojection_ms`` (plain-NumPy pinhole deprojection of the whole
  depth image); the ratios make numbers from a loaded machine comparable.

Frames: the synthetic world's (``deformjax.sim.simulate``, small sponge) when it is available,
else a drawn scene (colored ellipse, textured table, three ArUco cards). Median of ``--repeats``
after ``--warmup`` runs (the minimum is printed too: on a shared CPU it is the closer estimate
of the uncontended cost).

    python experiments/bench_perception.py [--repeats 50]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import cv2
import numpy as np

from deformjax import perception


def drawn_scene():
    rng = np.random.default_rng(0)
    H, W = 480, 640
    K = np.array([[475.0, 0, 319.5], [0, 475, 239.5], [0, 0, 1]])
    scale = 0.000125
    rgb = np.clip(rng.normal(120, 10, (H, W, 3)), 0, 255).astype(np.uint8)
    obj = np.zeros((H, W), np.uint8)
    cv2.ellipse(obj, (320, 250), (110, 70), 15, 0, 360, 1, -1)
    rgb[obj > 0] = (40, 175, 60)
    depth_m = np.where(obj > 0, 0.29, 0.32)
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_50)
    for i, (x, y) in enumerate(((150, 100), (470, 100), (320, 420))):
        m = cv2.aruco.generateImageMarker(d, i, 28, borderBits=1)
        m = cv2.copyMakeBorder(m, 6, 6, 6, 6, cv2.BORDER_CONSTANT, value=255)
        rgb[y - 20 : y + 20, x - 20 : x + 20] = m[..., None]
        depth_m[y - 20 : y + 20, x - 20 : x + 20] = 0.28
    return rgb, np.round(depth_m / scale).astype(np.uint16), K, scale, (300, 240, 30, 20), "drawn"


def sim_scene():
    from deformjax import sim

    traj = sim.simulate("small_sponge", seed=0, frames=10, chunk=10, render=True)
    t = 5  # mid-squeeze: the three markers face the camera
    rgb, depth = np.asarray(traj.rgb[t]), np.asarray(traj.depth[t])
    mask = np.asarray(traj.object_mask[t], bool)
    ys, xs = np.nonzero(mask)
    roi = (int(np.median(xs)) - 8, int(np.median(ys)) - 8, 16, 16)
    return (
        rgb,
        depth,
        np.asarray(traj.intrinsics),
        float(traj.depth_scale),
        roi,
        "synthetic small_sponge, frame 5",
    )


def timeit(fn, repeats, warmup):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times)), 1e3 * float(np.min(times))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument(
        "--drawn", action="store_true", help="use the drawn scene even if the sim exists"
    )
    args = ap.parse_args()
    try:
        scene = drawn_scene() if args.drawn else sim_scene()
    except Exception:  # the synthetic world is not there (yet): the drawn scene
        scene = drawn_scene()
    rgb, depth, K, scale, roi, source = scene
    cv2.setNumThreads(1)
    seg = perception.make_segmenter(rgb, depth, roi=roi, depth_scale=scale, intrinsics=K)
    detector = perception.MarkerConfig().detector()

    def segment_and_deproject():
        perception.point_cloud(depth, seg(rgb, depth), K, scale, max_points=4096)

    def markers():
        perception.detect_fingertips(rgb, depth, K, scale, detector=detector)

    u, v = np.meshgrid(np.arange(rgb.shape[1]), np.arange(rgb.shape[0]))

    def numpy_deprojection():
        z = depth * scale
        np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)

    r = dict(repeats=args.repeats, warmup=args.warmup)
    seg_ms, seg_min = timeit(segment_and_deproject, **r)
    mk_ms, mk_min = timeit(markers, **r)
    ref_cvt, _ = timeit(lambda: cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV), **r)
    ref_np, _ = timeit(numpy_deprojection, **r)
    _, seen = perception.detect_fingertips(rgb, depth, K, scale, detector=detector)
    print(
        json.dumps(
            {
                "frame": f"{rgb.shape[1]}x{rgb.shape[0]}",
                "source": source,
                "opencv_threads": 1,
                "points": int(seg(rgb, depth).sum()),
                "markers_seen": int(seen.sum()),
                "segmentation_deprojection_ms": round(seg_ms, 3),
                "markers_ms": round(mk_ms, 3),
                "segmentation_deprojection_min_ms": round(seg_min, 3),
                "markers_min_ms": round(mk_min, 3),
                "reference_cvtcolor_ms": round(ref_cvt, 3),
                "reference_numpy_deprojection_ms": round(ref_np, 3),
                "segmentation_vs_cvtcolor": round(seg_ms / ref_cvt, 2),
                "segmentation_vs_numpy_deprojection": round(seg_ms / ref_np, 2),
                "target_segmentation_deprojection_ms": 10.0,
                "machine": platform.processor() or platform.machine(),
                "note": "CPU shared with other jobs while measured: numbers are noisy",
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()

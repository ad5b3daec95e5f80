"""Benchmark: frames per second of the synthetic world, and optical flow on its frames (JSON).

Speed. Times, after a warm-up (compilation), the median of ``--repeats`` runs of one chunk of
``--chunk`` frames at 640x480: physics alone (``render=False``), physics + rendering with the
textured renderer (``shading="textured"``, the default) and with the untextured one
(``shading="flat"``: uniform colour, one Lambert shade per triangle, the reference measured in
the same run), and each renderer alone (``render.render_frames`` on that chunk's particles).
Ratios: ``fps / 30`` (the 30 frames/s target; thesis: 30 Hz recordings) and textured / flat.
Run on a quiet machine: CPU contention from other jobs lowers the numbers (the load average at
start and end is printed with them). Beside each wall-clock rate, ``*_cpu_ms_per_frame`` is the
process' CPU time per frame (all threads), which contention inflates much less: below
2 x 33.3 ms, two otherwise idle cores can keep up with 30 frames/s if the work spreads over both.

Flow. OpenCV's Farneback flow between consecutive rendered frames of a ``--flow-frames`` long
trajectory, on the object's bounding box, sampled at the projections of the visible surface
particles (:mod:`deformjax.sim.flowcheck`), against the particles' projected motion: median and
90th-percentile error (px) over the frame pairs where the median particle moves at least 0.3 px,
for the textured frames and, as the baseline, the flat-coloured ones.

Squeeze (``--squeeze``, instead of the above): for every object and ``--seeds`` seeds, a
``--frames`` long trajectory (physics only): the width loss at the deepest lattice row across
the squeezing direction (world x), the deepest rest-shape penetration of the fingers, the lowest
distal-link corner above the palm, and the return to rest after release (RMS and max residual
of the off-palm particles after the best rigid alignment, beside their RMS deformation at the
deepest frame).

    python experiments/bench_sim.py --object small_sponge --chunk 40 --repeats 3
    python experiments/bench_sim.py --squeeze --frames 200 --seeds 0,1,2
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np


def flow_summary(traj) -> dict:
    """Median / 90th-percentile Farneback error (px) at the visible surface particles
    (:func:`deformjax.sim.flowcheck.trajectory_flow_errors`)."""
    from deformjax.sim.flowcheck import trajectory_flow_errors

    err, motion = trajectory_flow_errors(traj)
    if err.size == 0:
        return {"points": 0}
    return {
        "points": int(err.size),
        "median_motion_px": round(float(np.median(motion)), 3),
        "median_error_px": round(float(np.median(err)), 3),
        "p90_error_px": round(float(np.percentile(err, 90)), 3),
    }


def squeeze_summary(name: str, seed: int, frames: int) -> dict:
    """The ``--squeeze`` numbers of one trajectory (see the module docstring)."""
    from deformjax import sim
    from deformjax.sim import hand, objects
    from deformjax.sim.camera import CAMERA

    spec = objects.get_spec(name)
    geom = hand.geometry_for(spec)
    traj = sim.simulate(name, seed, frames, False, min(frames, 200))
    x = traj.particles * np.array([1.0, -1.0, -1.0], np.float32) + CAMERA.position_world
    width = np.ptp(x.reshape(len(traj), *spec.lattice, 3)[..., 0], axis=1)
    off_palm = (np.indices(spec.lattice)[2] > 0).ravel()
    rest = traj.particles[0][off_palm]
    residual = []
    for p in traj.particles[:, off_palm]:
        cp, cr = p.mean(0), rest.mean(0)
        u, _, vt = np.linalg.svd((p - cp).T @ (rest - cr))
        r = (u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt).T
        residual.append(np.linalg.norm((p - cp) @ r.T + cr - rest, axis=1))
    residual = np.array(residual)
    rms = np.sqrt((residual**2).mean(axis=1))
    centres, rots, half = hand.finger_boxes(traj.joints, geom)
    unit = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    corners = centres[:, :, 1, None, :] + np.einsum("kj,tfij->tfki", unit * half[1], rots[:, :, 1])
    return {
        "object": name,
        "seed": seed,
        "frames": frames,
        "closing_path": "low" if geom.distal_path is not None else "bh8",
        "width_loss": round(float(1.0 - (width / width[0]).min()), 3),
        "finger_rest_penetration_mm": round(
            float(hand.finger_penetration(spec, traj.joints, geom).max()) * 1e3, 1
        ),
        "distal_min_height_mm": round(float(corners[..., 2].min()) * 1e3, 2),
        "deepest_rms_deformation_mm": round(float(rms.max()) * 1e3, 3),
        "released_rms_residual_mm": round(float(rms[-1]) * 1e3, 3),
        "released_max_residual_mm": round(float(residual[-1].max()) * 1e3, 3),
        "released_width_change": round(float(np.abs(width[-1] / width[0] - 1).max()), 4),
        "finite": bool(np.isfinite(traj.particles).all()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--object", default="small_sponge")
    parser.add_argument("--chunk", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--flow-frames", type=int, default=60)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--squeeze", action="store_true", help="measure the squeeze instead")
    parser.add_argument("--frames", type=int, default=200, help="--squeeze trajectory length")
    parser.add_argument("--seeds", default="0,1,2", help="--squeeze seeds (comma-separated)")
    args = parser.parse_args()
    if args.squeeze:
        from deformjax.sim.objects import OBJECTS

        seeds = [int(s) for s in args.seeds.split(",")]
        rows = [squeeze_summary(name, seed, args.frames) for name in OBJECTS for seed in seeds]
        print(json.dumps({"squeeze": rows}, indent=2))
        return

    import jax
    import jax.numpy as jnp

    from deformjax import sim
    from deformjax.sim import render, world
    from deformjax.sim.camera import CAMERA

    def run(render_on: bool, shading: str = "textured") -> tuple[float, float]:
        t0, c0 = time.perf_counter(), time.process_time()
        sim.simulate(args.object, args.seed, args.chunk, render_on, args.chunk, shading=shading)
        return time.perf_counter() - t0, time.process_time() - c0

    result = {
        "object": args.object,
        "frames_per_chunk": args.chunk,
        "repeats": args.repeats,
        "resolution": [CAMERA.width, CAMERA.height],
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
    }
    for name, render_on, shading in (
        ("physics", False, "textured"),
        ("physics_and_render", True, "textured"),
        ("physics_and_render_flat", True, "flat"),
    ):
        t0 = time.perf_counter()
        run(render_on, shading)  # warm-up: compile
        result[f"{name}_compile_s"] = round(time.perf_counter() - t0, 2)
        times, cpu = zip(*[run(render_on, shading) for _ in range(args.repeats)], strict=True)
        fps = args.chunk / statistics.median(times)
        result[f"{name}_fps"] = round(fps, 2)
        result[f"{name}_cpu_ms_per_frame"] = round(statistics.median(cpu) / args.chunk * 1e3, 2)
        result[f"{name}_ratio_to_30fps"] = round(fps / 30.0, 3)
    result["physics_and_render_ratio_to_flat"] = round(
        result["physics_and_render_fps"] / result["physics_and_render_flat_fps"], 3
    )

    # Each renderer alone, on the chunk's particles (world frame) and joints.
    traj = sim.simulate(args.object, args.seed, args.chunk, False, args.chunk)
    pos = jnp.asarray(
        traj.particles * np.array([1.0, -1.0, -1.0], np.float32)
        + CAMERA.position_world.astype(np.float32)
    )
    joints = jnp.asarray(traj.joints)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(jnp.arange(args.chunk))
    data = world.object_data(args.object)
    for shading in render.SHADINGS:

        def render_once(sh: str = shading) -> tuple[float, float]:
            t0, c0 = time.perf_counter(), time.process_time()
            out = render.render_frames(
                pos,
                joints,
                keys,
                data.scene,
                True,
                data.tile,
                sh,
                window=data.window,
                hand=data.hand,
            )
            jax.block_until_ready(out)
            return time.perf_counter() - t0, time.process_time() - c0

        render_once()  # warm-up: compile
        times, cpu = zip(*[render_once() for _ in range(args.repeats)], strict=True)
        result[f"render_only_{shading}_ms_per_frame"] = round(
            statistics.median(times) / args.chunk * 1e3, 2
        )
        result[f"render_only_{shading}_cpu_ms_per_frame"] = round(
            statistics.median(cpu) / args.chunk * 1e3, 2
        )
    result["render_only_ratio_textured_to_flat"] = round(
        result["render_only_textured_ms_per_frame"] / result["render_only_flat_ms_per_frame"], 3
    )
    result["load_average_1min_end"] = os.getloadavg()[0]

    result["flow_frames"] = args.flow_frames
    for shading in render.SHADINGS:
        traj = sim.simulate(
            args.object, args.seed, args.flow_frames, True, args.flow_frames, shading=shading
        )
        result[f"flow_{shading}"] = flow_summary(traj)
    result["flow_ratio_flat_to_textured"] = round(
        result["flow_flat"]["median_error_px"] / result["flow_textured"]["median_error_px"], 2
    )
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()

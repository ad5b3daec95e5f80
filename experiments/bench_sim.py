"""Benchmark: simulated and rendered frames per second of the synthetic world (prints JSON).

Times, after a warm-up (compilation), the median of ``--repeats`` runs of one chunk of
``--chunk`` frames: physics alone (``render=False``), physics + rendering, and the renderer alone
(``render.render_frames`` on that chunk's particles, ``render_only_ms_per_frame``). The reference,
measured in the same run, is the 30 frames/s target (thesis: 30 Hz recordings), reported as the
ratio ``fps / 30``. Run on a quiet machine: CPU contention from other jobs lowers the numbers.

    python experiments/bench_sim.py --object small_sponge --chunk 40 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--object", default="small_sponge")
    parser.add_argument("--chunk", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    from deformjax import sim

    def run(render: bool) -> float:
        t0 = time.perf_counter()
        sim.simulate(args.object, seed=0, frames=args.chunk, chunk=args.chunk, render=render)
        return time.perf_counter() - t0

    result = {
        "object": args.object,
        "frames_per_chunk": args.chunk,
        "repeats": args.repeats,
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
    }
    for name, render in (("physics", False), ("physics_and_render", True)):
        t0 = time.perf_counter()
        run(render)  # warm-up: compile
        result[f"{name}_compile_s"] = round(time.perf_counter() - t0, 2)
        times = [run(render) for _ in range(args.repeats)]
        fps = args.chunk / statistics.median(times)
        result[f"{name}_fps"] = round(fps, 2)
        result[f"{name}_ratio_to_30fps"] = round(fps / 30.0, 3)

    # The renderer alone, on the chunk's particles (world frame) and joints.
    import jax
    import jax.numpy as jnp
    import numpy as np

    from deformjax.sim import render, world
    from deformjax.sim.camera import CAMERA

    traj = sim.simulate(args.object, seed=0, frames=args.chunk, chunk=args.chunk, render=False)
    pos = jnp.asarray(
        traj.particles * np.array([1.0, -1.0, -1.0], np.float32)
        + CAMERA.position_world.astype(np.float32)
    )
    joints = jnp.asarray(traj.joints)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(jnp.arange(args.chunk))
    _, _, scene, tile = world._object_data(args.object)

    def render_once() -> float:
        t0 = time.perf_counter()
        jax.block_until_ready(render.render_frames(pos, joints, keys, scene, True, tile))
        return time.perf_counter() - t0

    render_once()  # warm-up: compile
    times = [render_once() for _ in range(args.repeats)]
    result["render_only_ms_per_frame"] = round(statistics.median(times) / args.chunk * 1e3, 2)
    result["render_only_fps"] = round(args.chunk / statistics.median(times), 2)
    result["load_average_1min_end"] = os.getloadavg()[0]
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()

"""Simulate squeeze-and-release trajectories of one object and write one .npz file per trajectory.

Each trajectory follows thesis Section 3.2.2 (a seeded random final hand configuration, 50-point
interpolation with dwells, squeeze, release) in the synthetic world of ``deformjax.sim``: a soft
body on the palm of a simplified BH8-280, seen by an SR305-like overhead RGB-D camera. Files hold
the ground truth (particles, fingertip marker poses, contact flags, joints), the visible-surface
point clouds, object masks and a few preview frames; ``--images`` also stores every RGB-D frame
(compressed, ~1 MB per frame). Trajectory i uses seed ``--seed + i``. Read files back with
``deformjax.io.load_synthetic`` (or ``deformjax.sim.load_trajectory``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from deformjax.sim.objects import OBJECTS

    parser.add_argument(
        "--object", required=True, choices=OBJECTS, help="object of thesis Table 3.1"
    )
    parser.add_argument("--trajectories", type=int, default=20, help="how many trajectories")
    parser.add_argument("--frames", type=int, default=800, help="frames per trajectory (30 Hz)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first trajectory")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--images", action="store_true", help="store every RGB-D frame too")
    parser.add_argument(
        "--no-render",
        action="store_true",
        help="physics and poses only (no frames, masks or clouds)",
    )
    parser.add_argument("--chunk", type=int, default=40, help="frames simulated per jitted chunk")


def main(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from deformjax import sim
    from deformjax.sim.store import record

    if args.trajectories < 1:
        raise SystemExit(f"--trajectories={args.trajectories}: need at least 1")
    if args.frames < 10:
        raise SystemExit(f"--frames={args.frames}: a squeeze-and-release needs at least 10 frames")
    if args.images and args.no_render:
        raise SystemExit("--images needs rendering; drop --no-render")
    args.out.mkdir(parents=True, exist_ok=True)
    files = []
    total = args.trajectories * args.frames
    with tqdm(total=total, unit="frame", desc=f"simulate {args.object}") as bar:
        for i in range(args.trajectories):
            seed = args.seed + i
            bar.set_postfix(trajectory=f"{i + 1}/{args.trajectories}", seed=seed)
            chunks = sim.stream(
                args.object,
                seed=seed,
                frames=args.frames,
                chunk=args.chunk,
                render=not args.no_render,
            )
            traj = record(chunks, args.frames, images=args.images, on_chunk=bar.update)
            path = sim.save_trajectory(
                args.out / f"{args.object}_seed{seed:04d}.npz", traj, images=args.images
            )
            files.append(path.name)
    manifest = {
        "object": args.object,
        "frames": args.frames,
        "seeds": list(range(args.seed, args.seed + args.trajectories)),
        "images": bool(args.images),
        "files": files,
        "format": "deformjax trajectory npz v1",
        "reader": "deformjax.sim.load_trajectory",
    }
    (args.out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    print(f"wrote {len(files)} trajectories to {args.out}")
    return 0

"""Simulate squeeze-and-release trajectories of one object and write one .npz file per trajectory.

Each trajectory follows thesis Section 3.2.2 (a seeded random final hand configuration, 50-point
interpolation with dwells, squeeze, release) in the synthetic world of ``deformjax.sim``: a soft
body on the palm of a simplified BH8-280, seen by an SR305-like overhead RGB-D camera. Files hold
the ground truth (particles, fingertip marker poses, contact flags, joints), the visible-surface
point clouds, object masks and a few preview frames; ``--images`` also stores every RGB-D frame
(compressed, ~1 MB per frame). Trajectory i uses seed ``--seed + i`` and is written to
``OUT/<object>_seed<seed>.npz``; an existing file is replaced only with ``--force``, checked
before anything is simulated. ``OUT/manifest.json`` lists the folder's trajectories: a later run
with other seeds of the same object, frames and images adds its files to it. Read files back with
``deformjax.io.load_synthetic`` (or ``deformjax.sim.load_trajectory``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from deformjax.commands._safety import (
    SEED_MAX,
    UsageError,
    add_force_argument,
    check_outputs,
    int_at_least,
    seed_int,
)

# a squeeze and a release need at least this many frames
MIN_FRAMES = 10


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from deformjax.sim.objects import OBJECTS

    parser.add_argument(
        "--object", required=True, choices=OBJECTS, help="object of thesis Table 3.1"
    )
    parser.add_argument(
        "--trajectories",
        type=int_at_least(1, "trajectories"),
        default=20,
        help="how many trajectories",
    )
    parser.add_argument(
        "--frames",
        type=int_at_least(MIN_FRAMES, "frames: a squeeze and a release"),
        default=800,
        help="frames per trajectory (30 Hz)",
    )
    parser.add_argument("--seed", type=seed_int, default=0, help="seed of the first trajectory")
    parser.add_argument(
        "--out",
        type=Path,
        required=True,
        help="output folder (OUT/<object>_seed<seed>.npz per trajectory, OUT/manifest.json)",
    )
    add_force_argument(parser)
    parser.add_argument("--images", action="store_true", help="store every RGB-D frame too")
    parser.add_argument(
        "--no-render",
        action="store_true",
        help="physics and poses only (no frames, masks or clouds)",
    )
    parser.add_argument(
        "--chunk",
        type=int_at_least(1, "frames"),
        default=40,
        help="frames simulated per jitted chunk",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _settings(args: argparse.Namespace) -> dict:
    """What the trajectories of one folder share: object, frame count, images and rendering."""
    return {
        "object": args.object,
        "frames": args.frames,
        "images": bool(args.images),
        "render": not args.no_render,
    }


def _old_settings(old: dict, now: dict) -> dict:
    """A manifest's settings, in ``now``'s keys; a manifest that does not record ``render``
    (written before it was) is taken to match this run's."""
    return {k: old.get(k, now[k] if k == "render" else None) for k in now}


def _read_manifest(path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise UsageError(
            f"{str(path)!r} cannot be read as a manifest ({err}); move it away, or pass --force "
            "to write one for this run's files"
        ) from None


def _manifest(args: argparse.Namespace, files: list[str]) -> dict:
    """The folder's manifest: this run's trajectories, with those an earlier run of the same
    object, frames, images and rendering listed there (its seeds kept, this run's replacing
    them)."""
    settings = _settings(args)
    seeds = list(range(args.seed, args.seed + args.trajectories))
    path = args.out / "manifest.json"
    if path.exists():
        try:  # unreadable: _check has refused it already, unless --force rewrites it
            old = _read_manifest(path)
        except UsageError:
            old = {}
        if old and _old_settings(old, settings) == settings:
            kept = [(s, f) for s, f in zip(old["seeds"], old["files"]) if s not in seeds]
            pairs = sorted(kept + list(zip(seeds, files)))
            seeds, files = [s for s, _ in pairs], [f for _, f in pairs]
    return {
        **settings,
        "seeds": seeds,
        "files": files,
        "format": "deformjax trajectory npz v1",
        "reader": "deformjax.sim.load_trajectory",
    }


def _check(args: argparse.Namespace) -> None:
    """Before anything is simulated: the options agree, no trajectory file is replaced without
    --force, and the manifest describes the folder (another object, frame count or images
    setting in it needs --force, which rewrites it for this run's files)."""
    if args.images and args.no_render:
        raise UsageError("--images needs rendering; drop --no-render")
    if args.out.exists() and not args.out.is_dir():
        raise UsageError(f"--out {str(args.out)!r} is a file; --out names a folder")
    last = args.seed + args.trajectories - 1  # trajectory i takes seed --seed + i
    if last > SEED_MAX:
        raise UsageError(
            f"--seed {args.seed} with --trajectories {args.trajectories} reaches seed {last}, "
            f"above the largest seed {SEED_MAX}: give a smaller --seed"
        )
    seeds = range(args.seed, args.seed + args.trajectories)
    outputs = [args.out / f"{args.object}_seed{s:04d}.npz" for s in seeds]
    check_outputs(outputs, force=args.force)
    manifest = args.out / "manifest.json"
    if manifest.exists() and not args.force:
        now = _settings(args)
        old = _old_settings(_read_manifest(manifest), now)
        if old != now:
            raise UsageError(
                f"{str(args.out)!r} holds trajectories of other settings "
                f"({', '.join(f'{k} {v}' for k, v in old.items())}; its manifest.json): "
                "choose another --out, or pass --force to list only this run's files"
            )


def main(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from deformjax import sim
    from deformjax.sim.store import record

    try:
        _check(args)
    except UsageError as err:
        print(f"simulate: {err}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    files = []
    total = args.trajectories * args.frames
    with tqdm(
        total=total, unit="frame", desc=f"simulate {args.object}", disable=args.no_progress
    ) as bar:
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
    manifest = _manifest(args, files)
    (args.out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    print(
        f"wrote {len(files)} trajectories to {args.out} ({files[0]}"
        f"{' ... ' + files[-1] if len(files) > 1 else ''}; manifest.json lists "
        f"{len(manifest['files'])})"
    )
    return 0

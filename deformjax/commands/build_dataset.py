"""Turn tracked trajectories (track files from `deformjax track`) into a padded graph dataset.

Each frame of each trajectory becomes one graph (thesis Section 4.1: object nodes plus three
fingertip contact nodes, Savitzky-Golay velocities, 5 past velocities, contact edges within 2.3 cm)
labelled with the next frame's object-node velocities. The trajectories are split 80/10/10 by
trajectory (16/2/2 for 20 files), seeded, and the min-max normalisation is fitted on the training
split. Without track files, `--demo N` builds N analytic squeezed-box trajectories instead.
"""

from __future__ import annotations

import argparse
import glob
import os
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("tracks", nargs="*", help="track files (.npz) or folders of them")
    parser.add_argument("-o", "--output", required=True, help="dataset file to write (.npz)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the train/val/test split")
    parser.add_argument(
        "--demo",
        type=int,
        default=0,
        metavar="N",
        help="ignore TRACKS and build N analytic demo trajectories",
    )
    parser.add_argument("--demo-frames", type=int, default=200, help="frames per demo trajectory")
    parser.add_argument(
        "--contact-radius", type=float, default=0.023, help="contact sphere radius (m)"
    )
    parser.add_argument(
        "--savgol-window", type=int, default=9, help="Savitzky-Golay window (frames, odd)"
    )
    parser.add_argument(
        "--savgol-order", type=int, default=2, help="Savitzky-Golay polynomial order"
    )
    parser.add_argument("--history", type=int, default=5, help="past velocities in the node state")


def _expand(paths: list[str]) -> list[str]:
    out = []
    for p in paths:
        if os.path.isdir(p):
            found = sorted(glob.glob(os.path.join(p, "*.npz")))
            if not found:
                raise ValueError(f"folder {p!r} holds no .npz track files")
            out.extend(found)
        else:
            out.append(p)
    return out


def main(args: argparse.Namespace) -> int:
    from deformjax.dynamics import GraphConfig, build_dataset, demo_tracks, save_dataset

    cfg = GraphConfig(
        contact_radius_m=args.contact_radius,
        savgol_window=args.savgol_window,
        savgol_order=args.savgol_order,
        history=args.history,
    )
    if args.demo:
        items = [demo_tracks(seed=i, frames=args.demo_frames) for i in range(args.demo)]
        names = [f"demo_{i}" for i in range(args.demo)]
    else:
        if not args.tracks:
            print("build-dataset: give track files (or --demo N)", file=sys.stderr)
            return 2
        items = _expand(args.tracks)
        names = None
    try:
        ds = build_dataset(items, cfg, seed=args.seed, names=names)
    except (ValueError, FileNotFoundError) as err:
        print(f"build-dataset: {err}", file=sys.stderr)
        return 1
    save_dataset(args.output, ds)
    sizes = {k: len(v) for k, v in ds.split.items()}
    print(
        f"wrote {args.output}: {ds.num_samples} graphs of {ds.nodes.shape[1]} nodes / {ds.senders.shape[1]} "
        f"edges from {len(ds.trajectories)} trajectories (split {sizes})"
    )
    return 0

"""Turn tracked trajectories (track files from `deformjax track`) into a padded graph dataset.

Each frame of each trajectory becomes one graph (thesis Section 4.1: object nodes plus the
contact nodes -- three fingertips, or the pusher of a 2-D track -- Savitzky-Golay velocities, 5 past
velocities, contact edges within the contact radius: 2.3 cm for metre tracks, the file's own for
pixel tracks) labelled with the next frame's object-node velocities. 3-D and 2-D track files are
both accepted, but never mixed: all inputs must share one point dimension, unit ("m" or "px"),
number of contact nodes and contact radius, else the command names the files that differ; pixel
tracks that record the width of the frames they were tracked on must share it too (a pixel of a
frame resized to half the width is twice as large), unless `--allow-mixed-widths`. The
trajectories are split 80/10/10 by trajectory (16/2/2 for 20 files), seeded, and the min-max
normalisation is fitted on the training split, so at least 3 trajectories are needed, each given
once (a copy under another name is found by its content). With only a few recordings, split them
by name instead: `--val FILE` and `--test FILE` (each repeatable, files or folders) put those
trajectories in validation and test, and the other TRACKS train (at least one training and one
validation trajectory; the test split may be left empty). Without track files, `--demo N` builds N
analytic squeezed-box trajectories instead. An existing OUTPUT is replaced only with `--force`,
and never when it is an input.
"""

from __future__ import annotations

import argparse
import glob
import os
import sys

from deformjax.commands._safety import (
    UsageError,
    add_force_argument,
    check_outputs,
    int_at_least,
    positive_float,
    seed_int,
)

# The 80/10/10 split gives validation and test one trajectory each from 3 on (split_trajectories).
MIN_TRAJECTORIES = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("tracks", nargs="*", help="track files (.npz) or folders of them")
    parser.add_argument("-o", "--output", required=True, help="dataset file to write (.npz)")
    add_force_argument(parser)
    parser.add_argument("--seed", type=seed_int, default=0, help="seed of the train/val/test split")
    parser.add_argument(
        "--val",
        action="append",
        default=[],
        metavar="FILE",
        help="a track file (or folder) for the validation split instead of the seeded split; "
        "repeatable. With --val/--test the other TRACKS are the training split",
    )
    parser.add_argument(
        "--test",
        action="append",
        default=[],
        metavar="FILE",
        help="a track file (or folder) for the test split (held out from training and epoch "
        "selection); repeatable",
    )
    parser.add_argument(
        "--demo",
        type=int_at_least(MIN_TRAJECTORIES, "trajectories"),
        default=None,
        metavar="N",
        help="ignore TRACKS and build N analytic demo trajectories",
    )
    parser.add_argument(
        "--demo-frames",
        type=int_at_least(2, "frames per demo trajectory"),
        default=200,
        help="frames per demo trajectory",
    )
    parser.add_argument(
        "--contact-radius",
        type=positive_float("in the track files' units"),
        default=None,
        help="contact radius in the track files' units (default: the files' own contact_radius, "
        "else 0.023 for metre tracks)",
    )
    parser.add_argument(
        "--allow-mixed-widths",
        action="store_true",
        help="build from pixel track files tracked on frames of different widths, where their "
        "pixels are one size all the same (e.g. a cropped recording); refused by default, since "
        "a recording resized to another width has pixels of another size",
    )
    parser.add_argument(
        "--savgol-window", type=int, default=9, help="Savitzky-Golay window (frames, odd)"
    )
    parser.add_argument(
        "--savgol-order", type=int, default=2, help="Savitzky-Golay polynomial order"
    )
    parser.add_argument(
        "--history",
        type=int_at_least(1, "past velocities"),
        default=5,
        help="past velocities in the node state",
    )


def _expand(paths: list[str]) -> list[str]:
    """Track files: the files given and the ``.npz`` files of the folders given, each once;
    a missing path, an empty folder or a file given twice is a ``UsageError``."""
    out = []
    for p in paths:
        if os.path.isdir(p):
            found = sorted(glob.glob(os.path.join(p, "*.npz")))
            if not found:
                raise UsageError(f"folder {p!r} holds no .npz track files")
            out.extend(found)
        elif os.path.exists(p):
            out.append(p)
        else:
            raise UsageError(f"track file {p!r} does not exist")
    seen = {}
    for p in out:
        key = os.path.realpath(p)
        if key in seen:
            also = "" if seen[key] == p else f" (also as {seen[key]!r})"
            raise UsageError(
                f"{p!r} is given twice{also}; a trajectory in two splits would score the model "
                f"on what it trained on"
            )
        seen[key] = p
    return out


def _explicit_split(args) -> tuple[list[str], dict[str, list[int]]]:
    """The track files and the split ``--val`` / ``--test`` name: those files in validation and
    test, the other TRACKS (a file named by --val/--test may be among them too) in training."""
    val, test = _expand(args.val), _expand(args.test)
    both = {os.path.realpath(p) for p in val} & {os.path.realpath(p) for p in test}
    if both:
        raise UsageError(
            f"{sorted(both)} named by both --val and --test; a trajectory belongs to one split"
        )
    named = {os.path.realpath(p) for p in val + test}
    train = [p for p in _expand(args.tracks) if os.path.realpath(p) not in named]
    if not train:
        raise UsageError("no training trajectories: give TRACKS besides the --val/--test files")
    if not val:
        raise UsageError(
            "--test without --val: training selects its epoch on validation trajectories; name "
            "at least one with --val"
        )
    items = _expand([*train, *val, *test])  # refuses a copy given under two names
    n_train, n_val = len(train), len(val)
    split = {
        "train": list(range(n_train)),
        "val": list(range(n_train, n_train + n_val)),
        "test": list(range(n_train + n_val, len(items))),
    }
    return items, split


def _check_settings(args) -> None:
    if args.savgol_window < 3 or args.savgol_window % 2 == 0:
        raise UsageError(f"--savgol-window must be an odd number >= 3, got {args.savgol_window}")
    if not 0 <= args.savgol_order < args.savgol_window:
        raise UsageError(
            f"--savgol-order must be in [0, --savgol-window), got {args.savgol_order} "
            f"(window {args.savgol_window})"
        )
    if args.demo and args.demo_frames <= args.savgol_window:
        raise UsageError(
            f"--demo-frames {args.demo_frames} is too short for the Savitzky-Golay window "
            f"{args.savgol_window}: give more frames than the window"
        )


def _check_radii(paths: list[str]) -> None:
    """Track files of one kind whose own contact radii differ (``track-video`` measures each
    from its pusher's ball, so recordings of one setup differ by a fraction of a pixel): a
    ``UsageError`` that lists them and says which ``--contact-radius`` to give them all."""
    import math
    import zipfile

    import numpy as np

    radii, units = {}, "px"
    for p in paths:
        try:
            with np.load(p) as f:
                if "contact_radius" in f.files:
                    radii[p] = float(f["contact_radius"])
                    if "units" in f.files:
                        units = str(f["units"])
        except (OSError, ValueError, zipfile.BadZipFile):
            continue  # not a track file: the dataset's reader says so, naming it
    if len(set(radii.values())) > 1:
        listed = ", ".join(f"{os.path.basename(p)} {r:.4g}" for p, r in radii.items())
        step = 1e-4 if units == "m" else 1e-2  # rounded up to 0.1 mm, or to 0.01 px
        largest = math.ceil(round(max(radii.values()) / step, 6)) * step
        why = (
            " (recordings of one setup differ by the few tenths of a pixel their ball's "
            "measurement varies)"
            if units != "m"
            else ""
        )
        raise UsageError(
            f"the track files' contact radii differ ({listed}, in {units}); a dataset holds one: "
            f"give it with --contact-radius R, e.g. the largest rounded up, --contact-radius "
            f"{largest:.6g}{why}, or build one dataset per setup"
        )


def main(args: argparse.Namespace) -> int:
    from deformjax.dynamics import GraphConfig, build_dataset, demo_tracks, save_dataset

    try:
        _check_settings(args)
        split = None
        if args.demo and (args.val or args.test):
            raise UsageError("--val/--test name track files; the --demo trajectories have none")
        if args.demo:
            items = [demo_tracks(seed=i, frames=args.demo_frames) for i in range(args.demo)]
            names = [f"demo_{i}" for i in range(args.demo)]
            inputs = []
        elif args.val or args.test:
            items, split = _explicit_split(args)
            inputs, names = items, None
        else:
            if not args.tracks:
                raise UsageError("give track files (or --demo N)")
            items = inputs = _expand(args.tracks)
            names = None
            if len(items) < MIN_TRAJECTORIES:
                raise UsageError(
                    f"{len(items)} track file(s) given; the split by trajectory needs at least "
                    f"{MIN_TRAJECTORIES} (one each for training, validation and test): with fewer, "
                    f"training could not select an epoch and rollout would have nothing unseen "
                    f"to score"
                )
        check_outputs(
            [args.output],
            [*inputs, *args.tracks, *args.val, *args.test],
            force=args.force,
            flag="-o",
        )
        os.makedirs(os.path.dirname(os.path.abspath(args.output)), exist_ok=True)
        cfg = GraphConfig(
            contact_radius=args.contact_radius,
            savgol_window=args.savgol_window,
            savgol_order=args.savgol_order,
            history=args.history,
        )
        try:
            ds = build_dataset(
                items,
                cfg,
                seed=args.seed,
                split=split,
                names=names,
                allow_mixed_widths=args.allow_mixed_widths,
            )
        except ValueError as err:
            # the library checks dimension, units, contact nodes and tracked width first:
            # only the radius differs
            if args.contact_radius is None and "differ in contact radius" in str(err):
                _check_radii(inputs)
            raise
    except UsageError as err:
        print(f"build-dataset: {err}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError) as err:
        # the library's messages name their function; the command's name is enough here
        print(f"build-dataset: {str(err).removeprefix('build_dataset: ')}", file=sys.stderr)
        return 1
    save_dataset(args.output, ds)
    lay = ds.layout
    print(
        f"wrote {args.output}: {ds.num_samples} graphs of {ds.nodes.shape[1]} nodes / "
        f"{ds.senders.shape[1]} edges from {len(ds.trajectories)} trajectories "
        f"({_split_summary(ds)}), {lay.dim}-D in {lay.units}, {lay.num_contact} contact "
        f"node(s), contact radius {lay.contact_radius:g} {lay.units}"
    )
    return 0


def _split_summary(ds, named: int = 4) -> str:
    """Each split's trajectories: their file names where a split has at most ``named``, else
    their number (``train: a.npz, b.npz; val: c.npz; test: 8 trajectories``)."""
    parts = []
    for split, idx in ds.split.items():
        names = [os.path.basename(str(ds.sources[i])) for i in idx]
        listed = ", ".join(names) if 0 < len(names) <= named else f"{len(names)} trajectories"
        parts.append(f"{split}: {listed}")
    return "; ".join(parts)

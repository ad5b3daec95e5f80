"""What the two tracking commands share (``deformjax track`` in 3-D, ``deformjax track-video``
in 2-D): the GNG flags and the :class:`~deformjax.gng.Config` they give, the ``--motion`` and
``--bridging-edges`` defaults for an input, the output paths (a ``.npz`` track file and the PNG
beside it, checked before any work), ``gng.track`` run on host arrays, and the frames the PNG
shows. Each command reads its own input and writes its own summary.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from deformjax.commands._safety import (
    UsageError,
    check_outputs,
    int_at_least,
    positive_float,
    seed_int,
)
from deformjax.pipeline.presets import THESIS_OBJECTS


def comma_floats(n, check=None):
    """An ``argparse`` type: ``n`` comma-separated numbers (``0.2,0.5``); ``check(values)``, where
    given, returns why they are refused (None where they are not)."""

    def parse(text):
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {n} comma-separated numbers, got {text!r}"
            ) from None
        if len(values) != n:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
        why = None if check is None else check(values)
        if why is not None:
            raise argparse.ArgumentTypeError(f"{why}, got {text!r}")
        return values

    return parse


def comma_ints(n, check=None):
    """An ``argparse`` type: ``n`` comma-separated integers (``X,Y,W,H``), ``check`` as
    :func:`comma_floats`'."""
    parse_f = comma_floats(n)

    def parse(text):
        values = parse_f(text)
        if any(v != int(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated integers, got {text!r}")
        values = tuple(int(v) for v in values)
        why = None if check is None else check(values)
        if why is not None:
            raise argparse.ArgumentTypeError(f"{why}, got {text!r}")
        return values

    return parse


def _roi_refusal(roi) -> str | None:
    x, y, w, h = roi
    if x < 0 or y < 0 or w <= 0 or h <= 0:
        return (
            "X,Y,W,H is a rectangle inside the object on the first frame, in pixels from the "
            "image's top-left corner: X, Y >= 0 and W, H > 0"
        )
    return None


roi_px = comma_ints(4, _roi_refusal)
"""An ``argparse`` type: ``--roi X,Y,W,H``, a non-empty rectangle of non-negative pixel
coordinates (that it lies inside the frame is checked on the first frame read)."""

color_rgb = comma_floats(
    3, lambda c: None if all(0 <= v <= 255 for v in c) else "R,G,B are each in 0..255"
)
"""An ``argparse`` type: ``--color R,G,B``, the object's colour, each channel in 0..255."""

depth_range_m = comma_floats(
    2,
    lambda r: None if 0 <= r[0] < r[1] else "NEAR,FAR are depths in metres, 0 <= NEAR < FAR",
)
"""An ``argparse`` type: ``--depth-range NEAR,FAR`` (m), the depth crop."""

marker_ids = comma_ints(
    3, lambda ids: None if min(ids) >= 0 else "marker ids are integers >= 0 (ArUco's)"
)
"""An ``argparse`` type: ``--finger-ids I,J,K``, the markers of fingers 1, 2 and 3."""


def add_gng_arguments(
    p: argparse.ArgumentParser,
    qe_default: float | None,
    qe_unit: str,
    qe_help: str | None = None,
) -> None:
    p.add_argument(
        "--method", choices=("bcgng", "cgng", "gng"), default="bcgng", help="GNG variant"
    )
    p.add_argument(
        "--qe-max",
        type=positive_float(qe_unit),
        default=qe_default,
        help=qe_help or f"QE_max, the Eq. 3.1 target ({qe_unit})",
    )
    p.add_argument(
        "--capacity",
        type=int_at_least(3, "node slots"),
        default=None,
        help="node slots M, the most nodes the graph grows (default 128; the graph stops "
        "there and the summary says so)",
    )
    p.add_argument(
        "--settle-iters",
        type=int_at_least(0, "ADAPTATION iterations on frame 1"),
        default=0,
        metavar="N",
        help="beyond the thesis: at least N ADAPTATION iterations on frame 1 (C-GNG/BC-GNG), so "
        "the grown graph does not creep over the first frames; 300 for tracks that feed "
        "the dynamics (BC-GNG's batch ADAPTATION has converged by then; 0: the thesis)",
    )
    p.add_argument(
        "--min-iters",
        type=int_at_least(0, "ADAPTATION iterations per frame"),
        default=0,
        metavar="N",
        help="ADAPTATION iterations every frame runs at least (0: the thesis, which adapts a "
        "frame only while its QE is above QE_max; 1 or more, beyond the thesis: the graph also "
        "follows motion smaller than QE_max, and creeps on a resting object)",
    )
    p.add_argument(
        "--object",
        choices=THESIS_OBJECTS,
        default=None,
        help="the object's thesis settings (the towel: outlier sigma 0.6 x QE_max for C-GNG and "
        "BC-GNG, the others 4); default: the object a synthetic recording names, else 4",
    )
    p.add_argument(
        "--max-points",
        type=int_at_least(2, "points per frame"),
        default=2048,
        help="points per frame (deterministic subsampling)",
    )
    p.add_argument(
        "--frames",
        type=int_at_least(1, "frames"),
        default=None,
        help="track at most this many frames",
    )
    p.add_argument("--seed", type=seed_int, default=0, help="random seed of GNG")
    p.add_argument(
        "--motion",
        choices=("flow", "none"),
        default=None,
        help="flow (beyond the thesis): before each frame's ADAPTATION the nodes move with the "
        "dense optical flow between the two frames (Farneback, at the nodes' pixels; nodes "
        "without trustworthy flow move with their graph neighbours), so they follow the "
        "material; none: the thesis' tracking. Default: flow where colour frames exist and the "
        "method is continual (bcgng, cgng), else none",
    )
    p.add_argument(
        "--bridging-edges",
        choices=("drop", "keep"),
        default=None,
        help="drop (beyond the thesis): after each frame's ADAPTATION, the edges whose points "
        "(a quarter, half and three quarters along, projected into the image) leave the "
        "object's mask -- across the pressing finger or a slit -- are left out of that frame's "
        "graph; keep: the thesis' edges, removed only by age. Default: drop with --motion flow, "
        "keep with --motion none",
    )
    p.add_argument(
        "--plot-frames",
        type=int_at_least(1, "frames shown in the PNG"),
        default=5,
        help="frames shown in the PNG",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def output_paths(out: str) -> tuple[Path, Path]:
    """``(track file, png)``: OUT.npz + OUT.png, or OUT/tracks.npz + OUT/tracks.png for a folder.
    Creates nothing; an existing file that is not ``.npz`` is a ``UsageError``."""
    out = Path(out)
    if out.suffix == ".npz":
        return out, out.with_suffix(".png")
    if out.exists() and not out.is_dir():
        raise UsageError(
            f"--out {str(out)!r} is an existing file, neither a .npz track file nor a folder; "
            f"give OUT.npz or a folder"
        )
    return out / "tracks.npz", out / "tracks.png"


def prepare_outputs(args, inputs) -> tuple[Path, Path]:
    """:func:`output_paths` checked against ``inputs`` and ``--force``
    (:func:`~deformjax.commands._safety.check_outputs`), with the output folder created."""
    track_path, png_path = output_paths(args.out)
    check_outputs((track_path, png_path), inputs, force=args.force)
    track_path.parent.mkdir(parents=True, exist_ok=True)
    return track_path, png_path


def gng_config(gng, args):
    overrides = {
        "qe_max": float(args.qe_max),
        "settle_iters": int(args.settle_iters),
        "min_iters": int(args.min_iters),
        "object_name": args.object,
    }
    if args.capacity is not None:
        overrides["capacity"] = int(args.capacity)
    return gng.Config.thesis(args.method, **overrides)


def resolve_motion(args, has_frames: bool) -> str:
    """``--motion`` for this run: its default (flow where colour frames exist and the method is
    continual), or the user's choice checked against the method and the input."""
    if args.motion is None:
        return "flow" if has_frames and args.method != "gng" else "none"
    if args.motion == "flow" and args.method == "gng":
        raise UsageError(
            "--motion flow moves the previous frame's nodes, but --method gng grows every frame "
            "from scratch: use --method bcgng or cgng, or --motion none"
        )
    if args.motion == "flow" and not has_frames:
        raise UsageError(
            "--motion flow needs colour frames to measure the image motion, and this input has "
            "none (the demo, a stored cloud): use --motion none"
        )
    return args.motion


def resolve_bridging(args, motion: str, has_masks: bool) -> str:
    """``--bridging-edges`` for this run: drop with flow, keep without, or the user's choice
    checked against the input (dropping needs each frame's object mask)."""
    if args.bridging_edges is None:
        return "drop" if motion == "flow" and has_masks else "keep"
    if args.bridging_edges == "drop" and not has_masks:
        raise UsageError(
            "--bridging-edges drop checks each edge against the frame's object mask, and this "
            "input has no frames to segment (the demo, a stored cloud): use --bridging-edges keep"
        )
    return args.bridging_edges


def run_gng(gng, points, masks, cfg, seed, predicted=None, edge_filter=None):
    """``gng.track`` on host arrays -> numpy states and infos; ``predicted`` is its callback
    (e.g. a :class:`~deformjax.perception.flow.FlowPredictor` for ``--motion flow``), and
    ``edge_filter`` its other one (e.g. a
    :class:`~deformjax.perception.segmentation.MaskEdgeFilter` for ``--bridging-edges drop``)."""
    import jax
    import jax.numpy as jnp

    states, infos = gng.track(
        jnp.asarray(points),
        jnp.asarray(masks),
        cfg,
        jax.random.key(seed),
        predicted=predicted,
        edge_filter=edge_filter,
    )
    return jax.tree_util.tree_map(np.asarray, states), jax.tree_util.tree_map(np.asarray, infos)


def plot_frames(T: int, n: int) -> np.ndarray:
    return np.unique(np.linspace(0, T - 1, max(1, min(n, T))).round().astype(int))

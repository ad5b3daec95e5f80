"""Run the whole pipeline on the embedded synthetic world and write figures, metrics.json and
report.md.

Synthetic squeeze trajectories -> perception (segmentation, point clouds, ArUco fingertip poses) ->
GNG, C-GNG and BC-GNG tracks -> graph datasets -> IN and PropNet training -> rollouts -> one figure
per thesis figure group (Figures 3.10-3.18, 4.6-4.9) under OUT/figures/, every number in
OUT/metrics.json and a report with the thesis' own numbers alongside in OUT/report.md.
Stages are cached under OUT/stages/ keyed by their settings: rerunning skips finished work and an
interrupted run continues where it stopped; a damaged intermediate file is rebuilt.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from deformjax.commands._safety import UsageError, int_at_least, positive_float


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # The choices are the presets' own constants: presets.py imports nothing beyond the standard
    # library, so `--help` stays instant. normalisation and select_by are TrainConfig's, whose
    # module imports JAX and optax: written out here, and a test compares them.
    from deformjax.pipeline.presets import (
        FLOW_SUFFIX,
        METHODS,
        MODELS,
        MOTIONS,
        PRESETS,
        THESIS_OBJECTS,
    )

    parser.add_argument(
        "--preset",
        default="quick",
        choices=sorted(PRESETS) + ["real"],
        help="tiny: seconds (the test); quick: the README's main job (about 5 minutes on 2 cores); "
        "thesis: Section 4.4 in full (5 objects x 20 trajectories x 800 frames, hours); real: "
        "the real recordings of FOLDER tracked, learned and predicted on a held-out press",
    )
    parser.add_argument(
        "folder",
        nargs="?",
        default=None,
        metavar="FOLDER",
        help="--preset real: the folder of real recordings (default ../shared/real beside the "
        "repository)",
    )
    parser.add_argument(
        "--test-recording",
        default=None,
        metavar="NAME",
        help="--preset real: the held-out press (default plasticine_centre, else the first "
        "labelled recording); training takes the other recordings of the same object (the "
        "folder name up to its first '_'), or every other recording where the object has no "
        "other press (the report says so)",
    )
    parser.add_argument(
        "--train-recordings",
        nargs="+",
        default=None,
        metavar="NAME",
        help="--preset real: the training presses by folder name, instead of the held-out "
        "object's other presses (e.g. --test-recording plasticine_centre --train-recordings "
        "plasticine_longside)",
    )
    parser.add_argument(
        "--model",
        choices=MODELS,
        default="relational",
        help="--preset real: the dynamics model trained on the 2-D tracks (relational: "
        "ModelConfig.relational(); in / propnet: the thesis' models)",
    )
    parser.add_argument(
        "--objects",
        nargs="+",
        default=None,
        metavar="OBJECT",
        help=f"objects to run ({' '.join(THESIS_OBJECTS)}); default: the preset's",
    )
    parser.add_argument(
        "--trajectories",
        type=int,
        default=None,
        help="trajectories per object (then give --split too unless it still sums)",
    )
    parser.add_argument(
        "--split",
        type=int,
        nargs=3,
        default=None,
        metavar=("TRAIN", "VAL", "TEST"),
        help="trajectories for training, validation and test",
    )
    parser.add_argument(
        "--models",
        nargs="+",
        choices=MODELS,
        default=None,
        metavar="MODEL",
        help=f"synthetic presets: the dynamics models to train ({' '.join(MODELS)}); default: "
        "the preset's (e.g. --preset thesis --objects small_sponge --models relational trains "
        "the relational model alone at the thesis' size)",
    )
    parser.add_argument(
        "--methods",
        nargs="+",
        choices=METHODS,
        default=None,
        metavar="METHOD",
        help=f"synthetic presets: the GNG variants Chapter 3's experiments compare "
        f"({' '.join(METHODS)}); default: the preset's. The dynamics datasets' tracks are "
        "the preset's per model, or --dynamics-method's",
    )
    parser.add_argument(
        "--dynamics-method",
        # BC-GNG's tracks, the thesis' (Chapter 4) or flow-guided; the presets' DYNAMICS_METHODS
        # also take GNG's and C-GNG's, which only the Preset API offers
        choices=("bcgng", "bcgng" + FLOW_SUFFIX),
        default=None,
        help="synthetic presets: the tracks every dynamics model learns from: bcgng (Chapter 4) "
        "or bcgng_flow (beyond the thesis: the flow-guided BC-GNG, whose nodes follow the "
        "material; tracked for every trajectory, about a minute each at 800 frames). Replaces "
        "the preset's per-model tracks (default: the preset's; the thesis preset's relational "
        "model learns from bcgng_flow, IN and PropNet from bcgng)",
    )
    parser.add_argument("--frames", type=int, default=None, help="frames per trajectory (30 Hz)")
    parser.add_argument(
        "--epochs",
        type=int_at_least(1, "training epochs"),
        default=None,
        help="training epochs of every model (a model's last epochs on multi-step unrolls, the "
        "thesis preset's relational model's 5, are at most these)",
    )
    parser.add_argument(
        "--motion",
        choices=MOTIONS,
        default=None,
        help="flow (default): also track with the flow-guided BC-GNG (bcgng_flow: nodes moved by "
        "the rendered frames' optical flow before each ADAPTATION) and report its drift from the "
        "material beside the thesis' methods; none: Chapter 3's tracking-quality experiments "
        "without it (the datasets' tracks stay the preset's per model, or --dynamics-method's: "
        "the thesis preset's relational model still learns from bcgng_flow)",
    )
    beyond = parser.add_argument_group(
        "beyond the thesis",
        "stabilisers of the dynamics (docs/dynamics_experiments.md); all off by default, so the "
        "presets reproduce the thesis' settings",
    )
    beyond.add_argument(
        "--settle-iters",
        type=int_at_least(0, "ADAPTATION iterations on frame 1"),
        default=None,
        metavar="N",
        help="C-GNG/BC-GNG: at least N ADAPTATION iterations on frame 1, so the grown graph "
        "does not creep over the first frames (gng.Config.settle_iters; try 300)",
    )
    beyond.add_argument(
        "--min-iters",
        type=int_at_least(0, "ADAPTATION iterations per frame"),
        default=None,
        metavar="N",
        help="at least N ADAPTATION iterations on every frame (gng.Config.min_iters; the thesis "
        "adapts a frame only while its QE is above QE_max: 0)",
    )
    beyond.add_argument(
        "--normalisation",
        choices=("minmax", "standard"),
        default=None,
        help="feature/label scaling for training: min-max (thesis) or the z-score",
    )
    beyond.add_argument(
        "--lr",
        type=positive_float("Adam's learning rate"),
        default=None,
        help="Adam learning rate (thesis 1e-3)",
    )
    beyond.add_argument(
        "--velocity-noise",
        type=float,
        default=None,
        metavar="MPS",
        help="std (m/s) of training noise on the input velocity history",
    )
    beyond.add_argument(
        "--multi-step",
        type=int_at_least(1, "frames unrolled"),
        default=None,
        metavar="K",
        help="frames unrolled in the training loss, in every epoch of every model",
    )
    beyond.add_argument(
        "--select-by",
        choices=("val_mse", "val_horizon"),
        default=None,
        help="model selection: single-step validation MSE (thesis) or the free-running 1 mm "
        "horizon on the validation trajectories",
    )
    parser.add_argument(
        "--only",
        nargs="+",
        default=None,
        metavar="EXPERIMENT",
        help="run only these experiments "
        "(sequences runtime displacement correspondence training rollout)",
    )
    parser.add_argument(
        "--force",
        nargs="+",
        default=(),
        metavar="STAGE",
        help="rebuild stages whose name starts with these prefixes "
        "(observe track dataset train rollout)",
    )
    parser.add_argument("--out", default=None, help="output folder (default runs/<preset>)")
    parser.add_argument(
        "--videos",
        action="store_true",
        help="also write OUT/videos/sequences.mp4 and rollout.mp4: the first test trajectory's "
        "graphs and rollouts, a few seconds (deformjax view shows the whole run)",
    )
    parser.add_argument(
        "--jobs",
        type=int_at_least(1, "trainings at a time"),
        default=None,
        metavar="N",
        help="synthetic presets: train at most N models side by side, in threads, and observe "
        "and track as many trajectories at once where no figure shows their timings (default: "
        "the cores this process may use, at most 4); every score and loss is the same for any "
        "N, only the wall time and the seconds a stage took change",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def preset_from_args(args: argparse.Namespace):
    """The preset named by ``--preset`` with the command line's overrides (raises
    ``ValueError``).
    """
    from deformjax.pipeline.presets import get_preset

    base = get_preset(args.preset)
    gng_over = dict(base.gng_overrides)
    if args.settle_iters is not None:
        gng_over["settle_iters"] = args.settle_iters
    if args.min_iters is not None:
        gng_over["min_iters"] = args.min_iters
    train_over = dict(base.train_overrides)
    given = {"epochs"} if args.epochs is not None else set()
    for field, value in (
        ("normalisation", args.normalisation),
        ("velocity_noise_mps", args.velocity_noise),
        ("multi_step", args.multi_step),
        ("learning_rate", args.lr),
        ("select_by", args.select_by),
    ):
        if value is not None:
            train_over[field] = value
            given.add(field)
    if "velocity_noise_mps" in given:  # a noise in m/s replaces a preset's relative one
        given.add("velocity_noise_rel")
        train_over.pop("velocity_noise_rel", None)
    if "multi_step" in given:  # --multi-step unrolls every epoch, not a preset's last ones
        given.add("multi_step_epochs")
    # what the command line sets, it sets for every model: drop it from the per-model budgets;
    # a model's last epochs on unrolls (multi_step_epochs) are at most the --epochs given
    by_model = tuple(
        (
            model,
            tuple(
                (k, min(v, args.epochs) if k == "multi_step_epochs" and "epochs" in given else v)
                for k, v in fields
                if k not in given
            ),
        )
        for model, fields in base.train_by_model
    )
    preset = get_preset(
        args.preset,
        objects=args.objects,
        models=args.models,
        methods=args.methods,
        dynamics_method=args.dynamics_method,
        # one method given for every model replaces the preset's per-model methods
        dynamics_method_by_model=() if args.dynamics_method is not None else None,
        trajectories=args.trajectories,
        split=args.split,
        frames=args.frames,
        epochs=args.epochs,
        motion=args.motion,
        gng_overrides=tuple(sorted(gng_over.items())),
        train_overrides=tuple(sorted(train_over.items())),
        train_by_model=by_model,
    )
    _check_training(preset)
    return preset


def _check_training(preset) -> None:
    """Every model's training settings as ``dynamics.TrainConfig`` checks them, before any work
    (raises ``ValueError`` naming the model)."""
    from deformjax.dynamics.train_config import TrainConfig

    for model in preset.models:
        try:
            why = TrainConfig(**preset.train_fields(model)).refusal(model)
        except (TypeError, ValueError) as err:
            why = str(err)
        if why is not None:
            raise ValueError(f"the {model} model's training settings: {why}")


# The stages a synthetic preset builds (their unit names start with these) and what a run writes
# into --out beside them.
STAGES = ("observe", "track", "dataset", "train", "rollout")
RUN_FILES = ("preset.json", "metrics.json", "report.md", "figures", "stages", "videos")


def default_jobs(cap: int = 4) -> int:
    """``--jobs``'s default: the cores this process may run on (its CPU affinity, which a
    container's limit sets; else ``os.cpu_count()``), at most ``cap``."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on every platform
        cores = os.cpu_count() or 1
    return max(1, min(cap, cores))


def check_force(prefixes, stages=STAGES) -> None:
    """Each ``--force`` prefix names a stage of ``stages`` (a prefix of one, as ``tr``, or a path
    below one, as ``train/small_sponge``); raises ``UsageError`` for the others, which would
    rebuild nothing."""
    unknown = [
        p for p in prefixes if not any(k.startswith(p) or p.startswith(k + "/") for k in stages)
    ]
    if unknown:
        raise UsageError(
            f"--force {' '.join(unknown)}: names no stage, so nothing would be rebuilt; the "
            f"stages are {', '.join(stages)} (give a prefix such as {stages[-1]}, or "
            f"{stages[-1]}/<name>)"
        )


def _synthetic_run(path: Path) -> bool:
    """Whether ``path`` is a synthetic run's folder: it holds ``preset.json``, which every run
    writes first."""
    return (path / "preset.json").is_file()


def check_out_folder(
    out: str, run_files=RUN_FILES, is_run=_synthetic_run, mark: str = "no preset.json"
) -> None:
    """``--out`` is a new folder, an empty one or a run's own (``is_run(path)``); raises
    ``UsageError`` for a file, and for a folder of other files holding a name of ``run_files``
    (what the run writes), which the run would replace. ``mark``: why the folder is no run's,
    for the message."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise UsageError(f"--out {out!r} is a file; --out names the run's folder")
    if not path.is_dir() or is_run(path):
        return
    clash = [name for name in run_files if (path / name).exists()]
    if clash:
        raise UsageError(
            f"--out {out!r} is not a reproduce run's folder ({mark}) but holds "
            f"{', '.join(clash)}, which the run would replace: choose another --out"
        )


def main(args: argparse.Namespace) -> int:
    if args.preset == "real":
        from deformjax.pipeline.real import main as real_main

        return real_main(args)
    if (
        args.folder is not None
        or args.test_recording is not None
        or args.train_recordings is not None
        or args.model != "relational"
    ):
        print(
            "deformjax reproduce: FOLDER, --test-recording, --train-recordings and --model are "
            "for --preset real",
            file=sys.stderr,
        )
        return 2
    from deformjax.pipeline.run import EXPERIMENTS, reproduce

    try:
        preset = preset_from_args(args)
    except ValueError as err:
        print(f"deformjax reproduce: {err}", file=sys.stderr)
        return 2
    if args.only:
        unknown = sorted(set(args.only) - set(EXPERIMENTS))
        if unknown:
            print(
                f"deformjax reproduce: unknown experiment(s) {unknown}; choose from "
                f"{sorted(EXPERIMENTS)}",
                file=sys.stderr,
            )
            return 2
    out = args.out or f"runs/{preset.name}"
    try:
        check_force(args.force)
        check_out_folder(out)
        jobs = default_jobs() if args.jobs is None else args.jobs
    except UsageError as err:
        print(f"deformjax reproduce: {err}", file=sys.stderr)
        return 2
    status, metrics = reproduce(
        preset,
        out,
        force=tuple(args.force),
        progress=not args.no_progress,
        only=tuple(args.only) if args.only else None,
        jobs=jobs,
    )
    print(
        f"report: {out}/report.md  metrics: {out}/metrics.json  figures: {out}/figures/  "
        f"({metrics['wall_seconds']:.0f} s)"
    )
    for name, msg in metrics.get("failures", {}).items():
        print(f"FAILED {name}: {msg}", file=sys.stderr)
    if args.videos:
        from deformjax.viz.video import write_run_videos

        try:
            paths = write_run_videos(out, f"{out}/videos", progress=not args.no_progress)
        except (ValueError, FileNotFoundError) as err:
            print(f"deformjax reproduce: --videos: {err}", file=sys.stderr)
            return status or 1
        print("videos: " + ", ".join(str(p) for p in paths))
    return status

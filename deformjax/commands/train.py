"""Train an Interaction Network, PropNet or the relational model on a graph dataset (Section 4.4).

Defaults are the thesis' settings: Adam (lr 1e-3, betas 0.9/0.9999), reduce-on-plateau (factor 0.8,
patience 3) on the validation loss, 20 epochs, batch size 1, and the 491,003-parameter model.
Every ``TrainConfig`` field has a flag, and so has every ``ModelConfig`` field a user chooses
(:mod:`deformjax.commands._train_model`); ``--help`` groups them (the thesis' training, options
beyond it for every model, the model, the relational model's own, speed and storage), and
a model refuses an option it does not read with a message rather than ignore it. A checkpoint is
written after every epoch; ``--resume`` continues after an interruption, losing at most the epoch
in progress, with the run's own settings and model: a flag given must agree with them (the
command names each one that does not), except ``--epochs``, which may extend the run but never
shorten it, and the speed and storage flags (``--steps-per-call``, ``--eval-batch-size``,
``--data-parallel``, ``--keep-checkpoints``), which apply; and on the run's own dataset (its
split, its trajectories by content, its graph settings), checked by the library's
:func:`~deformjax.dynamics.checkpoints.check_resumable` on config.json before the first
checkpoint as after it. The dataset needs validation trajectories (they select the best
epoch). The per-epoch train/validation MSE goes to history.json and history.png, the resolved
settings to config.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings

from deformjax.commands import _train_model
from deformjax.commands._safety import (
    UsageError,
    int_at_least,
    nonnegative_float,
    positive_float,
    seed_int,
)

# The training flags and the TrainConfig fields they set: every field has one. A flag left out
# takes, with --resume, the run's own value (its config.json), else TrainConfig's default (the
# thesis'); so resuming needs only the dataset, -o and --resume. (The help texts spell the
# defaults out so that --help does not import JAX.)
_FIELDS = {
    "epochs": "epochs",
    "batch_size": "batch_size",
    "lr": "learning_rate",
    "adam_b1": "adam_b1",
    "adam_b2": "adam_b2",
    "plateau_factor": "plateau_factor",
    "plateau_patience": "plateau_patience",
    "plateau_threshold": "plateau_threshold",
    "seed": "seed",
    "max_train_samples": "max_train_samples",
    "velocity_noise": "velocity_noise_mps",
    "velocity_noise_rel": "velocity_noise_rel",
    "rigid_noise_share": "rigid_noise_share",
    "multi_step": "multi_step",
    "normalisation": "normalisation",
    "select_by": "select_by",
    "weight_decay": "weight_decay",
    "lr_schedule": "lr_schedule",
    "warmup_steps": "warmup_steps",
    "final_lr_fraction": "final_lr_fraction",
    "contact_fraction": "contact_fraction",
    "contact_rule": "contact_rule",
    "multi_step_epochs": "multi_step_epochs",
    "rotation_augment_deg": "rotation_augment_deg",
    "mirror_augment": "mirror_augment",
    "rotation_scale": "rotation_scale",
    "steps_per_call": "steps_per_call",
    "eval_batch_size": "eval_batch_size",
    "data_parallel": "data_parallel",
    "keep_checkpoints": "keep_checkpoints",
}


def _fraction(what: str, *, one: bool, zero: bool = False):
    """An ``argparse`` type: a number in (0, 1), with ``one`` also 1, with ``zero`` also 0."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number ({what}), got {text!r}") from None
        if not (0.0 < value < 1.0 or (one and value == 1.0) or (zero and value == 0.0)):
            interval = ("[0" if zero else "(0") + (", 1]" if one else ", 1)")
            raise argparse.ArgumentTypeError(f"must lie in {interval} ({what}), got {text!r}")
        return value

    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="dataset file from `deformjax build-dataset`")
    parser.add_argument(
        "-o", "--output", required=True, help="output folder (checkpoints, history)"
    )
    _train_model.add_model_choice(parser)
    parser.add_argument(
        "--init-from",
        default=None,
        metavar="RUN",
        help="start from the best parameters (and the normalisation) of another `deformjax "
        "train` output of the same model, with a fresh optimizer (fine-tuning, e.g. a few "
        "--multi-step epochs after single-step training; IN / PropNet)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue from the newest checkpoint in OUTPUT; settings and model flags not "
        "given are the run's own, those given must agree with them",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_thesis_arguments(parser.add_argument_group("training (thesis Section 4.4)"))
    _add_beyond_arguments(parser.add_argument_group("beyond the thesis (every model)"))
    _train_model.add_model_arguments(
        parser.add_argument_group("model (default: the thesis' 491,003-parameter PropNet)")
    )
    relational = parser.add_argument_group(
        "relational model only (beyond the thesis; IN / PropNet refuse these with a message)"
    )
    _add_relational_arguments(relational)
    _train_model.add_input_arguments(relational)
    _add_speed_arguments(
        parser.add_argument_group("speed and storage (the same results, up to float rounding)")
    )


def _add_thesis_arguments(group) -> None:
    group.add_argument("--epochs", type=int_at_least(1, "epochs"), default=None, help="default 20")
    group.add_argument(
        "--batch-size", type=int_at_least(1, "graphs per step"), default=None, help="default 1"
    )
    group.add_argument(
        "--lr",
        type=positive_float("Adam's learning rate"),
        default=None,
        help="Adam's learning rate (default 1e-3)",
    )
    group.add_argument(
        "--adam-b1",
        type=_fraction("Adam's beta1", one=False),
        default=None,
        help="Adam's first-moment decay (default 0.9)",
    )
    group.add_argument(
        "--adam-b2",
        type=_fraction("Adam's beta2", one=False),
        default=None,
        help="Adam's second-moment decay (default 0.9999)",
    )
    group.add_argument(
        "--plateau-factor",
        type=_fraction("learning-rate factor", one=False),
        default=None,
        help="reduce-on-plateau: the learning rate's factor at a reduction (default 0.8)",
    )
    group.add_argument(
        "--plateau-patience",
        type=int_at_least(0, "epochs"),
        default=None,
        help="reduce-on-plateau: epochs without improvement of the validation loss tolerated "
        "before a reduction, PyTorch's meaning (default 3)",
    )
    group.add_argument(
        "--plateau-threshold",
        type=nonnegative_float("relative improvement"),
        default=None,
        help="reduce-on-plateau: the relative improvement of the validation loss that counts "
        "(default 1e-4)",
    )
    group.add_argument("--seed", type=seed_int, default=None, help="default 0")
    group.add_argument(
        "--max-train-samples",
        type=int_at_least(1, "training samples"),
        default=None,
        help="train on a seeded random subset of this many samples (default: all)",
    )


def _add_beyond_arguments(group) -> None:
    group.add_argument(
        "--velocity-noise",
        type=nonnegative_float("m/s"),
        default=None,
        help="std (m/s) of noise on the input velocity history (default 0; the relational "
        "model: a random walk over the history with this std at its newest slot, the input "
        "positions moved as if it were integrated, as GNS trains)",
    )
    group.add_argument(
        "--multi-step",
        type=int_at_least(1, "frames"),
        default=None,
        help="frames unrolled in the loss (default 1)",
    )
    group.add_argument(
        "--normalisation",
        choices=("minmax", "standard"),
        default=None,
        help="feature/label scaling: min-max to [0, 1] (thesis, default) or the z-score (the "
        "tracker's rare velocity jumps make min-max squeeze the typical velocities into a few "
        "hundredths of the range; the relational model always z-scores)",
    )
    group.add_argument(
        "--select-by",
        choices=("val_mse", "val_horizon"),
        default=None,
        help="which epoch is kept as the best: lowest single-step validation MSE (thesis, "
        "default) or longest free-running 1 mm horizon on the validation trajectories (one "
        "rollout per validation trajectory per epoch; the relational model keeps the epoch of "
        "the lowest validation rollout RMSE either way)",
    )
    group.add_argument(
        "--weight-decay",
        type=nonnegative_float("weight decay"),
        default=None,
        help="decoupled weight decay (AdamW; default 0, plain Adam)",
    )


def _add_relational_arguments(group) -> None:
    group.add_argument(
        "--velocity-noise-rel",
        type=nonnegative_float("fraction of the velocity rms"),
        default=None,
        help="the random-walk noise of --velocity-noise given as a fraction of the training "
        "trajectories' velocity rms (object nodes' finite differences, all axes), so one value "
        "fits slow and fast data; excludes --velocity-noise (default 0: off)",
    )
    group.add_argument(
        "--rigid-noise-share",
        type=_fraction("share of the noise's variance", one=True, zero=True),
        default=None,
        help="the share, in [0, 1], of the random walk's variance drawn once per sample for all "
        "its object nodes (a rigid motion of the whole object) rather than per node, each "
        "node's noise keeping its std; needs --velocity-noise or --velocity-noise-rel "
        "(default 0: GNS's per-node walk)",
    )
    group.add_argument(
        "--lr-schedule",
        choices=("constant", "cosine", "exponential"),
        default=None,
        help="learning rate over the whole run (default constant, the thesis'; cosine / "
        "exponential: --warmup-steps of linear warm-up, then a decay to --final-lr-fraction of "
        "--lr at the last step, as learned particle simulators train)",
    )
    group.add_argument(
        "--warmup-steps",
        type=int_at_least(0, "warm-up steps"),
        default=None,
        help="steps of linear warm-up from 0 before a --lr-schedule decay (default 0)",
    )
    group.add_argument(
        "--final-lr-fraction",
        type=_fraction("fraction of --lr", one=True),
        default=None,
        help="the learning rate at the last step of a --lr-schedule decay, as a fraction of --lr "
        "(default 0.01; at most 1)",
    )
    group.add_argument(
        "--contact-fraction",
        type=_fraction("share of the windows", one=False),
        default=None,
        help="the share of each epoch's training windows drawn from the contact windows (those "
        "whose predicted frame is a contact frame by --contact-rule), the epoch keeping its "
        "number of steps (default: every window once per epoch, as the thesis draws them)",
    )
    group.add_argument(
        "--contact-rule",
        choices=("scoring", "touching"),
        default=None,
        help="which windows --contact-fraction counts as contact: scoring (default), the phases "
        "the scores use (a fingertip within the dataset's contact radius of the object, or "
        "moving); touching, a fingertip within the model's own contact radius, moving or not",
    )
    group.add_argument(
        "--multi-step-epochs",
        type=int_at_least(1, "epochs"),
        default=None,
        help="with --multi-step k > 1: only the run's last this many epochs train on k-step "
        "unrolls of the model's own predictions, the epochs before on single steps (default: "
        "every epoch)",
    )
    group.add_argument(
        "--rotation-augment-deg",
        type=nonnegative_float("degrees"),
        default=None,
        help="turn each training sample about the camera's z axis (the overhead camera's "
        "vertical) by an angle drawn uniformly in [-DEG, DEG], at most 180; 3-D tracks only "
        "(default 0: no rotation)",
    )
    group.add_argument(
        "--mirror-augment",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="mirror each training sample (x -> -x, before any rotation) with probability 1/2 "
        "(default: off)",
    )
    group.add_argument(
        "--rotation-scale",
        choices=("augmented", "data"),
        default=None,
        help="with --rotation-augment-deg or --mirror-augment, the z-score's per-axis deviations: "
        "augmented (default), those of the turned samples; data, those of the trajectories as "
        "they are",
    )


def _add_speed_arguments(group) -> None:
    group.add_argument(
        "--steps-per-call",
        type=int_at_least(1, "optimizer steps"),
        default=None,
        help="optimizer steps per compiled call (default 64)",
    )
    group.add_argument(
        "--eval-batch-size",
        type=int_at_least(1, "graphs"),
        default=None,
        help="graphs per validation call (default 64)",
    )
    group.add_argument(
        "--data-parallel",
        type=int_at_least(1, "devices"),
        default=None,
        help="devices each batch is split over (default: the most of JAX's devices that divides "
        "--batch-size)",
    )
    group.add_argument(
        "--keep-checkpoints",
        type=int_at_least(1, "checkpoints"),
        default=None,
        help="the newest checkpoints kept in OUTPUT (default 3)",
    )


RUN_FILES = ("config.json", "history.json", "history.png")  # beside checkpoints/ in OUTPUT


def _run_config(output: str) -> dict | None:
    """OUTPUT's ``config.json`` when it is a run's (a JSON object with the run's model and
    training settings), None when there is none; raises ``UsageError`` for another file of that
    name, which training would replace."""
    from deformjax.dynamics.checkpoints import read_run_config

    config = os.path.join(output, "config.json")
    if not os.path.exists(config):
        return None
    saved, why = read_run_config(config)
    if saved is not None:
        return saved
    if _has_checkpoints(output):
        raise UsageError(
            f"{config} is {why}, and {os.path.join(output, 'checkpoints')} holds the run's "
            "checkpoints: copy the run's config.json back (it is written by `deformjax train`) "
            "to continue it with --resume, or train into another output folder (-o)"
        )
    raise UsageError(
        f"{config} is {why}; training would replace it: choose another output folder (-o)"
    )


def _has_checkpoints(output: str) -> bool:
    """Whether OUTPUT holds a run's checkpoints (a numbered folder under ``checkpoints/``)."""
    ckpts = os.path.join(output, "checkpoints")
    return os.path.isdir(ckpts) and any(n.isdigit() for n in os.listdir(ckpts))


def _saved_run(args: argparse.Namespace) -> dict | None:
    """The ``config.json`` of the run ``--resume`` continues in OUTPUT (None: a new run)."""
    return _run_config(args.output) if args.resume else None


def _train_fields(args: argparse.Namespace, saved: dict | None, TrainConfig) -> dict:
    """The TrainConfig fields: the flags given, else the resumed run's own, else the defaults
    (the library refuses a resumed run's settings changed, :data:`~deformjax.dynamics.
    checkpoints.RESUME_MAY_CHANGE` aside)."""
    own = saved["train_cfg"] if saved is not None else {}
    default = TrainConfig()

    def pick(given, saved, default):
        return given if given is not None else (saved if saved is not None else default)

    return {
        f: pick(getattr(args, flag), own.get(f), getattr(default, f)) for flag, f in _FIELDS.items()
    }


def _check_resumed_settings(args: argparse.Namespace, saved: dict, TrainConfig) -> None:
    """A training flag given with ``--resume`` must agree with the run's own setting (its
    config.json), whether or not a checkpoint exists yet; ``--epochs`` and the speed and
    storage flags (:data:`~deformjax.dynamics.checkpoints.RESUME_MAY_CHANGE`) may change.
    Else a ``UsageError`` names each flag and the run's value."""
    from deformjax.commands._train_model import flag
    from deformjax.dynamics.checkpoints import RESUME_MAY_CHANGE

    own = TrainConfig.from_dict(saved["train_cfg"])
    disagree = [
        f"{flag(dest, getattr(args, dest))} (the run's: {flag(dest, getattr(own, field))})"
        for dest, field in _FIELDS.items()
        if field not in RESUME_MAY_CHANGE
        and getattr(args, dest) is not None
        and getattr(args, dest) != getattr(own, field)
    ]
    if disagree:
        raise UsageError(
            f"--resume continues the run in {args.output} with its own training settings (its "
            f"config.json), and {', '.join(disagree)} disagree(s) with them: leave those flags "
            "out to continue the run, or train a new one into another output folder"
        )


def _check_same_run(args: argparse.Namespace, saved: dict, train_cfg, dataset) -> None:
    """The library's check of a resumed run (:func:`~deformjax.dynamics.checkpoints.
    check_resumable`: training settings, split, trajectories by content, graph settings) on the
    run's config.json, so that a run with no checkpoint yet is held to the same as one with
    checkpoints (which the library checks again, against the newest); a difference is a
    ``UsageError`` naming it."""
    from deformjax.dynamics.checkpoints import ResumeRefused, check_resumable

    try:
        check_resumable(args.output, saved, train_cfg, dataset, dataset_name=args.dataset)
    except ResumeRefused as err:
        raise UsageError(str(err)) from None


def _same_path(a: str, b: str) -> bool:
    if os.path.exists(a) and os.path.exists(b):
        return os.path.samefile(a, b)
    return os.path.abspath(a) == os.path.abspath(b)


def _init_from(args: argparse.Namespace, saved: dict | None) -> str | None:
    """The run a new run fine-tunes from (``--init-from``). A resumed run keeps its own start:
    ``--init-from`` given must name the run it was fine-tuned from; left out, that run still
    starts it while no epoch has been checkpointed."""
    if saved is None:
        return args.init_from
    own = (saved.get("init_from") or {}).get("out_dir")
    if args.init_from is not None:
        if own is None or not _same_path(args.init_from, own):
            started = f"was fine-tuned from {own!r}" if own else "was not fine-tuned"
            raise UsageError(
                f"--init-from {args.init_from!r}: the run in {args.output} {started}, and a "
                "resumed run keeps its start; leave --init-from out to continue it, or fine-tune "
                "into another output folder"
            )
        return args.init_from
    return None if _has_checkpoints(args.output) else own


def _check_paths(args) -> None:
    """The output must be a folder (new or a run's) and not the dataset; before any work."""
    out = os.path.abspath(args.output)
    if os.path.exists(out) and not os.path.isdir(out):
        raise UsageError(
            f"-o {args.output!r} is an existing file; -o names the run's output folder"
        )
    if os.path.exists(args.dataset) and os.path.isdir(out):
        if os.path.samefile(out, args.dataset):
            raise UsageError(f"-o {args.output!r} is the dataset; choose an output folder")
    if os.path.isdir(out) and _run_config(args.output) is None:
        theirs = [name for name in RUN_FILES if os.path.exists(os.path.join(out, name))]
        if _has_checkpoints(out):
            raise UsageError(
                f"-o {args.output!r} holds a run's checkpoints but no config.json, which "
                "`deformjax train` writes beside them: copy the run's config.json back to "
                "continue it with --resume, or train into another output folder"
            )
        if theirs:
            raise UsageError(
                f"-o {args.output!r} holds {', '.join(theirs)} but no run's config.json; "
                f"training would replace {'it' if len(theirs) == 1 else 'them'}: choose another "
                "output folder"
            )
    if not args.resume and _has_checkpoints(out):
        raise UsageError(
            f"-o {args.output!r} already holds a run's checkpoints: pass --resume to continue "
            "it, or choose another output folder"
        )
    if args.init_from and os.path.abspath(args.init_from) == out:
        raise UsageError(
            f"--init-from {args.init_from!r} is the output folder; fine-tune into another one"
        )


def main(args: argparse.Namespace) -> int:
    from deformjax.dynamics import ModelConfig, TrainConfig, load_dataset, load_model, train

    try:
        _check_paths(args)
        ds = load_dataset(args.dataset)
        saved = _saved_run(args)
        if saved is None:
            if args.resume:
                print(
                    f"train: note: {args.output} holds no run to resume (no config.json); "
                    "starting a new one",
                    file=sys.stderr,
                )
            model_cfg = _train_model.new_model(args, ds.layout, ModelConfig)
        else:
            _check_resumed_settings(args, saved, TrainConfig)
            model_cfg = _train_model.resumed_model(
                args, saved["model_cfg"], args.output, ModelConfig
            )
        cfg = TrainConfig(**_train_fields(args, saved, TrainConfig))
        if saved is not None:
            _check_same_run(args, saved, cfg, ds)
        init_path = _init_from(args, saved)
        init = load_model(init_path, "best") if init_path else None
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            result = train(
                ds,
                model_cfg,
                cfg,
                args.output,
                resume=args.resume,
                progress=not args.no_progress,
                init_from=init,
            )
        for w in caught:
            if issubclass(w.category, RuntimeWarning):
                print(f"train: note: {w.message}", file=sys.stderr)
            else:
                warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    except UsageError as err:
        print(f"train: {err}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, FloatingPointError) as err:
        print(f"train: {err}", file=sys.stderr)
        return 1
    # the *_phys MSEs are in (units/s)^2 of the dataset: m for metre tracks, px for pixel tracks
    summary = {"best_epoch": result.best_epoch, "units": ds.units, "history": result.history}
    print(json.dumps(summary, indent=1))
    print(
        f"train: the run is in {args.output} (checkpoints/, config.json, history.json, "
        f"history.png); best epoch {result.best_epoch}: roll it out with `deformjax rollout "
        f"{args.output} --dataset {args.dataset}`",
        file=sys.stderr,
    )
    return 0

"""Which model ``deformjax train`` trains: its flags, the ``ModelConfig`` they give, and what a
resumed run keeps.

Every :class:`~deformjax.dynamics.models.ModelConfig` field a user chooses has one flag
(:data:`FIELDS`); ``node_features`` and ``out_features`` are sized for the dataset's graphs
(:meth:`~deformjax.dynamics.models.ModelConfig.fitted_to`). A new run starts from its model's
recipe -- the thesis' PropNet or IN (Section 4.4, 491,003 parameters), the relational model's
(:meth:`~deformjax.dynamics.models.ModelConfig.relational`), or with ``--small``
:meth:`~deformjax.dynamics.models.ModelConfig.small` -- and the flags given replace its fields
(:func:`new_model`). A flag the chosen model does not read is refused with a message naming it,
never ignored: the relational model's inputs and targets for IN / PropNet, the products' dtype
and the literal layout for the relational model (its forward is plain float32 and has no
literal reference), and more than one propagation step for the Interaction Network (PropNet with
L = 1, thesis Section 4.2). A resumed run keeps its own model, the one in its ``config.json``
(:func:`resumed_model`): a model flag given with ``--resume`` must agree with it, else the
command names every flag that disagrees and changes nothing.
"""

from __future__ import annotations

import argparse
import dataclasses

from deformjax.commands._safety import UsageError, int_at_least, positive_float

# The model flags (argparse dests) and the ModelConfig fields they set; a flag left out is None.
FIELDS = {
    "model": "kind",
    "node_encoder": "node_encoder",
    "relation_encoder": "relation_encoder",
    "effect": "effect",
    "decoder_hidden": "decoder_hidden",
    "message_steps": "propagation_steps",
    "matmul_dtype": "matmul_dtype",
    "factorised": "factorised",
    "target": "target",
    "contact_motion": "contact_motion",
    "contact_radius_factor": "contact_radius_factor",
    "contact_orientation": "contact_orientation",
    "rest_geometry": "rest_geometry",
    "rest_displacement": "rest_displacement",
    "rest_strain": "rest_strain",
    "rest_calibration": "rest_calibration",
}
# the fields no flag sets: the sizes of the dataset's graphs
FROM_DATASET = ("node_features", "out_features")
# the fields IN / PropNet read at their defaults only (ModelConfig refuses other values)
RELATIONAL_ONLY = (
    "target",
    "contact_motion",
    "contact_radius_factor",
    "contact_orientation",
    "rest_geometry",
    "rest_displacement",
    "rest_strain",
    "rest_calibration",
)
# the fields of IN / PropNet's forward the relational model does not read
THESIS_ONLY = ("matmul_dtype", "factorised")
# what --small sets (its propagation steps are the model's own, as without it)
WIDTHS = ("node_encoder", "relation_encoder", "effect", "decoder_hidden")


def _sizes(text: str) -> tuple[int, ...]:
    """An ``argparse`` type: layer sizes, comma-separated positive integers (``64,64``)."""
    try:
        sizes = tuple(int(s) for s in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated layer sizes such as 64,64, got {text!r}"
        ) from None
    if any(s < 1 for s in sizes):
        raise argparse.ArgumentTypeError(f"layer sizes must be integers >= 1, got {text!r}")
    return sizes


def add_model_choice(parser) -> None:
    parser.add_argument(
        "--model",
        choices=("propnet", "in", "relational"),
        default=None,
        help="default propnet; relational: the relative-geometry learned simulator (beyond the "
        "thesis: translation-invariant edges, finite-difference velocities, z-score, random-walk "
        "noise from --velocity-noise, the epoch kept by validation rollouts)",
    )
    parser.add_argument(
        "--small",
        action="store_true",
        help="a small model of the same layout (quick runs): widths 32 (--node-encoder 32,32 "
        "--relation-encoder 32,32,32 --effect 32 --decoder-hidden 32,32); the relational model "
        "then takes ModelConfig.small's defaults (3 message steps, --contact-motion past, "
        "--contact-radius-factor 1) unless those flags are given",
    )


def add_model_arguments(group) -> None:
    group.add_argument(
        "--node-encoder",
        type=_sizes,
        default=None,
        metavar="SIZES",
        help="the node encoder's layer sizes (default 200,200; the relational model 64,64)",
    )
    group.add_argument(
        "--relation-encoder",
        type=_sizes,
        default=None,
        metavar="SIZES",
        help="the relation (edge) encoder's layer sizes (default 300,300,200; the relational "
        "model 64,64)",
    )
    group.add_argument(
        "--effect",
        type=int_at_least(1, "latent size"),
        default=None,
        help="the propagators' latent size (default 200; the relational model 64, where the "
        "node and relation encoders must end in it)",
    )
    group.add_argument(
        "--decoder-hidden",
        type=_sizes,
        default=None,
        metavar="SIZES",
        help="the decoder's hidden layer sizes (default 200,200; the relational model 64)",
    )
    group.add_argument(
        "--message-steps",
        type=int_at_least(1, "message-passing steps"),
        default=None,
        help="propagation steps L (default: PropNet 2, the relational model 5; IN is PropNet "
        "with L = 1 and takes no other)",
    )
    group.add_argument(
        "--matmul-dtype",
        choices=("float32", "bfloat16"),
        default=None,
        help="IN / PropNet: operands of the model's matrix products (default float32; beyond "
        "the thesis: bfloat16 is faster on CPUs with AMX/AVX512-BF16 and on GPUs; accumulation "
        "stays float32)",
    )
    group.add_argument(
        "--factorised",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="IN / PropNet: the factorised forward (default) or, with --no-factorised, "
        "Algorithm 7's literal concatenations (the float32 reference: the same function, slower)",
    )


def add_input_arguments(group) -> None:
    group.add_argument(
        "--target",
        choices=("velocity", "acceleration"),
        default=None,
        help="predict v(t+1) (default) or v(t+1) - v(t)",
    )
    group.add_argument(
        "--contact-motion",
        choices=("past", "next"),
        default=None,
        help="the contact nodes' newest velocity: next (default), their motion into the "
        "predicted frame (observed in every frame of a rollout), or past, v(t) as every node",
    )
    group.add_argument(
        "--contact-radius-factor",
        type=positive_float("times the dataset's contact radius"),
        default=None,
        help="the contact edges' reach, times the dataset's contact radius (default 2)",
    )
    group.add_argument(
        "--contact-orientation",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="each fingertip's pressing direction and the node's signed distance along it on "
        "the contact edges (3-D fingertip poses only; default: off)",
    )
    group.add_argument(
        "--rest-geometry",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="every edge also carries its rest-space displacement and length, the rest shape "
        "being each node's first position (MeshGraphNets' mesh-space features; default: off)",
    )
    group.add_argument(
        "--rest-displacement",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="every object node carries its displacement from rest (default: off; the quick "
        "preset's relational model has it)",
    )
    group.add_argument(
        "--rest-strain",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="every edge carries the strain, world minus rest displacement, and its length "
        "(excludes --rest-geometry; default: off; the quick preset's relational model has it)",
    )
    group.add_argument(
        "--rest-calibration",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="its rollouts subtract from every predicted velocity the model's velocity on the "
        "object at rest (frame 0 untouched, no motion in the history), so a still object stays "
        "still (default: off; the quick and thesis presets' relational models have it)",
    )


def flag(dest: str, value) -> str:
    """How a flag reads on the command line: ``--rest-strain``, ``--no-factorised``,
    ``--node-encoder 64,64``."""
    name = dest.replace("_", "-")
    if isinstance(value, bool):
        return f"--{name}" if value else f"--no-{name}"
    if isinstance(value, tuple):
        return f"--{name} {','.join(map(str, value))}"
    return f"--{name} {value}"


def _given(args: argparse.Namespace) -> dict:
    """The ModelConfig fields of the flags given, by flag."""
    return {dest: getattr(args, dest) for dest in FIELDS if getattr(args, dest) is not None}


def _refuse_unread(kind: str, given: dict, defaults) -> None:
    """A flag the model ``kind`` does not read, at a value other than the one it runs with."""
    if kind == "relational":
        unread = [d for d in given if FIELDS[d] in THESIS_ONLY]
        unread = [d for d in unread if given[d] != getattr(defaults, FIELDS[d])]
        why = "the relational model's forward is plain float32 with no literal reference"
    else:
        unread = [d for d in given if FIELDS[d] in RELATIONAL_ONLY]
        unread = [d for d in unread if given[d] != getattr(defaults, FIELDS[d])]
        why = "they are the relational model's inputs and rules (--model relational)"
        if kind == "in" and given.get("message_steps", 1) != 1:
            raise UsageError(
                f"{flag('message_steps', given['message_steps'])}: the Interaction Network is "
                "PropNet with one propagation step (thesis Section 4.2); use --model propnet "
                "for more"
            )
    if unread:
        names = ", ".join(flag(d, given[d]) for d in unread)
        raise UsageError(f"--model {kind} does not read {names}: {why}")


def new_model(args: argparse.Namespace, layout, ModelConfig):
    """The ModelConfig of a new run: the recipe of ``--model`` (or ``--small``'s) with the flags
    given, sized for the dataset's graphs (``layout``: 2D + HD + 2 features, D-dimensional
    velocities)."""
    kind = args.model or "propnet"
    given = {d: v for d, v in _given(args).items() if d != "model"}
    _refuse_unread(kind, given, ModelConfig())
    if args.small:
        base = ModelConfig.small(kind)
    elif kind == "relational":
        base = ModelConfig.relational()
    else:
        base = ModelConfig.thesis(kind)
    fields = {FIELDS[d]: v for d, v in given.items()}
    if kind == "relational":
        sizes = {f: fields.get(f, getattr(base, f)) for f in WIDTHS}
        if not sizes["node_encoder"][-1] == sizes["relation_encoder"][-1] == sizes["effect"]:
            raise UsageError(
                "the relational model's --node-encoder and --relation-encoder must end in its "
                f"latent size --effect: got {flag('node_encoder', sizes['node_encoder'])} "
                f"{flag('relation_encoder', sizes['relation_encoder'])} "
                f"{flag('effect', sizes['effect'])}"
            )
    return dataclasses.replace(base, **fields).fitted_to(layout)


def resumed_model(args: argparse.Namespace, saved: dict, output: str, ModelConfig):
    """The model of the run resumed in ``output``, its ``config.json``'s (``saved``); a model
    flag given (``--small``: its widths) must agree with it, else a ``UsageError`` names each
    one that does not."""
    cfg = ModelConfig.from_dict(saved)
    wanted = _given(args)
    disagree = [
        f"{flag(d, v)} (the run's: {flag(d, getattr(cfg, FIELDS[d]))})"
        for d, v in wanted.items()
        if getattr(cfg, FIELDS[d]) != v
    ]
    if args.small:
        small = ModelConfig.small(args.model or cfg.kind)
        if any(getattr(cfg, f) != getattr(small, f) for f in WIDTHS if f not in wanted):
            disagree.append("--small (widths 32)")
    if disagree:
        widths = " ".join(flag(f, getattr(cfg, f)) for f in WIDTHS)
        raise UsageError(
            f"--resume continues the run in {output} with its own model "
            f"({flag('model', cfg.kind)} {widths}; its config.json), and {', '.join(disagree)} "
            "disagree(s) with it: leave the model flags out to continue the run, or train a new "
            "one into another output folder"
        )
    return cfg

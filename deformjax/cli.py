"""The ``deformjax`` command line: one entry point, one module per command.

Each command lives in ``deformjax/commands/<name>.py`` and provides two functions::

    def add_arguments(parser: argparse.ArgumentParser) -> None: ...
    def main(args: argparse.Namespace) -> int: ...

The module docstring's first paragraph is the command's description in ``--help``. Commands are
imported only when they run, so ``deformjax --help`` is instant and one command's heavy imports
(JAX, OpenCV, Flax) never slow another.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys

# name -> (module, one-line help). The order is the pipeline's order.
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": (
        "deformjax.commands.simulate",
        "simulate squeezed soft bodies and render RGB-D frames",
    ),
    "track": (
        "deformjax.commands.track",
        "track a recording (or the built-in demo) with BC-GNG/C-GNG/GNG",
    ),
    "track-video": (
        "deformjax.commands.track_video",
        "track an object's silhouette in a color video (2-D)",
    ),
    "build-dataset": (
        "deformjax.commands.build_dataset",
        "turn tracked trajectories into graph datasets",
    ),
    "train": ("deformjax.commands.train", "train an IN, PropNet or the relational model"),
    "rollout": ("deformjax.commands.rollout", "roll a trained model out and score it"),
    "reproduce": (
        "deformjax.commands.reproduce",
        "run the whole pipeline and write figures and a report",
    ),
    "view": (
        "deformjax.commands.view",
        "write a Rerun recording (.rrd) and an overlay video of a run",
    ),
}


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows ``(default: X)`` only where it says something: not for None/False/empty defaults,
    and not where the help text already names its default."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        empty = (
            default is None
            or default is False
            or default == argparse.SUPPRESS
            or (isinstance(default, (tuple, list)) and not default)
        )
        if empty or "default" in text:
            return text
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """``argparse``'s parser, reading a word that starts with a minus sign and a digit as a value,
    never as an option (no option here starts so): ``--roi -10,20,300,400`` reaches the option's
    type, which says what is wrong with it, where argparse alone would say "expected one
    argument" (it takes only a single negative number, ``-10`` or ``-0.5``, for a value)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-\.?\d")


def _load(name: str):
    module_name, _ = COMMANDS[name]
    return importlib.import_module(module_name)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The top-level parser; only ``command``'s module is imported (all of them for ``None``)."""
    parser = _Parser(
        prog="deformjax",
        description="Measure and learn the 3-D deformation of objects squeezed by a robot hand.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        if command is not None and name != command:
            sub.add_parser(name, help=help_text, add_help=False)
            continue
        module = _load(name)
        doc = (module.__doc__ or help_text).strip().split("\n\n")[0]
        p = sub.add_parser(
            name,
            help=help_text,
            description=doc,
            formatter_class=_HelpFormatter,
        )
        module.add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    if command not in COMMANDS:
        # No (or an unknown) command: argparse prints the list or the error.
        parser = build_parser(command="")
        args = parser.parse_args(argv)
        parser.print_help()
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    parser = build_parser(command)
    args = parser.parse_args(argv)
    return int(_load(command).main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

"""Checks every command makes before it works: arguments, outputs, and what the summary warns of.

* Argument types for ``argparse`` (:func:`positive_float`, :func:`int_at_least`): a bad value is
  argparse's usage error (exit code 2, one line on stderr) before anything is read or decoded.
* :func:`check_outputs` -- an output never replaces an input, never lands inside an input folder
  (a folder reader would take it for a frame on the next run), and never silently replaces an
  existing file: that needs ``--force``. It runs before the work, so a refused run costs nothing.
* :class:`UsageError` -- a user's mistake found by a command's own checks; the command prints it as
  one line and exits with code 2, as argparse does for its own.
* :func:`gng_warnings` -- the tracking summary's warnings: the QE_max target missed, the graph at
  capacity, frames with no object.

A command's exit codes: 0 done, 1 the data could not be processed (an unreadable recording, an
object found in no frame), 2 a usage error (bad arguments, an output that would overwrite
something).
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Iterable
from pathlib import Path


class UsageError(ValueError):
    """A user's mistake in the arguments or paths; the command exits with code 2."""


def positive_float(unit: str):
    """An ``argparse`` type: a finite number > 0 (``unit`` is named in the message)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number ({unit}), got {text!r}") from None
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"must be a finite number > 0 ({unit}), got {text!r}")
        return value

    return parse


def nonnegative_float(unit: str):
    """An ``argparse`` type: a finite number >= 0 (``unit`` is named in the message)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number ({unit}), got {text!r}") from None
        if not (math.isfinite(value) and value >= 0):
            raise argparse.ArgumentTypeError(f"must be a finite number >= 0 ({unit}), got {text!r}")
        return value

    return parse


def _integer(text: str, what: str) -> int:
    """``text`` as an integer, else the ``argparse`` error naming ``what``."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer ({what}), got {text!r}") from None


def int_at_least(lo: int, what: str):
    """An ``argparse`` type: an integer >= ``lo`` (``what`` says what it counts)."""

    def parse(text: str) -> int:
        value = _integer(text, what)
        if value < lo:
            raise argparse.ArgumentTypeError(f"must be an integer >= {lo} ({what}), got {text!r}")
        return value

    return parse


SEED_MAX = 2**32 - 1  # the simulator's seeds are unsigned 32-bit integers (np.uint32)


def int_in_range(lo: int, hi: int, what: str):
    """An ``argparse`` type: an integer in ``lo..hi`` (``what`` names it, e.g. "a seed")."""

    def parse(text: str) -> int:
        value = _integer(text, what)
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(
                f"{what} must be an integer in {lo}..{hi}, got {text!r}"
            )
        return value

    return parse


seed_int = int_in_range(0, SEED_MAX, "a seed")
"""An ``argparse`` type: a random seed, an integer in 0..2**32 - 1 (a negative seed is refused
by NumPy, a larger one overflows the unsigned 32-bit seeds the simulator derives,
``deformjax.sim.world``)."""


def add_force_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace output files that already exist (an input is never replaced)",
    )


def _resolved(path: str | os.PathLike) -> Path:
    # no expanduser: the writers open a literal ``~`` as a folder of that name (the shell expands)
    return Path(os.path.abspath(os.fspath(path))).resolve()


def _same_file(a: Path, b: Path) -> bool:
    if a == b:
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_outputs(
    outputs: Iterable[str | os.PathLike],
    inputs: Iterable[str | os.PathLike] = (),
    *,
    force: bool = False,
    flag: str = "--out",
) -> None:
    """Refuse (``UsageError``) outputs that would destroy or mix with data, before any work.

    An output file is refused when it is one of ``inputs`` (a file or a folder, also via links),
    when it lies inside an input folder at any depth, when a folder stands where it would be
    written, or when it exists and ``force`` is false. ``flag`` names the argument in the message.
    """
    outputs = [Path(os.fspath(p)) for p in outputs]
    ins = [(Path(os.fspath(p)), _resolved(p)) for p in inputs if p is not None]
    for out in outputs:
        r = _resolved(out)
        for given, inp in ins:
            if _same_file(r, inp):
                raise UsageError(
                    f"{flag} {str(out)!r} is an input ({str(given)!r}); writing it would replace "
                    f"the input: choose another output name"
                )
            if inp.is_dir() and (inp == r or inp in r.parents):
                raise UsageError(
                    f"{flag} would write {str(out)!r} inside the input folder {str(given)!r}, "
                    f"where it would be read as input next time: write outside it"
                )
        if r.is_dir():
            raise UsageError(
                f"{flag}: {str(out)!r} is a folder, not a file; choose another output name"
            )
        if r.exists() and not force:
            raise UsageError(
                f"{str(out)!r} already exists; pass --force to replace it, or choose another {flag}"
            )
        parent = r.parent
        while not parent.exists():
            parent = parent.parent
        if not parent.is_dir() or not os.access(parent, os.W_OK):
            raise UsageError(
                f"{flag}: cannot create {str(out)!r} ({str(parent)!r} is not a writable folder)"
            )


def gng_warnings(infos, qe_max: float, capacity: int, unit: str, method: str) -> list[str]:
    """Warnings for a tracking summary: QE_max missed, all ``capacity`` slots in use, empty frames.

    ``infos`` is ``gng.track``'s info (NumPy arrays ``qe``, ``converged``, ``saturated``,
    ``empty``, ``[T]`` each); ``unit`` is the QE's unit as printed (``m``, ``px``); ``method``
    says what to suggest: C-GNG and BC-GNG grow their graph on the first frame only (Algorithms 4
    and 5 keep the node set, whose ids are the correspondence), GNG on every frame.
    """
    import numpy as np

    qe = np.asarray(infos.qe, np.float64)
    empty = np.asarray(infos.empty, bool)
    missed = ~np.asarray(infos.converged, bool) & ~empty
    saturated = np.asarray(infos.saturated, bool)
    T = qe.shape[0]
    out = []
    if missed.any():
        worst = float(np.nanmax(qe[missed]))
        if saturated.any():
            hint = "the graph needs more nodes: raise --capacity, or --qe-max"
        elif method == "gng":
            hint = "GROWING stopped at its iteration cap: raise --qe-max"
        else:
            hint = (
                f"{method.upper()} grows its graph on the first frame only, so a silhouette or "
                f"cloud that grows later is fitted coarser: a lower --qe-max grows more nodes"
            )
        out.append(
            f"the QE_max target {qe_max:.4g} {unit} is missed on {int(missed.sum())} of {T} "
            f"frames (up to {worst:.4g} {unit}); {hint}"
        )
    if saturated.any():
        out.append(
            f"all {capacity} node slots are in use on {int(saturated.sum())} of {T} frames "
            f"(GROWING wanted more): raise --capacity, or --qe-max for a coarser graph"
        )
    if empty.any():
        ids = np.flatnonzero(empty)
        shown = ", ".join(str(int(i)) for i in ids[:10]) + (", ..." if ids.size > 10 else "")
        out.append(
            f"{ids.size} of {T} frames hold no object points (frames {shown}); their nodes are "
            f"carried over unchanged"
        )
    return out


def add_video_argument(p: argparse.ArgumentParser) -> None:
    """``--video OUT.mp4``, shared by the commands that write overlay videos."""
    p.add_argument(
        "--video",
        default=None,
        metavar="OUT.mp4",
        help="also write an overlay video: the graph drawn on the colour frames (mp4v)",
    )


def check_video_output(video: str | None, inputs, force: bool) -> None:
    """Refuse (``UsageError``) a ``--video`` that is not ``.mp4`` or would replace or land in an
    input, or replace an existing file without ``--force``; nothing for ``None``."""
    if video is None:
        return
    if Path(video).suffix.lower() != ".mp4":
        raise UsageError(f"--video {video!r}: give an .mp4 file (MPEG-4, codec mp4v)")
    check_outputs([video], [i for i in inputs if i is not None], force=force, flag="--video")

"""What every stage and experiment of a run is handed: :class:`Context` (the preset, the output
folder ``OUT`` and the stage :class:`~deformjax.pipeline.stages.Runner` over ``OUT/stages``),
:func:`require` (a library module a stage needs, or a :class:`StageError` naming it) and
:func:`progress` (a tqdm bar when the run shows progress)."""

from __future__ import annotations

import dataclasses
import importlib
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from deformjax.pipeline.presets import Preset
from deformjax.pipeline.stages import Runner, StageError, write_json_atomic


def require(module: str, stage: str, part: str):
    """Import ``module`` for ``stage`` or raise a StageError that says which module is missing."""
    try:
        return importlib.import_module(module)
    except Exception as err:  # ImportError, or any error the module raises while it is imported
        raise StageError(
            f"stage '{stage}' needs {module} ({part}), which cannot be imported: "
            f"{type(err).__name__}: {err}"
        ) from err


@dataclasses.dataclass
class Context:
    """One run: preset, output folder (``OUT``), stage runner over ``OUT/stages``. ``jobs``: how
    many trainings may run at once (:func:`deformjax.pipeline.train.train_models`), and
    observations and tracks whose timings no report shows
    (:func:`deformjax.pipeline.dataset.prebuild_tracks`); it changes no result, only the wall
    time, so it is no preset field and enters no stage key."""

    preset: Preset
    out: Path
    runner: Runner
    progress: bool = True
    log: Callable[[str], None] = print
    jobs: int = 1

    @classmethod
    def create(
        cls,
        preset: Preset,
        out: str | os.PathLike,
        force=(),
        progress: bool = True,
        log: Callable[[str], None] = print,
        jobs: int = 1,
    ) -> Context:
        out = Path(out)
        (out / "figures").mkdir(parents=True, exist_ok=True)
        runner = Runner(out / "stages", force=force, log=log)
        return cls(preset, out, runner, progress, log, max(1, int(jobs)))

    def figure(self, name: str) -> Path:
        return self.out / "figures" / f"{name}.png"

    def write_json(self, name: str, obj: Any) -> Path:
        path = self.out / "figures" / f"{name}.json"
        write_json_atomic(path, obj)
        return path


def progress(iterable: Iterable, ctx: Context, **kw) -> Iterable:
    """``iterable`` behind a tqdm bar (``kw``: its options) if the run shows progress."""
    if not ctx.progress:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, **kw)

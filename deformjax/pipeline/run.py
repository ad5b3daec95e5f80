"""The whole pipeline: synthetic trajectories -> perception -> GNG tracks -> graph datasets ->
IN/PropNet/the relational simulator (each on the dataset of its own tracks) -> rollouts -> figures,
``metrics.json`` and ``report.md``.

The package is laid out by stage; this module runs them all:

* :mod:`~deformjax.pipeline.context` -- :class:`Context` (preset, output folder, stage runner).
* the stage units, each cached under ``OUT/stages/<name>/<key>/``
  (:mod:`deformjax.pipeline.stages`): :func:`~deformjax.pipeline.observe.observe`,
  :func:`~deformjax.pipeline.track.track`, :func:`~deformjax.pipeline.dataset.dataset`,
  :func:`~deformjax.pipeline.train.train`, :func:`~deformjax.pipeline.rollout.rollout`;
* :mod:`~deformjax.pipeline.experiments` -- one experiment per thesis figure group;
* :mod:`~deformjax.pipeline.schema` -- the layout of ``metrics.json``;
* here: :func:`reproduce` (every experiment, then ``metrics.json`` and ``report.md``),
  :func:`plan` (the stage units a preset runs, and their keys, without running them) and
  :func:`run_experiment` (the entry point of ``experiments/fig_*.py``).

A stage whose module (``deformjax.sim``, ``perception``, ``gng``, ``dynamics``) is missing or
broken raises :class:`~deformjax.pipeline.stages.StageError` naming the stage and the module;
:func:`reproduce` records it under ``failures``, finishes the experiments that do not need it,
writes the report (which lists the failure) and returns a non-zero status.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path

from deformjax.pipeline import context, report, schema
from deformjax.pipeline.context import Context, require
from deformjax.pipeline.dataset import dataset, load_dataset, model_dataset
from deformjax.pipeline.experiments import EXPERIMENTS
from deformjax.pipeline.observe import load_observation, observe
from deformjax.pipeline.presets import Preset, flow_methods, get_preset
from deformjax.pipeline.rollout import rollout
from deformjax.pipeline.schema import ExperimentResult, Metrics
from deformjax.pipeline.stages import Runner, StageError, write_json_atomic
from deformjax.pipeline.track import gng_config, load_track, track
from deformjax.pipeline.train import model_config, train, train_config

__all__ = [
    "EXPERIMENTS",
    "Context",
    "Runner",
    "StageError",
    "assemble_metrics",
    "dataset",
    "get_preset",
    "gng_config",
    "load_dataset",
    "load_observation",
    "load_track",
    "model_config",
    "model_dataset",
    "observe",
    "plan",
    "reproduce",
    "require",
    "rollout",
    "run_experiment",
    "track",
    "train",
    "train_config",
]


def plan(preset: Preset) -> dict[str, str]:
    """{stage unit name: cache key} of every unit :func:`reproduce` runs for ``preset``, from the
    stage functions themselves over a planning runner (``Runner(plan=True)``: nothing is built or
    read), called as the experiments call them. Keys do not depend on the output folder."""
    with tempfile.TemporaryDirectory() as root:
        ctx = Context(preset, Path(root), Runner(Path(root) / "stages", plan=True), progress=False)
        p = preset
        fig, first = p.figure_object, p.seeds[0]
        obs = observe(ctx, fig, first)
        for method in p.methods:  # sequences at QE_max and the runtime study at every QE_max
            for qe in {p.qe_max, *p.qe_sweep}:
                track(ctx, obs, fig, first, method, qe)
        for obj in p.objects:  # tracking quality (every object), training and rollouts
            for seed in p.seeds[: p.eval_trajectories]:
                for method in p.methods + flow_methods(p):
                    track(ctx, observe(ctx, obj, seed), obj, seed, method, p.qe_max)
            for method in p.dynamics_methods:  # one dataset per kind of track the models use
                dataset(ctx, obj, method)
            for model in p.models:
                ds = model_dataset(ctx, obj, model)
                rollout(ctx, ds, train(ctx, ds, obj, model), obj, model)
        units = {h["name"]: h["key"] for h in ctx.runner.history}
    if len(units) != len(ctx.runner.history):
        raise AssertionError("a stage unit name was planned with two keys")
    return units


def assemble_metrics(
    ctx: Context, results: dict[str, ExperimentResult], failures: dict[str, str], wall: float
) -> Metrics:
    """The ``metrics.json`` dict (:mod:`deformjax.pipeline.schema`)."""
    p = ctx.preset
    return schema.assemble_metrics(
        p.to_dict(), p.figure_object, ctx.out, results, failures, wall, ctx.runner.history,
        ctx.jobs,
    )  # fmt: skip


def reproduce(
    preset: Preset,
    out: str | os.PathLike,
    force=(),
    progress: bool = True,
    only: tuple[str, ...] | None = None,
    log: Callable[[str], None] = print,
    jobs: int = 1,
) -> tuple[int, dict]:
    """Run every experiment (or ``only`` those), write ``metrics.json`` and ``report.md`` into
    ``out``; returns (exit status, metrics). A stage that cannot run is reported, not faked.
    ``jobs``: trainings run at most that many at a time (``Context.jobs``; results unchanged)."""
    t0 = time.perf_counter()
    ctx = Context.create(preset, out, force=force, progress=progress, log=log, jobs=jobs)
    write_json_atomic(ctx.out / "preset.json", preset.to_dict())
    results, failures = {}, {}
    names = list(EXPERIMENTS) if only is None else list(only)
    for name in context.progress(names, ctx, desc="reproduce", unit="experiment"):
        try:
            results[name] = EXPERIMENTS[name](ctx)
            failures.update(results[name].failures)
        except StageError as err:
            failures[name] = str(err)
            cause = err.__cause__
            detail = "".join(traceback.format_exception(cause)) if cause is not None else ""
            log(f"[reproduce] {name} FAILED: {err}\n{detail}")
    metrics = assemble_metrics(ctx, results, failures, time.perf_counter() - t0)
    report.write_metrics(ctx.out / "metrics.json", metrics)
    report.write_report(ctx.out, metrics)
    return (1 if failures else 0), metrics


def run_experiment(name: str, argv=None) -> int:
    """Entry point of ``experiments/fig_<name>.py``: run one experiment with its own CLI."""
    import argparse

    from deformjax.pipeline.presets import PRESETS

    parser = argparse.ArgumentParser(
        description=(EXPERIMENTS[name].__doc__ or "").strip().split("\n\n")[0]
    )
    parser.add_argument("--preset", default="quick", choices=sorted(PRESETS))
    parser.add_argument("--objects", nargs="+", default=None)
    parser.add_argument("--out", default=f"runs/fig_{name}")
    args = parser.parse_args(argv)
    preset = get_preset(args.preset, objects=args.objects)
    ctx = Context.create(preset, args.out)
    try:
        result = EXPERIMENTS[name](ctx)
    except StageError as err:
        print(f"fig_{name}: {err}")
        return 1
    print(
        json.dumps(
            {"figures": result.figures, "json": str(ctx.out / "figures" / f"{name}.json")},
            indent=2,
        )
    )
    return 0

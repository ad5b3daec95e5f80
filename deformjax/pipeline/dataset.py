"""Stage ``dataset``: the graph dataset of Section 4.3 for one object and one kind of track.

:func:`dataset` tracks every trajectory of the object with one GNG method at QE_max (stage
``track``; the method a model learns from is the preset's
:meth:`~deformjax.pipeline.presets.Preset.dynamics_method_for`) and writes ``dataset.npz``
(``deformjax.dynamics.data.save_dataset``) under ``OUT/stages/<unit name>/<key>/``, split by
trajectory as the preset says (:meth:`~deformjax.pipeline.presets.Preset.split_indices`: train,
then validation, then test in seed order, unless the preset's ``held_out_after`` puts some
training seeds after the test ones).

Unit names (:func:`dataset_unit`): ``dataset/<object>`` for Chapter 4's BC-GNG tracks (tools
that read ``stages/dataset/<object>/<key>/`` find the thesis' dataset there), and
``dataset/<object>/<method>`` for any other method. A dataset's name does not depend on which
models use it, so models whose methods agree share one unit, and the same tracks give the same
key whichever preset field chose them.

Side by side (``Context.jobs`` > 1): the observations and tracks of the trajectories whose
timings no report shows (all but the figure object's first trajectory and each object's
``eval_trajectories``, whose per-frame milliseconds are Figures 3.13-3.14's and the tracking
table's) are built in threads, ``jobs`` trajectories at a time, before the dataset reads them
(:func:`prebuild_tracks`); the others are built one at a time as before. Each unit reads only
its seed, so the tracks are the ones built one after another.
"""

from __future__ import annotations

import dataclasses
import threading
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from deformjax.pipeline.context import Context, progress, require
from deformjax.pipeline.observe import observe
from deformjax.pipeline.presets import DYNAMICS_METHODS
from deformjax.pipeline.stages import StageResult, code_hash
from deformjax.pipeline.track import track

DATASET_VERSION = 2  # 2: velocities per run of presence of a slot (graph._object_velocities)


THESIS_TRACKS = "bcgng"  # Chapter 4's tracks: the dataset unit without a method in its name


def dataset_unit(obj: str, method: str) -> str:
    """The stage unit name of ``obj``'s dataset from ``method``'s tracks (module docstring)."""
    return f"dataset/{obj}" if method == THESIS_TRACKS else f"dataset/{obj}/{method}"


def dataset(ctx: Context, obj: str, method: str) -> StageResult:
    """The graph dataset of Section 4.3 for ``obj``: ``method``'s tracks (``"bcgng"``, the
    thesis', or another of :data:`~deformjax.pipeline.presets.DYNAMICS_METHODS`) at QE_max of
    every trajectory, split by trajectory (train, validation, test) as the preset's
    :meth:`~deformjax.pipeline.presets.Preset.split_indices` says. Writes ``dataset.npz``
    (``deformjax.dynamics.data.save_dataset``)."""
    p = ctx.preset
    if method not in DYNAMICS_METHODS:
        raise ValueError(f"unknown dataset method {method!r}; choose from {DYNAMICS_METHODS}")
    prebuild_tracks(ctx, obj, method)
    tracks = [
        track(ctx, observe(ctx, obj, s), obj, s, method, p.qe_max)
        for s in progress(p.seeds, ctx, desc=f"track {obj} ({method})", unit="trajectory")
    ]
    split = p.split_indices()
    settings = {
        "version": DATASET_VERSION,
        "object": obj,
        "tracks": method,  # also in the tracks' keys; named here so the manifest says it
        "split": split,
        "seed": p.seed,  # build_dataset's seed (draws the split when none is given)
        "code": code_hash("deformjax.dynamics.data", dataset),
    }

    def build(out: Path):
        data = require("deformjax.dynamics.data", "dataset", "dynamics")
        ds = data.build_dataset(
            [r.file("tracks.npz") for r in tracks],
            seed=p.seed,
            names=[f"{obj}/{s:03d}" for s in p.seeds],
            split=split,
        )
        data.save_dataset(out / "dataset.npz", ds)
        return {
            "samples": int(ds.nodes.shape[0]),
            "nodes_per_graph": int(ds.nodes.shape[1]),
            "edges_per_graph": int(ds.senders.shape[1]),
            "split_samples": {k: int(len(ds.indices(k))) for k in split},
        }

    def validate(path: Path):
        data = require("deformjax.dynamics.data", "dataset", "dynamics")
        ds = data.load_dataset(path / "dataset.npz")
        if not np.isfinite(ds.nodes[ds.node_mask]).all():
            raise ValueError("dataset holds non-finite node features")

    return ctx.runner.run(
        dataset_unit(obj, method), settings, build, inputs=tracks, validate=validate
    )


def untimed_seeds(ctx: Context, obj: str) -> list[int]:
    """The seeds of ``obj`` whose observation and tracking timings no report shows: all but the
    first ``eval_trajectories`` (the tracking table) and, for the figure object, its first (the
    runtime study, Figures 3.13-3.14)."""
    p = ctx.preset
    first = max(p.eval_trajectories, 1 if obj == p.figure_object else 0)
    timed = set(p.seeds[:first])
    return [s for s in p.seeds if s not in timed]


def prebuild_tracks(ctx: Context, obj: str, method: str) -> None:
    """With ``ctx.jobs`` > 1: observe and track (``method`` at QE_max) every trajectory of
    :func:`untimed_seeds` in threads, ``jobs`` at a time (module docstring), one progress bar
    over them; the stage units are then cached for :func:`dataset`. A failure is left to
    :func:`dataset`, which builds that unit again one at a time and reports it as it always
    does. With ``jobs`` 1 nothing happens."""
    seeds = untimed_seeds(ctx, obj)
    if ctx.jobs <= 1 or len(seeds) < 2:
        return
    quiet = dataclasses.replace(ctx, progress=False)  # no per-frame bars from the threads
    stop = threading.Event()  # Ctrl-C: a running observation's track is not started

    def chain(seed: int) -> None:
        obs = observe(quiet, obj, seed)
        if not stop.is_set():
            track(quiet, obs, obj, seed, method, ctx.preset.qe_max)

    pool = ThreadPoolExecutor(min(ctx.jobs, len(seeds)))
    try:
        futures = {pool.submit(chain, s): s for s in seeds}
        bar = progress(
            as_completed(futures),
            ctx,
            desc=f"track {obj} ({method}, {ctx.jobs} at a time)",
            total=len(futures),
            unit="trajectory",
        )
        for f in bar:
            if f.exception() is not None:  # built again and reported by dataset()
                ctx.log(
                    f"[stage] {obj} trajectory {futures[f]}, observed and tracked side by side, "
                    f"failed ({type(f.exception()).__name__}: {f.exception()}); building it "
                    "again one at a time"
                )
    except BaseException:  # Ctrl-C: no queued trajectory starts, no running one's track
        stop.set()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        pool.shutdown(wait=True)


def model_dataset(ctx: Context, obj: str, model: str) -> StageResult:
    """The dataset ``model`` learns from and is rolled out on: ``obj``'s dataset from the
    preset's :meth:`~deformjax.pipeline.presets.Preset.dynamics_method_for` ``model``."""
    return dataset(ctx, obj, ctx.preset.dynamics_method_for(model))


def load_dataset(result: StageResult):
    data = require("deformjax.dynamics.data", "dataset", "dynamics")
    return data.load_dataset(result.file("dataset.npz"))

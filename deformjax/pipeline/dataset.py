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
"""

from __future__ import annotations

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


def model_dataset(ctx: Context, obj: str, model: str) -> StageResult:
    """The dataset ``model`` learns from and is rolled out on: ``obj``'s dataset from the
    preset's :meth:`~deformjax.pipeline.presets.Preset.dynamics_method_for` ``model``."""
    return dataset(ctx, obj, ctx.preset.dynamics_method_for(model))


def load_dataset(result: StageResult):
    data = require("deformjax.dynamics.data", "dataset", "dynamics")
    return data.load_dataset(result.file("dataset.npz"))

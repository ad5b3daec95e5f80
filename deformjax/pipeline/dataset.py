"""Stage ``dataset``: the graph dataset of Section 4.3 for one object.

:func:`dataset` tracks every trajectory of the object with the preset's ``dynamics_method`` at
QE_max (stage ``track``) and writes ``dataset.npz`` (``deformjax.dynamics.data.save_dataset``)
under ``OUT/stages/dataset/<object>/<key>/``, split by trajectory as the preset says
(:meth:`~deformjax.pipeline.presets.Preset.split_indices`: train, then validation, then test in
seed order, unless the preset's ``held_out_after`` puts some training seeds after the test ones).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deformjax.pipeline.context import Context, progress, require
from deformjax.pipeline.observe import observe
from deformjax.pipeline.stages import StageResult, code_hash
from deformjax.pipeline.track import track

DATASET_VERSION = 2  # 2: velocities per run of presence of a slot (graph._object_velocities)


def dataset(ctx: Context, obj: str) -> StageResult:
    """The graph dataset of Section 4.3 for ``obj``: the ``dynamics_method`` tracks at QE_max of
    every trajectory, split by trajectory (train, validation, test) as the preset's
    :meth:`~deformjax.pipeline.presets.Preset.split_indices` says. Writes ``dataset.npz``
    (``deformjax.dynamics.data.save_dataset``)."""
    p = ctx.preset
    tracks = [
        track(ctx, observe(ctx, obj, s), obj, s, p.dynamics_method, p.qe_max)
        for s in progress(
            p.seeds, ctx, desc=f"track {obj} ({p.dynamics_method})", unit="trajectory"
        )
    ]
    split = p.split_indices()
    settings = {
        "version": DATASET_VERSION,
        "object": obj,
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

    return ctx.runner.run(f"dataset/{obj}", settings, build, inputs=tracks, validate=validate)


def load_dataset(result: StageResult):
    data = require("deformjax.dynamics.data", "dataset", "dynamics")
    return data.load_dataset(result.file("dataset.npz"))

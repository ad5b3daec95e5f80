"""Where a run of IN / PropNet starts: fresh, fine-tuned from another run, or resumed.

:func:`starting_point` gives the :class:`Start` of :func:`deformjax.dynamics.training.train`: the
state, the normalisation (the dataset's min-max, the z-score refitted on its training split, the
fine-tuned model's, or the resumed run's own), the epochs already trained, the history and the
epoch kept so far. :func:`run_meta` is the run's resolved settings, written to ``config.json``
and beside every checkpoint, so a result can be traced to them. The relational model starts in
:mod:`~deformjax.dynamics.relational_training` (its normalisation is part of the model) and
resumes by the same rules (:func:`~deformjax.dynamics.checkpoints.resume_point`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from deformjax.dynamics import graph as G
from deformjax.dynamics.checkpoints import Selection, resume_point
from deformjax.dynamics.data import Dataset, trajectory_digest
from deformjax.dynamics.train_step import TrainState, init_state, start_state


class Start(NamedTuple):
    """Where a run starts: fresh, fine-tuned from another run, or resumed from its checkpoints."""

    state: TrainState
    norm: G.Normalisation
    epoch: int  # epochs already trained
    history: list
    selection: Selection
    init_record: dict | None
    finished: bool  # resumed a run that has trained all its epochs


def normalisation(dataset: Dataset, kind: str) -> G.Normalisation:
    """The dataset's own (min-max) normalisation, or the z-score refitted on its training split."""
    if kind == "minmax":
        norm = dataset.normalisation
    else:
        idx = dataset.indices("train")
        norm = G.fit_normalisation(
            dataset.nodes[idx],
            dataset.node_mask[idx],
            dataset.targets[idx],
            dataset.target_mask[idx],
            kind=kind,
        )
    return G.Normalisation(*[jnp.asarray(x) for x in norm])


def fine_tuned(init_from, model_cfg, train_cfg) -> tuple[TrainState, G.Normalisation]:
    """The state and normalisation of a run starting from ``init_from``'s model."""
    if dataclasses.replace(init_from.model_cfg, matmul_dtype=model_cfg.matmul_dtype) != model_cfg:
        theirs, ours = init_from.model_cfg.to_dict(), model_cfg.to_dict()
        differ = ", ".join(
            f"{k} {theirs[k]!r} (this run: {ours.get(k)!r})"
            for k in theirs
            if k != "matmul_dtype" and theirs[k] != ours.get(k)
        )
        raise ValueError(
            f"init_from is a model of other settings than this run's: {differ}; fine-tune with "
            "the model settings it was trained with (its config.json)"
        )
    if init_from.train_cfg.normalisation != train_cfg.normalisation:
        raise ValueError(
            f"init_from was trained with normalisation={init_from.train_cfg.normalisation!r}; "
            f"fine-tune with the same (got {train_cfg.normalisation!r})"
        )
    state = start_state(train_cfg, jax.tree.map(jnp.asarray, init_from.params))
    return state, G.Normalisation(*[jnp.asarray(x) for x in init_from.normalisation])


def starting_point(dataset, model_cfg, train_cfg, out_dir, resume, init_from) -> Start:
    """The run's start (see :func:`~deformjax.dynamics.training.train` and
    :func:`~deformjax.dynamics.checkpoints.resume_point` for what is refused)."""
    norm = normalisation(dataset, train_cfg.normalisation)
    state = init_state(model_cfg, train_cfg)
    if init_from is not None:
        state, norm = fine_tuned(init_from, model_cfg, train_cfg)
    init_record = (
        None
        if init_from is None
        else {"out_dir": init_from.out_dir, "train_cfg": init_from.train_cfg.to_dict()}
    )
    restored = resume_point(out_dir, resume, state._asdict(), model_cfg, train_cfg, dataset)
    if restored is None:
        return Start(state, norm, 0, [], Selection(), init_record, False)
    step, saved, meta = restored
    norm = G.Normalisation(
        *[jnp.asarray(x) for x in G.Normalisation.from_dict(meta["normalisation"])]
    )
    # the run's own start, whatever init_from says now
    return Start(
        TrainState(**saved), norm, step, list(meta["history"]), Selection.from_meta(meta),
        meta.get("init_from"), step == train_cfg.epochs,
    )  # fmt: skip


def run_meta(dataset: Dataset, model_cfg, train_cfg, norm, init_record) -> dict:
    """The run's resolved settings, saved in config.json and beside every checkpoint, so a result
    can be traced to them (the normalisation is the one the parameters were trained with)."""
    layout = dataset.layout
    return {
        "model_cfg": model_cfg.to_dict(),
        "train_cfg": train_cfg.to_dict(),
        "graph_cfg": dataset.graph_cfg.to_dict(),
        "normalisation": G.Normalisation(*map(np.asarray, norm)).to_dict(),
        "dt_s": float(dataset.dt_s),
        "num_object": layout.num_object,
        "layout": layout.to_dict(),
        "units": layout.units,
        "sources": dataset.sources,
        # content of each trajectory, so rollout can tell a renamed copy of a training trajectory
        "trajectory_digests": [trajectory_digest(tr) for tr in dataset.trajectories],
        "split": dataset.split,
        "init_from": init_record,
    }

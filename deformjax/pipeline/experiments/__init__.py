"""One experiment per thesis figure group, in report order: each takes the run's
:class:`~deformjax.pipeline.context.Context`, calls the stages it needs (cached), draws its
figures under ``OUT/figures/``, writes its JSON record there and returns an
:class:`~deformjax.pipeline.schema.ExperimentResult` with its slice of ``metrics.json``.

* :mod:`~deformjax.pipeline.experiments.tracking` -- Chapter 3 (Figures 3.10-3.18).
* :mod:`~deformjax.pipeline.experiments.dynamics` -- Chapter 4 (Figures 4.6-4.9).

``experiments/fig_<name>.py`` runs one of them (:func:`deformjax.pipeline.run.run_experiment`).
"""

from __future__ import annotations

from collections.abc import Callable

from deformjax.pipeline.context import Context
from deformjax.pipeline.experiments.dynamics import exp_rollout, exp_training
from deformjax.pipeline.experiments.tracking import (
    exp_correspondence,
    exp_displacement,
    exp_runtime,
    exp_sequences,
)
from deformjax.pipeline.schema import ExperimentResult

EXPERIMENTS: dict[str, Callable[[Context], ExperimentResult]] = {
    "sequences": exp_sequences,
    "runtime": exp_runtime,
    "displacement": exp_displacement,
    "correspondence": exp_correspondence,
    "training": exp_training,
    "rollout": exp_rollout,
}

__all__ = ["EXPERIMENTS"]

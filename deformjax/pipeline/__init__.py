"""``deformjax reproduce``: every stage wired together, cached, scored and reported.

Laid out by stage, in the order the data flows:

* :mod:`~deformjax.pipeline.presets` -- ``tiny`` / ``quick`` / ``thesis`` (all defaults in one
  place).
* :mod:`~deformjax.pipeline.stages`  -- the stage runner: cache keyed by a hash of the settings,
  atomic writes, validation (a broken intermediate file is rebuilt, never trusted).
* :mod:`~deformjax.pipeline.context` -- what every stage is handed (preset, folder, runner).
* the stages: :mod:`~deformjax.pipeline.observe` (simulate + perception's sequence loop),
  :mod:`~deformjax.pipeline.track` (one GNG variant, timed per frame),
  :mod:`~deformjax.pipeline.dataset` (graph samples), :mod:`~deformjax.pipeline.train` (IN /
  PropNet), :mod:`~deformjax.pipeline.rollout` (every observation interval T).
* :mod:`~deformjax.pipeline.experiments` -- one experiment per thesis figure group.
* :mod:`~deformjax.pipeline.metrics` -- correspondence, smoothness, runtime, rollout horizon
  (NumPy).
* :mod:`~deformjax.pipeline.schema`  -- the layout of ``metrics.json`` (typed), filled by the
  experiments and read by the report.
* :mod:`~deformjax.pipeline.figures` -- the thesis' figures from plain arrays (matplotlib; the
  graph sequences are :func:`deformjax.gng.plot.plot_graph_sequence`).
* :mod:`~deformjax.pipeline.report`  -- ``metrics.json`` and ``report.md``.
* :mod:`~deformjax.pipeline.run`     -- :func:`~deformjax.pipeline.run.reproduce`,
  :func:`~deformjax.pipeline.run.plan` and the entry point of ``experiments/fig_*.py``.
"""

from deformjax.pipeline.presets import PRESETS, Preset, get_preset

__all__ = ["PRESETS", "Preset", "get_preset"]

"""``deformjax reproduce``: every stage wired together, cached, scored and reported.

* :mod:`~deformjax.pipeline.presets` -- ``tiny`` / ``quick`` / ``thesis`` (all defaults in one
  place).
* :mod:`~deformjax.pipeline.stages`  -- the stage runner: cache keyed by a hash of the settings,
  atomic writes, validation (a broken intermediate file is rebuilt, never trusted).
* :mod:`~deformjax.pipeline.metrics` -- correspondence, smoothness, runtime, rollout horizon
  (NumPy).
* :mod:`~deformjax.pipeline.figures` -- the thesis' figures from plain arrays (matplotlib).
* :mod:`~deformjax.pipeline.report`  -- ``metrics.json`` and ``report.md``.
* :mod:`~deformjax.pipeline.run`     -- the stages and experiments, and :func:`reproduce`.
"""

from deformjax.pipeline.presets import PRESETS, Preset, get_preset

__all__ = ["PRESETS", "Preset", "get_preset"]

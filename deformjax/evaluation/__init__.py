"""Scores of the pipeline's outputs against ground truth or label-free consistency checks.

* :mod:`~deformjax.evaluation.tracking` -- does a tracked graph follow its material (drift from the
  synthetic world's particles, beside a frozen graph; loop closure and cycle consistency on real
  recordings) and does it cover the object (silhouette IoU, coverage, nodes and edges on the
  object).
"""

from deformjax.evaluation.tracking import (
    DEFAULT_K,
    Drift,
    coverage,
    drift_per_frame,
    frozen_graph,
    graph_silhouette,
    graph_triangles,
    material_anchors,
    material_drift,
    on_object_fraction,
    rms_displacement,
)

__all__ = [
    "DEFAULT_K",
    "Drift",
    "coverage",
    "drift_per_frame",
    "frozen_graph",
    "graph_silhouette",
    "graph_triangles",
    "material_anchors",
    "material_drift",
    "on_object_fraction",
    "rms_displacement",
]

"""The layout of ``metrics.json``: one typed description that the experiments fill, and that
:func:`assemble_metrics`, the report's tables and its reading consume.

Each experiment returns an :class:`ExperimentResult` whose ``metrics`` is its own slice of
:class:`Metrics` (the runtime study fills ``tracking.<method>.by_qe``, the correspondence study
``tracking.<method>``'s scores, ...). :func:`assemble_metrics` merges the slices under the run's
own fields; nothing between an experiment and ``metrics.json`` names a metric again. A new
metric is a field of one ``TypedDict`` below (the experiment fills it with :func:`pick`); a new
figure is a row of :data:`FIGURES`, which the report reads for its sections.

Layout (``<method>``: ``gng``, ``cgng``, ``bcgng`` and the flow-guided ``bcgng_flow``;
``<model>``: ``in``, ``propnet``, ``relational``)::

    preset, figure_object, wall_seconds, failures: {experiment: message}, notes (optional)
    figures: {figure name: path relative to the run folder}
    perception: Perception (the first trajectory of the figure object)
    tracking.<method>: TrackingMetrics; tracking.k; tracking.by_object.<object>.<method>
    dynamics.<model>: ModelMetrics (``.tracks``: the tracks it learned from);
        dynamics.dataset (the first of ``Preset.dynamics_methods``' datasets);
        dynamics.datasets.<method> (every dataset a model learned from, by its tracks);
        dynamics.by_object.<object>.<model>; dynamics.rollout_by_object.<object>.<model>
    stages: [{name, key, cached, build_seconds, ...}] (the stage runner's history)

The key names are the JSON's: the README and the docs cite them.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypedDict


class RuntimeStats(TypedDict):
    """One method at one QE_max on one trajectory (Figures 3.13-3.14)."""

    ms_per_frame: float  # mean over frames t > 1 (frame 1 runs GROWING; Section 3.3.3)
    first_frame_ms: float
    nodes_mean: float
    qe_mean_m: float
    iterations_mean: float  # ADAPTATION iterations per frame, t > 1


class TrackingQuality(RuntimeStats):
    """One method at the preset's QE_max, means over the evaluated trajectories (Sections
    3.3.2-3.3.3; :mod:`deformjax.pipeline.metrics`)."""

    correspondence_mm: float
    drift_mm: float
    drift_deepest_mm: float
    drift_end_mm: float
    frozen_drift_mm: float
    frozen_drift_deepest_mm: float
    frozen_drift_end_mm: float
    smoothness: float  # RMS second difference of node positions (mm)
    smoothness_global: float  # the same of the centroid (mm)
    trajectories: int


class TrackingMetrics(TrackingQuality, total=False):
    """``tracking.<method>``: the quality scores and, for the thesis' methods, the QE sweep."""

    by_qe: dict[str, RuntimeStats]  # QE_max formatted with ``{:g}`` -> runtime


class Perception(TypedDict, total=False):
    """``perception``: the observe stage's scores on the first trajectory of the figure object."""

    frames: int
    sim_seconds: float
    perception_seconds: float
    sim_ms_per_frame: float
    perception_ms_per_frame: float
    iou_mean: float  # mask against the simulator's visible-object mask
    points_mean: float
    fingertip_seen_fraction: float
    fingertip_error_mm_median: float | None
    fingers_never_seen: list[int]
    roi: list[int]
    depth_range_m: list[float]


class TrainingMetrics(TypedDict):
    """A model's training on the figure object (Figures 4.7-4.8), MSE in m^2/s^2 per epoch."""

    train_mse: list[float]
    val_mse: list[float]
    val_mse_normalised: list[float]
    params: int
    best_epoch: int
    train_seconds: float
    val_velocity_rms_mps: float | None


class RolloutMetrics(TypedDict):
    """A model's rollouts on the test trajectories of the figure object (Figure 4.9)."""

    single_step_rmse_m: float | None
    horizon_1mm_frames: int
    horizon_1mm_frames_per_trajectory: list[int]
    rmse_by_T: dict[str, float]


class RolloutPhaseMetrics(TypedDict, total=False):
    """Contact / rest scores beside v = 0 (``deformjax.dynamics.scoring``)."""

    horizon_1mm_frames_v0: int
    contact: dict[str, Any]
    rest: dict[str, Any]
    score_period: int
    scores_by_T: dict[str, Any]


class ModelTracks(TypedDict):
    """Which tracks a model learned from and was rolled out on (training and rollouts both say
    it, so either experiment alone reports it)."""

    tracks: str  # a method of ``presets.DYNAMICS_METHODS``: ``bcgng``, ``bcgng_flow``, ...


class ModelMetrics(TrainingMetrics, RolloutMetrics, RolloutPhaseMetrics, ModelTracks, total=False):
    """``dynamics.<model>``: what training and rollouts report."""


class Metrics(TypedDict, total=False):
    """``metrics.json``."""

    preset: dict[str, Any]
    figure_object: str
    wall_seconds: float
    failures: dict[str, str]
    notes: list[str]
    figures: dict[str, str]
    perception: Perception
    tracking: dict[str, Any]  # <method>: TrackingMetrics, "k": int, "by_object": {...}
    dynamics: dict[str, Any]  # <model>: ModelMetrics, "dataset", "datasets", "by_object", ...
    stages: list[dict[str, Any]]
    jobs: int  # ``reproduce --jobs``: trainings, and untimed observations and tracks, at once


def keys(schema: type) -> tuple[str, ...]:
    """The fields of a ``TypedDict`` (inherited ones first), as the JSON names them."""
    return tuple(schema.__annotations__)


def pick(schema: type, source: Mapping[str, Any]) -> dict[str, Any]:
    """The fields of ``schema`` that ``source`` holds (a required field it lacks is an error
    naming it: a stage that stopped reporting a metric must not pass silently)."""
    missing = [k for k in getattr(schema, "__required_keys__", ()) if k not in source]
    if missing:
        raise KeyError(f"{schema.__name__} needs {', '.join(missing)}, which the result lacks")
    return {k: source[k] for k in keys(schema) if k in source}


@dataclasses.dataclass(frozen=True)
class FigureSpec:
    """One figure of the report: its report section and caption."""

    section: str
    caption: str


FIGURES: dict[str, FigureSpec] = {
    "fig3_10_gng_sequence": FigureSpec("graphs", "Fig. 3.10: GNG"),
    "fig3_11_cgng_sequence": FigureSpec("graphs", "Fig. 3.11: C-GNG"),
    "fig3_12_bcgng_sequence": FigureSpec("graphs", "Fig. 3.12: BC-GNG"),
    "fig4_6_augmented_graph": FigureSpec("graphs", "Fig. 4.6: graph with contact nodes"),
    "fig3_13_runtime_sequence": FigureSpec("runtime", "Fig. 3.13"),
    "fig3_14_runtime_mean": FigureSpec("runtime", "Fig. 3.14"),
    "fig3_15_displacement": FigureSpec("smoothing", "Fig. 3.15"),
    "fig3_16_gng_nodes": FigureSpec("correspondence", "Fig. 3.16: GNG"),
    "fig3_17_cgng_nodes": FigureSpec("correspondence", "Fig. 3.17: C-GNG"),
    "fig3_18_bcgng_nodes": FigureSpec("correspondence", "Fig. 3.18: BC-GNG"),
    "correspondence": FigureSpec("correspondence", "correspondence error per frame"),
    "fig4_7_training": FigureSpec("training", "Fig. 4.7"),
    "fig4_8_in_vs_propnet": FigureSpec("training", "Fig. 4.8"),
    "fig4_9_rollout_rmse": FigureSpec("rollout", "Fig. 4.9"),
}
"""Every figure ``reproduce`` draws, in report order."""


def section_figures(section: str) -> list[tuple[str, str]]:
    """(figure name, caption) of the report section ``section``, in order."""
    return [(name, f.caption) for name, f in FIGURES.items() if f.section == section]


@dataclasses.dataclass
class ExperimentResult:
    """What an experiment returns: its JSON record (written as ``OUT/figures/<name>.json``), the
    figures it drew, its slice of :class:`Metrics` and the parts that could not run."""

    record: dict[str, Any]
    figures: dict[str, str]
    metrics: Metrics
    failures: dict[str, str] = dataclasses.field(default_factory=dict)


def merge(into: dict[str, Any], part: Mapping[str, Any]) -> dict[str, Any]:
    """Merge ``part`` into ``into`` (nested dicts merged key by key and copied, so ``part`` is
    never changed by a later merge; anything else replaced)."""
    for k, v in part.items():
        if isinstance(v, Mapping):
            merge(into[k] if isinstance(into.get(k), dict) else into.setdefault(k, {}), v)
        else:
            into[k] = v
    return into


def assemble_metrics(
    preset: Mapping[str, Any],
    figure_object: str,
    out: Path,
    results: Mapping[str, ExperimentResult],
    failures: Mapping[str, str],
    wall_seconds: float,
    stages: list[dict[str, Any]],
    jobs: int = 1,
) -> Metrics:
    """``metrics.json``: the run's own fields, then every experiment's slice, merged."""
    m: dict[str, Any] = {
        "preset": dict(preset),
        "figure_object": figure_object,
        "wall_seconds": wall_seconds,
        "failures": dict(failures),
        "figures": {},
        "tracking": {},
        "dynamics": {},
    }
    for r in results.values():
        m["figures"].update({k: os.path.relpath(v, out) for k, v in r.figures.items()})
        merge(m, r.metrics)
    m["stages"] = stages
    m["jobs"] = int(jobs)
    return m  # type: ignore[return-value]

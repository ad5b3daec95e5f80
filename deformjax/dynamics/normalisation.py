"""Normalisation of node features and labels (thesis Section 4.4; the z-score beyond it).

The model maps normalised features to normalised velocities; :class:`Normalisation` is fitted on
the training split (:func:`fit_normalisation`), travels with the dataset and the trained model,
and the helpers here convert both ways. Works for any feature layout and point dimension D
(feature_min/max [F], target_min/max [D]).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

if TYPE_CHECKING:  # graph.py re-exports this module
    from deformjax.dynamics.graph import Graph

NORMALISATIONS = ("minmax", "standard")


class Normalisation(NamedTuple):
    """Per-feature affine scaling ``(x - min) / (max - min)`` of the features and the labels.

    feature_min/feature_max: [F]; target_min/target_max: [D] (units/s): the values mapped to 0
    and 1.
    A constant feature keeps scale 1. :func:`fit_normalisation` fits either kind:

    * ``"minmax"`` (the thesis, Section 4.4): the training split's min and max, so everything lies
      in [0, 1];
    * ``"standard"`` (beyond the thesis): min = mean and max = mean + std, i.e. the z-score. The
      tracker's rare jumps set the min-max range of the velocities (+-15-20 mm/s against a
      standard deviation of 1-1.7 mm/s), so min-max squeezes the velocities a model must resolve
      into a few hundredths of [0, 1], below the jitter of Adam's fixed-size steps.
    """

    feature_min: jax.Array
    feature_max: jax.Array
    target_min: jax.Array
    target_max: jax.Array

    def to_dict(self) -> dict:
        return {k: np.asarray(v).tolist() for k, v in self._asdict().items()}

    @classmethod
    def from_dict(cls, d: dict) -> Normalisation:
        return cls(**{k: np.asarray(d[k], np.float32) for k in cls._fields})


# a feature spanning less than this (m, m/s; far below a pixel too) is constant: scale 1, not
# noise / 1e-15
MIN_SPAN = 1e-9


def _scale(lo, hi):
    span = hi - lo
    return jnp.where(span > MIN_SPAN, span, 1.0)


def normalise_features(norm: Normalisation, nodes):
    return (nodes - norm.feature_min) / _scale(norm.feature_min, norm.feature_max)


def denormalise_features(norm: Normalisation, nodes):
    return nodes * _scale(norm.feature_min, norm.feature_max) + norm.feature_min


def normalise_targets(norm: Normalisation, velocities):
    return (velocities - norm.target_min) / _scale(norm.target_min, norm.target_max)


def denormalise_targets(norm: Normalisation, velocities):
    """Normalised model output -> velocities (the tracks' units per second)."""
    return velocities * _scale(norm.target_min, norm.target_max) + norm.target_min


def target_scale(norm: Normalisation):
    """[D] factor from normalised velocity error to units/s (squared: normalised MSE ->
    units^2/s^2)."""
    return _scale(norm.target_min, norm.target_max)


def normalise_graph(norm: Normalisation, graph: Graph) -> Graph:
    """Normalised features; padded nodes stay exactly zero. A graph's displacements from rest
    (``Graph.rest_offsets``, a difference of positions) are divided by the positions' scale (the
    first D features), so they are in the units of the normalised positions' differences; a
    normalisation with D entries beyond the F node features (the relational model's
    ``rest_strain``, ``relational.fit_normalisation``) z-scores them by those instead."""
    F = graph.nodes.shape[-1]
    lo, hi = norm.feature_min[..., :F], norm.feature_max[..., :F]
    nodes = (graph.nodes - lo) / _scale(lo, hi) * graph.node_mask[:, None]
    graph = graph._replace(nodes=nodes)
    if getattr(graph, "rest_offsets", None) is not None:
        D = graph.rest_offsets.shape[-1]
        at = F if norm.feature_min.shape[-1] >= F + D else 0
        scale = _scale(norm.feature_min[..., at : at + D], norm.feature_max[..., at : at + D])
        graph = graph._replace(rest_offsets=graph.rest_offsets / scale)
    return graph


def fit_normalisation(
    nodes: np.ndarray,
    node_mask: np.ndarray,
    targets: np.ndarray,
    target_mask: np.ndarray,
    kind: str = "minmax",
) -> Normalisation:
    """Fit :class:`Normalisation` over the present nodes / labelled object nodes (call it on the
    training split). ``kind``: ``"minmax"`` (thesis) or ``"standard"`` (mean and standard
    deviation)."""
    if kind not in NORMALISATIONS:
        raise ValueError(f"unknown normalisation {kind!r}; choose from {NORMALISATIONS}")
    x = np.asarray(nodes)[np.asarray(node_mask, bool)]
    y = np.asarray(targets)[np.asarray(target_mask, bool)]
    if len(x) == 0 or len(y) == 0:
        raise ValueError("cannot fit the normalisation: the training split has no labelled nodes")
    if kind == "minmax":
        lo_x, hi_x, lo_y, hi_y = x.min(0), x.max(0), y.min(0), y.max(0)
    else:  # float64 sums: 10^5-10^6 rows
        mx, my = x.mean(0, dtype=np.float64), y.mean(0, dtype=np.float64)
        lo_x, hi_x = mx, mx + x.std(0, dtype=np.float64)
        lo_y, hi_y = my, my + y.std(0, dtype=np.float64)
    return Normalisation(*[np.asarray(a, np.float32) for a in (lo_x, hi_x, lo_y, hi_y)])

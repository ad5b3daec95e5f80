"""Samples of a dataset gathered on the host into the batches the jitted step takes.

A batch is grouped per device (data-parallel training with ``jax.sharding``: each group is one
concatenated graph, gradients all-reduced by XLA); for a multi-step loss each sample is a window
of consecutive frames of one trajectory.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from deformjax.dynamics import graph as G
from deformjax.dynamics.data import Dataset


class Batch(NamedTuple):
    """Raw samples, grouped per device: every leaf has leading axes [groups, per_group, ...].

    For ``multi_step`` k the samples gain an axis after per_group: frames t, t+1, ..., t+k-1.
    """

    graphs: G.Graph
    targets: jax.Array
    target_mask: jax.Array


def window_starts(ds: Dataset, idx: np.ndarray, k: int) -> np.ndarray:
    """Samples whose next k-1 samples are consecutive frames of the same trajectory."""
    if k == 1:
        return idx
    ok = []
    for i in idx:
        j = i + k - 1
        if (
            j < ds.num_samples
            and ds.trajectory[j] == ds.trajectory[i]
            and ds.frame[j] == ds.frame[i] + k - 1
        ):
            ok.append(i)
    return np.asarray(ok, dtype=np.int64)


def gather(ds: Dataset, idx: np.ndarray, groups: int, k: int = 1) -> Batch:
    """Host arrays of samples idx [steps, batch] as a Batch [steps, groups, batch/groups, (k,) ...].

    Entries -1 are padding (a copy of sample 0 with no labels)."""
    steps, B = idx.shape
    pad = idx < 0
    flat = np.where(pad, 0, idx)
    if k > 1:
        flat = flat[..., None] + np.arange(k)
    g, y, m = ds.graphs(flat)
    m = m & ~(pad[..., None, None] if k > 1 else pad[..., None])
    shape = lambda a: a.reshape(steps, groups, B // groups, *a.shape[2:])
    return Batch(jax.tree.map(shape, g), shape(y), shape(m))


def devices_for(batch_size: int, requested: int | None) -> int:
    n = len(jax.devices())
    if requested is not None:
        if requested > n or batch_size % requested:
            raise ValueError(
                f"data_parallel={requested} needs at most {n} devices and must divide "
                f"batch_size={batch_size}"
            )
        return requested
    return max(d for d in range(1, n + 1) if batch_size % d == 0)

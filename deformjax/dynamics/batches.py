"""Samples of a dataset gathered on the host into the batches the jitted step takes.

A batch is grouped per device (data-parallel training with ``jax.sharding``: each group is one
concatenated graph, gradients all-reduced by XLA); for a multi-step loss each sample is a window
of consecutive frames of one trajectory.

:func:`drawn_windows` is the order of an epoch's training windows: a permutation of all of them
(the thesis' epoch), or, beyond the thesis, a draw with a fixed share of *contact* windows
(``TrainConfig.contact_fraction``): on a trajectory the fingers touch for part of the time the
windows where the object is pushed are the minority the scores are about.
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


def _stream(windows: np.ndarray, slots: int, seed: int, tag: int, epoch: int) -> np.ndarray:
    """Slots ``(epoch - 1) * slots ...`` of the endless sequence of seeded permutations of
    ``windows`` (permutation c from the generator ``[seed, tag, c]``)."""
    n = len(windows)
    start, stop = (epoch - 1) * slots, epoch * slots
    cycles = range(start // n, (stop - 1) // n + 1)
    seq = np.concatenate([np.random.default_rng([seed, tag, c]).permutation(n) for c in cycles])
    return windows[seq[start - cycles[0] * n : stop - cycles[0] * n]]


def drawn_windows(
    is_contact: np.ndarray, fraction: float | None, seed: int, epoch: int
) -> np.ndarray:
    """The indices of the windows epoch ``epoch`` (from 1) trains on, in the order it takes
    them; as many as there are windows.

    is_contact: [n] bool, which windows are contact windows. ``fraction=None``: a permutation of
    all windows from the generator ``[seed, epoch]`` (every window once). Else ``round(fraction
    * n)`` of them (at least one of each kind, where both exist) are contact windows and the rest
    rest windows, each kind drawn from its own endless sequence of seeded permutations
    (:func:`_stream`) that carries on from one epoch to the next: a window is drawn once in
    every pass over its kind, so over ``ceil(kind's windows / its slots)`` epochs every window is
    drawn and no window twice more often than another. The epoch's draw is shuffled by the
    generator ``[seed, epoch]``. A draw depends only on (seed, epoch): a resumed run draws what
    the uninterrupted one would have."""
    is_contact = np.asarray(is_contact, bool)
    n = len(is_contact)
    order = np.random.default_rng([seed, epoch]).permutation(n)
    if fraction is None:
        return order
    contact, rest = np.flatnonzero(is_contact), np.flatnonzero(~is_contact)
    if len(contact) == 0:
        raise ValueError(
            "contact_fraction: none of the training windows is a contact window (the fingertips "
            "never touch or move in the training trajectories); train with contact_fraction=None "
            "or another contact_rule"
        )
    if len(rest) == 0:
        return contact[order]
    slots = min(max(round(fraction * n), 1), n - 1)
    drawn = np.concatenate(
        [_stream(contact, slots, seed, 1, epoch), _stream(rest, n - slots, seed, 2, epoch)]
    )
    return drawn[order]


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

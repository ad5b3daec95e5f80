"""Physical constraints on a rollout's predicted frames: hooks of the rollout's step.

A constraint is a pure, jittable ``constrain(positions [M, D], t, traj) -> positions [M, D]``
(:data:`deformjax.dynamics.rollouts.ConstrainFn`): the object nodes predicted for frame ``t`` of
the trajectory ``traj`` (a :class:`~deformjax.dynamics.trajectory.Trajectory`, which gives the
observed frames: the contact nodes' track, frame 0's graph) moved to where the material can be.
:func:`deformjax.dynamics.rollouts.rollout_trajectory` applies it to every predicted frame inside
its ``lax.scan`` step, before the next step builds its graph, so the velocity history and the
contact edges of the next step see the constrained positions; :func:`on_frames` applies the same
hook to a rollout's output instead (the model then never sees it).

* :class:`AboveTable` -- the table the object lies on: no node beyond frame 0's outermost node
  along one axis (image rows, down, for a side view: no node below frame 0's lowest).
* :class:`OutsidePusher` -- the pusher's ball: a node inside the disc (sphere for D = 3) of a
  contact node's ball at frame ``t`` is moved radially out onto its boundary.
* :class:`SpreadToNeighbours` -- the displacement another constraint gives the nodes it moves,
  spread to their graph neighbours (Jacobi passes of the graph's mean over frame 0's object
  edges, the moved nodes held): a push that drags the material around it along.
* :class:`Chain` -- several constraints, applied in order.
* :class:`Observed` -- the observed frames a hook reads (``positions``, ``node_mask``), for
  applying a hook to a rollout's output without a whole trajectory (:func:`on_frames`).

Beyond the thesis (its rollout, Section 4.4.1, integrates Eq. 4.2 and nothing else): the graph
has no table and its contact edges no volume, so a model that under-predicts a dent leaves
nodes inside the pusher, and one that lets the bottom move down pushes it through the table; no
real material does either. Each hook is a frozen dataclass (hashable: the rollout takes it as a
static argument). Hooks see the positions of every object slot, present or not; an absent slot's
row may move, and it is masked wherever it is read.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class AboveTable:
    """No object node beyond frame 0's outermost present node along ``axis`` (``sign`` +1: no
    larger coordinate; -1: no smaller). The default, axis 1 and sign +1, is a side view's table
    in image coordinates (rows grow downwards): no node below frame 0's lowest node."""

    axis: int = 1
    sign: float = 1.0

    def __call__(self, positions: jax.Array, t, traj) -> jax.Array:
        M = positions.shape[0]
        first = traj.positions[0, :M, self.axis] * self.sign
        limit = jnp.max(jnp.where(traj.node_mask[0, :M], first, -jnp.inf))
        coord = jnp.minimum(positions[:, self.axis] * self.sign, limit) * self.sign
        return positions.at[:, self.axis].set(coord)


@dataclasses.dataclass(frozen=True)
class OutsidePusher:
    """Every object node inside the ball of radius ``radius`` (the trajectory's units) about
    contact node ``contact`` at frame ``t`` is moved radially out onto the ball's surface; nodes
    outside it are returned unchanged. The radius is the ball's own (a track file's
    ``extra["pusher_radius_px"]``), not the contact edges' reach, which is larger. A node at the
    very centre (no radial direction) is moved along ``-axis 1`` (up in an image)."""

    radius: float
    contact: int = 0

    def __call__(self, positions: jax.Array, t, traj) -> jax.Array:
        M = positions.shape[0]
        centre = traj.positions[t, M + self.contact]
        d = positions - centre
        dist = jnp.sqrt(jnp.sum(d * d, axis=-1, keepdims=True))
        up = jnp.zeros_like(centre).at[min(1, centre.shape[0] - 1)].set(-1.0)
        unit = jnp.where(dist > 0, d / jnp.where(dist > 0, dist, 1.0), up)
        inside = dist < self.radius
        return jnp.where(inside, centre + self.radius * unit, positions)


@dataclasses.dataclass(frozen=True)
class SpreadToNeighbours:
    """The constraint ``inner`` with the displacement it gives the nodes it moves spread to
    their neighbours along frame 0's object edges (a free-running rollout's edges), then
    ``inner`` again.

    With ``c`` the displacement ``inner`` makes (non-zero on the nodes it moves, which keep
    theirs), each of ``passes`` Jacobi passes sets every other present node's ``c`` to the mean
    of its neighbours' (a node without neighbours keeps 0): a discrete Laplace smoothing of the
    displacement with the moved nodes as its fixed values, reaching one more ring of
    neighbours per pass and fading with the distance from the push. A finite number of passes,
    not the harmonic field itself: that field, with no fixed zero anywhere, moves the whole
    graph with the push. ``inner`` is applied once more to the spread positions, so its rule
    holds exactly (a neighbour dragged along cannot end up inside the pusher's ball). The
    trajectory's object edges index its slots 0..M-1 (both directions); masked edges and
    absent nodes take no part."""

    inner: Any
    passes: int = 1

    def __call__(self, positions: jax.Array, t, traj) -> jax.Array:
        M = positions.shape[0]
        held = self.inner(positions, t, traj)
        c = held - positions
        moved = jnp.any(c != 0, axis=-1, keepdims=True)
        present = traj.node_mask[0, :M]
        s, r = traj.object_senders[0], traj.object_receivers[0]
        ok = traj.object_edge_mask[0] & (s < M) & (r < M)
        s, r = jnp.where(ok, s, 0), jnp.where(ok, r, 0)
        w = (ok & present[s] & present[r]).astype(positions.dtype)
        deg = jax.ops.segment_sum(w, r, num_segments=M)[:, None]
        for _ in range(self.passes):
            total = jax.ops.segment_sum(w[:, None] * c[s], r, num_segments=M)
            mean = jnp.where(deg > 0, total / jnp.maximum(deg, 1.0), 0.0)
            c = jnp.where(moved, c, jnp.where(present[:, None], mean, 0.0))
        return self.inner(positions + c, t, traj)


@dataclasses.dataclass(frozen=True)
class Chain:
    """The constraints ``parts`` applied one after the other."""

    parts: tuple

    def __call__(self, positions: jax.Array, t, traj) -> jax.Array:
        for part in self.parts:
            positions = part(positions, t, traj)
        return positions


class Observed(NamedTuple):
    """What a hook reads of a trajectory: positions [T, M + C, D] (the M object slots, then the
    C contact nodes) and node_mask [T, M + C]; a :class:`~deformjax.dynamics.trajectory.Trajectory`
    has both."""

    positions: jax.Array
    node_mask: jax.Array

    @classmethod
    def of(cls, object_positions, object_mask, contact_positions) -> Observed:
        """From object positions [T, M, D] with their mask [T, M] and the contact nodes'
        positions [T, C, D] (always present, as in a trajectory)."""
        pos = np.concatenate([object_positions, contact_positions], axis=1).astype(np.float32)
        C = np.shape(contact_positions)[1]
        mask = np.concatenate([object_mask, np.ones((len(pos), C), bool)], axis=1)
        return cls(jnp.asarray(pos), jnp.asarray(mask))


def chain(*parts):
    """``None`` for no constraint, the constraint itself for one, else their :class:`Chain`."""
    parts = tuple(p for p in parts if p is not None)
    if not parts:
        return None
    return parts[0] if len(parts) == 1 else Chain(parts)


def on_frames(constrain, positions, traj) -> np.ndarray:
    """A rollout's output ``positions [T, M, D]`` with ``constrain`` applied to every frame
    after frame 0 (frame 0 is observed, as in a rollout); each frame on its own, so the model's
    steps did not see it. ``traj``: a trajectory or :class:`Observed` frames with the same M."""
    pos = jnp.asarray(positions, jnp.float32)
    ts = jnp.arange(1, pos.shape[0])
    traj = Observed(jnp.asarray(traj.positions), jnp.asarray(traj.node_mask))
    out = jax.jit(jax.vmap(constrain, in_axes=(0, 0, None)))(pos[1:], ts, traj)
    return np.concatenate([np.asarray(positions[:1]), np.asarray(out)], axis=0)

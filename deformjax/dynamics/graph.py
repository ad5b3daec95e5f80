"""Graph construction of the object and its contact nodes (thesis Section 4.1).

How the file is organised:

* :class:`Graph` -- the jraph-style NamedTuple every model takes (``nodes``, ``senders``,
  ``receivers``, ``node_mask``, ``edge_mask``). A batch is several graphs concatenated with node
  offsets (:func:`concatenate_graphs`), padded to fixed totals, so shapes never change.
* JAX functions shared by dataset building, training and rollouts (so all build exactly the same
  graph), each taking the static :class:`~deformjax.dynamics.layout.GraphLayout`:
  :func:`contact_edges` (the static candidate set contact node -> object node, masked by the
  contact radius), :func:`node_features` (Section 4.1's [position, velocity, H past velocities]
  plus the one-hot [object, contact] attribute: 2D + HD + 2, the thesis' 23 for D = 3, H = 5),
  :func:`assemble_graph` and :func:`observed_graph` (the raw graph of frame t) and
  :func:`labels_at` (its next-frame velocity labels).

The settings and the layout are in :mod:`deformjax.dynamics.layout`, trajectories in
:mod:`deformjax.dynamics.trajectory`, the normalisation in :mod:`deformjax.dynamics.normalisation`;
their names are re-exported here, where they were first defined.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from deformjax.dynamics.layout import GraphConfig, GraphLayout
from deformjax.dynamics.normalisation import (  # noqa: F401 (re-exported)
    MIN_SPAN,
    NORMALISATIONS,
    Normalisation,
    denormalise_features,
    denormalise_targets,
    fit_normalisation,
    normalise_features,
    normalise_graph,
    normalise_targets,
    target_scale,
)
from deformjax.dynamics.trajectory import (  # noqa: F401 (re-exported)
    Trajectory,
    contact_positions,
    object_edge_capacity,
    savgol_velocities,
    stack_trajectories,
    trajectory_from_tracks,
)

NUM_FINGERTIPS = 3  # the thesis' hand; a layout has any number (GraphLayout.num_contact)


class Graph(NamedTuple):
    """A directed graph (or a batch of them concatenated), jraph style.

    nodes: [N, F] node features. senders, receivers: [E] int32 node indices (edge k carries a
    message from ``senders[k]`` to ``receivers[k]``). node_mask: [N] bool, edge_mask: [E] bool
    (padding is False; padded edges may point anywhere and never contribute).
    orientations: [N, D] or ``None``: each contact node's pressing direction (unit pad normal,
    :func:`deformjax.dynamics.trajectory.pressing_directions`), zero on object and padded rows;
    ``None`` where the contact nodes have no orientation (2-D pushers). Not normalised. Read
    only by the relational model with ``ModelConfig.contact_orientation``.
    rest_offsets: [N, D] or ``None``: each object node's displacement from its rest shape,
    ``x_v(t) - x_v^0`` (:func:`assemble_graph`), zero on contact and padded rows; ``None`` where
    the model does not read it. Normalised by the positions' scale, or z-scored on its own for
    ``ModelConfig.rest_strain`` (:func:`~deformjax.dynamics.normalisation.normalise_graph`).
    Read only by the relational model with ``ModelConfig.rest_geometry`` /
    ``rest_displacement`` / ``rest_strain``.
    """

    nodes: jax.Array
    senders: jax.Array
    receivers: jax.Array
    node_mask: jax.Array
    edge_mask: jax.Array
    orientations: jax.Array | None = None
    rest_offsets: jax.Array | None = None


def concatenate_graphs(graphs: Graph) -> Graph:
    """Concatenate a stack of equally padded graphs (leading axis B) into one graph.

    Node indices of graph b are offset by ``b * N``; the result has ``B*N`` nodes and ``B*E`` edges.
    """
    B, N = graphs.nodes.shape[:2]
    offsets = (jnp.arange(B, dtype=jnp.int32) * N)[:, None]
    return Graph(
        nodes=graphs.nodes.reshape(B * N, -1),
        senders=(graphs.senders + offsets).reshape(-1),
        receivers=(graphs.receivers + offsets).reshape(-1),
        node_mask=graphs.node_mask.reshape(-1),
        edge_mask=graphs.edge_mask.reshape(-1),
        orientations=None
        if graphs.orientations is None
        else graphs.orientations.reshape(B * N, -1),
        rest_offsets=None
        if graphs.rest_offsets is None
        else graphs.rest_offsets.reshape(B * N, -1),
    )


def contact_candidates(layout: GraphLayout | int):
    """The static candidate set: every contact node -> every object slot (senders, receivers
    [C * M]); see :meth:`GraphLayout.contact_candidates`. An int is the thesis' layout with that
    many object slots and 3 fingertips."""
    if not isinstance(layout, GraphLayout):
        layout = GraphLayout(int(layout), NUM_FINGERTIPS)
    return layout.contact_candidates()


def contact_edges(positions: jax.Array, node_mask: jax.Array, layout, radius=None):
    """Directed contact edges contact node -> object node inside the contact node's radius.

    Section 4.1/4.3: an edge from contact node c to object node i exists when i lies within
    ``layout.contact_radius`` of c (in the positions' units). Taken from the static candidate set
    :meth:`GraphLayout.contact_candidates` and masked, so shapes never change. positions [N, D],
    node_mask [N]; returns senders, receivers, edge_mask, each [C * M].

    Also callable as ``contact_edges(positions, node_mask, num_object, radius)``: the contact
    nodes are then the rows of ``positions`` after the ``num_object`` object slots.
    """
    if not isinstance(layout, GraphLayout):
        M = int(layout)
        layout = GraphLayout(M, positions.shape[0] - M, positions.shape[-1], 0, float(radius))
    senders, receivers = layout.contact_candidates()
    d = positions[senders] - positions[receivers]
    r = layout.contact_radius
    inside = jnp.sum(d * d, axis=-1) < r * r
    return jnp.asarray(senders), jnp.asarray(receivers), inside & node_mask[receivers]


def node_features(positions: jax.Array, velocity_history: jax.Array, num_object: int) -> jax.Array:
    """Node state of Section 4.1: [x(t), v(t), v(t-1), ..., v(t-H), one-hot(object, contact)].

    positions [N, D], velocity_history [N, H+1, D] (newest first); returns [N, D + D(H+1) + 2].
    Rows ``>= num_object`` are the contact nodes (one-hot [0, 1]).
    """
    N = positions.shape[0]
    is_object = (jnp.arange(N) < num_object).astype(positions.dtype)
    onehot = jnp.stack([is_object, 1.0 - is_object], axis=-1)
    return jnp.concatenate([positions, velocity_history.reshape(N, -1), onehot], axis=-1)


def history_at(velocities: jax.Array, t, history: int) -> jax.Array:
    """Velocities [N, H+1, D] of frames t, t-1, ..., t-H from velocities [T, N, D].

    Frames before the first one repeat frame 0 (the thesis drops nothing: every frame is a sample).
    """
    idx = jnp.maximum(t - jnp.arange(history + 1), 0)
    return jnp.swapaxes(velocities[idx], 0, 1)


def assemble_graph(
    positions,
    velocity_history,
    node_mask,
    object_senders,
    object_receivers,
    object_edge_mask,
    layout: GraphLayout,
    contact_normals=None,
    rest_positions=None,
) -> Graph:
    """Raw (unnormalised) graph from a node state: object edges followed by the C x M contact
    candidates; ``contact_normals`` [C, D] (or ``None``) the contact nodes' pressing directions,
    placed on their rows of :attr:`Graph.orientations`; ``rest_positions`` [N, D] (or ``None``)
    each node's rest shape x^0, giving :attr:`Graph.rest_offsets` ``x - x^0`` on the present
    object rows."""
    cs, cr, cm = contact_edges(positions, node_mask, layout)
    orientations = None
    if contact_normals is not None:
        M, C = layout.num_object, layout.num_contact
        orientations = jnp.zeros_like(positions).at[M : M + C].set(contact_normals)
    rest_offsets = None
    if rest_positions is not None:
        N = positions.shape[0]
        present_object = (jnp.arange(N) < layout.num_object) & node_mask
        rest_offsets = jnp.where(present_object[:, None], positions - rest_positions, 0.0)
    return Graph(
        nodes=node_features(positions, velocity_history, layout.num_object),
        senders=jnp.concatenate([object_senders, cs]),
        receivers=jnp.concatenate([object_receivers, cr]),
        node_mask=node_mask,
        edge_mask=jnp.concatenate([object_edge_mask, cm]),
        orientations=orientations,
        rest_offsets=rest_offsets,
    )


def observed_graph(traj: Trajectory, t, cfg: GraphConfig | None = None) -> Graph:
    """The raw graph of frame ``t`` of a trajectory (features in the tracks' units, not
    normalised), in the trajectory's layout (with ``cfg``'s history and radius where given)."""
    layout = traj.layout if cfg is None else traj.layout.with_settings(cfg)
    return assemble_graph(
        traj.positions[t],
        history_at(traj.velocities, t, layout.history),
        traj.node_mask[t],
        traj.object_senders[t],
        traj.object_receivers[t],
        traj.object_edge_mask[t],
        layout,
        None if traj.contact_normals is None else traj.contact_normals[t],
        rest_positions_at(traj, t),
    )


def rest_positions_at(traj: Trajectory, t, i=None):
    """Each node's rest shape x^0 [N, D] at frame t of a trajectory with
    :attr:`Trajectory.rest_frames` (its position at the first frame of its presence), or
    ``None`` where the trajectory has none. ``i``: the trajectory's index in a stack
    [B, T, ...] of trajectories (``None``: ``traj`` is one trajectory)."""
    if traj.rest_frames is None:
        return None
    if i is None:
        return traj.positions[traj.rest_frames[t], jnp.arange(traj.positions.shape[1])]
    return traj.positions[i, traj.rest_frames[i, t], jnp.arange(traj.positions.shape[2])]


def labels_at(traj: Trajectory, t):
    """Label of frame t (Section 4.4.1): the next frame's velocity of each object node.

    Returns velocities [N, D] (units/s) and a mask [N]: object slots present at t and t+1.
    """
    N = traj.positions.shape[1]
    mask = traj.node_mask[t] & traj.node_mask[t + 1] & (jnp.arange(N) < traj.num_object)
    return traj.velocities[t + 1], mask

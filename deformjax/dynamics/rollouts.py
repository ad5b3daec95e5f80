"""Rollouts of a learned model (thesis Section 4.4.1, "Nodes Position", Eq. 4.2).

How the file is organised:

* Velocity functions -- what predicts v(t+1) from the raw graph of frame t: :class:`ModelVelocity`
  (normalise, :func:`deformjax.dynamics.apply`, denormalise; for the relational model the
  trajectory's velocities are finite differences, :func:`model_trajectory`) and
  :class:`LabelVelocity`, the
  "cheating" model of LagrangeBench's rollout test that returns the observed labels.
  :class:`RestCalibrated` subtracts from a velocity function its velocity on the object at rest
  (:func:`rest_bias`); the rollout functions wrap a model's velocity in it where its
  ``ModelConfig.rest_calibration`` asks (a departure from the thesis, see the class).
* :func:`make_step` -- one rollout step: a fresh observed graph every ``period`` frames; fingertips
  follow their observed poses and velocities; object edges are held from the last observation;
  contact edges are recomputed from the predicted positions; x(t+1) = x(t) + dt v(t+1) (Eq. 4.2);
  the predicted velocity enters the velocity history; a model that reads the rest shape gets it
  from the observations only (:func:`_observed_rest`). An optional constraint
  (:data:`ConstrainFn`, e.g. :mod:`deformjax.dynamics.constraints`) moves each predicted frame's
  object nodes before the next step reads them (a departure from the thesis, which integrates
  Eq. 4.2 and nothing else): the velocity that enters the history of a node it moved is the
  constrained step's, (x_c(t+1) - x(t)) / dt, so the next graph's velocities and contact edges
  see the constrained state. Without one the rollout is the thesis' (bit for bit the same code
  path).

Two speed-only departures from running the model literally on every step's graph, neither of which
changes the velocities (beyond float32 summation order; tests compare both against the literal
form): the model's parameters are cut into the blocks it multiplies with once per rollout
(``ModelVelocity.prepare``), not once per step; and the model sees the object edges plus only the
*active* contact candidates (the first ``contact_capacity`` of the 3 M, padded; in a frame with
more active ones, all 3 M). Masked edges never contribute to a message-passing model, and a
fingertip sphere holds a few nodes, so the thesis model's 102 candidates mostly cost work for zeros.
* :func:`rollout_trajectory` -- the whole trajectory as one jitted ``lax.scan`` (and
  :func:`rollout_loop`, the same step in a Python loop, the reference of a test and the benchmark);
  :func:`rollout_many` rolls many trajectories out at once (``jax.vmap`` over the per-trajectory
  state, one concatenated graph for the model).
* :func:`rollout`, :func:`rollout_dataset` -- the user API: position RMSE per frame against the
  observed graphs and the first frame where it exceeds 1 mm.

RMSE of frame t: sqrt(mean over scored object nodes of |x_hat - x|^2) (Euclidean per node, m);
scored nodes are those present in the last fresh observation and in frame t.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from deformjax.dynamics import graph as G
from deformjax.dynamics import models, relational

THRESHOLD_M = 1e-3

# (args, raw graph of frame t, t) -> v(t+1) [N, D] in units/s. Must be hashable (it is a static jit
# argument), must ignore masked edges (the rollout may hand it the graph with masked contact edges
# dropped, see make_step) and may have a ``prepare(args) -> args`` method for work that does not
# change over the steps (run once, before the scan).
VelocityFn = Callable[[Any, G.Graph, jax.Array], jax.Array]

# (object positions [M, D] predicted for frame t, t, trajectory) -> constrained positions [M, D].
# Pure and jittable; hashable (a static jit argument); t is the index of the predicted frame.
ConstrainFn = Callable[[jax.Array, jax.Array, G.Trajectory], jax.Array]


def default_contact_capacity(num_object: int, num_contact: int = G.NUM_FINGERTIPS) -> int:
    """Contact edges the rollout's model sees per step: an eighth of the C M candidates rounded
    up to a multiple of 8, at least 8 (the thesis' C = 3, M = 34: 16 of 102). Contact regions
    hold few nodes (the demo data: at most 11); a frame with more falls back to all candidates,
    so this is a speed setting only."""
    eighth = -(-num_contact * num_object // 8)  # ceil(C M / 8)
    return max(8, -(-eighth // 8) * 8)


def _prepare(velocity_fn, args):
    prep = getattr(velocity_fn, "prepare", None)
    return prep(args) if prep is not None else args


def _contact_capacity(layout: G.GraphLayout, capacity: int | None) -> int:
    M, C = layout.num_object, layout.num_contact
    K = default_contact_capacity(M, C) if capacity is None else int(capacity)
    if K < 1:
        raise ValueError(f"contact_capacity must be >= 1, got {K}")
    return min(K, layout.num_candidates)


def _compact_contacts(g: G.Graph, num_object_edges: int, K: int):
    """``g`` (object edges, then the C M contact candidates) with only the first K active
    candidates kept, in order, padded with masked edges; and whether more than K were active.

    The model ignores masked edges, so when nothing overflows it computes the same velocities on
    the K + E_obj edges as on all 3 M + E_obj (up to float32 summation order), with a third less
    work for the thesis model (M=34: 236 -> 150 edges)."""
    cmask = g.edge_mask[num_object_edges:]
    count = jnp.sum(cmask.astype(jnp.int32))
    idx = jnp.nonzero(cmask, size=K, fill_value=0)[0]
    cs, cr = g.senders[num_object_edges:], g.receivers[num_object_edges:]
    small = g._replace(
        senders=jnp.concatenate([g.senders[:num_object_edges], cs[idx]]),
        receivers=jnp.concatenate([g.receivers[:num_object_edges], cr[idx]]),
        edge_mask=jnp.concatenate([g.edge_mask[:num_object_edges], jnp.arange(K) < count]),
    )
    return small, count > K


def _velocity(velocity_fn, args, full: G.Graph, small: G.Graph | None, overflow, t):
    """v(t+1) from the compacted graph, or from the full one in a frame where the contacts
    overflow."""
    if small is None:
        return velocity_fn(args, full, t)
    return jax.lax.cond(
        overflow, lambda: velocity_fn(args, full, t), lambda: velocity_fn(args, small, t)
    )


@dataclasses.dataclass(frozen=True)
class ModelVelocity:
    """v(t+1) [N, D] (units/s) from a raw graph with the model; args = (params, normalisation)."""

    model_cfg: models.ModelConfig

    def prepare(self, args):
        """Step-invariant work done once per rollout, outside the scan: the parameters cut into the
        blocks the factorised model multiplies with (:func:`deformjax.dynamics.models.prepare`)."""
        params, norm = args
        c = self.model_cfg
        if c.kind != "relational" and c.factorised and not isinstance(params, models.Prepared):
            params = models.prepare(c, params)
        return params, norm

    def __call__(self, args, graph: G.Graph, t):
        params, norm = args
        pred = models.apply(self.model_cfg, params, G.normalise_graph(norm, graph))
        return relational.velocity_from_prediction(self.model_cfg, norm, graph, pred)


@dataclasses.dataclass(frozen=True)
class LabelVelocity:
    """The cheating model: returns the observed next-frame velocities; args = velocities
    [T, N, D]."""

    def __call__(self, args, graph: G.Graph, t):
        return args[t + 1]


def rest_graph(traj: G.Trajectory, frame=0) -> G.Graph:
    """The raw graph of the object at rest as frame ``frame`` observed it: the present object
    nodes where they were, every velocity of the history zero, no contact edge (the fingertips
    away), the rest shape that frame's own. Physically the object does not move there."""
    layout = traj.layout
    N = traj.positions.shape[1]
    mask = traj.node_mask[frame] & (jnp.arange(N) < layout.num_object)
    hist = jnp.zeros_like(G.history_at(traj.velocities, frame, layout.history))
    num_object_edges = traj.object_senders.shape[1]
    g = G.assemble_graph(
        traj.positions[frame],
        hist,
        mask,
        traj.object_senders[frame],
        traj.object_receivers[frame],
        traj.object_edge_mask[frame],
        layout,
        None if traj.contact_normals is None else traj.contact_normals[frame],
        None if traj.rest_frames is None else traj.positions[frame],
    )
    return g._replace(edge_mask=g.edge_mask.at[num_object_edges:].set(False))


def rest_bias(velocity_fn, args, traj: G.Trajectory, frame=0) -> jax.Array:
    """[N, D] the velocity ``velocity_fn`` predicts for the object at rest
    (:func:`rest_graph` of ``frame``; zero on the rows that are not present object nodes):
    what a learned model moves a still object by, its own bias."""
    g = rest_graph(traj, frame)
    v = velocity_fn(_prepare(velocity_fn, args), g, frame)
    return jnp.where(g.node_mask[:, None], v, 0.0)


@dataclasses.dataclass(frozen=True)
class RestCalibrated:
    """``inner``'s v(t+1) minus its velocity on the object at rest (:func:`rest_bias`, computed
    once per trajectory before the rollout): a still object, untouched and without motion in its
    history, stays where it is (up to float32 rounding). A node absent at frame 0 has no rest
    velocity there and is not calibrated. args = (inner's args, bias [N, D]; for
    :func:`rollout_many` the trajectories' biases concatenated, [B N, D]).

    A departure from the thesis (whose rollout integrates the model's velocity as it is): a
    learned model's velocity on a still object is small but not zero, and a free run, observed
    once, integrates it for hundreds of frames. Frame 0 must be a rest frame (the hand away,
    the object still), as in the thesis' and the synthetic world's trajectories."""

    inner: Any

    def prepare(self, args):
        inner_args, bias = args
        return _prepare(self.inner, inner_args), bias

    def __call__(self, args, graph: G.Graph, t):
        inner_args, bias = args
        return self.inner(inner_args, graph, t) - bias


@functools.lru_cache(maxsize=32)
def _jitted_rest_bias(velocity_fn):
    """:func:`rest_bias` of ``velocity_fn`` compiled (for :func:`rollout_loop`, whose steps are
    compiled one by one: the bias is computed as one program there too, not op by op)."""
    return jax.jit(functools.partial(rest_bias, velocity_fn))


def _calibrated(velocity_fn, args, trajs: G.Trajectory, batched: bool = False, jit: bool = False):
    """``velocity_fn`` and its args as the rollout runs them: wrapped in :class:`RestCalibrated`
    where its ``model_cfg`` asks for it (``ModelConfig.rest_calibration``), else unchanged.
    ``batched``: ``trajs`` are stacked [B, ...] (the biases concatenated for the one graph of
    :func:`rollout_many`); ``jit``: compile the bias on its own (outside a jitted rollout)."""
    cfg = getattr(velocity_fn, "model_cfg", None)
    if not getattr(cfg, "rest_calibration", False):
        return velocity_fn, args
    if batched:
        bias = jax.vmap(lambda tr: rest_bias(velocity_fn, args, tr))(trajs)
        bias = bias.reshape(-1, bias.shape[-1])
    elif jit:
        bias = _jitted_rest_bias(velocity_fn)(args, trajs)
    else:
        bias = rest_bias(velocity_fn, args, trajs)
    return RestCalibrated(velocity_fn), (args, bias)


class RolloutState(NamedTuple):
    """positions [N, D] (object rows predicted), velocity history [N, H+1, D], node_mask [N] and
    the object edges held from the last observation."""

    positions: jax.Array
    history: jax.Array
    node_mask: jax.Array
    senders: jax.Array
    receivers: jax.Array
    edge_mask: jax.Array


def _fresh(traj: G.Trajectory, t) -> RolloutState:
    return RolloutState(
        traj.positions[t],
        G.history_at(traj.velocities, t, traj.layout.history),
        traj.node_mask[t],
        traj.object_senders[t],
        traj.object_receivers[t],
        traj.object_edge_mask[t],
    )


def _observe(state: RolloutState, t, traj: G.Trajectory, period):
    """The state at frame t (reset to the observation every ``period`` frames; contact nodes
    always observed) and its raw graph: object edges held, contact edges from the current
    positions."""
    layout = traj.layout
    fresh = _fresh(traj, t)
    state = jax.tree.map(lambda a, b: jnp.where(t % period == 0, a, b), fresh, state)
    is_obj = jnp.arange(state.positions.shape[0]) < layout.num_object
    pos = jnp.where(is_obj[:, None], state.positions, traj.positions[t])
    hist = jnp.where(
        is_obj[:, None, None], state.history, G.history_at(traj.velocities, t, layout.history)
    )
    mask = jnp.where(is_obj, state.node_mask, traj.node_mask[t])
    normals = None if traj.contact_normals is None else traj.contact_normals[t]
    g = G.assemble_graph(
        pos,
        hist,
        mask,
        state.senders,
        state.receivers,
        state.edge_mask,
        layout,
        normals,
        _observed_rest(traj, t, period),
    )
    return state._replace(positions=pos, history=hist, node_mask=mask), g


def _observed_rest(traj: G.Trajectory, t, period):
    """The nodes' rest shape [N, D] as the rollout knows it at frame t (``None`` where the
    trajectory has no rest frames): the position at the first observation (frames 0, period,
    2 period, ...) of the run of presence that holds the last observation, so a rollout never
    reads a frame it did not observe; for a node present at frame 0 that is frame 0, as in
    training (:attr:`~deformjax.dynamics.trajectory.Trajectory.rest_frames`)."""
    if traj.rest_frames is None:
        return None
    last = t - t % period
    first = -(-traj.rest_frames[last] // period) * period  # <= last: rest_frames[last] <= last
    return traj.positions[first, jnp.arange(traj.positions.shape[1])]


def _advance(state: RolloutState, v, t, traj: G.Trajectory, constrain: ConstrainFn | None = None):
    """Eq. 4.2 for the object nodes, ``constrain`` (if any) on the predicted frame t+1, v(t+1) into
    their velocity history (the constrained step's velocity where the constraint moved a
    coordinate, the model's elsewhere), and the RMSE of frame t+1."""
    num_object = traj.layout.num_object
    is_obj = jnp.arange(state.positions.shape[0]) < num_object
    pos, hist = state.positions, state.history
    new_pos = jnp.where(is_obj[:, None], pos + traj.dt_s * v, pos)  # Eq. 4.2
    if constrain is not None:
        free = new_pos[:num_object]
        held = constrain(free, t + 1, traj)
        moved = held != free
        v_held = jnp.where(moved, (held - pos[:num_object]) / traj.dt_s, v[:num_object])
        new_pos = new_pos.at[:num_object].set(held)
        v = v.at[:num_object].set(v_held)
    new_hist = jnp.where(
        is_obj[:, None, None], jnp.concatenate([v[:, None], hist[:, :-1]], axis=1), hist
    )
    scored = state.node_mask[:num_object] & traj.node_mask[t + 1, :num_object]
    err2 = jnp.sum((new_pos[:num_object] - traj.positions[t + 1, :num_object]) ** 2, axis=-1)
    rmse = jnp.sqrt(jnp.sum(err2 * scored) / jnp.maximum(jnp.sum(scored), 1))
    return state._replace(positions=new_pos, history=new_hist), (new_pos[:num_object], rmse)


def make_step(
    velocity_fn: VelocityFn,
    layout: G.GraphLayout,
    period,
    contact_capacity: int | None = None,
    constrain: ConstrainFn | None = None,
):
    """``step(state, t, args, traj) -> (state, (positions_t+1 [M,D], rmse_t+1))`` (module doc);
    ``traj`` of the static ``layout``; ``constrain`` (default none) is applied to the predicted
    frame t+1 before it is returned and becomes the next step's state.

    ``args`` as returned by ``velocity_fn.prepare`` where it has one. The velocity function sees the
    graph with its masked contact candidates dropped (the first ``contact_capacity`` active ones
    kept, default :func:`default_contact_capacity`), or the whole graph in a frame with more active
    contacts than that: the same velocities, less work (see :func:`_compact_contacts`)."""
    K = _contact_capacity(layout, contact_capacity)
    compact = K < layout.num_candidates

    def step(state: RolloutState, t, args, traj: G.Trajectory):
        state, g = _observe(state, t, traj, period)
        small, overflow = (
            _compact_contacts(g, state.senders.shape[0], K) if compact else (None, False)
        )
        v = _velocity(velocity_fn, args, g, small, overflow, t)
        return _advance(state, v, t, traj, constrain)

    return step


@functools.partial(jax.jit, static_argnames=("velocity_fn", "contact_capacity", "constrain"))
def rollout_trajectory(
    velocity_fn,
    args,
    traj: G.Trajectory,
    period,
    contact_capacity: int | None = None,
    constrain: ConstrainFn | None = None,
):
    """One jitted ``lax.scan`` over frames 0..T-2 of ``traj``; returns predicted object positions
    [T, M, D] (frame 0 observed) and RMSE [T] (frame 0: 0). ``period`` is traced: every T of an
    experiment shares one compiled function (the trajectory's layout is static). Step-invariant
    work (``velocity_fn.prepare``) runs once, before the scan; ``contact_capacity`` and
    ``constrain`` (applied to every predicted frame, inside the step): see :func:`make_step`.
    A fresh observation is never constrained."""
    num_object = traj.layout.num_object
    velocity_fn, args = _calibrated(velocity_fn, args, traj)
    step = make_step(velocity_fn, traj.layout, period, contact_capacity, constrain)
    args = _prepare(velocity_fn, args)
    init = _fresh(traj, 0)
    _, (pos, rmse) = jax.lax.scan(
        lambda s, t: step(s, t, args, traj), init, jnp.arange(traj.positions.shape[0] - 1)
    )
    pos = jnp.concatenate([traj.positions[:1, :num_object], pos], axis=0)
    return pos, jnp.concatenate([jnp.zeros((1,), rmse.dtype), rmse])


def make_batched_step(
    velocity_fn,
    layout: G.GraphLayout,
    period,
    contact_capacity: int | None = None,
    constrain: ConstrainFn | None = None,
):
    """:func:`make_step` for B trajectories at once: states and graphs are built per trajectory with
    ``jax.vmap``, but the model sees one graph, the B graphs concatenated with node offsets, so its
    matrices are B times taller (the cores are used better than by a vmapped per-graph model, whose
    gathers and segment sums become batched scatters). Contact candidates are compacted per
    trajectory as in :func:`make_step`; a step where any trajectory overflows uses all of them.
    ``constrain`` is applied per trajectory (vmapped, each with its own observed frames)."""
    K = _contact_capacity(layout, contact_capacity)
    compact = K < layout.num_candidates

    def step(state: RolloutState, t, args, traj: G.Trajectory):
        def build(state, traj):
            state, g = _observe(state, t, traj, period)
            small, overflow = (
                _compact_contacts(g, state.senders.shape[0], K) if compact else (None, False)
            )
            return state, g, small, overflow

        state, graphs, small, overflow = jax.vmap(build)(state, traj)
        B, N = graphs.nodes.shape[:2]
        small = G.concatenate_graphs(small) if compact else None
        v = _velocity(velocity_fn, args, G.concatenate_graphs(graphs), small, jnp.any(overflow), t)
        v = v.reshape(B, N, -1)
        return jax.vmap(lambda st, vv, tr: _advance(st, vv, t, tr, constrain))(state, v, traj)

    return step


@functools.partial(jax.jit, static_argnames=("velocity_fn", "contact_capacity", "constrain"))
def rollout_many(
    velocity_fn,
    args,
    trajs: G.Trajectory,
    period,
    contact_capacity: int | None = None,
    constrain: ConstrainFn | None = None,
):
    """B stacked trajectories (leading axis, equal shapes, one layout) rolled out at once in one
    ``lax.scan``: returns positions [B, T, M, D] and RMSE [B, T], equal to
    :func:`rollout_trajectory` on each (with the same ``constrain``). ``velocity_fn`` must be
    per-node (it sees the B graphs concatenated), as the models are."""
    num_object = trajs.layout.num_object
    velocity_fn, args = _calibrated(velocity_fn, args, trajs, batched=True)
    step = make_batched_step(velocity_fn, trajs.layout, period, contact_capacity, constrain)
    args = _prepare(velocity_fn, args)
    init = jax.vmap(lambda tr: _fresh(tr, 0))(trajs)
    _, (pos, rmse) = jax.lax.scan(
        lambda s, t: step(s, t, args, trajs), init, jnp.arange(trajs.positions.shape[1] - 1)
    )
    pos = jnp.concatenate([trajs.positions[:, :1, :num_object], jnp.swapaxes(pos, 0, 1)], axis=1)
    rmse = jnp.concatenate(
        [jnp.zeros((rmse.shape[1], 1), rmse.dtype), jnp.swapaxes(rmse, 0, 1)], axis=1
    )
    return pos, rmse


@functools.lru_cache(maxsize=32)
def _loop_functions(velocity_fn, layout: G.GraphLayout, contact_capacity: int | None, constrain):
    """The jitted single step (``period`` an argument) and ``prepare`` of :func:`rollout_loop`."""
    step = jax.jit(
        lambda state, t, args, traj, period: make_step(
            velocity_fn, layout, period, contact_capacity, constrain
        )(state, t, args, traj)
    )
    return step, jax.jit(functools.partial(_prepare, velocity_fn))


def rollout_loop(
    velocity_fn,
    args,
    traj: G.Trajectory,
    period: int,
    contact_capacity: int | None = None,
    constrain: ConstrainFn | None = None,
):
    """The same rollout as a Python loop of jitted single steps (reference and benchmark). The
    jitted step is cached per (velocity_fn, layout, contact_capacity, constrain), ``period``
    traced, so repeated calls do not recompile it."""
    num_object = traj.layout.num_object
    traj = jax.tree.map(jnp.asarray, traj)
    velocity_fn, args = _calibrated(velocity_fn, args, traj, jit=True)
    step, prepare = _loop_functions(velocity_fn, traj.layout, contact_capacity, constrain)
    args = prepare(args)
    state = _fresh(traj, 0)
    pos, rmse = [traj.positions[0, :num_object]], [jnp.zeros((), jnp.float32)]
    period = jnp.int32(period)
    for t in range(traj.positions.shape[0] - 1):
        state, (p, r) = step(state, jnp.int32(t), args, traj, period)
        pos.append(p)
        rmse.append(r)
    return jnp.stack(pos), jnp.stack(rmse)


@dataclasses.dataclass
class RolloutResult:
    """positions [T, M, D] predicted (frame 0 observed); observed [T, M, D]; rmse_m [T], in the
    trajectory's ``units`` (metres for metre tracks, the name the thesis' tracks gave it; pixels
    for pixel tracks); horizon_frames: first frame whose RMSE exceeds ``threshold_m`` (same
    units; None: never); period: T of the thesis (frames between fresh observations)."""

    positions: np.ndarray
    observed: np.ndarray
    rmse_m: np.ndarray
    horizon_frames: int | None
    period: int
    threshold_m: float = THRESHOLD_M
    units: str = "m"

    @property
    def rmse(self) -> np.ndarray:
        """[T] RMSE per frame in ``units``."""
        return self.rmse_m

    @property
    def diverged_frame(self) -> int | None:
        """First frame whose RMSE is not finite (the rollout blew up), None if it never does."""
        bad = np.flatnonzero(~np.isfinite(self.rmse_m))
        return int(bad[0]) if len(bad) else None

    def summary(self) -> dict:
        """The scores as JSON; the keys of lengths end in the unit (``rmse_mean_m`` or
        ``rmse_mean_px``, ...) and ``units`` names it."""
        u = self.units
        return {
            "period": self.period,
            "frames": int(len(self.rmse_m)),
            "horizon_frames": self.horizon_frames,
            f"rmse_mean_{u}": float(np.mean(self.rmse_m[1:])) if len(self.rmse_m) > 1 else 0.0,
            f"rmse_final_{u}": float(self.rmse_m[-1]),
            f"threshold_{u}": self.threshold_m,
            "units": u,
            "diverged_frame": self.diverged_frame,
        }


# the horizon's threshold by unit: the thesis' 1 mm; one pixel for image tracks
THRESHOLDS = {"m": THRESHOLD_M, "px": 1.0}


def horizon(rmse_m: np.ndarray, threshold_m: float = THRESHOLD_M) -> int | None:
    """First frame whose RMSE exceeds ``threshold_m``; a non-finite RMSE (a rollout that blew up)
    counts as exceeding it. None if no frame does."""
    over = np.flatnonzero(~(np.asarray(rmse_m) <= threshold_m))
    return int(over[0]) if len(over) else None


def _as_trajectory(tracks, graph_cfg: G.GraphConfig) -> G.Trajectory:
    """A trajectory in ``graph_cfg``'s history and (where set) contact radius."""
    if isinstance(tracks, G.Trajectory):
        return tracks.replace(layout=tracks.layout.with_settings(graph_cfg))
    return G.trajectory_from_tracks(tracks, graph_cfg)


def check_model_fits(model_cfg: models.ModelConfig, layout: G.GraphLayout, what: str) -> None:
    """Refuse graphs of another feature layout than the model's (another D or history)."""
    if (model_cfg.node_features, model_cfg.out_features) != (layout.num_features, layout.dim):
        raise ValueError(
            f"{what} has {layout.dim}-D graphs with {layout.num_features} node features, but the "
            f"model takes {model_cfg.node_features} features and predicts "
            f"{model_cfg.out_features}-D velocities; roll out tracks of the kind it was trained on"
        )


def model_trajectory(model_cfg: models.ModelConfig, traj: G.Trajectory) -> G.Trajectory:
    """The trajectory as ``model_cfg`` sees it: the relational model's velocities are finite
    differences of the positions and its contact radius its own (:func:`relational.model_view`),
    IN / PropNet's the trajectory's Savitzky-Golay velocities. Positions (and so every score) are
    the same."""
    if model_cfg.kind == "relational":
        return relational.model_view(traj, model_cfg)
    return traj


def rollout(
    model_cfg: models.ModelConfig,
    params,
    norm: G.Normalisation,
    tracks,
    T: int = 800,
    graph_cfg: G.GraphConfig = G.GraphConfig(),
    *,
    threshold_m: float | None = None,
    constrain: ConstrainFn | None = None,
) -> RolloutResult:
    """Roll ``params`` out over ``tracks`` (a ``Tracks`` or a :class:`Trajectory`) with a fresh
    observed graph every ``T`` frames (T=1: single-step; T >= the trajectory length:
    free-running). ``threshold_m``: the horizon's threshold in the tracks' units (default
    :data:`THRESHOLDS`: 1 mm, or 1 px for pixel tracks). ``constrain``: a constraint applied to
    every predicted frame inside the rollout's step (:data:`ConstrainFn`; default none, the
    thesis' rollout)."""
    if T < 1:
        raise ValueError(f"rollout: T (frames between observations) must be >= 1, got {T}")
    traj = model_trajectory(model_cfg, _as_trajectory(tracks, graph_cfg))
    layout = traj.layout
    check_model_fits(model_cfg, layout, "rollout: the trajectory")
    threshold = THRESHOLDS[layout.units] if threshold_m is None else float(threshold_m)
    M = layout.num_object
    norm = G.Normalisation(*[jnp.asarray(x) for x in norm])
    pos, rmse = rollout_trajectory(
        ModelVelocity(model_cfg), (params, norm), traj, int(T), constrain=constrain
    )
    rmse = np.asarray(rmse)
    return RolloutResult(
        np.asarray(pos),
        np.asarray(traj.positions[:, :M]),
        rmse,
        horizon(rmse, threshold),
        int(T),
        threshold,
        layout.units,
    )


def rollout_dataset(
    model_cfg,
    params,
    norm,
    dataset,
    split: str = "test",
    T: int = 800,
    threshold_m: float | None = None,
) -> list[RolloutResult]:
    """:func:`rollout` on every trajectory of one split of a
    :class:`~deformjax.dynamics.data.Dataset` (the test split was never used in training or model
    selection)."""
    ids = dataset.split[split]
    return [
        rollout(
            model_cfg,
            params,
            norm,
            dataset.trajectories[i],
            T,
            dataset.graph_cfg,
            threshold_m=threshold_m,
        )
        for i in ids
    ]

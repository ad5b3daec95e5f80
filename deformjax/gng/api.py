"""The public entry points ``fit``, ``step`` and ``track``, and the input checks in front of them.

Each public function checks shapes, dtypes and D eagerly (errors name the argument), then calls
one jitted function with ``cfg`` static except its ``qe_max``, which is traced, so one compiled
program serves every QE_max of a sweep (:func:`_jit_over_qe`):

* ``fit``   -- one frame from scratch: GROWING (Alg. 1-3, or batched) and, for C-GNG/BC-GNG, their
  ADAPTATION loop (Alg. 4/5 from line 6: frame 1 runs ADAPTATION at least ``min_iters`` times too).
* ``step``  -- one continual frame: C-GNG (Alg. 4) or BC-GNG (Alg. 5) from the previous graph; for
  ``method="gng"`` a fresh ``fit`` (GNG is retrained from scratch every frame).
* ``track`` -- ``fit`` on frame 1 (unless ``init`` is given), then ``step`` on every later frame, as
  one ``lax.scan``; frame t uses ``jax.random.fold_in(key, t)``. With a ``predicted`` callback
  the frames run as a host loop over the jitted ``step`` instead (see ``track``).

Beyond the thesis, both continual entry points take predicted node positions (``step``'s
``predicted [M, D]``, ``track``'s ``predicted(t, state)`` callback): the nodes are moved there
before ADAPTATION, so a graph can follow the material (image motion, computed by
:mod:`deformjax.perception.flow`) instead of only the silhouette; ``None`` is the thesis. A
:class:`~deformjax.gng.guided.Prediction` may add the surface normal of each node whose
predicted position is trusted: that node then keeps only the normal part of ADAPTATION's
correction (shape, not slide; see :mod:`deformjax.gng.guided`).

Also beyond the thesis: :func:`drop_edges` removes the edges a caller marks (``keep [M, M]``),
and ``track``'s ``edge_filter(t, state)`` callback is asked for that mark after every frame's
ADAPTATION, e.g. the edges that bridge the background
(:func:`deformjax.perception.segmentation.edges_on_mask`). The thesis removes an edge only by
age (Alg. 2 VII, Alg. 3), and BC-GNG's a_max of 2000 lets an edge across a finger or a slit
stand for the whole sequence; ``None`` (the default) is the thesis' rule. By default the marked
edges leave the graph ``track`` returns for the frame, while the graph carried to the next frame
keeps them (``prune_carried=True`` removes them there too): a node the object has left (the
material under a pressing finger, a surface that moved where the flow could not follow) wins no
sample, and its edges are then all that moves it -- Eq. 3.6's neighbour term and the flow's
neighbour fill -- so cutting them from the carried graph strands it for good.

Saturation: ``info.saturated`` is set on every frame whose graph holds all ``capacity`` nodes and
still has QE > QE_max (and on frame 1 when growth asked for a node it had no slot for); such a
frame's ADAPTATION stops at the update's convergence (``Config.converge_tol``), not ``max_iters``.

Conventions shared by all three: non-finite points count as masked; a frame with no valid point
(fewer than two for a from-scratch GNG frame) keeps the previous graph and sets ``info.empty``
(its ``qe`` is NaN). Departure from Alg. 2 VII in the continual variants: after frame 1 a node left
without edges is kept, not removed, because node ids are the region correspondence (Section 3.1.2).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .batch import adapt_bcgng, grow_batch_gng
from .config import Config
from .guided import Prediction, keep_normal_correction
from .nearest import masked_mean, nearest_two
from .online import adapt_cgng, grow_gng
from .state import GNGInfo, GNGState, n_nodes, reset_optimizer

# ----------------------------------------------------------------------------- traced helpers


def sanitize(points, mask):
    """Non-finite points become masked; masked rows are zeroed (junk never reaches arithmetic)."""
    points = points.astype(jnp.float32)
    for d in range(
        points.shape[-1]
    ):  # per column: a reduction over a minor axis of 3 is slow on CPU
        mask = mask & jnp.isfinite(points[..., d])
    return jnp.where(mask[:, None], points, 0.0), mask


def compact(points, mask):
    """Valid points moved to the front in their original order, and their count.

    Online samples index this array below the count, so padding never changes a draw.
    """
    n = points.shape[0]
    target = jnp.where(mask, jnp.cumsum(mask) - 1, n)
    return jnp.zeros_like(points).at[target].set(points, mode="drop"), jnp.sum(mask).astype(
        jnp.int32
    )


def _info(state, qe, iterations, saturated, empty, cfg):
    # at capacity and still above QE_max: the graph would need a node it has no slot for
    saturated = saturated | ((n_nodes(state) == cfg.capacity) & (qe > cfg.qe_max))
    return GNGInfo(
        qe=jnp.asarray(qe, jnp.float32),
        iterations=jnp.asarray(iterations, jnp.int32),
        converged=jnp.asarray(qe <= cfg.qe_max),
        saturated=jnp.asarray(saturated, bool),
        empty=jnp.asarray(empty, bool),
        n_nodes=n_nodes(state),
    )


def _fit_frame(points, mask, key, cfg: Config):
    points, mask = sanitize(points, mask)
    compact_points, n_valid = compact(points, mask)
    k_grow, k_adapt = jax.random.split(key)
    max_grow = cfg.max_iters if cfg.method == "gng" else cfg.grow_max_iters
    grow = grow_gng if cfg.growth == "thesis" else grow_batch_gng
    state, qe, iterations, saturated = grow(
        points, mask, compact_points, n_valid, k_grow, cfg, max_grow
    )
    if cfg.method != "gng":
        state = reset_optimizer(state, cfg)
        if cfg.settle_iters > cfg.min_iters:  # beyond the thesis: settle the grown graph
            cfg = cfg.replace(
                min_iters=cfg.settle_iters, max_iters=max(cfg.max_iters, cfg.settle_iters)
            )
        if cfg.method == "cgng":
            state, qe, more = adapt_cgng(state, points, mask, compact_points, n_valid, k_adapt, cfg)
        else:
            state, qe, more = adapt_bcgng(state, points, mask, cfg)
        iterations = iterations + more
    return state, _info(state, qe, iterations, saturated, False, cfg)


def _continual_frame(state, points, mask, key, predicted, normals=None, cfg: Config = None):
    if predicted is not None:  # beyond the thesis: move the nodes by the predicted motion first
        move = state.node_mask & jnp.all(jnp.isfinite(predicted), axis=-1)
        predicted = jnp.where(move[:, None], predicted.astype(jnp.float32), state.positions)
        state = state._replace(positions=predicted)
    state = reset_optimizer(state, cfg)
    if cfg.method == "cgng":
        compact_points, n_valid = compact(points, mask)
        state, qe, iterations = adapt_cgng(state, points, mask, compact_points, n_valid, key, cfg)
    else:
        state, qe, iterations = adapt_bcgng(state, points, mask, cfg)
    if normals is not None:  # beyond the thesis: trusted nodes keep the normal correction only
        positions = keep_normal_correction(state.positions, predicted, normals, move)
        state = state._replace(positions=positions)
        winners = nearest_two(points, positions, state.node_mask, exact=cfg.exact_winners)
        qe = masked_mean(winners.d1, mask)  # the QE of the graph returned
    return state, _info(state, qe, iterations, False, False, cfg)


def _step_frame(state, points, mask, key, predicted=None, normals=None, cfg: Config = None):
    points, mask = sanitize(points, mask)
    n_valid = jnp.sum(mask)

    def keep(state, points, mask, key, predicted=None, normals=None):
        return state, _info(state, jnp.float32(jnp.nan), 0, False, True, cfg)

    if cfg.method == "gng":
        return jax.lax.cond(
            n_valid >= 2,
            lambda s, p, m, k: _fit_frame(p, m, k, cfg),
            keep,
            state,
            points,
            mask,
            key,
        )
    # None (no prediction, no normals: the thesis' frame) is an empty pytree operand
    frame = partial(_continual_frame, cfg=cfg)
    return jax.lax.cond(n_valid >= 1, frame, keep, state, points, mask, key, predicted, normals)


def _track(frames, masks, key, init, cfg: Config):
    t0 = 0
    if init is None:
        first, first_info = _fit_frame(frames[0], masks[0], jax.random.fold_in(key, 0), cfg)
        init, t0 = first, 1

    def body(state, xs):
        t, points, mask = xs
        state, info = _step_frame(state, points, mask, jax.random.fold_in(key, t), cfg=cfg)
        return state, (state, info)

    ts = jnp.arange(t0, frames.shape[0])
    _, (states, infos) = jax.lax.scan(body, init, (ts, frames[t0:], masks[t0:]))
    if t0 == 1:

        def stack(a, b):
            return jnp.concatenate([a[None], b], axis=0)

        states = jax.tree_util.tree_map(stack, first, states)
        infos = jax.tree_util.tree_map(stack, first_info, infos)
    return states, infos


QE_KEY = 1.0
"""The ``qe_max`` of the Config a compiled program is cached under (:func:`_jit_over_qe`)."""


@functools.lru_cache(maxsize=64)
def _keyed(cfg: Config) -> tuple[Config, dict]:
    """``cfg`` with ``qe_max = QE_KEY`` (the compiled program's cache key) and its traced scalars
    (:meth:`Config.qe_scalars`), made once per Config (a host loop calls ``step`` every frame)."""
    return cfg.replace(qe_max=QE_KEY), cfg.qe_scalars()


def _jit_over_qe(fn):
    """``fn(*args, cfg=cfg)`` compiled once per ``cfg`` *up to its ``qe_max``*: the program is
    cached under ``cfg`` with ``qe_max = QE_KEY`` and ``qe_max`` enters as a traced float32
    scalar, so a QE_max sweep (Figures 3.13-3.14, ``deformjax track --qe-max``) compiles each
    method once instead of once per QE_max. Inside the trace ``cfg.qe_max``, ``cfg.sigma_m`` and
    ``cfg.converge_m`` are traced (:meth:`Config.qe_scalars`: each rounded to float32 as the
    constant of a program compiled for that Config would be), so Eq. 3.1's stopping test, Eq.
    3.2's outlier kernel, the growth's excess QE and the update's convergence compute what they
    computed with QE_max compiled in."""

    def traced(*args, qe, cfg):
        return fn(*args, cfg=cfg.with_traced_qe_max(**qe))

    jitted = jax.jit(traced, static_argnames="cfg")

    def call(*args, cfg: Config):
        key, qe = _keyed(cfg)
        return jitted(*args, qe=qe, cfg=key)

    call.jitted = jitted  # its compiled programs (tests count them)
    return call


_fit_jit = _jit_over_qe(_fit_frame)
_step_jit = _jit_over_qe(_step_frame)
_track_jit = _jit_over_qe(_track)


# ----------------------------------------------------------------------------- eager checks


def _array(value, name):
    if not hasattr(value, "shape") or not hasattr(value, "dtype"):
        try:
            value = np.asarray(value)
        except Exception as exc:  # noqa: BLE001 - any conversion failure is the caller's input
            raise TypeError(f"{name} must be an array, got {type(value).__name__}") from exc
    return value


def _check_cfg(cfg):
    if not isinstance(cfg, Config):
        raise TypeError(
            f"cfg must be a deformjax.gng.Config (e.g. Config.thesis('bcgng')), "
            f"got {type(cfg).__name__}"
        )


def _check_key(key):
    if isinstance(key, (int, np.integer)):
        raise TypeError(
            f"key must be a jax.random key, e.g. jax.random.key({key}), got the int {key}"
        )
    key = _array(key, "key")
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.shape != ():
            raise ValueError(
                f"key must be a single jax.random key, got a key array of shape {key.shape}"
            )
    elif not (key.dtype == np.uint32 and key.shape == (2,)):
        raise TypeError(
            "key must be a jax.random key (jax.random.key(seed) or jax.random.PRNGKey(seed)), "
            f"got dtype {key.dtype} shape {key.shape}"
        )
    return key


def _check_points(points, mask, points_name, mask_name, lead=()):
    """Check ``points [*lead, N, D]`` (real) and ``mask [*lead, N]`` (bool); return f32 points."""
    points, mask = _array(points, points_name), _array(mask, mask_name)
    want = len(lead) + 2
    letters = "".join(f"{c}," for c in lead)
    if points.ndim != want:
        raise ValueError(
            f"{points_name} must have shape [{letters}N,D] (D=3 for clouds in m, D=2 for "
            f"pixels), got shape {tuple(points.shape)}"
        )
    if np.dtype(points.dtype).kind not in "fiu":
        raise TypeError(
            f"{points_name} must hold real numbers (float32 preferred), got dtype {points.dtype}"
        )
    if lead and points.shape[0] < 1:
        raise ValueError(f"{points_name} has no frames (T=0); pass at least one frame")
    if points.shape[-1] < 1:
        raise ValueError(f"{points_name} must have at least one coordinate (D >= 1), got D=0")
    if points.shape[-2] < 1:
        raise ValueError(f"{points_name} has no rows (N=0); pad to a fixed N and mask instead")
    if np.dtype(mask.dtype) != np.bool_:
        raise TypeError(
            f"{mask_name} must be a boolean array [{letters}N] (True = valid point), got dtype "
            f"{mask.dtype}; use mask.astype(bool)"
        )
    if tuple(mask.shape) != tuple(points.shape[:-1]):
        raise ValueError(
            f"{mask_name} must have shape {tuple(points.shape[:-1])} to match {points_name} "
            f"{tuple(points.shape)}, got {tuple(mask.shape)}"
        )
    return jnp.asarray(points, jnp.float32), jnp.asarray(mask)


def _count_valid(points, mask):
    if isinstance(points, jax.core.Tracer) or isinstance(mask, jax.core.Tracer):
        return None
    return int(jnp.sum(mask & jnp.all(jnp.isfinite(points), axis=-1)))


@functools.lru_cache(maxsize=64)
def _opt_structure(cfg, shape):
    positions = jax.ShapeDtypeStruct(shape, jnp.float32)
    return jax.tree_util.tree_structure(jax.eval_shape(cfg.optimizer_transform().init, positions))


def _check_state(state, cfg, dim, name="state"):
    if not isinstance(state, GNGState):
        raise TypeError(
            f"{name} must be a GNGState (from gng.fit or gng.step), got {type(state).__name__}"
        )
    shape = tuple(np.shape(state.positions))
    if shape != (cfg.capacity, dim):
        raise ValueError(
            f"{name}.positions has shape {shape}, but cfg.capacity={cfg.capacity} and the "
            f"points have D={dim}: expected {(cfg.capacity, dim)}"
        )
    m = cfg.capacity
    for field, want, kinds, what in (
        ("positions", (m, dim), "f", "float32"),
        ("errors", (m,), "f", "float32"),
        ("node_mask", (m,), "b", "bool"),
        ("adjacency", (m, m), "b", "bool"),
        ("ages", (m, m), "iu", "int32"),
    ):
        value = getattr(state, field)
        dtype = np.dtype(value.dtype) if hasattr(value, "dtype") else np.asarray(value).dtype
        if tuple(np.shape(value)) != want or dtype.kind not in kinds:
            raise ValueError(
                f"{name}.{field} must be {what} of shape {want} (cfg.capacity={m}, D={dim}), "
                f"got {dtype} of shape {tuple(np.shape(value))}; pass a state from gng.fit/step"
            )
    if not isinstance(state.node_mask, jax.core.Tracer) and not np.asarray(state.node_mask).any():
        raise ValueError(f"{name} has no active node; grow one first with gng.fit")
    if jax.tree_util.tree_structure(state.opt_state) != _opt_structure(cfg, shape):
        raise ValueError(
            f"{name}.opt_state does not match cfg's optimizer {cfg.optimizer!r}/"
            f"{cfg.schedule!r}; continue with the Config the state was made with"
        )


# ----------------------------------------------------------------------------- public API


def fit(points, mask, cfg: Config, key) -> tuple[GNGState, GNGInfo]:
    """Grow a graph on one frame from scratch (Alg. 1-3, or batched GROWING) -> ``(state, info)``.

    ``points [N, D]`` (m for clouds, px for silhouettes), ``mask [N]`` bool. For C-GNG/BC-GNG the
    method's ADAPTATION loop follows (Alg. 4/5, lines 6-8). Needs at least two valid points.
    """
    _check_cfg(cfg)
    points, mask = _check_points(points, mask, "points", "mask")
    key = _check_key(key)
    n = _count_valid(points, mask)
    if n is not None and n < 2:
        raise ValueError(
            f"fit needs at least two valid (finite, unmasked) points to start a graph; "
            f"got {n} in points/mask"
        )
    return _fit_jit(points, mask, key, cfg=cfg)


Predictor = Callable[[int, GNGState], "jax.Array | np.ndarray | Prediction | None"]
"""``predicted(t, state) -> [M, D] | Prediction | None``: where the nodes of ``state`` (the graph
after frame t - 1) have moved by frame t, optionally with the surface normals of the trusted
ones (:class:`~deformjax.gng.guided.Prediction`); ``None`` = no prediction for this frame (the
thesis' step)."""


EdgeFilter = Callable[[int, GNGState], "jax.Array | np.ndarray | None"]
"""``edge_filter(t, state) -> [M, M] bool | None``: which edges of ``state`` (the graph after
frame t's ADAPTATION) to keep; ``None`` = keep them all (the thesis)."""


def _drop_edges(state: GNGState, keep) -> GNGState:
    keep = keep & keep.T  # an edge goes when either end's row says so
    adjacency = state.adjacency & keep
    return state._replace(adjacency=adjacency, ages=jnp.where(adjacency, state.ages, 0))


_drop_edges_jit = jax.jit(_drop_edges)


def _check_keep(keep, cfg, name="keep"):
    keep = _array(keep, name)
    if tuple(keep.shape) != (cfg.capacity, cfg.capacity) or np.dtype(keep.dtype) != np.bool_:
        raise ValueError(
            f"{name} must be a bool array of shape {(cfg.capacity, cfg.capacity)} (one entry per "
            f"pair of node slots, cfg.capacity={cfg.capacity}), got {np.dtype(keep.dtype)} of "
            f"shape {tuple(keep.shape)}"
        )
    return jnp.asarray(keep)


def drop_edges(state: GNGState, keep, cfg: Config) -> GNGState:
    """``state`` without the edges where ``keep [M, M]`` (bool) is False; their ages reset to 0.

    Beyond the thesis, whose edges go only by age (Alg. 2 VII): e.g. the edges with a point (a
    quarter, half or three quarters along) off the object
    (:func:`deformjax.perception.segmentation.edges_on_mask`), which bridge the background around
    a pressing finger. ``keep`` is symmetrised (an edge goes when either
    ``keep[i, j]`` or ``keep[j, i]`` is False). Nodes, ids and positions are kept, a node left
    without edges included (its id is the region correspondence).
    """
    _check_cfg(cfg)
    _check_state(state, cfg, int(np.shape(state.positions)[-1]))
    return _drop_edges_jit(state, _check_keep(keep, cfg))


def _check_prediction(predicted, cfg, dim, name="predicted"):
    """``predicted`` (``[M, D]`` or a :class:`Prediction`) -> ``(positions, normals | None)``."""
    if isinstance(predicted, Prediction):
        positions = _check_predicted(predicted.positions, cfg, dim, f"{name}.positions")
        if predicted.normals is None:
            return positions, None
        normals = _check_predicted(predicted.normals, cfg, dim, f"{name}.normals", "row")
        return positions, normals
    return _check_predicted(predicted, cfg, dim, name), None


def _check_predicted(predicted, cfg, dim, name="predicted", what="position"):
    predicted = _array(predicted, name)
    if tuple(predicted.shape) != (cfg.capacity, dim):
        raise ValueError(
            f"{name} must hold one {what} per node slot, shape {(cfg.capacity, dim)} "
            f"(cfg.capacity={cfg.capacity}, D={dim}), got {tuple(predicted.shape)}"
        )
    if np.dtype(predicted.dtype).kind not in "fiu":
        raise TypeError(f"{name} must hold real numbers (float32), got dtype {predicted.dtype}")
    if cfg.method == "gng":
        raise ValueError(
            f"{name} is for the continual variants: method='gng' grows every frame from scratch, "
            f"so there are no nodes to move; use method='bcgng' or 'cgng', or pass {name}=None"
        )
    return jnp.asarray(predicted, jnp.float32)


def step(
    state: GNGState, points, mask, cfg: Config, key, predicted=None
) -> tuple[GNGState, GNGInfo]:
    """One continual frame from ``state`` (C-GNG Alg. 4 / BC-GNG Alg. 5; GNG refits) -> ``(state,
    info)``.

    ``predicted [M, D]`` (beyond the thesis; ``None`` is the thesis' step): the positions the
    active nodes are moved to before ADAPTATION, e.g. the previous nodes carried by the image
    motion (:mod:`deformjax.perception.flow`); ADAPTATION then corrects them onto the frame's
    points. Rows of free slots are ignored; a non-finite row leaves its node where it was. Edges,
    ages and node ids are kept. Not for ``method="gng"`` (no graph is carried over). A
    :class:`~deformjax.gng.guided.Prediction` ``(positions, normals)`` instead: a node with a
    finite normal keeps only the normal component of ADAPTATION's correction
    (:mod:`deformjax.gng.guided`), and ``info.qe`` is the QE of the graph returned.

    Node ids are kept (the region correspondence). An empty frame returns ``state`` unchanged with
    ``info.empty`` set (the prediction is not applied either).
    """
    _check_cfg(cfg)
    points, mask = _check_points(points, mask, "points", "mask")
    key = _check_key(key)
    _check_state(state, cfg, points.shape[-1])
    normals = None
    if predicted is not None:
        predicted, normals = _check_prediction(predicted, cfg, points.shape[-1])
    return _step_jit(state, points, mask, key, predicted, normals, cfg=cfg)


def track(
    frames,
    masks,
    cfg: Config,
    key,
    init: GNGState | None = None,
    predicted: Predictor | None = None,
    edge_filter: EdgeFilter | None = None,
    prune_carried: bool = False,
) -> tuple[GNGState, GNGInfo]:
    """Track a sequence ``frames [T, N, D]``, ``masks [T, N]`` as one jitted ``lax.scan``.

    Frame 1 is grown by ``fit`` unless ``init`` (a state to continue from) is given; every later
    frame is a ``step``. Returns states and infos whose fields gain a leading T.

    ``predicted`` (beyond the thesis; ``None`` is the thesis' tracking): a host-side callback
    ``predicted(t, state) -> [M, D] | Prediction | None`` called before each continual frame t
    with the graph after frame t - 1 (``init`` itself for t = 0 when ``init`` is given); its
    answer (``[M, D]`` or a :class:`~deformjax.gng.guided.Prediction`) is ``step``'s
    ``predicted``. The frames then run as a Python loop over the jitted ``step`` (the function
    the scan runs, compiled on its own) instead of one scan, because a prediction depends on
    where the previous frame left the nodes, and image motion comes from OpenCV on the host: a
    callback keeps ``deformjax.gng`` free of images, and samples the flow only at the M nodes
    instead of shipping a dense ``[T, H, W, 2]`` field (about 1 GB for 100 frames at 1288x964)
    into the scan. The per-frame cost is one dispatch and one device-to-host copy of the state.

    ``edge_filter`` (beyond the thesis; ``None`` keeps the thesis' edge rules): a host-side
    callback ``edge_filter(t, state) -> [M, M] bool | None`` called with the graph after frame
    t's ADAPTATION (frame 0's GROWING included); the edges it marks False are removed
    (:func:`drop_edges`) from the frame's returned state. The next frame starts from the graph
    before the removal (the thesis' edges: see the module docstring), or, with
    ``prune_carried=True``, from the returned one; so without ``prune_carried`` the last
    returned state, given as another track's ``init``, lacks the removed edges. It also runs the
    frames as the host loop.
    """
    _check_cfg(cfg)
    frames, masks = _check_points(frames, masks, "frames", "masks", lead=("T",))
    key = _check_key(key)
    if init is None:
        n = _count_valid(frames[0], masks[0])
        if n is not None and n < 2:
            raise ValueError(
                f"track needs at least two valid points in frames[0] to grow the first graph "
                f"(got {n}); drop the leading empty frames or pass init="
            )
    else:
        _check_state(init, cfg, frames.shape[-1], name="init")
    if edge_filter is not None and not callable(edge_filter):
        raise TypeError(
            "track's edge_filter must be a callable edge_filter(t, state) -> [M, M] bool or None "
            "(e.g. deformjax.perception.segmentation.MaskEdgeFilter), got "
            f"{type(edge_filter).__name__}"
        )
    if predicted is None and edge_filter is None:
        return _track_jit(frames, masks, key, init, cfg=cfg)
    if predicted is None:
        return _track_predicted(frames, masks, cfg, key, init, None, edge_filter, prune_carried)
    if not callable(predicted):
        raise TypeError(
            "track's predicted must be a callable predicted(t, state) -> [M, D] positions or None "
            f"(e.g. deformjax.perception.flow.FlowPredictor), got {type(predicted).__name__}"
        )
    if cfg.method == "gng":
        raise ValueError(
            "predicted is for the continual variants: method='gng' grows every frame from "
            "scratch, so there are no nodes to move; use method='bcgng' or 'cgng'"
        )
    return _track_predicted(frames, masks, cfg, key, init, predicted, edge_filter, prune_carried)


def _filtered(state, t, edge_filter, cfg):
    if edge_filter is None:
        return state
    keep = edge_filter(t, state)
    if keep is None:
        return state
    return _drop_edges_jit(state, _check_keep(keep, cfg, name=f"edge_filter(t={t}, state)"))


def _track_predicted(frames, masks, cfg, key, init, predicted, edge_filter=None, carried=False):
    dim = frames.shape[-1]
    states, infos = [], []
    state, t0 = init, 0
    if init is None:
        state, info = _fit_jit(frames[0], masks[0], jax.random.fold_in(key, 0), cfg=cfg)
        shown = _filtered(state, 0, edge_filter, cfg)
        state = shown if carried else state
        states.append(shown)
        infos.append(info)
        t0 = 1
    for t in range(t0, frames.shape[0]):
        guess = None if predicted is None else predicted(t, state)
        normals = None
        if guess is not None:
            guess, normals = _check_prediction(guess, cfg, dim, name=f"predicted(t={t}, state)")
        state, info = _step_jit(
            state, frames[t], masks[t], jax.random.fold_in(key, t), guess, normals, cfg=cfg
        )
        shown = _filtered(state, t, edge_filter, cfg)
        state = shown if carried else state
        states.append(shown)
        infos.append(info)

    def stack(*xs):
        return jnp.stack(xs)

    return jax.tree_util.tree_map(stack, *states), jax.tree_util.tree_map(stack, *infos)

"""The training objective (thesis Eq. 4.1) and its evaluation.

* :func:`loss_terms` -- the MSE of the predicted next-frame velocity of the labelled object nodes
  over a grouped :class:`~deformjax.dynamics.batches.Batch` (normalised and in the tracks'
  (units/s)^2), with the options beyond the thesis: Gaussian noise on the object nodes'
  velocity history (``velocity_noise_mps``, as learned particle simulators do), and a multi-step
  loss that unrolls the model over k consecutive frames, feeding back its predicted positions
  and velocities as a rollout does (contact nodes observed, object edges of the first frame,
  contact edges from the predicted positions).
* :func:`make_eval`, :func:`evaluate` -- the MSE of a whole split, in batches.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from deformjax.dynamics import graph as G
from deformjax.dynamics import models
from deformjax.dynamics.batches import Batch, gather
from deformjax.dynamics.data import Dataset


def _group_sse(
    model_cfg, params, norm, graphs: G.Graph, targets, tmask, *, with_velocities: bool = False
):
    """Sum of squared errors (normalised and units^2/s^2) and label count of one concatenated group
    (and, with ``with_velocities``, the predicted velocities [B, N, D] in units/s)."""
    g = G.concatenate_graphs(graphs)
    y = targets.reshape(-1, targets.shape[-1])
    m = tmask.reshape(-1).astype(jnp.float32)[:, None]
    pred = models.apply(model_cfg, params, G.normalise_graph(norm, g))
    err = (pred - G.normalise_targets(norm, y)) * m
    phys = err * G.target_scale(norm)
    sums = jnp.sum(err * err), jnp.sum(phys * phys), jnp.sum(m) * y.shape[-1]
    return (
        (*sums, G.denormalise_targets(norm, pred).reshape(targets.shape))
        if with_velocities
        else sums
    )


def _noisy(graphs: G.Graph, key, sigma: float, layout: G.GraphLayout):
    """Gaussian noise (std ``sigma`` units/s) on the object nodes' velocity history features."""
    sl = layout.velocities
    nodes = graphs.nodes
    N = nodes.shape[-2]
    is_obj = (jnp.arange(N) < layout.num_object)[:, None]
    noise = sigma * jax.random.normal(key, nodes[..., sl].shape, nodes.dtype) * is_obj
    return graphs._replace(nodes=nodes.at[..., sl].add(noise))


def _unrolled_graph(g0: G.Graph, gj: G.Graph, pos, hist, layout: G.GraphLayout) -> G.Graph:
    """The graph of frame j of a multi-step window, built as a rollout builds it
    (``rollouts._observe``, with the same :func:`graph.assemble_graph`): object rows from the
    model's own state (positions ``pos`` [B, N, D], velocity history ``hist`` [B, N, H+1, D])
    with the object edges and presence of the window's first (observed) frame, contact rows
    observed at frame j, and contact edges recomputed from those positions.

    g0, gj: raw graphs [B, N, ...] of frames 0 and j. The result has the object edge slots of g0
    (its contact edges masked off) followed by the C * M contact candidates."""
    M = layout.num_object
    is_obj = jnp.arange(gj.nodes.shape[-2]) < M
    x = jnp.where(is_obj[None, :, None], pos, gj.nodes[..., layout.position])
    h = jnp.where(
        is_obj[None, :, None, None], hist, gj.nodes[..., layout.velocities].reshape(hist.shape)
    )
    mask = jnp.where(is_obj[None], g0.node_mask, gj.node_mask)
    build = lambda x, h, m, s, r, e: G.assemble_graph(x, h, m, s, r, e, layout)
    return jax.vmap(build)(x, h, mask, g0.senders, g0.receivers, g0.edge_mask & (g0.senders < M))


def _unrolled_sse(model_cfg, params, norm, graphs: G.Graph, targets, tmask, layout, dt_s):
    """Multi-step loss of one group: graphs [B, k, N, ...] are k consecutive frames; the model's
    predicted object positions/velocities replace the observed ones from the second frame on."""
    k = graphs.nodes.shape[1]
    H, D = layout.history, layout.dim
    pos0 = graphs.nodes[:, 0, :, layout.position]
    hist0 = graphs.nodes[:, 0, :, layout.velocities].reshape(*pos0.shape[:2], H + 1, D)
    sse = sse_p = cnt = 0.0
    pos, hist = pos0, hist0
    g0 = jax.tree.map(lambda a: a[:, 0], graphs)
    for j in range(k):
        g = jax.tree.map(lambda a: a[:, j], graphs)
        if j > 0:
            g = _unrolled_graph(g0, g, pos, hist, layout)
        a, b, c, v = _group_sse(
            model_cfg, params, norm, g, targets[:, j], tmask[:, j], with_velocities=True
        )
        sse, sse_p, cnt = sse + a, sse_p + b, cnt + c
        if j + 1 < k:  # Eq. 4.2 on the prediction just scored (one forward pass per frame)
            pos = pos + dt_s * v
            hist = jnp.concatenate([v[:, :, None], hist[:, :, :-1]], axis=2)
    return sse, sse_p, cnt


def loss_terms(
    model_cfg,
    params,
    norm,
    batch: Batch,
    *,
    key=None,
    noise_mps: float = 0.0,
    layout: G.GraphLayout | None = None,
    multi_step: int = 1,
    dt_s: float = 1 / 30,
):
    """(normalised MSE, MSE in units^2/s^2, label count) over a grouped batch (Eq. 4.1).

    Groups are evaluated with ``vmap`` (one per device when sharded); each group is one
    concatenated graph. The MSE averages over all labelled object nodes and components of the
    whole batch, so it does not depend on how the batch is split over devices. ``layout`` (the
    dataset's) is needed for velocity noise and multi-step losses.
    """
    graphs = batch.graphs
    if (noise_mps > 0 or multi_step > 1) and layout is None:
        raise ValueError("loss_terms: velocity noise and multi-step losses need the layout")
    if noise_mps > 0:
        graphs = _noisy(graphs, key, noise_mps, layout)
    if multi_step > 1:
        fn = lambda g, y, m: _unrolled_sse(model_cfg, params, norm, g, y, m, layout, dt_s)
    else:
        fn = lambda g, y, m: _group_sse(model_cfg, params, norm, g, y, m)
    sse, sse_p, cnt = jax.vmap(fn)(graphs, batch.targets, batch.target_mask)
    n = jnp.maximum(jnp.sum(cnt), 1.0)
    return jnp.sum(sse) / n, jnp.sum(sse_p) / n, jnp.sum(cnt)


@functools.lru_cache(maxsize=16)
def make_eval(model_cfg: models.ModelConfig):
    """Jitted ``(params, norm, batch) -> (sse_normalised, sse_phys, count)`` for one grouped
    batch.
    """

    @jax.jit
    def ev(params, norm, batch: Batch):
        mse, mse_p, cnt = loss_terms(model_cfg, params, norm, batch)
        return mse * jnp.maximum(cnt, 1.0), mse_p * jnp.maximum(cnt, 1.0), cnt

    return ev


def evaluate(
    model_cfg, params, norm, ds: Dataset, split: str, batch_size: int = 64, _ev=None
) -> dict:
    """Velocity MSE of ``split`` (Eq. 4.1), normalised and in the dataset's (units/s)^2."""
    idx = ds.indices(split)
    if len(idx) == 0:
        return {"mse": float("nan"), "mse_phys": float("nan"), "count": 0}
    ev = _ev or make_eval(model_cfg)
    nb = math.ceil(len(idx) / batch_size)
    padded = np.full(nb * batch_size, -1, np.int64)
    padded[: len(idx)] = idx
    sse = sse_p = cnt = 0.0
    for b in range(nb):
        bt = gather(ds, padded[b * batch_size : (b + 1) * batch_size][None], 1)
        bt = jax.tree.map(lambda a: a[0], bt)
        a, p, c = ev(params, norm, bt)
        sse, sse_p, cnt = sse + float(a), sse_p + float(p), cnt + float(c)
    return {"mse": sse / max(cnt, 1), "mse_phys": sse_p / max(cnt, 1), "count": int(cnt)}

"""Experiment: where does flow-guided BC-GNG's drift from the material come from? (JSON)

One synthetic trajectory per object (the frames and perception of
``experiments/bench_correspondence.py``: HSV back-projection + depth crop, QE_max 5 mm, 128
slots), tracked with one ingredient of the flow-guided prediction swapped at a time, all against
the same frames and scored by the same drift from the material
(:func:`deformjax.evaluation.tracking.material_drift`, mean over frames 1..T-1, mm):

* ``frozen`` -- frame 0's graph held still (the baseline); ``bcgng`` -- the thesis' BC-GNG.
* ``oracle_3d`` -- each node moved by the true 3-D motion of its 8 nearest particles (the
  prediction path without images).
* ``flow`` -- ``FlowPredictor`` as the benchmark runs it: OpenCV flow, sensor depth.
* ``flow_full_correction`` -- the same, but the nodes whose flow was trusted keep all of
  ADAPTATION's correction (``trusted_correction="full"``; the default keeps none of it);
  ``flow_normal_correction`` -- its part along the surface normal (``"normal"``);
  ``flow_each_iteration`` -- the normal part taken of each BC-GNG iteration's update instead of
  the frame's whole correction (:func:`track_each_iteration`, kept here as a measurement).
* ``flow_chained`` -- the flow chained frame to frame, never measured against a keyframe, and
  the normal part of ADAPTATION kept (``keyframes=False, adaptation_kept="normal"``); one of
  the two at a time: ``flow_chained_none_kept`` (chained, none of ADAPTATION kept, the default)
  and ``flow_normal_kept`` (the keyframe, the normal part kept); ``flow_unreliable_kept``: the
  keyframe, ADAPTATION kept for the nodes whose own flow failed on the last frame.
* ``flow_true_depth`` -- OpenCV flow, the noise-free depth of the same frames.
* ``oracle_flow`` / ``oracle_flow_true_depth`` -- the projected ground-truth motion of the
  visible surface particles as the 2-D flow (nearest visible particle at every object pixel),
  lifted with the sensor's / the noise-free depth.
* ``flow_image_plane`` -- OpenCV flow, the node keeps its depth (motion in the image plane only).
* ``flow_levels5`` / ``flow_winsize21`` -- Farneback with 5 pyramid levels / a 21 px window.
* ``flow_grazing`` -- nodes whose surface is seen nearly edge-on (``grazing_cos=0.3``) move with
  their neighbours; ``flow_fingertips`` -- covered nodes near a fingertip in contact move with
  it (the simulator's fingertip marker centres, as the pipeline's marker detection gives them).
* ``flow_no_adaptation`` -- the flow prediction chained alone, no ADAPTATION.
* one departure of ``FlowPredictor`` undone at a time: ``flow_pixel_lift`` (the depth of the
  one nearest pixel at each end instead of the fitted surface), ``flow_unmasked_frames`` (the
  flow on the frames as they are, the finger's texture included), ``flow_all_adaptation_kept``
  (the adapted nodes carried on, all of ADAPTATION's correction kept) and ``flow_plain`` (all
  three at once: the plain "flow at the node's pixel, depth at the new pixel" prediction).

It also scores the OpenCV flow itself at the object's inner pixels against the projected
particle motion (``flow_error_px``: frames as they are, object-only average, object-only frames).
For each flow run it also reports the drift of the predicted positions (before that frame's
ADAPTATION) beside the drift after it, so what ADAPTATION adds or removes shows per frame; and a
planted tracker must score ~0: nodes glued to the particle nearest to them on frame 0 (the metric's
own floor), and nodes carried by their 8 nearest particles found again every frame (which
drifts by the neighbourhood's own slide).

    python experiments/flow_attribution.py --objects towel small_sponge   # ~3 min, 2 cores
    python experiments/flow_attribution.py --objects ball --only flow flow_plain
    python experiments/flow_attribution.py --objects ball large_sponge \
        --only flow flow_winsize21 flow_levels5 flow_grazing flow_fingertips

``flow``'s row carries ``attribution``: which nodes (unreliable on some frame, i.e. covered by
the finger, or always reliable) and which frames (the material still or moving) hold the drift;
every flow row carries ``step_errors`` (:func:`step_errors`): each frame's error split by frame
(a fingertip in contact or not), node (own flow trusted or not), direction (along or across the
material's surface normal) and ADAPTATION's share, and the per-frame prediction error; and
``adaptation_parts`` (:func:`adaptation_parts`): ADAPTATION's correction of the predicted nodes
split the same ways.

    python experiments/flow_attribution.py --objects ball large_sponge \
        --only flow flow_full_correction flow_normal_correction flow_each_iteration

    python experiments/flow_attribution.py --objects ball large_sponge small_sponge towel toy \
        --only flow flow_chained flow_normal_kept flow_chained_none_kept

The first run renders each object twice (with and without sensor noise, 2-3 min an object on
the 2-core machine) into ``--cache``; later runs read it (delete it after changing the
simulator or the segmentation).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from deformjax import gng
from deformjax.evaluation import tracking as S
from deformjax.perception import flow as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_correspondence as B  # noqa: E402

VISIBLE_DEPTH_M = 0.003  # a particle is visible where the noise-free depth is within 3 mm of it


def observe(obj: str, seed: int, frames: int, max_points: int, cache: str) -> dict:
    """Frames, perception and ground truth of one trajectory, from ``cache`` when made before:
    the benchmark's observation plus the noise-free depth and the true object mask."""
    from deformjax import sim

    path = Path(cache) / f"attribution_{obj}_{seed}_{frames}_{max_points}.npz" if cache else None
    if path is not None and path.is_file():
        with np.load(path) as d:
            obs = {k: d[k] for k in d.files}
        obs["depth_scale"] = float(obs["depth_scale"])
        return {**obs, **fingertips(obj, seed, frames, cache)}
    obs = B.observe_synthetic(obj, seed, frames, max_points)
    true_depth, true_mask = [], []
    for chunk in sim.stream(obj, seed=seed, frames=frames, chunk=min(40, frames), noise=False):
        true_depth.append(np.asarray(chunk.depth))
        true_mask.append(np.asarray(chunk.object_mask))
    obs = {k: np.asarray(v) for k, v in obs.items()}
    obs["true_depth"] = np.concatenate(true_depth)
    obs["true_mask"] = np.concatenate(true_mask)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **obs)
    return {**obs, **fingertips(obj, seed, frames, cache)}


def fingertips(obj: str, seed: int, frames: int, cache: str) -> dict:
    """The hand's fingertip marker centres ``[T, 3, 3]`` (camera frame, m) and contact flags
    ``[T, 3]`` of the same trajectory (physics only, no rendering; cached beside the frames)."""
    from deformjax import sim

    path = Path(cache) / f"attribution_fingertips_{obj}_{seed}_{frames}.npz" if cache else None
    if path is not None and path.is_file():
        with np.load(path) as d:
            return {k: d[k] for k in d.files}
    tips, contact = [], []
    for chunk in sim.stream(obj, seed=seed, frames=frames, chunk=min(40, frames), render=False):
        tips.append(np.asarray(chunk.fingertips)[..., :3])
        contact.append(np.asarray(chunk.contact, bool))
    out = {"fingertips": np.concatenate(tips), "contact": np.concatenate(contact)}
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **out)
    return out


def oracle_flow(obs) -> F.FlowSource:
    """The projected ground-truth motion as a :data:`~deformjax.perception.flow.FlowSource`: at
    every pixel of the true object mask, the image motion of the nearest visible particle."""
    K, scale = obs["intrinsics"], obs["depth_scale"]
    parts = obs["particles"]

    def field(t0, t1):
        mask, depth = obs["true_mask"][t0], obs["true_depth"][t0].astype(np.float64) * scale
        h, w = mask.shape
        uv0, uv1 = F.project(parts[t0], K), F.project(parts[t1], K)
        px = np.rint(np.nan_to_num(uv0, nan=-1)).astype(int)
        ok = (px[:, 0] >= 0) & (px[:, 1] >= 0) & (px[:, 0] < w) & (px[:, 1] < h)
        vis = np.zeros(len(px), bool)
        i, j = px[ok, 1], px[ok, 0]
        vis[ok] = mask[i, j] & (np.abs(depth[i, j] - parts[t0][ok, 2]) < VISIBLE_DEPTH_M)
        flow = np.zeros((h, w, 2), np.float32)
        rows, cols = np.nonzero(mask)
        if vis.any() and rows.size:
            _, near = cKDTree(uv0[vis]).query(np.column_stack([cols, rows]))
            flow[rows, cols] = (uv1[vis] - uv0[vis])[near]
        return F.FlowField((0, 0), flow), None

    return field


def oracle_3d(particles, k: int = 8):
    """``predicted(t, state)``: each node moved by the mean 3-D motion of its k nearest
    particles from frame t - 1 to frame t."""

    def predicted(t, state):
        x = np.asarray(state.positions, np.float64)
        _, near = cKDTree(particles[t - 1]).query(x, k=k)
        return (x + (particles[t][near] - particles[t - 1][near]).mean(axis=1)).astype(np.float32)

    return predicted


class ImagePlane(F.FlowPredictor):
    """The flow moves a node's pixel; the node keeps its depth (no lift)."""

    def __call__(self, t, state):
        if t < 1:
            return None
        x = np.asarray(state.positions, np.float64)
        nm, adj = np.asarray(state.node_mask, bool), np.asarray(state.adjacency, bool)
        uv = F.project(x, self.intrinsics)
        forward, backward = self._flows(t - 1, t, uv[nm])
        pred_uv, reliable = F.carry_pixels(uv, nm, adj, forward, backward, self.masks(t))
        k = self.intrinsics
        z = x[:, 2]
        out = np.stack(
            [(pred_uv[:, 0] - k[0, 2]) * z / k[0, 0], (pred_uv[:, 1] - k[1, 2]) * z / k[1, 1], z],
            axis=1,
        )
        self.reliable_fraction[t] = float(reliable.sum() / max(nm.sum(), 1))
        return np.where(nm[:, None], out, x).astype(np.float32)


class Recorder:
    """Wraps a predictor and keeps each frame's predicted positions (before ADAPTATION)."""

    def __init__(self, predictor):
        self.predictor, self.predicted = predictor, {}

    def __call__(self, t, state):
        out = self.predictor(t, state)
        if out is not None:
            self.predicted[t] = np.asarray(_positions(out), np.float64)
        return out


def _positions(prediction):
    """The predicted positions of a predictor's answer (``[M, D]`` or a ``gng.Prediction``)."""
    return prediction.positions if isinstance(prediction, gng.Prediction) else prediction


class _Track(NamedTuple):
    positions: np.ndarray  # [T, M, D]
    node_mask: np.ndarray  # [T, M]


class _Infos(NamedTuple):
    iterations: np.ndarray  # [T]


def _adapt_each_iteration(state, points, mask, cfg, normals, moved):
    """BC-GNG's ADAPTATION loop (Alg. 5 lines 6-8, ``deformjax.gng.batch.adapt_bcgng``) with
    each iteration's update of a node that has a normal projected on that normal."""
    from deformjax.gng.batch import adapt_bcgng
    from deformjax.gng.guided import keep_normal_correction

    def normal_part(before, after):
        kept = keep_normal_correction(after.positions, before.positions, normals, moved)
        return after._replace(positions=kept)

    state, _, it = adapt_bcgng(state, points, mask, cfg, after_update=normal_part)
    return state, it


@functools.partial(jax.jit, static_argnames="cfg")
def _step_each_iteration(state, points, mask, predicted, normals, cfg):
    from deformjax.gng.api import sanitize
    from deformjax.gng.state import reset_optimizer

    points, mask = sanitize(points, mask)
    moved = state.node_mask & jnp.all(jnp.isfinite(predicted), axis=-1)
    state = state._replace(positions=jnp.where(moved[:, None], predicted, state.positions))
    return _adapt_each_iteration(reset_optimizer(state, cfg), points, mask, cfg, normals, moved)


def track_each_iteration(frames, masks, cfg, key, predicted) -> tuple[_Track, _Infos]:
    """``gng.track`` (BC-GNG, frame 0 grown by ``gng.fit``) with ``predicted``'s normals applied
    to each ADAPTATION iteration's update rather than to the frame's whole correction."""
    state, info = gng.fit(frames[0], masks[0], cfg, jax.random.fold_in(key, 0))
    positions, node_mask, iterations = [state.positions], [state.node_mask], [info.iterations]
    for t in range(1, len(frames)):
        guess = predicted(t, state)
        normals = guess.normals if isinstance(guess, gng.Prediction) else None
        guess = jnp.asarray(_positions(guess), jnp.float32)
        normals = jnp.full_like(guess, jnp.nan) if normals is None else jnp.asarray(normals)
        state, it = _step_each_iteration(
            state, frames[t], masks[t], guess, normals.astype(jnp.float32), cfg=cfg
        )
        positions.append(state.positions)
        node_mask.append(state.node_mask)
        iterations.append(it)
    track = _Track(np.stack([np.asarray(p) for p in positions]), np.stack(node_mask))
    return track, _Infos(np.asarray(iterations))


def flow_errors(obs, erode_px: int = 2, every: int = 7) -> dict:
    """Error (px) of the OpenCV flow at the object's inner pixels (the segmentation eroded by
    ``erode_px``, on the true mask), against :func:`oracle_flow`, over all frame pairs: the
    flow on the frames as they are, with the object-only average of ``FlowPredictor``, and on
    the object-only frames (:func:`~deformjax.perception.flow.object_frame`)."""
    import cv2

    oracle = oracle_flow(obs)
    kernel = np.ones((2 * erode_px + 1,) * 2, np.uint8)
    errors = {"frames_as_they_are": [], "object_average": [], "object_frames": []}
    for t in range(len(obs["rgb"]) - 1):
        seg0, seg1 = obs["masks"][t], obs["masks"][t + 1]
        inner = (cv2.erode(seg0.astype(np.uint8), kernel) > 0) & obs["true_mask"][t]
        rows, cols = np.nonzero(inner)
        uv = np.column_stack([cols, rows])[::every].astype(np.float64)
        if len(uv) == 0:
            continue
        truth, _ = oracle(t, t + 1)[0].sample(uv)
        ys, xs = np.nonzero(seg0)
        box = F.box_around(np.column_stack([xs, ys]), seg0.shape, 24)
        raw = F.optical_flow(obs["rgb"][t], obs["rgb"][t + 1], box)
        masked = F.optical_flow(
            F.object_frame(obs["rgb"][t], seg0), F.object_frame(obs["rgb"][t + 1], seg1), box
        )
        for name, field in (
            ("frames_as_they_are", raw),
            ("object_average", F.object_flow(raw, seg0)),
            ("object_frames", masked),
        ):
            errors[name].append(np.linalg.norm(field.sample(uv)[0] - truth, axis=1))
    out = {}
    for name, e in errors.items():
        e = np.concatenate(e)
        out[name] = {
            "rms_px": float(np.sqrt(np.mean(e**2))),
            "median_px": float(np.median(e)),
            "p90_px": float(np.percentile(e, 90)),
        }
    return out


def _drift_mm(positions, node_mask, particles) -> tuple[float, np.ndarray]:
    d = S.material_drift(positions, node_mask, particles)
    return d.summary()["mean"] * 1e3, d


def attribution(drift, positions, node_mask, particles, reliable_nodes) -> dict:
    """Which nodes and frames carry a track's drift from the material.

    Nodes: those whose own flow was unreliable on some frame (``reliable_nodes``; in practice
    those the finger covers) against those always reliable -- their count, RMS drift over
    frames 1..T-1 and share of the summed squared drift. Frames: ``still`` (the frozen graph's
    drift below ``MATERIAL_STILL_MM``: the material under the nodes has not moved yet, or is
    back) against ``moving``, the mean drift of the track and of the frozen graph on each, and
    the ratio on the moving frames alone (a check of the target's definition, not the target).
    """
    anchors = S.material_anchors(positions, node_mask, particles)
    active = node_mask & node_mask[:1]
    dev = np.linalg.norm((positions - anchors) - (positions[:1] - anchors[:1]), axis=-1)
    sq = np.where(active, dev**2, 0.0)[1:]
    total = sq.sum()
    ever = np.zeros(node_mask.shape[1], bool)
    for flags in reliable_nodes.values():
        ever |= ~np.asarray(flags, bool)
    ever &= active[0]
    out = {}
    for label, sel in (("unreliable_some_frame", ever), ("always_reliable", active[0] & ~ever)):
        n = active[1:, sel].sum()
        out[f"nodes_{label}"] = {
            "count": int(sel.sum()),
            "rms_mm": float(np.sqrt(sq[:, sel].sum() / max(n, 1)) * 1e3),
            "share_of_squared_drift": float(sq[:, sel].sum() / total) if total > 0 else 0.0,
        }
    still = drift.frozen[1:] * 1e3 < B.MATERIAL_STILL_MM
    for label, sel in (("still", still), ("moving", ~still)):
        out[f"frames_{label}"] = {
            "count": int(sel.sum()),
            "drift_mean_mm": float(np.mean(drift.tracked[1:][sel]) * 1e3) if sel.any() else None,
            "frozen_mean_mm": float(np.mean(drift.frozen[1:][sel]) * 1e3) if sel.any() else None,
        }
    mov = out["frames_moving"]
    if mov["count"]:
        out["ratio_on_moving_frames"] = mov["drift_mean_mm"] / mov["frozen_mean_mm"]
    return out


def _material_normals(particles_t, anchors_t, k: int = 24) -> np.ndarray:
    """The material surface's normal at each anchor: the least-variance direction of the ``k``
    particles nearest to it."""
    _, near = cKDTree(particles_t).query(anchors_t, k=k)
    local = particles_t[near] - particles_t[near].mean(axis=1, keepdims=True)
    return np.linalg.svd(local, full_matrices=False)[2][:, -1]


def adaptation_parts(positions, predicted, node_mask, particles, reliable_nodes, contact) -> dict:
    """What each frame's ADAPTATION did to the predicted nodes, ``x_t - predicted_t``: split
    along and across the material's surface normal (as in :func:`step_errors`), by node (own
    flow trusted on frame t or not) and frame (a fingertip in contact on frame t - 1 or t, or
    none): the RMS over node-frames (mm) and the share of the summed squared correction. The
    tangential part moves a node along the surface, which only the flow has measured."""
    anchors = S.material_anchors(positions, node_mask, particles)
    idx = np.flatnonzero(node_mask[0])
    touching = np.asarray(contact, bool).any(axis=1)
    sums: dict[str, list[float]] = {}
    for t in range(1, len(positions)):
        corr = (positions[t] - predicted[t])[idx]
        ok = np.isfinite(corr).all(1) & node_mask[t, idx]
        normal = _material_normals(particles[t], anchors[t, idx[ok]])
        across = np.sum(corr[ok] * normal, axis=1)
        along = np.linalg.norm(corr[ok] - across[:, None] * normal, axis=1)
        rel = np.asarray(reliable_nodes.get(t, node_mask[t]), bool)[idx[ok]]
        frame = "contact" if touching[t] or touching[t - 1] else "still"
        for node, sel in (("trusted", rel), ("covered", ~rel)):
            for part, v in (("normal", across), ("tangential", along)):
                acc = sums.setdefault(f"{frame}/{node}/{part}", [0.0, 0])
                acc[0] += float(np.sum(v[sel] ** 2))
                acc[1] += int(sel.sum())
    total = sum(v[0] for v in sums.values())
    return {
        key: {
            "rms_mm": float(np.sqrt(v[0] / max(v[1], 1)) * 1e3),
            "share_of_squared_correction": v[0] / total if total > 0 else 0.0,
            "node_frames": v[1],
        }
        for key, v in sorted(sums.items())
    }


def step_errors(positions, predicted, node_mask, particles, reliable_nodes, contact) -> dict:
    """Where each frame's error enters the track: share of the summed squared per-frame error.

    The drift of node i changes from frame t - 1 to t by the prediction's error
    ``(predicted_t - x_{t-1}) - (anchor_t - anchor_{t-1})`` plus that frame's ADAPTATION
    ``x_t - predicted_t``. The prediction's part is split by frame (``contact``: a fingertip in
    contact on frame t - 1 or t; ``still``: none), by node (``reliable``: its own flow was
    trusted on frame t; ``unreliable``: it moved with its neighbours) and into the components
    along and across the material's surface normal (the least-variance direction of the 24
    particles nearest to the anchor). Also the RMS over nodes of each frame's prediction error,
    to tell a random walk (errors on still frames, accumulating) from errors at contact.
    """
    anchors = S.material_anchors(positions, node_mask, particles)
    idx = np.flatnonzero(node_mask[0])
    touching = np.asarray(contact, bool).any(axis=1)
    sums: dict[str, float] = {}
    per_frame = []
    for t in range(1, len(positions)):
        err = ((predicted[t] - positions[t - 1]) - (anchors[t] - anchors[t - 1]))[idx]
        adapt = (positions[t] - predicted[t])[idx]
        ok = np.isfinite(err).all(1) & node_mask[t, idx]
        normal = _material_normals(particles[t], anchors[t, idx[ok]])
        e = err[ok]
        across = np.sum(e * normal, axis=1)
        along = np.linalg.norm(e - across[:, None] * normal, axis=1)
        rel = np.asarray(reliable_nodes.get(t, node_mask[t]), bool)[idx[ok]]
        frame = "contact" if touching[t] or touching[t - 1] else "still"
        for node, sel in (("reliable", rel), ("unreliable", ~rel)):
            for part, v in (("normal", across), ("tangential", along)):
                key = f"{frame}/{node}/{part}"
                sums[key] = sums.get(key, 0.0) + float(np.sum(v[sel] ** 2))
        key = f"{frame}/adaptation"
        sums[key] = sums.get(key, 0.0) + float(np.nansum(adapt[ok] ** 2))
        per_frame.append(round(float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) * 1e3, 3))
    total = sum(sums.values())
    return {
        "share_of_squared_step_error": {k: v / total for k, v in sorted(sums.items())},
        "per_frame_prediction_error_mm": per_frame,
        "contact_frames": np.flatnonzero(touching).tolist(),
    }


def predictors(obs) -> dict:
    common = dict(masks=list(obs["masks"]), intrinsics=obs["intrinsics"])
    common["depth_scale"] = obs["depth_scale"]
    rgb, depth, true_depth = list(obs["rgb"]), list(obs["depth"]), list(obs["true_depth"])
    tips = list(np.where(obs["contact"][..., None], obs["fingertips"], np.nan))
    out = {
        "oracle_3d": lambda: oracle_3d(obs["particles"]),
        "flow": lambda: F.FlowPredictor(rgb, depths=depth, **common),
        # ADAPTATION's whole correction kept for the trusted nodes too (the thesis' update)
        "flow_full_correction": lambda: F.FlowPredictor(
            rgb, depths=depth, trusted_correction="full", **common
        ),
        # the normal part of ADAPTATION's correction of the trusted nodes kept: of the frame's
        # whole correction, or of each iteration's update
        "flow_normal_correction": lambda: F.FlowPredictor(
            rgb, depths=depth, trusted_correction="normal", **common
        ),
        "flow_each_iteration": lambda: F.FlowPredictor(
            rgb, depths=depth, trusted_correction="normal", **common
        ),
        "flow_true_depth": lambda: F.FlowPredictor(rgb, depths=true_depth, **common),
        "oracle_flow": lambda: F.FlowPredictor(flow=oracle_flow(obs), depths=depth, **common),
        "oracle_flow_true_depth": lambda: F.FlowPredictor(
            flow=oracle_flow(obs), depths=true_depth, **common
        ),
        "flow_image_plane": lambda: ImagePlane(rgb, depths=depth, **common),
        "flow_pixel_lift": lambda: F.FlowPredictor(rgb, depths=depth, lift="pixel", **common),
        "flow_unmasked_frames": lambda: F.FlowPredictor(
            rgb, depths=depth, masked_frames=False, **common
        ),
        "flow_all_adaptation_kept": lambda: F.FlowPredictor(
            rgb, depths=depth, adaptation_kept="all", **common
        ),
        # the keyframe and what the prediction keeps of ADAPTATION, one at a time and together
        # ("flow_chained" is the prediction without either: chained, the normal part kept)
        "flow_chained": lambda: F.FlowPredictor(
            rgb, depths=depth, keyframes=False, adaptation_kept="normal", **common
        ),
        "flow_chained_none_kept": lambda: F.FlowPredictor(
            rgb, depths=depth, keyframes=False, **common
        ),
        "flow_normal_kept": lambda: F.FlowPredictor(
            rgb, depths=depth, adaptation_kept="normal", **common
        ),
        # ADAPTATION kept for the nodes whose own flow failed on the last frame only
        "flow_unreliable_kept": lambda: F.FlowPredictor(
            rgb, depths=depth, adaptation_kept="unreliable", **common
        ),
        # Farneback's pyramid and window
        "flow_levels5": lambda: F.FlowPredictor(rgb, depths=depth, levels=5, **common),
        "flow_winsize21": lambda: F.FlowPredictor(rgb, depths=depth, winsize=21, **common),
        # nodes seen edge-on (near the silhouette) move with their neighbours
        "flow_grazing": lambda: F.FlowPredictor(rgb, depths=depth, grazing_cos=0.3, **common),
        # covered nodes near a fingertip in contact move with the fingertip
        "flow_fingertips": lambda: F.FlowPredictor(rgb, depths=depth, fingertips=tips, **common),
        # every departure undone: the flow on the frames as they are, single-pixel depth, the
        # adapted nodes carried on (the plain carry)
        "flow_plain": lambda: F.FlowPredictor(
            rgb, depths=depth, masked_frames=False, lift="pixel", adaptation_kept="all", **common
        ),
    }
    return out


def run(obj: str, args) -> dict:
    obs = observe(obj, args.seed, args.frames, args.max_points, args.cache)
    overrides = dict(qe_max=args.qe_max_m, capacity=args.capacity)
    if obj == "towel":
        overrides["sigma"] = 0.6
    cfg = gng.Config.thesis("bcgng", **overrides)
    key = jax.random.key(args.seed)
    parts = obs["particles"]
    states, _ = gng.track(obs["points"], obs["points_mask"], cfg, key)
    pos, nm = np.asarray(states.positions), np.asarray(states.node_mask)
    rows = {}
    mean, drift = _drift_mm(pos, nm, parts)
    rows["frozen"] = {"drift_mean_mm": drift.summary()["frozen_mean"] * 1e3}
    rows["bcgng"] = {"drift_mean_mm": mean}
    start = jax.tree_util.tree_map(lambda a: a[0], states)
    # a planted tracker that follows the material by another rule than the metric's anchors
    # (its 8 nearest particles found again every frame): the metric's floor, should be ~0
    carrier, state, carried = oracle_3d(parts), start, [pos[0]]
    for t in range(1, len(parts)):
        state = state._replace(positions=carrier(t, state))
        carried.append(np.asarray(state.positions))
    still = nm[:1].repeat(len(nm), 0)
    rows["planted_chained_neighbours"] = {
        "drift_mean_mm": _drift_mm(np.stack(carried), still, parts)[0]
    }
    # the metric's floor: every node glued to the particle nearest to it on frame 0
    _, glue = cKDTree(parts[0]).query(pos[0])
    glued = pos[:1] + (parts[:, glue] - parts[:1, glue])
    rows["planted_glued_to_a_particle"] = {"drift_mean_mm": _drift_mm(glued, still, parts)[0]}
    for name, make in predictors(obs).items():
        if args.only is not None and name not in args.only:
            continue
        t0 = time.perf_counter()
        rec = Recorder(make())
        tracker = track_each_iteration if name == "flow_each_iteration" else gng.track
        st, inf = tracker(obs["points"], obs["points_mask"], cfg, key, predicted=rec)
        p, m = np.asarray(st.positions), np.asarray(st.node_mask)
        mean, d = _drift_mm(p, m, parts)
        pred = p.copy()
        for t, x in rec.predicted.items():
            pred[t] = x
        # drift of the prediction at frame t, measured against frame 0 like the track itself
        pred_mean, dp = _drift_mm(pred, m, parts)
        rows[name] = {
            "drift_mean_mm": mean,
            "drift_predicted_mean_mm": pred_mean,
            "drift_end_mm": float(d.tracked[-1] * 1e3),
            "iterations_mean": float(np.asarray(inf.iterations)[1:].mean()),
            "seconds": time.perf_counter() - t0,
        }
        predictor = rec.predictor
        if hasattr(predictor, "reliable_fraction") and predictor.reliable_fraction:
            rows[name]["reliable"] = float(np.mean(list(predictor.reliable_fraction.values())))
        # ADAPTATION's own share: per frame, drift after adaptation beside after prediction
        rows[name]["per_frame_predicted_mm"] = [round(float(v) * 1e3, 3) for v in dp.tracked]
        rows[name]["per_frame_adapted_mm"] = [round(float(v) * 1e3, 3) for v in d.tracked]
        if hasattr(predictor, "reliable_nodes"):
            rows[name]["step_errors"] = step_errors(
                p, pred, m, parts, predictor.reliable_nodes, obs["contact"]
            )
            rows[name]["adaptation_parts"] = adaptation_parts(
                p, pred, m, parts, predictor.reliable_nodes, obs["contact"]
            )
        if name == "flow":
            rows[name]["attribution"] = attribution(d, p, m, parts, predictor.reliable_nodes)
            # the flow alone: frame 0's nodes carried by the prediction, no ADAPTATION
            carrier, state = make(), start
            carried = [np.asarray(start.positions)]
            for t in range(1, len(obs["points"])):
                state = state._replace(positions=_positions(carrier(t, state)))
                carried.append(np.asarray(state.positions))
            carried = np.stack(carried)
            rows["flow_no_adaptation"] = {"drift_mean_mm": _drift_mm(carried, still, parts)[0]}
    return {"frames": int(len(parts)), "methods": rows, "flow_error_px": flow_errors(obs)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--objects", nargs="*", default=["towel", "small_sponge"], choices=B.OBJECTS)
    p.add_argument(
        "--only", nargs="*", default=None, help="run only these flow variants (none: baselines)"
    )
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--qe-max-m", type=float, default=0.005)
    p.add_argument("--capacity", type=int, default=128)
    p.add_argument("--max-points", type=int, default=2000)
    p.add_argument("--cache", default="runs/flow_attribution/cache", help="'' for none")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    out = {"experiment": "flow_attribution", "objects": {}}
    for obj in args.objects:
        out["objects"][obj] = run(obj, args)
    out["seconds"] = time.perf_counter() - t0
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The whole pipeline: synthetic trajectories -> perception -> GNG tracks -> graph datasets ->
IN/PropNet -> rollouts -> figures, ``metrics.json`` and ``report.md``.

How the file is organised:

* :class:`Context` -- the preset, the output folder and the stage
  :class:`~deformjax.pipeline.stages.Runner`.
* Stage units (each cached under ``OUT/stages/<name>/<key>/``, see
  :mod:`deformjax.pipeline.stages`): :func:`observe` (simulate one trajectory and stream its frames
  through perception: point clouds, fingertip poses, ground truth; no frame is stored),
  :func:`track` (one GNG variant on one trajectory, timed per frame; ``bcgng_flow`` moves the
  nodes by the rendered frames' optical flow first), :func:`dataset`,
  :func:`train`, :func:`rollout`.
* Experiments, one per thesis figure group, each writing PNG + JSON under ``OUT/figures/`` and
  returning its slice of the metrics: :func:`exp_sequences` (3.10-3.12, 4.6), :func:`exp_runtime`
  (3.13-3.14), :func:`exp_displacement` (3.15 and smoothness), :func:`exp_correspondence`
  (3.16-3.18 and the region-correspondence error), :func:`exp_training` (4.7-4.8),
  :func:`exp_rollout` (4.9). ``experiments/fig_*.py`` run one each.
* :func:`reproduce` -- all experiments, then ``metrics.json`` and ``report.md``.

A stage whose module (``deformjax.sim``, ``perception``, ``gng``, ``dynamics``) is missing or
broken raises :class:`~deformjax.pipeline.stages.StageError` naming the stage and the module;
:func:`reproduce` records it under ``failures``, finishes the experiments that do not need it,
writes the report (which lists the failure) and returns a non-zero status.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from deformjax.pipeline import figures, report
from deformjax.pipeline import metrics as M
from deformjax.pipeline.presets import Preset, base_method, flow_methods, get_preset
from deformjax.pipeline.stages import (
    Runner,
    StageError,
    StageResult,
    code_hash,
    load_npz,
    save_npz_atomic,
    write_json_atomic,
)

OBSERVE_VERSION = 1
TRACK_VERSION = 1
DATASET_VERSION = 2  # 2: velocities per run of presence of a slot (graph._object_velocities)
TRAIN_VERSION = 1
ROLLOUT_VERSION = 2
LOCAL_NODES = 6  # Figures 3.16-3.18 show nodes 1-6


def _tqdm(iterable, ctx: Context, **kw):
    if not ctx.progress:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, **kw)


def require(module: str, stage: str, part: str):
    """Import ``module`` for ``stage`` or raise a StageError that says which module is missing."""
    try:
        return importlib.import_module(module)
    except Exception as err:  # ImportError, or an error inside a half-written module
        raise StageError(
            f"stage '{stage}' needs {module} ({part}), which cannot be imported: "
            f"{type(err).__name__}: {err}"
        ) from err


@dataclasses.dataclass
class Context:
    """One run: preset, output folder (``OUT``), stage runner over ``OUT/stages``."""

    preset: Preset
    out: Path
    runner: Runner
    progress: bool = True
    log: Callable[[str], None] = print

    @classmethod
    def create(
        cls,
        preset: Preset,
        out: str | os.PathLike,
        force=(),
        progress: bool = True,
        log: Callable[[str], None] = print,
    ) -> Context:
        out = Path(out)
        (out / "figures").mkdir(parents=True, exist_ok=True)
        return cls(preset, out, Runner(out / "stages", force=force, log=log), progress, log)

    def figure(self, name: str) -> Path:
        return self.out / "figures" / f"{name}.png"

    def write_json(self, name: str, obj: Any) -> Path:
        path = self.out / "figures" / f"{name}.json"
        write_json_atomic(path, obj)
        return path


# ================================================================================================
# Stage: observe (simulate + perception)

_OBS_KEYS = (
    "points",
    "points_mask",
    "particles",
    "fingertips",
    "fingertips_gt",
    "fingertip_valid",
    "contact",
    "dt",
    "iou",
    "intrinsics",
    "depth_scale",
)


def _validate_observation(path: Path) -> None:
    d = load_npz(path / "observation.npz", _OBS_KEYS)
    T = d["points"].shape[0]
    if d["points"].ndim != 3 or d["points"].shape[2] != 3:
        raise ValueError(f"points has shape {d['points'].shape}, expected [T,N,3]")
    for k, shape in (
        ("points_mask", d["points"].shape[:2]),
        ("fingertips", (T, 3, 7)),
        ("fingertip_valid", (T, 3)),
    ):
        if d[k].shape != shape:
            raise ValueError(f"{k} has shape {d[k].shape}, expected {shape}")
    if d["particles"].shape[0] != T or not np.isfinite(d["particles"]).all():
        raise ValueError("particles are not [T,P,3] finite")
    if (
        not np.isfinite(d["points"][d["points_mask"]]).all()
        or not np.isfinite(d["fingertips"]).all()
    ):
        raise ValueError("non-finite points or fingertip poses")


def _segmenter(rgb0, depth0, gt_mask0, depth_scale, K, meta):
    """Section 3.2.2's segmentation set-up for a synthetic trajectory, as a user would make it:
    an ROI inside the object on the first frame (the central half of the ground-truth mask's
    bounding box) and the depth crop from the simulator's suggested range, else from the first
    frame (``perception.sequence.make_segmenter``, the same set-up ``deformjax track`` uses)."""
    sequence = require("deformjax.perception.sequence", "observe", "perception")
    ys, xs = np.nonzero(gt_mask0)
    if xs.size < 50:
        raise StageError(
            "stage 'observe': the object is not visible in frame 0 of the synthetic trajectory "
            f"({xs.size} mask pixels); the simulator's camera set-up looks wrong"
        )
    x0, x1, y0, y1 = xs.min(), xs.max(), ys.min(), ys.max()
    roi = (
        int(x0 + (x1 - x0) // 4),
        int(y0 + (y1 - y0) // 4),
        max(4, int(x1 - x0) // 2),
        max(4, int(y1 - y0) // 2),
    )
    meta = {k: v for k, v in meta.items() if k in ("depth_range_m", "depth_range", "box_m")}
    seg = sequence.make_segmenter(
        rgb0, depth0, roi=roi, depth_scale=depth_scale, intrinsics=K, meta=meta
    )
    return seg, roi, seg.depth_range


def _traj_meta(traj) -> dict:
    meta = {}
    for name in ("meta", "scene"):
        v = getattr(traj, name, None)
        if isinstance(v, dict):
            meta.update(v)
    for key in ("depth_range_m", "box_m", "object_name", "object_color"):
        if getattr(traj, key, None) is not None:
            meta[key] = getattr(traj, key)
    return meta


def observe(ctx: Context, obj: str, seed: int) -> StageResult:
    """Simulate trajectory ``seed`` of ``obj`` and stream it through perception (never storing a
    frame): per-frame padded object cloud, fingertip poses (ArUco + PnP, gaps filled), and the
    ground truth (particles, fingertip poses, contacts). ``observation.npz`` holds them."""
    p = ctx.preset
    settings = {
        "version": OBSERVE_VERSION,
        "object": obj,
        "seed": seed,
        "frames": p.frames,
        "chunk": min(p.chunk, p.frames),  # frames are simulated and rendered chunk by chunk
        "max_points": p.max_points,
        "fingertips": p.fingertips,
        "code": code_hash("deformjax.sim", "deformjax.perception", observe, _segmenter, _traj_meta),
    }

    def build(out: Path):
        sim = require("deformjax.sim", "observe", "the synthetic world")
        perception = require("deformjax.perception", "observe", "perception")
        t_sim = t_per = 0.0
        points, pmask, particles, tips_gt, contact, ious, tips, seen = (
            [],
            [],
            [],
            [],
            [],
            [],
            [],
            [],
        )
        seg = None
        detector = perception.MarkerConfig().detector()
        t0 = time.perf_counter()
        chunks = sim.stream(
            obj, seed=seed, frames=p.frames, chunk=min(p.chunk, p.frames), render=True
        )
        for chunk in _tqdm(
            chunks,
            ctx,
            desc=f"observe {obj}/{seed:03d}",
            unit="chunk",
            total=-(-p.frames // min(p.chunk, p.frames)),
            leave=False,
        ):
            t1 = time.perf_counter()
            t_sim += t1 - t0
            rgb, depth = np.asarray(chunk.rgb), np.asarray(chunk.depth)
            gt_mask = np.asarray(chunk.object_mask, bool)
            K, scale = np.asarray(chunk.intrinsics, np.float64), float(chunk.depth_scale)
            if seg is None:
                seg, roi, depth_range = _segmenter(
                    rgb[0], depth[0], gt_mask[0], scale, K, _traj_meta(chunk)
                )
            for t in range(rgb.shape[0]):
                mask = seg(rgb[t], depth[t])
                pts, ok = perception.point_cloud(depth[t], mask, K, scale, max_points=p.max_points)
                points.append(pts)
                pmask.append(ok)
                ious.append(perception.iou(mask, gt_mask[t]))
                pose, s = perception.detect_fingertips(
                    rgb[t], depth[t], K, scale, detector=detector
                )
                tips.append(pose)
                seen.append(s)
            particles.append(np.asarray(chunk.particles, np.float32))
            tips_gt.append(np.asarray(chunk.fingertips, np.float32))
            contact.append(np.asarray(chunk.contact, bool))
            dt = float(chunk.dt)
            t0 = time.perf_counter()
            t_per += t0 - t1
        tips_gt = np.concatenate(tips_gt)
        seen = np.stack(seen)
        raw = np.stack(tips)
        filled = perception.fill_gaps(raw, seen, on_missing="zeros")
        never = ~seen.any(axis=0)
        if p.fingertips == "ground_truth":
            tips_used = tips_gt
        else:
            # a finger whose marker is never seen in this trajectory falls back to the ground truth
            tips_used = np.where(never[None, :, None], tips_gt, filled).astype(np.float32)
        err = np.linalg.norm(filled[..., :3] - tips_gt[..., :3], axis=-1)
        save_npz_atomic(
            out / "observation.npz",
            points=np.stack(points),
            points_mask=np.stack(pmask),
            particles=np.concatenate(particles),
            fingertips=tips_used,
            fingertips_gt=tips_gt,
            fingertip_valid=seen,
            contact=np.concatenate(contact),
            dt=np.float64(dt),
            iou=np.asarray(ious, np.float32),
            intrinsics=K,
            depth_scale=np.float64(scale),
        )
        T = len(points)
        return {
            "frames": T,
            "sim_seconds": t_sim,
            "perception_seconds": t_per,
            "perception_ms_per_frame": 1e3 * t_per / T,
            "sim_ms_per_frame": 1e3 * t_sim / T,
            "iou_mean": float(np.mean(ious)),
            "points_mean": float(np.stack(pmask).sum(1).mean()),
            "fingertip_seen_fraction": float(seen.mean()),
            "fingertip_error_mm_median": float(np.median(err[seen]) * 1e3) if seen.any() else None,
            "fingers_never_seen": [int(f) for f in np.flatnonzero(never)],
            "roi": list(roi),
            "depth_range_m": list(depth_range),
        }

    return ctx.runner.run(
        f"observe/{obj}/{seed:03d}", settings, build, validate=_validate_observation
    )


def load_observation(result: StageResult) -> dict[str, np.ndarray]:
    return load_npz(result.file("observation.npz"), _OBS_KEYS)


# ================================================================================================
# Stage: track (one GNG variant on one trajectory)


def gng_config(ctx: Context, obj: str, method: str, qe_max: float):
    gng = require("deformjax.gng", "track", "the GNG family")
    method, _ = base_method(method)
    overrides = dict(ctx.preset.gng_overrides)
    overrides.update(capacity=ctx.preset.capacity, qe_max=qe_max)
    overrides.setdefault("object_name", obj)  # per-object thesis settings (the towel's sigma)
    return gng.Config.thesis(method, **overrides)


def _validate_tracks(path: Path) -> None:
    from deformjax.tracks import load_tracks

    tr = load_tracks(path / "tracks.npz")
    if "seconds_per_frame" not in tr.extra or tr.extra["seconds_per_frame"].shape != (
        tr.num_frames,
    ):
        raise ValueError("tracks.npz lacks the per-frame runtime")
    if not np.isfinite(tr.positions[tr.node_mask]).all():
        raise ValueError("tracks.npz holds non-finite node positions")


def track(
    ctx: Context, obs: StageResult, obj: str, seed: int, method: str, qe_max: float
) -> StageResult:
    """Track one observed trajectory with ``method`` at ``qe_max``: ``gng.fit`` on frame 1, then
    ``gng.step`` per frame (the streaming form), each timed after a warm-up call so compilation is
    not counted (the thesis' runtime is per-frame compute). Writes ``tracks.npz``
    (:mod:`deformjax.tracks`) with ``extra.seconds_per_frame``.

    A flow-guided ``method`` (``bcgng_flow``) moves the nodes by the optical flow between the
    rendered frames before each step (:class:`~deformjax.perception.flow.FlowPredictor`, in 3-D
    with the depth frames); the observation keeps no frame, so they are rendered again
    (:class:`_RenderedFrames`, same seed, same frames). A frame's time then counts the flow too,
    not the rendering."""
    cfg = gng_config(ctx, obj, method, qe_max)
    _, flow = base_method(method)
    settings = {
        "version": TRACK_VERSION,
        "config": dataclasses.asdict(cfg),
        "seed": seed,
        "preset_seed": ctx.preset.seed,  # the GNG's random key is made from both seeds
        "code": code_hash(
            "deformjax.gng", "deformjax.tracks", "deformjax.pipeline.metrics", track, gng_config
        ),
    }
    if flow:
        settings["motion"] = "flow"
        settings["flow_code"] = code_hash(
            "deformjax.perception.flow", "deformjax.sim", _RenderedFrames, _segmenter, _traj_meta
        )

    def build(out: Path):
        import jax

        gng = require("deformjax.gng", "track", "the GNG family")
        from deformjax.tracks import Tracks, save_tracks

        d = load_observation(obs)
        frames, masks = d["points"], d["points_mask"]
        T = frames.shape[0]
        key = jax.random.PRNGKey(ctx.preset.seed * 7919 + seed)
        keys = jax.random.split(key, T)
        predictor = rendered = None
        if flow:
            flow_mod = require("deformjax.perception.flow", "track", "flow-guided tracking")
            rendered = _RenderedFrames(ctx, obj, seed)
            predictor = flow_mod.FlowPredictor(
                rendered.rgb,
                masks=rendered.mask,
                depths=rendered.depth,
                intrinsics=d["intrinsics"],
                depth_scale=float(d["depth_scale"]),
            )
        # warm-up: compile fit and step on this trajectory's shapes (results discarded)
        st, _ = gng.fit(frames[0], masks[0], cfg, keys[0])
        warm = st.positions if flow else None
        jax.block_until_ready(
            gng.step(st, frames[min(1, T - 1)], masks[min(1, T - 1)], cfg, keys[0], warm)
        )
        seconds = np.zeros(T)
        pos, nmask, adj, qe, iters = [], [], [], [], []
        state = None
        for t in _tqdm(
            range(T),
            ctx,
            desc=f"{method} {obj}/{seed:03d} qe={qe_max:g}",
            unit="frame",
            leave=False,
        ):
            if rendered is not None:
                rendered.advance(t)  # render before the clock starts: rendering is not tracking
            t0 = time.perf_counter()
            if t == 0:
                state, info = gng.fit(frames[0], masks[0], cfg, keys[0])
            else:
                guess = predictor(t, state) if predictor is not None else None
                state, info = gng.step(state, frames[t], masks[t], cfg, keys[t], guess)
            jax.block_until_ready((state.positions, info.qe))
            seconds[t] = time.perf_counter() - t0
            pos.append(np.asarray(state.positions))
            nmask.append(np.asarray(state.node_mask))
            adj.append(np.asarray(state.adjacency))
            qe.append(float(info.qe))
            iters.append(int(info.iterations))
        tracks = Tracks(
            positions=np.stack(pos),
            node_mask=np.stack(nmask),
            adjacency=np.stack(adj),
            qe=np.asarray(qe),
            iterations=np.asarray(iters),
            fingertips=d["fingertips"],
            fingertip_valid=d["fingertip_valid"],
            dt=float(d["dt"]),
            method=method,
            extra={"seconds_per_frame": seconds},
        )
        save_tracks(out / "tracks.npz", tracks)
        stats = M.runtime_stats(seconds)
        stats.update(
            nodes_mean=float(tracks.node_mask.sum(1).mean()),
            qe_mean_m=float(np.nanmean(tracks.qe)),
            iterations_mean=float(tracks.iterations[1:].mean())
            if T > 1
            else float(tracks.iterations[0]),
        )
        return stats

    return ctx.runner.run(
        f"track/{obj}/{seed:03d}/{method}-qe{qe_max:g}",
        settings,
        build,
        inputs=[obs],
        validate=_validate_tracks,
    )


class _RenderedFrames:
    """The colour, depth and segmentation mask of frame t of a synthetic trajectory, rendered
    again in order (``advance(t)``; the frames t - 1 and t stay available), for the flow."""

    def __init__(self, ctx: Context, obj: str, seed: int):
        sim = require("deformjax.sim", "track", "the synthetic world")
        p = ctx.preset
        self._chunks = sim.stream(
            obj, seed=seed, frames=p.frames, chunk=min(p.chunk, p.frames), render=True
        )
        self._frames: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._next = 0
        self._seg = None

    def advance(self, t: int) -> None:
        while self._next <= t:
            chunk = next(self._chunks)
            rgb, depth = np.asarray(chunk.rgb), np.asarray(chunk.depth)
            if self._seg is None:  # the observe stage's segmenter, built the same way
                K, scale = np.asarray(chunk.intrinsics, np.float64), float(chunk.depth_scale)
                gt0 = np.asarray(chunk.object_mask[0], bool)
                self._seg = _segmenter(rgb[0], depth[0], gt0, scale, K, _traj_meta(chunk))[0]
            for i in range(rgb.shape[0]):
                mask = self._seg(rgb[i], depth[i])
                self._frames[self._next] = (rgb[i], depth[i], mask)
                self._next += 1
        for old in [k for k in self._frames if k < t - 1]:
            del self._frames[old]

    def _get(self, t: int, i: int) -> np.ndarray:
        self.advance(t)
        return self._frames[t][i]

    def rgb(self, t: int) -> np.ndarray:
        return self._get(t, 0)

    def depth(self, t: int) -> np.ndarray:
        return self._get(t, 1)

    def mask(self, t: int) -> np.ndarray:
        return self._get(t, 2)


def load_track(result: StageResult):
    from deformjax.tracks import load_tracks

    return load_tracks(result.file("tracks.npz"))


# ================================================================================================
# Stage: dataset (graph samples of one object's tracks)


def dataset(ctx: Context, obj: str) -> StageResult:
    """The graph dataset of Section 4.3 for ``obj``: the ``dynamics_method`` tracks at QE_max of
    every trajectory, split by trajectory (train, validation, test) in seed order as the preset
    says. Writes ``dataset.npz`` (``deformjax.dynamics.data.save_dataset``)."""
    p = ctx.preset
    tracks = [
        track(ctx, observe(ctx, obj, s), obj, s, p.dynamics_method, p.qe_max)
        for s in _tqdm(p.seeds, ctx, desc=f"track {obj} ({p.dynamics_method})", unit="trajectory")
    ]
    a, b, _ = p.split
    n = len(tracks)
    split = {"train": list(range(a)), "val": list(range(a, a + b)), "test": list(range(a + b, n))}
    settings = {
        "version": DATASET_VERSION,
        "object": obj,
        "split": split,
        "seed": p.seed,  # build_dataset's seed (draws the split when none is given)
        "code": code_hash("deformjax.dynamics.data", dataset),
    }

    def build(out: Path):
        data = require("deformjax.dynamics.data", "dataset", "dynamics")
        ds = data.build_dataset(
            [r.file("tracks.npz") for r in tracks],
            seed=p.seed,
            names=[f"{obj}/{s:03d}" for s in p.seeds],
            split=split,
        )
        data.save_dataset(out / "dataset.npz", ds)
        return {
            "samples": int(ds.nodes.shape[0]),
            "nodes_per_graph": int(ds.nodes.shape[1]),
            "edges_per_graph": int(ds.senders.shape[1]),
            "split_samples": {k: int(len(ds.indices(k))) for k in split},
        }

    def validate(path: Path):
        data = require("deformjax.dynamics.data", "dataset", "dynamics")
        ds = data.load_dataset(path / "dataset.npz")
        if not np.isfinite(ds.nodes[ds.node_mask]).all():
            raise ValueError("dataset holds non-finite node features")

    return ctx.runner.run(f"dataset/{obj}", settings, build, inputs=tracks, validate=validate)


def load_dataset(result: StageResult):
    data = require("deformjax.dynamics.data", "dataset", "dynamics")
    return data.load_dataset(result.file("dataset.npz"))


def _augmented_graph_figure(ctx: Context, obj: str, frame_ids) -> tuple[dict, dict]:
    """Figure 4.6: the graph of trajectory 1 with its 3 contact nodes and contact edges (Sec.
    4.1).
    """
    G = require("deformjax.dynamics.graph", "dataset", "dynamics")
    ds = load_dataset(dataset(ctx, obj))
    traj = ds.trajectories[0]
    Mo = int(traj.num_object)
    pos, mask = np.asarray(traj.positions), np.asarray(traj.node_mask)
    F = len(frame_ids)
    adj = np.zeros((F, Mo, Mo), bool)
    cedges = np.zeros((F, 3, Mo), bool)
    for j, t in enumerate(frame_ids):
        s, r, e = (
            np.asarray(x)[t]
            for x in (traj.object_senders, traj.object_receivers, traj.object_edge_mask)
        )
        adj[j, s[e], r[e]] = True
        cs, cr, cm = (
            np.asarray(x)
            for x in G.contact_edges(pos[t], mask[t], Mo, ds.graph_cfg.contact_radius_m)
        )
        cedges[j, cs[cm] - Mo, cr[cm]] = True
    path = figures.plot_graph_sequence_3d(
        ctx.figure("fig4_6_augmented_graph"),
        pos[frame_ids, :Mo],
        mask[frame_ids, :Mo],
        adj,
        frame_ids,
        contacts=pos[frame_ids, Mo : Mo + 3],
        contact_edges=cedges,
        title=f"Augmented graph: {obj} + contact nodes (red), contact radius "
        f"{ds.graph_cfg.contact_radius_m * 100:g} cm (Fig. 4.6)",
    )
    return {"fig4_6_augmented_graph": path}, {"contact_edges": cedges.sum(axis=(1, 2)).tolist()}


# ================================================================================================
# Stage: train (one model on one object's dataset)


def model_config(ctx: Context, model: str):
    models = require("deformjax.dynamics.models", "train", "dynamics")
    make = (
        models.ModelConfig.thesis if ctx.preset.model_size == "thesis" else models.ModelConfig.small
    )
    if model == "relational" and ctx.preset.model_size == "thesis":
        make = lambda _, **kw: models.ModelConfig.relational(**kw)  # noqa: E731 (not a thesis model)
    return make(model, **dict(ctx.preset.model_overrides))


def train_config(ctx: Context):
    tr = require("deformjax.dynamics.training", "train", "dynamics")
    p = ctx.preset
    return tr.TrainConfig(
        epochs=p.epochs, batch_size=p.batch_size, seed=p.seed, **dict(p.train_overrides)
    )


def _validate_model(path: Path) -> None:
    with open(path / "model" / "history.json") as f:
        history = json.load(f)
    if not history or not all(np.isfinite(h["train_mse_phys"]) for h in history):
        raise ValueError("training history is empty or non-finite")


def train(ctx: Context, ds_result: StageResult, obj: str, model: str) -> StageResult:
    """Train ``model`` ("in" or "propnet") on ``obj``'s dataset (``deformjax.dynamics.training``:
    Adam, reduce-on-plateau, orbax checkpoints every epoch). Resumable: an interrupted training
    continues from its last checkpoint on the next run."""
    mcfg, tcfg = model_config(ctx, model), train_config(ctx)
    settings = {
        "version": TRAIN_VERSION,
        "model": mcfg.to_dict(),
        "train": tcfg.to_dict(),
        "code": code_hash(
            "deformjax.dynamics.training",
            "deformjax.dynamics.models",
            train,
            model_config,
            train_config,
            load_dataset,
        ),
    }

    def build(out: Path):
        tr = require("deformjax.dynamics.training", "train", "dynamics")
        models = require("deformjax.dynamics.models", "train", "dynamics")
        ds = load_dataset(ds_result)
        work = out / "model"
        resume = (work / "checkpoints").is_dir()
        t0 = time.perf_counter()
        res = tr.train(ds, mcfg, tcfg, out_dir=work, resume=resume, progress=ctx.progress)
        hist = res.history
        idx = ds.indices("val")
        v = ds.targets[idx][ds.target_mask[idx]]
        return {
            "train_seconds": time.perf_counter() - t0,
            "resumed": resume,
            "val_velocity_rms_mps": float(np.sqrt(np.mean(v.astype(np.float64) ** 2)))
            if v.size
            else None,
            "params": int(models.num_params(res.params)),
            "best_epoch": int(res.best_epoch),
            "train_mse": [h["train_mse_phys"] for h in hist],
            "val_mse": [h["val_mse_phys"] for h in hist],
            "train_mse_normalised": [h["train_mse"] for h in hist],
            "val_mse_normalised": [h["val_mse"] for h in hist],
            "lr_scale": [h["lr_scale"] for h in hist],
        }

    return ctx.runner.run(
        f"train/{obj}/{model}",
        settings,
        build,
        inputs=[ds_result],
        validate=_validate_model,
        resumable=True,
    )


# ================================================================================================
# Stage: rollout (one trained model on the test trajectories, for every T)


def rollout(
    ctx: Context, ds_result: StageResult, model_result: StageResult, obj: str, model: str
) -> StageResult:
    """Roll the trained ``model`` (its best-validation checkpoint) out on every test trajectory of
    ``obj`` with a fresh observation every T frames, for each T of the preset (Figure 4.9), and
    score each T by contact / rest phase beside v = 0, against the tracked nodes and the material
    (``deformjax.dynamics.scoring``; the headline ``contact`` / ``rest`` scores are those of the
    longest T shorter than the trajectory). Writes ``rmse.npz``: ``rmse_m`` and the v = 0
    ``rmse_v0_m`` ``[len(T), n_test, frames]``, ``periods [len(T)]``."""
    p = ctx.preset
    periods = sorted({min(int(T), p.frames) for T in p.rollout_T})
    a, b, _ = p.split
    observations = [observe(ctx, obj, s) for s in p.seeds[a + b :]]  # the test split's particles
    settings = {
        "version": ROLLOUT_VERSION,
        "periods": periods,
        "threshold_m": 1e-3,
        "correspondence_k": p.correspondence_k,  # of the material scores
        "code": code_hash(
            "deformjax.dynamics.training",
            "deformjax.dynamics.rollouts",
            "deformjax.dynamics.scoring",
            "deformjax.pipeline.metrics",
            rollout,
            load_dataset,
            load_observation,
        ),
    }

    def build(out: Path):
        tr = require("deformjax.dynamics.training", "rollout", "dynamics")
        ro = require("deformjax.dynamics.rollouts", "rollout", "dynamics")
        sc = require("deformjax.dynamics.scoring", "rollout", "dynamics scoring")
        ds = load_dataset(ds_result)
        trained = tr.load_model(model_result.path / "model", "best")
        test = [ds.trajectories[i] for i in ds.split["test"]]
        particles = [load_observation(o)["particles"] for o in observations]
        rmse, rmse_v0, scores = [], [], {}
        for T in _tqdm(periods, ctx, desc=f"rollout {obj} {model}", unit="T", leave=False):
            res = ro.rollout_dataset(
                trained.model_cfg, trained.params, trained.normalisation, ds, "test", T
            )
            rmse.append(np.stack([r.rmse_m for r in res]))
            rmse_v0.append(np.stack([sc.rmse_v0(tj, T) for tj in test]))
            scores[str(T)] = sc.score_rollouts(
                res, test, T, ds.graph_cfg, particles, p.correspondence_k
            )
        rmse = np.stack(rmse).astype(np.float64)
        save_npz_atomic(
            out / "rmse.npz", rmse_m=rmse, rmse_v0_m=np.stack(rmse_v0), periods=np.asarray(periods)
        )
        free = rmse[-1]
        headline = str(max([T for T in periods if T < p.frames] or periods))
        return {
            "best_epoch": int(trained.best_epoch),
            "single_step_rmse_m": float(np.mean(rmse[0][:, 1:])) if periods[0] == 1 else None,
            "horizon_1mm_frames": int(np.median([M.horizon_frames(r) for r in free])),
            "horizon_1mm_frames_per_trajectory": [M.horizon_frames(r) for r in free],
            "horizon_1mm_frames_v0": int(np.median([M.horizon_frames(r) for r in rmse_v0[-1]])),
            "rmse_by_T": {str(T): float(np.mean(rmse[i][:, 1:])) for i, T in enumerate(periods)},
            "contact": scores[headline]["contact"],
            "rest": scores[headline]["rest"],
            "score_period": int(headline),
            "scores_by_T": scores,
        }

    def validate(path: Path):
        d = load_npz(path / "rmse.npz", ["rmse_m", "periods"])
        if d["rmse_m"].ndim != 3 or list(d["periods"]) != periods:
            raise ValueError("rmse.npz does not match the requested periods")

    return ctx.runner.run(
        f"rollout/{obj}/{model}",
        settings,
        build,
        inputs=[ds_result, model_result, *observations],
        validate=validate,
    )


# ================================================================================================
# Experiments


def exp_runtime(ctx: Context) -> dict:
    """Figures 3.13-3.14: per-frame runtime of each method at each QE_max on the first trajectory
    of the figure object."""
    p, obj = ctx.preset, ctx.preset.figure_object
    seed = p.seeds[0]
    obs = observe(ctx, obj, seed)
    seconds, means, table = {}, {}, {}
    for qe in p.qe_sweep:
        seconds[qe], means[qe] = {}, {}
        for method in p.methods:
            r = track(ctx, obs, obj, seed, method, qe)
            s = load_track(r).extra["seconds_per_frame"]
            seconds[qe][method] = s
            means[qe][method] = r.info["ms_per_frame"] / 1e3
            table.setdefault(method, {})[f"{qe:g}"] = r.info
    figs = {
        "fig3_13_runtime_sequence": figures.plot_runtime_sequence(
            ctx.figure("fig3_13_runtime_sequence"), seconds
        ),
        "fig3_14_runtime_mean": figures.plot_runtime_mean(
            ctx.figure("fig3_14_runtime_mean"), means
        ),
    }
    result = {
        "object": obj,
        "seed": seed,
        "by_method": table,
        "seconds_per_frame": {
            f"{q:g}": {m: s.tolist() for m, s in v.items()} for q, v in seconds.items()
        },
    }
    ctx.write_json("runtime", result)
    return {"runtime": result, "figures": figs}


def _tracking_quality(ctx: Context, obj: str, seeds) -> dict:
    """Correspondence, drift from the material (beside the frozen graph's) and smoothness of each
    method at QE_max on ``seeds`` of ``obj`` (means over trajectories; the flow-guided methods of
    the preset's ``motion`` too), plus the arrays of the first trajectory for the figures."""
    p = ctx.preset
    out, arrays = {}, {}
    for method in p.methods + flow_methods(p):
        per = []
        for i, seed in enumerate(seeds):
            obs = observe(ctx, obj, seed)
            r = track(ctx, obs, obj, seed, method, p.qe_max)
            tr, d = load_track(r), load_observation(obs)
            per.append(
                {
                    "correspondence_mm": M.correspondence_mm(
                        tr.positions, tr.node_mask, d["particles"], k=p.correspondence_k
                    ),
                    **M.drift_mm(tr.positions, tr.node_mask, d["particles"], p.correspondence_k),
                    "smoothness": M.smoothness_mm(tr.positions, tr.node_mask),
                    "smoothness_global": M.smoothness_mm(
                        M.global_displacement(tr.positions, tr.node_mask)[:, None],
                        np.ones((tr.num_frames, 1), bool),
                    ),
                    **{
                        k: r.info[k]
                        for k in (
                            "ms_per_frame",
                            "first_frame_ms",
                            "nodes_mean",
                            "qe_mean_m",
                            "iterations_mean",
                        )
                    },
                }
            )
            if i == 0:
                arrays[method] = (tr, d)
        out[method] = {k: float(np.mean([q[k] for q in per])) for k in per[0]}
        out[method]["trajectories"] = len(per)
    return {"summary": out, "arrays": arrays}


def exp_displacement(ctx: Context) -> dict:
    """Figure 3.15: global (centroid) and local (node 1) displacement of GNG, C-GNG and BC-GNG on
    the figure object, with the smoothness number (RMS second difference, mm) of each."""
    p, obj = ctx.preset, ctx.preset.figure_object
    q = _tracking_quality(ctx, obj, p.seeds[: p.eval_trajectories])
    summary, arrays = q["summary"], q["arrays"]
    glob = {m: M.global_displacement(tr.positions, tr.node_mask) for m, (tr, _) in arrays.items()}
    loc = {
        m: M.local_displacement(tr.positions, tr.node_mask, [0])[:, 0]
        for m, (tr, _) in arrays.items()
    }
    figs = {
        "fig3_15_displacement": figures.plot_displacement(
            ctx.figure("fig3_15_displacement"),
            glob,
            loc,
            smoothness={m: summary[m]["smoothness"] for m in summary},
        )
    }
    result = {
        "object": obj,
        "methods": {
            m: {k: summary[m][k] for k in ("smoothness", "smoothness_global")} for m in summary
        },
        "global_displacement_m": {m: v.tolist() for m, v in glob.items()},
        "local_displacement_node1_m": {
            m: np.nan_to_num(v, nan=0.0).tolist() for m, v in loc.items()
        },
    }
    ctx.write_json("displacement", result)
    return {"displacement": result, "figures": figs}


def exp_correspondence(ctx: Context) -> dict:
    """Figures 3.16-3.18: local displacement of nodes 1-6 of each method, with the nodes'
    ground-truth material anchors, and the region-correspondence error and the drift from the
    material beside the frozen graph's (mm) of all three variants and the flow-guided BC-GNG of
    ``motion="flow"`` (on every object of the preset; the figures show the figure object)."""
    p, obj = ctx.preset, ctx.preset.figure_object
    q = _tracking_quality(ctx, obj, p.seeds[: p.eval_trajectories])
    summary, arrays = q["summary"], q["arrays"]
    figs, per_frame = {}, {}
    for method, num in (("gng", "3.16"), ("cgng", "3.17"), ("bcgng", "3.18")):
        if method not in arrays:
            continue
        tr, d = arrays[method]
        nodes = list(range(min(LOCAL_NODES, tr.positions.shape[1])))
        local = M.local_displacement(tr.positions, tr.node_mask, nodes)
        anchors = M.material_anchors(
            tr.positions, tr.node_mask, d["particles"], k=p.correspondence_k
        )
        # the anchors relative to their own centroid, as the nodes are relative to theirs
        ref = anchors[:, nodes] - np.nanmean(anchors, axis=1)[:, None, :]
        name = f"fig3_{num.split('.')[1]}_{method}_nodes"
        figs[name] = figures.plot_local_nodes(
            ctx.figure(name),
            local,
            method,
            reference=ref,
            correspondence=summary[method]["correspondence_mm"],
            figure_number=num,
        )
        per_frame[method] = M.correspondence_per_frame_mm(
            tr.positions, tr.node_mask, d["particles"], k=p.correspondence_k
        )
    for method in flow_methods(p):
        tr, d = arrays[method]
        per_frame[method] = M.correspondence_per_frame_mm(
            tr.positions, tr.node_mask, d["particles"], k=p.correspondence_k
        )
    figs["correspondence"] = figures.plot_correspondence(
        ctx.figure("correspondence"),
        per_frame,
        {m: summary[m]["correspondence_mm"] for m in per_frame},
    )
    by_object = {
        other: _tracking_quality(ctx, other, p.seeds[: p.eval_trajectories])["summary"]
        for other in p.objects
        if other != obj
    }
    result = {
        "object": obj,
        "k": p.correspondence_k,
        "methods": summary,
        "by_object": by_object,
        "correspondence_per_frame_mm": {
            m: np.nan_to_num(v, nan=0.0).tolist() for m, v in per_frame.items()
        },
    }
    ctx.write_json("correspondence", result)
    return {"correspondence": result, "figures": figs}


def exp_sequences(ctx: Context) -> dict:
    """Figures 3.10-3.12: point cloud and graph of each method at a few frames (3-D)."""
    p, obj = ctx.preset, ctx.preset.figure_object
    seed = p.seeds[0]
    obs = observe(ctx, obj, seed)
    d = load_observation(obs)
    T = d["points"].shape[0]
    frame_ids = np.linspace(0, T - 1, p.figure_frames).round().astype(int)
    figs, info = {}, {"object": obj, "seed": seed, "frames": frame_ids.tolist()}
    for method, num in (("gng", "10"), ("cgng", "11"), ("bcgng", "12")):
        if method not in p.methods:
            continue
        tr = load_track(track(ctx, obs, obj, seed, method, p.qe_max))
        name = f"fig3_{num}_{method}_sequence"
        figs[name] = figures.plot_graph_sequence_3d(
            ctx.figure(name),
            tr.positions[frame_ids],
            tr.node_mask[frame_ids],
            tr.adjacency[frame_ids],
            frame_ids,
            points=d["points"][frame_ids],
            points_mask=d["points_mask"][frame_ids],
            title=f"{figures.METHOD_LABELS[method]}: {obj}, QE_max {p.qe_max:g} m (Fig. 3.{num})",
        )
        info[method] = {"nodes": tr.node_mask[frame_ids].sum(1).tolist()}
    info["perception"] = obs.info
    failures = {}
    try:
        f46, info["fig4_6"] = _augmented_graph_figure(ctx, obj, frame_ids)
        figs.update(f46)
    except StageError as err:
        failures["sequences (Fig. 4.6)"] = str(err)
    ctx.write_json("sequences", info)
    return {"sequences": info, "figures": figs, "failures": failures}


def exp_training(ctx: Context) -> dict:
    """Figures 4.7-4.8: training and validation velocity MSE (m^2/s^2) of IN and PropNet per epoch
    on the figure object (every object of the preset is trained; the others go in ``by_object``)."""
    p = ctx.preset
    per_object = {}
    for obj in p.objects:
        ds = dataset(ctx, obj)
        per_object[obj] = {m: train(ctx, ds, obj, m).info for m in p.models}
        per_object[obj]["dataset"] = ds.info
    obj = p.figure_object
    hist = {
        m: {"train": per_object[obj][m]["train_mse"], "val": per_object[obj][m]["val_mse"]}
        for m in p.models
    }
    figs = {
        "fig4_7_training": figures.plot_training_curves(ctx.figure("fig4_7_training"), hist),
        "fig4_8_in_vs_propnet": figures.plot_training_comparison(
            ctx.figure("fig4_8_in_vs_propnet"), hist
        ),
    }
    result = {
        "object": obj,
        "models": per_object[obj],
        "by_object": {o: v for o, v in per_object.items() if o != obj},
    }
    ctx.write_json("training", result)
    return {"training": result, "figures": figs}


def exp_rollout(ctx: Context) -> dict:
    """Figure 4.9: node position RMSE per frame of IN and PropNet rollouts that get a fresh observed
    graph every T frames, on a test trajectory of the figure object, with the 1 mm line and the
    free-running horizon; numbers over every test trajectory of every object."""
    p = ctx.preset
    per_object, curves = {}, {}
    for obj in p.objects:
        ds = dataset(ctx, obj)
        per_object[obj] = {}
        for m in p.models:
            r = rollout(ctx, ds, train(ctx, ds, obj, m), obj, m)
            per_object[obj][m] = r.info
            if obj == p.figure_object:
                d = load_npz(r.file("rmse.npz"))
                curves[m] = {int(T): d["rmse_m"][i, 0] for i, T in enumerate(d["periods"])}
                # v = 0 (nothing moves) on the same trajectory and periods, beside the models
                curves["v0"] = {int(T): d["rmse_v0_m"][i, 0] for i, T in enumerate(d["periods"])}
    obj = p.figure_object
    horizons = {m: {max(curves[m]): M.horizon_frames(curves[m][max(curves[m])])} for m in curves}
    figs = {
        "fig4_9_rollout_rmse": figures.plot_rollout_rmse(
            ctx.figure("fig4_9_rollout_rmse"), curves, horizons=horizons
        )
    }
    result = {
        "object": obj,
        "models": per_object[obj],
        "by_object": {o: v for o, v in per_object.items() if o != obj},
        "figure_trajectory_rmse_m": {
            m: {str(T): v.tolist() for T, v in c.items()} for m, c in curves.items()
        },
    }
    ctx.write_json("rollout", result)
    return {"rollout": result, "figures": figs}


EXPERIMENTS: dict[str, Callable[[Context], dict]] = {
    "sequences": exp_sequences,
    "runtime": exp_runtime,
    "displacement": exp_displacement,
    "correspondence": exp_correspondence,
    "training": exp_training,
    "rollout": exp_rollout,
}


# ================================================================================================
# The whole run


def _rel(ctx: Context, figs: dict) -> dict:
    return {k: os.path.relpath(v, ctx.out) for k, v in figs.items()}


def assemble_metrics(
    ctx: Context, results: dict[str, dict], failures: dict[str, str], wall: float
) -> dict:
    """The ``metrics.json`` dict (layout in :mod:`deformjax.pipeline.report`)."""
    p = ctx.preset
    m: dict[str, Any] = {
        "preset": p.to_dict(),
        "figure_object": p.figure_object,
        "wall_seconds": wall,
        "failures": failures,
        "figures": {},
        "tracking": {},
        "dynamics": {},
    }
    for r in results.values():
        m["figures"].update(_rel(ctx, r.get("figures", {})))
    tq = results.get("correspondence", {}).get("correspondence")
    rt = results.get("runtime", {}).get("runtime")
    if tq:
        for method, v in tq["methods"].items():
            m["tracking"][method] = dict(v)
        m["tracking"]["k"] = tq["k"]
        if tq.get("by_object"):
            m["tracking"]["by_object"] = tq["by_object"]
    if rt:
        for method, by_qe in rt["by_method"].items():
            m["tracking"].setdefault(method, {})["by_qe"] = {
                q: {
                    k: v[k]
                    for k in (
                        "ms_per_frame",
                        "first_frame_ms",
                        "nodes_mean",
                        "qe_mean_m",
                        "iterations_mean",
                    )
                }
                for q, v in by_qe.items()
            }
    seq = results.get("sequences", {}).get("sequences")
    if seq:
        m["perception"] = seq.get("perception", {})
    trn = results.get("training", {}).get("training")
    if trn:
        for model, v in trn["models"].items():
            if model == "dataset":
                m["dynamics"]["dataset"] = v
                continue
            m["dynamics"][model] = {
                k: v.get(k)
                for k in (
                    "train_mse",
                    "val_mse",
                    "val_mse_normalised",
                    "params",
                    "best_epoch",
                    "train_seconds",
                    "val_velocity_rms_mps",
                )
            }
        if trn.get("by_object"):
            m["dynamics"]["by_object"] = trn["by_object"]
    ro = results.get("rollout", {}).get("rollout")
    if ro:
        for model, v in ro["models"].items():
            m["dynamics"].setdefault(model, {}).update(
                {
                    k: v[k]
                    for k in (
                        "single_step_rmse_m",
                        "horizon_1mm_frames",
                        "horizon_1mm_frames_per_trajectory",
                        "rmse_by_T",
                    )
                }
            )
            for k in ("horizon_1mm_frames_v0", "contact", "rest", "score_period", "scores_by_T"):
                if k in v:  # contact / rest scores beside v = 0 (deformjax.dynamics.scoring)
                    m["dynamics"][model][k] = v[k]
        if ro.get("by_object"):
            m["dynamics"].setdefault("rollout_by_object", ro["by_object"])
    m["stages"] = ctx.runner.history
    return m


def reproduce(
    preset: Preset,
    out: str | os.PathLike,
    force=(),
    progress: bool = True,
    only: tuple[str, ...] | None = None,
    log: Callable[[str], None] = print,
) -> tuple[int, dict]:
    """Run every experiment (or ``only`` those), write ``metrics.json`` and ``report.md`` into
    ``out``; returns (exit status, metrics). A stage that cannot run is reported, not faked."""
    t0 = time.perf_counter()
    ctx = Context.create(preset, out, force=force, progress=progress, log=log)
    write_json_atomic(ctx.out / "preset.json", preset.to_dict())
    results, failures = {}, {}
    names = list(EXPERIMENTS) if only is None else list(only)
    for name in _tqdm(names, ctx, desc="reproduce", unit="experiment"):
        try:
            results[name] = EXPERIMENTS[name](ctx)
            failures.update(results[name].get("failures", {}))
        except StageError as err:
            failures[name] = str(err)
            cause = err.__cause__
            detail = "".join(traceback.format_exception(cause)) if cause is not None else ""
            log(f"[reproduce] {name} FAILED: {err}\n{detail}")
    metrics = assemble_metrics(ctx, results, failures, time.perf_counter() - t0)
    report.write_metrics(ctx.out / "metrics.json", metrics)
    report.write_report(ctx.out, metrics)
    return (1 if failures else 0), metrics


def run_experiment(name: str, argv=None) -> int:
    """Entry point of ``experiments/fig_<name>.py``: run one experiment with its own CLI."""
    import argparse

    from deformjax.pipeline.presets import PRESETS

    parser = argparse.ArgumentParser(
        description=(EXPERIMENTS[name].__doc__ or "").strip().split("\n\n")[0]
    )
    parser.add_argument("--preset", default="quick", choices=sorted(PRESETS))
    parser.add_argument("--objects", nargs="+", default=None)
    parser.add_argument("--out", default=f"runs/fig_{name}")
    args = parser.parse_args(argv)
    preset = get_preset(args.preset, objects=args.objects)
    ctx = Context.create(preset, args.out)
    try:
        result = EXPERIMENTS[name](ctx)
    except StageError as err:
        print(f"fig_{name}: {err}")
        return 1
    print(
        json.dumps(
            {
                "figures": result.get("figures", {}),
                "json": str(ctx.out / "figures" / f"{name}.json"),
            },
            indent=2,
        )
    )
    return 0

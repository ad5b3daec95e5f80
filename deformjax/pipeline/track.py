"""Stage ``track``: one GNG variant on one observed trajectory, timed per frame.

:func:`track` writes ``tracks.npz`` (:mod:`deformjax.tracks`, with ``extra.seconds_per_frame``)
under ``OUT/stages/track/<object>/<seed>/<method>-qe<QE_max>/<key>/``. :func:`gng_config` is the
configuration every command uses for an object (``gng.Config.thesis`` with the object's settings:
the towel's sigma), with the preset's capacity, QE_max and overrides.

The frames run one ``gng.step`` call at a time (the streaming form), not ``gng.track``'s one
jitted ``lax.scan``, so that each frame's compute can be timed (Figures 3.13-3.14).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from deformjax.pipeline import metrics as M
from deformjax.pipeline.context import Context, progress, require
from deformjax.pipeline.observe import (
    RenderedFrames,
    load_observation,
    synthetic_segmenter,
    trajectory_meta,
)
from deformjax.pipeline.presets import base_method
from deformjax.pipeline.stages import StageResult, code_hash

TRACK_VERSION = 1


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
    (:class:`~deformjax.pipeline.observe.RenderedFrames`, same seed, same frames). A frame's time
    then counts the flow too, not the rendering."""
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
            "deformjax.perception.flow",
            "deformjax.sim",
            RenderedFrames,
            synthetic_segmenter,
            trajectory_meta,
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
            rendered = RenderedFrames(ctx, obj, seed)
            predictor = flow_mod.FlowPredictor(
                rendered.rgb,
                masks=rendered.mask,
                depths=rendered.depth,
                intrinsics=d["intrinsics"],
                depth_scale=float(d["depth_scale"]),
            )
        # warm-up: compile fit and step on this trajectory's shapes (results discarded)
        st, _ = gng.fit(frames[0], masks[0], cfg, keys[0])
        # the flow's 3-D answers carry normals (FlowPredictor's default): compile that step
        warm = gng.Prediction(st.positions, st.positions) if flow else None
        jax.block_until_ready(
            gng.step(st, frames[min(1, T - 1)], masks[min(1, T - 1)], cfg, keys[0], warm)
        )
        seconds = np.zeros(T)
        pos, nmask, adj, qe, iters = [], [], [], [], []
        state = None
        desc = f"{method} {obj}/{seed:03d} qe={qe_max:g}"
        for t in progress(range(T), ctx, desc=desc, unit="frame", leave=False):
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


def load_track(result: StageResult):
    from deformjax.tracks import load_tracks

    return load_tracks(result.file("tracks.npz"))

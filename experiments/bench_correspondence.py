"""Benchmark: do the graph's nodes follow the material? (JSON on stdout)

Scores (``deformjax.evaluation.tracking``) of the thesis' BC-GNG (``bcgng``), the flow-guided
BC-GNG (``bcgng_flow``: nodes carried by the optical flow before each ADAPTATION,
``deformjax.perception.flow.FlowPredictor``) and the baseline "a graph that never moves"
(``frozen``: frame 0's graph held still), on

* ``synthetic`` -- every object of the embedded world, one trajectory each, QE_max 5 mm: drift
  from the material (each node anchored on frame 0 to its 8 nearest ground-truth particles; RMS
  over nodes per frame, summarised as the mean over frames 1..T-1, at the deepest squeeze (the
  frame the material is furthest from rest) and at the end), in mm, and the ratio to ``frozen``.
* ``real`` -- the recordings of ``shared/real`` (side view, 1288x964, QE_max 8 px, 2-D graphs on
  the segmented silhouette), label-free: loop closure (RMS node displacement last frame vs first;
  meaningful on the sponge, which springs back), cycle consistency (track 0..T-1, then T-1..0
  from the last state; RMS end vs start), silhouette IoU of the segmentation and of the graph's
  coverage (:func:`~deformjax.evaluation.tracking.graph_silhouette`, radius QE_max) against the
  plasticine label polygons with the fingertip disc removed, on the frames whose polygon is
  simple; coverage (mean distance from object pixels to the nearest node: the label polygon where
  scored, else the segmentation); nodes and edge midpoints on the object at the deepest press
  (the finger's lowest point). The IoUs and the on-object fractions are printed beside against
  the label polygons with their points moved onto the image's edges (keys ending
  ``_edge_labels``; :func:`edge_label_masks`): the labels lie inside the visible edge (7 px
  along the plasticine's top), and this reference takes that bias out without using the
  segmentation.

``targets`` says which of the targets of the flow-guided tracking are met (evaluated on
``bcgng_flow``; the thesis' BC-GNG is reported beside each). The sponge has no usable labels: its
coverage and on-object fractions are against the segmentation itself, which checks that the graph
does not bridge the background the segmentation excludes, not that the segmentation is right.

    python experiments/bench_correspondence.py                   # everything (~7 min, cached)
    python experiments/bench_correspondence.py --objects small_sponge --recordings sponge_shortside
    python experiments/bench_correspondence.py --frames 40 --real-frames 50 --save runs/corr
    python experiments/bench_correspondence.py --farneback-levels 5 --farneback-winsize 21

The first run renders the synthetic frames and runs the graph cut on the real frames into
``--cache`` (about 20 min on the loaded 2-core machine); later runs read them. The masks' file
names carry a hash of the segmentation code (:func:`segmenter_fingerprint`), so a change to it
segments again instead of reading masks another version made.

``--save DIR`` writes every track (``DIR/<synthetic|real>/<name>/<method>.npz``) and the real
frames the figure needs; ``experiments/fig_real_nodes.py`` draws from them.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from deformjax import perception
from deformjax.evaluation import tracking as S

# jax and deformjax.gng are imported where they are used, so the target check (and its test)
# loads without them.

OBJECTS = ("ball", "large_sponge", "small_sponge", "towel", "toy")
RECORDINGS = (
    "sponge_shortside",
    "plasticine_centre",
    "plasticine_longside",
    "plasticine_shortside",
)
REAL_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "real"
"""A rectangle inside the sponge on frame 0 of ``sponge_shortside`` (x, y, w, h px), chosen by eye
(it has no labels to take one from); the plasticine ROIs are the central half of the frame-0 label
polygon's bounding box, the set-up the synthetic pipeline uses with its ground-truth mask."""

TARGETS = {
    "synthetic_drift_ratio": 0.5,  # flow drift <= 0.5 x frozen
    "synthetic_drift_mm": 1.5,
    "real_iou_median": 0.95,
    "real_iou_min": 0.92,
    "real_coverage_x_qe": 1.3,
    "real_loop_closure_x_qe": 0.5,  # the sponge
    "real_cycle_x_qe": 1.0,
    "real_on_object": 0.95,
}


MATERIAL_STILL_MM = 0.5
"""Below this mean frozen-graph drift (a tenth of QE_max) the squeeze hardly moves the material
under the nodes, and the drift ratio to the frozen graph is not judged."""


def has_flow() -> bool:
    """Whether flow-guided tracking is available (``perception.flow`` and ``track(predicted=)``)."""
    import inspect

    from deformjax import gng

    try:
        from deformjax.perception import flow  # noqa: F401
    except ImportError:
        return False
    return "predicted" in inspect.signature(gng.track).parameters


def _has_module(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is not None


def _np(tree):
    import jax

    return jax.tree_util.tree_map(np.asarray, tree)


def _track(points, masks, cfg, seed, predictor=None, init=None, edge_filter=None):
    import jax

    from deformjax import gng

    states, infos = gng.track(
        points,
        masks,
        cfg,
        jax.random.key(seed),
        init=init,
        predicted=predictor,
        edge_filter=edge_filter,
    )
    return _np(states), _np(infos)


def _last(states):
    import jax

    return jax.tree_util.tree_map(lambda a: a[-1], states)


# ------------------------------------------------------------------------------------ synthetic


def observe_synthetic(obj: str, seed: int, frames: int, max_points: int) -> dict:
    """One synthetic trajectory through perception as ``reproduce`` runs it (HSV back-projection +
    depth crop from an ROI inside the object, ``point_cloud``), keeping the frames for the flow."""
    from deformjax import sim

    rgb, depth, seg_masks, points, pmask, particles = [], [], [], [], [], []
    seg = None
    for chunk in sim.stream(obj, seed=seed, frames=frames, chunk=min(40, frames), render=True):
        K, scale = np.asarray(chunk.intrinsics, np.float64), float(chunk.depth_scale)
        c_rgb, c_depth = np.asarray(chunk.rgb), np.asarray(chunk.depth)
        if seg is None:
            ys, xs = np.nonzero(np.asarray(chunk.object_mask[0]))
            x0, x1, y0, y1 = xs.min(), xs.max(), ys.min(), ys.max()
            roi = (x0 + (x1 - x0) // 4, y0 + (y1 - y0) // 4, (x1 - x0) // 2, (y1 - y0) // 2)
            meta = {k: v for k, v in chunk.meta.items() if k in ("depth_range_m", "box_m")}
            seg = perception.make_segmenter(
                c_rgb[0], c_depth[0], roi=roi, depth_scale=scale, intrinsics=K, meta=meta
            )
        for t in range(c_rgb.shape[0]):
            mask = seg(c_rgb[t], c_depth[t])
            pts, ok = perception.point_cloud(c_depth[t], mask, K, scale, max_points=max_points)
            rgb.append(c_rgb[t])
            depth.append(c_depth[t])
            seg_masks.append(mask)
            points.append(pts)
            pmask.append(ok)
        particles.append(np.asarray(chunk.particles, np.float64))
    return dict(
        rgb=rgb,
        depth=depth,
        masks=seg_masks,
        points=np.stack(points),
        points_mask=np.stack(pmask),
        particles=np.concatenate(particles),
        intrinsics=K,
        depth_scale=scale,
    )


def _drift_row(positions, node_mask, particles) -> dict:
    d = S.material_drift(positions, node_mask, particles)
    s = d.summary()
    row = {k: s[k] * 1e3 for k in ("mean", "deepest", "end")}
    row = {f"drift_{k}_mm": v for k, v in row.items()}
    row["drift_ratio_to_frozen"] = s["ratio_mean"]
    row["deepest_frame"] = s["deepest_frame"]
    return row, d


def _observe_cached(obj: str, args) -> dict:
    """:func:`observe_synthetic`, from ``--cache`` when an earlier run made it (rendering is the
    slow part; delete the cache after changing the simulator)."""
    if not args.cache:
        return observe_synthetic(obj, args.seed, args.frames, args.max_points)
    path = Path(args.cache) / f"synthetic_{obj}_{args.seed}_{args.frames}_{args.max_points}.npz"
    if path.is_file():
        with np.load(path) as d:
            obs = {k: d[k] for k in d.files}
        obs["depth_scale"] = float(obs["depth_scale"])
        for k in ("rgb", "depth", "masks"):
            obs[k] = list(obs[k])
        return obs
    obs = observe_synthetic(obj, args.seed, args.frames, args.max_points)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **{k: np.asarray(v) for k, v in obs.items()})
    return obs


def _flow_options(args) -> dict:
    """``FlowPredictor`` settings from the command line (Farneback's pyramid and window, the
    keyframe, what of ADAPTATION the prediction keeps); the predictor's defaults where not
    given."""
    out = {}
    if getattr(args, "flow_chained", False):
        out["keyframes"] = False
    if getattr(args, "keyframes", False):
        out["keyframes"] = True
    if getattr(args, "adaptation_kept", None) is not None:
        out["adaptation_kept"] = args.adaptation_kept
    if getattr(args, "trusted_correction", None) is not None:
        out["trusted_correction"] = args.trusted_correction
    if getattr(args, "farneback_levels", None) is not None:
        out["levels"] = args.farneback_levels
    if getattr(args, "farneback_winsize", None) is not None:
        out["winsize"] = args.farneback_winsize
    return out


def run_synthetic(obj: str, args, flow: bool, save: Path | None) -> dict:
    from deformjax import gng

    t0 = time.perf_counter()
    obs = _observe_cached(obj, args)
    t_obs = time.perf_counter() - t0
    overrides = dict(qe_max=args.qe_max_m, capacity=args.capacity)
    if obj == "towel":
        overrides["sigma"] = 0.6  # Section 3.3: more regularisation against outliers
    cfg = gng.Config.thesis("bcgng", **overrides)
    tracks, seconds, infos = {}, {}, {}
    t1 = time.perf_counter()
    tracks["bcgng"], infos["bcgng"] = _track(obs["points"], obs["points_mask"], cfg, args.seed)
    seconds["bcgng"] = time.perf_counter() - t1
    if flow:
        from deformjax.perception.flow import FlowPredictor

        predictor = FlowPredictor(
            obs["rgb"],
            masks=obs["masks"],
            depths=obs["depth"],
            intrinsics=obs["intrinsics"],
            depth_scale=obs["depth_scale"],
            **_flow_options(args),
        )
        t1 = time.perf_counter()
        tracks["bcgng_flow"], infos["bcgng_flow"] = _track(
            obs["points"], obs["points_mask"], cfg, args.seed, predictor
        )
        seconds["bcgng_flow"] = time.perf_counter() - t1
        reliable = float(np.mean(list(predictor.reliable_fraction.values())))
        pairs = float(np.mean(list(predictor.flow_pairs.values())))
    methods = {}
    for name, st in tracks.items():
        row, drift = _drift_row(st.positions, st.node_mask, obs["particles"])
        methods[name] = {**row, "nodes_mean": float(st.node_mask.sum(1).mean())}
        # the graph's fit to the cloud beside its drift: QE of the graph returned, frames 1..T-1
        qe = np.asarray(infos[name].qe, np.float64)[1:]
        methods[name]["qe_mean_mm"] = float(np.nanmean(qe) * 1e3)
        methods[name]["qe_max_mm"] = float(np.nanmax(qe) * 1e3)
        methods[name]["qe_within_qe_max"] = float(np.mean(qe <= args.qe_max_m))
        methods[name]["seconds"] = seconds[name]
    if flow:
        methods["bcgng_flow"]["flow_reliable_fraction"] = reliable
        methods["bcgng_flow"]["flow_pairs_per_frame"] = pairs
    # the frozen graph: frame 0 of the thesis' track (both methods grow the same frame-0 graph)
    methods["frozen"] = {
        "drift_mean_mm": drift.summary()["frozen_mean"] * 1e3,
        "drift_deepest_mm": drift.frozen[drift.deepest] * 1e3,
        "drift_end_mm": drift.frozen[-1] * 1e3,
        "drift_ratio_to_frozen": 1.0,
        "deepest_frame": drift.deepest,
    }
    if save is not None:
        folder = save / "synthetic" / obj
        folder.mkdir(parents=True, exist_ok=True)
        for name, st in tracks.items():
            np.savez_compressed(
                folder / f"{name}.npz",
                positions=st.positions,
                node_mask=st.node_mask,
                adjacency=st.adjacency,
            )
        ids = _figure_frames(len(obs["rgb"]), drift.deepest)
        np.savez_compressed(
            folder / "frames.npz",
            ids=np.asarray(ids),
            rgb=np.stack([obs["rgb"][t] for t in ids]),
            intrinsics=obs["intrinsics"],
        )
    return {
        "frames": int(obs["points"].shape[0]),
        "observe_seconds": t_obs,
        "methods": methods,
    }


def _figure_frames(T: int, deepest: int) -> list[int]:
    return [0, int(deepest), T - 1]


# ----------------------------------------------------------------------------------------- real


def real_roi(rec) -> tuple[int, int, int, int]:
    """The recording's ROI as the real preset places it (``real_recordings.label_roi``: its
    ``roi.txt``, else the central half of the frame-0 label polygon's box, else the ROI known
    for ``sponge_shortside``)."""
    from deformjax.pipeline.real_recordings import label_roi

    return label_roi(rec)


def segment_real(frames, roi, method: str) -> list[np.ndarray]:
    """Object masks of a colour-only recording: ``"hsv"`` is the thesis' back-projection from the
    ROI's colour; ``"grabcut"`` the propagated two-class colour model + graph cut."""
    if method == "hsv":
        seg = perception.Segmenter.from_roi(frames[0], roi=roi)
        return [seg(f) for f in frames]
    if method == "grabcut":
        from deformjax.perception.graphcut import GraphCutSegmenter

        seg = GraphCutSegmenter.from_roi(frames[0], roi=roi)
        return [seg(f) for f in frames]
    raise ValueError(f"unknown segmentation {method!r}; choose hsv or grabcut")


def node_steps(positions, node_mask) -> np.ndarray:
    """How far each node moved between consecutive tracked frames (px, flat over nodes and
    steps, nodes active on both frames): the motion the flow has to reach."""
    pos, nm = np.asarray(positions, np.float64), np.asarray(node_mask, bool)
    both = nm[1:] & nm[:-1]
    return np.linalg.norm(pos[1:] - pos[:-1], axis=-1)[both]


def cycle_by_height(start, end, valid, bands: int = 5) -> list[float]:
    """Cycle consistency (RMS px) of the nodes in each of ``bands`` bands of equal node count,
    by their height on the first frame, from the top of the object (smallest y) down: where
    on the object the cycle error is."""
    start, end = np.asarray(start, np.float64), np.asarray(end, np.float64)
    valid = np.asarray(valid, bool) & np.isfinite(start).all(1) & np.isfinite(end).all(1)
    idx = np.flatnonzero(valid)[np.argsort(start[valid, 1], kind="stable")]
    err = np.sum((start - end) ** 2, axis=1)
    return [float(np.sqrt(err[part].mean())) for part in np.array_split(idx, bands) if part.size]


def edge_label_masks(rec, frames, video_ids) -> list[np.ndarray | None]:
    """The scored label mask of each tracked frame with the label points moved onto the
    image's edges (:func:`~deformjax.perception.contour.snap_contour_to_edges`, 12 px reach,
    points within 4 px + the reach of the fingertip kept; the fingertip disc removed), ``None``
    where the label or the snapped polygon self-crosses or there are no labels. The labels lie
    inside the visible edge (7-8 px along the plasticine's top): this reference takes their
    placement bias out, independently of the segmentation."""
    from deformjax.io.real import label_polygon, polygon_is_simple, polygon_mask
    from deformjax.perception.contour import snap_contour_to_edges

    if rec.labels_px is None:
        return [None] * len(video_ids)
    out = []
    for v, rgb in zip(video_ids, frames, strict=True):
        poly = label_polygon(rec, v)
        disc = None if rec.finger_xy_px is None else (*rec.finger_xy_px[v], rec.finger_radius_px)
        if not polygon_is_simple(poly):
            out.append(None)
            continue
        keep = None if disc is None else (disc[0], disc[1], disc[2] + 4.0)
        snapped, _, _ = snap_contour_to_edges(poly, rgb, 12.0, keep_disc=keep)
        simple = polygon_is_simple(snapped)
        out.append(polygon_mask(snapped, rec.shape, exclude_disc=disc) if simple else None)
    return out


def real_scores(
    labels, seg_masks, states, back_states, qe_px: float, deepest: int, edge_labels=None
) -> dict:
    """The label-free scores of one real track. ``labels[i]`` is the scored label mask of
    tracked frame i (``None``: no label, or its polygon self-crosses); ``back_states`` the
    backward track (``None``: no cycle score); ``edge_labels`` the same labels moved onto the
    image's edges (:func:`edge_label_masks`; ``None``: not scored), against which the IoUs and
    the on-object fractions are printed beside (keys ending ``_edge_labels``)."""
    pos, nm, adj = states.positions, states.node_mask, states.adjacency
    out = {
        "loop_closure_px": S.rms_displacement(pos[0], pos[-1], nm[0], nm[-1]),
        "cycle_px": (
            S.rms_displacement(pos[0], back_states.positions[-1], nm[0], back_states.node_mask[-1])
            if back_states is not None
            else None
        ),
    }
    if back_states is not None:
        out["cycle_px_by_height"] = cycle_by_height(
            pos[0], back_states.positions[-1], nm[0] & back_states.node_mask[-1]
        )

    def label_ious(references):  # segmentation and graph IoU on the frames with a reference
        seg, graph = [], []
        for t, label in enumerate(references):
            if label is not None:
                seg.append(perception.iou(seg_masks[t], label))
                sil = S.graph_silhouette(pos[t], nm[t], adj[t], label.shape, qe_px)
                graph.append(perception.iou(sil, label))
        return seg, graph

    cover = [
        S.coverage(label if label is not None else seg_masks[t], pos[t], nm[t])
        for t, label in enumerate(labels)
    ]
    seg_iou, graph_iou = label_ious(labels)
    if seg_iou:
        out.update(
            scored_frames=len(seg_iou),
            segmentation_iou_median=float(np.median(seg_iou)),
            segmentation_iou_min=float(np.min(seg_iou)),
            graph_iou_median=float(np.median(graph_iou)),
            graph_iou_min=float(np.min(graph_iou)),
        )
    if edge_labels is not None:
        seg_e, graph_e = label_ious(edge_labels)
        if seg_e:
            out.update(
                segmentation_iou_median_edge_labels=float(np.median(seg_e)),
                segmentation_iou_min_edge_labels=float(np.min(seg_e)),
                graph_iou_median_edge_labels=float(np.median(graph_e)),
            )
        if edge_labels[deepest] is not None:
            n_e, m_e = S.on_object_fraction(
                edge_labels[deepest], pos[deepest], nm[deepest], adj[deepest]
            )
            out.update(on_object_nodes_edge_labels=n_e, on_object_edge_midpoints_edge_labels=m_e)
    label = labels[deepest]
    ref = label if label is not None else seg_masks[deepest]
    nodes, mids = S.on_object_fraction(ref, pos[deepest], nm[deepest], adj[deepest])
    out.update(
        coverage_px_mean=float(np.nanmean(cover)),
        coverage_px_max=float(np.nanmax(cover)),
        on_object_nodes=nodes,
        on_object_edge_midpoints=mids,
        on_object_reference="labels" if label is not None else "segmentation",
        nodes_mean=float(nm.sum(1).mean()),
    )
    return out


def segmenter_fingerprint() -> str:
    """A short hash of the segmentation code (the perception modules the masks come from), so a
    cached mask made by other code is never read back as this code's."""
    import hashlib

    from deformjax.perception import graphcut, pusher, segmentation

    digest = hashlib.sha256()
    for module in (graphcut, pusher, segmentation):
        digest.update(Path(module.__file__).read_bytes())
    return digest.hexdigest()[:12]


def _segmentation_cached(rec, frames, video_ids, args) -> tuple[list[np.ndarray], float]:
    """Masks of the tracked frames, from ``--cache`` when an earlier run of the same
    segmentation code made them (:func:`segmenter_fingerprint`); returns them and the seconds
    spent now."""
    roi = real_roi(rec)
    path = None
    if args.cache:
        ids = f"{video_ids[0]}-{video_ids[-1]}-{len(video_ids)}"
        code = segmenter_fingerprint()
        path = Path(args.cache) / f"masks_{rec.name}_{args.segmentation}_{ids}_{code}.npz"
        if path.is_file():
            with np.load(path) as d:
                if list(d["roi"]) == list(roi):
                    packed, shape = d["packed"], tuple(d["shape"])
                    return list(np.unpackbits(packed, axis=-1)[..., : shape[1]].astype(bool)), 0.0
    t0 = time.perf_counter()
    masks = segment_real(frames, roi, args.segmentation)
    seconds = time.perf_counter() - t0
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        packed = np.packbits(np.stack(masks), axis=-1)
        np.savez_compressed(path, packed=packed, shape=np.asarray(rec.shape), roi=np.asarray(roi))
    return masks, seconds


def _reversed(xy):
    return None if xy is None else xy[::-1]


def _pusher_contact(predictor, pusher_xy, masks, radius_px: float, qe_px: float):
    """``predictor`` wrapped as ``track-video`` wraps it by default when the pusher's track is
    known (:class:`~deformjax.perception.contact.PusherContact`, rod up, the snap tolerance
    ``CONTACT_SNAP_X_QE`` x QE_max); ``predictor`` itself without a pusher track."""
    if pusher_xy is None:
        return predictor
    from deformjax.commands.track_video import CONTACT_SNAP_X_QE
    from deformjax.perception.contact import PusherContact

    return PusherContact(
        predictor,
        pusher_xy,
        radius_px,
        rod="up",
        masks=masks,
        snap_tolerance_px=CONTACT_SNAP_X_QE * qe_px,
    )


def run_real(name: str, args, flow: bool, save: Path | None) -> dict:
    import jax

    from deformjax import gng
    from deformjax.io.real import iter_frames, read_real, scored_label_mask

    rec = read_real(Path(args.real_root) / name)
    T_video = min(rec.num_frames, args.real_frames)
    video_ids = list(range(0, T_video, args.real_step))
    if video_ids[-1] != T_video - 1:
        video_ids.append(T_video - 1)  # loop closure and the figure need the last frame
    wanted = set(video_ids)
    frames = [f for i, f in enumerate(iter_frames(rec, 0, T_video)) if i in wanted]
    T = len(frames)
    masks, t_seg = _segmentation_cached(rec, frames, video_ids, args)
    labels = [scored_label_mask(rec, v) if rec.labels_px is not None else None for v in video_ids]
    edge_labels = edge_label_masks(rec, frames, video_ids)
    cloud = [perception.silhouette_points(m, max_points=args.max_points) for m in masks]
    points = np.stack([c[0] for c in cloud])
    pmask = np.stack([c[1] for c in cloud])
    finger_y = rec.finger_xy_px[video_ids, 1] if rec.finger_xy_px is not None else None
    deepest = int(np.argmax(finger_y)) if finger_y is not None else T // 2
    cfg = gng.Config.thesis("bcgng", qe_max=args.qe_max_px, capacity=args.real_capacity)
    methods, tracks = {}, {}
    variants = [("bcgng", None)]
    if flow:
        from deformjax.perception.flow import FlowPredictor

        variants.append(("bcgng_flow", FlowPredictor))
    pusher = rec.finger_xy_px[video_ids] if rec.finger_xy_px is not None else None
    as_track_video = flow and args.real_tracking == "track-video"
    for method, make in variants:
        t1 = time.perf_counter()
        fwd = make(frames, masks=masks, **_flow_options(args)) if make else None
        bwd = make(frames[::-1], masks=masks[::-1], **_flow_options(args)) if make else None
        edges_fwd = edges_bwd = None
        if make is not None and as_track_video:  # what track-video adds to the flow
            fwd, bwd = (
                _pusher_contact(f, xy, m, rec.finger_radius_px, args.qe_max_px)
                for f, xy, m in ((fwd, pusher, masks), (bwd, _reversed(pusher), masks[::-1]))
            )
            edges_fwd = perception.MaskEdgeFilter(masks)
            edges_bwd = perception.MaskEdgeFilter(masks[::-1])
        states, _ = _track(points, pmask, cfg, args.seed, fwd, edge_filter=edges_fwd)
        back, _ = _track(
            points[::-1], pmask[::-1], cfg, args.seed + 1, bwd, _last(states), edges_bwd
        )
        seconds = time.perf_counter() - t1
        methods[method] = real_scores(
            labels, masks, states, back, args.qe_max_px, deepest, edge_labels
        )
        methods[method]["seconds_forward_and_back"] = seconds
        steps = node_steps(states.positions, states.node_mask)
        methods[method]["node_step_px"] = {
            "median": float(np.median(steps)) if steps.size else None,
            "p99": float(np.percentile(steps, 99)) if steps.size else None,
            "max": float(steps.max()) if steps.size else None,
        }
        if fwd is not None:
            fwd, bwd = getattr(fwd, "predictor", fwd), getattr(bwd, "predictor", bwd)
            frac = float(np.mean(list(fwd.reliable_fraction.values())))
            methods[method]["flow_reliable_fraction"] = frac
            pairs = list(fwd.flow_pairs.values()) + list(bwd.flow_pairs.values())
            methods[method]["flow_pairs_per_frame"] = float(np.mean(pairs))
        tracks[method] = states
    # the frozen graph: frame 0's graph (the same for both methods) held still
    frozen = jax.tree_util.tree_map(lambda a: np.repeat(a[:1], T, axis=0), tracks["bcgng"])
    methods["frozen"] = real_scores(
        labels, masks, frozen, None, args.qe_max_px, deepest, edge_labels
    )
    methods["frozen"]["loop_closure_px"] = None  # zero by construction: no information
    if save is not None:
        folder = save / "real" / name
        folder.mkdir(parents=True, exist_ok=True)
        for method, st in tracks.items():
            np.savez_compressed(
                folder / f"{method}.npz",
                positions=st.positions,
                node_mask=st.node_mask,
                adjacency=st.adjacency,
            )
        ids = _figure_frames(T, deepest)
        np.savez_compressed(
            folder / "frames.npz",
            ids=np.asarray([video_ids[t] for t in ids]),
            track_ids=np.asarray(ids),
            rgb=np.stack([frames[t] for t in ids]),
        )
    return {
        "frames_tracked": T,
        "video_frames": [video_ids[0], video_ids[-1]],
        "step": args.real_step,
        "deepest_video_frame": video_ids[deepest],
        "scored_label_frames": int(sum(label is not None for label in labels)),
        "coverage_reference": "labels where scored, else segmentation",
        "roi": list(real_roi(rec)),
        "segmentation": args.segmentation,
        "segmentation_seconds": t_seg,
        "segmentation_ms_per_frame": 1e3 * t_seg / T if t_seg else None,
        "methods": methods,
    }


# -------------------------------------------------------------------------------------- targets


def _target(value, limit, lower_is_better=True) -> dict:
    if value is None or not np.isfinite(value):
        return {"value": value, "target": limit, "met": False}
    met = value <= limit if lower_is_better else value >= limit
    return {"value": float(value), "target": limit, "met": bool(met)}


def evaluate_targets(result: dict, qe_px: float, method: str = "bcgng_flow") -> dict:
    """Each target of the flow-guided tracking, on ``method``, with the thesis' BC-GNG value."""
    out = {}

    def add(name, get, limit, lower=True):
        rows = {}
        for m in (method, "bcgng"):
            try:
                rows[m] = get(m)
            except KeyError:
                rows[m] = None
        entry = _target(rows[method], limit, lower)
        entry["thesis_bcgng"] = rows["bcgng"]
        out[name] = entry

    for obj, r in result.get("synthetic", {}).items():
        frozen = r["methods"]["frozen"]["drift_mean_mm"]
        add(
            f"synthetic/{obj}/drift_vs_frozen",
            lambda m, r=r, frozen=frozen: r["methods"][m]["drift_mean_mm"] / frozen,
            TARGETS["synthetic_drift_ratio"],
        )
        if frozen < MATERIAL_STILL_MM:  # the ratio would divide by (almost) nothing
            out[f"synthetic/{obj}/drift_vs_frozen"].update(
                met=None,
                note=f"the material under the nodes moves {frozen:.3g} mm on average (frozen "
                f"graph's drift < {MATERIAL_STILL_MM} mm): no ratio to judge",
            )
        add(
            f"synthetic/{obj}/drift_mm",
            lambda m, r=r: r["methods"][m]["drift_mean_mm"],
            TARGETS["synthetic_drift_mm"],
        )
    for name, r in result.get("real", {}).items():
        m = r["methods"]
        if "segmentation_iou_median" in m["bcgng"]:
            out[f"real/{name}/segmentation_iou_median"] = _target(
                m["bcgng"]["segmentation_iou_median"], TARGETS["real_iou_median"], False
            )
            out[f"real/{name}/segmentation_iou_min"] = _target(
                m["bcgng"]["segmentation_iou_min"], TARGETS["real_iou_min"], False
            )
            add(
                f"real/{name}/graph_iou_median",
                lambda k, m=m: m[k]["graph_iou_median"],
                TARGETS["real_iou_median"],
                False,
            )
        add(
            f"real/{name}/coverage_x_qe",
            lambda k, m=m: m[k]["coverage_px_mean"] / qe_px,
            TARGETS["real_coverage_x_qe"],
        )
        if name.startswith("sponge"):
            add(
                f"real/{name}/loop_closure_x_qe",
                lambda k, m=m: m[k]["loop_closure_px"] / qe_px,
                TARGETS["real_loop_closure_x_qe"],
            )
        add(
            f"real/{name}/cycle_x_qe",
            lambda k, m=m: m[k]["cycle_px"] / qe_px,
            TARGETS["real_cycle_x_qe"],
        )
        add(
            f"real/{name}/on_object_nodes",
            lambda k, m=m: m[k]["on_object_nodes"],
            TARGETS["real_on_object"],
            False,
        )
        add(
            f"real/{name}/on_object_edge_midpoints",
            lambda k, m=m: m[k]["on_object_edge_midpoints"],
            TARGETS["real_on_object"],
            False,
        )
        # beside the judged value: the same score against the labels moved onto the image's
        # edges (edge_label_masks), where the benchmark computed it
        for target, key, row in (
            ("segmentation_iou_median", "segmentation_iou_median_edge_labels", "bcgng"),
            ("segmentation_iou_min", "segmentation_iou_min_edge_labels", "bcgng"),
            ("graph_iou_median", "graph_iou_median_edge_labels", method),
            ("on_object_nodes", "on_object_nodes_edge_labels", method),
            ("on_object_edge_midpoints", "on_object_edge_midpoints_edge_labels", method),
        ):
            entry = out.get(f"real/{name}/{target}")
            if entry is not None and key in m.get(row, {}):
                entry["against_edge_snapped_labels"] = m[row][key]
    return out


def main(argv=None) -> int:
    import jax

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--objects", nargs="*", default=list(OBJECTS), choices=OBJECTS)
    p.add_argument("--recordings", nargs="*", default=list(RECORDINGS))
    p.add_argument("--frames", type=int, default=40, help="synthetic frames per trajectory")
    p.add_argument("--real-frames", type=int, default=100, help="real frames (from frame 0)")
    p.add_argument(
        "--real-step", type=int, default=2, help="track every n-th real frame (and the last)"
    )
    p.add_argument(
        "--cache",
        default="runs/correspondence/cache",
        help="folder for the rendered synthetic frames and the real recordings' masks between "
        "runs ('' for none)",
    )
    p.add_argument("--seed", type=int, default=0, help="trajectory seed and GNG key")
    p.add_argument("--qe-max-m", type=float, default=0.005)
    p.add_argument("--qe-max-px", type=float, default=8.0)
    p.add_argument("--capacity", type=int, default=128, help="node slots, synthetic")
    p.add_argument("--real-capacity", type=int, default=256, help="node slots, real")
    p.add_argument("--max-points", type=int, default=2000)
    p.add_argument("--segmentation", choices=("grabcut", "hsv"), default=None)
    p.add_argument("--no-flow", action="store_true", help="skip the flow-guided rows")
    p.add_argument("--farneback-levels", type=int, default=None, help="flow pyramid levels")
    p.add_argument("--farneback-winsize", type=int, default=None, help="flow window (px)")
    keyframes = p.add_mutually_exclusive_group()
    keyframes.add_argument(
        "--flow-chained",
        action="store_true",
        help="flow chained frame to frame only, never measured against a keyframe",
    )
    keyframes.add_argument(
        "--keyframes",
        action="store_true",
        help="flow measured against a keyframe also on 2-D graphs (the real recordings)",
    )
    p.add_argument(
        "--adaptation-kept",
        choices=("normal", "all", "none", "unreliable"),
        default=None,
        help="what of ADAPTATION the flow prediction starts from (FlowPredictor's default)",
    )
    p.add_argument(
        "--trusted-correction",
        choices=("normal", "none", "full"),
        default=None,
        help="what ADAPTATION may change of a node whose flow was trusted: the normal part of "
        "its correction, none or all of it (FlowPredictor's default by dimension)",
    )
    p.add_argument(
        "--real-tracking",
        choices=("track-video", "flow-only"),
        default="track-video",
        help="the real recordings' flow-guided rows: track-video's defaults (the flow, the "
        "pusher kept out of the nodes, the edges across the background dropped) or the flow "
        "prediction alone",
    )
    p.add_argument("--real-root", default=str(REAL_ROOT))
    p.add_argument("--save", default=None, help="folder for tracks and figure frames")
    args = p.parse_args(argv)
    if args.segmentation is None:
        args.segmentation = "grabcut" if _has_module("deformjax.perception.graphcut") else "hsv"
    bad = [r for r in args.recordings if not (Path(args.real_root) / r).is_dir()]
    if bad:
        p.error(f"no recording folder {bad} under {args.real_root} (--real-root)")
    flow = has_flow() and not args.no_flow
    save = Path(args.save) if args.save else None
    t0 = time.perf_counter()
    result: dict = {
        "config": {
            k: getattr(args, k)
            for k in (
                "frames",
                "real_frames",
                "seed",
                "qe_max_m",
                "qe_max_px",
                "capacity",
                "real_capacity",
                "max_points",
                "segmentation",
                "farneback_levels",
                "farneback_winsize",
                "flow_chained",
                "keyframes",
                "adaptation_kept",
                "real_tracking",
            )
        },
        "flow_available": flow,
        "machine": {"cpu": platform.processor() or platform.machine(), "jax": jax.__version__},
        "synthetic": {},
        "real": {},
    }
    for obj in args.objects:
        result["synthetic"][obj] = run_synthetic(obj, args, flow, save)
    for name in args.recordings:
        result["real"][name] = run_real(name, args, flow, save)
    result["targets_method"] = "bcgng_flow" if flow else "bcgng"
    result["targets"] = evaluate_targets(result, args.qe_max_px, result["targets_method"])
    judged = [v["met"] for v in result["targets"].values() if v["met"] is not None]
    result["targets_met"] = sum(judged)
    result["targets_judged"] = len(judged)
    result["seconds"] = time.perf_counter() - t0
    print(json.dumps(result, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark: does the graph stay on the object at the deepest press? (JSON on stdout)

On each recording of ``shared/real`` (side view, 1288x964; 2-D graphs on the graph-cut
silhouette, BC-GNG at QE_max 8 px with 256 node slots, every ``--step``-th frame as
``experiments/bench_correspondence.py`` tracks them), five trackers:

* ``bcgng`` -- the thesis' BC-GNG (edges go only by age, Alg. 2 VII / Alg. 3);
* ``bcgng_pruned`` -- the same, with the edges that leave the frame's mask dropped from every
  frame's graph after its ADAPTATION (:class:`~deformjax.perception.segmentation.MaskEdgeFilter`;
  the graph carried to the next frame keeps them, ``gng.track``'s default);
* ``bcgng_flow`` -- flow-guided BC-GNG (:class:`~deformjax.perception.flow.FlowPredictor`);
* ``bcgng_flow_pruned`` -- flow-guided with the edge filter (``track-video --motion flow
  --pusher-contact off``);
* ``bcgng_flow_contact_snap_pruned`` -- the same with the flow wrapped in
  :class:`~deformjax.perception.contact.PusherContact` (nodes predicted inside the pusher's ball
  or the rod's column above it moved out and onto the mask, and nodes farther than
  ``--snap-tolerance-px`` from the mask moved to it; what ``track-video --motion flow`` runs);
* on request (``--methods``): ``bcgng_flow_pruned_carried`` (the edges dropped from the carried
  graph too, ``prune_carried=True``), ``bcgng_flow_snap`` and ``bcgng_flow_snap_pruned`` (the
  flow's ``snap`` option: a node the flow leaves off the new mask moves to the nearest object
  pixel) and ``bcgng_flow_contact_pruned`` (the contact constraint without any snap).

Scores at the deepest press (the finger's lowest tracked frame), by
:func:`~deformjax.evaluation.tracking.on_object_fraction`: the fraction of nodes and of edge
midpoints on the object, against the label polygon with the fingertip disc removed where the
recording has labels (plasticine) and against the segmentation itself (every recording; the
sponge has no labels); beside them the number of edges, the coverage (mean distance from the
reference's pixels to the nearest node, px), the minimum over the scored frames of the
edge-midpoint fraction against the segmentation, the number of edges with any pixel along them
off the segmentation (``edges_off_segmentation_anywhere_at_deepest``), and the loop closure
(RMS node displacement between the first and the last tracked frame, px; meaningful on the
sponge, which springs back) and, with ``--cycle``, the cycle consistency (track forward, then
backward from the last graph with the frames reversed; RMS distance of each node from where it
started, px, as ``experiments/bench_correspondence.py`` scores it).
Target: >= 0.95 nodes and edge midpoints on the
object at the deepest press, every recording.

    python experiments/bench_on_object.py [--recordings sponge_shortside ...] [--step 2] \
        [--methods ...] [--cycle] [--masks-cache runs/on_object_masks]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from deformjax import perception
from deformjax.evaluation import tracking as S

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real"
RECORDINGS = (
    "plasticine_centre",
    "plasticine_longside",
    "plasticine_shortside",
    "sponge_shortside",
)
METHODS = (
    "bcgng",
    "bcgng_pruned",
    "bcgng_flow",
    "bcgng_flow_pruned",
    "bcgng_flow_contact_snap_pruned",
)
EXTRA = (
    "bcgng_flow_pruned_carried",
    "bcgng_flow_snap",
    "bcgng_flow_snap_pruned",
    "bcgng_flow_contact_pruned",
)


def _roi(rec) -> tuple[int, int, int, int]:
    """The recording's ROI as the real preset places it (``real_recordings.label_roi``)."""
    from deformjax.pipeline.real_recordings import label_roi

    return label_roi(rec)


def _scores(ref, pos, nm, adj) -> dict:
    nodes, mids = S.on_object_fraction(ref, pos, nm, adj)
    return {
        "nodes": round(nodes, 4),
        "edge_midpoints": round(mids, 4),
        "coverage_px": round(S.coverage(ref, pos, nm), 2),
    }


def _crossing_edges(mask, pos, nm, adj) -> int:
    """The edges at the deepest press with a point off ``mask`` anywhere along them (sampled
    every pixel; the edge filter samples 3 points, so a long edge across a slit whose 3 points
    land on the lobes stays)."""
    a, b = np.nonzero(np.triu(adj & nm[:, None] & nm[None, :], 1))
    crossing = 0
    for i, j in zip(a, b, strict=True):
        n = max(2, int(np.ceil(np.linalg.norm(pos[i] - pos[j]))) + 1)
        pts = pos[i] + np.linspace(0.0, 1.0, n)[:, None] * (pos[j] - pos[i])
        crossing += int(not S._inside(mask, pts[1:-1]).all()) if n > 2 else 0
    return crossing


def _off_nodes(mask, pos, nm, rec, t, qe_px) -> dict:
    """The active nodes off the segmentation, by where they are: ``under_finger`` (within the
    ball's radius + 2 QE_max of its centre, or above it within that half-width: the rod) or
    ``elsewhere`` (left in the background where the surface moved away)."""
    off = nm & ~S._inside(mask, pos)
    fx, fy = rec.finger_xy_px[t]
    reach = rec.finger_radius_px + 2.0 * qe_px
    dx, dy = pos[:, 0] - fx, pos[:, 1] - fy
    finger = (np.hypot(dx, dy) < reach) | ((np.abs(dx) < reach) & (dy < 0))
    return {"under_finger": int((off & finger).sum()), "elsewhere": int((off & ~finger).sum())}


def _masks(name, rec, frames, ids, args):
    """The graph-cut masks of the tracked frames, read from (or written to) ``--masks-cache``."""
    from deformjax.perception.graphcut import GraphCutSegmenter

    path = (
        Path(args.masks_cache) / f"{name}_{args.frames}_{args.step}.npz"
        if args.masks_cache
        else None
    )
    if path is not None and path.is_file():
        with np.load(path) as z:
            masks = np.unpackbits(z["packed"], axis=-1)[..., : rec.shape[1]].astype(bool)
        return list(masks), 0.0
    t0 = time.perf_counter()
    seg = GraphCutSegmenter.from_roi(frames[0], _roi(rec))
    masks = [seg(f) for f in frames]
    seconds = time.perf_counter() - t0
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, packed=np.packbits(np.stack(masks), axis=-1))
    return masks, seconds


def _predictor(method, frames, masks, pusher_xy, radius_px, args):
    from deformjax.perception.contact import PusherContact
    from deformjax.perception.flow import FlowPredictor

    if "flow" not in method:
        return None
    flow = FlowPredictor(frames, masks=masks, snap="flow_snap" in method)
    if "contact" not in method:
        return flow
    return PusherContact(
        flow,
        pusher_xy,
        radius_px,
        masks=masks if "snap" in method else None,
        snap_tolerance_px=args.snap_tolerance_px,
    )


def run(name: str, args) -> dict:
    import jax

    from deformjax import gng
    from deformjax.io.real import iter_frames, read_real, scored_label_mask
    from deformjax.perception.pusher import track_pusher
    from deformjax.perception.segmentation import MaskEdgeFilter

    rec = read_real(Path(args.real) / name)
    T_video = min(rec.num_frames, args.frames)
    ids = list(range(0, T_video, args.step))
    if ids[-1] != T_video - 1:
        ids.append(T_video - 1)
    wanted = set(ids)
    frames = [f for i, f in enumerate(iter_frames(rec, 0, T_video)) if i in wanted]
    masks, t_seg = _masks(name, rec, frames, ids, args)
    if rec.finger_xy_px is not None:
        pusher_xy, radius_px = rec.finger_xy_px[ids], rec.finger_radius_px
    else:
        found = track_pusher(frames)
        pusher_xy, radius_px = found.xy_px, found.radius_px
    cloud = [perception.silhouette_points(m, max_points=args.max_points) for m in masks]
    points, pmask = np.stack([c[0] for c in cloud]), np.stack([c[1] for c in cloud])
    deepest = int(np.argmax(rec.finger_xy_px[ids, 1])) if rec.finger_xy_px is not None else 0
    label = scored_label_mask(rec, ids[deepest]) if rec.labels_px is not None else None
    cfg = gng.Config.thesis("bcgng", qe_max=args.qe_max_px, capacity=args.capacity)
    out = {"deepest_frame": ids[deepest], "segmentation_seconds": round(t_seg, 1), "methods": {}}
    for method in args.methods:
        flow = _predictor(method, frames, masks, pusher_xy, radius_px, args)
        edges = MaskEdgeFilter(masks) if "pruned" in method else None
        t1 = time.perf_counter()
        states, _ = gng.track(
            points,
            pmask,
            cfg,
            jax.random.key(args.seed),
            predicted=flow,
            edge_filter=edges,
            prune_carried="carried" in method,
        )
        pos, nm, adj = (
            np.asarray(a) for a in (states.positions, states.node_mask, states.adjacency)
        )
        row = {"seconds": round(time.perf_counter() - t1, 1)}
        if label is not None:
            row["vs_labels"] = _scores(label, pos[deepest], nm[deepest], adj[deepest])
        row["vs_segmentation"] = _scores(masks[deepest], pos[deepest], nm[deepest], adj[deepest])
        mids_all = [
            S.on_object_fraction(masks[t], pos[t], nm[t], adj[t])[1] for t in range(len(ids))
        ]
        row["vs_segmentation"]["edge_midpoints_min_over_frames"] = round(float(np.min(mids_all)), 4)
        if rec.finger_xy_px is not None:
            row["nodes_off_segmentation"] = _off_nodes(
                masks[deepest], pos[deepest], nm[deepest], rec, ids[deepest], args.qe_max_px
            )
        row["loop_closure_px"] = round(S.rms_displacement(pos[0], pos[-1], nm[0], nm[-1]), 2)
        if args.cycle:
            back_flow = _predictor(
                method, frames[::-1], masks[::-1], pusher_xy[::-1], radius_px, args
            )
            back_edges = MaskEdgeFilter(masks[::-1]) if "pruned" in method else None
            last = jax.tree_util.tree_map(lambda a: a[-1], states)
            back, _ = gng.track(
                points[::-1],
                pmask[::-1],
                cfg,
                jax.random.key(args.seed + 1),
                init=last,
                predicted=back_flow,
                edge_filter=back_edges,
                prune_carried="carried" in method,
            )
            row["cycle_px"] = round(
                S.rms_displacement(
                    pos[0], np.asarray(back.positions[-1]), nm[0], np.asarray(back.node_mask[-1])
                ),
                2,
            )
        if hasattr(flow, "pushed"):
            row["nodes_pushed_at_deepest"] = flow.pushed.get(deepest, 0)
            row["nodes_snapped_at_deepest"] = flow.snapped.get(deepest, 0)
        row["edges_at_deepest"] = int(np.triu(adj[deepest], 1).sum())
        row["edges_off_segmentation_anywhere_at_deepest"] = _crossing_edges(
            masks[deepest], pos[deepest], nm[deepest], adj[deepest]
        )
        row["nodes_at_deepest"] = int(nm[deepest].sum())
        if edges is not None:
            row["edges_dropped_at_deepest"] = edges.dropped.get(deepest, 0)
        out["methods"][method] = row
        if args.png:
            _png(
                Path(args.png) / f"{name}_{method}.png",
                frames[deepest],
                masks[deepest],
                label,
                pos[deepest],
                nm[deepest],
                adj[deepest],
            )
    return out


def _png(path, rgb, mask, label, pos, nm, adj) -> None:
    """The deepest frame cropped to the object: segmentation outline green, label outline blue,
    edges yellow (red where the midpoint is off the reference), nodes white (red: off)."""
    import cv2

    ref = label if label is not None else mask
    vis = np.ascontiguousarray(rgb.copy())
    for m, colour in ((mask, (0, 255, 0)), (label, (0, 128, 255))):
        if m is not None:
            cs, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(vis, cs, -1, colour, 1)
    for a, b in zip(*np.nonzero(np.triu(adj, 1)), strict=True):
        mid = S._inside(ref, 0.5 * (pos[a : a + 1] + pos[b : b + 1]))[0]
        pa, pb = (tuple(np.round(pos[i]).astype(int).tolist()) for i in (a, b))
        cv2.line(vis, pa, pb, (255, 255, 0) if mid else (255, 0, 0), 1)
    on = S._inside(ref, pos)
    for i in np.flatnonzero(nm):
        cv2.circle(
            vis,
            tuple(np.round(pos[i]).astype(int).tolist()),
            2,
            (255, 255, 255) if on[i] else (255, 0, 0),
            -1,
        )
    ys, xs = np.nonzero(mask)
    crop = vis[max(0, ys.min() - 20) : ys.max() + 20, max(0, xs.min() - 20) : xs.max() + 20]
    crop = cv2.resize(crop, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(crop, cv2.COLOR_RGB2BGR))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--real", default=str(REAL), help="folder of real recordings")
    ap.add_argument("--recordings", nargs="*", default=list(RECORDINGS))
    ap.add_argument("--frames", type=int, default=100, help="video frames (from frame 0)")
    ap.add_argument("--step", type=int, default=2, help="track every n-th frame (and the last)")
    ap.add_argument("--qe-max-px", type=float, default=8.0)
    ap.add_argument("--capacity", type=int, default=256)
    ap.add_argument("--max-points", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--methods", nargs="*", default=list(METHODS), choices=(*METHODS, *EXTRA))
    ap.add_argument(
        "--snap-tolerance-px",
        type=float,
        default=None,
        help="the contact variants' tolerant snap: nodes farther than this from the mask move "
        "(default: track-video's, CONTACT_SNAP_X_QE = 0.25 x QE_max)",
    )
    ap.add_argument("--cycle", action="store_true", help="also track backward: cycle consistency")
    ap.add_argument("--masks-cache", default=None, help="folder to keep the segmentation in")
    ap.add_argument("--png", default=None, help="folder for overlays of the deepest press")
    args = ap.parse_args(argv)
    if args.snap_tolerance_px is None:
        from deformjax.commands.track_video import CONTACT_SNAP_X_QE

        args.snap_tolerance_px = CONTACT_SNAP_X_QE * args.qe_max_px
    if not Path(args.real).is_dir():
        raise SystemExit(f"bench_on_object: no real recordings at {args.real}")
    report = {
        "settings": {k: v for k, v in vars(args).items() if k != "real"},
        "target_on_object": 0.95,
        "recordings": {},
    }
    for name in args.recordings:
        report["recordings"][name] = run(name, args)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()

"""Scores of the real preset's graphs against the contour labels, in full-resolution pixels.

The tracks of ``deformjax reproduce --preset real`` (:mod:`deformjax.pipeline.real`) are in the
pixels of frames resized by the recording's scale (:func:`recording_preset`); :func:`to_full_px`
maps them back to the labels' pixels (the recording's own, "full resolution"). For each labelled
recording :func:`label_frames` gathers the labels of the tracked frames (polygon, scored mask with
the fingertip disc removed, contour points) and the tracked graph, :func:`graph_series` scores a
graph sequence against them (:mod:`deformjax.evaluation.real`: the outline's contour distance, the
IoU of the graph's own silhouette and of the carried shape, labels carried per point),
:func:`prediction_scores` a prediction, and :func:`score_recording` puts together every series the
report shows (tracked, predicted, "nothing moves", the flow floor). :func:`loop_closure_px` and
:func:`contour_against_tracks` are the label-free scores of a recording without labels;
:func:`seed_spread` sets each ensemble seed's free run beside the tracking, label-free too.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from deformjax.evaluation.real import Carry

if TYPE_CHECKING:
    from deformjax.pipeline.real_preset import RealPreset


OUTLINE_RADIUS_X_QE = 1.5
"""The graph's outline is that of its silhouette with discs of this x QE_max around the nodes
(:func:`~deformjax.evaluation.tracking.graph_silhouette`). The nodes of the silhouette's rim sit
inside it by about a quantisation distance and the outline between them is scalloped inward, so
discs of QE_max leave it short; 1.5 was chosen on frame 0 of the training presses, against
1.0 and 2.0 (``docs/real_recordings.md``)."""


CARRY_SMOOTHING_X_QE2 = 5.0
"""Points given on frame 0 (the outline of frame 0's mask, the frame-0 labels) are carried by
the thin-plate spline of the nodes' displacements (:func:`~deformjax.evaluation.real.carry`,
``Carry("thin_plate")``) with a smoothing of this x QE_max squared (px squared at the scored
resolution; the spline's smoothing scales with the square of the image scale, so a multiple of
QE_max squared means the same at any resolution). Chosen on the tracked graphs of the training
presses (plasticine_longside, plasticine_shortside) by the carried shape's IoU and outline
distance, against 0, 0.05, 0.5, 15 and 50 x QE_max squared and against the inverse-distance
weights of the 4 nearest nodes (``docs/real_recordings.md``). The same scheme carries every
graph scored: predicted, tracked and "nothing moves" (whose nodes do not move, so its carried
shape is frame 0's mask under any scheme)."""


def carry_scheme(tracks, preset: RealPreset) -> Carry:
    """The :class:`~deformjax.evaluation.real.Carry` of a track's graphs in full-resolution px
    (:data:`CARRY_SMOOTHING_X_QE2`; the track's ``qe_max`` is in its own pixels)."""
    qe_full = float(tracks.extra["qe_max"]) / preset.scale
    return Carry("thin_plate", smoothing_px2=CARRY_SMOOTHING_X_QE2 * qe_full**2)


ROD_X_RADIUS = 0.5
"""The pusher's rod is this x its ball's radius wide (the width
:class:`~deformjax.perception.graphcut.GraphCutSegmenter` cuts out above the ball): the carried
silhouette leaves the ball and the rod out, as pixels the object cannot occupy."""


def recording_preset(preset: RealPreset, rec) -> RealPreset:
    """The preset as it applies to the recording ``rec``: its ``scale`` is the scale of a
    recording as wide as the dataset's (:data:`~deformjax.io.real.REFERENCE_WIDTH_PX`), and a
    wider or narrower recording is resized to the same tracked width (644 px at the default
    scale), so that the tracks of a run are in pixels of one size, the flow's reach, the
    segmentation's margins and the budget stay those the preset was chosen at, and a model
    trained on one recording's pixels is rolled out on another's in the same units. Except that
    a recording narrower than the tracked width is never enlarged (enlarging adds no detail and
    costs a full-width recording's time): it is tracked at its own width (scale 1), in pixels
    of another size; the report names the tracked widths where they differ, and the prediction
    is not made from tracks of different widths
    (:func:`~deformjax.pipeline.real_recordings.mixed_widths_note`). Every function of this
    module takes the recording's preset."""
    import dataclasses

    from deformjax.io.real import REFERENCE_WIDTH_PX

    scale = min(1.0, preset.scale * REFERENCE_WIDTH_PX / rec.frame_size[0])
    return preset if scale == preset.scale else dataclasses.replace(preset, scale=scale)


def resize_to_tracked(image: np.ndarray, scale: float) -> np.ndarray:
    """``image [H, W, ...]`` resized by ``scale`` on both axes for tracking (``cv2.INTER_AREA``),
    ``round(W * scale) x round(H * scale)`` pixels. The resize is given the scale, not the
    size: OpenCV then maps tracked pixel ``i`` to the full-resolution span
    ``[i / scale, (i + 1) / scale)`` on each axis, which :func:`to_full_px` inverts with one
    scale. Given the rounded size it would use each axis' own ratio (1920x1080 tracked at
    644x362: 644/1920 across, 362/1080 down), and one scale would be up to 0.7 px off at the
    bottom edge."""
    import cv2

    return cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)


def to_full_px(xy, scale: float) -> np.ndarray:
    """Pixel positions ``[..., 2]`` in the tracked frames (resized by ``scale`` on both axes,
    :func:`resize_to_tracked`) as full-resolution pixels. Pixel centres sit at integer
    coordinates, so the map is affine, not a plain division: a tracked pixel ``i`` covers the
    full-resolution span ``[i / scale, (i + 1) / scale)``, whose centre is
    ``(i + 0.5) / scale - 0.5`` (half a full pixel off ``i / scale`` at scale 0.5)."""
    return (np.asarray(xy, np.float64) + 0.5) / scale - 0.5


def to_tracked_px(xy, scale: float) -> np.ndarray:
    """The inverse of :func:`to_full_px`: full-resolution pixel positions in the tracked frames."""
    return (np.asarray(xy, np.float64) + 0.5) * scale - 0.5


def kept_frames(rec, step: int) -> np.ndarray:
    """Video frame indices tracked: every ``step``-th one."""
    return np.arange(0, rec.num_frames, step)


def contact_nodes(tracks) -> tuple[np.ndarray, np.ndarray, float]:
    """``(xy [T,C,2], valid [T,C], contact_radius)`` of a 2-D track file (NaN radius where the
    file states none)."""
    return (
        np.asarray(tracks.fingertips)[..., :2],
        np.asarray(tracks.fingertip_valid),
        np.nan if tracks.contact_radius is None else float(tracks.contact_radius),
    )


def pusher_px(rec, tracks, preset: RealPreset, ids) -> np.ndarray | None:
    """``[len(ids), 2]`` the pusher's centre at the tracked frames in full-resolution pixels: the
    recording's ``finger_position.txt``, else the track file's contact node, else ``None``."""
    if rec.finger_xy_px is not None:
        return rec.finger_xy_px[ids]
    xy, _, _ = contact_nodes(tracks)
    return None if xy.shape[1] == 0 else to_full_px(xy[: len(ids), 0], preset.scale)


def loop_closure_px(tracks, preset: RealPreset) -> float:
    """Loop closure of a track (:func:`~deformjax.evaluation.tracking.rms_displacement`, last
    frame against the first) in full-resolution pixels: the label-free score of a recording
    without labels (the sponge springs back)."""
    from deformjax.evaluation.tracking import rms_displacement

    pos, nm = np.asarray(tracks.positions, np.float64), np.asarray(tracks.node_mask)
    return rms_displacement(pos[-1], pos[0], nm[-1], nm[0]) / preset.scale


def contour_against_tracks(
    tracks, preset: RealPreset, predicted=None, others: dict | None = None
) -> dict[str, float]:
    """For a recording without labels: the mean over frames 1..T-1 of the contour distance (full-
    resolution px) from "nothing moves" and (when given, ``[T,M,2]`` in the track's pixels) the
    prediction to the tracked graph's outline; ``others`` (name -> ``[T,M,2]``), scored under
    their names against the same outlines, drawn once. A label-free comparison: the tracking is
    not ground truth, so this says how far a prediction strays from it, not how right it is.
    The per-frame series: :func:`against_tracks_series`."""
    return series_means(against_tracks_series(tracks, preset, predicted, others))


def series_means(series: dict[str, np.ndarray]) -> dict[str, float]:
    """The mean over frames 1..T-1 of each of :func:`against_tracks_series`' series (NaN
    frames left out; NaN where none is left)."""
    return {
        name: float(np.nanmean(d[1:])) if np.isfinite(d[1:]).any() else float("nan")
        for name, d in series.items()
    }


def against_tracks_series(
    tracks, preset: RealPreset, predicted=None, others: dict | None = None
) -> dict[str, np.ndarray]:
    """:func:`contour_against_tracks`' distances frame by frame: name -> ``[T]`` (full-resolution
    px; NaN on a frame where either graph has no outline)."""
    from deformjax.evaluation import real as E
    from deformjax.evaluation.tracking import frozen_graph

    to_full = 1.0 / preset.scale
    pos = to_full_px(tracks.positions, preset.scale)
    nm, adj = np.asarray(tracks.node_mask), np.asarray(tracks.adjacency)
    radius = OUTLINE_RADIUS_X_QE * float(tracks.extra["qe_max"]) * to_full
    shape = tuple(int(np.ceil(v)) + 1 for v in pos[nm].max(axis=0)[::-1] + 4 * radius)
    outlines = [E.graph_outline(pos[t], nm[t], adj[t], shape, radius) for t in range(len(pos))]
    held_pos, held_mask = frozen_graph(pos, nm)
    given = {"predicted": predicted} if predicted is not None else {}
    graphs = {"nothing_moves": held_pos}
    for name, prediction in {**given, **(others or {})}.items():
        pred = to_full_px(prediction, preset.scale)
        graphs[name] = np.concatenate([pred, held_pos[:, pred.shape[1] :]], axis=1)
    out = {}
    for name, p in graphs.items():
        d = np.full(len(p), np.nan)
        for t in range(len(p)):
            outline = E.graph_outline(p[t], nm[0], adj[0], shape, radius)
            if outline and outlines[t]:  # a graph with no outline on a frame leaves it out
                d[t] = E.contour_distance(outline, outlines[t])
        out[name] = d
    return out


class LabelFrames(NamedTuple):
    """What scoring a graph sequence against one recording's labels needs, on its tracked frames
    in full-resolution pixels (:func:`label_frames`)."""

    ids: np.ndarray  # [T] video frame of each tracked frame
    polygons: list  # [T] label polygon [P,2]
    masks: list  # [T] scored label mask (None: the polygon self-crosses)
    labels: np.ndarray  # [T,P,2] label points
    order: np.ndarray  # [P] the label polygon's vertex order
    discs: list  # [T] the pusher's disc (cx, cy, r) or None
    finger: np.ndarray | None  # [T,2] the pusher's centre
    positions: np.ndarray  # [T,M,2] the tracked graph
    node_mask: np.ndarray  # [T,M]
    adjacency: np.ndarray  # [T,M,M]
    radius: float  # the outline's disc radius (px)
    shape: tuple[int, int]
    outline0: list | None = None  # frame 0's object mask's outline [K,2] (None: not given)
    carry: Carry = Carry()  # how points given on frame 0 follow the graph's motion


def label_frames(rec, preset: RealPreset, tracks, mask0=None) -> LabelFrames:
    """The :class:`LabelFrames` of a labelled recording and its track (and, where given, frame
    0's object mask ``mask0`` in the tracks' pixels: :func:`mask0_stage`)."""
    from deformjax.evaluation import real as E
    from deformjax.io.real import label_polygon

    ids = kept_frames(rec, preset.step)[: tracks.num_frames]
    to_full = 1.0 / preset.scale
    polys = [label_polygon(rec, int(t)) for t in ids]
    first = rec.labels_px[0]
    centre = first.mean(axis=0)
    order = np.argsort(np.arctan2(first[:, 1] - centre[1], first[:, 0] - centre[0]), kind="stable")
    finger = pusher_px(rec, tracks, preset, ids)
    discs = [None] * len(ids) if finger is None else [(*xy, rec.finger_radius_px) for xy in finger]
    masks = [E.scored_mask(poly, rec.shape, disc) for poly, disc in zip(polys, discs, strict=True)]
    return LabelFrames(
        ids=ids,
        polygons=polys,
        masks=masks,
        labels=rec.labels_px[ids],
        order=order,
        discs=discs,
        finger=finger,
        positions=to_full_px(tracks.positions, preset.scale),
        node_mask=np.asarray(tracks.node_mask),
        adjacency=np.asarray(tracks.adjacency),
        radius=OUTLINE_RADIUS_X_QE * float(tracks.extra["qe_max"]) * to_full,
        shape=rec.shape,
        # frame 0's mask, resized to the labels' full resolution, outlined along its pixel edges
        outline0=None if mask0 is None else E.mask_edge_outline(mask0, rec.shape) or None,
        carry=carry_scheme(tracks, preset),
    )


def pusher_cut(lf: LabelFrames, t: int) -> np.ndarray | None:
    """``bool [H,W]`` the pusher's ball and rod at tracked frame ``t`` (:data:`ROD_X_RADIUS`):
    the pixels a carried shape leaves out, the object cannot be there (``None``: no pusher)."""
    from deformjax.evaluation import real as E

    disc = lf.discs[t]
    return None if disc is None else E.pusher_pixels(lf.shape, disc, ROD_X_RADIUS * disc[2])


def scored_shapes(lf: LabelFrames, positions, node_mask, frames) -> list:
    """The outline (``[K,2]`` contours, full-resolution px) of the shape each of ``frames``
    (tracked-frame indices) is scored on: frame 0's mask carried by the graph
    ``positions [T,M,2]`` by ``lf.carry``, minus :func:`pusher_cut` (what
    :func:`graph_series` scores; empty lists where ``lf`` has no frame-0 mask)."""
    from deformjax.evaluation import real as E

    if lf.outline0 is None:
        return [[] for _ in frames]
    carried = E.carry_contours(positions, node_mask, lf.outline0, lf.carry)
    return [
        E.shape_outline(E.carried_shape(carried[k], lf.shape, pusher_cut(lf, k))) for k in frames
    ]


def graph_series(lf: LabelFrames, positions, node_mask, adjacency) -> dict[str, np.ndarray]:
    """Per-frame scores of a graph sequence (full-resolution px) against the labels:
    :func:`~deformjax.evaluation.real.graph_scores` (its outline's ``contour_px``, its
    silhouette's ``iou``, ``per_point_px``) and, where ``lf`` has frame 0's mask, the carried
    silhouette's (:func:`~deformjax.evaluation.real.carried_silhouette_scores`: frame 0's mask
    carried by the graph's motion) ``shape_contour_px`` and ``shape_iou``; points given on frame
    0 follow the graph's motion by ``lf.carry`` (:func:`carry_scheme`)."""
    from deformjax.evaluation import real as E

    args = (lf.polygons, lf.masks, lf.shape)
    out = E.graph_scores(positions, node_mask, adjacency, *args, lf.radius, lf.labels, how=lf.carry)
    if lf.outline0 is not None:
        shape = E.carried_silhouette_scores(
            positions, node_mask, lf.outline0, *args, lambda t: pusher_cut(lf, t), how=lf.carry
        )
        out.update({f"shape_{k}": v for k, v in shape.items()})
    return out


def prediction_scores(lf: LabelFrames, preset: RealPreset, predicted) -> dict[str, np.ndarray]:
    """Per-frame scores of a prediction ``[T,M',2]`` (the track's pixels; its first M' slots,
    the rest held at frame 0 unused) with frame 0's node mask and edges, the graph it started
    from."""
    from deformjax.evaluation.tracking import frozen_graph

    held_pos, _ = frozen_graph(lf.positions, lf.node_mask)
    pred = to_full_px(predicted, preset.scale)
    pred = np.concatenate([pred, held_pos[:, pred.shape[1] :]], axis=1)  # slots cut: unused
    T = len(lf.ids)
    return graph_series(
        lf, pred, np.repeat(lf.node_mask[:1], T, axis=0), np.repeat(lf.adjacency[:1], T, axis=0)
    )


def deepest_index(lf: LabelFrames) -> int:
    """The tracked frame of the deepest press: where the pusher is farthest from its frame-0
    place, else (no pusher seen) where the labels are farthest from frame 0's."""
    from deformjax.evaluation import real as E

    if lf.finger is not None:
        return E.deepest_frame(lf.finger)
    moved = np.linalg.norm(lf.labels - lf.labels[:1], axis=-1).mean(axis=1)
    return int(np.argmax(moved))


def score_recording(
    rec, preset: RealPreset, tracks, flow_carried, predicted=None, mask0=None, kinematic=None
) -> dict:
    """Per-frame series and summaries of one labelled recording: the tracked graph, "nothing
    moves", the flow floor and (when given, ``[T,M,2]`` in the track's pixels) the prediction and
    the ``kinematic`` baseline (:func:`~deformjax.pipeline.real_dynamics.kinematic_prediction`),
    all in full-resolution pixels on the tracked frames; given frame 0's object mask ``mask0`` (the
    tracks' pixels), each graph's carried shape too (:func:`graph_series`)."""
    from deformjax.evaluation import real as E
    from deformjax.evaluation.tracking import frozen_graph

    lf = label_frames(rec, preset, tracks, mask0)
    pos, nm, adj, T = lf.positions, lf.node_mask, lf.adjacency, len(lf.ids)
    held_pos, held_mask = frozen_graph(pos, nm)
    held_adj = np.repeat(adj[:1], T, axis=0)
    carried = (lf.masks, lf.shape, lf.discs)
    series = {
        "tracked": graph_series(lf, pos, nm, adj),
        "nothing_moves": graph_series(lf, held_pos, held_mask, held_adj),
        "flow_floor": E.points_scores(flow_carried[lf.ids], lf.labels, lf.order, *carried),
        "labels_held": E.points_scores(
            np.repeat(lf.labels[:1], T, axis=0), lf.labels, lf.order, *carried
        ),
    }
    if predicted is not None:
        series["predicted"] = prediction_scores(lf, preset, predicted)
    if kinematic is not None:
        series["kinematic"] = prediction_scores(lf, preset, kinematic)
    deepest = deepest_index(lf)
    ids = lf.ids
    return {
        "frames": ids.tolist(),
        "deepest_index": int(deepest),
        "deepest_frame": int(ids[deepest]),
        "series": {k: {n: v.tolist() for n, v in s.items()} for k, s in series.items()},
        "summary": {k: E.summarise(s, deepest) for k, s in series.items()},
    }


STRAY_FACTOR = 2.0
"""A seed whose free run lies more than this x the seeds' median RMS distance from the tracked
nodes is named in the report (:func:`seed_spread`): with two training presses one seed's model
can fail where the others do not (``docs/real_recordings.md``, "Eighth round")."""


def seed_spread(tracks, preset: RealPreset, seed_rollouts, seeds) -> dict:
    """Each ensemble seed's free run (``seed_rollouts``, ``[T, M, 2]`` in the track's pixels,
    seeds ``seeds``) beside the tracked graph of the same press, label-free, in full-resolution
    px: the RMS distance of its nodes from the same tracked nodes (frame 0's nodes, mean over
    frames 1..T-1), the mean contour distance to the tracked outline
    (:func:`contour_against_tracks`), the mean displacement of frame 0's nodes at the last
    frame (the tracked graph's beside it), and the seeds that stray (RMS distance above
    :data:`STRAY_FACTOR` x the seeds' median; with fewer than three seeds none is named, since
    two seeds' median lies between them: ``strays`` is then ``None``). The tracking is not
    ground truth: this shows how the seeds disagree, not which is right. Frame 0's nodes still
    tracked at the last frame give the displacements."""
    nm = np.asarray(tracks.node_mask)
    pos = to_full_px(tracks.positions, preset.scale)
    kept = nm[0] & nm[-1]  # absent slots hold no position

    def last_frame_displacement(p, keep):
        return float(np.linalg.norm(p[-1, keep] - p[0, keep], axis=-1).mean())

    seeds = [int(s) for s in seeds]
    contours = contour_against_tracks(
        tracks, preset, others=dict(zip(map(str, seeds), seed_rollouts))
    )
    rows = []
    for seed, rollout in zip(seeds, seed_rollouts):
        pred = to_full_px(rollout, preset.scale)
        M = pred.shape[1]
        both = nm[0, :M][None] & nm[1:, :M]  # frame 0's nodes still tracked
        sq = np.sum((pred[1:] - pos[1:, :M]) ** 2, axis=-1)
        rms = [np.sqrt(sq[t][both[t]].mean()) for t in range(len(sq)) if both[t].any()]
        rows.append(
            {
                "seed": seed,
                "rmse_to_tracked_px": float(np.mean(rms)) if rms else float("nan"),
                "contour_to_tracked_px": contours[str(seed)],
                "last_frame_displacement_px": last_frame_displacement(pred, kept[:M]),
            }
        )
    rmse = np.array([r["rmse_to_tracked_px"] for r in rows], float)
    median = float(np.nanmedian(rmse)) if np.isfinite(rmse).any() else float("nan")
    return {
        "seeds": rows,
        "tracked_last_frame_displacement_px": last_frame_displacement(pos, kept),
        "median_rmse_to_tracked_px": median,
        "stray_factor": STRAY_FACTOR,
        "strays": [r["seed"] for r, d in zip(rows, rmse) if d > STRAY_FACTOR * median]
        if len(rows) >= 3
        else None,
    }

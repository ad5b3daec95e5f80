"""Image motion for flow-guided tracking: where did each node's material go between two frames?

Beyond the thesis (Section 4.5: its graphs follow the silhouette, not the material). Before each
continual frame's ADAPTATION, ``gng.track(..., predicted=FlowPredictor(...))`` moves every node
by the dense optical flow between the previous and the new frame, sampled at the node's pixel;
ADAPTATION then corrects the nodes onto the new cloud. ``deformjax.gng`` stays arrays only: this
module turns images into the predicted node positions ``[M, D]`` it takes.

How the code is organised:

* :mod:`deformjax.perception.flow_field` -- the dense flow on the object between two frames
  (:class:`FlowField`, :func:`optical_flow`, :func:`object_frame`, :func:`object_flow`, the
  forward-backward check :func:`flow_reliable`).
* :mod:`deformjax.perception.carry` -- one frame's prediction from arrays: the nodes moved by a
  flow field (:func:`carry_pixels` for 2-D graphs in pixels, :func:`carry_points` for 3-D ones
  in camera-frame metres, on the depth surface :func:`surface_depth`), the nodes without a
  reliable motion filled from their neighbours (:func:`fill_from_neighbours`).
* this module -- :class:`FlowPredictor`, the ``predicted(t, state)`` callback of ``gng.track``
  over a recording's frames (and masks, depths), with the reliable fraction of every frame
  recorded; :class:`MaskLog` keeps a segmenter's masks for it, :class:`InOrder` reads its
  sources. Its motion is measured against a keyframe: each node's anchor (where it was on the
  keyframe) carried by the flow from the keyframe to the new frame, when that flow passes the
  same checks and has moved the node at most ``KEYFRAME_MAX_PX``; the chained flow (previous
  frame to new frame) for the others. A new keyframe is taken when fewer than
  ``KEYFRAME_MIN_RELIABLE`` of the nodes pass. Every public name of the two modules above is
  importable from here too.

Two departures for 3-D graphs (:data:`DEFAULT_KEYFRAMES`, :data:`DEFAULT_ADAPTATION_KEPT`;
options for 2-D ones), for material that is still or comes back (measured on the synthetic world
with ground-truth material motion, ``experiments/flow_attribution.py``,
``docs/flow_tracking.md``): the motion is measured against a keyframe rather than only chained
frame to frame, so a node the finger covered while its material moved and came back returns
onto it once seen again (chained, the motion it missed is lost for good), and a 3-D prediction
keeps none of ADAPTATION (``adaptation_kept="none"``, :data:`DEFAULT_ADAPTATION_KEPT`):
ADAPTATION corrects the graph ``track`` returns for each frame, while the flow alone says where
each node's material went. Per-frame flow noise on still material does not random-walk the nodes
either way on the synthetic world (its drift stays flat between the touches); what accumulated
were the touches' errors.

A third, for the graph each frame returns (:data:`DEFAULT_TRUSTED_CORRECTION`): a 3-D node whose
own flow was trusted keeps none of ADAPTATION's correction (optionally its part along the
surface normal; the answer is a :class:`deformjax.gng.Prediction`, applied by
:mod:`deformjax.gng.guided`): ADAPTATION's pull towards each Voronoi centroid slides trusted
nodes along the surface as much as it corrects them across it, the slide was most of what
separated the returned graph from the flow's own track, and the depth lift has already put a
trusted node on the new frame's surface. Nodes the flow did not measure (covered) are
corrected as the thesis corrects them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from deformjax.perception.carry import (
    FINGERTIP_RADIUS_M,
    LIFTS,
    SURFACE_GATE_M,
    SURFACE_MIN_PIXELS,
    SURFACE_WINDOW_PX,
    _fill_pixels,
    _fill_points,
    _pixel_motion,
    _surface_motion,
    carry_pixels,
    carry_points,
    fill_from_neighbours,
    fingertip_motion,
    project,
    snap_to_mask,
    surface_depth,
    surface_normals,
    view_cosine,
)
from deformjax.perception.flow_field import (
    FARNEBACK_PARAMS,
    FLOW_METHODS,
    FlowField,
    _gray,
    box_around,
    flow_reliable,
    object_flow,
    object_frame,
    optical_flow,
)

__all__ = [
    # the predictor (this module)
    "FlowPredictor",
    "FlowSource",
    "MaskLog",
    "InOrder",
    "KEYFRAME_MIN_RELIABLE",
    "KEYFRAME_MAX_PX",
    "ADAPTATION_KEPT",
    "DEFAULT_ADAPTATION_KEPT",
    "DEFAULT_KEYFRAMES",
    "TRUSTED_CORRECTIONS",
    "DEFAULT_TRUSTED_CORRECTION",
    # the flow field (deformjax.perception.flow_field)
    "FlowField",
    "FLOW_METHODS",
    "FARNEBACK_PARAMS",
    "object_frame",
    "box_around",
    "optical_flow",
    "object_flow",
    "flow_reliable",
    # carrying nodes by it (deformjax.perception.carry)
    "fill_from_neighbours",
    "snap_to_mask",
    "carry_pixels",
    "project",
    "LIFTS",
    "SURFACE_WINDOW_PX",
    "SURFACE_GATE_M",
    "SURFACE_MIN_PIXELS",
    "surface_depth",
    "surface_normals",
    "view_cosine",
    "FINGERTIP_RADIUS_M",
    "fingertip_motion",
    "carry_points",
]

KEYFRAME_MIN_RELIABLE = 0.5
"""A new keyframe is taken when fewer than this fraction of the active nodes pass the checks
against the current one (:class:`FlowPredictor`)."""

KEYFRAME_MAX_PX = 6.0
"""A node whose image motion since the keyframe is larger than this (px) moves by the chained
flow instead: Farneback (3 levels, 15 px window) on a smooth texture starts returning wrong
flows that pass the forward-backward check from about 7 px of motion on."""

ADAPTATION_KEPT = ("normal", "all", "none", "unreliable")
"""What of the last ADAPTATION a prediction starts from (:class:`FlowPredictor`)."""

DEFAULT_ADAPTATION_KEPT = {2: "all", 3: "none"}
DEFAULT_KEYFRAMES = {2: False, 3: True}
""":class:`FlowPredictor`'s ``adaptation_kept`` and ``keyframes`` by the graph's dimension D,
where none is given (``docs/flow_tracking.md``): on the synthetic RGB-D world the keyframe with
none of ADAPTATION kept follows the material better on every object; on the real side-view
recordings (2-D) it closes the loops and cycles better on every recording but leaves more nodes
off the object at the deepest press, so 2-D graphs keep the chained flow and all of
ADAPTATION unless asked."""

TRUSTED_CORRECTIONS = ("normal", "none", "full")
"""What ADAPTATION may change of a node whose own flow was trusted (:class:`FlowPredictor`):
``"normal"``, the component of its correction along the surface normal only (the normals are
handed to ``gng.track`` in a :class:`deformjax.gng.Prediction`); ``"none"``, nothing (the node
stays where the flow put it; zero normals); ``"full"``, all of it (the thesis' update)."""

DEFAULT_TRUSTED_CORRECTION = {2: "full", 3: "none"}
""":class:`FlowPredictor`'s ``trusted_correction`` by the graph's dimension D, where none is
given (``docs/flow_tracking.md``): on the synthetic RGB-D world a trusted node kept where the
flow put it follows the material better than with the normal part of the correction, and that
better than with all of it, on every object; the graph's fit to the cloud (QE) barely differs
between the first two, since the depth lift already puts a trusted node on the new frame's
surface. A side-view silhouette graph fills an area, whose inner nodes have no surface normal,
so 2-D graphs keep all of ADAPTATION."""


class MaskLog:
    """A segmenter that remembers: wraps ``segmenter(rgb, depth) -> mask`` and keeps every mask it
    returns, bit-packed (1 bit a pixel), so that after a one-pass perception (a propagated graph
    cut cannot be asked again out of order) ``log[t]`` is frame t's mask for :class:`FlowPredictor`.
    Other attributes are the wrapped segmenter's."""

    def __init__(self, segmenter):
        self.segmenter = segmenter
        self._packed: list[tuple[np.ndarray, tuple[int, int]]] = []

    def __call__(self, *args, **kwargs):
        mask = np.asarray(self.segmenter(*args, **kwargs), bool)
        self._packed.append((np.packbits(mask), mask.shape))
        return mask

    def __len__(self) -> int:
        return len(self._packed)

    def __getitem__(self, t: int) -> np.ndarray:
        bits, shape = self._packed[t]
        return np.unpackbits(bits, count=shape[0] * shape[1]).reshape(shape).astype(bool)

    def __getattr__(self, name):
        return getattr(self.__dict__["segmenter"], name)


FlowSource = Callable[[int, int], "tuple[FlowField, FlowField | None]"]
"""``flow(t_first, t_second) -> (forward, backward or None)``: a replacement for OpenCV (e.g. the
projected ground-truth motion of a synthetic scene, an "oracle flow")."""


class InOrder:
    """Frame t of a sequence, a callable, or an iterator read in order (the last two kept):
    ``InOrder(rec.frames())(t)``. One reader can feed several callables (colour and depth)."""

    def __init__(self, frames, name: str = "frames"):
        self.name = name
        self.cache: dict[int, np.ndarray] = {}
        self.pinned: set[int] = set()  # frames kept whatever is read later (keyframes)
        if frames is None or callable(frames) or hasattr(frames, "__getitem__"):
            self.get, self.iterator = frames, None
        elif isinstance(frames, Iterable):
            self.get, self.iterator, self.next_t = None, iter(frames), 0
        else:
            raise TypeError(
                f"{name} must be a sequence of images, a callable t -> image or an iterator, "
                f"got {type(frames).__name__}"
            )

    def __call__(self, t: int):
        if self.get is None and self.iterator is None:
            return None
        if t in self.pinned:
            return self.cache[t]
        if self.iterator is None:
            # indexing first: a MaskLog is both indexable (its masks) and callable (a segmenter)
            return self.get[t] if hasattr(self.get, "__getitem__") else self.get(t)
        while self.next_t <= t:
            try:
                self.cache[self.next_t] = next(self.iterator)
            except StopIteration:
                raise ValueError(f"{self.name} ended before frame {t}") from None
            if self.next_t - 2 not in self.pinned:
                self.cache.pop(self.next_t - 2, None)
            self.next_t += 1
        if t not in self.cache:
            raise ValueError(
                f"{self.name} is an iterator, read in order: frame {t} was already dropped; "
                f"pass a sequence (e.g. a list) to predict frames out of order"
            )
        return self.cache[t]

    def pin(self, t: int, keep: bool = True) -> None:
        """Keep frame t (read now) readable whatever is read later, e.g. from a source that
        drops old frames (``keep=False``: let it go)."""
        if keep:
            if t not in self.pinned:
                self.cache[t] = self(t)
                self.pinned.add(t)
            return
        if t in self.pinned:
            self.pinned.discard(t)
            if self.iterator is None or t < self.next_t - 2:
                self.cache.pop(t, None)


class FlowPredictor:
    """``predicted(t, state)`` for ``gng.track``: the nodes of frame t - 1 carried by the image
    motion from frame t - 1 to frame t (see the module docstring).

    Args:
      frames: RGB ``uint8 [H, W, 3]`` frames, as a sequence, a callable ``t -> rgb`` or an
        iterator read in order (``track`` asks for t = 1, 2, ...). Index t is ``track``'s frame t.
      masks: the object masks ``[H, W] bool`` the same way, or ``None``: a node whose carried
        pixel leaves the new frame's mask moves with its neighbours instead.
      depths, intrinsics, depth_scale: for 3-D graphs (RGB-D, camera-frame metres): aligned
        ``uint16`` depth frames, the 3x3 camera matrix and metres per depth unit.
      method: ``"farneback"`` (default) or ``"dis"``.
      margin_px: the flow is computed on the nodes' bounding box plus this margin.
      backward_check: run the backward flow too, for the forward-backward check (twice the
        cost; without it only the crop and the mask decide which flow to trust).
      object_window_px: with masks, the flow is averaged over the object's pixels in a window
        of this size (:func:`object_flow`), so silhouette nodes move with the material and not
        with the background beside them; 1 turns it off.
      scale: compute the flow on the crop resized by this factor (0.5: a quarter of the cost).
      masked_frames: with masks, the flow is computed on :func:`object_frame` (everything off
        the object flattened to one grey), so the finger's motion does not leak into the
        object's flow; ``False`` computes it on the frames as they are.
      lift: for 3-D graphs, how the depth at a pixel is read (:data:`LIFTS`; default
        ``"surface"``, a plane fitted to the object's depth around the pixel).
      adaptation_kept: which part of the last frame's ADAPTATION the prediction starts from
        (:data:`ADAPTATION_KEPT`; default by dimension, :data:`DEFAULT_ADAPTATION_KEPT`).
        ``"none"`` (3-D default): the nodes where this predictor placed them, so ADAPTATION
        corrects each frame's returned graph onto the cloud and the flow alone carries the
        nodes on (a BC-GNG iteration pulls every node towards the centroid of its Voronoi cell,
        a slide that has nothing to do with the material); nodes it did not place (new, or a
        slot reused: a correction beyond ``SURFACE_GATE_M``, in 2-D beyond ``margin_px``) start
        from their adapted position. ``"all"`` (2-D default): the adapted nodes, as ``track``
        returns them. ``"unreliable"``: ADAPTATION kept only for the nodes whose own flow was
        not trusted on the last frame. ``"normal"`` (3-D graphs; 2-D ones then keep ``"all"``):
        the node as placed plus the component of ADAPTATION's correction along the surface
        normal. With keyframes, the part kept is added to the node's anchor too.
      snap: with masks, a 2-D node still off the new mask after the neighbour fill moves to the
        nearest object pixel (:func:`snap_to_mask`). Off by default: on the real sponge press it
        brings every node onto the object at the deepest press, but the snapped nodes leave
        their material and do not come back with it on release (loop closure is lost; see
        ``docs/flow_tracking.md``).
      grazing_cos: 3-D graphs: a node whose surface is seen nearly edge-on (cosine between the
        fitted plane's normal and the view ray below this) moves with its neighbours instead of
        by its own flow (:func:`carry_points`). 0 (default) turns it off: on the synthetic ball
        the neighbours' mean moves such nodes worse than their own flow does
        (``docs/flow_tracking.md``).
      fingertips, fingertip_radius_m: 3-D graphs: the manipulator's fingertip positions per
        frame (``[F, 3]`` or ``[F, >=3]`` camera frame, m, the first three columns read; NaN
        rows for a fingertip not seen or not in contact), the same way as ``frames``; a covered
        node near a fingertip moves with it (:func:`fingertip_motion`). Off by default: on the
        synthetic sponges the covered nodes do not move with the fingertip's centre.
      levels, winsize: Farneback's pyramid depth and window (:data:`FARNEBACK_PARAMS`).
      flow: a :data:`FlowSource` to use instead of OpenCV (then ``frames`` may be ``None``); it
        is asked for the flow from the keyframe to frame t too.
      keyframes: measure each node's motion against the keyframe where its flow from there
        passes the checks (the module docstring); ``False``: the flow chained frame to frame
        only; default by dimension (:data:`DEFAULT_KEYFRAMES`: on for 3-D graphs, off for 2-D).
        The keyframe's frame (and mask, depth) is kept, whatever the source.
      keyframe_min_reliable: a new keyframe (the last frame) is taken when fewer than this
        fraction of the active nodes passed the checks against the current one.
      keyframe_max_px: a node whose image motion since the keyframe exceeds this (px) takes the
        chained flow (:data:`KEYFRAME_MAX_PX`).
      trusted_correction: what the frame's ADAPTATION may change, in the graph ``track``
        returns, of a node whose own flow was trusted (:data:`TRUSTED_CORRECTIONS`; default by
        dimension, :data:`DEFAULT_TRUSTED_CORRECTION`). For 3-D graphs the call then returns a
        :class:`deformjax.gng.Prediction` ``(positions, normals)``, with NaN normals for the
        nodes that moved with their neighbours (their correction is kept whole: the thesis'
        update). ``"none"`` (3-D default): zero normals, the trusted node stays where the flow
        and the depth lift put it, on the new frame's surface. ``"normal"``: the component of
        its correction along the normal of the surface plane at its predicted pixel on the new
        frame (:func:`surface_normals`), so ADAPTATION corrects its shape but not its slide.
        ADAPTATION's slide of a trusted node along the surface (towards its Voronoi centroid)
        is not the material's motion. ``"full"``: an ``[M, D]`` array (2-D graphs always:
        their inner nodes have no surface normal).

    ``reliable_fraction`` maps each predicted frame t to the fraction of active nodes whose own
    flow was trusted (chained or from the keyframe; the rest moved with their neighbours);
    ``reliable_nodes`` each frame's ``[M] bool`` of which; ``keyframe_at`` each frame's keyframe
    and ``keyframe_fraction`` the fraction of active nodes carried from it; ``flow_pairs`` how
    many flows (each forward and, with the check, backward) frame t cost: 1 chained, or 1 from
    the keyframe when it carried every node, else 2.
    """

    def __init__(
        self,
        frames=None,
        *,
        masks=None,
        depths=None,
        intrinsics: np.ndarray | None = None,
        depth_scale: float | None = None,
        method: str = "farneback",
        margin_px: float = 24.0,
        backward_check: bool = True,
        object_window_px: int = 31,
        scale: float = 1.0,
        snap: bool = False,
        masked_frames: bool = True,
        lift: str = "surface",
        adaptation_kept: str | None = None,
        grazing_cos: float = 0.0,
        fingertips=None,
        fingertip_radius_m: float = FINGERTIP_RADIUS_M,
        levels: int = FARNEBACK_PARAMS["levels"],
        winsize: int = FARNEBACK_PARAMS["winsize"],
        flow: FlowSource | None = None,
        keyframes: bool | None = None,
        keyframe_min_reliable: float = KEYFRAME_MIN_RELIABLE,
        keyframe_max_px: float = KEYFRAME_MAX_PX,
        trusted_correction: str | None = None,
    ):
        if method not in FLOW_METHODS:
            raise ValueError(f"flow method must be one of {FLOW_METHODS}, got {method!r}")
        if frames is None and flow is None:
            raise ValueError("FlowPredictor needs the colour frames (frames=) or a flow source")
        if depths is not None and (intrinsics is None or not depth_scale):
            raise ValueError(
                "3-D flow needs the camera: pass intrinsics= (3x3) and depth_scale= (m per unit) "
                "with depths="
            )
        self.frames = InOrder(frames, "frames")
        self.masks = InOrder(masks, "masks")
        self.depths = InOrder(depths, "depths")
        self.intrinsics = None if intrinsics is None else np.asarray(intrinsics, np.float64)
        self.depth_scale = depth_scale
        self.method, self.margin_px, self.backward_check = method, margin_px, backward_check
        self.object_window_px = int(object_window_px)
        if not 0.0 < scale <= 1.0:
            raise ValueError(f"FlowPredictor scale must be in (0, 1], got {scale!r}")
        self.scale = float(scale)
        self.snap = bool(snap)
        self.masked_frames = bool(masked_frames)
        if lift not in LIFTS:
            raise ValueError(f"FlowPredictor lift must be one of {LIFTS}, got {lift!r}")
        self.lift = lift
        if adaptation_kept is not None and adaptation_kept not in ADAPTATION_KEPT:
            raise ValueError(
                f"FlowPredictor adaptation_kept must be one of {ADAPTATION_KEPT}, "
                f"got {adaptation_kept!r}"
            )
        self.adaptation_kept = adaptation_kept
        if not 0.0 <= grazing_cos < 1.0:
            raise ValueError(f"FlowPredictor grazing_cos must be in [0, 1), got {grazing_cos!r}")
        self.grazing_cos = float(grazing_cos)
        if int(levels) < 1 or int(winsize) < 3:
            raise ValueError(
                f"FlowPredictor needs levels >= 1 and winsize >= 3 (px), got {levels}, {winsize}"
            )
        self.levels, self.winsize = int(levels), int(winsize)
        self.fingertips = InOrder(fingertips, "fingertips")
        self.fingertip_radius_m = float(fingertip_radius_m)
        self.flow = flow
        self.keyframes = None if keyframes is None else bool(keyframes)
        if not 0.0 <= keyframe_min_reliable <= 1.0:
            raise ValueError(
                f"FlowPredictor keyframe_min_reliable must be in [0, 1], got "
                f"{keyframe_min_reliable!r}"
            )
        self.keyframe_min_reliable = float(keyframe_min_reliable)
        if not keyframe_max_px > 0:
            raise ValueError(f"FlowPredictor keyframe_max_px must be > 0, got {keyframe_max_px!r}")
        self.keyframe_max_px = float(keyframe_max_px)
        if trusted_correction is not None and trusted_correction not in TRUSTED_CORRECTIONS:
            raise ValueError(
                f"FlowPredictor trusted_correction must be one of {TRUSTED_CORRECTIONS}, "
                f"got {trusted_correction!r}"
            )
        self.trusted_correction = trusted_correction
        self.reliable_fraction: dict[int, float] = {}
        self.reliable_nodes: dict[int, np.ndarray] = {}
        self.keyframe_fraction: dict[int, float] = {}
        self.keyframe_at: dict[int, int] = {}
        self.flow_pairs: dict[int, int] = {}
        self._last: tuple[int, np.ndarray] | None = None  # (t, the positions predicted for t)
        # (keyframe, anchors [M, D] with NaN for none, the kept ADAPTATION offsets [M, D])
        self._key: tuple[int, np.ndarray, np.ndarray] | None = None
        self._refresh = False

    def _flows(self, t0, t1, uv):
        if self.flow is not None:
            return self.flow(t0, t1)
        first, second = self.frames(t0), self.frames(t1)
        mask_first, mask_second = self.masks(t0), self.masks(t1)
        x0, y0, x1, y1 = box_around(uv, np.shape(first)[:2], self.margin_px)
        crop = (slice(y0, y1), slice(x0, x1))  # flow is needed on the nodes' box only
        a, b = np.asarray(first)[crop], np.asarray(second)[crop]
        if self.masked_frames and mask_first is not None and mask_second is not None:
            a = object_frame(a, np.asarray(mask_first)[crop], f"frame {t0}")
            b = object_frame(b, np.asarray(mask_second)[crop], f"frame {t1}")
        else:  # grey once, not once per direction
            a, b = _gray(a, f"frame {t0}"), _gray(b, f"frame {t1}")
        averaged = mask_first is not None and self.object_window_px > 1

        def flow(p, q, mask):
            field = optical_flow(p, q, None, self.method, self.scale, self.levels, self.winsize)
            field = FlowField((x0, y0), field.flow)
            return object_flow(field, mask, self.object_window_px) if averaged else field

        if not self.backward_check:
            return flow(a, b, mask_first), None
        # The two directions are independent and OpenCV releases the GIL while it computes
        # (its Farneback runs on one core), so the backward flow runs in a second thread.
        with ThreadPoolExecutor(max_workers=1) as pool:
            backward = pool.submit(flow, b, a, mask_second)
            forward = flow(a, b, mask_first)
            return forward, backward.result()

    def __call__(self, t: int, state) -> np.ndarray | None:
        if t < 1:
            return None  # no previous frame to measure motion from
        positions = np.asarray(state.positions, np.float64)
        node_mask = np.asarray(state.node_mask, bool)
        adjacency = np.asarray(state.adjacency, bool)
        dim = positions.shape[1]
        if dim == 3 and (self.depths.get is None and self.depths.iterator is None):
            raise ValueError(
                "the graph is 3-D (camera-frame metres) but FlowPredictor has no depths=, "
                "intrinsics= and depth_scale= to project it; pass them, or track in pixels"
            )
        if dim not in (2, 3):
            raise ValueError(f"FlowPredictor carries 2-D (px) or 3-D (m) graphs, got D={dim}")
        first_mask = self.masks(t - 1)
        first_mask = None if first_mask is None else np.asarray(first_mask, bool)
        kept = self.adaptation_kept or DEFAULT_ADAPTATION_KEPT[dim]
        keyframes = DEFAULT_KEYFRAMES[dim] if self.keyframes is None else self.keyframes
        if dim == 3 and kept == "normal":
            positions = self._normal_adaptation(t, positions, node_mask, first_mask)
        elif kept in ("none", "unreliable"):
            positions = self._placed(t, positions, node_mask, kept == "none")
        if keyframes:
            self._carry_anchors(t, positions, node_mask)
        uv = positions if dim == 2 else project(positions, self.intrinsics)
        carried, anchored = None, np.zeros_like(node_mask)
        if keyframes:
            carried, anchored = self._keyframe_motion(t, positions, node_mask)
        motion, reliable = np.zeros_like(positions), np.zeros_like(node_mask)
        if (node_mask & ~anchored).any():
            # the chained flow, for the nodes the keyframe does not carry; on the crop of all the
            # nodes, so what it gives a node does not depend on which others it is needed for
            forward, backward = self._flows(t - 1, t, uv[node_mask])
            motion, reliable = self._own_motion(t - 1, t, positions, node_mask, forward, backward)
            self.flow_pairs[t] = self.flow_pairs.get(t, 0) + 1
        if carried is not None:
            motion = np.where(anchored[:, None], carried - positions, motion)
            reliable = reliable | anchored
        if keyframes:  # too few nodes carried from the keyframe: the next one is frame t
            carried_ones = reliable if carried is None else anchored
            self.keyframe_fraction[t] = float(carried_ones.sum() / max(node_mask.sum(), 1))
            self._refresh = self.keyframe_fraction[t] < self.keyframe_min_reliable
        next_mask = self.masks(t)
        next_mask = None if next_mask is None else np.asarray(next_mask, bool)
        if dim == 2:
            predicted = _fill_pixels(
                positions, node_mask, adjacency, motion, reliable, next_mask, self.snap
            )
        else:
            predicted = _fill_points(
                positions, node_mask, adjacency, motion, reliable,
                self._fingertips(t), self.fingertip_radius_m,
            )  # fmt: skip
        self.reliable_fraction[t] = float(reliable.sum() / max(node_mask.sum(), 1))
        self.reliable_nodes[t] = np.asarray(reliable, bool)
        self._last = (t, np.where(node_mask[:, None], predicted, np.nan))
        correction = self.trusted_correction or DEFAULT_TRUSTED_CORRECTION[dim]
        if dim == 3 and correction != "full":
            from deformjax.gng import Prediction

            trusted = node_mask & reliable
            if correction == "none":  # a zero normal: none of the correction
                zero = np.zeros_like(predicted)
                return Prediction(predicted, np.where(trusted[:, None], zero, np.nan))
            return Prediction(predicted, self._trusted_normals(t, predicted, trusted))
        return predicted

    def _own_motion(self, t0, t1, positions, node_mask, forward, backward):
        """Each node's own motion from frame t0 to t1 (``[M, D]``, px or m) and whether to trust
        it (flow checks, mask, depth), before any neighbour fill."""
        masks = [self.masks(t) for t in (t0, t1)]
        first_mask, next_mask = (None if m is None else np.asarray(m, bool) for m in masks)
        if positions.shape[1] == 2:
            return _pixel_motion(positions, node_mask, forward, backward, next_mask)
        return _surface_motion(
            positions, node_mask, forward, backward, self.depths(t0), self.depths(t1),
            self.intrinsics, self.depth_scale, next_mask, first_mask, self.lift,
            self.grazing_cos,
        )  # fmt: skip

    def _trusted_normals(self, t, predicted, trusted):
        """``[M, 3]`` unit normals of the object surface at the predicted pixels of the
        ``trusted`` nodes on frame t (the plane of :func:`surface_depth` on frame t's depth and
        mask); NaN for the other nodes and where the surface has no plane."""
        normals = np.full(predicted.shape, np.nan)
        if not trusted.any():
            return normals
        mask = self.masks(t)
        mask = None if mask is None else np.asarray(mask, bool)
        uv = project(np.asarray(predicted, np.float64)[trusted], self.intrinsics)
        plane = surface_depth(uv, self.depths(t), self.depth_scale, mask, slope=True)
        normals[trusted] = surface_normals(uv, plane, self.intrinsics)
        return normals

    def _keyframe_motion(self, t, positions, node_mask):
        """Motion measured against the keyframe k -> ``(carried [M, D] or None, anchored [M])``:
        every node anchored on the keyframe whose flow from frame k to frame t passes the checks
        (and moved it at most ``keyframe_max_px``) goes to its anchor carried by that flow,
        whatever the chained flow and ADAPTATION did to it in between. Frame t - 1 becomes the
        keyframe (its nodes the anchors) first when the last frame asked for it; ``None`` when
        the keyframe is frame t - 1 (the chained flow is the keyframe's)."""
        if self._key is None or self._refresh:
            self._set_keyframe(t - 1, positions, node_mask)
        k, anchors, offsets = self._key
        self.keyframe_at[t] = k
        if k == t - 1:
            return None, np.zeros_like(node_mask)
        valid = node_mask & np.all(np.isfinite(anchors), axis=1)
        uv = anchors if anchors.shape[1] == 2 else project(anchors, self.intrinsics)
        forward, backward = self._flows(k, t, uv[valid])
        self.flow_pairs[t] = self.flow_pairs.get(t, 0) + 1
        key_motion, anchored = self._own_motion(k, t, anchors, valid, forward, backward)
        moved = anchors + key_motion
        if anchors.shape[1] == 3:
            uv, moved = project(anchors, self.intrinsics), project(moved, self.intrinsics)
        with np.errstate(invalid="ignore"):  # far from the keyframe, its flow is not trusted
            anchored &= np.linalg.norm(moved - uv, axis=1) <= self.keyframe_max_px
        return anchors + key_motion + offsets, anchored

    def _set_keyframe(self, k, positions, node_mask):
        if self._key is not None and self._key[0] != k:
            for src in (self.frames, self.masks, self.depths):
                src.pin(self._key[0], keep=False)
        for src in (self.frames, self.masks, self.depths):
            src.pin(k)
        anchors = np.where(node_mask[:, None], positions, np.nan)
        self._key = (k, anchors, np.zeros_like(anchors))
        self._refresh = False

    def _carry_anchors(self, t, positions, node_mask):
        """What the prediction keeps of ADAPTATION on frame t - 1 (``positions`` less where this
        predictor placed the nodes) is added to each anchor's offset, so a node carried from the
        keyframe keeps it too; a slot freed, or reused (3-D: a correction beyond
        ``SURFACE_GATE_M``), since the keyframe loses its anchor."""
        if self._key is None:
            return
        anchors, offsets = self._key[1], self._key[2]
        anchors[~node_mask] = np.nan
        if self._last is None or self._last[0] != t - 1:
            return
        kept = positions - self._last[1]
        placed = node_mask & np.all(np.isfinite(kept), axis=1)
        if positions.shape[1] == 3:
            reused = placed & (np.linalg.norm(np.nan_to_num(kept), axis=1) > SURFACE_GATE_M)
            anchors[reused] = np.nan
            placed &= ~reused
        offsets[placed] += kept[placed]

    def _fingertips(self, t):
        if self.fingertips.get is None and self.fingertips.iterator is None:
            return None
        first, second = self.fingertips(t - 1), self.fingertips(t)
        if first is None or second is None:
            return None
        return np.asarray(first, np.float64)[..., :3], np.asarray(second, np.float64)[..., :3]

    def _placed(self, t, adapted, node_mask, every=True):
        """The nodes where this predictor placed them on frame t - 1 (none of ADAPTATION kept;
        ``every=False``: only the nodes it moved by their own flow there); nodes it did not
        place (new, or a slot reused: for 3-D graphs a correction beyond ``SURFACE_GATE_M``, for
        2-D beyond ``margin_px``) keep their adapted position."""
        if self._last is None or self._last[0] != t - 1:
            return adapted
        placed = self._last[1]
        gate = SURFACE_GATE_M if adapted.shape[1] == 3 else self.margin_px
        with np.errstate(invalid="ignore"):
            ok = node_mask & (np.linalg.norm(adapted - placed, axis=1) <= gate)
        if not every:
            ok &= self.reliable_nodes.get(t - 1, np.zeros_like(node_mask))
        return np.where(ok[:, None], placed, adapted)

    def _normal_adaptation(self, t, adapted, node_mask, mask):
        """The nodes this predictor placed on frame t - 1 plus the normal part of ADAPTATION's
        correction there; nodes it did not place (new, or a slot reused: a correction beyond
        ``SURFACE_GATE_M``) and nodes with no surface plane keep their adapted position."""
        if self._last is None or self._last[0] != t - 1:
            return adapted
        placed = self._last[1]
        correction = adapted - placed
        ok = node_mask & np.all(np.isfinite(placed), axis=1)
        with np.errstate(invalid="ignore"):
            ok &= np.linalg.norm(correction, axis=1) <= SURFACE_GATE_M
        if not ok.any():
            return adapted
        uv = project(placed[ok], self.intrinsics)
        plane = surface_depth(uv, self.depths(t - 1), self.depth_scale, mask, slope=True)
        normal = surface_normals(uv, plane, self.intrinsics)
        along = np.sum(correction[ok] * normal, axis=1, keepdims=True) * normal
        kept = np.where(np.isfinite(along).all(1, keepdims=True), placed[ok] + along, adapted[ok])
        out = adapted.copy()
        out[ok] = kept
        return out

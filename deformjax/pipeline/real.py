"""``deformjax reproduce --preset real``: the real recordings end to end, cached, scored, reported.

For a folder of real recordings (the layout of ``shared/real``, :mod:`deformjax.io.real`):

1. ``frames/<recording>`` -- every ``step``-th video frame, resized by ``scale``, written as PNG
   files with the pusher's track (``finger_position.txt`` scaled, or none) beside them;
2. ``track/<recording>`` -- ``deformjax track-video`` on those frames (flow-guided BC-GNG, graph-cut
   segmentation, the pusher from the file, else found by colour): the same command a user runs;
3. ``flow/<recording>`` -- the flow floor: the frame-0 contour labels carried by Farneback flow over
   every full-resolution frame (:func:`~deformjax.evaluation.real.flow_carried_points`);
4. ``dataset`` / ``train`` / ``rollout`` -- a 2-D graph dataset split by recording (the test press
   held out), the preset's model (default the relational model, ``ModelConfig.relational()``;
   ``in`` / ``propnet`` the thesis' models, Section 4.2) trained on it and rolled out free-running
   from frame 0 of the held-out press, only the pusher's trajectory known (the thesis' rollout,
   Section 4.4.1). Where the dynamics cannot build a dataset from the track files, these stages
   are skipped and the report says why;
5. ``mask0/<recording>`` -- frame 0's object mask, segmented as the track stage segmented it
   (:func:`first_frame_mask`): the observation a predicted *shape* starts from;
6. scores (:mod:`deformjax.pipeline.real_scores`, on :mod:`deformjax.evaluation.real`) of the
   predicted graph, the tracked graph, "nothing moves" (frame 0's graph held still) and the flow
   floor against the labels, in full-resolution pixels, then ``metrics.json``, ``report.md`` and
   ``figures/`` under the output folder (:mod:`deformjax.pipeline.real_report`). Each graph is
   scored by its outline's contour distance and by the IoU of the shape it predicts: frame 0's
   mask carried by its node motion (the thin-plate spline of the nodes' displacements,
   :data:`~deformjax.pipeline.real_scores.CARRY_SMOOTHING_X_QE2`), the pusher's ball and rod left
   out (:func:`~deformjax.pipeline.real_scores.graph_series`; the graph's own silhouette of
   triangles and node discs is only as fine as its node spacing, and is reported beside it).

Stages are cached under ``OUT/stages`` (:mod:`deformjax.pipeline.stages`): a second run only
scores and reports. Inputs are read, never written.

Choices (for the 10-minute budget on 2 cores): ``step = 2`` and ``scale = 0.5``. The graph cut and
the flow cost grow with the pixel count, and the press moves the material a few pixels per video
frame at 40 fps, so every second frame at half resolution (50 frames of 644x482 per recording)
keeps the motion well inside the flow's reach at a quarter of the pixels and half the frames.
Tracks are in the half-resolution pixels of their frames (the track file says ``units = "px"``);
every score is converted back to the full-resolution pixels of the labels. A wider recording
is resized to the same tracked width (644 px), a recording 644 px wide is tracked as it is, and
a narrower one too: it is never enlarged
(:func:`~deformjax.pipeline.real_scores.recording_preset`), so its pixels are of another size.
The report then names the tracked widths, and since a dataset holds pixels of one size the
prediction is not made where the test and training presses were tracked at different widths
(:func:`mixed_widths_note`: the report says which recordings, at which sizes).
The fingertip ball's radius is the recording's stated one (``finger_radius_px.txt``, or the
dataset's README for its folders, :mod:`deformjax.io.real`); where none is stated it is
measured from the ball's colour by ``track-video`` and the report says so.

Learning from two presses (the defaults of :class:`RealPreset`, chosen by leave-one-press-out
validation on the training presses, never on the held-out one; ``docs/real_recordings.md``):
the relational model sized for the data (latent 32, 3 message-passing steps, 10 epochs, the epoch
kept by the validation rollouts on the training presses' last quarters), trained on each
training press whole, the release included (``train_whole``), the pusher's motion into the
predicted frame as its newest velocity (``ModelConfig.contact_motion = "next"``: the finger is
observed in every frame of a rollout), each training press joined by its mirror image about the
pusher's vertical axis (:mod:`deformjax.dynamics.augment`), the mean of three models' rollouts
(seeds 0, 1, 2), since one model's score moves with its seed, and two physical constraints
inside every step of the rollouts (:mod:`deformjax.dynamics.constraints`, so that the next step
sees them; and again on the mean): no predicted node below frame 0's lowest (``table``, the
table under the object) and none inside the pusher's ball (``pusher_ball``).

Split: the test press is ``test_recording`` (default :data:`DEFAULT_TEST`, else the first
labelled recording by name); training takes the other recordings of the same object (the folder
name's first word: ``plasticine_*``), since a sponge that springs back teaches nothing about
plasticine that keeps its dent. Plasticine: train on the long-side and short-side presses, test
on the centre press, a dent between the two in position and depth.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from deformjax.pipeline.real_figures import stage_histories, write_recording_figures
from deformjax.pipeline.real_report import _strict_json, write_figures, write_report
from deformjax.pipeline.real_scores import (
    contact_nodes,
    contour_against_tracks,
    kept_frames,
    loop_closure_px,
    recording_preset,
    resize_to_tracked,
    score_recording,
    seed_spread,
    to_full_px,
    to_tracked_px,
)
from deformjax.pipeline.stages import Runner, StageError, code_hash, write_json_atomic

DEFAULT_TEST = "plasticine_centre"
UNLABELLED_NOTE = (
    "no contour labels (fixed_control_points.npy): the contour distance, the silhouette IoU, the "
    "labels carried and the flow floor (it carries the labels) cannot be scored; the track's "
    "loop closure and a label-free comparison with the tracked outline are reported instead"
)
"""What the report says of a test recording without labels."""
KNOWN_ROIS = {"sponge_shortside": (540, 300, 140, 260)}
"""ROIs (x, y, w, h) of the dataset's recordings without labels in its 1288x964 pixels, chosen
by eye (a rectangle inside the object on frame 0); :func:`known_roi` applies them. A
recording's own ``roi.txt`` comes first (:mod:`deformjax.io.real`); labelled recordings without
one take the central half of the frame-0 label polygon's bounding box."""


@dataclasses.dataclass(frozen=True)
class RealPreset:
    """Settings of the real preset (see the module docstring).

    step: every step-th video frame is tracked. scale: frames resized by this for tracking,
    for a recording as wide as the dataset's (1288 px); another width is resized to the same
    tracked width, never enlarged (:func:`~deformjax.pipeline.real_scores.recording_preset`).
    max_points: silhouette points per frame. test_recording: the held-out press (None: default).
    model: ``"relational"`` (``ModelConfig.relational()`` sized by ``latent`` and
    ``message_steps``), or the thesis' ``"in"`` / ``"propnet"`` (their own sizes).
    epochs: training epochs. seed: the GNG's seed and the first training seed.
    ensemble: models trained with seeds ``seed .. seed + ensemble - 1``; the prediction is the
    mean of their free-running rollouts (:func:`predict`).
    mirror: train also on each training press mirrored about the pusher's vertical axis
    (:func:`deformjax.dynamics.augment.mirrored`).
    velocity_noise: std (px/s, the tracks' pixels) of the relational model's random-walk
    training noise (``TrainConfig.velocity_noise_mps``).
    multi_step / multi_step_epochs: the last ``multi_step_epochs`` epochs (0: every epoch) train
    on ``multi_step``-step unrolls of the model's own predictions (``TrainConfig.multi_step``;
    1, the default: single steps only).
    history: past velocities in each node's state (``GraphConfig.history``; the thesis' 5).
    contact_motion: what the pusher's newest velocity is in the relational model
    (``ModelConfig.contact_motion``): ``"past"`` (v(t), like every node) or ``"next"`` (its
    motion into the predicted frame, known in a rollout from the pusher's trajectory).
    contact_radius_factor: the relational model's reach of the contact edges, in units of the
    track files' contact radius (``ModelConfig.contact_radius_factor``). 1 here: the pusher's
    track is the centre of the ball that presses and its contact radius is measured from the
    ball in the recording, so the factor 2 of the synthetic hand (whose marker sits behind the
    face that presses) does not apply.
    train_whole: train on each training press whole, the release included (its last quarter,
    which then also trains, still keeps the epoch: a choice on the training presses only);
    otherwise its first three quarters train and its last quarter only validates.
    rest_without_contact: the predicted nodes move only while the pusher touches the predicted
    graph (:func:`rest_without_contact`): a plastic material pressed slowly is at rest without a
    contact force. Not for a material that springs back (a sponge).
    table: no predicted node goes below frame 0's lowest node
    (:class:`~deformjax.dynamics.constraints.AboveTable`): the object lies on a table.
    pusher_ball: no predicted node inside the pusher's ball (a node inside is moved radially out
    onto it, :class:`~deformjax.dynamics.constraints.OutsidePusher`; the ball's own radius, the
    track file's ``extra["pusher_radius_px"]``, not the contact radius, which reaches 2 QE_max
    farther). Each of ``table`` and ``pusher_ball`` is one of :data:`CONSTRAINT_MODES`:
    ``"off"``; ``"output"``, applied to the rollout's output (the model's steps never see it);
    ``"step"``, applied to every predicted frame inside the rollout's step
    (:func:`deformjax.dynamics.rollouts.rollout_trajectory`'s ``constrain``: the next step's
    velocities and contact edges see the constrained positions), and again to the mean of the
    ensemble's rollouts, which can break it (a mean of positions outside a disc can lie inside
    it). ``True`` / ``False`` (and ``"true"`` / ``"false"``) mean ``"output"`` / ``"off"``.
    pusher_spread: Jacobi passes that spread the push of the ball inside the step to the
    pushed nodes' graph neighbours (:class:`~deformjax.dynamics.constraints.SpreadToNeighbours`:
    the material around the dent dragged along; 32 passes reach every node of the presses'
    graphs, about 65 nodes 10-12 edges across, fading with the distance from the push); 0
    (default): only the nodes inside the ball move. Off in the preset: on the
    leave-one-press-out folds it helps the press deeper than its training press and costs the
    shallower one its deepest frame's IoU (``docs/real_recordings.md``, fifth round). Only
    the ball in the step spreads (``pusher_ball = "step"``; with the ball on the output or off
    there is no push in the step to spread), and the ball applied again to the ensemble's mean
    is the plain one (spreading there would spread twice).
    rotate_deg: with a positive angle, each training part (and its mirror image) is joined by
    copies rotated by +/- this about the pusher's frame-0 position
    (:func:`deformjax.dynamics.augment.rotated_scaled`: a camera slightly tilted).
    scale_by: with a positive fraction, each training part (and its mirror image) is joined by
    copies scaled by 1 +/- this about the pusher's frame-0 position (a camera a little closer
    or farther; the contact radius stays the track file's).
    model_options: ``(name, value)`` pairs of :class:`~deformjax.dynamics.ModelConfig` fields
    that the preset does not set through a field of its own (the relational model's
    ``rest_strain``, ``rest_geometry``, ``rest_displacement``, ``target``, ...), applied to the
    model :func:`model_config` builds; part of the training stage's key through the model's
    configuration. Fields the preset sets itself (:data:`PRESET_MODEL_FIELDS`) are refused.
    """

    step: int = 2
    scale: float = 0.5
    max_points: int = 1024
    test_recording: str | None = None
    model: str = "relational"
    epochs: int = 10
    seed: int = 0
    ensemble: int = 3
    latent: int = 32
    message_steps: int = 3
    mirror: bool = True
    velocity_noise: float = 0.0
    multi_step: int = 1
    multi_step_epochs: int = 0
    history: int = 5
    contact_motion: str = "next"
    contact_radius_factor: float = 1.0
    train_whole: bool = True
    rest_without_contact: bool = False
    table: str = "step"
    pusher_ball: str = "step"
    pusher_spread: int = 0
    rotate_deg: float = 0.0
    scale_by: float = 0.0
    model_options: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "model_options", _model_options(self.model_options))
        for name in ("table", "pusher_ball"):
            value = getattr(self, name)
            mode = _LEGACY_MODES.get(str(value).lower(), value)
            if mode not in CONSTRAINT_MODES:
                raise ValueError(
                    f"RealPreset.{name} must be one of {CONSTRAINT_MODES} (where the constraint "
                    f"is applied), got {value!r}"
                )
            object.__setattr__(self, name, mode)
        if int(self.pusher_spread) != self.pusher_spread or self.pusher_spread < 0:
            raise ValueError(
                f"RealPreset.pusher_spread must be a whole number of passes >= 0, got "
                f"{self.pusher_spread!r}"
            )
        object.__setattr__(self, "pusher_spread", int(self.pusher_spread))
        for name, low in (("multi_step", 1), ("multi_step_epochs", 0)):
            value = getattr(self, name)
            if int(value) != value or value < low:
                raise ValueError(
                    f"RealPreset.{name} must be a whole number >= {low}, got {value!r}"
                )
            object.__setattr__(self, name, int(value))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PRESET_MODEL_FIELDS = {
    "kind": "model",
    "node_encoder": "latent",
    "relation_encoder": "latent",
    "effect": "latent",
    "decoder_hidden": "latent",
    "propagation_steps": "message_steps",
    "contact_motion": "contact_motion",
    "contact_radius_factor": "contact_radius_factor",
    "node_features": None,
    "out_features": None,
}
"""``ModelConfig`` fields that :func:`model_config` sets from a field of the preset (named) or
from the dataset's layout (``None``): not ``model_options``."""


def _model_options(options) -> tuple:
    """``RealPreset.model_options`` checked: ``(name, value)`` pairs of distinct
    ``ModelConfig`` fields outside :data:`PRESET_MODEL_FIELDS`, as a tuple of pairs."""
    from deformjax.dynamics import ModelConfig

    known = {f.name for f in dataclasses.fields(ModelConfig)}
    out = tuple((str(name), value) for name, value in options)
    for name, _ in out:
        if name in PRESET_MODEL_FIELDS:
            own = PRESET_MODEL_FIELDS[name]
            how = f"set RealPreset.{own}" if own else "it comes from the dataset's layout"
            raise ValueError(f"RealPreset.model_options: {name!r} is set by the preset ({how})")
        if name not in known:
            raise ValueError(
                f"RealPreset.model_options: {name!r} is not a ModelConfig field "
                f"{sorted(known - set(PRESET_MODEL_FIELDS))}"
            )
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise ValueError(f"RealPreset.model_options names a field twice: {names}")
    return out


CONSTRAINT_MODES = ("off", "output", "step")
"""Where a constraint of :class:`RealPreset` (``table``, ``pusher_ball``) is applied: not at
all, to the rollout's output, or inside the rollout's step."""
_LEGACY_MODES = {"true": "output", "false": "off"}


def default_folder() -> Path:
    """``../shared/real`` next to the repository holding this package."""
    return Path(__file__).resolve().parents[2].parent / "shared" / "real"


def find_recordings(folder: Path):
    """The recording folders under ``folder`` (read with :func:`deformjax.io.real.read_real`),
    by name; ``ValueError`` naming the folder when it holds none."""
    from deformjax.io import real

    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(
            f"real recordings folder {str(folder)!r} does not exist; give the folder that holds "
            f"the recordings (sub-folders with video.mp4 or images/): deformjax reproduce "
            f"--preset real FOLDER"
        )
    recs = []
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        if (sub / real.VIDEO_FILE).is_file() or (sub / real.IMAGES_DIR).is_dir():
            recs.append(real.read_real(sub))
    if not recs:
        raise ValueError(
            f"{str(folder)!r} holds no real recording (a sub-folder with video.mp4 or images/)"
        )
    return recs


def choose_split(recs, test: str | None) -> tuple[object, list]:
    """``(test recording, training recordings)`` (see the module docstring). A named test
    recording without labels is allowed: it is tracked and predicted, and the report says which
    scores its missing labels leave out (:data:`UNLABELLED_NOTE`)."""
    labelled = [r for r in recs if r.labels_px is not None]
    names = [r.name for r in recs]
    if test is None:
        if not labelled:
            raise ValueError(
                f"no recording has contour labels (fixed_control_points.npy) to choose the "
                f"held-out press by; name it with --test-recording NAME (one of {names}): a "
                f"press without labels is tracked (from a roi.txt, x y w h, a rectangle inside "
                f"the object on frame 0, in its folder), predicted and compared with its own "
                f"tracking"
            )
        test = DEFAULT_TEST if DEFAULT_TEST in [r.name for r in labelled] else labelled[0].name
    if test not in names:
        raise ValueError(f"--test-recording {test!r} is not one of the recordings {names}")
    held = recs[names.index(test)]
    family = test.split("_")[0]
    train = [r for r in recs if r.name != test and r.name.split("_")[0] == family]
    return held, train


def no_training_note(held, recs, skipped: dict | None = None) -> str:
    """Why there is no training press for ``held`` among ``recs``: the presses :func:`choose_split`
    picked were all skipped (``skipped``: name -> why, as the tracking reports it), or the rule
    that picks them (the folder name up to its first ``_``) left every recording out."""
    family = held.name.split("_")[0]
    picked = [r.name for r in recs if r.name != held.name and r.name.split("_")[0] == family]
    lost = {n: why for n, why in (skipped or {}).items() if n in picked}
    if lost:
        return f"no {family}_* recording left to train on: " + "; ".join(
            f"{n} was not tracked ({why})" for n, why in lost.items()
        )
    others = [r.name for r in recs if r.name != held.name]
    if not others:
        return f"no other {family}_* recording to train on (the folder holds {held.name} alone)"
    return (
        f"no other {family}_* recording to train on: the preset trains on the recordings whose "
        f"folder name starts with the held-out one's up to its first '_' ({family}_), and none "
        f"of {others} does; name the presses of one object OBJECT_PRESS (as plasticine_centre "
        f"and plasticine_longside)"
    )


def known_roi(rec) -> tuple[int, int, int, int] | None:
    """:data:`KNOWN_ROIS`' rectangle for ``rec``'s folder name in ``rec``'s own pixels, or
    ``None``. At the dataset's frame size (:func:`~deformjax.io.real.is_dataset_frame_size`) as
    it is; at another size of the dataset's aspect (the height within a pixel of the width's
    share of 964), a resized copy, its edges scaled with the frame on each axis and rounded;
    at any other shape (cropped, or another camera under the same name) ``None``, since a
    rectangle chosen on the dataset's frame would place the segmentation off the object."""
    from deformjax.io.real import REFERENCE_FRAME_SIZE, is_dataset_frame_size

    roi = KNOWN_ROIS.get(rec.name)
    if roi is None or is_dataset_frame_size(rec.frame_size):
        return roi
    (W0, H0), (W, H) = REFERENCE_FRAME_SIZE, rec.frame_size
    if abs(H - H0 * W / W0) > 1.0:
        return None
    x, y, w, h = roi
    fx, fy = W / W0, H / H0
    x0, y0, x1, y1 = round(x * fx), round(y * fy), round((x + w) * fx), round((y + h) * fy)
    return (x0, y0, max(1, x1 - x0), max(1, y1 - y0))


def label_roi(rec) -> tuple[int, int, int, int]:
    """The full-resolution ROI of a recording: its ``roi.txt``, else from its labels, else
    :func:`known_roi`."""
    if rec.roi_px is not None:
        return tuple(rec.roi_px)
    if rec.labels_px is None:
        roi = known_roi(rec)
        if roi is None:
            known = (
                f"; the ROI known for {rec.name} is in the dataset's 1288x964 frames, not in "
                f"these {rec.frame_size[0]}x{rec.frame_size[1]} ones"
                if rec.name in KNOWN_ROIS
                else " and no known ROI"
            )
            raise ValueError(
                f"{rec.name}: no contour labels to place the segmentation's ROI from{known}; "
                f"write 'x y w h' (pixels of a rectangle inside the object on the first "
                f"frame) into {rec.name}/roi.txt, or add fixed_control_points.npy"
            )
        return roi
    from deformjax.io.real import label_polygon

    poly = label_polygon(rec, 0)
    (x0, y0), (x1, y1) = poly.min(0), poly.max(0)
    w, h = x1 - x0, y1 - y0
    return (int(x0 + w / 4), int(y0 + h / 4), int(w / 2), int(h / 2))


# ------------------------------------------------------------------------------------- stages


def _build_frames(rec, preset: RealPreset, out: Path) -> dict:
    import cv2

    from deformjax.io.real import iter_frames

    frames_dir = out / "frames"
    frames_dir.mkdir()
    size = None
    for i, rgb in enumerate(iter_frames(rec, step=preset.step)):
        small = resize_to_tracked(rgb, preset.scale)  # one scale on both axes (to_full_px's)
        size = (small.shape[1], small.shape[0])
        cv2.imwrite(str(frames_dir / f"frame{i}.png"), cv2.cvtColor(small, cv2.COLOR_RGB2BGR))
    if rec.finger_xy_px is not None:
        xy = to_tracked_px(rec.finger_xy_px[kept_frames(rec, preset.step)], preset.scale)
        np.savetxt(out / "finger_position.txt", xy, fmt="%.2f")
    return {"frames": len(kept_frames(rec, preset.step)), "size": list(size)}


def _frames_stage(runner: Runner, rec, preset: RealPreset):
    stat = (rec.video_path or rec.image_paths[0]).stat()
    settings = {
        "recording": rec.name,
        "source_size": stat.st_size,
        "source_mtime": stat.st_mtime,
        "step": preset.step,
        "scale": preset.scale,
        "code": code_hash("deformjax.io.real", _build_frames),
    }
    return runner.run(
        f"frames/{rec.name}", settings, lambda out: _build_frames(rec, preset, Path(out))
    )


def _build_track(rec, preset: RealPreset, frames, out: Path, progress: bool) -> dict:
    import contextlib
    import io

    from deformjax.cli import main as cli

    roi = [int(round(v * preset.scale)) for v in label_roi(rec)]
    argv = [
        "track-video",
        str(frames.file("frames")),
        "--roi",
        ",".join(str(v) for v in roi),
        "--out",
        str(out / "track.npz"),
        "--fps",
        repr(rec.fps / preset.step),
        "--max-points",
        str(preset.max_points),
        "--seed",
        str(preset.seed),
        "--plot-frames",
        "4",
    ]
    if frames.file("finger_position.txt").is_file():
        argv += ["--pusher-file", str(frames.file("finger_position.txt"))]
        if rec.finger_radius_source != "assumed":  # else measured from the ball's colour
            argv += ["--pusher-radius", repr(rec.finger_radius_px * preset.scale)]
    if not progress:
        argv.append("--no-progress")
    log = io.StringIO()
    with contextlib.redirect_stderr(log) if not progress else contextlib.nullcontext():
        rc = cli(argv)
    if rc != 0:
        raise RuntimeError(f"deformjax {' '.join(argv)} exited with {rc}: {log.getvalue()[-500:]}")
    return {"argv": argv}


def _track_stage(runner: Runner, rec, preset: RealPreset, frames, progress: bool):
    settings = {
        "recording": rec.name,
        "roi": label_roi(rec),
        "max_points": preset.max_points,
        "seed": preset.seed,
        "finger_radius_px": (
            "measured" if rec.finger_radius_source == "assumed" else rec.finger_radius_px
        ),
        # the stage writes no --video: the viewer (and the dynamics it can roll out) is not run
        "code": code_hash(
            "deformjax.commands.track_video", _build_track, exclude=("deformjax.viz",)
        ),
    }
    return runner.run(
        f"track/{rec.name}",
        settings,
        lambda out: _build_track(rec, preset, frames, Path(out), progress),
        inputs=[frames],
    )


def with_measured_radius(rec, tracks, scale: float):
    """``rec`` with the ball's radius ``track-video`` measured by colour (the track file's
    ``extra["pusher_radius_px"]``, tracked pixels at ``scale``) where the recording's radius is
    only assumed (``finger_radius_source == "assumed"``, :mod:`deformjax.io.real`); ``rec`` as
    it is otherwise, or where the track has no pusher."""
    radius = tracks.extra.get("pusher_radius_px")
    if rec.finger_radius_source != "assumed" or radius is None or not float(radius) > 0:
        return rec
    return dataclasses.replace(
        rec, finger_radius_px=float(radius) / scale, finger_radius_source="measured"
    )


def first_frame_mask(argv: list[str]) -> np.ndarray:
    """``bool [H,W]`` frame 0's object mask as ``deformjax track-video argv`` segments it (the
    same segmenter built from the same arguments on the same first frame: the mask the track's
    frame-0 graph was fitted to)."""
    import argparse

    from deformjax import io, perception
    from deformjax.commands import track_video

    parser = argparse.ArgumentParser()
    track_video.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    first = next(track_video.read_recording(args, io).frames()).rgb
    if args.segmentation == "grabcut":
        seg = perception.GraphCutSegmenter.from_roi(
            first,
            args.roi,
            pusher_color=args.pusher_color,
            pusher_rod=None if args.pusher_rod == "none" else args.pusher_rod,
        )
    else:
        seg = perception.Segmenter.from_roi(first, roi=args.roi)
    return np.asarray(seg(first, None), bool)


def _mask0_stage(runner: Runner, rec, track):
    """Frame 0's object mask (tracks' pixels) as the track stage ``track`` segmented it, cached:
    the observation the carried silhouette
    (:func:`~deformjax.evaluation.real.carried_silhouette_scores`) starts from."""
    argv = list(track.info["argv"])

    def build(out):
        np.save(Path(out) / "mask0.npy", first_frame_mask(argv))
        return {}

    settings = {
        "recording": rec.name,
        "code": code_hash(
            "deformjax.commands.track_video",
            "deformjax.perception.graphcut",
            first_frame_mask,
            exclude=("deformjax.viz",),
        ),
    }
    return runner.run(f"mask0/{rec.name}", settings, build, inputs=[track])


def _build_flow(rec, out: Path) -> dict:
    from deformjax.evaluation.real import flow_carried_points
    from deformjax.io.real import iter_frames

    frames = list(iter_frames(rec))
    carried = flow_carried_points(frames, rec.labels_px[0])
    np.save(out / "carried.npy", carried.astype(np.float64))
    return {"frames": len(frames)}


def _flow_stage(runner: Runner, rec):
    stat = (rec.video_path or rec.image_paths[0]).stat()
    settings = {
        "recording": rec.name,
        "source_size": stat.st_size,
        "source_mtime": stat.st_mtime,
        "code": code_hash("deformjax.evaluation.real", _build_flow),
    }
    return runner.run(f"flow/{rec.name}", settings, lambda out: _build_flow(rec, Path(out)))


# ------------------------------------------------------------------------------------ dynamics


VAL_FRACTION = 0.25
"""The last quarter of each training press validates (model selection, the plateau schedule); the
first three quarters train. Training needs a validation split and there are only two training
presses; the held-out press is never seen, not even for selection."""


def frames_of(tracks, lo: int, hi: int):
    """``tracks`` cut to frames ``lo..hi-1`` (the per-frame ``extra`` diagnostics left out)."""
    return tracks.frames(slice(lo, hi))


def training_parts(preset: RealPreset, named_tracks) -> tuple[list, list[str], dict]:
    """``(tracks, names, split)`` of the training and validation trajectories cut from the
    training presses ``named_tracks`` (``[(name, Tracks)]``), in :func:`build_dataset`'s form.

    Each press's first ``n`` frames train and the next ``m`` validate, with ``n + m`` the
    shortest press's length and ``m`` :data:`VAL_FRACTION` of it (the relational model trains on
    trajectories of one shape; a longer press's later frames are left out). With
    ``preset.mirror`` each training part is joined by its mirror image
    (:func:`deformjax.dynamics.augment.mirrored`), and with ``preset.rotate_deg`` /
    ``preset.scale_by`` each of those by its rotated / scaled copies; validation stays on the
    recorded presses.
    With ``preset.train_whole`` the training parts are the whole ``n + m`` frames (the
    validation part then also trains: it only keeps the epoch).
    """
    from deformjax.dynamics import augment

    if not named_tracks:
        raise ValueError("training_parts: no training press")
    T = min(tr.num_frames for _, tr in named_tracks)
    n = int(round(T * (1 - VAL_FRACTION)))
    if n < 2 or T - n < 2:
        raise ValueError(
            f"the shortest training press has {T} tracked frames; training and validation need "
            f"at least 2 each (track more frames: a smaller --step)"
        )
    parts, names, split = [], [], {"train": [], "val": []}

    def add(which, tracks, name):
        split[which].append(len(parts))
        parts.append(tracks)
        names.append(name)

    end = T if preset.train_whole else n
    for name, tr in named_tracks:
        part = frames_of(tr, 0, end)
        views = [(part, f"{name}[:{end}]")]
        if preset.mirror:
            views.append((augment.mirrored(part), f"{name}[:{end}] mirrored"))
        for view, label in list(views):
            if preset.rotate_deg > 0:
                for a in (preset.rotate_deg, -preset.rotate_deg):
                    views.append((augment.rotated_scaled(view, a, 1.0), f"{label} rotated {a:g}"))
            if preset.scale_by > 0:
                for f in (1 + preset.scale_by, 1 - preset.scale_by):
                    views.append((augment.rotated_scaled(view, 0.0, f), f"{label} scaled {f:g}"))
        for view, label in views:
            add("train", view, label)
        add("val", frames_of(tr, n, T), f"{name}[{n}:{T}]")
    return parts, names, split


def prediction_dataset(preset: RealPreset, named_train, named_test):
    """The 2-D graph dataset of a prediction: :func:`training_parts` of the training presses
    ``named_train`` (``[(name, Tracks)]``) and the test press ``named_test`` (``(name, Tracks)``)
    as the test split. One contact radius for all (the largest of the files', in the tracks'
    pixels), since a dataset holds one; ``preset.history`` past velocities per node.
    ``ValueError`` where the dynamics cannot build it."""
    from deformjax import dynamics

    parts, names, split = training_parts(preset, named_train)
    parts.append(named_test[1])
    names.append(named_test[0])
    split["test"] = [len(parts) - 1]
    radius = max(contact_nodes(tr)[2] for _, tr in [*named_train, named_test])
    graph_cfg = dynamics.GraphConfig(contact_radius=float(radius), history=preset.history)
    return dynamics.build_dataset(parts, graph_cfg, split=split, names=names)


def model_config(preset: RealPreset, layout):
    """The preset's model fitted to the dataset's layout (D = 2 in and out), with the preset's
    ``model_options``."""
    from deformjax import dynamics

    if preset.model == "relational":
        L = preset.latent
        base = dynamics.ModelConfig.relational(
            node_encoder=(L, L),
            relation_encoder=(L, L),
            effect=L,
            decoder_hidden=(L,),
            propagation_steps=preset.message_steps,
            contact_motion=preset.contact_motion,
            contact_radius_factor=preset.contact_radius_factor,
        )
    else:
        base = dynamics.ModelConfig.thesis(preset.model)
    return dataclasses.replace(base, **dict(preset.model_options)).fitted_to(layout)


def train_and_roll_out(ds, model_cfg, train_cfg, out, constrain=None) -> np.ndarray:
    """Train on ``ds`` (:func:`deformjax.dynamics.train`, the epoch kept by the validation
    rollouts) into ``out`` and roll the kept model out free-running from frame 0 of the test
    trajectory (:func:`roll_out`): its positions ``[T, M, 2]``."""
    from deformjax import dynamics

    dynamics.train(ds, model_cfg, train_cfg, str(out), resume=True, progress=False)
    return roll_out(ds, out, constrain)


def train_config(preset: RealPreset, seed: int):
    """The :class:`~deformjax.dynamics.TrainConfig` the preset trains its model ``seed`` with."""
    from deformjax import dynamics

    return dynamics.TrainConfig(
        epochs=preset.epochs,
        seed=seed,
        velocity_noise_mps=preset.velocity_noise,
        multi_step=preset.multi_step,
        multi_step_epochs=preset.multi_step_epochs or None,
    )


def roll_out(ds, out, constrain=None, rest_calibration: bool | None = None) -> np.ndarray:
    """The model trained into ``out`` rolled out free-running from frame 0 of ``ds``'s test
    trajectory, only the pusher known, with ``constrain`` inside the rollout's step
    (:func:`rollout_constraints`; ``None``: none): its positions ``[T, M, 2]``. The epoch was
    kept by validation rollouts without constraints. ``rest_calibration``: roll out with
    ``ModelConfig.rest_calibration`` set so (``None``: as the model was trained)."""
    import dataclasses

    from deformjax import dynamics

    model = dynamics.load_model(str(out))
    cfg = model.model_cfg
    if rest_calibration is not None:
        cfg = dataclasses.replace(cfg, rest_calibration=rest_calibration)
    r = dynamics.rollout(
        cfg,
        model.params,
        model.normalisation,
        ds.trajectories[ds.split["test"][0]],
        T=10**9,
        graph_cfg=model.graph_cfg,
        constrain=constrain,
    )
    return np.asarray(r.positions)[..., :2]


@dataclasses.dataclass(frozen=True)
class AtRest:
    """The velocity function of a material at rest: v(t+1) = 0 for every node (``dim``: D).
    Rolled out with the preset's constraints inside the step (:func:`kinematic_rollout`), the
    nodes move only where a constraint moves them."""

    dim: int

    def __call__(self, args, graph, t):
        import jax.numpy as jnp

        return jnp.zeros((graph.nodes.shape[0], self.dim), graph.nodes.dtype)


def kinematic_rollout(ds, constrain=None) -> np.ndarray:
    """The prediction without learning: ``ds``'s test trajectory rolled out free-running from
    frame 0 with zero velocities (:class:`AtRest`) and ``constrain`` inside the step
    (:func:`rollout_constraints`), the same rollout as :func:`roll_out`'s: its positions
    ``[T, M, 2]``. Without a constraint it is "nothing moves"; with the pusher's ball, the
    nodes inside the ball are pushed radially onto its surface in every frame and stay where
    they are pushed (a purely kinematic plastic dent), the baseline a learned model must beat."""
    from deformjax.dynamics import rollouts

    traj = ds.trajectories[ds.split["test"][0]]
    pos, _ = rollouts.rollout_trajectory(
        AtRest(traj.layout.dim), None, traj, 10**9, constrain=constrain
    )
    return np.asarray(pos)[..., :2]


def rest_without_contact(positions, pusher_xy, pusher_valid, radius: float) -> np.ndarray:
    """A rollout ``positions [T,M,2]`` (the tracks' pixels) whose nodes move only while the
    pusher touches the graph: from frame t to t+1 every node takes the rollout's own step where
    some node of the constrained frame t lies within ``radius`` of the pusher ``pusher_xy[t]``
    (and the pusher is observed, ``pusher_valid[t]``), and stays where it is otherwise.

    Beyond the thesis, applied to the rollout's output (the model's rollout is not changed): a
    plastic material pressed slowly (plasticine) is at rest without a contact force, so neither
    the drift before the first touch nor the motion a model goes on with after the release is
    physical. Where contact ends and starts again, the steps taken after it are the model's from
    its own unconstrained state. Not for a material that springs back (a sponge moves after the
    release)."""
    pos = np.asarray(positions, np.float64)
    xy, valid = np.asarray(pusher_xy, np.float64), np.asarray(pusher_valid, bool)
    if xy.shape != (len(pos), 2) or valid.shape != (len(pos),):
        raise ValueError(
            f"the pusher must be [T={len(pos)},2] with validity [T], got {xy.shape}, {valid.shape}"
        )
    out = pos.copy()
    for t in range(len(pos) - 1):
        touching = valid[t] and np.linalg.norm(out[t] - xy[t], axis=-1).min() < radius
        out[t + 1] = out[t] + (pos[t + 1] - pos[t] if touching else 0.0)
    return out


def pusher_ball_radius(tracks) -> float:
    """The pusher ball's own radius in the tracks' units: ``extra["pusher_radius_px"]``, which
    ``deformjax track-video`` writes beside the pusher's track (the file's ``contact_radius`` is
    larger: the ball plus 2 QE_max, the contact edges' reach). ``ValueError`` where the file has
    none."""
    radius = tracks.extra.get("pusher_radius_px")
    if radius is None or not np.isfinite(float(radius)) or float(radius) <= 0:
        raise ValueError(
            "the track file records no pusher ball radius (extra['pusher_radius_px'], written by "
            "deformjax track-video with a pusher); track the press again with --pusher-radius, "
            "or set RealPreset.pusher_ball = 'off'"
        )
    return float(radius)


def rollout_constraints(preset: RealPreset, tracks, where: str):
    """The preset's constraints (:mod:`deformjax.dynamics.constraints`) for a rollout of
    ``tracks``' press, as one hook (``None``: none): with ``where="step"`` those applied inside
    the rollout's step, with ``where="output"`` those applied to the output (the ``"output"``
    ones and the ``"step"`` ones again: see :class:`RealPreset`). The ball first (in the step,
    its push spread to the neighbours by ``preset.pusher_spread`` passes), then the table: no
    node is left below the table."""
    from deformjax.dynamics import constraints

    if where not in ("step", "output"):
        raise ValueError(f"where must be 'step' or 'output', got {where!r}")
    modes = ("step",) if where == "step" else ("step", "output")
    ball = None
    if preset.pusher_ball in modes:
        ball = constraints.OutsidePusher(pusher_ball_radius(tracks))
        if where == "step" and preset.pusher_spread:
            ball = constraints.SpreadToNeighbours(ball, preset.pusher_spread)
    table = constraints.AboveTable() if preset.table in modes else None
    return constraints.chain(ball, table)


def constrained(preset: RealPreset, predicted, tracks, radius: float) -> np.ndarray:
    """The rollout ``predicted [T,M,2]`` of ``tracks``' press under the preset's constraints
    applied to the output: :func:`rest_without_contact` with the model's contact ``radius``,
    then :func:`rollout_constraints` (``where="output"``) on every frame after frame 0
    (:func:`deformjax.dynamics.constraints.on_frames`); unchanged where the preset sets none."""
    from deformjax.dynamics import constraints

    out = np.asarray(predicted, np.float64)
    if preset.rest_without_contact:
        xy, valid, _ = contact_nodes(tracks)
        out = rest_without_contact(out, xy[: len(out), 0], valid[: len(out), 0], radius)
    hook = rollout_constraints(preset, tracks, "output")
    if hook is not None:  # the rollout's first M' slots (the dataset's), the rest unused
        T, M = out.shape[:2]
        xy, _, _ = contact_nodes(tracks)
        observed = constraints.Observed.of(
            np.asarray(tracks.positions)[:T, :M], np.asarray(tracks.node_mask)[:T, :M], xy[:T]
        )
        out = constraints.on_frames(hook, out, observed).astype(np.float64)
    return out


def mixed_widths_note(preset: RealPreset, named_tracks) -> str | None:
    """What the report says where the tracks ``named_tracks`` (``[(name, Tracks)]``) were
    tracked on frames of different widths (the track files' ``image_width_px``), naming each
    recording and its tracked size; ``None`` where they share one width (or do not record it).
    A recording narrower than the preset's tracked width is tracked as it is, never enlarged
    (:func:`~deformjax.pipeline.real_scores.recording_preset`), and a dataset holds pixels of
    one size (:func:`deformjax.dynamics.data.check_compatible` refuses such tracks), so the
    prediction is then not made."""
    from deformjax.dynamics.data import size_label, tracked_image_size
    from deformjax.io.real import REFERENCE_WIDTH_PX

    sizes = {name: tracked_image_size(tr) for name, tr in named_tracks}
    widths = {size[0] for size in sizes.values() if size is not None}
    if len(widths) < 2:
        return None
    each = ", ".join(
        size_label(name, size) for name, size in sorted(sizes.items()) if size is not None
    )
    width = round(REFERENCE_WIDTH_PX * preset.scale)
    return (
        f"the recordings were tracked at different widths ({each}): a recording narrower than "
        f"{width} px is tracked at its own width, never enlarged, and a dataset holds pixels of "
        f"one size, so no model was trained; resize the narrower recordings to at least "
        f"{width} px wide (python experiments/transform_recording.py SRC DST --size W,H) or "
        f"leave them out of the folder"
    )


def mixed_rates_note(preset: RealPreset, named_tracks) -> str | None:
    """What the report says where the tracks ``named_tracks`` (``[(name, Tracks)]``) have
    different frame periods (``Tracks.dt``, as :func:`deformjax.dynamics.build_dataset` compares
    them), naming each recording with its video's frame rate (``preset.step / dt``: every
    ``step``-th frame is tracked whatever the rate); ``None`` where they share one. A dataset
    holds one frame period, so the prediction is then not made. Tracks that record no period
    are not compared."""
    from deformjax.io.real import IMAGES_FPS

    dts = {name: float(tr.dt) for name, tr in named_tracks if getattr(tr, "dt", None)}
    if len({round(dt, 9) for dt in dts.values()}) < 2:
        return None
    each = ", ".join(f"{name} {preset.step / dt:.4g} fps" for name, dt in sorted(dts.items()))
    return (
        f"the recordings run at different frame rates ({each}): their tracks have different "
        f"frame periods and a dataset holds one, so no model was trained; record the presses "
        f"of one object at one frame rate, or leave the others out of the folder (a folder "
        f"of images without a video plays at {IMAGES_FPS:g} fps)"
    )


def held_out_dataset(preset: RealPreset, held, train_recs, tracks_by_name: dict):
    """``(dataset, None)``: :func:`prediction_dataset` of ``train_recs``' tracks with ``held``'s
    as the test split, or ``(None, reason)`` where the dynamics cannot build one from these
    track files (2-D, one contact node, one frame rate: :func:`mixed_rates_note`, one tracked
    width: :func:`mixed_widths_note`). Built
    once per run and shared by :func:`predict` and :func:`kinematic_prediction`, which score
    the same test trajectory."""
    named = [(r.name, tracks_by_name[r.name][1]) for r in train_recs]
    named_all = [*named, (held.name, tracks_by_name[held.name][1])]
    mixed = mixed_rates_note(preset, named_all) or mixed_widths_note(preset, named_all)
    if mixed is not None:
        return None, mixed
    try:
        ds = prediction_dataset(preset, named, (held.name, tracks_by_name[held.name][1]))
    except ValueError as err:
        return None, f"the dynamics cannot build a dataset from these 2-D track files ({err})"
    return ds, None


class Prediction(NamedTuple):
    """What :func:`predict` returns: the prediction's positions ``[T, M, 2]`` (the tracks'
    pixels; ``None`` where no model could be trained), the note the report prints, and each
    seed's rollout (the same constraints applied), in seed order."""

    positions: np.ndarray | None
    note: str
    seeds: list


def predict(
    runner: Runner, preset, held, train_recs, tracks_by_name: dict, progress: bool, ds=None
) -> Prediction:
    """Train the preset's model (``preset.model``) on ``train_recs``' tracks and roll it out
    free-running on ``held``'s (:class:`Prediction`). No positions, with the reason as the note,
    where the dynamics cannot build a dataset from these track files (2-D, one contact node).

    The dataset is ``ds`` where given, else :func:`held_out_dataset`'s (the held-out press its
    test split). ``preset.ensemble`` models are trained with consecutive seeds (one cached
    stage each) and the prediction is the mean of their rollouts' positions: with two training
    presses a single model's score moves with its seed, and the mean of independently trained
    models varies less.
    """
    if ds is None:
        ds, why = held_out_dataset(preset, held, train_recs, tracks_by_name)
        if ds is None:
            return Prediction(None, why, [])
    names, split, graph_cfg = list(ds.sources), ds.split, ds.graph_cfg
    model_cfg = model_config(preset, ds.layout)
    no_ball = ""
    if preset.pusher_ball != "off":
        try:
            pusher_ball_radius(tracks_by_name[held.name][1])
        except ValueError:  # a track file without the ball's radius: the rest still predicts
            preset = dataclasses.replace(preset, pusher_ball="off")
            no_ball = "; no pusher ball radius in the track file, so no ball constraint"
    in_step = rollout_constraints(preset, tracks_by_name[held.name][1], "step")
    rollouts = []
    for seed in range(preset.seed, preset.seed + preset.ensemble):
        train_cfg = train_config(preset, seed)
        settings = {
            "tracks": [tracks_digest(tracks_by_name[r.name][1]) for r in [*train_recs, held]],
            "names": names,
            "split": split,
            "mirror": preset.mirror,
            "graph_cfg": graph_cfg.to_dict(),
            "model": dataclasses.asdict(model_cfg),
            "train": dataclasses.asdict(train_cfg),
            "constraints_in_step": repr(in_step),
            "code": code_hash(
                "deformjax.dynamics",
                "deformjax.dynamics.augment",
                "deformjax.dynamics.constraints",
                predict,
                held_out_dataset,
                prediction_dataset,
                training_parts,
                model_config,
                train_and_roll_out,
                roll_out,
                rollout_constraints,
                pusher_ball_radius,
                frames_of,
            ),
        }
        if progress:
            print(f"[real] training and rolling out ({preset.model} model, seed {seed})")

        def build(out, train_cfg=train_cfg):
            pred = train_and_roll_out(ds, model_cfg, train_cfg, out, in_step)
            np.save(Path(out) / "predicted.npy", pred)
            return {}

        unit = runner.run(f"train_rollout/seed{seed}", settings, build, resumable=True)
        rollouts.append(np.load(unit.file("predicted.npy")))
    n = len(rollouts)
    what = f"{preset.model} model" + (f", mean of {n} seeds' rollouts" if n > 1 else "")
    radius = graph_cfg.contact_radius * model_cfg.contact_radius_factor
    held_tracks = tracks_by_name[held.name][1]
    mean = constrained(preset, np.mean(rollouts, axis=0), held_tracks, radius)
    each = [constrained(preset, r, held_tracks, radius) for r in rollouts]
    where = {"step": "in every step", "output": "on the output"}
    rules = [
        ("at rest without contact", preset.rest_without_contact),
        (f"above the table {where.get(preset.table)}", preset.table != "off"),
        (f"outside the pusher's ball {where.get(preset.pusher_ball)}", preset.pusher_ball != "off"),
    ]
    rules = [r for r, on in rules if on]
    rules = f" ({', '.join(rules)})" if rules else ""
    return Prediction(mean, f"{what}, free-running from frame 0{rules}{no_ball}", each)


def kinematic_prediction(preset: RealPreset, held, train_recs, tracks_by_name: dict, ds=None):
    """The prediction without learning, scored beside the model: ``held``'s press rolled out
    free-running from frame 0 with zero velocities and the preset's constraints inside the step
    (:func:`kinematic_rollout`: frame 0's graph whose nodes the pusher's ball pushes out of it,
    a purely kinematic dent), ``[T, M, 2]`` in the tracks' pixels, or ``None`` where the
    dynamics cannot build a dataset from these track files. ``ds``: the dataset
    :func:`predict` used (:func:`held_out_dataset`; built here where not given). Without a ball
    radius in the held-out track file (or with the ball off) it is "nothing moves"."""
    held_tracks = tracks_by_name[held.name][1]
    if ds is None:
        ds, _ = held_out_dataset(preset, held, train_recs, tracks_by_name)
        if ds is None:
            return None
    if preset.pusher_ball != "off":
        try:
            pusher_ball_radius(held_tracks)
        except ValueError:
            preset = dataclasses.replace(preset, pusher_ball="off")
    step = rollout_constraints(preset, held_tracks, "step")
    return constrained(
        preset,
        kinematic_rollout(ds, step),
        held_tracks,
        ds.graph_cfg.contact_radius * model_config(preset, ds.layout).contact_radius_factor,
    )


def tracks_digest(tracks) -> str:
    """SHA-256 of what the dynamics reads from a track file (positions, masks, edges, contact
    nodes, frame period, units, contact radius): the training stage's key, so that a track file
    rewritten with the same content (a zip archive stamps its time) keeps the trained model."""
    import hashlib

    h = hashlib.sha256()
    for name in ("positions", "node_mask", "adjacency", "fingertips", "fingertip_valid"):
        arr = np.ascontiguousarray(getattr(tracks, name))
        h.update(f"{name}{arr.dtype}{arr.shape}".encode())
        h.update(arr.tobytes())
    h.update(repr((tracks.dt, tracks.units, tracks.contact_radius)).encode())
    return h.hexdigest()


# ------------------------------------------------------------------------------------- runner


def recordings_metrics(preset: RealPreset, recs, tracked_size: dict) -> dict:
    """``metrics["recordings"]``: frame size, scale, tracked size (``tracked_size[name]``,
    ``[W, H]`` of the frames stage) and ball radius of each recording of ``recs`` that was
    tracked (a name in ``tracked_size``); a skipped one is in ``metrics["skipped"]`` only, so
    that the report compares the sizes of the tracks the run has."""
    return {
        r.name: {
            "frame_size": list(r.frame_size),
            "track_scale": recording_preset(preset, r).scale,
            "tracked_size": tracked_size[r.name],
            "finger_radius_px": r.finger_radius_px,
            "finger_radius_source": r.finger_radius_source,
        }
        for r in recs
        if r.name in tracked_size
    }


def reproduce_real(
    folder: str | os.PathLike | None,
    out: str | os.PathLike,
    preset: RealPreset = RealPreset(),
    force: tuple[str, ...] = (),
    progress: bool = True,
) -> dict:
    """Run the real preset (module docstring) and write ``out/metrics.json``, ``out/report.md``
    and ``out/figures/``; returns the metrics. ``ValueError`` for a bad folder or split."""
    from deformjax.tracks import load_tracks

    t0 = time.perf_counter()
    folder = default_folder() if folder is None else Path(folder)
    recs = find_recordings(folder)
    held, train = choose_split(recs, preset.test_recording)
    out = Path(out)
    if out.resolve() == folder.resolve() or folder.resolve() in out.resolve().parents:
        raise ValueError(
            f"the output folder {str(out)!r} is inside the input folder; choose another"
        )
    try:
        label_roi(held)
    except ValueError as err:
        raise ValueError(f"the test recording cannot be tracked: {err}") from None
    if not train:  # said before the tracking, which still runs: its scores stand
        print(f"[real] {no_training_note(held, recs)}; tracking and scoring only")
    runner = Runner(out / "stages", force=force, log=print)
    tracks_by_name, track_units, skipped, tracked_size = {}, {}, {}, {}
    for rec in recs:
        try:
            label_roi(rec)
        except ValueError as err:
            skipped[rec.name] = str(err)
            continue
        if progress:
            print(f"[real] {rec.name}: frames and tracking")
        rp = recording_preset(preset, rec)
        frames = _frames_stage(runner, rec, rp)
        unit = _track_stage(runner, rec, rp, frames, progress)
        tracks_by_name[rec.name] = (unit.file("track.npz"), load_tracks(unit.file("track.npz")))
        track_units[rec.name] = unit
        tracked_size[rec.name] = frames.info.get("size")
    t_track = time.perf_counter() - t0
    # an assumed ball radius replaced by the one measured while tracking (scores, figures)
    recs = [
        with_measured_radius(r, tracks_by_name[r.name][1], recording_preset(preset, r).scale)
        if r.name in tracks_by_name
        else r
        for r in recs
    ]
    by_name = {r.name: r for r in recs}
    held = by_name[held.name]
    held_preset = recording_preset(preset, held)
    train = [by_name[r.name] for r in train if r.name in tracks_by_name]
    predicted, note, seed_rollouts = None, no_training_note(held, recs, skipped), []
    failures = {}
    ds = None
    if train:
        ds, why = held_out_dataset(preset, held, train, tracks_by_name)
        note = why or note
    if ds is not None:
        try:
            predicted, note, seed_rollouts = predict(
                runner, preset, held, train, tracks_by_name, progress, ds
            )
        except StageError as err:  # the rest of the report still stands; the error is in it
            predicted, note = None, f"training or rollout failed: {err}"
            failures["prediction"] = str(err)
            print(f"[real] {note}")
    # the baseline without learning, on the same dataset: it needs no training, so it stands
    # where the prediction failed too
    kinematic = (
        None if ds is None else kinematic_prediction(preset, held, train, tracks_by_name, ds)
    )
    t_dyn = time.perf_counter() - t0 - t_track
    if predicted is not None:  # full-resolution px, every tracked frame of the held-out press
        out.mkdir(parents=True, exist_ok=True)
        np.save(out / "predicted.npy", to_full_px(predicted, held_preset.scale))
    scores, loop_closure, masks0 = {}, {}, {}
    for rec in recs:
        rp = recording_preset(preset, rec)
        if rec.name in tracks_by_name:
            loop_closure[rec.name] = loop_closure_px(tracks_by_name[rec.name][1], rp)
        if rec.labels_px is None or rec.name not in tracks_by_name:
            continue
        flow = np.load(_flow_stage(runner, rec).file("carried.npy"))
        pred = predicted if rec.name == held.name else None
        kin = kinematic if rec.name == held.name else None
        if progress:
            print(f"[real] {rec.name}: scores")
        mask0 = np.load(_mask0_stage(runner, rec, track_units[rec.name]).file("mask0.npy"))
        masks0[rec.name] = mask0
        scores[rec.name] = score_recording(
            rec, rp, tracks_by_name[rec.name][1], flow, pred, mask0, kinematic=kin
        )
    metrics = {
        "preset": "real",
        "folder": str(folder),
        "settings": preset.to_dict(),
        "test_recording": held.name,
        "train_recordings": [r.name for r in train],
        "prediction": None if predicted is None else preset.model,
        "prediction_note": note,
        "predicted_file": None if predicted is None else str(out / "predicted.npy"),
        "skipped": skipped,
        "failures": failures,
        "unscored": {} if held.labels_px is not None else {held.name: UNLABELLED_NOTE},
        "loop_closure_px": loop_closure,
        "against_tracks": {}
        if held.labels_px is not None
        else {
            held.name: contour_against_tracks(tracks_by_name[held.name][1], held_preset, predicted)
        },
        "seed_spread": seed_spread(
            tracks_by_name[held.name][1],
            held_preset,
            seed_rollouts,
            range(preset.seed, preset.seed + len(seed_rollouts)),
        )
        if len(seed_rollouts) > 1
        else None,
        "scores": scores,
        "recordings": recordings_metrics(preset, recs, tracked_size),
        "stages": runner.history,
        "seconds": {"tracking": t_track, "dynamics": t_dyn},
    }
    t_fig = time.perf_counter()
    metrics["figures"] = (
        write_figures(
            out / "figures",
            held,
            held_preset,
            tracks_by_name[held.name][1],
            scores[held.name],
            predicted,
            masks0.get(held.name),
        )
        if held.name in scores
        else []
    )
    metrics["figures"] += write_recording_figures(
        out / "figures", recs, preset, tracks_by_name, held, predicted, stage_histories(runner)
    )
    metrics["seconds"]["figures"] = time.perf_counter() - t_fig
    metrics["seconds"]["total"] = time.perf_counter() - t0
    metrics["wall_seconds"] = metrics["seconds"]["total"]
    write_json_atomic(out / "metrics.json", _strict_json(metrics))
    write_report(out / "report.md", metrics)
    return metrics


# ------------------------------------------------------------------------ figures and report


# Options of the synthetic presets that the real preset would otherwise ignore silently.
SYNTHETIC_ONLY = (
    "objects",
    "trajectories",
    "split",
    "frames",
    "only",
    "motion",
    "dynamics_method",
    "settle_iters",
    "min_iters",
    "normalisation",
    "lr",
    "velocity_noise",
    "multi_step",
    "select_by",
    "videos",
)


REAL_STAGES = ("frames", "mask0", "flow", "track", "train_rollout")  # the stages' unit names
REAL_RUN_FILES = ("metrics.json", "report.md", "figures", "stages", "predicted.npy")  # in --out
REAL_RUN_MARK = "no real run's metrics.json, no stages/ of the real preset alone"


def is_real_run(path: Path) -> bool:
    """Whether ``path`` is a real preset run's folder (one it may write into again): its
    ``metrics.json`` names a test recording, or, before the first run finished, its ``stages/``
    holds this preset's stages only."""
    try:
        metrics = json.loads((path / "metrics.json").read_text())
    except (OSError, ValueError):
        metrics = None
    if isinstance(metrics, dict) and "test_recording" in metrics:
        return True
    stages = path / "stages"
    if not stages.is_dir():
        return False
    return {p.name for p in stages.iterdir() if not p.name.startswith(".")} <= set(REAL_STAGES)


def main(args) -> int:
    """``deformjax reproduce --preset real [FOLDER]`` (the arguments of
    :mod:`deformjax.commands.reproduce`)."""
    import sys

    from deformjax.commands._safety import UsageError
    from deformjax.commands.reproduce import check_force, check_out_folder

    given = [
        f"--{n.replace('_', '-')}"
        for n in SYNTHETIC_ONLY
        if getattr(args, n, None) is not None and getattr(args, n) is not False
    ]
    if given:
        print(
            f"deformjax reproduce: {', '.join(given)}: options of the synthetic presets, which "
            f"--preset real does not use; leave them out",
            file=sys.stderr,
        )
        return 2
    folder = Path(args.folder) if args.folder else default_folder()
    if args.folder is None and not folder.is_dir():
        print(
            f"deformjax reproduce: --preset real needs a folder of real recordings; "
            f"{str(folder)} does not exist, so give one: deformjax reproduce --preset real FOLDER",
            file=sys.stderr,
        )
        return 2
    preset = RealPreset(
        test_recording=args.test_recording,
        model=args.model,
        **({"epochs": args.epochs} if args.epochs else {}),
    )
    out = args.out or "runs/real"
    try:
        check_force(args.force, REAL_STAGES)
        check_out_folder(out, REAL_RUN_FILES, is_real_run, REAL_RUN_MARK)
    except UsageError as err:
        print(f"deformjax reproduce: {err}", file=sys.stderr)
        return 2
    try:
        metrics = reproduce_real(
            folder, out, preset, force=tuple(args.force), progress=not args.no_progress
        )
    except ValueError as err:
        print(f"deformjax reproduce: {err}", file=sys.stderr)
        return 2
    except StageError as err:  # the message names the stage and what to do
        print(f"deformjax reproduce: {err}", file=sys.stderr)
        return 1
    figures = f"  figures: {out}/figures/" if metrics["figures"] else ""
    print(
        f"report: {out}/report.md  metrics: {out}/metrics.json{figures}  "
        f"({metrics['wall_seconds']:.0f} s)"
    )
    for name, msg in metrics["failures"].items():  # reported, and the run is not a success
        print(f"FAILED {name}: {msg}", file=sys.stderr)
    return 1 if metrics["failures"] else 0

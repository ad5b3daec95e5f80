"""The real preset's settings (:mod:`deformjax.pipeline.real`): :class:`RealPreset`, the
``ModelConfig`` fields it sets itself (:data:`PRESET_MODEL_FIELDS`), where its constraints
apply (:data:`CONSTRAINT_MODES`) and the ROIs known for the dataset's recordings without labels
(:data:`KNOWN_ROIS`), with why its defaults are what they are.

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
(:func:`~deformjax.pipeline.real_recordings.mixed_widths_note`: the report says which
recordings, at which sizes).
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
"""

from __future__ import annotations

import dataclasses

KNOWN_ROIS = {"sponge_shortside": (540, 300, 140, 260)}
"""ROIs (x, y, w, h) of the dataset's recordings without labels in its 1288x964 pixels, chosen
by eye (a rectangle inside the object on frame 0);
:func:`~deformjax.pipeline.real_recordings.known_roi` applies them. A recording's own ``roi.txt``
comes first (:mod:`deformjax.io.real`); labelled recordings without one take the central half of
the frame-0 label polygon's bounding box."""


@dataclasses.dataclass(frozen=True)
class RealPreset:
    """Settings of the real preset (see the module docstring).

    step: every step-th video frame is tracked. scale: frames resized by this for tracking,
    for a recording as wide as the dataset's (1288 px); another width is resized to the same
    tracked width, never enlarged (:func:`~deformjax.pipeline.real_scores.recording_preset`).
    max_points: silhouette points per frame. test_recording: the held-out press (None: default).
    train_recordings: the training presses by name (None: the held-out object's other presses,
    else every other recording; :func:`~deformjax.pipeline.real_recordings.choose_split`).
    model: ``"relational"`` (``ModelConfig.relational()`` sized by ``latent`` and
    ``message_steps``), or the thesis' ``"in"`` / ``"propnet"`` (their own sizes).
    epochs: training epochs. seed: the GNG's seed and the first training seed.
    ensemble: models trained with seeds ``seed .. seed + ensemble - 1``; the prediction is the
    mean of their free-running rollouts (:func:`~deformjax.pipeline.real_dynamics.predict`).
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
    graph (:func:`~deformjax.pipeline.real_dynamics.rest_without_contact`): a plastic material
    pressed slowly is at rest without a contact force. Not for a material that springs back (a
    sponge).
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
    substeps: model steps per tracked frame in the held-out press's free run: the press rolled
    out ``substeps`` times as slow, the pusher's track interpolated linearly between tracked
    frames, and every ``substeps``-th predicted frame kept
    (:func:`~deformjax.pipeline.real_dynamics.slowed`; training and its validation rollouts
    unchanged). For a quasi-static material, whose shape follows the pusher's path and not its
    speed, this is the same press in shorter steps.
    model_options: ``(name, value)`` pairs of :class:`~deformjax.dynamics.ModelConfig` fields
    that the preset does not set through a field of its own (the relational model's
    ``rest_strain``, ``rest_geometry``, ``rest_displacement``, ``target``, ...), applied to the
    model :func:`~deformjax.pipeline.real_dynamics.model_config` builds; part of the training
    stage's key through the model's configuration. Fields the preset sets itself
    (:data:`PRESET_MODEL_FIELDS`) are refused.
    """

    step: int = 2
    scale: float = 0.5
    max_points: int = 1024
    test_recording: str | None = None
    train_recordings: tuple[str, ...] | None = None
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
    substeps: int = 1
    model_options: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "model_options", _model_options(self.model_options))
        if self.train_recordings is not None:
            if isinstance(self.train_recordings, str):
                raise ValueError(
                    f"RealPreset.train_recordings is a sequence of recording names, got the "
                    f"string {self.train_recordings!r}"
                )
            object.__setattr__(self, "train_recordings", tuple(self.train_recordings))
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
        for name, low in (("multi_step", 1), ("multi_step_epochs", 0), ("substeps", 1)):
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
"""``ModelConfig`` fields that :func:`~deformjax.pipeline.real_dynamics.model_config` sets from
a field of the preset (named) or from the dataset's layout (``None``): not ``model_options``."""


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

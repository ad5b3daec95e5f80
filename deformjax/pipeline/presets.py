"""Presets of ``deformjax reproduce``: how much of the thesis' experiment to run.

Three sizes of the same pipeline, all defined here (one place for every default):

* ``tiny``   -- the end-to-end test: one object, three very short trajectories, a narrow model,
  one quantization error. Seconds of compute once compiled; proves every stage and figure runs.
* ``quick``  -- the README's main job (<= 5 minutes on 2 idle CPU cores): the small sponge, a few
  short squeeze-and-release trajectories, thesis-size IN and PropNet beside the relational
  simulator, the QE sweep of Figures 3.13-3.14 on one trajectory.
* ``thesis`` -- Section 4.4 as written: 5 objects x 20 trajectories x 800 frames at 30 Hz, split
  16/2/2 by trajectory, 20 epochs at batch size 1, QE_max 0.007/0.005/0.003 for the runtime study.
  Frames are streamed through perception in chunks and never stored. IN and PropNet learn from
  the thesis' BC-GNG tracks; the relational simulator (beyond the thesis) from the flow-guided
  BC-GNG tracks (``dynamics_method_by_model``), each model from its own dataset.

A preset is a frozen dataclass; ``get_preset(name, **overrides)`` returns one with fields replaced
(``objects=("ball",)`` from ``--objects``). Every field that changes a result is part of the
settings that key the stage cache (:mod:`deformjax.pipeline.stages`), so changing a field reruns
exactly the stages it affects.
"""

from __future__ import annotations

import dataclasses
from typing import Any

THESIS_OBJECTS = ("ball", "large_sponge", "small_sponge", "towel", "toy")
METHODS = ("gng", "cgng", "bcgng")
MODELS = ("in", "propnet", "relational")  # the thesis' two and the relational simulator
MOTIONS = ("flow", "none")
FLOW_SUFFIX = "_flow"
"""Method names of the flow-guided runs: ``bcgng_flow`` is BC-GNG with ``motion="flow"``."""
NOISE_FIELDS = frozenset({"velocity_noise_mps", "velocity_noise_rel"})
"""``TrainConfig``'s input noise, in the data's units per second or relative to its motion."""
DYNAMICS_METHODS = (*METHODS, "bcgng" + FLOW_SUFFIX)
"""The tracks a preset's graph dataset can be built from: the thesis' three variants, or the
flow-guided BC-GNG (beyond the thesis: nodes that follow the material in every frame)."""


def flow_methods(preset: Preset) -> tuple[str, ...]:
    """The flow-guided method names a preset's tracking-quality experiments run: BC-GNG's, when
    it runs (the method the thesis tracks with; GNG regrows every frame, so it has no nodes to
    carry, and C-GNG is left out to keep the run's cost)."""
    if preset.motion != "flow" or "bcgng" not in preset.methods:
        return ()
    return ("bcgng" + FLOW_SUFFIX,)


def _pairs(value: Any, field: str, what: str) -> dict[str, Any]:
    """``value`` (``(model, setting)`` pairs, or a dict as ``preset.json`` holds it) as a dict,
    or a ValueError naming ``field`` and the form it takes."""
    try:
        return dict(value)
    except (TypeError, ValueError) as err:
        raise ValueError(
            f'{field} must be (model, {what}) pairs, e.g. (("relational", ...),), got '
            f"{value!r} ({err})"
        ) from err


def base_method(method: str) -> tuple[str, bool]:
    """``("bcgng", True)`` for ``"bcgng_flow"``; ``(method, False)`` for a thesis method."""
    if method.endswith(FLOW_SUFFIX):
        return method[: -len(FLOW_SUFFIX)], True
    return method, False


@dataclasses.dataclass(frozen=True)
class Preset:
    """Everything ``reproduce`` needs to know, in SI units.

    Attributes:
      name: preset name.
      objects: objects to run (``deformjax.sim.OBJECTS`` names); the first one that is the
        small sponge (else the first) is the *figure object* of Chapters 3 and 4.
      trajectories: trajectories per object (seeds ``seed, seed+1, ...``).
      frames: frames per trajectory (30 Hz).
      split: (train, validation, test) trajectory counts; must sum to ``trajectories``.
      held_out_after: how many of the training trajectories take the seeds before the
        validation and test ones (``None``: all of them, train then validation then test in seed
        order); the other training trajectories take the seeds after the test ones. A preset that
        grows its training split this way keeps its validation and test seeds, so its scores stay
        comparable with the smaller split's. Capped at ``split[0]`` (a smaller training split
        given with ``--split`` puts validation right after it).
      seed: base seed of the trajectories and of every random key downstream.
      chunk: frames per simulator chunk streamed through perception.
      max_points: N_max of the padded object point cloud per frame.
      capacity: M, the fixed node capacity of every GNG graph.
      qe_max: QE_max (m) of the tracks that feed the dynamics and the Ch. 3 figures (thesis 0.005).
      qe_sweep: QE_max values of the runtime study (Figures 3.13-3.14).
      methods: GNG variants compared in Chapter 3.
      dynamics_method: the variant whose tracks become the graph dataset of every model without
        its own ``dynamics_method_by_model`` entry (Ch. 4 uses BC-GNG;
        ``"bcgng_flow"``, beyond the thesis, the flow-guided BC-GNG: its tracks are made by the
        ``track`` stage as any method's, so the dataset's key changes with them).
      dynamics_method_by_model: per-model tracks as (model, method) pairs, applied over
        ``dynamics_method`` for that model only (:meth:`dynamics_method_for`): each model learns
        from, and is rolled out on, the dataset of its own tracks; models whose methods agree
        share one dataset. The thesis preset's relational model learns from the flow-guided
        tracks while IN and PropNet, the thesis' baseline, keep the thesis' BC-GNG ones.
        ``reproduce --dynamics-method`` sets one method for every model and drops these.
      eval_trajectories: how many trajectories of the figure object the three-variant comparison
        (runtime, smoothness, correspondence) runs on.
      gng_overrides: extra ``gng.Config.thesis`` fields as (name, value) pairs.
      model_size: ``"thesis"`` (``dynamics.ModelConfig.thesis``, 491,003 parameters) or ``"small"``
        (``ModelConfig.small``, the same layout a few thousand parameters wide; ``tiny`` only).
      model_overrides: extra ``ModelConfig`` fields as (name, value) pairs.
      model_by_model: per-model ``ModelConfig`` fields as (model, ((name, value), ...)) pairs,
        applied over ``model_overrides`` for that model only (the relational model's inputs beyond
        the thesis, such as the rest shape's ``rest_strain``, which IN and PropNet refuse).
      train_overrides: extra ``dynamics.TrainConfig`` fields as (name, value) pairs (the
        stabilisers beyond the thesis: ``normalisation``, ``learning_rate``, ``velocity_noise_mps``,
        ``multi_step``, ``select_by``).
      train_by_model: per-model ``dynamics.TrainConfig`` fields as (model, ((name, value), ...))
        pairs, applied over ``epochs`` / ``batch_size`` / ``train_overrides`` for that model only:
        a training budget per model (the quick preset gives the relational model, whose step
        costs a fraction of PropNet's, the epochs and schedule it needs; IN and PropNet keep the
        preset's thesis-style settings). ``reproduce``'s ``--epochs`` and training flags set
        every model's value, these included.
      models: dynamics models to train.
      epochs: training epochs (thesis 20).
      batch_size: graphs per training step (thesis 1).
      rollout_T: observation intervals T of Figure 4.9 (``frames`` means free-running).
      correspondence_k: k of the region-correspondence metric (see ``metrics.correspondence_mm``).
      fingertips: ``"perception"`` (ArUco poses from the rendered frames, as the thesis) or
        ``"ground_truth"`` (the simulator's poses).
      figure_frames: how many frames the point-cloud/graph sequence figures show.
      motion: ``"flow"`` (beyond the thesis): the tracking-quality experiments also run the
        flow-guided BC-GNG (``bcgng_flow``: nodes carried by the rendered frames' optical flow
        before each ADAPTATION, :mod:`deformjax.perception.flow`) beside the thesis' methods;
        ``"none"``: the thesis only.
    """

    name: str
    objects: tuple[str, ...] = ("small_sponge",)
    trajectories: int = 5
    frames: int = 150
    split: tuple[int, int, int] = (3, 1, 1)
    held_out_after: int | None = None
    seed: int = 0
    chunk: int = 150
    max_points: int = 2000
    capacity: int = 64
    qe_max: float = 0.005
    qe_sweep: tuple[float, ...] = (0.007, 0.005, 0.003)
    methods: tuple[str, ...] = METHODS
    dynamics_method: str = "bcgng"
    dynamics_method_by_model: tuple[tuple[str, str], ...] = ()
    eval_trajectories: int = 1
    gng_overrides: tuple[tuple[str, Any], ...] = ()
    model_size: str = "thesis"
    model_overrides: tuple[tuple[str, Any], ...] = ()
    model_by_model: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()
    train_overrides: tuple[tuple[str, Any], ...] = ()
    train_by_model: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()
    models: tuple[str, ...] = MODELS
    epochs: int = 20
    batch_size: int = 1
    rollout_T: tuple[int, ...] = (1, 10, 50, 150)
    correspondence_k: int = 8
    fingertips: str = "perception"
    figure_frames: int = 4
    motion: str = "flow"

    def __post_init__(self):
        if not self.objects:
            raise ValueError("preset needs at least one object (--objects)")
        bad = [o for o in self.objects if o not in THESIS_OBJECTS]
        if bad:
            raise ValueError(f"unknown object(s) {bad}; choose from {', '.join(THESIS_OBJECTS)}")
        if sum(self.split) != self.trajectories:
            raise ValueError(
                f"preset {self.name!r}: split {self.split} must sum to trajectories="
                f"{self.trajectories}"
            )
        if min(self.split) < 1:
            raise ValueError(
                f"preset {self.name!r}: split {self.split} needs at least one "
                f"trajectory in each of train, validation and test"
            )
        if self.held_out_after is not None and self.held_out_after < 0:
            raise ValueError(
                f"preset {self.name!r}: held_out_after={self.held_out_after} must be >= 0 "
                f"(or None: validation and test after every training trajectory)"
            )
        if self.eval_trajectories > self.trajectories:
            raise ValueError(
                f"preset {self.name!r}: eval_trajectories={self.eval_trajectories} "
                f"exceeds trajectories={self.trajectories}"
            )
        if self.chunk < 1 or self.frames < 8:
            raise ValueError(f"preset {self.name!r}: frames must be >= 8 and chunk >= 1")
        if self.fingertips not in ("perception", "ground_truth"):
            raise ValueError(
                f"fingertips must be 'perception' or 'ground_truth', got {self.fingertips!r}"
            )
        unknown = set(self.methods) - set(METHODS)
        if unknown:
            raise ValueError(f"unknown GNG method(s) {sorted(unknown)}; choose from {METHODS}")
        if self.dynamics_method not in DYNAMICS_METHODS:
            raise ValueError(
                f"unknown dynamics_method {self.dynamics_method!r} (the tracks the graph "
                f"dataset is built from); choose from {DYNAMICS_METHODS}"
            )
        by_model = _pairs(self.dynamics_method_by_model, "dynamics_method_by_model", "method")
        if set(by_model) - set(MODELS):
            raise ValueError(
                f"dynamics_method_by_model names unknown model(s) "
                f"{sorted(set(by_model) - set(MODELS))}; choose from {MODELS}"
            )
        bad = sorted({m for m in by_model.values() if m not in DYNAMICS_METHODS}, key=str)
        if bad:
            raise ValueError(
                f"dynamics_method_by_model names unknown method(s) {bad} (the tracks a model's "
                f"graph dataset is built from); choose from {DYNAMICS_METHODS}"
            )
        if set(self.models) - set(MODELS):
            raise ValueError(
                f"unknown model(s) {sorted(set(self.models) - set(MODELS))}; choose from {MODELS}"
            )
        if set(dict(self.train_by_model)) - set(MODELS):
            raise ValueError(
                f"train_by_model names unknown model(s) "
                f"{sorted(set(dict(self.train_by_model)) - set(MODELS))}; choose from {MODELS}"
            )
        if set(dict(self.model_by_model)) - set(MODELS):
            raise ValueError(
                f"model_by_model names unknown model(s) "
                f"{sorted(set(dict(self.model_by_model)) - set(MODELS))}; choose from {MODELS}"
            )
        if self.motion not in MOTIONS:
            raise ValueError(f"motion must be one of {MOTIONS}, got {self.motion!r}")
        if self.model_size not in ("thesis", "small"):
            raise ValueError(f"model_size must be 'thesis' or 'small', got {self.model_size!r}")
        if self.qe_max not in self.qe_sweep:
            raise ValueError(f"qe_max={self.qe_max} must be one of qe_sweep={self.qe_sweep}")

    @property
    def figure_object(self) -> str:
        """The object of the Ch. 3/4 figures: the small sponge when it runs, as in the thesis."""
        return "small_sponge" if "small_sponge" in self.objects else self.objects[0]

    def dynamics_method_for(self, model: str) -> str:
        """The tracks ``model``'s graph dataset is built from: its ``dynamics_method_by_model``
        entry, else ``dynamics_method``."""
        if model not in MODELS:
            raise ValueError(f"unknown model {model!r}; choose from {MODELS}")
        return dict(self.dynamics_method_by_model).get(model, self.dynamics_method)

    @property
    def dynamics_methods(self) -> tuple[str, ...]:
        """The distinct tracks the preset's models learn from, one dataset per object each:
        ``dynamics_method`` first when a model uses it, then the others in ``models`` order
        (``(dynamics_method,)`` when no model runs)."""
        used = [self.dynamics_method_for(m) for m in self.models]
        first = [self.dynamics_method] if self.dynamics_method in used else []
        return tuple(dict.fromkeys(first + used)) or (self.dynamics_method,)

    @property
    def seeds(self) -> tuple[int, ...]:
        return tuple(range(self.seed, self.seed + self.trajectories))

    def split_indices(self) -> dict[str, list[int]]:
        """Positions in :attr:`seeds` of each split's trajectories: the first
        ``held_out_after`` (default all) training ones, then validation, then test, then the
        remaining training ones."""
        a, b, c = self.split
        h = a if self.held_out_after is None else min(self.held_out_after, a)
        return {
            "train": [*range(h), *range(h + b + c, a + b + c)],
            "val": list(range(h, h + b)),
            "test": list(range(h + b, h + b + c)),
        }

    def split_seeds(self) -> dict[str, tuple[int, ...]]:
        """Trajectory seeds per split (:meth:`split_indices`)."""
        return {k: tuple(self.seeds[i] for i in v) for k, v in self.split_indices().items()}

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["gng_overrides"] = dict(self.gng_overrides)
        d["model_overrides"] = dict(self.model_overrides)
        d["train_overrides"] = dict(self.train_overrides)
        d["train_by_model"] = {m: dict(over) for m, over in dict(self.train_by_model).items()}
        d["model_by_model"] = {m: dict(over) for m, over in dict(self.model_by_model).items()}
        d["dynamics_method_by_model"] = dict(self.dynamics_method_by_model)
        return d

    def model_fields(self, model: str) -> dict[str, Any]:
        """The ``dynamics.ModelConfig`` fields of ``model`` beyond its constructor's defaults:
        ``model_overrides``, then the model's ``model_by_model``."""
        return {**dict(self.model_overrides), **dict(dict(self.model_by_model).get(model, ()))}

    def train_fields(self, model: str) -> dict[str, Any]:
        """The ``dynamics.TrainConfig`` fields of ``model``'s training: ``epochs``,
        ``batch_size``, ``seed``, ``train_overrides``, then the model's ``train_by_model``. The
        input noise is one setting in two units (``velocity_noise_mps``, ``velocity_noise_rel``):
        the later source's noise replaces the earlier one's in either unit."""
        fields = {"epochs": self.epochs, "batch_size": self.batch_size, "seed": self.seed}
        for source in (dict(self.train_overrides), dict(dict(self.train_by_model).get(model, ()))):
            if NOISE_FIELDS & source.keys():
                for k in NOISE_FIELDS:
                    fields.pop(k, None)
            fields.update(source)
        return fields


PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        name="tiny",
        objects=("small_sponge",),
        trajectories=3,
        frames=16,
        split=(1, 1, 1),
        chunk=16,
        max_points=400,
        capacity=32,
        qe_sweep=(0.005,),
        epochs=2,
        batch_size=8,
        model_size="small",
        models=("in", "propnet"),  # the relational model's compile would double the test's time
        rollout_T=(1, 16),
        correspondence_k=8,
        figure_frames=3,
    ),
    "quick": Preset(
        name="quick",
        objects=("small_sponge",),
        # 6 training trajectories (seeds 0-2 and 5-7), validation seed 3, test seed 4: the same
        # validation and test trajectories as a 3/1/1 split (docs/dynamics_scoring.md)
        trajectories=8,
        frames=150,
        split=(6, 1, 1),
        held_out_after=3,
        chunk=50,
        max_points=2000,
        capacity=128,
        epochs=6,
        batch_size=8,
        # the relational model's step costs a fraction of PropNet's: 30 epochs with GNS's noise
        # and a warm-up + cosine schedule, the rest shape's strain and displacement as inputs
        # (docs/dynamics_scoring.md) and its rollouts calibrated at rest (docs/rest_calibration.md);
        # IN / PropNet keep 6 epochs and the thesis' inputs
        model_by_model=(
            (
                "relational",
                (("rest_displacement", True), ("rest_strain", True), ("rest_calibration", True)),
            ),
        ),
        train_by_model=(
            (
                "relational",
                (
                    ("epochs", 30),
                    ("learning_rate", 0.002),
                    ("lr_schedule", "cosine"),
                    ("warmup_steps", 100),
                    ("velocity_noise_mps", 0.001),
                ),
            ),
        ),
        rollout_T=(1, 10, 50, 150),
    ),
    "thesis": Preset(
        name="thesis",
        objects=THESIS_OBJECTS,
        trajectories=20,
        frames=800,
        split=(16, 2, 2),
        chunk=100,
        max_points=5000,
        capacity=128,
        epochs=20,
        batch_size=1,
        # IN / PropNet: Section 4.4's settings on the thesis' BC-GNG tracks. The relational model
        # (beyond the thesis) learns from the flow-guided BC-GNG tracks (on the thesis' ones it
        # learns almost nothing at this size), with the quick preset's recipe at batch 8, a
        # random-walk input noise of 0.15 of the training tracks' velocity rms (0.51 mm/s on the
        # flow-guided tracks, rms 3.43 mm/s; 0.30 mm/s on the thesis' BC-GNG ones, rms 2.03 mm/s:
        # the noise measured best on each), its rollouts calibrated at rest (without, this
        # noise diverged free-running on one of two seeds' validation) and its last 5 epochs on
        # 3-step unrolls of its own predictions (the free run's error against the material on
        # validation 1.14 / 1.02 -> 0.78 / 0.99 mm over two seeds): docs/dynamics_scoring.md
        dynamics_method_by_model=(("relational", "bcgng_flow"),),
        model_by_model=(
            (
                "relational",
                (("rest_displacement", True), ("rest_strain", True), ("rest_calibration", True)),
            ),
        ),
        train_by_model=(
            (
                "relational",
                (
                    ("epochs", 30),
                    ("batch_size", 8),
                    ("learning_rate", 0.002),
                    ("lr_schedule", "cosine"),
                    ("warmup_steps", 100),
                    ("velocity_noise_rel", 0.15),
                    ("multi_step", 3),
                    ("multi_step_epochs", 5),
                ),
            ),
        ),
        rollout_T=(1, 10, 50, 100, 800),
        eval_trajectories=1,
    ),
}


def get_preset(name: str, **overrides: Any) -> Preset:
    """The named preset with ``overrides`` applied (``None`` values are ignored)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
    overrides = {k: v for k, v in overrides.items() if v is not None}
    for key in ("objects", "qe_sweep", "rollout_T", "methods", "models", "split"):
        if key in overrides:
            overrides[key] = tuple(overrides[key])
    try:
        return dataclasses.replace(PRESETS[name], **overrides)
    except TypeError as err:
        raise ValueError(f"bad preset override for {name!r}: {err}") from err

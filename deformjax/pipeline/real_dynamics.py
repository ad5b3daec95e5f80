"""The real preset's dynamics (:mod:`deformjax.pipeline.real`, stage 4 of its overview): the
2-D graph dataset split by recording, the training presses cut into training and validation
parts (:func:`training_parts`, mirrored, rotated or scaled: :mod:`deformjax.dynamics.augment`)
and the held-out press its test split (:func:`held_out_dataset`); the preset's model
(:func:`model_config`, :func:`train_config`) trained and rolled out free-running from frame 0,
only the pusher's trajectory known (the thesis' rollout, Section 4.4.1:
:func:`train_and_roll_out`, :func:`roll_out`); the preset's physical constraints inside the
rollout's step and on its output (:func:`rollout_constraints`, :func:`constrained`,
:mod:`deformjax.dynamics.constraints`); the ensemble's mean, one cached ``train_rollout``
stage per seed (:func:`predict`); and the prediction without learning scored beside it
(:func:`kinematic_prediction`). Why the defaults are what they are:
:mod:`deformjax.pipeline.real_preset`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple

import numpy as np

from deformjax.pipeline.real_preset import RealPreset
from deformjax.pipeline.real_recordings import mixed_rates_note, mixed_widths_note
from deformjax.pipeline.real_scores import contact_nodes
from deformjax.pipeline.stages import Runner, code_hash

VAL_FRACTION = 0.25
"""The last quarter of each training press validates (model selection, the plateau schedule); the
first three quarters train. Training needs a validation split and there are only two training
presses; the held-out press is never seen, not even for selection."""


def frames_of(tracks, lo: int, hi: int):
    """``tracks`` cut to frames ``lo..hi-1`` (the per-frame ``extra`` diagnostics left out)."""
    return tracks.frames(slice(lo, hi))


def slowed(tracks, substeps: int):
    """``tracks``' press played ``substeps`` times as slow: between two tracked frames
    ``substeps - 1`` frames whose node and pusher positions are interpolated linearly (a node or
    the pusher observed at both ends; otherwise it keeps the earlier frame's position and
    observation), the earlier frame's edges, the same frame period, so every velocity is
    ``1 / substeps`` of the press's. Frame ``k * substeps`` is tracked frame ``k``; ``T``
    frames become ``(T - 1) * substeps + 1``. The ``extra`` entries kept are those that are not
    per-frame (the pusher's ball radius). ``substeps = 1``: ``tracks`` itself.

    What :attr:`RealPreset.substeps` rolls a model out on: a press slowed down is the same press
    to a material whose shape follows the pusher's path and not its speed (quasi-static, as a
    slow press of plasticine or a sponge is), and the model's steps are then ``substeps`` times
    as short."""
    from deformjax.tracks import Tracks

    K = int(substeps)
    if K != substeps or K < 1:
        raise ValueError(f"slowed: substeps must be a whole number >= 1, got {substeps!r}")
    if K == 1:
        return tracks
    T = tracks.num_frames
    lo = np.concatenate([np.repeat(np.arange(T - 1), K), [T - 1]])
    hi = np.minimum(lo + 1, T - 1)
    f = np.concatenate([np.tile(np.arange(K) / K, T - 1), [0.0]])

    def between(x, valid):  # x [T, N, D], valid [T, N] -> the slowed press's
        moves = (valid[lo] & valid[hi] & (f > 0)[:, None])[..., None]
        w = f[:, None, None]
        mixed = np.where(moves, (1 - w) * x[lo] + w * x[hi], x[lo])
        return mixed.astype(x.dtype), valid[lo]

    positions, node_mask = between(np.asarray(tracks.positions), np.asarray(tracks.node_mask))
    fingertips, fingertip_valid = between(
        np.asarray(tracks.fingertips), np.asarray(tracks.fingertip_valid)
    )
    extra = {k: v for k, v in tracks.extra.items() if not (np.ndim(v) and len(v) == T)}
    return Tracks(
        positions=positions,
        node_mask=node_mask,
        adjacency=np.asarray(tracks.adjacency)[lo],
        qe=np.asarray(tracks.qe)[lo],
        iterations=np.asarray(tracks.iterations)[lo],
        fingertips=fingertips,
        fingertip_valid=fingertip_valid,
        dt=tracks.dt,
        method=tracks.method,
        units=tracks.units,
        contact_radius=tracks.contact_radius,
        extra=extra,
    )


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
    as the test split, :func:`slowed` by ``preset.substeps`` (a rollout on it is cut back to the
    tracked frames by :func:`tracked_frames`). One contact radius for all (the largest of the
    files', in the tracks' pixels), since a dataset holds one; ``preset.history`` past velocities
    per node.
    ``ValueError`` where the dynamics cannot build it."""
    from deformjax import dynamics

    parts, names, split = training_parts(preset, named_train)
    parts.append(slowed(named_test[1], preset.substeps))
    names.append(named_test[0])
    split["test"] = [len(parts) - 1]
    radius = max(contact_nodes(tr)[2] for _, tr in [*named_train, named_test])
    graph_cfg = dynamics.GraphConfig(contact_radius=float(radius), history=preset.history)
    return dynamics.build_dataset(parts, graph_cfg, split=split, names=names)


def tracked_frames(positions, preset: RealPreset) -> np.ndarray:
    """A rollout of :func:`prediction_dataset`'s test press at its tracked frames: every
    ``preset.substeps``-th frame (:func:`slowed`)."""
    return np.asarray(positions)[:: preset.substeps]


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
            "substeps": preset.substeps,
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
                slowed,
            ),
        }
        if progress:
            print(f"[real] training and rolling out ({preset.model} model, seed {seed})")

        def build(out, train_cfg=train_cfg):
            pred = train_and_roll_out(ds, model_cfg, train_cfg, out, in_step)
            np.save(Path(out) / "predicted.npy", pred)
            return {}

        unit = runner.run(f"train_rollout/seed{seed}", settings, build, resumable=True)
        rollouts.append(tracked_frames(np.load(unit.file("predicted.npy")), preset))
    n = len(rollouts)
    what = f"{preset.model} model" + (f", mean of {n} seeds' rollouts" if n > 1 else "")
    if preset.substeps > 1:
        what += f", {preset.substeps} model steps per tracked frame"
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
        tracked_frames(kinematic_rollout(ds, step), preset),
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

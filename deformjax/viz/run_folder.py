"""A ``deformjax reproduce`` run folder as a :class:`~deformjax.viz.scene.Scene`.

The stage cache (:mod:`deformjax.pipeline.stages`) holds, per trajectory, the observation
(``stages/observe/OBJECT/SEED/<key>/observation.npz``: cloud, particles, fingertip poses; no
frames, perception streams them), the tracks of each GNG variant
(``stages/track/OBJECT/SEED/<variant>/<key>/tracks.npz``), and per object the dataset split, the
trained models (``stages/train/OBJECT/<model>/<key>/model``) and the rollout errors of the test
trajectories (``stages/rollout/OBJECT/<model>/<key>/rmse.npz``: RMSE only, no positions). Only
finished units (those with a ``manifest.json``) are read; when a stage was rebuilt with other
settings, the newest unit is shown.

* :func:`run_trajectories` -- the ``OBJECT/SEED`` of every observed trajectory.
* :func:`from_run` -- one trajectory (default: the first test trajectory, the one the rollout
  stage scores) with its tracks and its rollout RMSE per model and T.
* :func:`run_models` -- the trained model folders, and :func:`model_tracks` -- the tracks each
  learned from, for :func:`~deformjax.viz.scene.add_rollouts` (which re-runs the rollouts to get
  positions).

Models of one run may learn from different tracks (the preset's ``dynamics_method_by_model``):
each model's stored errors are tagged with, and its re-run rollouts use, the tracks of its own
dataset (the dataset unit its rollout unit read; the sources in its ``model/config.json``).
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from deformjax.tracks import load_tracks
from deformjax.viz.scene import Rollout, Scene, _cut_tracks, image_size_of


def _finished_units(root: Path, name: str) -> list[Path]:
    """Finished stage units under ``root/name`` (those with a manifest), newest first."""
    base = root / name
    if not base.is_dir():
        return []
    units = [d for d in base.iterdir() if d.is_dir() and (d / "manifest.json").exists()]
    return sorted(units, key=lambda d: (d / "manifest.json").stat().st_mtime, reverse=True)


def run_trajectories(run: str | os.PathLike) -> list[str]:
    """``OBJECT/SEED`` of every observed trajectory of a ``reproduce`` run folder."""
    root = Path(run) / "stages" / "observe"
    if not root.is_dir():
        return []
    return sorted(
        f"{o.name}/{s.name}"
        for o in root.iterdir()
        if o.is_dir()
        for s in o.iterdir()
        if _finished_units(root / o.name, s.name)
    )


def _track_of(source: str) -> str:
    """``OBJECT/SEED/VARIANT`` of a track stage file (``.../track/OBJECT/SEED/VARIANT/KEY/
    tracks.npz``, as a dataset's or a model's ``sources`` name it); empty for another file."""
    parts = Path(str(source)).parts
    k = len(parts) - 1 - parts[::-1].index("track") if "track" in parts else -1
    return "/".join(parts[k + 1 : k + 4]) if 0 <= k < len(parts) - 3 else ""


def _dataset_unit(root: Path, obj: str) -> Path | None:
    """The dataset unit of ``obj`` the viewer reads the split from. Every dataset of a run has
    the preset's split: the thesis' tracks' (``dataset/OBJECT``) is read, else another
    method's (``dataset/OBJECT/METHOD``, a run whose models all learn from other tracks)."""
    base = root / "dataset" / obj
    units = _finished_units(root / "dataset", obj)
    if not units and base.is_dir():
        units = [u for d in sorted(base.iterdir()) for u in _finished_units(base, d.name)]
    return units[0] if units else None


def _test_sources(unit: Path | None) -> list[str]:
    """``OBJECT/SEED/VARIANT`` of the test trajectories of the dataset ``unit``, in the order the
    rollout stage scores them (empty when there is no dataset)."""
    if unit is None:
        return []
    from deformjax.dynamics.data import load_dataset  # JAX: only where there is a dataset

    ds = load_dataset(unit / "dataset.npz")
    return [_track_of(ds.sources[i]) for i in ds.split.get("test", [])]


def _input_unit(root: Path, unit: Path, stage: str) -> Path | None:
    """The finished unit of ``stage`` (e.g. ``"dataset"``) that the stage ``unit`` read, as its
    manifest's ``inputs`` name it (``None`` when it names none)."""
    try:
        inputs = json.loads((unit / "manifest.json").read_text()).get("inputs") or []
    except (OSError, ValueError):
        return None
    for i in inputs:
        name, key = str(i.get("name", "")), str(i.get("key", ""))
        if name.split("/")[0] == stage and (root / name / key / "manifest.json").exists():
            return root / name / key
    return None


def _default_trajectory(found: list[str], test_sources) -> str:
    """The first test trajectory (the one the rollouts score), else the first observed;
    ``test_sources(obj)`` is :func:`_test_sources` of ``obj``'s dataset."""
    for obj in sorted({f.split("/")[0] for f in found}):
        for source in test_sources(obj):
            name = "/".join(source.split("/")[:2])
            if name in found:
                return name
    return found[0]


def from_run(
    run: str | os.PathLike, trajectory: str | None = None, frames: int | None = None
) -> Scene:
    """One trajectory (``OBJECT/SEED``, default the first test trajectory) of a ``reproduce``
    run folder; see the module docstring."""
    from deformjax.pipeline.stages import load_npz

    root = Path(run) / "stages"
    found = run_trajectories(run)
    if not found:
        raise ValueError(
            f"{run} holds no finished observe stage (stages/observe/OBJECT/SEED/): run "
            f"`deformjax reproduce --out {run}` first"
        )
    test_sources = functools.cache(_test_sources)  # one read per dataset unit
    name = trajectory or _default_trajectory(
        found, lambda obj: test_sources(_dataset_unit(root, obj))
    )
    if name not in found:
        raise ValueError(f"{run} has no trajectory {name!r}; it has {', '.join(found)}")
    obj, seed = name.split("/")
    obs = load_npz(_finished_units(root / "observe" / obj, seed)[0] / "observation.npz")
    T = obs["points"].shape[0] if frames is None else min(int(frames), obs["points"].shape[0])
    K = np.asarray(obs["intrinsics"], np.float64)
    scene = Scene(
        name=f"{Path(run).name}:{name}",
        num_frames=T,
        dt=float(obs["dt"]),
        intrinsics=K,
        depth_scale=float(obs["depth_scale"]),
        image_size=image_size_of(K),
        cloud=obs["points"][:T],
        cloud_mask=obs["points_mask"][:T],
        particles=obs["particles"][:T],
        fingertips=obs["fingertips"][:T],
        fingertip_valid=obs["fingertip_valid"][:T],
    )
    scene.notes.append(
        "a reproduce run stores no frames (perception streams them): the cloud, particles, "
        "fingertip poses, tracks and rollouts are shown"
    )
    track_root = root / "track" / obj / seed
    for variant in sorted(p.name for p in track_root.iterdir()) if track_root.is_dir() else []:
        units = _finished_units(track_root, variant)
        if units:
            scene.add_tracks(_cut_tracks(load_tracks(units[0] / "tracks.npz"), T), variant)
    _run_rollout_errors(root, name, scene, test_sources)
    return scene


def _run_rollout_errors(root: Path, name: str, scene: Scene, test_sources) -> None:
    """The rollout stage's RMSE curves of ``name`` when it is a test trajectory, per model and
    T (``rmse.npz``: ``rmse_m [len(T), n_test, frames]``), each tagged with the tracks of the
    dataset its rollout unit read (models may learn from different tracks); ``test_sources``
    is :func:`_test_sources`, cached."""
    from deformjax.pipeline.stages import load_npz

    obj = name.split("/")[0]
    model_root = root / "rollout" / obj
    for model in sorted(p.name for p in model_root.iterdir()) if model_root.is_dir() else []:
        units = _finished_units(model_root, model)
        if not units:
            continue
        dataset = _input_unit(root, units[0], "dataset") or _dataset_unit(root, obj)
        sources = test_sources(dataset)
        rows = [k for k, s in enumerate(sources) if s.startswith(name + "/")]
        if not rows:
            continue
        variant = sources[rows[0]].split("/")[2]
        d = load_npz(units[0] / "rmse.npz")
        for j, period in enumerate(d["periods"]):
            scene.rollouts.append(
                Rollout(
                    model,
                    int(period),
                    np.asarray(d["rmse_m"][j, rows[0]])[: scene.num_frames],
                    source=variant if variant in scene.tracks else None,
                )
            )


def run_models(run: str | os.PathLike, obj: str) -> dict[str, Path]:
    """``model name -> trained model folder`` of a run folder's train stage for ``obj``."""
    base = Path(run) / "stages" / "train" / obj
    out = {}
    for model in sorted(p.name for p in base.iterdir()) if base.is_dir() else []:
        units = _finished_units(base, model)
        if units and (units[0] / "model").is_dir():
            out[model] = units[0] / "model"
    return out


def model_tracks(scene: Scene, models: Mapping[str, str | os.PathLike]) -> dict[str, str]:
    """``model name -> key of scene.tracks`` each trained model (``name -> deformjax train
    folder``) of a run folder's scene is rolled out on: the tracks it learned from, as its
    ``config.json``'s ``sources`` name them (this trajectory's variant, else that of its first
    trajectory). A model whose sources are no track stage files is left out (the caller's
    default). Raises ``ValueError`` for a model that learned from tracks the scene lacks,
    rather than rolling it out on another method's tracks."""
    name = scene.name.split(":", 1)[-1]
    out = {}
    for model, folder in models.items():
        try:
            with open(Path(folder) / "config.json") as f:
                tracks = [_track_of(s) for s in json.load(f).get("sources") or []]
        except (OSError, ValueError):
            continue  # load_model names an unreadable model folder
        tracks = [t for t in tracks if t]
        if not tracks:
            continue
        own = next((t for t in tracks if t.startswith(name + "/")), tracks[0])
        variant = own.split("/")[2]
        if variant not in scene.tracks:
            raise ValueError(
                f"model {model} ({folder}) learned from the tracks {variant}, which "
                f"{scene.name} lacks (it has {', '.join(sorted(scene.tracks)) or 'none'}): run "
                f"`deformjax reproduce` on the folder again to make them, or pick another "
                f"--trajectory"
            )
        out[model] = variant
    return out

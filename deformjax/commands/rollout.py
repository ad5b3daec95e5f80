"""Roll a trained model out over trajectories and score it (thesis Section 4.4.1, Eq. 4.2).

A fresh observed graph is fed every T frames (T=1: single-step; T=800: free-running); in between,
positions follow x(t+1) = x(t) + dt v(t+1) from the predicted velocities, fingertips follow their
observed poses and contact edges are recomputed from the predicted positions. Reports the position
RMSE per frame against the observed graphs and the first frame where it exceeds 1 mm, beside
"nothing moves" (v = 0: every node held at its last observation; ``rmse_mean_v0_*``,
``horizon_frames_v0``) and the skill 1 - RMSE / RMSE(v = 0) over the frames where a fingertip
touches the object or moves and over the rest (``skill_contact``, ``skill_rest``), by default on
the dataset's test trajectories (never seen in training or model selection), as JSON and a PNG
(an earlier rollout.json in the output folder is replaced only with `--force`). Errors are in the
tracks' units: each JSON record has ``units`` ("m" or "px") and its lengths say it in their keys
(``rmse_mean_m``, ``rmse_m`` for metre tracks; ``rmse_mean_px``, ``rmse_px`` and a 1 px horizon
for pixel tracks). Tracks in another unit or dimension than the model's training data are refused.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

from deformjax.commands._safety import (
    UsageError,
    add_force_argument,
    add_video_argument,
    check_outputs,
    check_video_output,
    int_at_least,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", help="output folder of `deformjax train`")
    parser.add_argument("--dataset", help="dataset file; rolls out its --split trajectories")
    parser.add_argument(
        "--split",
        default="test",
        choices=("train", "val", "test"),
        help="the --dataset split rolled out (default: test, never seen in training or model "
        "selection)",
    )
    parser.add_argument(
        "--tracks", nargs="*", default=[], help="track files to roll out instead of a dataset split"
    )
    parser.add_argument(
        "-T",
        "--period",
        type=int_at_least(1, "frames"),
        nargs="+",
        default=[1, 800],
        help="frames between fresh observations (several allowed)",
    )
    parser.add_argument(
        "--which", choices=("best", "last"), default="best", help="checkpoint to use"
    )
    parser.add_argument(
        "--rest-calibration",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="subtract from every predicted velocity the model's velocity on frame 0's object at "
        "rest (relational models; default: as the model was trained, `train --rest-calibration`)",
    )
    parser.add_argument(
        "-o",
        "--output",
        default=None,
        help="folder for rollout.json and rollout.png (default MODEL/rollout)",
    )
    add_force_argument(parser)
    add_video_argument(parser)


def _same_source(a: str, b: str) -> bool:
    return a == b or os.path.abspath(a) == os.path.abspath(b)


def seen_in_training(meta: dict, items, splits=("train", "val")) -> list[str]:
    """The names of the ``(name, trajectory)`` pairs in ``items`` that were trajectories of the
    model's training or validation split (from the run's config: the dataset sources and split it
    was trained on), by file name or, for runs that record them, by content (a renamed copy of a
    training trajectory is found too; :func:`deformjax.dynamics.data.trajectory_digest`)."""
    from deformjax.dynamics import graph as G
    from deformjax.dynamics.data import trajectory_digest

    sources, split = meta.get("sources") or [], meta.get("split") or {}
    digests = meta.get("trajectory_digests") or []
    ids = [i for k in splits for i in split.get(k, []) if i < len(sources)]
    seen_names = [str(sources[i]) for i in ids]
    seen_digests = {digests[i] for i in ids if i < len(digests)}
    out = []
    for name, traj in items:
        if any(_same_source(str(name), s) for s in seen_names):
            out.append(name)
        elif seen_digests:
            cfg = G.GraphConfig.from_dict(meta["graph_cfg"]) if "graph_cfg" in meta else None
            graph = (
                traj
                if isinstance(traj, G.Trajectory)
                else G.trajectory_from_tracks(traj, cfg or G.GraphConfig())
            )
            if trajectory_digest(graph) in seen_digests:
                out.append(name)
    return out


def _shape(tr) -> tuple[int, str | None, int, int]:
    """``(D, units, M object slots, C contact nodes)`` of a track file or a dataset's
    trajectory."""
    if hasattr(tr, "layout"):
        lay = tr.layout
        return lay.dim, lay.units, lay.num_object, lay.num_contact
    return tr.positions.shape[-1], tr.units, tr.positions.shape[1], tr.fingertips.shape[1]


def check_data_fits(model, items, model_dir: str, what: str | None = None) -> list[str]:
    """Refuse (``UsageError``) trajectories of another kind than the model's training data:
    another point dimension D (the node features are 2D + HD + 2, the predicted velocities
    D-dimensional: Section 4.1's layout) or another unit; the message names the data, the
    model and what differs. ``what`` names the data (``--dataset FILE``; else each track file).

    Other counts of object slots or contact nodes are no mistake (a graph network applies its
    edge and node functions to any number of nodes): returned as notes, one line each."""
    from deformjax.dynamics.layout import GraphLayout

    own = model.meta.get("layout")
    if own is not None:
        own = GraphLayout.from_dict(own)
        trained = (own.dim, own.units, own.num_object, own.num_contact)
    else:  # runs from before the key: the model's own output width, metres by default
        trained = (model.model_cfg.out_features, model.meta.get("units", "m"), None, None)
    notes = []
    for name, tr in items:
        dim, units, m, c = _shape(tr)
        data = what or str(name)
        if dim != trained[0] or (units is not None and units != trained[1]):
            h = model.graph_cfg.history
            raise UsageError(
                f"{data} does not fit the model in {model_dir}: its positions are {dim}-D in "
                f"{units!r}, the model's training data's {trained[0]}-D in {trained[1]!r} "
                f"({dim}-D graphs have {2 * dim + h * dim + 2} node features and {dim}-D "
                f"velocities; the model takes {model.model_cfg.node_features} and predicts "
                f"{model.model_cfg.out_features}-D ones). Roll out data of the kind the model "
                "was trained on, or train a model on this data"
            )
        said = any(n.startswith(f"{data} ") for n in notes)  # a dataset's: once
        if trained[2] is not None and (m, c) != trained[2:] and not said:
            notes.append(
                f"{data} has {m} object slots and {c} contact node(s) where the model's training "
                f"data has {trained[2]} and {trained[3]}; a graph network takes any number of "
                "nodes"
            )
    return notes


def _say_fit(model, items, model_dir: str, what: str | None = None) -> None:
    for line in check_data_fits(model, items, model_dir, what):
        print(f"rollout: note: {line}", file=sys.stderr)


def nothing_moves(result, tracks, graph_cfg) -> dict:
    """The baseline beside a rollout's scores: "nothing moves" (v = 0, every node held at its
    last observation, :func:`deformjax.dynamics.scoring.rmse_v0`), its mean RMSE and horizon in
    the tracks' units, and the rollout's skill 1 - RMSE / RMSE(v = 0) over the contact and the
    rest frames (:func:`deformjax.dynamics.scoring.score_rollouts`; None where a phase has no
    frame)."""
    import numpy as np

    from deformjax.dynamics import graph as G
    from deformjax.dynamics import scoring
    from deformjax.dynamics.rollouts import horizon

    traj = (
        tracks if isinstance(tracks, G.Trajectory) else G.trajectory_from_tracks(tracks, graph_cfg)
    )
    v0 = scoring.rmse_v0(traj, result.period)
    phases = scoring.score_rollouts([result], [traj], result.period, graph_cfg)
    u = result.units
    return {
        f"rmse_mean_v0_{u}": float(np.mean(v0[1:])) if len(v0) > 1 else 0.0,
        "horizon_frames_v0": horizon(v0, result.threshold_m),
        "skill_contact": phases["contact"]["skill"],
        "skill_rest": phases["rest"]["skill"],
    }


def _score_line(r: dict, u: str) -> str:
    """One rollout's scores beside "nothing moves"'s, as the command prints them."""
    if u == "m":
        err = f"mean RMSE {r['rmse_mean_m'] * 1e3:.3f} mm (nothing moves: "
        err += f"{r['rmse_mean_v0_m'] * 1e3:.3f} mm), 1 mm horizon"
    else:
        err = f"mean RMSE {r[f'rmse_mean_{u}']:.3f} {u} (nothing moves: "
        err += f"{r[f'rmse_mean_v0_{u}']:.3f} {u}), {r[f'threshold_{u}']:g} {u} horizon"
    skills = ", ".join(
        f"{phase} skill {r[f'skill_{phase}']:.3f}"
        for phase in ("contact", "rest")
        if r[f"skill_{phase}"] is not None
    )
    blown = (
        f", diverged (non-finite) from frame {r['diverged_frame']}"
        if r["diverged_frame"] is not None
        else ""
    )
    frames = lambda h: "none exceeded" if h is None else h  # noqa: E731
    line = f"{r['trajectory']} T={r['period']}: {err} {frames(r['horizon_frames'])} (nothing "
    line += f"moves: {frames(r['horizon_frames_v0'])})"
    return line + f"{', ' + skills if skills else ''}{blown}"


def main(args: argparse.Namespace) -> int:
    import numpy as np

    from deformjax.dynamics import load_dataset, load_model, rollout
    from deformjax.tracks import load_tracks

    try:
        if args.tracks and args.dataset:
            raise UsageError("give --dataset or --tracks, not both")
        if not args.tracks and not args.dataset:
            raise UsageError("give --dataset or --tracks")
        real = [os.path.realpath(p) for p in args.tracks]
        twice = sorted({p for p, r in zip(args.tracks, real) if real.count(r) > 1})
        if twice:
            raise UsageError(
                f"--tracks names {', '.join(twice)} more than once; the scores would count the "
                "same trajectory twice: give each track file once"
            )
        ds = load_dataset(args.dataset) if args.dataset else None
        if ds is not None and not ds.split[args.split]:
            sizes = {k: len(v) for k, v in ds.split.items()}
            raise ValueError(
                f"the {args.split} split of {args.dataset} is empty (split sizes {sizes}): "
                f"nothing to roll out; give another --split, or --tracks"
            )
        model = load_model(args.model, which=args.which)
        if args.rest_calibration and model.model_cfg.kind != "relational":
            raise UsageError(
                f"--rest-calibration: {args.model} holds a {model.model_cfg.kind} model; the rest "
                "calibration is the relational model's (drop the flag)"
            )
        if args.rest_calibration is not None:
            cfg = dataclasses.replace(model.model_cfg, rest_calibration=args.rest_calibration)
            model = dataclasses.replace(model, model_cfg=cfg)
        if args.tracks:
            items = [(p, load_tracks(p)) for p in args.tracks]
            _say_fit(model, items, args.model)
            for name in seen_in_training(model.meta, items):
                print(
                    f"rollout: note: {name} was a training/validation trajectory of this model",
                    file=sys.stderr,
                )
        else:
            items = [(ds.sources[i], ds.trajectories[i]) for i in ds.split[args.split]]
            _say_fit(model, items, args.model, f"--dataset {args.dataset}")
            ours, theirs = model.graph_cfg.to_dict(), ds.graph_cfg.to_dict()
            differ = [k for k in ours if k in theirs and ours[k] != theirs[k]]
            if differ:
                print(
                    "rollout: note: the graphs are built with the model's settings, not the "
                    "dataset's: "
                    + ", ".join(f"{k} {ours[k]} (dataset {theirs[k]})" for k in differ),
                    file=sys.stderr,
                )
            if args.split != "train":
                # a dataset rebuilt with another seed or other files has another split: its "test"
                # trajectories may be ones the model was trained or selected on
                seen = seen_in_training(
                    model.meta,
                    items,
                    ("train",) if args.split == "val" else ("train", "val"),
                )
                if seen:
                    names = ", ".join(map(str, seen[:3])) + (", ..." if len(seen) > 3 else "")
                    raise ValueError(
                        f"{len(seen)} of the dataset's {args.split} trajectories were used to "
                        f"train or select this model ({names}): roll out the split of the "
                        f"dataset the model was trained on"
                    )
        trained_dt = model.meta.get("dt_s")
        trained_units = model.meta.get("units", "m")  # runs from before the key: metres
        for name, tr in items:
            units = tr.units if hasattr(tr, "units") else tr.layout.units
            if units is None:
                raise ValueError(
                    f"{name}: its {tr.dim}-D positions are in no stated unit; give the track "
                    f"file its 'units' ('px' or 'm')"
                )
            if units != trained_units:
                raise ValueError(
                    f"{name}: its positions are in {units!r} but the model was trained on tracks "
                    f"in {trained_units!r}; roll out tracks of the training data's unit"
                )
            dt = float(tr.dt if hasattr(tr, "dt") else tr.dt_s)
            if trained_dt is not None and abs(dt - float(trained_dt)) > 1e-6 * max(
                1.0, float(trained_dt)
            ):
                raise ValueError(
                    f"{name}: frame period {dt} s differs from the {trained_dt} s the model was "
                    f"trained on; resample the trajectory to the training rate"
                )
        # checked after the cheap checks above and before the rollouts
        out = args.output or os.path.join(args.model, "rollout")
        if os.path.exists(out) and not os.path.isdir(out):
            raise UsageError(f"-o {out!r} is an existing file; -o names a folder")
        outputs = [os.path.join(out, "rollout.json"), os.path.join(out, "rollout.png")]
        check_outputs(outputs, [*args.tracks, args.dataset], force=args.force, flag="-o")
        check_video_output(args.video, [*args.tracks, args.dataset, *outputs], args.force)
        results, shown = [], {}  # shown: the first trajectory's rollouts, for --video
        for name, tr in items:
            for T in args.period:
                r = rollout(
                    model.model_cfg,
                    model.params,
                    model.normalisation,
                    tr,
                    T=T,
                    graph_cfg=model.graph_cfg,
                )
                results.append(
                    {
                        "trajectory": name,
                        "rest_calibration": model.model_cfg.rest_calibration,
                        **r.summary(),
                        **nothing_moves(r, tr, model.graph_cfg),
                        f"rmse_{r.units}": r.rmse.tolist(),
                    }
                )
                if args.video and name == items[0][0]:
                    shown[f"T={T}"] = r
    except UsageError as err:
        print(f"rollout: {err}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError) as err:
        print(f"rollout: {err}", file=sys.stderr)
        return 1
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "rollout.json"), "w") as f:
        json.dump(results, f)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    u = results[0]["units"]
    for r in results:
        ax.semilogy(
            np.maximum(r[f"rmse_{u}"], 1e-9),
            label=f"{os.path.basename(str(r['trajectory']))} T={r['period']}",
        )
    threshold = results[0][f"threshold_{u}"]
    ax.axhline(threshold, color="k", ls="--", lw=0.8, label="1 mm" if u == "m" else f"1 {u}")
    ax.set_xlabel("frame")
    ax.set_ylabel(f"position RMSE ({u})")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "rollout.png"), dpi=110)
    plt.close(fig)
    for r in results:
        print(_score_line(r, u))
    print(f"wrote {os.path.join(out, 'rollout.json')} and {os.path.join(out, 'rollout.png')}")
    if args.video:
        from deformjax.viz.scene import image_size_of
        from deformjax.viz.video import write_rollout_video

        name, tr = items[0]
        K = getattr(tr, "extra", {}).get("intrinsics")
        first = next(iter(shown.values()))
        write_rollout_video(
            args.video,
            first.observed,
            {label: r.positions for label, r in shown.items()},
            float(tr.dt if hasattr(tr, "dt") else tr.dt_s),
            rmse_m={label: r.rmse_m for label, r in shown.items()},
            node_mask=tr.node_mask,
            intrinsics=K,
            image_size=None if K is None else image_size_of(K),
        )
        print(f"wrote {args.video} ({os.path.basename(str(name))}, one panel per T)")
    return 0

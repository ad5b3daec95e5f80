"""Graph datasets built from tracked trajectories (thesis Section 4.3-4.4).

How the file is organised:

* :func:`split_trajectories` -- the seeded split by trajectory, 80/10/10 (16/2/2 for 20 files).
* :class:`Dataset`, :func:`build_dataset` -- every frame t < T-1 of every trajectory becomes one
  sample: the raw graph of frame t (:func:`deformjax.dynamics.graph.observed_graph`), its label (the
  object nodes' velocity at t+1) and the label mask. Graphs are padded to one node count N and
  one edge count E for the whole dataset (edges compacted: object edges and the contact edges
  present in that frame, then padding), so any batch is a reshape plus node offsets
  (:func:`batch`). The min-max normalisation is fitted on the training split here and travels
  with the dataset and later the model. Each trajectory's per-frame arrays are kept too, so
  rollouts on the test split need nothing else. All trajectories share one point dimension D,
  one unit (m or px), one number of contact nodes and one contact radius: inputs that differ are
  refused, naming the files (:func:`check_compatible`), never mixed. Pixel tracks also share one
  pixel size: files that record the width of the frames they were tracked on
  (:func:`tracked_image_size`) and differ in it are refused, before their contact radii (which
  differ with the pixel size) are compared.
* :func:`save_dataset` / :func:`load_dataset` -- one ``.npz`` (the static layout in its JSON
  metadata; files written before the layout existed are read as the thesis' 3-D, 3-fingertip
  layout they hold).
* :func:`demo_tracks` -- a small analytic stand-in for tracked data (tests, demos, benchmarks):
  a graph of surface nodes on a box, indented smoothly by three fingertips that press in and
  release.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import zipfile
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from deformjax.dynamics import graph as G
from deformjax.dynamics.layout import GraphLayout
from deformjax.dynamics.trajectory import resolved_radius
from deformjax.npzfile import save_npz_atomic
from deformjax.tracks import IMAGE_HEIGHT_KEY, IMAGE_WIDTH_KEY, Tracks, load_tracks

SPLITS = ("train", "val", "test")


def split_trajectories(n: int, seed: int = 0, fractions=(0.8, 0.1, 0.1)) -> dict[str, list[int]]:
    """Seeded split of trajectory indices ``0..n-1`` into train/val/test.

    Validation and test get ``round(fraction * n)`` trajectories each, at least 1 when n >= 3
    (20 trajectories -> 16/2/2, as in Section 4.4); the rest train. Same seed, same split.
    """
    if n < 1:
        raise ValueError("split_trajectories: need at least one trajectory")
    order = np.random.default_rng(seed).permutation(n).tolist()
    n_val = max(1, int(round(fractions[1] * n))) if n >= 3 else 0
    n_test = max(1, int(round(fractions[2] * n))) if n >= 3 else 0
    n_train = n - n_val - n_test
    return {
        "train": sorted(order[:n_train]),
        "val": sorted(order[n_train : n_train + n_val]),
        "test": sorted(order[n_train + n_val :]),
    }


@dataclasses.dataclass
class Dataset:
    """Padded graph samples of several trajectories.

    nodes [S, N, F] raw features (the tracks' units); targets [S, N, D] next-frame velocity
    (units/s);
    target_mask [S, N]; node_mask [S, N]; senders, receivers, edge_mask [S, E];
    trajectory [S], frame [S] (which trajectory/frame a sample is); split: name -> trajectory ids;
    normalisation fitted on the training split; trajectories: the per-frame arrays of each
    trajectory (:class:`deformjax.dynamics.graph.Trajectory`, object slots padded to a common M);
    sources: names of the trajectories (file paths where known); graph_cfg (its contact radius
    resolved); dt_s. Its ``layout`` and ``units`` are those of its trajectories.
    """

    nodes: np.ndarray
    targets: np.ndarray
    target_mask: np.ndarray
    node_mask: np.ndarray
    senders: np.ndarray
    receivers: np.ndarray
    edge_mask: np.ndarray
    trajectory: np.ndarray
    frame: np.ndarray
    split: dict[str, list[int]]
    normalisation: G.Normalisation
    trajectories: list[G.Trajectory]
    sources: list[str]
    graph_cfg: G.GraphConfig
    dt_s: float

    @property
    def num_samples(self) -> int:
        return self.nodes.shape[0]

    @property
    def layout(self) -> GraphLayout:
        """The static layout every graph of the dataset shares (M, C, D, history, radius)."""
        return self.trajectories[0].layout

    @property
    def units(self) -> str:
        """``"m"`` or ``"px"``: the unit of positions (velocities: per second)."""
        return self.layout.units

    def indices(self, split: str) -> np.ndarray:
        """Sample indices of one split, in trajectory/frame order."""
        if split not in self.split:
            raise ValueError(f"unknown split {split!r}; the dataset has {sorted(self.split)}")
        return np.flatnonzero(np.isin(self.trajectory, self.split[split]))

    def graphs(self, idx) -> tuple[G.Graph, np.ndarray, np.ndarray]:
        """Stacked raw graphs [len(idx), ...], targets and target masks of samples ``idx``."""
        idx = np.asarray(idx)
        g = G.Graph(
            self.nodes[idx],
            self.senders[idx],
            self.receivers[idx],
            self.node_mask[idx],
            self.edge_mask[idx],
        )
        return g, self.targets[idx], self.target_mask[idx]


@jax.jit
def _samples(traj: G.Trajectory):
    """All samples (frames 0..T-2) of one trajectory as stacked raw graphs (one jitted vmap; the
    trajectory's layout is static)."""

    def one(t):
        g = G.observed_graph(traj, t)
        y, m = G.labels_at(traj, t)
        return g, y, m

    return jax.vmap(one)(jnp.arange(traj.positions.shape[0] - 1))


def _sample_trajectory(traj: G.Trajectory):
    return jax.tree.map(np.asarray, _samples(traj))


def _compact_edges(senders, receivers, mask, capacity: int):
    """Move each sample's present edges to the front, padded to ``capacity``."""
    order = np.argsort(~mask, axis=1, kind="stable")[:, :capacity]
    take = lambda a: np.take_along_axis(a, order, axis=1)
    return take(senders), take(receivers), take(mask)


def used_slots(tracks_list: Sequence[Tracks], multiple: int = 8) -> int:
    """The object slots the trajectories need: one past the highest slot present in any frame,
    rounded up to ``multiple`` (so datasets of similar trackers share compiled shapes)."""
    highest = max(
        (
            int(np.flatnonzero(np.asarray(t.node_mask).any(axis=0)).max(initial=-1))
            for t in tracks_list
        ),
        default=-1,
    )
    return max(multiple, -(-(highest + 1) // multiple) * multiple)


def _first_slots(t: Tracks, M: int) -> Tracks:
    """``t`` with its object slots cut to the first M (the rest must be unused)."""
    if t.positions.shape[1] <= M:
        return t
    assert not np.asarray(t.node_mask)[:, M:].any(), "only unused slots may be cut"
    return dataclasses.replace(
        t,
        positions=t.positions[:, :M],
        node_mask=t.node_mask[:, :M],
        adjacency=t.adjacency[:, :M, :M],
    )


def _checked_split(split: dict, n: int) -> dict[str, list[int]]:
    """A given split: train/val/test (val and test may be empty) of distinct trajectory ids in
    0..n-1."""
    extra = set(split) - {"train", "val", "test"}
    if extra or "train" not in split:
        raise ValueError(
            f"build_dataset: split needs the keys 'train' (and 'val', 'test'), got {sorted(split)}"
        )
    out = {k: [int(i) for i in split.get(k, [])] for k in ("train", "val", "test")}
    ids = [i for v in out.values() for i in v]
    bad = sorted({i for i in ids if not 0 <= i < n})
    if bad:
        raise ValueError(
            f"build_dataset: split names trajectories {bad}, but there are {n} (ids 0..{n - 1})"
        )
    if len(set(ids)) != len(ids):
        twice = sorted({i for i in ids if ids.count(i) > 1})
        raise ValueError(
            f"build_dataset: trajectories {twice} are in more than one split (or twice in one); "
            f"train, val and test must not share a trajectory"
        )
    return out


def trajectory_digest(traj: G.Trajectory) -> str:
    """SHA-256 of a trajectory's content: the present nodes' positions frame by frame (object
    nodes in slot order, then the fingertips) and their count per frame. Two trajectories with
    one digest are the same, whatever their names; padding or trimming unused slots
    (``trim_slots``, ``num_object``) leaves it unchanged."""
    mask = np.asarray(traj.node_mask, bool)
    h = hashlib.sha256()
    h.update(mask.sum(axis=1).astype(np.int64).tobytes())
    h.update(np.ascontiguousarray(np.asarray(traj.positions, np.float32)[mask]).tobytes())
    return h.hexdigest()


def _refuse_duplicates(trajs: Sequence[G.Trajectory], sources: Sequence[str]) -> None:
    first: dict[str, str] = {}
    for traj, src in zip(trajs, sources, strict=True):
        digest = trajectory_digest(traj)
        if digest in first:
            raise ValueError(
                f"build_dataset: {src} holds the same trajectory as {first[digest]} (the same "
                f"node positions in every frame); a trajectory twice could be in training and "
                f"test at once: give each trajectory once"
            )
        first[digest] = src


RESIZE_HINT = (
    "python experiments/transform_recording.py SRC DST --size W,H resizes a recording folder, "
    "its labels and finger track with it; give track-video --roi, --qe-max and --pusher-radius "
    "in the resized pixels"
)
"""How to track recordings at one width: ``track-video`` tracks the frames at the size they
are read, so the frames themselves are resized first (as the real preset does)."""


def tracked_image_size(t: Tracks) -> tuple[int, int | None] | None:
    """``(width, height)`` px of the frames a 2-D track was tracked on, from its ``extra``
    (:data:`IMAGE_WIDTH_KEY`, :data:`IMAGE_HEIGHT_KEY`; the height ``None`` where only the width
    is recorded), or ``None`` where the track does not record it (track files of other
    writers, tracks in metres)."""
    if t.units != "px" or IMAGE_WIDTH_KEY not in t.extra:
        return None
    height = t.extra.get(IMAGE_HEIGHT_KEY)
    return int(t.extra[IMAGE_WIDTH_KEY]), None if height is None else int(height)


def size_label(name: str, size: tuple[int, int | None]) -> str:
    """``"NAME WxH px"`` (``"NAME W px wide"`` without a height) of a
    :func:`tracked_image_size`, as the messages that refuse mixed widths name each track."""
    w, h = size
    return f"{name} {w}x{h} px" if h is not None else f"{name} {w} px wide"


def _refuse_mixed_widths(tracks_list: Sequence[Tracks], sources: Sequence[str]) -> None:
    """Pixel tracks tracked on frames of different widths: a ``ValueError`` naming each file and
    its frame size. The width stands for the pixel's size, as it does for the real preset (one
    tracked width per dataset): a recording resized to half its width has pixels twice as large,
    so its positions, velocities and contact radius are on another scale, and a model trained on
    both would learn two scales as one. Tracks that do not record their size are not compared
    (their size cannot be known)."""
    sizes = {}
    for t, src in zip(tracks_list, sources, strict=True):
        size = tracked_image_size(t)
        if size is not None:
            sizes.setdefault(size[0], []).append((src, size))
    if len(sizes) < 2:
        return
    listed = "; ".join(", ".join(size_label(*item) for item in items) for items in sizes.values())
    raise ValueError(
        f"build_dataset: the pixel track files were tracked on frames of different widths "
        f"({listed}): their pixels are not one size, so their positions, velocities and contact "
        f"radii are on different scales. Track every recording at one width ({RESIZE_HINT}), "
        f"or build one dataset per width; where the pixels are one size all the same (a cropped "
        f"recording), pass allow_mixed_widths=True (build-dataset --allow-mixed-widths)"
    )


def check_compatible(
    tracks_list: Sequence[Tracks],
    sources: Sequence[str],
    graph_cfg: G.GraphConfig,
    *,
    allow_mixed_widths: bool = False,
) -> float:
    """Refuse trajectories that cannot share one graph layout, naming the files and what differs:
    an unknown unit, another point dimension D, unit (m / px), number of contact nodes, tracked
    image width (pixel tracks that record it, :func:`tracked_image_size`; unless
    ``allow_mixed_widths``) or contact radius. Returns the common contact radius
    (:func:`trajectory.resolved_radius`)."""
    for t, src in zip(tracks_list, sources, strict=True):
        if t.units is None:
            raise ValueError(
                f"build_dataset: {src} has {t.dim}-D positions in no stated unit (pixels or "
                f"metres cannot be guessed); give the track its units ('px' or 'm': the track "
                f"file's 'units' key, deformjax.tracks.Tracks(units=...))"
            )

    def refuse_mixed(what: str, value_of) -> None:
        values = {}
        for t, src in zip(tracks_list, sources, strict=True):
            values.setdefault(value_of(t), []).append(src)
        if len(values) > 1:
            parts = "; ".join(
                f"{v!r}: {', '.join(map(str, names[:3]))}{', ...' if len(names) > 3 else ''}"
                for v, names in values.items()
            )
            raise ValueError(
                f"build_dataset: the track files differ in {what} ({parts}); a dataset holds "
                f"one kind of track: build one dataset per kind"
            )

    refuse_mixed("point dimension D", lambda t: t.dim)
    refuse_mixed("units", lambda t: t.units)
    refuse_mixed("number of contact nodes", lambda t: t.num_contact)
    if not allow_mixed_widths:  # before the radii: theirs differ with the pixel's size
        _refuse_mixed_widths(tracks_list, sources)
    radii = [resolved_radius(t, graph_cfg, src) for t, src in zip(tracks_list, sources)]
    refuse_mixed(
        f"contact radius (in {tracks_list[0].units}; set one for all with "
        "GraphConfig(contact_radius=...), build-dataset --contact-radius)",
        lambda t: resolved_radius(t, graph_cfg),
    )
    return radii[0]


def build_dataset(
    tracks_list: Sequence[Tracks | str | os.PathLike],
    graph_cfg: G.GraphConfig = G.GraphConfig(),
    *,
    seed: int = 0,
    names: Sequence[str] | None = None,
    split: dict[str, list[int]] | None = None,
    edge_capacity: int | None = None,
    trim_slots: bool = True,
    allow_mixed_widths: bool = False,
) -> Dataset:
    """Build the padded graph dataset of Section 4.3 from tracked trajectories.

    tracks_list: ``Tracks`` objects or paths of track files (``deformjax track`` or
      ``track-video`` output): one point dimension, unit, contact count and radius for all
      (:func:`check_compatible`). ``graph_cfg.contact_radius`` (in the tracks' units) overrides
      the files' own.
    seed: seeds the 80/10/10 split by trajectory (:func:`split_trajectories`); ``split`` overrides
      it.
    edge_capacity: fixed edge count per graph (default: the most any frame needs).
    trim_slots: drop the tracker's object slots that no frame of any trajectory uses (keeping the
      used ones, rounded up to a multiple of 8; see :func:`used_slots`). A tracker with capacity
      M=128 that settles at 34 nodes would otherwise give graphs of 131 nodes of which 94 are
      padding, and the node MLPs cost as much as the edges. Speed only: padded slots are masked
      everywhere, so the model's predictions are unchanged.
    allow_mixed_widths: build from pixel tracks tracked on frames of different widths (their
      pixels one size all the same, e.g. a cropped recording); refused by default
      (:func:`check_compatible`).
    Raises ``ValueError`` naming the trajectory and frame for non-finite input, and naming both
    for a trajectory given twice (same content, :func:`trajectory_digest`, whatever the names).
    """
    if len(tracks_list) == 0:
        raise ValueError("build_dataset: tracks_list is empty; pass at least one track file")
    loaded, sources = [], []
    for i, item in enumerate(tracks_list):
        if isinstance(item, Tracks):
            loaded.append(item)
            sources.append(names[i] if names is not None else f"trajectory_{i}")
        else:
            loaded.append(load_tracks(item))
            sources.append(os.fspath(item))
    radius = check_compatible(loaded, sources, graph_cfg, allow_mixed_widths=allow_mixed_widths)
    graph_cfg = dataclasses.replace(graph_cfg, contact_radius=radius)
    dts = {round(t.dt, 9) for t in loaded}
    if len(dts) != 1:
        raise ValueError(
            f"build_dataset: the trajectories have different frame periods {sorted(dts)} s; "
            f"resample them to one rate first"
        )
    M = max(t.positions.shape[1] for t in loaded)
    if trim_slots:
        M = min(M, used_slots(loaded))
        loaded = [_first_slots(t, M) for t in loaded]
    cap_obj = max(
        G.object_edge_capacity(
            np.asarray(t.adjacency)
            & np.asarray(t.node_mask)[:, :, None]
            & np.asarray(t.node_mask)[:, None, :]
        )
        for t in loaded
    )
    trajs = [
        G.trajectory_from_tracks(
            t, graph_cfg, num_object=M, object_edge_capacity_=cap_obj, name=src
        )
        for t, src in zip(loaded, sources)
    ]
    parts = [_sample_trajectory(tr) for tr in trajs]
    for (g, _, _), src in zip(parts, sources):
        bad = ~np.isfinite(g.nodes).all(axis=2) & g.node_mask
        if bad.any():
            t, n = np.argwhere(bad)[0]
            raise ValueError(f"{src}: frame {t} gives non-finite features at node {n}")
    _refuse_duplicates(trajs, sources)
    needed = max(int(g.edge_mask.sum(axis=1).max(initial=0)) for g, _, _ in parts)
    cap = needed if edge_capacity is None else int(edge_capacity)
    if cap < needed:
        raise ValueError(f"edge_capacity={cap} is below the {needed} edges some frame needs")
    cap = max(cap, 1)
    nodes, targets, tmask, nmask, snd, rcv, emask, traj_id, frame = ([] for _ in range(9))
    for i, (g, y, m) in enumerate(parts):
        s, r, e = _compact_edges(g.senders, g.receivers, g.edge_mask, cap)
        if s.shape[1] < cap:  # fewer candidates than capacity: pad
            pad = cap - s.shape[1]
            s, r = np.pad(s, ((0, 0), (0, pad))), np.pad(r, ((0, 0), (0, pad)))
            e = np.pad(e, ((0, 0), (0, pad)))
        nodes.append(g.nodes)
        targets.append(y)
        tmask.append(m)
        nmask.append(g.node_mask)
        snd.append(s)
        rcv.append(r)
        emask.append(e)
        traj_id.append(np.full(len(y), i, np.int32))
        frame.append(np.arange(len(y), dtype=np.int32))
    cat = lambda xs: np.concatenate(xs, axis=0)
    split = (
        split_trajectories(len(trajs), seed) if split is None else _checked_split(split, len(trajs))
    )
    ds = Dataset(
        cat(nodes).astype(np.float32),
        cat(targets).astype(np.float32),
        cat(tmask),
        cat(nmask),
        cat(snd).astype(np.int32),
        cat(rcv).astype(np.int32),
        cat(emask),
        cat(traj_id),
        cat(frame),
        split,
        None,
        trajs,
        sources,
        graph_cfg,
        float(loaded[0].dt),
    )
    tr = ds.indices("train")
    if len(tr) == 0:
        raise ValueError("build_dataset: the training split is empty")
    ds.normalisation = G.fit_normalisation(
        ds.nodes[tr], ds.node_mask[tr], ds.targets[tr], ds.target_mask[tr]
    )
    return ds


_ARRAYS = (
    "nodes",
    "targets",
    "target_mask",
    "node_mask",
    "senders",
    "receivers",
    "edge_mask",
    "trajectory",
    "frame",
)


def save_dataset(path: str | os.PathLike, ds: Dataset) -> None:
    """Write ``ds`` to one ``.npz`` (atomically)."""
    path = os.fspath(path)
    arrays = {k: getattr(ds, k) for k in _ARRAYS}
    meta = {
        "split": ds.split,
        "normalisation": ds.normalisation.to_dict(),
        "sources": ds.sources,
        "graph_cfg": ds.graph_cfg.to_dict(),
        "dt_s": ds.dt_s,
        "num_trajectories": len(ds.trajectories),
        "units": ds.units,
        "layout": ds.layout.to_dict(),
        "format": 2,
    }
    arrays["meta_json"] = np.array(json.dumps(meta))
    for i, tr in enumerate(ds.trajectories):
        for k, v in tr.arrays().items():
            arrays[f"traj{i}__{k}"] = np.asarray(v)
    save_npz_atomic(path, **arrays)


def load_dataset(path: str | os.PathLike) -> Dataset:
    """Read a dataset written by :func:`save_dataset`; a bad file raises ``ValueError`` naming
    it."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(
            f"dataset file {path!r} does not exist; build it with `deformjax build-dataset`"
        )
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
        meta = json.loads(str(data["meta_json"]))
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as err:
        raise ValueError(
            f"dataset file {path!r} is not a readable dataset ({err}); rebuild it with "
            f"`deformjax build-dataset`"
        ) from err
    graph_cfg = G.GraphConfig.from_dict(meta["graph_cfg"])
    trajs = []
    for i in range(meta["num_trajectories"]):
        arrays = {k: data[f"traj{i}__{k}"] for k in G.Trajectory.ARRAYS}
        arrays["contact_normals"] = data.get(f"traj{i}__contact_normals")  # 3-D poses only
        if "layout" in meta:
            layout = GraphLayout.from_dict(meta["layout"])
        else:  # format 1: the thesis' 3-D layout, M stored beside the arrays
            M = int(data[f"traj{i}__num_object"])
            N, D = arrays["positions"].shape[1:]
            layout = GraphLayout.of(M, N - M, D, graph_cfg, "m")
        trajs.append(G.Trajectory(**arrays, layout=layout))
    return Dataset(
        **{k: data[k] for k in _ARRAYS},
        split={k: list(v) for k, v in meta["split"].items()},
        normalisation=G.Normalisation.from_dict(meta["normalisation"]),
        trajectories=trajs,
        sources=list(meta["sources"]),
        graph_cfg=graph_cfg,
        dt_s=float(meta["dt_s"]),
    )


def batch(graphs: G.Graph, targets, target_mask):
    """Concatenate stacked samples [B, ...] into one padded graph
    (:func:`graph.concatenate_graphs`)."""
    return (
        G.concatenate_graphs(graphs),
        targets.reshape(-1, targets.shape[-1]),
        target_mask.reshape(-1),
    )


# ----------------------------------------------------------------------------------------------
# Analytic demo trajectories


def _box_surface_nodes(rng, n: int, size_m):
    """n points spread over the surface of a box (rejection-free: area-weighted faces)."""
    sx, sy, sz = size_m
    areas = np.array([sy * sz, sy * sz, sx * sz, sx * sz, sx * sy, sx * sy])
    face = rng.choice(6, size=n, p=areas / areas.sum())
    u, v = rng.random(n) - 0.5, rng.random(n) - 0.5
    p = np.zeros((n, 3))
    half = np.array(size_m) / 2
    for k in range(6):
        sel = face == k
        ax = k // 2
        others = [a for a in range(3) if a != ax]
        p[sel, ax] = half[ax] * (1 if k % 2 == 0 else -1)
        p[sel, others[0]] = u[sel] * size_m[others[0]]
        p[sel, others[1]] = v[sel] * size_m[others[1]]
    return p


def demo_tracks(
    seed: int = 0,
    frames: int = 120,
    num_nodes: int = 30,
    capacity: int = 34,
    size_m=(0.07, 0.07, 0.04),
    depth_m: float = 0.012,
    noise_m: float = 0.0,
    dt_s: float = 1 / 30,
    center_m=(0.0, 0.0, 0.45),
) -> Tracks:
    """A small analytic squeezed box as :class:`Tracks` (a stand-in for tracked data).

    ``num_nodes`` surface nodes of a box (``capacity`` slots, the rest masked) are linked to their
    nearest neighbours. Three fingertips start 1.5 cm outside three side faces, press in by up to
    ``depth_m`` along smooth ramps (random timing and depth per ``seed``), hold, and release. Each
    node moves with the nearest fingertips, weighted by a Gaussian of its rest distance to the
    contact point (sigma 2 cm), lagging slightly behind (first-order response, tau 2 frames), so
    the motion is smooth, causal and a function of the fingertips' history. ``noise_m`` adds
    Gaussian tracking jitter. Same seed, same tracks.
    """
    rng = np.random.default_rng(seed)
    rest = _box_surface_nodes(rng, num_nodes, size_m)
    # edges: each node to its 3 nearest neighbours, symmetrised
    d = np.linalg.norm(rest[:, None] - rest[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    adj = np.zeros((num_nodes, num_nodes), bool)
    nn_idx = np.argsort(d, axis=1)[:, :3]
    adj[np.repeat(np.arange(num_nodes), 3), nn_idx.reshape(-1)] = True
    adj |= adj.T
    half = np.array(size_m) / 2
    dirs = np.array([[1.0, 0, 0.3], [-1.0, 0, 0.3], [0, 1.0, 0.3]])  # fingertips press along -dir
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    offsets = rng.uniform(-0.3, 0.3, (3, 2))
    contact = np.zeros((3, 3))
    for f in range(3):
        ax = int(np.argmax(np.abs(dirs[f])))
        others = [a for a in range(3) if a != ax]
        contact[f, ax] = half[ax] * np.sign(dirs[f, ax])
        contact[f, others] = offsets[f] * np.array(size_m)[others]
    t = np.arange(frames)
    press = np.zeros((frames, 3))
    for f in range(3):
        start = rng.uniform(0.05, 0.25) * frames
        ramp = rng.uniform(0.15, 0.3) * frames
        hold = rng.uniform(0.1, 0.25) * frames
        depth = rng.uniform(0.5, 1.0) * depth_m
        s_up = np.clip((t - start) / ramp, 0, 1)
        s_dn = np.clip((t - start - ramp - hold) / ramp, 0, 1)
        smooth = lambda s: 0.5 - 0.5 * np.cos(np.pi * s)
        press[:, f] = depth * (smooth(s_up) - smooth(s_dn))
    gap = 0.015  # fingertip marker sits this far outside the face at rest
    tips = contact[None] + dirs[None] * (gap - press[:, :, None])
    # indentation of the surface follows the fingertip once it passes the face (gap reached)
    indent = np.clip(press - gap + 0.008, 0, None)  # fingertip pad reaches the face after 7 mm
    w = np.exp(-np.sum((rest[:, None] - contact[None]) ** 2, axis=-1) / (2 * 0.02**2))  # [n, 3]
    target = rest[None] - np.einsum("tf,nf,fd->tnd", indent, w, dirs)
    pos = np.empty_like(target)
    pos[0] = target[0]
    alpha = 1 - np.exp(-1 / 2.0)
    for k in range(1, frames):
        pos[k] = pos[k - 1] + alpha * (target[k] - pos[k - 1])
    pos = (
        pos + np.array(center_m) + rng.normal(0, noise_m, pos.shape)
        if noise_m
        else pos + np.array(center_m)
    )
    positions = np.zeros((frames, capacity, 3), np.float32)
    positions[:, :num_nodes] = pos
    node_mask = np.zeros((frames, capacity), bool)
    node_mask[:, :num_nodes] = True
    adjacency = np.zeros((frames, capacity, capacity), bool)
    adjacency[:, :num_nodes, :num_nodes] = adj
    fingertips = np.zeros((frames, 3, 7), np.float32)
    fingertips[:, :, :3] = tips + np.array(center_m)
    fingertips[:, :, 3] = 1.0
    return Tracks(
        positions,
        node_mask,
        adjacency,
        np.zeros(frames),
        np.zeros(frames, np.int32),
        fingertips,
        np.ones((frames, 3), bool),
        dt_s,
        "bcgng",
        extra={"rest_positions": rest + np.array(center_m)},
    )

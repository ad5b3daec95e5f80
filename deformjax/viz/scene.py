"""What one input shows: a :class:`Scene`, gathered from whatever the user points ``view`` at.

A scene is the per-frame content of one trajectory, in the camera frame (SI units; pixels for 2-D
tracks): colour and depth frames (streamed, never stacked), the camera's pinhole model, the object
mask, the point cloud, one or more graph sequences (:class:`~deformjax.tracks.Tracks`), the
fingertip poses, the material ground truth (synthetic particles), rollouts of a learned model
(:class:`Rollout`, per model and observation interval T) and, on the real side-view recordings,
the finger's ball and the contour labels. Every field but the frame count is optional: each input
fills what it has and :attr:`Scene.notes` says what it lacks.

Loaders, one per kind of input (:func:`load_scene` picks by what the path is):

* :func:`from_trajectory` -- a synthetic trajectory file (:mod:`deformjax.sim.store`), its
  frames and masks read one frame at a time. Files saved without ``--images`` keep only a few
  preview frames; the scene then has those frames and, for every frame, the stored surface
  cloud, object mask, particles and fingertip poses. Frames are not re-rendered: the file's
  content is what is shown.
* :func:`from_tracks` -- a track file alone (graphs, fingertips, and the ground truth a track of a
  synthetic trajectory carries in its extras).
* :func:`from_recording` -- a recording (ROS bag, RGB-D folder, video, image folder, or a real
  side-view folder of ``shared/real``) with its track file.
* :func:`deformjax.viz.run_folder.from_run` -- a ``deformjax reproduce`` output folder: one
  trajectory's observation (cloud, particles, fingertip poses), its GNG/C-GNG/BC-GNG tracks and
  the rollouts of the trained models (RMSE from the rollout stage; positions re-run with
  :func:`add_rollouts`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import numpy as np

from deformjax.tracks import Tracks, load_tracks

# (t, rgb [H,W,3] u8, depth [H,W] u16 or None), in increasing t; may skip frames (previews).
FrameStream = Callable[[], Iterator[tuple[int, np.ndarray, np.ndarray | None]]]

CONTACT_RADIUS_M = 0.023
"""Contact region: a sphere of this radius on each fingertip marker (thesis Section 4.2)."""


def image_size_of(intrinsics) -> tuple[int, int]:
    """``(width, height)`` of a camera whose principal point is the image centre in OpenCV's
    pixel-centre convention (cx = (W - 1) / 2): the size of the canvas drawn when a source
    stores no frame (off by at most a pixel for a camera whose principal point is elsewhere)."""
    K = np.asarray(intrinsics, np.float64)
    return int(round(2 * K[0, 2] + 1)), int(round(2 * K[1, 2] + 1))


@dataclasses.dataclass
class Rollout:
    """One model's rollout: ``positions [T, M, D]`` predicted object nodes (``None`` when only
    the error was stored), ``rmse_m [T]`` against the observed graph (in the track's units:
    metres, or pixels for a 2-D track), ``period`` the thesis'
    observation interval T, and the track (``source``, a key of :attr:`Scene.tracks`) it rolls
    out, whose node mask and edges it shares."""

    model: str
    period: int
    rmse_m: np.ndarray | None
    positions: np.ndarray | None = None
    source: str | None = None


@dataclasses.dataclass
class Scene:
    """The content of one trajectory; see the module docstring. Shapes: T frames, N cloud
    points, P particles, M node slots."""

    name: str
    num_frames: int
    dt: float
    frames: FrameStream | None = None
    image_size: tuple[int, int] | None = None  # (width, height) px
    intrinsics: np.ndarray | None = None  # [3, 3]
    depth_scale: float | None = None  # m per depth unit
    object_mask: Callable[[int], np.ndarray | None] | None = None  # t -> [H, W] bool
    cloud: np.ndarray | None = None  # [T, N, 3] m
    cloud_mask: np.ndarray | None = None  # [T, N]
    particles: np.ndarray | None = None  # [T, P, 3] m
    fingertips: np.ndarray | None = None  # [T, 3, 7] position + quaternion (w, x, y, z)
    fingertip_valid: np.ndarray | None = None  # [T, 3]
    tracks: dict[str, Tracks] = dataclasses.field(default_factory=dict)
    rollouts: list[Rollout] = dataclasses.field(default_factory=list)
    finger_px: np.ndarray | None = None  # [T, 2] real recordings: the finger ball's centre
    finger_radius_px: float | None = None
    labels_px: np.ndarray | None = None  # [T, K, 2] contour polygon per frame
    contact_radius_m: float = CONTACT_RADIUS_M
    sparse_frames: bool = False  # ``frames`` yields only a few (preview) frames
    notes: list[str] = dataclasses.field(default_factory=list)

    def add_tracks(self, tracks: Tracks, label: str | None = None) -> str:
        """Add a graph sequence (its frame count must match) under ``label`` (its method)."""
        label = label or tracks.method
        if tracks.num_frames != self.num_frames:
            raise ValueError(
                f"the track file has {tracks.num_frames} frames but {self.name} has "
                f"{self.num_frames}; give the track of this recording (or --frames to cut both)"
            )
        self.tracks[label] = tracks
        return label


def _cut_tracks(tracks: Tracks, T: int) -> Tracks:
    """The first ``T`` frames of ``tracks``, its per-frame extras (ground truth) cut with it."""
    if tracks.num_frames == T:
        return tracks
    return tracks.frames(slice(0, T), keep_extra=True)


def _frames_from_arrays(rgb, depth, ids=None) -> FrameStream:
    def frames():
        for k in range(len(rgb)):
            t = int(k if ids is None else ids[k])
            yield t, np.asarray(rgb[k]), None if depth is None else np.asarray(depth[k])

    return frames


def _npy_frames(path: Path, key: str, stop: int) -> Iterator[np.ndarray]:
    """Rows ``0..stop-1`` of the array ``key`` of the ``.npz`` at ``path``, decompressed one
    row at a time (``np.load`` would inflate the whole ``[T, H, W, ...]`` stack at once)."""
    import zipfile

    with zipfile.ZipFile(path) as zf, zf.open(f"{key}.npy") as f:
        version = np.lib.format.read_magic(f)
        read_header = (
            np.lib.format.read_array_header_1_0
            if version == (1, 0)
            else np.lib.format.read_array_header_2_0
        )
        shape, fortran, dtype = read_header(f)
        if fortran:
            raise ValueError(f"{path}: {key} is stored in Fortran order; cannot stream its rows")
        row = int(np.prod(shape[1:])) * dtype.itemsize
        for _ in range(min(stop, shape[0])):
            yield np.frombuffer(f.read(row), dtype).reshape(shape[1:])


def _prefetch(iterator: Iterator, depth: int = 4) -> Iterator:
    """``iterator`` run ahead in a thread (decompression releases the GIL, so decoding the next
    frames overlaps with logging this one); exceptions surface in the consumer. A consumer that
    stops early stops the thread, which closes ``iterator``."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=depth)
    done = object()
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                pass
        return False

    def run():
        try:
            for item in iterator:
                if not put(item):
                    return
        except BaseException as err:  # re-raised in the consumer
            put(err)
            return
        finally:
            if hasattr(iterator, "close"):
                iterator.close()
        put(done)

    threading.Thread(target=run, daemon=True).start()
    try:
        while (item := q.get()) is not done:
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()


def from_trajectory(path: str | os.PathLike, frames: int | None = None) -> Scene:
    """A synthetic trajectory file (``deformjax simulate``'s output); see the module docstring.

    Departure from :func:`deformjax.sim.store.load_trajectory` (which reads every array whole):
    the frames and object masks of a file saved with images are read lazily, one frame at a
    time (rows of the stored ``rgb``/``depth`` arrays, masks unpacked from their bits per frame),
    so an 800-frame file never sits in memory as 1.2 GB of raw frames. The small arrays come from
    ``load_trajectory`` itself, on a copy of the file's directory that leaves the frames out.
    """
    from deformjax.sim import store

    path = Path(path)
    with np.load(path, allow_pickle=False) as z:
        keys = set(z.files)
    heavy = {"rgb", "depth", "object_mask_bits"} & keys
    traj = _load_without(path, heavy) if heavy else store.load_trajectory(path)
    T = len(traj) if frames is None else min(int(frames), len(traj))
    scene = Scene(
        name=path.stem,
        num_frames=T,
        dt=float(traj.dt),
        intrinsics=np.asarray(traj.intrinsics, np.float64),
        depth_scale=float(traj.depth_scale),
        particles=np.asarray(traj.particles)[:T],
        fingertips=np.asarray(traj.fingertips)[:T],
        fingertip_valid=np.ones((T, 3), bool),
    )
    if traj.cloud is not None:
        scene.cloud, scene.cloud_mask = traj.cloud[:T], np.asarray(traj.cloud_mask)[:T]
    if "object_mask_bits" in keys:
        with np.load(path, allow_pickle=False) as z:
            bits, shape = z["object_mask_bits"], tuple(int(v) for v in z["object_mask_shape"])
        n = int(np.prod(shape[1:]))
        scene.object_mask = lambda t: (
            np.unpackbits(bits[t], count=n).astype(bool).reshape(shape[1:])
        )
        scene.image_size = (shape[2], shape[1])
    if "rgb" in keys:

        def stream():
            pairs = zip(_npy_frames(path, "rgb", T), _npy_frames(path, "depth", T), strict=True)
            for t, (rgb, depth) in enumerate(_prefetch(pairs)):
                yield t, rgb, depth

        scene.frames = stream
    elif "preview_ids" in traj.meta:
        ids = np.asarray(traj.meta["preview_ids"])
        keep = ids < T
        scene.frames = _frames_from_arrays(
            traj.meta["preview_rgb"][keep], traj.meta["preview_depth"][keep], ids[keep]
        )
        scene.sparse_frames = True
        scene.image_size = (traj.meta["preview_rgb"].shape[2], traj.meta["preview_rgb"].shape[1])
        scene.notes.append(
            f"the trajectory file stores no frames (simulated without --images): only its "
            f"{int(keep.sum())} preview frames are shown; every frame has its stored cloud, object "
            f"mask, particles and fingertip poses"
        )
    if scene.image_size is None and scene.intrinsics is not None:
        scene.image_size = image_size_of(scene.intrinsics)
    return scene


def _load_without(path: Path, leave_out: set[str]):
    """``store.load_trajectory`` of ``path`` without the arrays ``leave_out``, which are never
    decompressed: the small arrays go, uncompressed, into a temporary copy of the file that the
    store's own reader then reads and validates."""
    import tempfile
    import zipfile

    from deformjax.sim import store

    with tempfile.TemporaryDirectory() as tmp:
        small = Path(tmp) / path.name
        with zipfile.ZipFile(path) as src, zipfile.ZipFile(small, "w", zipfile.ZIP_STORED) as dst:
            for info in src.infolist():
                if info.filename.removesuffix(".npy") not in leave_out:
                    dst.writestr(info.filename, src.read(info))
        return store.load_trajectory(small)


def from_tracks(path: str | os.PathLike, frames: int | None = None) -> Scene:
    """A track file alone: its graphs, fingertip poses and the ground truth in its extras."""
    tracks = load_tracks(path)
    T = tracks.num_frames if frames is None else min(int(frames), tracks.num_frames)
    tracks = _cut_tracks(tracks, T)
    x = tracks.extra
    scene = Scene(name=Path(path).stem, num_frames=T, dt=tracks.dt)
    if tracks.positions.shape[2] == 3:
        scene.fingertips, scene.fingertip_valid = tracks.fingertips, tracks.fingertip_valid
    if "particles" in x:
        scene.particles = np.asarray(x["particles"])
    if "intrinsics" in x:
        scene.intrinsics = np.asarray(x["intrinsics"], np.float64)
        K = scene.intrinsics
        scene.image_size = image_size_of(K)
    scene.add_tracks(tracks)
    scene.notes.append("a track file holds no frames: give the recording too to see them")
    return scene


def _is_image_folder(p: Path) -> bool:
    """Whether ``io.open_recording`` reads the folder ``p`` as a color-only image folder."""
    from deformjax import io

    return (
        p.is_dir()
        and not (p / io.INTRINSICS_FILE).exists()
        and not (p / "metadata.yaml").exists()
        and any(f.suffix.lower() in io.IMAGE_EXTENSIONS for f in p.iterdir())
    )


def _lone_trajectory(p: Path) -> Path | None:
    """The one ``.npz`` of a folder that ``io.open_recording`` reads as that synthetic
    trajectory (no RGB-D, bag or image files beside it), else ``None``."""
    from deformjax import io

    if not p.is_dir() or (p / io.INTRINSICS_FILE).exists() or (p / "metadata.yaml").exists():
        return None
    if any(f.suffix.lower() in io.IMAGE_EXTENSIONS for f in p.iterdir()):
        return None
    files = [f for f in p.iterdir() if f.suffix == ".npz" and f.is_file()]
    return files[0] if len(files) == 1 else None


def _is_real_folder(p: Path) -> bool:
    from deformjax.io import real

    return p.is_dir() and (
        (p / real.FINGER_FILE).exists()
        or ((p / real.VIDEO_FILE).exists() and not (p / "intrinsics.json").exists())
    )


def _from_real(p: Path, frames: int | None) -> Scene:
    from deformjax.io import real

    rec = real.read_real(p)
    T = rec.num_frames if frames is None else min(int(frames), rec.num_frames)

    def stream():
        for t, rgb in enumerate(real.iter_frames(rec, stop=T)):
            yield t, rgb, None

    scene = Scene(
        name=rec.name,
        num_frames=T,
        dt=1.0 / rec.fps,
        frames=stream,
        image_size=tuple(rec.frame_size),
        finger_radius_px=rec.finger_radius_px,
    )
    if rec.finger_xy_px is not None:
        scene.finger_px = np.asarray(rec.finger_xy_px, np.float64)[:T]
    if rec.labels_px is not None:
        scene.labels_px = np.stack([real.label_polygon(rec, t) for t in range(T)])
    return scene


def from_recording(
    path: str | os.PathLike, track: str | os.PathLike | None = None, frames: int | None = None
) -> Scene:
    """A recording (bag, RGB-D folder, video, image folder, real side-view folder), streamed,
    with its track file when given."""
    from deformjax import io

    p = Path(path)
    tracks = load_tracks(track) if track is not None else None
    if tracks is not None:
        frames = tracks.num_frames if frames is None else min(frames, tracks.num_frames)
    if _is_real_folder(p):
        scene = _from_real(p, frames)
    else:
        skipped = tracks is not None and "stamp_s" in tracks.extra
        if skipped and _is_image_folder(p):  # tracked with --on-bad-frame skip: skip them again
            rec = io.read_image_folder(p, fps=1.0 / tracks.dt, on_bad_frame="skip")
        else:
            rec = io.open_recording(p)
        T = rec.num_frames if frames is None else min(int(frames), rec.num_frames)
        rows = None
        if skipped:
            # a reader that skipped damaged frames: track row k is the frame at stamp_s[k]
            stamps = np.asarray(tracks.extra["stamp_s"], np.float64)[:T]
            rows = {int(round(s / tracks.dt)): k for k, s in enumerate(stamps)}
            T = len(stamps)

        def stream():
            if rows is None:
                for t, f in enumerate(rec.frames(limit=T)):
                    yield t, f.rgb, f.depth
                return
            last = max(rows, default=-1)
            for f in rec.frames():
                index = int(round(f.stamp_s / rec.dt))
                if index in rows:
                    yield rows[index], f.rgb, f.depth
                if index >= last:
                    return

        scene = Scene(
            name=f"{p.parent.name}/{p.name}" if p.is_file() else p.name,
            num_frames=T,
            dt=float(rec.dt),
            frames=stream,
            intrinsics=None if rec.intrinsics is None else np.asarray(rec.intrinsics, np.float64),
            depth_scale=rec.depth_scale,
        )
        first = next(rec.frames(limit=1), None)  # one decoded frame gives the frame size
        if first is not None:
            scene.image_size = (first.rgb.shape[1], first.rgb.shape[0])
        for key in ("particles", "fingertips"):
            if key in rec.meta:
                setattr(scene, key, np.asarray(rec.meta[key])[:T])
        if "object_mask" in rec.meta:
            masks = rec.meta["object_mask"]
            scene.object_mask = lambda t: np.asarray(masks[t], bool)
    if tracks is not None:
        tracks = _cut_tracks(tracks, scene.num_frames)
        if scene.num_frames < tracks.num_frames:
            raise ValueError(
                f"{path} has {scene.num_frames} frames but the track file {track} has "
                f"{tracks.num_frames}: give the track of this recording"
            )
        scene.add_tracks(tracks)
        if tracks.positions.shape[2] == 3 and tracks.fingertip_valid.any():
            scene.fingertips, scene.fingertip_valid = tracks.fingertips, tracks.fingertip_valid
        if scene.particles is None and "particles" in tracks.extra:
            scene.particles = np.asarray(tracks.extra["particles"])
    return scene


def add_rollouts(
    scene: Scene,
    models: dict[str, str | os.PathLike],
    periods,
    source: str | Mapping[str, str] | None = None,
) -> None:
    """Roll each trained model (``name -> deformjax train folder``) out over the scene's track
    ``source`` (one key of :attr:`Scene.tracks` for every model, or ``model name -> key``, e.g.
    :func:`deformjax.viz.run_folder.model_tracks`; a model it leaves out, or ``None``: the
    scene's only or first BC-GNG track) for each observation interval T in ``periods``, with
    :func:`deformjax.dynamics.rollout`; replaces stored RMSE-only rollouts of the same model
    and T."""
    from deformjax.dynamics import load_model, rollout

    if not scene.tracks:
        raise ValueError("rollouts need a track (give --track, or a run folder)")
    default = next((k for k in scene.tracks if k.startswith("bcgng")), next(iter(scene.tracks)))
    by_model = dict(source) if isinstance(source, Mapping) else {}
    for name, folder in models.items():
        own = by_model.get(name) or (source if isinstance(source, str) else None) or default
        if own not in scene.tracks:
            raise ValueError(
                f"model {name}: the scene has no track {own!r} (it has {', '.join(scene.tracks)})"
            )
        model = load_model(folder)
        for T in periods:
            r = rollout(
                model.model_cfg,
                model.params,
                model.normalisation,
                scene.tracks[own],
                T=int(T),
                graph_cfg=model.graph_cfg,
            )
            scene.rollouts = [
                x for x in scene.rollouts if not (x.model == name and x.period == int(T))
            ]
            scene.rollouts.append(Rollout(name, int(T), r.rmse_m, r.positions, own))


def load_scene(
    path: str | os.PathLike,
    track: str | os.PathLike | None = None,
    frames: int | None = None,
    trajectory: str | None = None,
) -> Scene:
    """The :class:`Scene` of ``path``: a run folder (has ``stages/``), a track file, a synthetic
    trajectory file (with its ``track``, when given) or a recording (with its ``track``)."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{path} does not exist")
    if p.is_dir() and (p / "stages").is_dir():
        if track is not None:
            raise ValueError("a run folder holds its own tracks: leave --track out")
        from deformjax.viz.run_folder import from_run

        return from_run(p, trajectory, frames)
    if not _is_real_folder(p) and _lone_trajectory(p) is not None:
        p = _lone_trajectory(p)  # streamed by from_trajectory, not loaded whole as a recording
    if p.is_file() and p.suffix == ".npz":
        with np.load(p, allow_pickle=False) as z:
            keys = set(z.files)
        if {"positions", "node_mask", "adjacency"} <= keys:
            if track is not None:
                raise ValueError(f"{path} is itself a track file: give its recording as PATH")
            return from_tracks(p, frames)
        if "particles" in keys and "format_version" in keys:
            if track is not None:
                tr = load_tracks(track)
                frames = tr.num_frames if frames is None else min(frames, tr.num_frames)
            scene = from_trajectory(p, frames)
            if track is not None:
                tr = _cut_tracks(tr, scene.num_frames)
                scene.add_tracks(tr)
            return scene
        raise ValueError(
            f"{path} is neither a track file (positions/node_mask/adjacency) nor a synthetic "
            f"trajectory file (particles/format_version)"
        )
    return from_recording(p, track, frames)

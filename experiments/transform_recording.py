"""Make a recording the project has never seen from one it has: mirrored, resized, relit,
trimmed, slowed.

    python experiments/transform_recording.py SRC DST [--mirror] [--size W,H] \
        [--gamma G] [--gain A] [--frames START:STOP] [--slow K]

``SRC`` is a recording folder laid out like ``shared/real/<name>/`` (:mod:`deformjax.io.real`);
``DST`` a new folder (refused where it exists, and never inside ``SRC``). ``SRC`` must run at
the dataset's 40 fps (:data:`deformjax.io.real.IMAGES_FPS`): a copy is a folder of images
without a video, which every reader (``io.real.read_real``, ``track-video``) plays at that rate,
so a 30 fps source would become a recording 4/3 as fast, its velocities (and a model trained on
them) with it; such a source is refused (track it as it is, with ``track-video --fps``).
``DST`` gets the
transformed frames as lossless PNG files ``images/frame0.png ...`` (no ``video.mp4``: re-encoding
would add compression noise the original does not have, so that a score that moves would not
say whether the transform or the codec moved it), the labels and the finger track transformed
with the frames, the fingertip ball's radius in ``finger_radius_px.txt`` (scaled with a
resize; left out where the source's radius is only assumed, :mod:`deformjax.io.real`), for a
source whose ROI is not placed by its labels (its own ``roi.txt``, the preset's known ROI of
an unlabelled recording, or the one frame a label file that repeats it holds,
:mod:`deformjax.io.real`) that rectangle moved with the frames in ``roi.txt``, the
source's ``LICENSE``, and ``transform.json`` saying what was done. The
force file (``finger_force.txt``) is not copied: it is not synchronised with the frames and
no stage reads it.

The transforms, in this order (each optional; they commute except for the light, which only
touches colours):

* ``--frames START:STOP`` keeps video frames ``START .. STOP-1``: the finger track's rows and the
  labels' frames with them. The labels are stored in reversed time (row k is video frame
  T-1-k), so the kept labels are stored reversed again.
* ``--mirror`` flips every frame left to right: a point at ``x`` goes to ``W - 1 - x`` (pixel
  centres at integer coordinates, as :func:`deformjax.io.real.polygon_mask` has them), so integer
  finger positions stay integers and mirroring twice is the identity, bit for bit.
* ``--size W,H`` resizes every frame with ``cv2.INTER_AREA`` (the preset's own resize): a point
  at ``x`` goes to ``(x + 0.5) * W / W0 - 0.5`` (a pixel's centre to the centre of the span it
  covers), the same for ``y``.
* ``--gamma G`` / ``--gain A``: every colour value ``v`` becomes ``255 * min(1, A * (v / 255) **
  G)`` (a 256-entry table on each channel): other lighting, the geometry unchanged.
* ``--slow K`` writes every kept frame ``K`` times in a row (its finger row and labels with it):
  the same press ``K`` times as slow, ``K`` times as long. Every ``K``-th frame of the copy is
  a frame of the source, so the real preset, which tracks every 2nd frame, tracks a ``--slow 2``
  copy on each of the source's frames: the same images, half the motion between two tracked
  frames, twice as many of them.

Everything here is exact integer or float arithmetic on the stored arrays: nothing random.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

from deformjax.io import real

FPS_TOLERANCE = 0.01
"""How far (fps) a source's frame rate may be from :data:`deformjax.io.real.IMAGES_FPS`: a video
container stores its rate as a ratio, which may round."""


def mirror_x(xy: np.ndarray, width: int) -> np.ndarray:
    """``xy [..., 2]`` pixel positions of a frame ``width`` wide, mirrored left to right
    (``x -> width - 1 - x``); the dtype is kept, so integers stay integers."""
    xy = np.asarray(xy)
    out = xy.copy()
    out[..., 0] = (width - 1) - xy[..., 0]
    return out


def resize_xy(xy: np.ndarray, size_from: tuple[int, int], size_to: tuple[int, int]) -> np.ndarray:
    """``xy [..., 2]`` pixel positions in a frame of ``size_from = (W, H)`` as positions in the
    frame resized to ``size_to``: a pixel centre to the centre of the span it covers."""
    factor = np.asarray(size_to, np.float64) / np.asarray(size_from, np.float64)
    return (np.asarray(xy, np.float64) + 0.5) * factor - 0.5


def light_table(gamma: float, gain: float) -> np.ndarray:
    """``uint8 [256]`` the lighting change ``v -> 255 * min(1, gain * (v / 255) ** gamma)``."""
    if not gamma > 0 or not gain > 0:
        raise ValueError(f"--gamma and --gain must be positive, got {gamma} and {gain}")
    v = np.arange(256, dtype=np.float64) / 255.0
    return np.clip(np.round(255.0 * gain * v**gamma), 0, 255).astype(np.uint8)


def transform_frame(rgb, mirror: bool, size, table) -> np.ndarray:
    """One RGB ``uint8`` frame, mirrored, resized to ``size = (W, H)`` (``None``: kept) and passed
    through the colour ``table`` (``None``: kept), in that order."""
    out = np.ascontiguousarray(rgb[:, ::-1]) if mirror else np.asarray(rgb)
    if size is not None and tuple(size) != (out.shape[1], out.shape[0]):
        out = cv2.resize(out, tuple(int(v) for v in size), interpolation=cv2.INTER_AREA)
    if table is not None:
        out = cv2.LUT(out, table)
    return out


def transform_points(xy, width_height, mirror: bool, size) -> np.ndarray:
    """Pixel positions ``xy [..., 2]`` moved as :func:`transform_frame` moves the frame
    ``width_height = (W, H)``: mirrored, then resized to ``size`` (``None``: kept). Without a
    resize the dtype is kept (integer finger rows stay integers)."""
    out = mirror_x(xy, width_height[0]) if mirror else np.asarray(xy)
    if size is not None and tuple(size) != tuple(width_height):
        out = resize_xy(out, width_height, size)
    return out


def transform_rect(rect, width_height, mirror: bool, size) -> tuple[int, int, int, int]:
    """A rectangle ``(x, y, w, h)`` of pixels moved as :func:`transform_frame` moves the frame
    ``width_height``: its pixel columns mirrored (``x -> W - x - w``), its edges resized to
    ``size`` and rounded to whole pixels."""
    x, y, w, h = (int(v) for v in rect)
    W, H = width_height
    if mirror:
        x = W - x - w
    if size is not None and tuple(size) != (W, H):
        fx, fy = size[0] / W, size[1] / H
        x0, y0, x1, y1 = round(x * fx), round(y * fy), round((x + w) * fx), round((y + h) * fy)
        x, y, w, h = x0, y0, max(1, x1 - x0), max(1, y1 - y0)
    return x, y, w, h


def transform_recording(
    src,
    dst,
    mirror: bool = False,
    size: tuple[int, int] | None = None,
    gamma: float = 1.0,
    gain: float = 1.0,
    frames: tuple[int, int | None] = (0, None),
    slow: int = 1,
) -> dict:
    """Write the transformed copy of the recording folder ``src`` to ``dst`` (module docstring);
    returns what ``transform.json`` records. ``ValueError`` for a bad argument or destination."""
    src, dst = Path(src), Path(dst)
    rec = real.read_real(src)
    if dst.exists():
        raise ValueError(f"{str(dst)!r} exists; give a new folder (nothing is overwritten)")
    if src.resolve() in dst.resolve().parents:
        raise ValueError(f"{str(dst)!r} is inside the source {str(src)!r}; choose another folder")
    if abs(rec.fps - real.IMAGES_FPS) > FPS_TOLERANCE:
        raise ValueError(
            f"{str(src)!r} runs at {rec.fps:g} fps, but a copy is a folder of images, which the "
            f"readers play at {real.IMAGES_FPS:g} fps (the dataset's rate): its motion would be "
            f"{real.IMAGES_FPS / rec.fps:.3g}x as fast. Copy only {real.IMAGES_FPS:g} fps "
            f"recordings; track this one as it is (deformjax track-video {str(src)!r} --fps "
            f"{rec.fps:g})"
        )
    start, stop = frames
    stop = rec.num_frames if stop is None else stop
    if not 0 <= start < stop <= rec.num_frames or stop - start < 2:
        raise ValueError(
            f"--frames {start}:{stop} must keep at least 2 of the {rec.num_frames} frames "
            f"(0 <= START < STOP <= {rec.num_frames})"
        )
    if int(slow) != slow or slow < 1:
        raise ValueError(f"--slow must be a whole number of repeats >= 1, got {slow!r}")
    slow = int(slow)
    if size is not None and (size[0] < 2 or size[1] < 2):
        raise ValueError(f"--size must be at least 2x2 pixels, got {size}")
    table = None if (gamma, gain) == (1.0, 1.0) else light_table(gamma, gain)
    (dst / real.IMAGES_DIR).mkdir(parents=True)
    for i, rgb in enumerate(real.iter_frames(rec, start=start, stop=stop)):
        out = cv2.cvtColor(transform_frame(rgb, mirror, size, table), cv2.COLOR_RGB2BGR)
        for k in range(slow):
            path = dst / real.IMAGES_DIR / f"frame{i * slow + k}.png"
            if not cv2.imwrite(str(path), out):
                raise ValueError(f"cannot write {str(path)!r}")
    if rec.finger_xy_px is not None:
        raw = np.loadtxt(src / real.FINGER_FILE, ndmin=2)  # as stored (integers stay integers)
        xy = np.repeat(transform_points(raw[start:stop], rec.frame_size, mirror, size), slow, 0)
        integral = np.array_equal(xy, np.round(xy))
        np.savetxt(dst / real.FINGER_FILE, xy, fmt="%d" if integral else "%.3f")
    radius = rec.finger_radius_px * (size[0] / rec.frame_size[0] if size else 1.0)
    if rec.finger_radius_source != "assumed":  # a stated radius stays stated; a guess is not
        (dst / real.FINGER_RADIUS_FILE).write_text(f"{radius:.6g}\n")
    roi = rec.roi_px
    if roi is None and rec.labels_px is None:  # the ROI the preset places without labels: the
        from deformjax.pipeline.real_recordings import label_roi  # known one, or a label file's

        try:  # one repeated frame (not copied: it is no label file)
            roi = label_roi(rec)
        except ValueError:  # none: the copy, like its source, needs a roi.txt to be tracked
            roi = None
    if roi is not None:  # where the ROI is not the labels' (those are moved with the labels)
        x, y, w, h = transform_rect(roi, rec.frame_size, mirror, size)
        (dst / real.ROI_FILE).write_text(f"{x} {y} {w} {h}\n")
    if rec.labels_px is not None:
        stored = np.load(src / real.LABELS_FILE)
        video_time = stored[::-1][start:stop]
        moved = np.repeat(transform_points(video_time, rec.frame_size, mirror, size), slow, 0)
        np.save(dst / real.LABELS_FILE, np.ascontiguousarray(moved[::-1]))
    for licence in (src / "LICENSE", src.parent / "LICENSE"):  # keep it with any copy
        if licence.is_file():
            shutil.copyfile(licence, dst / "LICENSE")
            break
    record = {
        "source": str(src.resolve()),
        "frames": [start, stop],
        "slow": slow,
        "mirror": mirror,
        "size": list(size) if size is not None else list(rec.frame_size),
        "source_size": list(rec.frame_size),
        "gamma": gamma,
        "gain": gain,
        "fps": rec.fps,
        "finger_radius_px": radius if rec.finger_radius_source != "assumed" else None,
    }
    (dst / "transform.json").write_text(json.dumps(record, indent=1) + "\n")
    return record


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size takes W,H in pixels, got {text!r}") from None
    return w, h


def _frames(text: str) -> tuple[int, int | None]:
    try:
        a, b = text.split(":")
        return int(a or 0), int(b) if b else None
    except ValueError:
        raise argparse.ArgumentTypeError(f"--frames takes START:STOP, got {text!r}") from None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("src", help="a recording folder laid out like shared/real/<name>/")
    p.add_argument("dst", help="the new recording folder (must not exist)")
    p.add_argument("--mirror", action="store_true", help="flip left to right")
    p.add_argument("--size", type=_size, default=None, metavar="W,H", help="resize the frames")
    p.add_argument("--gamma", type=float, default=1.0, help="v -> (v/255)**G (default 1)")
    p.add_argument("--gain", type=float, default=1.0, help="then times A, clipped (default 1)")
    p.add_argument("--frames", type=_frames, default=(0, None), metavar="START:STOP")
    p.add_argument(
        "--slow",
        type=int,
        default=1,
        metavar="K",
        help="every frame K times: a press K times as slow",
    )
    args = p.parse_args(argv)
    try:
        record = transform_recording(
            args.src, args.dst, args.mirror, args.size, args.gamma, args.gain, args.frames,
            args.slow,
        )  # fmt: skip
    except (ValueError, FileNotFoundError) as err:
        print(f"transform_recording: {err}", file=sys.stderr)
        return 2
    print(json.dumps(record))
    return 0


if __name__ == "__main__":
    sys.exit(main())

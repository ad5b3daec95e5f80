"""The common form every reader returns: a :class:`Recording` of color (and optionally depth)
frames.

A recording is re-iterable and lazy: ``for frame in rec.frames():`` decodes one frame at a time, so
an 800-frame 640x480 recording never has to sit in memory whole (``rec.load()`` stacks it when it
is small enough to). Every frame is a :class:`Frame`:

* ``rgb``   -- ``[H,W,3] uint8``, RGB order (readers convert from OpenCV's BGR);
* ``depth`` -- ``[H,W] uint16`` aligned to color, ``depth_scale`` metres per unit, 0 = no
  measurement; ``None`` for color-only recordings;
* ``stamp_s`` -- time of the frame in seconds from the recording's start.

Recording-wide fields: ``intrinsics [3,3]`` (of the color camera, to which depth is aligned),
``depth_scale``, ``dt`` (s), ``source`` (path, for messages), ``joint_states`` (joint name ->
position per frame, when the recording has them) and ``meta`` (what the recording knows about its
scene, e.g. the synthetic world's object color, a suggested depth range, ground truth arrays).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from typing import NamedTuple

import numpy as np


class Frame(NamedTuple):
    """One aligned color (+ depth) frame; see the module docstring."""

    rgb: np.ndarray
    depth: np.ndarray | None
    stamp_s: float


@dataclasses.dataclass
class Recording:
    """A sequence of frames plus the camera model; see the module docstring."""

    source: str
    num_frames: int
    dt: float
    frame_fn: Callable[[], Iterator[Frame]]
    intrinsics: np.ndarray | None = None
    depth_scale: float | None = None
    joint_states: dict[str, np.ndarray] | None = None
    meta: dict = dataclasses.field(default_factory=dict)

    @property
    def has_depth(self) -> bool:
        return self.depth_scale is not None

    def frames(self, limit: int | None = None) -> Iterator[Frame]:
        """Frames in order (at most ``limit``); checks that color and depth sizes agree."""
        for t, frame in enumerate(self.frame_fn()):
            if limit is not None and t >= limit:
                return
            if frame.depth is not None and frame.depth.shape[:2] != frame.rgb.shape[:2]:
                raise ValueError(
                    f"{self.source}: frame {t} has color "
                    f"{frame.rgb.shape[1]}x{frame.rgb.shape[0]} but depth "
                    f"{frame.depth.shape[1]}x{frame.depth.shape[0]}; depth must be aligned to "
                    "color "
                    f"(record the aligned_depth_to_color topic, or align with rs.align)"
                )
            yield frame

    def load(self, limit: int | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """All frames stacked: ``rgb [T,H,W,3]`` and ``depth [T,H,W]`` (or ``None``)."""
        frames = list(self.frames(limit))
        if not frames:
            raise ValueError(f"{self.source}: the recording has no frames")
        rgb = np.stack([f.rgb for f in frames])
        depth = None if frames[0].depth is None else np.stack([f.depth for f in frames])
        return rgb, depth

    def require_depth(self, what: str = "this step") -> None:
        if not self.has_depth or self.intrinsics is None:
            raise ValueError(
                f"{self.source} is a color-only recording (no depth or intrinsics); {what} "
                f"needs RGB-D: use `deformjax track-video` for the 2-D path"
            )


def from_arrays(
    rgb: np.ndarray,
    depth: np.ndarray | None = None,
    intrinsics: np.ndarray | None = None,
    depth_scale: float | None = None,
    dt: float = 1 / 30,
    source: str = "<arrays>",
    meta: dict | None = None,
    joint_states: dict | None = None,
) -> Recording:
    """A :class:`Recording` over in-memory arrays ``rgb [T,H,W,3]`` (+ ``depth [T,H,W]``)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise ValueError(f"rgb must be [T,H,W,3], got shape {rgb.shape}")
    if depth is not None:
        depth = np.asarray(depth)
        if depth.shape[0] != rgb.shape[0]:
            raise ValueError(f"rgb has {rgb.shape[0]} frames but depth {depth.shape[0]}")

    def frames():
        for t in range(rgb.shape[0]):
            yield Frame(rgb[t], None if depth is None else depth[t], t * dt)

    return Recording(
        source=source,
        num_frames=rgb.shape[0],
        dt=float(dt),
        frame_fn=frames,
        intrinsics=None if intrinsics is None else np.asarray(intrinsics, np.float64),
        depth_scale=depth_scale,
        joint_states=joint_states,
        meta=dict(meta or {}),
    )

"""Data augmentation of 2-D track files for learning from very few presses (beyond the thesis).

The thesis trains on 16 trajectories of a simulated hand per object (Section 4.4); a real side
view of a press (``deformjax.pipeline.real``) gives two or three. Each function here returns new
:class:`~deformjax.tracks.Tracks` that a camera could have recorded of a physically equivalent
press, so a model trained on them learns no motion the material could not make:

* :func:`mirrored` -- the press seen from behind: ``x -> 2 a - x`` for the object's nodes and the
  pusher together, about the vertical axis through the pusher's frame-0 position ``a``. Gravity
  and the table are vertical in a side view, so the mirror image is as valid a press as the
  original. The relational model (:mod:`deformjax.dynamics.relational`) sees only differences, so
  any vertical axis gives it the same samples; the pusher's axis keeps the coordinates in the
  range of the original for models that see absolute positions (the thesis' IN / PropNet).
* :func:`rotated_scaled` -- a small rotation and scale about the pusher's frame-0 position (a
  camera slightly tilted, or a little closer). Only small ones are valid: a large rotation tilts
  the table and gravity, and a scale changes the size of the pusher against its contact radius,
  which stays that of the track file.
* :func:`time_subsampled` -- every ``step``-th frame from ``offset``, the frame period multiplied
  by ``step``: the same press made ``step`` times faster. Plasticine and a sponge pressed slowly
  are close to rate-independent, so a faster press deforms them the same way.

Arrays in, arrays out (NumPy); the inputs are never modified. The per-frame ``extra``
diagnostics of a track file are left out of the results (they describe the original frames).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from deformjax.tracks import Tracks


def _check_2d(tracks: Tracks, what: str) -> None:
    if tracks.positions.shape[-1] != 2:
        raise ValueError(
            f"{what} augments 2-D side-view tracks (x right, y down); this track has points of "
            f"dimension {tracks.positions.shape[-1]}"
        )
    if tracks.fingertips.shape[1] == 0:
        raise ValueError(f"{what} places its axis at the pusher; this track has no contact node")


def pusher_origin(tracks: Tracks) -> np.ndarray:
    """``[2]`` the first valid position of the first contact node (the pusher)."""
    valid = np.asarray(tracks.fingertip_valid)[:, 0]
    if not valid.any():
        raise ValueError("the track's pusher is never observed (fingertip_valid is all False)")
    return np.asarray(tracks.fingertips, np.float64)[int(np.argmax(valid)), 0, :2]


def _mapped(tracks: Tracks, fn) -> Tracks:
    """``tracks`` with ``fn`` applied to the object's node positions and the contact nodes."""
    return dataclasses.replace(
        tracks,
        positions=fn(np.asarray(tracks.positions, np.float64)).astype(tracks.positions.dtype),
        fingertips=fn(np.asarray(tracks.fingertips, np.float64)).astype(tracks.fingertips.dtype),
        extra={},
    )


def mirrored(tracks: Tracks) -> Tracks:
    """The press mirrored about the vertical axis through the pusher (module docstring)."""
    _check_2d(tracks, "mirrored")
    a = pusher_origin(tracks)[0]

    def flip(p):
        out = p.copy()
        out[..., 0] = 2.0 * a - p[..., 0]
        return out

    return _mapped(tracks, flip)


def rotated_scaled(tracks: Tracks, angle_deg: float, scale: float) -> Tracks:
    """The press rotated by ``angle_deg`` (image coordinates, y down: positive turns x towards
    y) and scaled by ``scale`` about the pusher's frame-0 position. ``ValueError`` for a rotation
    beyond 15 degrees or a scale outside 0.8..1.25 (module docstring: only small ones are
    physically valid)."""
    _check_2d(tracks, "rotated_scaled")
    if not abs(angle_deg) <= 15.0 or not 0.8 <= scale <= 1.25:
        raise ValueError(
            f"rotated_scaled: angle {angle_deg} deg and scale {scale} must be small (|angle| <= "
            f"15 deg, 0.8 <= scale <= 1.25): a large rotation tilts the table and gravity"
        )
    c = pusher_origin(tracks)
    th = np.deg2rad(angle_deg)
    rot = scale * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return _mapped(tracks, lambda p: (p - c) @ rot.T + c)


def time_subsampled(tracks: Tracks, step: int, offset: int = 0) -> Tracks:
    """Every ``step``-th frame from ``offset``, with the frame period ``step`` times longer."""
    T = tracks.num_frames
    if step < 1 or not 0 <= offset < step or (T - offset) // step < 2:
        raise ValueError(
            f"time_subsampled: step {step} and offset {offset} must satisfy step >= 1, 0 <= "
            f"offset < step, and leave at least 2 of the track's {T} frames"
        )
    return tracks.frames(slice(offset, None, step))

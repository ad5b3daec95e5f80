"""Rollouts scored where the hand moves, beside "nothing moves" (beyond the thesis).

The thesis scores a rollout by the frame at which its RMSE first leaves 1 mm (Section 4.4.1).
On an object the fingers leave untouched for most of a trajectory that number mostly measures
how still a model keeps a resting object. Here every frame of a rollout is put in one of two
*phases* and scored in each, beside the same score of v = 0 (every node stays where it was last
observed) on the same frames:

* ``contact``: a fingertip is in contact (a contact edge of Section 4.1 is active: an object node
  inside its contact radius, 2.3 cm on the thesis' hand) or moving (its Savitzky-Golay speed
  above ``MOVING_MPS``, in m/s: the phases are defined for metre tracks);
* ``rest``: every other frame.

Per phase: ``rmse_m`` (mean over the phase's frames of the per-frame RMSE), ``rmse_v0_m``,
``skill = 1 - rmse_m / rmse_v0_m`` (1: perfect, 0: no better than standing still, < 0: worse),
and ``horizon_1mm_frames``: the mean over the phase's segments (a segment runs from a fresh
observation to the next; it is a contact segment when any of its frames is) of the frames after
the observation until the RMSE first exceeds 1 mm, a segment's length when it never does; and
``horizon_1mm_frames_v0`` the same for v = 0.

Against the material (synthetic data): the reference of node i in the segment observed at frame s
is its observed position plus the motion since s of its ground-truth anchor, the mean of the k
particles nearest to it at s carried with the particles (``deformjax.pipeline.metrics.
material_anchors``, the correspondence of the tracking metrics; from frame 0 for a free-running
rollout). The tracked nodes slide over the material; the material does not, so these
``*_material*`` scores leave the tracker's own motion out. Frames and masks follow the rollout:
frame t >= 1 of a rollout with period T belongs to the segment observed at ``(t-1)//T * T``, and
scores the nodes present at that observation and at t.
"""

from __future__ import annotations

import numpy as np

from deformjax.dynamics import graph as G

MOVING_MPS = 0.005  # a fingertip slower than this (Savitzky-Golay speed, m/s) is held still
THRESHOLD_M = 1e-3
PHASES = ("contact", "rest")


def contact_frames(
    traj: G.Trajectory, cfg: G.GraphConfig = G.GraphConfig(), moving_mps: float = MOVING_MPS
) -> np.ndarray:
    """[T] bool: frames where a contact node (fingertip) is in contact with the observed object
    (within the layout's radius, or ``cfg``'s where it sets one) or moving."""
    layout = traj.layout.with_settings(cfg)
    M, C = layout.num_object, layout.num_contact
    pos, mask = np.asarray(traj.positions), np.asarray(traj.node_mask)
    tips = pos[:, M : M + C]
    d2 = np.sum((tips[:, :, None] - pos[:, None, :M]) ** 2, axis=-1)
    touching = ((d2 < layout.contact_radius**2) & mask[:, None, :M]).any(axis=(1, 2))
    speed = np.linalg.norm(G.savgol_velocities(tips, float(traj.dt_s), cfg), axis=-1)
    return touching | (speed > moving_mps).any(axis=1)


def segment_starts(T: int, period: int) -> np.ndarray:
    """[T] int: the frame of the fresh observation each frame's prediction started from (frame
    0: itself)."""
    t = np.arange(T)
    return np.where(t == 0, 0, (t - 1) // period * period)


def material_reference(
    observed: np.ndarray,
    node_mask: np.ndarray,
    particles: np.ndarray,
    period: int,
    k: int = 8,
) -> np.ndarray:
    """[T, M, 3] where each node would be if it moved with the material since its segment's
    observation (module docstring); NaN for nodes absent at that observation."""
    from deformjax.pipeline.metrics import material_anchors  # NumPy only; no pipeline state

    T = observed.shape[0]
    starts = segment_starts(T, period)
    ref = np.array(observed, np.float64)
    for s in np.unique(starts):
        anchors = material_anchors(observed, node_mask, particles, k=k, frame=int(s))
        seg = np.flatnonzero(starts == s)
        ref[seg] = observed[s] + anchors[seg] - anchors[s]
    return ref


def rmse_per_frame(predicted, reference, node_mask, period: int) -> np.ndarray:
    """[T] RMSE (m) over the nodes present at each frame's observation and at the frame (and
    with a finite reference); frame 0 is 0."""
    starts = segment_starts(len(predicted), period)
    err2 = np.sum((np.asarray(predicted, np.float64) - reference) ** 2, axis=-1)
    scored = node_mask[starts] & node_mask & np.isfinite(err2)
    n = scored.sum(axis=1)
    out = np.sqrt(np.where(scored, err2, 0.0).sum(axis=1) / np.maximum(n, 1))
    out[0] = 0.0
    return out


def rmse_v0(traj: G.Trajectory, period: int) -> np.ndarray:
    """[T] RMSE (m) of v = 0 against the tracked nodes: every node held at its last observation."""
    M = int(traj.num_object)
    obs, mask = np.asarray(traj.positions[:, :M], np.float64), np.asarray(traj.node_mask[:, :M])
    return rmse_per_frame(obs[segment_starts(len(obs), period)], obs, mask, period)


def segment_horizons(rmse_m: np.ndarray, period: int, threshold_m: float = THRESHOLD_M):
    """Per segment: (start frame, frames after its observation until RMSE > threshold, or the
    segment's length when it never exceeds it)."""
    out = []
    for s in range(0, len(rmse_m) - 1, period):
        seg = np.asarray(rmse_m[s + 1 : s + period + 1])
        over = np.flatnonzero(~(seg <= threshold_m))  # NaN counts as exceeding
        out.append((s, int(over[0]) + 1 if len(over) else len(seg)))
    return out


def _phase_summary(model: list, v0: list, contact: list, period: int, suffix: str) -> dict:
    """Per phase, pooled over trajectories: mean RMSE, skill and mean segment horizon of the
    model and v = 0 (each list: one [T] array per trajectory)."""
    out = {}
    for phase in PHASES:
        want = phase == "contact"
        frames_m, frames_0, hor_m, hor_0 = [], [], [], []
        for r_m, r_0, c in zip(model, v0, contact, strict=True):
            sel = (c == want) & (np.arange(len(c)) > 0)
            frames_m.append(r_m[sel])
            frames_0.append(r_0[sel])
            for (s, h_m), (_, h_0) in zip(
                segment_horizons(r_m, period), segment_horizons(r_0, period), strict=True
            ):
                if c[s + 1 : s + period + 1].any() == want:
                    hor_m.append(h_m)
                    hor_0.append(h_0)
        fm, f0 = np.concatenate(frames_m), np.concatenate(frames_0)
        rm = float(np.mean(fm)) if fm.size else None
        r0 = float(np.mean(f0)) if f0.size else None
        out[phase] = {
            f"rmse{suffix}_m": rm,
            f"rmse{suffix}_v0_m": r0,
            f"skill{suffix}": (1.0 - rm / r0) if rm is not None and r0 else None,
            f"horizon{suffix}_1mm_frames": float(np.mean(hor_m)) if hor_m else None,
            f"horizon{suffix}_1mm_frames_v0": float(np.mean(hor_0)) if hor_0 else None,
            "frames": int(fm.size),
            "segments": len(hor_m),
        }
    return out


def score_rollouts(
    results,
    trajectories,
    period: int,
    cfg: G.GraphConfig = G.GraphConfig(),
    particles=None,
    k: int = 8,
) -> dict:
    """Contact / rest scores (module docstring) of rollouts ``results`` (``RolloutResult`` or
    predicted positions [T, M, 3]) of ``trajectories`` with a fresh observation every ``period``
    frames: ``{"contact": {...}, "rest": {...}, "period": period}``. With ``particles`` (one
    [T, P, 3] array per trajectory) each phase also holds ``rmse_material_m``,
    ``rmse_material_v0_m``, ``skill_material`` and ``horizon_material_1mm_frames(_v0)``."""
    model, v0, contact, model_mat, v0_mat = [], [], [], [], []
    for i, (res, traj) in enumerate(zip(results, trajectories, strict=True)):
        M = int(traj.num_object)
        pred = np.asarray(getattr(res, "positions", res), np.float64)
        obs = np.asarray(traj.positions[:, :M], np.float64)
        mask = np.asarray(traj.node_mask[:, :M], bool)
        still = obs[segment_starts(len(obs), period)]  # v = 0: the last observation
        model.append(rmse_per_frame(pred, obs, mask, period))
        v0.append(rmse_per_frame(still, obs, mask, period))
        contact.append(contact_frames(traj, cfg))
        if particles is not None:
            ref = material_reference(obs, mask, particles[i], period, k)
            model_mat.append(rmse_per_frame(pred, ref, mask, period))
            v0_mat.append(rmse_per_frame(still, ref, mask, period))
    out = _phase_summary(model, v0, contact, period, "")
    if particles is not None:
        mat = _phase_summary(model_mat, v0_mat, contact, period, "_material")
        for phase in PHASES:
            out[phase].update({k_: v for k_, v in mat[phase].items() if "material" in k_})
    out["period"] = int(period)
    return out

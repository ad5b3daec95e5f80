"""Soft-body solver: XPBD lattice constraints + global shape matching, jitted, ``lax.scan``.

Why this model. Each object is a structured particle lattice (:mod:`deformjax.sim.objects`).
Local elasticity comes from XPBD distance constraints (Macklin et al., "XPBD", 2016) between
every particle and its 26 lattice neighbours (13 offsets, so edges, face and body diagonals: the
diagonals resist shear and keep cells from collapsing); "small steps" (Macklin et al. 2019): many
substeps, one Jacobi iteration each, which is unconditionally stable for any compliance and
position-controlled fingers. Jacobi updates are dense array shifts of the lattice, so the step
vectorises with no index lists. A weak global shape-matching goal (Mueller et al., "Meshless
deformations based on shape matching", 2005, the rigid mode: the rest shape under the best
rotation, SVD polar decomposition) gives the slow, global restoring force that a Jacobi lattice
propagates only over many iterations, so a released object returns to its rest shape within
about a second. The inflatable ball and the stuffed toy add a global XPBD volume constraint
over the closed surface mesh (divergence theorem); foam has none (it loses volume when squeezed).

Contacts, all position-based and resolved every substep: the palm is the plane z = 0 with
Coulomb friction (tangential motion cancelled up to mu times the penetration); the six finger
links are kinematic oriented boxes (the hand is position-controlled, it does not yield):
a particle inside a box is pushed out through the face it entered by, and its tangential motion
relative to the finger is damped by friction. Fingers are interpolated linearly between frames.

Layout: :class:`SoftBodyState`, :class:`SolverParams`, :func:`make_params` (static lattice
data), :func:`substep`, and :func:`simulate_frames` (``lax.scan`` over frames, inner ``lax.scan``
over substeps; jitted, shapes static per object).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from deformjax.sim import hand as hand_mod
from deformjax.sim.objects import ObjectSpec, rest_positions, surface_triangles

GRAVITY_M_S2 = 9.81
# The 13 lattice offsets with a canonical sign: each undirected neighbour pair once.
OFFSETS = np.array(
    [
        (1, 0, 0),
        (0, 1, 0),
        (0, 0, 1),
        (1, 1, 0),
        (1, -1, 0),
        (1, 0, 1),
        (1, 0, -1),
        (0, 1, 1),
        (0, 1, -1),
        (1, 1, 1),
        (1, 1, -1),
        (1, -1, 1),
        (1, -1, -1),
    ]
)


class SoftBodyState(NamedTuple):
    """positions [P, 3] (m, world frame), velocities [P, 3] (m/s)."""

    positions: jax.Array
    velocities: jax.Array


class SolverParams(NamedTuple):
    """Static, per-object solver data (a pytree of arrays; shapes fixed per object).

    rest [P, 3]: stress-free positions; rest_lengths: tuple of 13 arrays, one per offset,
    shaped like that offset's pair grid; inv_count [P]: 1 / number of lattice constraints per
    particle (Jacobi averaging); triangles [F, 3]: closed surface; rest_volume_m3: scalar;
    scalars: edge compliance, volume compliance (<0 = off), damping (1/s), friction, shape-matching
    stiffness per substep, particle mass (kg).
    """

    rest: jax.Array
    rest_lengths: tuple
    inv_count: jax.Array
    triangles: jax.Array
    rest_volume_m3: jax.Array
    edge_compliance: jax.Array
    volume_compliance: jax.Array
    damping_per_s: jax.Array
    friction: jax.Array
    shape_stiffness: jax.Array
    particle_mass_kg: jax.Array


def _pair_slices(offset):
    a, b = [], []
    for d in offset:
        if d == 1:
            a.append(slice(0, -1))
            b.append(slice(1, None))
        elif d == -1:
            a.append(slice(1, None))
            b.append(slice(0, -1))
        else:
            a.append(slice(None))
            b.append(slice(None))
    return tuple(a), tuple(b)


def _pad_widths(sl, shape):
    pads = []
    for s, _ in zip(sl, shape, strict=True):
        if s.start == 1:
            pads.append((1, 0))
        elif s.stop == -1:
            pads.append((0, 1))
        else:
            pads.append((0, 0))
    return pads


def mesh_volume(x, triangles):
    """Enclosed volume (m^3) of the closed, outward-oriented triangle mesh (divergence theorem)."""
    a, b, c = x[triangles[:, 0]], x[triangles[:, 1]], x[triangles[:, 2]]
    return jnp.sum(jnp.einsum("fi,fi->f", a, jnp.cross(b, c))) / 6.0


# Per-substep shape-matching stiffness: the fraction of the way to the rigid goal per substep.
SHAPE_STIFFNESS = {
    "ball": 0.08,
    "large_sponge": 0.05,
    "small_sponge": 0.05,
    "towel": 0.03,
    "toy": 0.04,
}


def make_params(spec: ObjectSpec) -> SolverParams:
    """The solver data for one object (NumPy precomputation, then device arrays)."""
    rest = rest_positions(spec)  # [nx, ny, nz, 3]
    shape = rest.shape[:3]
    lengths, count = [], np.zeros(shape)
    for off in OFFSETS:
        sa, sb = _pair_slices(off)
        lengths.append(jnp.asarray(np.linalg.norm(rest[sa] - rest[sb], axis=-1), jnp.float32))
        ones = np.ones(rest[sa].shape[:3])
        count += np.pad(ones, _pad_widths(sa, shape)) + np.pad(ones, _pad_widths(sb, shape))
    tris = surface_triangles(spec.lattice)
    flat = rest.reshape(-1, 3)
    volume = float(mesh_volume(jnp.asarray(flat), jnp.asarray(tris)))
    m = spec.material
    mass = m.density_kg_m3 * volume / flat.shape[0]
    return SolverParams(
        rest=jnp.asarray(flat),
        rest_lengths=tuple(lengths),
        inv_count=jnp.asarray(1.0 / count.reshape(-1), jnp.float32),
        triangles=jnp.asarray(tris),
        rest_volume_m3=jnp.float32(volume),
        edge_compliance=jnp.float32(m.edge_compliance),
        volume_compliance=jnp.float32(-1.0 if m.volume_compliance is None else m.volume_compliance),
        damping_per_s=jnp.float32(m.damping_per_s),
        friction=jnp.float32(m.friction),
        shape_stiffness=jnp.float32(SHAPE_STIFFNESS[spec.name]),
        particle_mass_kg=jnp.float32(mass),
    )


def initial_state(params: SolverParams, lift_m: float = 5e-4) -> SoftBodyState:
    """The stress-free lattice just above the palm, at rest."""
    x = params.rest + jnp.array([0.0, 0.0, lift_m], jnp.float32)
    return SoftBodyState(x, jnp.zeros_like(x))


def _lattice_corrections(x, params: SolverParams, lattice, dt):
    """Summed XPBD distance-constraint corrections [P, 3] (one Jacobi sweep)."""
    g = x.reshape(*lattice, 3)
    w = 1.0 / params.particle_mass_kg
    alpha = params.edge_compliance / (dt * dt)
    total = jnp.zeros_like(g)
    for off, rest_len in zip(OFFSETS, params.rest_lengths, strict=True):
        sa, sb = _pair_slices(off)
        d = g[sa] - g[sb]
        dist = jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-18)
        c = dist - rest_len
        dlam = -c / (2 * w + alpha)
        corr = (w * dlam / dist)[..., None] * d
        total = total + jnp.pad(corr, _pad_widths(sa, lattice) + [(0, 0)])
        total = total - jnp.pad(corr, _pad_widths(sb, lattice) + [(0, 0)])
    return total.reshape(-1, 3)


def _polar_rotation(a, iterations: int = 8):
    """Rotation factor of a 3x3 matrix by Newton's polar iteration R <- (R + R^-T) / 2.

    Converges quadratically for a non-singular ``a`` and, unlike a LAPACK SVD call, fuses into
    a handful of elementwise ops (this runs every substep).
    """
    r = a / (jnp.sqrt(jnp.sum(a * a) / 3.0) + 1e-20)

    def body(_, r):
        cof = jnp.stack(
            [jnp.cross(r[:, 1], r[:, 2]), jnp.cross(r[:, 2], r[:, 0]), jnp.cross(r[:, 0], r[:, 1])],
            axis=1,
        )  # cofactor matrix
        det = jnp.sum(r[:, 0] * cof[:, 0])
        return 0.5 * (r + cof / det)  # R^-T = cof / det

    return jax.lax.fori_loop(0, iterations, body, r)


def _shape_matching_goal(x, rest):
    """Rigid shape-matching goal positions [P, 3] (Mueller 2005, Eq. 7: the rest shape under
    the rotation of the polar decomposition of A_pq, at the current centre of mass)."""
    c = jnp.mean(x, axis=0)
    q = rest - jnp.mean(rest, axis=0)
    apq = (x - c).T @ q
    r = _polar_rotation(apq)
    return q @ r.T + c


def _volume_correction(x, params: SolverParams, dt):
    """XPBD global volume constraint C = V - V0 (one projection); zero when switched off."""
    tris = params.triangles
    a, b, c = x[tris[:, 0]], x[tris[:, 1]], x[tris[:, 2]]
    vol = jnp.sum(jnp.einsum("fi,fi->f", a, jnp.cross(b, c))) / 6.0
    grad = jnp.zeros_like(x)
    grad = grad.at[tris[:, 0]].add(jnp.cross(b, c) / 6.0)
    grad = grad.at[tris[:, 1]].add(jnp.cross(c, a) / 6.0)
    grad = grad.at[tris[:, 2]].add(jnp.cross(a, b) / 6.0)
    w = 1.0 / params.particle_mass_kg
    alpha = jnp.maximum(params.volume_compliance, 0.0) / (dt * dt)
    dlam = -(vol - params.rest_volume_m3) / (w * jnp.sum(grad * grad) + alpha)
    on = params.volume_compliance >= 0.0
    return jnp.where(on, w * dlam, 0.0) * grad


def _box_push(x, x_prev, centres, rots, half, friction):
    """Push particles out of the kinematic link boxes; friction relative to the link motion.

    centres (now, one substep ago) [B, 3] each, rots (now, before) [B, 3, 3] (columns = local
    axes), half [B, 3]. All boxes are resolved at once from the same positions (Jacobi; links
    of one finger overlap only at their joint). Returns the new positions and, per box, whether
    any particle is within 1.5 mm of it (contact). Written per component on [B, P] arrays (no
    tiny matmuls), which XLA fuses into a few loops.
    """
    c, c_prev = centres
    r, r_prev = rots

    def to_local(p, c, r):
        d = [p[None, :, i] - c[:, i, None] for i in range(3)]
        return [
            d[0] * r[:, 0, k, None] + d[1] * r[:, 1, k, None] + d[2] * r[:, 2, k, None]
            for k in range(3)
        ]

    local = to_local(x, c, r)
    carried = to_local(x_prev, c_prev, r_prev)  # where it was, carried along with the link
    q = [jnp.abs(local[k]) - half[:, k, None] for k in range(3)]
    qmax = jnp.maximum(jnp.maximum(q[0], q[1]), q[2])
    inside = qmax < 0.0  # [B, P]
    # Exit through the face the particle came in by (the slab it was outside of one substep
    # ago, in the link's frame), not the nearest face: a fingertip poking a thin link into the
    # object must push material ahead of it, not squeeze it out sideways through the link.
    qp = [jnp.abs(carried[k]) - half[:, k, None] for k in range(3)]
    was_out = jnp.maximum(jnp.maximum(qp[0], qp[1]), qp[2]) > 0.0
    sel = [jnp.where(was_out, qp[k], q[k]) for k in range(3)]
    side = [jnp.where(was_out, jnp.sign(carried[k]), jnp.sign(local[k])) for k in range(3)]
    ax0 = sel[0] >= jnp.maximum(sel[1], sel[2])
    ax1 = ~ax0 & (sel[1] >= sel[2])
    axes = (ax0, ax1, ~ax0 & ~ax1)
    pen = sum(jnp.where(axes[k], half[:, k, None] - side[k] * local[k], 0.0) for k in range(3))
    slide = [jnp.where(axes[k], 0.0, local[k] - carried[k]) for k in range(3)]
    slide_len = jnp.sqrt(slide[0] ** 2 + slide[1] ** 2 + slide[2] ** 2) + 1e-12
    stick = jnp.minimum(1.0, friction * pen / slide_len)
    delta_local = [
        jnp.where(axes[k], side[k] * half[:, k, None] - local[k], -slide[k] * stick)
        for k in range(3)
    ]
    delta = jnp.stack(
        [sum(delta_local[k] * r[:, i, k, None] for k in range(3)) for i in range(3)], -1
    )
    x = x + jnp.sum(jnp.where(inside[..., None], delta, 0.0), axis=0)
    near = jnp.any(qmax < 1.5e-3, axis=-1)  # [B]
    return x, near


JACOBI_RELAXATION = 1.5


def substep(
    state: SoftBodyState,
    joints,
    joints_prev,
    params: SolverParams,
    lattice,
    dt,
    use_volume: bool = True,
    lattice_iterations: int = 3,
    hand: hand_mod.HandGeometry = hand_mod.HAND,
):
    """One XPBD substep with the hand at motor angles ``joints [4]`` (``joints_prev``: one
    substep before)."""
    x0, v = state
    v = v + dt * jnp.array([0.0, 0.0, -GRAVITY_M_S2], jnp.float32)
    x = x0 + dt * v
    x = jax.lax.fori_loop(
        0,
        lattice_iterations,
        lambda _, x: (
            x
            + _lattice_corrections(x, params, lattice, dt)
            * params.inv_count[:, None]
            * JACOBI_RELAXATION
        ),
        x,
    )
    if use_volume:
        x = x + _volume_correction(x, params, dt)
    x = x + params.shape_stiffness * (_shape_matching_goal(x, params.rest) - x)
    # Palm: the plane z = 0 with Coulomb friction.
    pen = jnp.maximum(-x[:, 2], 0.0)
    slide = (x - x0).at[:, 2].set(0.0)
    slide_len = jnp.linalg.norm(slide, axis=-1, keepdims=True) + 1e-12
    stick = jnp.minimum(1.0, params.friction * pen[:, None] / slide_len)
    x = jnp.where((pen > 0)[:, None], x - slide * stick, x).at[:, 2].max(0.0)
    # Fingers.
    c, r, h = hand_mod.finger_boxes(joints, hand)
    cp, rp, _ = hand_mod.finger_boxes(joints_prev, hand)
    x, near = _box_push(
        x,
        x0,
        (c.reshape(6, 3), cp.reshape(6, 3)),
        (r.reshape(6, 3, 3), rp.reshape(6, 3, 3)),
        jnp.tile(h, (3, 1)),
        params.friction,
    )
    v = (x - x0) / dt * jnp.exp(-params.damping_per_s * dt)
    contact = jnp.any(near.reshape(3, 2), axis=-1)
    return SoftBodyState(x, v), contact


@partial(
    jax.jit,
    static_argnames=("lattice", "substeps", "dt_s", "use_volume", "lattice_iterations", "hand"),
)
def simulate_frames(
    state: SoftBodyState,
    joints,
    joints_before,
    params: SolverParams,
    lattice: tuple[int, int, int],
    substeps: int = 10,
    dt_s: float = 1 / 30,
    use_volume: bool = True,
    lattice_iterations: int = 3,
    hand: hand_mod.HandGeometry = hand_mod.HAND,
):
    """Advance over frames: ``joints [T, 4]`` are the hand's motor angles at the end of each frame,
    ``joints_before [4]`` at the start of the first. Returns (final state, positions [T, P, 3],
    contact [T, 3] bool, true if a link of that finger is within 1.5 mm of a particle at any
    substep of the frame)."""
    dt = dt_s / substeps

    def frame(carry, j_end):
        st, j_start = carry

        def sub(c, k):
            st, jp = c
            a = (k + 1.0) / substeps
            j = j_start + a * (j_end - j_start)
            st, contact = substep(
                st, j, jp, params, lattice, dt, use_volume, lattice_iterations, hand
            )
            return (st, j), contact

        (st, _), contacts = jax.lax.scan(
            sub, (st, j_start), jnp.arange(substeps, dtype=jnp.float32)
        )
        return (st, j_end), (st.positions, jnp.any(contacts, axis=0))

    (state, _), (pos, contact) = jax.lax.scan(frame, (state, joints_before), joints)
    return state, pos, contact

"""The five non-rigid objects of thesis Table 3.1 as particle lattices, with their materials.

Every object is a structured hexahedral lattice of particles ``[nx, ny, nz]``: a box lattice mapped
onto the object's shape (identity for the sponges, a square-to-disk map for the cylinders, a
cube-to-sphere map for the ball). A structured lattice keeps the solver dense (neighbour
constraints are array shifts, no index lists) and gives the renderer a fixed, closed surface mesh
(the lattice's six faces).

Layout of this file: :class:`Material` (solver parameters), :class:`ObjectSpec` (shape, size,
lattice resolution, color, material), :data:`SPECS`/:data:`OBJECTS`, then the geometry helpers
:func:`rest_positions`, :func:`surface_triangles` and :func:`rest_sdf` (signed distance to the
stress-free shape, used by the hand to place its fingers).

World frame (used until the camera transform): origin at the palm centre on the palm surface,
z up; elongated objects lie with their long side along y, so the fingers squeeze across x.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OBJECTS: tuple[str, ...] = ("ball", "large_sponge", "small_sponge", "towel", "toy")


@dataclass(frozen=True)
class Material:
    """Solver parameters (XPBD, see :mod:`deformjax.sim.softbody`).

    edge_compliance: XPBD compliance of the lattice distance constraints (m/N; 0 = as stiff as
        the substeps allow). At these particle masses (~mg) every value below ~1 m/N is in the
        stiff limit, so the lattice is effectively inextensible for all five objects; how far a
        dent spreads and how fast the object recovers is set per object by the shape-matching
        stiffness (``softbody.SHAPE_STIFFNESS``), the volume term and the damping.
    volume_compliance: compliance of the global volume constraint (inverse bulk stiffness;
        ``None`` switches it off). Inflatable ball ~0, stuffed toy small, foam off (foam's
        Poisson ratio is near 0: it loses volume when squeezed).
    damping_per_s: velocity damping rate (1/s): textiles and foam dissipate quickly.
    friction: position-based Coulomb coefficient against the palm and the fingers (per substep,
        tangential motion is cancelled up to friction x penetration depth). Larger values lock
        the base of a released object in its squeezed footprint (no elastic recovery), so
        these stay small.
    density_kg_m3: bulk density (sets particle masses against gravity).
    """

    edge_compliance: float
    volume_compliance: float | None
    damping_per_s: float
    friction: float
    density_kg_m3: float


@dataclass(frozen=True)
class ObjectSpec:
    """One object of Table 3.1.

    shape: "sphere", "box" or "cylinder" (elliptic cylinder lying along y).
    size_m: (x, y, z) extent of the stress-free shape (for the sphere 2r in every axis).
    lattice: particle counts (nx, ny, nz).
    color_rgb: the object's color (uint8 RGB) the perception stage segments: the flat renderer's
        uniform color, and the base the texture modulates in brightness.
    flying_pixel_rate: fraction of depth-edge pixels that become flying pixels (towel: fibres).
    texture: the surface pattern the renderer paints (:mod:`deformjax.sim.texture`): "pores"
        (foam), "weave" (textile), "print" (printed fabric), "mottle" (printed plastic).
    """

    name: str
    shape: str
    size_m: tuple[float, float, float]
    lattice: tuple[int, int, int]
    color_rgb: tuple[int, int, int]
    material: Material
    flying_pixel_rate: float = 0.15
    description: str = ""
    texture: str = "pores"


SPECS: dict[str, ObjectSpec] = {
    "ball": ObjectSpec(
        "ball",
        "sphere",
        (0.10, 0.10, 0.10),
        (11, 11, 11),
        (220, 40, 30),
        Material(
            edge_compliance=2e-4,
            volume_compliance=0.0,
            damping_per_s=2.0,
            friction=0.15,
            density_kg_m3=60.0,
        ),
        description="inflatable plastic ball, r = 0.05 m: stiff skin, volume held by the air",
        texture="mottle",
    ),
    "large_sponge": ObjectSpec(
        "large_sponge",
        "box",
        (0.07, 0.12, 0.04),
        (11, 17, 7),
        (235, 205, 20),
        Material(
            edge_compliance=1e-3,
            volume_compliance=None,
            damping_per_s=6.0,
            friction=0.2,
            density_kg_m3=30.0,
        ),
        description="foam sponge 0.12 x 0.07 x 0.04 m (long side along y)",
    ),
    "small_sponge": ObjectSpec(
        "small_sponge",
        "box",
        (0.07, 0.07, 0.04),
        (11, 11, 7),
        (40, 175, 60),
        Material(
            edge_compliance=1e-3,
            volume_compliance=None,
            damping_per_s=6.0,
            friction=0.2,
            density_kg_m3=30.0,
        ),
        description="foam sponge 0.07 x 0.07 x 0.04 m",
    ),
    "towel": ObjectSpec(
        "towel",
        "cylinder",
        (0.05, 0.08, 0.03),
        (8, 12, 6),
        (70, 120, 170),
        Material(
            edge_compliance=3e-3,
            volume_compliance=2e-2,
            damping_per_s=12.0,
            friction=0.3,
            density_kg_m3=150.0,
        ),
        flying_pixel_rate=0.45,
        description="rolled textile towel 0.08 x 0.05 x 0.03 m (cylindrical wrap, axis along y)",
        texture="weave",
    ),
    "toy": ObjectSpec(
        "toy",
        "cylinder",
        (0.05, 0.09, 0.03),
        (8, 13, 6),
        (230, 90, 190),
        Material(
            edge_compliance=1.5e-3,
            volume_compliance=2e-3,
            damping_per_s=4.0,
            friction=0.2,
            density_kg_m3=80.0,
        ),
        description="stuffed toy 0.09 x 0.05 x 0.03 m (cylindrical, axis along y)",
        texture="print",
    ),
}


def get_spec(object_name: str) -> ObjectSpec:
    """The :class:`ObjectSpec` for ``object_name``; a clear error for an unknown name."""
    if object_name not in SPECS:
        raise ValueError(
            f"object_name={object_name!r} is not a known object; choose one of {', '.join(OBJECTS)}"
        )
    return SPECS[object_name]


def _unit_lattice(lattice: tuple[int, int, int]) -> np.ndarray:
    axes = [np.linspace(-1.0, 1.0, n) for n in lattice]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)  # [nx, ny, nz, 3]


def shape_map(spec: ObjectSpec, unit: np.ndarray) -> np.ndarray:
    """Unit-lattice coordinates [..., 3] (each in [-1, 1]) -> stress-free world points [..., 3] (m).

    Box: the identity, scaled. Cylinder: each (x, z) cross-section is the square mapped to an
    ellipse with the area-friendly map (u sqrt(1 - w^2/2), w sqrt(1 - u^2/2)). Sphere: the cube
    mapped to the ball with the analogous 3-D map, so the lattice's faces are the sphere. The
    renderer's texture atlas uses the same map, so a texel and a particle agree on where they
    sit in the object.
    """
    u = np.asarray(unit, np.float64)
    a, b, c = u[..., 0], u[..., 1], u[..., 2]
    half = np.asarray(spec.size_m) / 2.0
    if spec.shape == "box":
        m = u
    elif spec.shape == "cylinder":
        m = np.stack([a * np.sqrt(1 - c**2 / 2), b, c * np.sqrt(1 - a**2 / 2)], axis=-1)
    elif spec.shape == "sphere":
        m = np.stack(
            [
                a * np.sqrt(1 - b**2 / 2 - c**2 / 2 + b**2 * c**2 / 3),
                b * np.sqrt(1 - c**2 / 2 - a**2 / 2 + c**2 * a**2 / 3),
                c * np.sqrt(1 - a**2 / 2 - b**2 / 2 + a**2 * b**2 / 3),
            ],
            axis=-1,
        )
    else:  # pragma: no cover - specs are fixed above
        raise ValueError(f"unknown shape {spec.shape!r}")
    x = m * half
    x[..., 2] += half[2]
    return x


def rest_positions(spec: ObjectSpec) -> np.ndarray:
    """Stress-free particle positions [nx, ny, nz, 3] (world frame, m), bottom on z = 0: the
    regular unit lattice through :func:`shape_map`."""
    return shape_map(spec, _unit_lattice(spec.lattice)).astype(np.float32)


def surface_triangles(lattice: tuple[int, int, int]) -> np.ndarray:
    """Outward-oriented triangles [F, 3] over the lattice's six faces (flat particle indices)."""
    nx, ny, nz = lattice
    idx = np.arange(nx * ny * nz).reshape(nx, ny, nz)
    tris = []

    def quads(face: np.ndarray, flip: bool) -> None:
        # face [n0, n1] of indices; quad (i,j),(i+1,j),(i+1,j+1),(i,j+1)
        a = face[:-1, :-1].ravel()
        b = face[1:, :-1].ravel()
        c = face[1:, 1:].ravel()
        d = face[:-1, 1:].ravel()
        t = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
        tris.append(t[:, ::-1] if flip else t)

    # Orientation: (axis0, axis1) of the face with normal = axis0 x axis1 pointing outwards.
    quads(idx[:, :, -1], False)  # +z: x, y -> +z
    quads(idx[:, :, 0], True)  # -z
    quads(idx[-1, :, :], False)  # +x: y, z -> +x
    quads(idx[0, :, :], True)  # -x
    quads(idx[:, 0, :], False)  # -y: x, z -> -y
    quads(idx[:, -1, :], True)  # +y
    return np.concatenate(tris).astype(np.int32)


def surface_particle_mask(lattice: tuple[int, int, int]) -> np.ndarray:
    """[P] bool: particles on the lattice boundary (the rendered surface's vertices)."""
    m = np.zeros(lattice, bool)
    m[0], m[-1], m[:, 0], m[:, -1], m[:, :, 0], m[:, :, -1] = True, True, True, True, True, True
    return m.ravel()


def rest_sdf(spec: ObjectSpec, points: np.ndarray) -> np.ndarray:
    """Signed distance (m, negative inside) of world points [..., 3] to the stress-free shape.

    Exact for the box and the sphere; for the elliptic cylinder the cross-section distance is
    the usual scaled approximation (good to a few per cent near the surface, which is all the
    finger placement needs).
    """
    half = np.asarray(spec.size_m) / 2.0
    p = np.asarray(points, np.float64) - np.array([0.0, 0.0, half[2]])
    if spec.shape == "sphere":
        return np.linalg.norm(p, axis=-1) - half[0]
    if spec.shape == "box":
        q = np.abs(p) - half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        return outside + np.minimum(q.max(axis=-1), 0.0)
    # Elliptic cylinder along y, semi-axes half[0] (x) and half[2] (z).
    k = np.sqrt((p[..., 0] / half[0]) ** 2 + (p[..., 2] / half[2]) ** 2)
    radial = (k - 1.0) * np.minimum(half[0], half[2])
    cap = np.abs(p[..., 1]) - half[1]
    q = np.stack([radial, cap], -1)
    return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)

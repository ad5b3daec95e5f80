"""Surface textures fixed to the material: a texture atlas over the object lattice's faces.

A rendered pixel's colour must be a function of the material point it shows, so that optical
flow on rendered frames measures the material's motion, as it does on real recordings (foam
pores, a towel's weave, a toy's printed fabric). The surface mesh is the lattice's boundary
(:func:`deformjax.sim.objects.surface_triangles`, the bottom face left out: it lies on the palm),
and each lattice face carries its own texture image, indexed by the face's two unit-lattice
coordinates. Every triangle corner gets the texture coordinate of its particle at rest, fixed
for the whole trajectory; the renderer interpolates them with perspective-correct barycentric
weights over the deformed triangle, so the texture is carried, stretched and rotated with the
particles.

The images are painted in NumPy once per object: each texel is mapped to its rest point
(:func:`deformjax.sim.objects.shape_map`) and a solid pattern of that point gives its colour, so
the texture is continuous across the faces' shared edges (a solid texture, sampled on the
surface). Patterns (``ObjectSpec.texture``), all modulating the object's own colour in
brightness (its hue stays, as the colour segmentation expects):

* ``"pores"`` (sponges): dark pores, about 1-2 mm across, in smooth value noise (thresholded),
  over a faint mottle and grain.
* ``"weave"`` (towel): a plain weave of 1.7 mm threads in the curved surface's own coordinates
  (arc length around the roll, length along it), each thread a little brighter or darker than
  the next, with fibre fuzz.
* ``"print"`` (toy): a knit ground with scattered printed dots of two sizes and shades.
* ``"mottle"`` (ball): printed plastic, a smooth mottle at two scales; glossy.

Besides colour each texel has a gloss (specular strength, 0-1); the renderer's lighting
(Lambert + Blinn-Phong, :mod:`deformjax.sim.render`) reads it. Per object the triangles also get
a smoothing group: normals are averaged over a group's triangles at each vertex, so a box keeps
its sharp edges and a sphere or a roll is shaded smooth.

Departure from a texture-mapping pipeline: the atlas texels are point samples of the pattern at
0.3 mm, the pattern's finest features (grain, fuzz) are 0.5-0.6 mm noise cells, and the renderer
samples the atlas bilinearly once per pixel (about 0.6 mm on the object): no mip-mapping, so the
finest grain aliases a little, as a camera's own sensor noise would hide.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from deformjax.sim.objects import ObjectSpec, shape_map, surface_triangles

TEXEL_M = 0.3e-3
# The lattice's faces in the order of ``surface_triangles``: (normal axis, side, in-plane axis of
# the face grid's rows, in-plane axis of its columns).
FACES = ((2, 1, 0, 1), (2, -1, 0, 1), (0, 1, 1, 2), (0, -1, 1, 2), (1, -1, 0, 2), (1, 1, 0, 2))
BOTTOM_FACE = 1  # -z: on the palm, never rendered
SHININESS = {"pores": 8.0, "weave": 6.0, "print": 10.0, "mottle": 40.0}


class SurfaceMaterial(NamedTuple):
    """What the renderer needs to paint an object (NumPy arrays, F rendered triangles).

    triangles [F, 3] int32 (particle ids, outward-oriented); corner_uv [F, 3, 2] float32 texel
    coordinates (column, row) of each corner in its face's image; face [F] int32 (atlas image);
    group [F] int32 (smoothing group, < number of faces); atlas [K, Ht, Wt, 4] float32: colour
    (0-255, as lit by white light of unit strength) and gloss (0-1), each face's image in its
    top-left corner, edge-padded; shininess: the Blinn-Phong exponent.
    """

    triangles: np.ndarray
    corner_uv: np.ndarray
    face: np.ndarray
    group: np.ndarray
    atlas: np.ndarray
    shininess: float


def _face_grid_shape(spec: ObjectSpec, face: tuple[int, int, int, int]) -> tuple[int, int]:
    """Texels (rows, columns) of a face image: its rest arc lengths along the two grid axes
    (measured on the face's centre lines through ``shape_map``) over ``TEXEL_M``."""
    axis, side, a0, a1 = face
    t = np.linspace(-1.0, 1.0, 129)
    sizes = []
    for along in (a0, a1):
        u = np.zeros((t.size, 3))
        u[:, axis] = side
        u[:, along] = t
        p = shape_map(spec, u)
        sizes.append(int(np.ceil(np.linalg.norm(np.diff(p, axis=0), axis=1).sum() / TEXEL_M)) + 1)
    return sizes[0], sizes[1]


def _value_noise(rng: np.random.Generator, x: np.ndarray, cell_m: float, spec: ObjectSpec):
    """Smooth random field (unit variance) at rest points x [..., 3]: a cubic spline through
    Gaussian values on a ``cell_m`` grid over the object's rest box."""
    from scipy.ndimage import map_coordinates

    half = np.asarray(spec.size_m) / 2
    lo = np.array([-half[0], -half[1], 0.0]) - 2 * cell_m
    n = np.ceil((2 * half + 4 * cell_m) / cell_m).astype(int) + 1
    grid = rng.standard_normal(n)
    coords = ((x.reshape(-1, 3) - lo) / cell_m).T
    v = map_coordinates(grid, coords, order=3, mode="nearest")
    return ((v - v.mean()) / (v.std() + 1e-12)).reshape(x.shape[:-1])


def _surface_coords(spec: ObjectSpec, x: np.ndarray, face: int) -> np.ndarray:
    """2-D surface coordinates (m) [..., 2] of rest points on a face: for the roll's curved side
    (cylinder +z, +x, -x faces) arc length around the axis and length along it, one chart for
    the whole side; elsewhere the face's two in-plane world coordinates."""
    _, _, a0, a1 = FACES[face]
    if spec.shape == "cylinder" and face in (0, 2, 3):
        hx, hz = spec.size_m[0] / 2, spec.size_m[2] / 2
        theta = np.arctan2(x[..., 0] / hx, (x[..., 2] - hz) / hz)
        return np.stack([theta * np.sqrt((hx**2 + hz**2) / 2), x[..., 1]], -1)
    return np.stack([x[..., a0], x[..., a1]], -1)


def _pattern(spec: ObjectSpec, x: np.ndarray, st: np.ndarray, seed: int):
    """Brightness factor [...] and gloss [...] of the object's pattern at rest points x [..., 3]
    with surface coordinates st [..., 2] (see the module docstring)."""
    rng = np.random.default_rng(seed)
    kind = spec.texture
    if kind == "pores":
        pores = np.clip((_value_noise(rng, x, 1.1e-3, spec) - 0.7) / 0.5, 0.0, 1.0)
        mottle = _value_noise(rng, x, 5e-3, spec)
        grain = _value_noise(rng, x, 0.6e-3, spec)
        shade = (1.0 + 0.08 * mottle + 0.06 * grain) * (1.0 - 0.6 * pores)
        return shade, 0.05 * (1.0 - pores)
    if kind == "weave":
        period = 1.7e-3
        f = st / period
        i = np.floor(f).astype(np.int64)
        frac = f - i
        thread = 1.0 + 0.12 * rng.standard_normal((2, 4096))  # per-thread brightness
        warp_on_top = (i[..., 0] + i[..., 1]) % 2 == 0
        # The top thread runs along one coordinate; its cross-section shades across the other.
        profile = np.where(warp_on_top, np.sin(np.pi * frac[..., 1]), np.sin(np.pi * frac[..., 0]))
        bright = np.where(warp_on_top, thread[0][i[..., 1] % 4096], thread[1][i[..., 0] % 4096])
        fuzz = _value_noise(rng, x, 0.5e-3, spec)
        shade = (0.6 + 0.4 * profile) * bright * (1.0 + 0.06 * fuzz)
        return shade, np.full(shade.shape, 0.02)
    if kind == "print":
        from scipy.spatial import cKDTree

        knit = _value_noise(rng, x, 0.5e-3, spec)
        shade = 1.0 + 0.1 * knit
        half = np.asarray(spec.size_m) / 2
        for radius, n, factor in ((2.2e-3, 900, 0.55), (1.2e-3, 5000, 0.75)):
            centres = rng.uniform(
                [-half[0], -half[1], 0.0], [half[0], half[1], 2 * half[2]], (n, 3)
            )
            dist, _ = cKDTree(centres).query(x.reshape(-1, 3))
            dot = np.clip((radius - dist.reshape(x.shape[:-1])) / 0.4e-3, 0.0, 1.0)
            shade = shade * (1.0 - (1.0 - factor) * dot)
        return shade, np.full(shade.shape, 0.06)
    if kind == "mottle":
        fine = _value_noise(rng, x, 2.2e-3, spec)
        coarse = _value_noise(rng, x, 8e-3, spec)
        shade = 1.0 + 0.16 * fine + 0.08 * coarse
        return shade, np.full(shade.shape, 0.5)
    raise ValueError(
        f"{spec.name}: texture {kind!r} is not known; choose pores, weave, print or mottle"
    )


def surface_material(spec: ObjectSpec, seed: int = 7) -> SurfaceMaterial:
    """The rendered surface of ``spec``'s lattice with its texture (the pattern's random draws
    from ``seed``: fixed per object, so every trajectory shows the same object)."""
    lattice = spec.lattice
    tris = surface_triangles(lattice)
    per_face = [
        2 * (lattice[a0] - 1) * (lattice[a1] - 1) for _, _, a0, a1 in FACES
    ]  # triangle counts, in order
    starts = np.concatenate([[0], np.cumsum(per_face)])
    shapes = [_face_grid_shape(spec, f) for f in FACES]
    rendered = [k for k in range(len(FACES)) if k != BOTTOM_FACE]
    h_max = max(shapes[k][1] for k in rendered)
    w_max = max(shapes[k][0] for k in rendered)
    atlas = np.zeros((len(rendered), h_max, w_max, 4), np.float32)
    out_tris, out_uv, out_face, out_group = [], [], [], []
    unit = np.stack(
        np.meshgrid(*[np.linspace(-1.0, 1.0, n) for n in lattice], indexing="ij"), -1
    ).reshape(-1, 3)
    base = np.asarray(spec.color_rgb, np.float64)
    for k_out, k in enumerate(rendered):
        axis, side, a0, a1 = FACES[k]
        n_cols, n_rows = shapes[k]
        # The face image: column = grid axis a0, row = grid axis a1.
        u = np.zeros((n_rows, n_cols, 3))
        u[..., axis] = side
        u[..., a0] = np.linspace(-1.0, 1.0, n_cols)[None, :]
        u[..., a1] = np.linspace(-1.0, 1.0, n_rows)[:, None]
        x = shape_map(spec, u)
        shade, gloss = _pattern(spec, x, _surface_coords(spec, x, k), seed)
        img = np.concatenate([np.clip(base * shade[..., None], 0, 255), gloss[..., None]], -1)
        atlas[k_out] = np.pad(img, ((0, h_max - n_rows), (0, w_max - n_cols), (0, 0)), "edge")
        t = tris[starts[k] : starts[k + 1]]
        corner = unit[t]  # [f, 3, 3] unit coordinates of the corners
        out_tris.append(t)
        out_uv.append(
            np.stack(
                [
                    (corner[..., a0] + 1) / 2 * (n_cols - 1),
                    (corner[..., a1] + 1) / 2 * (n_rows - 1),
                ],
                -1,
            )
        )
        out_face.append(np.full(len(t), k_out))
        out_group.append(np.full(len(t), _smoothing_group(spec, k_out, k)))
    return SurfaceMaterial(
        np.concatenate(out_tris).astype(np.int32),
        np.concatenate(out_uv).astype(np.float32),
        np.concatenate(out_face).astype(np.int32),
        np.concatenate(out_group).astype(np.int32),
        atlas,
        SHININESS[spec.texture],
    )


def _smoothing_group(spec: ObjectSpec, k_out: int, k: int) -> int:
    """Sphere: one group (its faces meet smoothly); roll: the curved side (+z, +x, -x) is one
    group, each end cap its own; box: one group per face (sharp edges)."""
    if spec.shape == "sphere":
        return 0
    if spec.shape == "cylinder" and k in (0, 2, 3):
        return 0
    return k_out

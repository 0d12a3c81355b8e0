"""The phantom's true anatomical surface: a fine triangle mesh in CT millimetres.

The true surface is the zero level of the anatomy's signed distance
(:meth:`.anatomy.Anatomy.distance`: the tissue-air boundary seen from the cavity,
with enclosed air pockets filled) plus the thin membranes, meshed explicitly at
their true thickness. The signed distance is meshed by marching cubes
(scikit-image, Lewiner) on a fine grid aligned with the CT volume, block by
block: blocks whose centre is far from the surface are skipped, so a 0.3-0.5 mm
grid over the whole field of view stays cheap. Every triangle carries the
:class:`~.materials.Material` of the nearest organ. The endoscope is not part of
the surface.

Files: binary little-endian PLY with double-precision vertices (CT frame, LPS,
mm) and a per-face ``material`` property (uchar); trimesh, Open3D and MeshLab
read it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
from skimage.measure import marching_cubes

from ..errors import InputError
from ..outputs import atomic_file
from ..render import SurfaceScene
from .materials import Material

_BLOCK = 32  # cells per block edge


@dataclass(frozen=True, eq=False)
class Grid:
    """A regular grid in CT millimetres: ``p = origin + direction @ (spacing * index)``.

    Attributes
    ----------
    origin : (3,) ndarray
        Position of index (0, 0, 0), mm.
    direction : (3, 3) ndarray
        Columns are the directions of the index axes i, j, k (a rotation).
    spacing : (3,) ndarray
        Sample spacing along i, j, k, mm.
    size : (3,) tuple of int
        Number of samples along i, j, k.
    """

    origin: np.ndarray
    direction: np.ndarray
    spacing: np.ndarray
    size: tuple

    def points(self, index) -> np.ndarray:
        """CT points of (fractional) indices (N, 3) in (i, j, k) order."""
        index = np.asarray(index, dtype=np.float64).reshape(-1, 3)
        return self.origin + (index * self.spacing) @ self.direction.T

    def block_points(self, start, shape) -> np.ndarray:
        """CT points of the sub-grid starting at ``start`` with ``shape`` samples, as
        (shape[0] * shape[1] * shape[2], 3), index order i slowest."""
        axes = [np.arange(s, s + n, dtype=np.float64) * h for s, n, h in zip(start, shape, self.spacing)]
        ii, jj, kk = np.meshgrid(*axes, indexing="ij")
        local = np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1)
        return self.origin + local @ self.direction.T

    @property
    def extent(self) -> np.ndarray:
        return self.spacing * (np.asarray(self.size) - 1)

    def resampled(self, spacing_mm: float) -> Grid:
        """A grid over the same box with isotropic ``spacing_mm``."""
        n = np.ceil(self.extent / spacing_mm).astype(int) + 1
        return Grid(self.origin, self.direction, np.full(3, float(spacing_mm)), tuple(int(v) for v in n))


@dataclass(frozen=True, eq=False)
class TrueSurface:
    """A triangle mesh in CT millimetres with a material per triangle.

    Attributes
    ----------
    vertices : (N, 3) ndarray of float64
    triangles : (M, 3) ndarray of int64
        Counter-clockwise seen from outside the tissue (normals point into air).
    materials : (M,) ndarray of uint8
        :class:`~.materials.Material` codes.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    materials: np.ndarray

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    def scene(self, source: str = "true surface") -> SurfaceScene:
        """An Open3D ray-casting scene of this surface (the foundation's renderer);
        ``source`` names it in error messages."""
        return SurfaceScene(self.vertices, self.triangles, source=source)

    def write_ply(self, path, force: bool = True) -> None:
        """Write binary PLY: double vertices, int32 indices, uchar ``material`` per face."""
        n, m = len(self.vertices), len(self.triangles)
        header = (
            "ply\nformat binary_little_endian 1.0\n"
            "comment servct-reg phantom true surface, CT (LPS) millimetres\n"
            f"element vertex {n}\nproperty double x\nproperty double y\nproperty double z\n"
            f"element face {m}\nproperty list uchar int vertex_indices\nproperty uchar material\n"
            "end_header\n"
        ).encode("ascii")
        faces = np.zeros(m, dtype=[("n", "u1"), ("v", "<i4", (3,)), ("material", "u1")])
        faces["n"] = 3
        faces["v"] = self.triangles
        faces["material"] = self.materials
        with atomic_file(path, force=force) as tmp:
            with open(tmp, "wb") as fh:
                fh.write(header)
                fh.write(np.ascontiguousarray(self.vertices, dtype="<f8").tobytes())
                fh.write(faces.tobytes())

    @classmethod
    def read_ply(cls, path) -> TrueSurface:
        """Read a surface written by :meth:`write_ply` (through trimesh's PLY reader)."""
        import trimesh

        path = Path(path)
        try:
            mesh = trimesh.load(path, file_type="ply", process=False, force="mesh")
            raw = mesh.metadata["_ply_raw"]["face"]["data"]
            materials = np.asarray(raw["material"], dtype=np.uint8).reshape(-1)
        except (OSError, KeyError, ValueError, IndexError, TypeError) as exc:
            raise InputError(path, f"cannot read the true surface ({exc})") from None
        if len(materials) != len(mesh.faces):
            raise InputError(path, "material count does not match the face count")
        return cls(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64), materials)


def _merge(vertices_index, triangles):
    """Weld vertices that blocks share on their common faces (exactly equal up
    to float rounding), drop triangles that collapse."""
    keys = np.round(vertices_index * 1e4).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    triangles = inverse[triangles]
    a, b, c = triangles.T
    ok = (a != b) & (b != c) & (a != c)
    return vertices_index[first], triangles[ok]


def _upsample_linear(values, factor: int, shape) -> np.ndarray:
    """Trilinear interpolation of ``values`` (a lattice every ``factor`` samples)
    onto the first ``shape`` fine samples, one axis at a time."""
    out = values
    for axis, n in enumerate(shape):
        x = np.arange(n, dtype=np.float64) / factor
        i0 = np.minimum(np.floor(x).astype(np.intp), values.shape[axis] - 2)
        w = (x - i0).reshape((-1,) + (1,) * (2 - axis))
        out = np.take(out, i0, axis=axis) * (1.0 - w) + np.take(out, i0 + 1, axis=axis) * w
    return out


def sample_block(distance, grid: Grid, start, shape, block: int, coarse: int = 4, lipschitz: float = 1.5):
    """Values of ``distance`` on one block, exact only near the zero level.

    The block is first sampled every ``coarse`` samples; fine samples whose
    trilinear estimate is farther from zero than the estimate's worst error
    (for a 1-Lipschitz function, half the coarse cell diagonal; times
    ``lipschitz`` for safety) plus one fine cell get the estimate, which has
    the right sign there, and the rest are evaluated exactly. Marching cubes
    sees a sign change only between exact samples.

    Returns
    -------
    (shape) ndarray or None
        None when the whole block is far from the surface.
    """
    n_coarse = block // coarse + 1
    idx = np.arange(n_coarse) * coarse
    ci, cj, ck = np.meshgrid(idx, idx, idx, indexing="ij")
    c_index = np.stack([ci.ravel(), cj.ravel(), ck.ravel()], axis=1) + start
    c_values = distance(grid.points(c_index)).reshape((n_coarse,) * 3)
    fine_diag = float(np.linalg.norm(grid.spacing))
    threshold = lipschitz * 0.5 * coarse * fine_diag + fine_diag
    if np.all(c_values > threshold) or np.all(c_values < -threshold):
        return None
    estimate = _upsample_linear(c_values, coarse, shape)
    near = np.abs(estimate) <= threshold
    if np.any(near):
        ii, jj, kk = np.nonzero(near)
        points = grid.points(np.stack([ii, jj, kk], axis=1) + start)
        estimate[near] = distance(points)
    return estimate


def _mesh_block(distance, grid: Grid, block: int, start):
    """Marching cubes of one block (vertices in grid indices, triangles), or None
    when the block has no zero level."""
    shape = np.minimum(block + 1, np.asarray(grid.size) - start)
    if np.any(shape < 2):
        return None
    values = sample_block(distance, grid, start, shape, block)
    if values is None or not (values.min() < 0.0 < values.max()):
        return None
    v, f, _, _ = marching_cubes(values, level=0.0, allow_degenerate=False)
    return v + start, f


def mesh_distance_field(distance, grid: Grid, block: int = _BLOCK, mapper=map):
    """Marching cubes of a signed distance over ``grid``, block by block.

    Parameters
    ----------
    distance : callable
        ``distance(points_ct (N, 3)) -> (N,)``, negative inside; about a true
        distance near the surface (within a factor 1.5), so that blocks and
        samples far from the zero level can be skipped safely.
    grid : Grid
    block : int
        Cells per block edge (a multiple of 4).
    mapper : callable
        ``mapper(function, items)`` yielding ``function(item)`` in order (the
        builtin ``map``, or a process pool's, with a picklable ``distance``):
        blocks are independent, so the mesh is the same either way.

    Returns
    -------
    vertices : (N, 3) ndarray, CT mm
    triangles : (M, 3) ndarray of int64, normals towards positive distance
    """
    size = np.asarray(grid.size)
    starts = [np.arange(0, max(n - 1, 1), block) for n in size]
    si, sj, sk = np.meshgrid(*starts, indexing="ij")
    starts = np.stack([si.ravel(), sj.ravel(), sk.ravel()], axis=1)
    centres = grid.points(starts + block / 2.0)
    half_diag = 0.5 * block * np.linalg.norm(grid.spacing)
    near = np.abs(distance(centres)) <= 1.5 * half_diag + 1.0
    verts, tris = [], []
    n_verts = 0
    for part in mapper(partial(_mesh_block, distance, grid, block), list(starts[near])):
        if part is None:
            continue
        v, f = part
        verts.append(v)
        tris.append(f + n_verts)
        n_verts += len(v)
    if not verts:
        raise RuntimeError("the distance field has no zero level inside the grid")
    vertices_index, triangles = _merge(np.concatenate(verts), np.concatenate(tris))
    vertices = grid.points(vertices_index)
    # Orient every triangle so that its normal points towards increasing distance.
    centroid = vertices[triangles].mean(axis=1)
    v0 = vertices[triangles[:, 0]]
    normal = np.cross(vertices[triangles[:, 1]] - v0, vertices[triangles[:, 2]] - v0)
    step = 0.25 * float(np.min(grid.spacing))
    unit = normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    probe = np.random.default_rng(0).choice(len(triangles), size=min(len(triangles), 2000), replace=False)
    gradient = distance(centroid[probe] + step * unit[probe]) - distance(centroid[probe] - step * unit[probe])
    if np.median(gradient) < 0:  # marching cubes is consistent; one global flip suffices
        triangles = triangles[:, ::-1]
    return vertices, triangles.astype(np.int64)


def sheet_mesh(sheet, rings: int, sectors: int):
    """A closed thin shell for a membrane :class:`~.shapes.Sheet` at its true thickness.

    Returns
    -------
    vertices : (N, 3) ndarray
    triangles : (M, 3) ndarray, normals pointing out of the sheet
    """
    a1, a2 = sheet.half_angles
    r = np.linspace(0.0, 1.0, rings + 1)[1:]
    phi = np.linspace(0.0, 2 * np.pi, sectors, endpoint=False)
    rr, pp = np.meshgrid(r, phi, indexing="ij")
    t1 = np.concatenate([[0.0], (rr * a1 * np.cos(pp)).ravel()])
    t2 = np.concatenate([[0.0], (rr * a2 * np.sin(pp)).ravel()])
    half = 0.5 * sheet.thickness_at(t1, t2)
    outer = sheet.point(t1, t2, half)
    inner = sheet.point(t1, t2, -half)
    n = len(t1)

    def ring_index(i, j):  # vertex of ring i (0-based), sector j
        return 1 + i * sectors + (j % sectors)

    faces = []
    j = np.arange(sectors)
    faces.append(np.stack([np.zeros(sectors, dtype=np.int64), ring_index(0, j), ring_index(0, j + 1)], axis=1))
    for i in range(rings - 1):
        a, b = ring_index(i, j), ring_index(i, j + 1)
        c, d = ring_index(i + 1, j), ring_index(i + 1, j + 1)
        faces.append(np.stack([a, c, d], axis=1))
        faces.append(np.stack([a, d, b], axis=1))
    top = np.concatenate(faces)
    a, b = ring_index(rings - 1, j), ring_index(rings - 1, j + 1)
    rim = np.concatenate([np.stack([a, a + n, b + n], axis=1), np.stack([a, b + n, b], axis=1)])
    triangles = np.concatenate([top, top[:, ::-1] + n, rim])
    vertices = np.concatenate([outer, inner])
    # Orient outwards: the outer layer's normals point away from the sphere centre.
    tri = vertices[top[:1]]
    normal = np.cross(tri[0, 1] - tri[0, 0], tri[0, 2] - tri[0, 0])
    if normal @ (tri[0].mean(axis=0) - sheet.centre) < 0:
        triangles = triangles[:, ::-1]
    return vertices, triangles


def anatomy_distance(anatomy, fascia: bool, points) -> np.ndarray:
    """The anatomy's signed distance (:meth:`.anatomy.Anatomy.distance`) alone: a
    picklable ``distance`` for :func:`mesh_distance_field` through ``functools.partial``."""
    return anatomy.distance(points, fascia=fascia)[0]


def true_surface(anatomy, grid: Grid, spacing_mm: float, fascia: bool, mapper=map) -> TrueSurface:
    """The true surface of ``anatomy`` over the field of view of ``grid``.

    Parameters
    ----------
    anatomy : Anatomy
    grid : Grid
        The CT volume's grid (the surface covers its box).
    spacing_mm : float
        Marching-cubes sample spacing (0.3-0.5 mm; the surface's deviation
        from the exact level set is far below that).
    fascia : bool
        Whether the kidney fascia is present in this frame.
    mapper : callable
        How the marching-cubes blocks are mapped (see :func:`mesh_distance_field`).

    Returns
    -------
    TrueSurface
    """
    fine = grid.resampled(spacing_mm)
    vertices, triangles = mesh_distance_field(partial(anatomy_distance, anatomy, fascia), fine, mapper=mapper)
    _, nearest = anatomy.distance(vertices[triangles].mean(axis=1), fascia=fascia)
    materials = anatomy.materials_of(nearest, fascia)
    parts_v, parts_t, parts_m = [vertices], [triangles], [materials]
    offset = len(vertices)
    for membrane in anatomy.membranes:
        sheet = membrane.sheet
        # Smooth sheets: about 1 mm steps resolve their curvature and thickness waves.
        span = sheet.radius * max(sheet.half_angles)
        rings = max(int(np.ceil(span / max(2.0 * spacing_mm, 1.0))), 8)
        v, t = sheet_mesh(sheet, rings, 4 * rings)
        parts_v.append(anatomy.to_ct(v))
        parts_t.append(t + offset)
        parts_m.append(np.full(len(t), int(Material.MEMBRANE), dtype=np.uint8))
        offset += len(v)
    return TrueSurface(np.concatenate(parts_v), np.concatenate(parts_t).astype(np.int64), np.concatenate(parts_m))

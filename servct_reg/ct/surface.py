"""The tissue-air surface of a CT as a triangle mesh in CT millimetres (paper section 2.3).

The surface is the iso-surface of the CT at the tissue threshold, restricted to
the segmentation: where the mask and the threshold disagree (filled cavities,
hand edits, the endoscope and its halo, dropped components), the voxel value is
replaced by the typical tissue or air value on the mask's side, so the surface
follows the CT's partial-volume profile to a fraction of a voxel where the
threshold is right and the mask's voxel boundary where a human corrected it.

Speed. Full-resolution marching cubes of a 512x512x300 torso gives ~1.5 M
triangles, and quadric decimation of those is what takes the time (~20 us per
collapse). The default route meshes on the grid of every second voxel
(``step_size=2``, ~4x fewer triangles) and then moves every vertex, along the
grid line it lies on, to the crossing of the *full-resolution* field on that
line: exactly where full-resolution marching cubes would have put a vertex.
Structures thinner than two voxels (membranes, narrow gaps) can fall between
the coarse samples, so the coarse surface is checked against the
full-resolution iso-surface, and when any part of the latter is missing the
full-resolution mesh is used instead (logged). Either way the result carries
its measured distance to the full-resolution iso-surface.

Triangles are wound so that their normals point out of the tissue, into the
air (towards the camera).
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from ..errors import InputError
from ..outputs import atomic_file
from .io import CTVolume

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".ply", ".stl", ".obj")


@dataclass(frozen=True)
class SurfaceOptions:
    """Parameters of :func:`extract_surface`.

    Attributes
    ----------
    step_size : int
        1: full-resolution marching cubes. 2: coarse grid with vertices moved to
        the full-resolution crossings (falls back to 1 when thin structures
        would be lost).
    target_triangles : int or None
        Quadric edge-collapse decimation down to this many triangles; None
        keeps every triangle.
    min_piece_diameter_mm : float
        Connected pieces whose bounding-box diagonal is smaller are removed.
    coarse_max_missed : int
        The coarse surface is used when at most this many voxels are on the
        other side of the level than the coarse grid says, two voxels or more
        away from any coarse surface (a membrane or gap the coarse grid missed);
        otherwise the full-resolution route is taken.
    measure_accuracy : bool
        Measure the distance from the full-resolution iso-surface to the final
        mesh (full-resolution marching cubes plus distance queries: a few
        seconds on a full CT).
    """

    step_size: int = 2
    target_triangles: int | None = 200_000
    min_piece_diameter_mm: float = 5.0
    coarse_max_missed: int = 20
    measure_accuracy: bool = True

    def validate(self) -> "SurfaceOptions":
        if self.step_size not in (1, 2):
            raise InputError("step_size", "must be 1 or 2")
        if self.target_triangles is not None and self.target_triangles < 4:
            raise InputError("target_triangles", "must be at least 4 (or None: no decimation)")
        if not self.min_piece_diameter_mm >= 0:
            raise InputError("min_piece_diameter_mm", "must be >= 0")
        return self


@dataclass(frozen=True, eq=False)
class Surface:
    """A surface mesh in LPS millimetres and the figures measured making it.

    Attributes
    ----------
    vertices : (V, 3) ndarray of float64
        LPS mm.
    triangles : (F, 3) ndarray of int64
        Counter-clockwise seen from the air: normals point out of the tissue.
    level_hu : float
        Iso-value of the surface.
    route : str
        ``"coarse"`` (step 2, vertices on the full-resolution crossings) or
        ``"full"`` (full-resolution marching cubes).
    marching_cubes_triangles : int
        Triangles before cleaning and decimation.
    fullres_vertices : int
        Vertices of the full-resolution iso-surface (the accuracy reference).
    coarse_missed : int
        Voxels the coarse grid put on the wrong side, away from its surface
        (-1: not checked).
    small_piece_triangles : int
        Triangles removed with the pieces smaller than ``min_piece_diameter_mm``.
    distance_mean_mm, distance_p99_mm, distance_max_mm : float
        Distance from the full-resolution iso-surface vertices to this mesh
        (NaN when not measured).
    outward_fraction : float
        Fraction of sampled triangles whose normal points down the CT gradient
        (into the air).
    seconds : dict
        Time of each step.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    level_hu: float
    route: str
    marching_cubes_triangles: int
    fullres_vertices: int = 0
    coarse_missed: int = -1
    small_piece_triangles: int = 0
    distance_mean_mm: float = float("nan")
    distance_p99_mm: float = float("nan")
    distance_max_mm: float = float("nan")
    outward_fraction: float = float("nan")
    seconds: dict = field(default_factory=dict)

    @property
    def n_triangles(self) -> int:
        return int(len(self.triangles))

    def summary(self) -> dict:
        out = {k: v for k, v in self.__dict__.items() if k not in ("vertices", "triangles")}
        out["triangles"] = self.n_triangles
        out["vertices"] = int(len(self.vertices))
        return out

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.triangles, process=False)

    def write(self, path, force: bool = False) -> Path:
        """Write the mesh (PLY, STL or OBJ by extension) atomically; see :func:`write_mesh`."""
        return write_mesh(path, self.vertices, self.triangles, force=force)


def write_mesh(path, vertices, triangles, force: bool = False) -> Path:
    """Write a triangle mesh as binary PLY, binary STL or OBJ (by extension), atomically."""
    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(path, f"mesh file must end in one of {', '.join(MESH_SUFFIXES)}")
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(triangles, np.int64), process=False)
    with atomic_file(path, force=force) as tmp:
        mesh.export(os.fspath(tmp), file_type=path.suffix.lower()[1:])
    return path


# ------------------------------------------------------------------------------------------
# The field: CT values, overruled by the mask where the two disagree.


def masked_field(values, mask, level_hu: float, inside_hu: float, outside_hu: float) -> np.ndarray:
    """CT values (float32) with every voxel on the wrong side of ``level_hu`` for ``mask`` replaced.

    Mask voxels at or below the level become ``inside_hu``; voxels outside the
    mask above the level become ``outside_hu``. With the typical tissue and air
    values, a boundary drawn by the mask next to unmodified CT sits half-way
    between voxel centres, like a sharp edge of that contrast.
    """
    f = np.asarray(values, dtype=np.float32).copy()
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != f.shape:
            raise InputError("mask", f"shape {mask.shape} differs from the CT's {f.shape}")
        f[mask & (f <= level_hu)] = inside_hu
        f[~mask & (f > level_hu)] = outside_hu
    return f


def _crop_box(region, shape, pad=2):
    """Bounding box of ``region`` (where the surface can be) grown by ``pad``, as [lo, hi) pairs."""
    box = []
    for axis in range(3):
        other = tuple(a for a in range(3) if a != axis)
        hit = np.flatnonzero(region.any(axis=other))
        if hit.size == 0:
            return None
        box.append([max(0, hit[0] - pad), min(shape[axis], hit[-1] + pad + 1)])
    return box


def _even_box(box, shape, step):
    """Grow ``box`` so that each side spans a whole number of ``step`` cells; report needed edge padding."""
    pads = []
    for axis, (lo, hi) in enumerate(box):
        extra = (-(hi - lo - 1)) % step
        grow_hi = min(extra, shape[axis] - hi)
        hi += grow_hi
        extra -= grow_hi
        grow_lo = min(extra, lo)
        lo -= grow_lo
        extra -= grow_lo
        box[axis] = [lo, hi]
        pads.append((0, extra))
    return box, pads


# ------------------------------------------------------------------------------------------
# Coarse vertices moved to the full-resolution crossing on their grid line.


def _refine_on_grid_lines(verts, f, level, step):
    """Move coarse marching-cubes vertices (array coords) to the fine crossing on their grid line.

    A vertex of step-``step`` marching cubes lies on a coarse grid edge: two of
    its coordinates are multiples of ``step``, the third between two coarse
    samples. The fine samples on that edge are all known, and exactly one fine
    sub-edge has the sign change the coarse edge has (an odd number of sign
    changes, at most one per sub-edge when step is 2). Its linear crossing is
    the vertex full-resolution marching cubes puts on that sub-edge.
    """
    v = verts.astype(np.float64)
    q = v / step
    frac = np.abs(q - np.rint(q))
    axis = np.argmax(frac, axis=1)  # the coordinate off the coarse lattice
    on_lattice = frac[np.arange(len(v)), axis] < 1e-6
    idx = np.rint(v).astype(np.int64)
    a = (np.floor(q[np.arange(len(v)), axis]) * step).astype(np.int64)
    shape = np.asarray(f.shape)
    out = v.copy()
    samples = []
    for j in range(step + 1):
        pos = idx.copy()
        pos[np.arange(len(v)), axis] = np.minimum(a + j, shape[axis] - 1)
        samples.append(f[pos[:, 0], pos[:, 1], pos[:, 2]].astype(np.float64) - level)
    s = np.stack(samples, 1)  # (V, step + 1)
    done = on_lattice.copy()
    for j in range(step):
        s0, s1 = s[:, j], s[:, j + 1]
        cross = ~done & (((s0 >= 0) & (s1 < 0)) | ((s0 < 0) & (s1 >= 0)))
        t = s0[cross] / (s0[cross] - s1[cross])
        out[cross, axis[cross]] = a[cross] + j + t
        done |= cross
    return out


def _coarse_misses(f, level) -> int:
    """Voxels on the other side of ``level`` than the step-2 grid says, away from its surface.

    A coarse cell (2x2x2 voxels between coarse samples) whose eight corners are
    on one side holds no coarse surface; if it and its neighbours are all
    like that, every voxel in it should be on that side too. The voxels that are
    not belong to a structure (a membrane, a gap) thinner than the coarse grid,
    two voxels or more from any coarse surface.
    """
    inside = f > level
    c = inside[::2, ::2, ::2]
    corners = [c[i : c.shape[0] - 1 + i, j : c.shape[1] - 1 + j, k : c.shape[2] - 1 + k]
               for i in (0, 1) for j in (0, 1) for k in (0, 1)]  # fmt: skip
    all_in = np.logical_and.reduce(corners)
    any_in = np.logical_or.reduce(corners)
    del corners
    settled = ~ndimage.binary_dilation(any_in & ~all_in, structure=np.ones((3, 3, 3), bool))
    missed = 0
    for z in range(2):  # the fine samples of each cell, by parity, without an upsampled copy
        for y in range(2):
            for x in range(2):
                fine = inside[z : z + 2 * all_in.shape[0] : 2, y : y + 2 * all_in.shape[1] : 2,
                              x : x + 2 * all_in.shape[2] : 2]  # fmt: skip
                missed += int(np.count_nonzero(settled & (fine != all_in)))
    return missed


# ------------------------------------------------------------------------------------------
# pymeshlab cleaning and decimation.


def _clean_and_decimate(vertices, triangles, options, stage_times):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=triangles.astype(np.int32)))
    t0 = time.perf_counter()
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_repair_non_manifold_edges(method="Remove Faces")
    ms.meshing_repair_non_manifold_vertices()
    before = ms.current_mesh().face_number()
    if options.min_piece_diameter_mm > 0:
        ms.meshing_remove_connected_component_by_diameter(
            mincomponentdiag=pymeshlab.PureValue(options.min_piece_diameter_mm), removeunref=True
        )
    removed = before - ms.current_mesh().face_number()
    ms.meshing_remove_unreferenced_vertices()
    stage_times["clean"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if options.target_triangles is not None and ms.current_mesh().face_number() > options.target_triangles:
        ms.meshing_decimation_quadric_edge_collapse(
            targetfacenum=int(options.target_triangles),
            qualitythr=0.3,
            preserveboundary=True,  # the open border where the surface leaves the scan stays put
            preservenormal=True,  # no flipped triangles: the orientation survives
            preservetopology=True,
            optimalplacement=True,
            autoclean=True,
        )
        ms.meshing_remove_null_faces()
        ms.meshing_repair_non_manifold_edges(method="Remove Faces")
        ms.meshing_remove_unreferenced_vertices()
    stage_times["decimate"] = time.perf_counter() - t0
    m = ms.current_mesh()
    return m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64), removed


def _distances(query, vertices, triangles):
    """Unsigned distance (same units) from each query point to the mesh (Open3D BVH)."""
    import open3d as o3d

    if len(triangles) == 0:
        return np.full(len(query), np.inf)
    centre = vertices.mean(axis=0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor((vertices - centre).astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32))
    )
    d = scene.compute_distance(o3d.core.Tensor((query - centre).astype(np.float32)))
    return d.numpy().astype(np.float64)


def _outward_fraction(vertices_zyx, triangles, f, ct_from_zyx_det_sign, n_max=20000):
    """Fraction of (sampled) triangles whose array-space normal points down the field gradient."""
    if len(triangles) == 0:
        return float("nan")
    stride = max(1, len(triangles) // n_max)
    tri = vertices_zyx[triangles[::stride]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) * ct_from_zyx_det_sign
    length = np.linalg.norm(n, axis=1)
    ok = length > 1e-12
    n = n[ok] / length[ok, None]
    c = tri[ok].mean(axis=1)
    plus = ndimage.map_coordinates(f, (c + 0.5 * n).T, order=1, mode="nearest")
    minus = ndimage.map_coordinates(f, (c - 0.5 * n).T, order=1, mode="nearest")
    return float(np.mean(plus < minus)) if len(c) else float("nan")


def extract_surface(
    ct: CTVolume,
    mask=None,
    level_hu: float = -700.0,
    options: SurfaceOptions | None = None,
    inside_hu: float | None = None,
    outside_hu: float | None = None,
) -> Surface:
    """Mesh the tissue-air surface of a CT in LPS millimetres (paper section 2.3).

    Parameters
    ----------
    ct : CTVolume
    mask : (z, y, x) bool array, optional
        Tissue mask (e.g. :attr:`Segmentation.tissue`); where it disagrees with
        the threshold it wins. None: the plain iso-surface.
    level_hu : float
        Iso-value, normally the tissue threshold the mask was made with.
    options : SurfaceOptions, optional
    inside_hu, outside_hu : float, optional
        Values given to voxels the mask moves in or out (default: level -/+
        the median contrast either side, i.e. typical tissue and air).

    Returns
    -------
    Surface
    """
    options = (options or SurfaceOptions()).validate()
    times: dict[str, float] = {}
    t_start = time.perf_counter()
    values = ct.array
    level = float(level_hu)
    if inside_hu is None or outside_hu is None:
        sample = values[::3, ::3, ::3]
        lo, hi = sample[sample <= level], sample[sample > level]
        contrast_lo = level - float(np.median(lo)) if lo.size else 300.0
        contrast_hi = float(np.median(hi)) - level if hi.size else 300.0
        # Forced-in voxels usually border real air, forced-out ones real tissue: mirror
        # that contrast so the crossing lands half-way between the voxel centres.
        inside_hu = level + max(contrast_lo, 50.0) if inside_hu is None else inside_hu
        outside_hu = level - max(contrast_hi, 50.0) if outside_hu is None else outside_hu
    if not inside_hu > level > outside_hu:
        raise InputError("inside_hu/outside_hu", "must lie either side of the level")

    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != ct.shape:
            raise InputError("mask", f"shape {mask.shape} differs from the CT's {ct.shape}")
    box = _crop_box(mask if mask is not None else values > level, ct.shape)
    if box is None:
        raise InputError(ct.source, f"nothing above {level:g} HU to mesh")
    box, pads = _even_box(box, ct.shape, 2)
    sl = tuple(slice(lo, hi) for lo, hi in box)
    f = masked_field(values[sl], None if mask is None else mask[sl], level, inside_hu, outside_hu)
    if any(p[1] for p in pads):
        f = np.pad(f, pads, mode="edge")
    offset = np.array([lo for lo, _ in box], dtype=np.float64)
    times["field"] = time.perf_counter() - t_start

    from skimage.measure import marching_cubes

    ct_from_zyx = ct.ct_from_zyx
    sign = np.sign(np.linalg.det(ct_from_zyx[:3, :3]))
    limit = np.asarray(ct.shape, dtype=np.float64) - 1 - offset

    def to_mm(v_zyx):
        v = np.minimum(v_zyx, limit)  # vertices of the edge padding fall back onto the last voxel
        return (v + offset) @ ct_from_zyx[:3, :3].T + ct_from_zyx[:3, 3]

    def orient(tri):
        # skimage's 'descent' winding is clockwise in (z, y, x) seen from the air; the
        # axis reversal to (x, y, z) makes it counter-clockwise, and a left-handed
        # direction matrix would flip it again.
        return tri[:, ::-1].copy() if sign > 0 else tri.copy()

    def full_resolution():
        t0 = time.perf_counter()
        out = marching_cubes(f, level, step_size=1, gradient_direction="descent")[:2]
        times["marching_cubes_full"] = time.perf_counter() - t0
        return out

    route, coarse_missed, fine = "full", -1, None
    if options.step_size == 2:
        t0 = time.perf_counter()
        coarse_missed = _coarse_misses(f, level)
        times["coarse_check"] = time.perf_counter() - t0
        if coarse_missed <= options.coarse_max_missed:
            t0 = time.perf_counter()
            v_zyx, tri = marching_cubes(f, level, step_size=2, gradient_direction="descent")[:2]
            v_zyx = _refine_on_grid_lines(v_zyx, f, level, 2)
            times["marching_cubes_coarse"] = time.perf_counter() - t0
            route = "coarse"
        else:
            log.warning(
                "%s: %d voxels lie in structures thinner than the step-2 grid (membranes, narrow gaps); "
                "meshing at full resolution (slower)",
                ct.source, coarse_missed,
            )  # fmt: skip
    if route == "full":
        fine = full_resolution()
        v_zyx, tri = fine
    if len(tri) == 0:
        raise InputError(ct.source, f"no surface at {level:g} HU inside the mask")
    mc_triangles = int(len(tri))

    vertices = to_mm(v_zyx.astype(np.float64))
    triangles = orient(tri.astype(np.int64))
    vertices, triangles, removed = _clean_and_decimate(vertices, triangles, options, times)
    if len(triangles) == 0:
        raise InputError(ct.source, "the surface is empty after removing pieces smaller than min_piece_diameter_mm")

    t0 = time.perf_counter()
    v_back = ct.physical_to_zyx(vertices) - offset
    outward = _outward_fraction(v_back, triangles, f, sign)
    stats = {}
    if options.measure_accuracy:
        if fine is None:
            fine = full_resolution()
        fine_v = fine[0]
        stats["fullres_vertices"] = int(len(fine_v))
        # Every vertex of a ~1 M-vertex reference is more than the figure needs.
        d = _distances(to_mm(fine_v[:: max(1, len(fine_v) // 250_000)].astype(np.float64)), vertices, triangles)
        stats.update(
            distance_mean_mm=float(d.mean()),
            distance_p99_mm=float(np.percentile(d, 99)),
            distance_max_mm=float(d.max()),
        )
    times["measure"] = time.perf_counter() - t0
    times["total"] = time.perf_counter() - t_start

    surface = Surface(
        vertices=vertices,
        triangles=triangles,
        level_hu=level,
        route=route,
        marching_cubes_triangles=mc_triangles,
        coarse_missed=coarse_missed,
        small_piece_triangles=removed,
        outward_fraction=outward,
        seconds={k: round(v, 3) for k, v in times.items()},
        **stats,
    )
    log.info(
        "surface at %g HU: %s route, %d marching-cubes triangles -> %d after cleaning/decimation, "
        "%d triangles of small pieces removed; distance to the full-resolution iso-surface mean %.3f / p99 %.3f / max %.3f mm; "
        "%.1f %% of triangles face the air; %.1f s",
        level, route, mc_triangles, surface.n_triangles, removed, surface.distance_mean_mm,
        surface.distance_p99_mm, surface.distance_max_mm, 100 * outward, times["total"],
    )  # fmt: skip
    return surface


def surface_from_segmentation(ct: CTVolume, segmentation, options: SurfaceOptions | None = None) -> Surface:
    """:func:`extract_surface` of a :class:`~servct_reg.ct.segment.Segmentation`'s tissue mask at its threshold."""
    level = segmentation.options.tissue_threshold_hu
    contrast_lo = max(level - segmentation.air_hu, 50.0) if np.isfinite(segmentation.air_hu) else 300.0
    contrast_hi = max(segmentation.tissue_hu - level, 50.0) if np.isfinite(segmentation.tissue_hu) else 300.0
    return extract_surface(
        ct, segmentation.tissue, level, options, inside_hu=level + contrast_lo, outside_hu=level - contrast_hi
    )

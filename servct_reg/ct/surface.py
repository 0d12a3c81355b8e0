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
Structures thinner than two voxels (a membrane, a sharp edge) can fall between
the coarse samples, so the voxels the coarse grid would misplace are found
first; around them (``"hybrid"`` route) the surface is meshed at full
resolution, and the cracks along the patches' borders (every refined coarse
vertex there is also a full-resolution vertex) are welded and filled. Where that
cannot be done, all is meshed at full resolution (logged). Either way the
result carries its measured distance to the full-resolution iso-surface.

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
from .segment import _bbox

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".ply", ".stl", ".obj")


@dataclass(frozen=True)
class SurfaceOptions:
    """Parameters of :func:`extract_surface`.

    Attributes
    ----------
    step_size : int
        1: full-resolution marching cubes. 2: coarse grid with vertices moved to
        the full-resolution crossings, full resolution around thin structures.
    target_triangles : int or None
        Quadric edge-collapse decimation down to this many triangles; None
        keeps every triangle.
    min_piece_diameter_mm : float
        Connected pieces whose bounding-box diagonal is smaller are removed.
    measure_accuracy : bool
        Measure the distance from the full-resolution iso-surface to the final
        mesh (full-resolution marching cubes plus distance queries: a few
        seconds on a full CT).
    """

    step_size: int = 2
    target_triangles: int | None = 200_000
    min_piece_diameter_mm: float = 5.0
    measure_accuracy: bool = True

    def __post_init__(self):
        self.validate()  # refused when made, before any CT is read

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
        ``"coarse"`` (step 2, vertices on the full-resolution crossings),
        ``"hybrid"`` (coarse with full-resolution patches around thin
        structures) or ``"full"`` (full-resolution marching cubes).
    marching_cubes_triangles : int
        Triangles before cleaning and decimation.
    fullres_vertices : int
        Vertices of the full-resolution iso-surface (the accuracy reference).
    coarse_missed : int
        Voxels the coarse grid would misplace (thin structures; -1: not checked).
    fine_fraction : float
        Fraction of the volume's cells meshed at full resolution.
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
    fine_fraction: float = 1.0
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
    f = np.array(values, dtype=np.float32)  # always a copy, made once
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != f.shape:
            raise InputError("mask", f"shape {mask.shape} differs from the CT's {f.shape}")
        f[mask & (f <= level_hu)] = inside_hu
        f[~mask & (f > level_hu)] = outside_hu
    return f


def _crop_box(region, shape, pad=2):
    """Bounding box of ``region`` (where the surface can be) grown by ``pad``, as [lo, hi) pairs."""
    box = _bbox(region, pad, shape)
    return None if box is None else [[s.start, s.stop] for s in box]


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


def _coarse_misses(f, level, margin_hu: float = 0.0) -> np.ndarray:
    """Voxels of ``f`` the step-2 grid puts on the wrong side of ``level``, where that matters.

    Returns their (z, y, x) positions, (N, 3). Two kinds are found (``f`` has
    odd sizes, so the coarse samples are the even indices):

    - far: a coarse cell (2x2x2 voxels) whose eight corners are on one side
      holds no coarse surface; if it and its 26 neighbours are all like that,
      every voxel in it should be on that side too. Voxels that are not belong
      to a structure (membrane, gap, speck) two voxels or more from any coarse
      surface.
    - thin: a tissue voxel at most three voxels thin along some axis (air
      within two voxels before and after it), beyond the level by more than
      ``margin_hu``, whose smallest coarse element (edge, face or cell) has an
      air corner: coarse marching cubes decides the topology there from the
      corners alone, which is how a thin oblique membrane gets holes and a
      sharp edge gets truncated. Likewise thin air (a narrow gap, the bottom of
      a crevice between organs) that the coarse grid would bridge. Corners of
      thick tissue or air (the other side on one side only) are not found:
      there the step-2 surface is within a fraction of a voxel. The margin (a
      few noise standard deviations) keeps out the one-voxel bumps noise raises
      where the level runs along a voxel layer; voxels the mask moved carry
      values well beyond it.
    """
    inside = f > level
    c = inside[::2, ::2, ::2]
    nz, ny, nx = (n - 1 for n in c.shape)  # coarse cells per axis
    corners = [c[i : nz + i, j : ny + j, k : nx + k] for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    all_in = np.logical_and.reduce(corners)
    any_in = np.logical_or.reduce(corners)
    del corners
    settled = ~ndimage.binary_dilation(any_in & ~all_in, structure=np.ones((3, 3, 3), bool))
    found = []
    for pz in range(2):  # the voxels of each cell, by parity, without an upsampled copy
        for py in range(2):
            for px in range(2):
                fine = inside[pz : pz + 2 * nz : 2, py : py + 2 * ny : 2, px : px + 2 * nx : 2]
                found.append(np.argwhere(settled & (fine != all_in)) * 2 + (pz, py, px))
    del settled, all_in, any_in

    for tissue_side in (True, False):
        # Thin tissue (air within two voxels either side along an axis), then thin air.
        solid = inside if tissue_side else ~inside
        clear = f > level + margin_hu if tissue_side else f <= level - margin_hu
        thin = np.zeros(inside.shape, bool)
        for axis in range(3):
            n = inside.shape[axis]

            def part(a):
                sl = [slice(None)] * 3
                sl[axis] = slice(a, n - 4 + a)
                return tuple(sl)

            before = ~solid[part(0)] | ~solid[part(1)]
            after = ~solid[part(3)] | ~solid[part(4)]
            thin[part(2)] |= clear[part(2)] & before & after
        for pz in range(2):
            for py in range(2):
                for px in range(2):
                    if pz == py == px == 0:
                        continue  # coarse samples themselves are never misplaced
                    # Voxels (2a+pz, 2b+py, 2c+px); their coarse element's corners are a+{0,pz}, ...
                    nb = (nz if pz else nz + 1, ny if py else ny + 1, nx if px else nx + 1)
                    all_corners = np.ones(nb, bool)
                    for dz in range(pz + 1):
                        for dy in range(py + 1):
                            for dx in range(px + 1):
                                all_corners &= c[dz : dz + nb[0], dy : dy + nb[1], dx : dx + nb[2]] == tissue_side
                    fine = thin[pz : pz + 2 * nb[0] : 2, py : py + 2 * nb[1] : 2, px : px + 2 * nb[2] : 2]
                    found.append(np.argwhere(fine & ~all_corners) * 2 + (pz, py, px))
    return np.concatenate(found)


#: The hybrid route meshes at full resolution the coarse cells within this many
#: cells of a flagged voxel, and gives up on it beyond this fraction of the cells.
HYBRID_MARGIN_CELLS = 2
HYBRID_MAX_FRACTION = 0.25


def _marching_cubes(f, level, step, mask=None):
    """skimage marching cubes ('descent'), (V, 3) float64 array coords and (F, 3) int64; empty if no surface."""
    from skimage.measure import marching_cubes

    try:
        v, t, _, _ = marching_cubes(f, level, step_size=step, gradient_direction="descent", mask=mask)
    except (RuntimeError, ValueError):  # no crossing of the level (in the mask)
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return v.astype(np.float64), t.astype(np.int64)


def _hybrid(f, level, flags):
    """Step-2 mesh with full-resolution patches around ``flags``, its cracks closed.

    Cubes of marching cubes are picked by mask (skimage processes the cube
    whose upper corner is masked), so the coarse cells and the fine cubes of
    the patches tile the volume. On a patch's border, every refined coarse
    vertex is one of the fine vertices, so the crack between a coarse triangle
    edge and the fine polyline along it is a small closed loop: weld, then fill
    the loops. Returns ((vertices, triangles) or None, fraction of cells at full
    resolution); None when the result is not closed away from the volume's border.
    """
    from scipy.spatial import cKDTree

    cells = tuple((n - 1) // 2 for n in f.shape)
    fine_cells = np.zeros(cells, bool)
    idx = np.minimum(flags // 2, np.asarray(cells) - 1)
    fine_cells[tuple(idx.T)] = True
    fine_cells = ndimage.binary_dilation(fine_cells, np.ones((3, 3, 3), bool), iterations=HYBRID_MARGIN_CELLS)
    fraction = float(fine_cells.mean())
    if fraction > HYBRID_MAX_FRACTION:
        return None, fraction
    nz, ny, nx = cells
    coarse_mask = np.zeros(f.shape, bool)
    coarse_mask[2::2, 2::2, 2::2] = ~fine_cells
    fine_mask = np.zeros(f.shape, bool)
    for pz in (0, 1):
        for py in (0, 1):
            for px in (0, 1):
                fine_mask[1 + pz : 1 + pz + 2 * nz : 2, 1 + py : 1 + py + 2 * ny : 2, 1 + px : 1 + px + 2 * nx : 2] = (
                    fine_cells
                )
    cv, cf = _marching_cubes(f, level, 2, coarse_mask)
    cv = _refine_on_grid_lines(cv, f, level, 2)
    fv, ff = _marching_cubes(f, level, 1, fine_mask)
    if len(ff) == 0 or len(cf) == 0:
        return ((cv, cf) if len(ff) == 0 else (fv, ff)), fraction
    # Weld: a coarse vertex on a patch border is a fine vertex (up to float32 rounding).
    dist, nearest = cKDTree(fv).query(cv, distance_upper_bound=1e-4)
    matched = np.isfinite(dist)
    index = np.empty(len(cv), np.int64)
    index[matched] = nearest[matched]
    index[~matched] = len(fv) + np.arange(np.count_nonzero(~matched))
    v = np.concatenate([fv, cv[~matched]])
    cf = index[cf]
    cf = cf[(cf[:, 0] != cf[:, 1]) & (cf[:, 1] != cf[:, 2]) & (cf[:, 0] != cf[:, 2])]
    # Only triangles with two or more patch vertices can border a crack.
    near = np.flatnonzero(np.count_nonzero(cf < len(fv), axis=1) >= 2)
    top = np.asarray(f.shape, dtype=np.float64) - 1
    patch = np.arange(len(v)) < len(fv)
    replaced, added = _fill_cracks(v, np.concatenate([cf[near], ff]), len(near), top)
    keep = np.ones(len(cf), bool)
    keep[near[replaced]] = False
    cf = np.concatenate([cf[keep], added])
    near = np.count_nonzero(cf < len(fv), axis=1) >= 2
    loops = _fill_loops(v, np.concatenate([cf[near], ff]), patch, top)
    if loops is None:
        return None, fraction
    return (v, np.concatenate([cf, ff, loops])), fraction


def _open_edges(t, n_vertices):
    """Directed edges of ``t`` whose reverse is not an edge of ``t``."""
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    n = np.int64(n_vertices)
    return e[~np.isin(e[:, 0] * n + e[:, 1], e[:, 1] * n + e[:, 0])]


def _fan(cycle, existing):
    """Triangles filling a loop whose edges run cycle[k] -> cycle[k+1], reversed; None if no apex works.

    The apex is chosen so that no diagonal is an edge already (that would make
    an edge with three triangles).
    """
    m = len(cycle)
    for apex in range(m):
        others = [cycle[(apex + j) % m] for j in range(2, m - 1)]
        if all(tuple(sorted((cycle[apex], o))) not in existing for o in others):
            existing.update(tuple(sorted((cycle[apex], o))) for o in others)
            return [(cycle[apex], cycle[(k + 1) % m], cycle[k]) for k in range(m) if apex not in (k, (k + 1) % m)]
    return None


def _on_border(v, top):
    return np.any((v <= 1e-9) | (v >= top - 1e-9), axis=-1)


def _fill_loops(v, t, patch, top):
    """Fill the open loops left among patch vertices; None if one does not close.

    Edges touching a vertex outside the patches are closed by coarse triangles
    not in ``t``; open edges along the volume's border are the surface leaving
    the scan and stay open.
    """
    e = _open_edges(t, len(v))
    e = e[patch[e[:, 0]] & patch[e[:, 1]]]
    a, b = v[e[:, 0]], v[e[:, 1]]
    e = e[~np.any(((a <= 1e-9) & (b <= 1e-9)) | ((a >= top - 1e-9) & (b >= top - 1e-9)), axis=1)]
    if len(e) == 0:
        return np.zeros((0, 3), np.int64)
    outgoing = {}
    for a, b in e.tolist():
        outgoing.setdefault(a, []).append(b)
    edges = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    existing = set(map(tuple, np.sort(edges, axis=1).tolist()))
    new = []
    for a in sorted(outgoing, key=lambda k: len(outgoing[k])):  # start where loops do not touch
        while outgoing.get(a):
            # Trace one loop. Where two loops touch at a vertex (a patch corner on a grid
            # line), leave it by the edge nearest to where it was entered: the same square.
            prev, cur = a, outgoing[a].pop()
            cycle = [a]
            while cur != a and len(cycle) < 64:
                cycle.append(cur)
                options = outgoing.get(cur)
                if not options:
                    return None
                k = int(np.argmin([np.linalg.norm(v[w] - v[prev]) for w in options])) if len(options) > 1 else 0
                prev, cur = cur, options.pop(k)
            if cur != a or len(cycle) < 3:
                return None
            fan = _fan(cycle, existing)
            if fan is None:
                return None
            new.extend(fan)
    return np.asarray(new, dtype=np.int64).reshape(-1, 3)


def _fill_cracks(v, t, n_coarse, top):
    """Close the cracks between coarse triangles and full-resolution patches.

    Along a patch border the coarse triangles' open edges run A -> B -> C ...
    and the patch's open edges run back through the same (welded) vertices,
    ... C -> ... -> B -> p1 ... -> A, with extra full-resolution vertices p
    between them, all in one grid plane, at most a fraction of a voxel off the
    chord A-B. Each such p is moved onto the chord and the coarse triangle
    (A, B, C) is split at them into (q[k], q[k+1], C): the mesh becomes
    conforming, its orientation unchanged. Where the walk does not run
    monotonically along the chord, the loop is filled with a fan instead.

    ``v`` is modified in place. Returns (indices of the triangles of ``t``
    replaced, new triangles).
    """
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    owner = np.tile(np.arange(len(t)), 3)
    third = np.concatenate([t[:, 2], t[:, 0], t[:, 1]])
    coarse = owner < n_coarse
    n = np.int64(len(v))
    is_open = ~np.isin(e[:, 0] * n + e[:, 1], e[:, 1] * n + e[:, 0])
    fine_open = e[is_open & ~coarse]
    pick = is_open & coarse
    coarse_open, coarse_owner, coarse_third = e[pick], owner[pick], third[pick]
    empty = (np.zeros(0, np.int64), np.zeros((0, 3), np.int64))
    if len(fine_open) == 0 or len(coarse_open) == 0:
        return empty
    # Unique successor along the patch's open edges (-1: none, -2: ambiguous).
    nxt = np.full(len(v), -1, np.int64)
    starts, counts = np.unique(fine_open[:, 0], return_counts=True)
    nxt[fine_open[:, 0]] = fine_open[:, 1]
    nxt[starts[counts > 1]] = -2
    shared = np.zeros(len(v), bool)
    shared[coarse_open.ravel()] = True
    border = _on_border(v, top)
    existing = set(map(tuple, np.sort(e, axis=1).tolist()))
    replaced, new, moved = set(), [], set()
    for (A, B), tri, C in zip(coarse_open.tolist(), coarse_owner.tolist(), coarse_third.tolist()):
        path = [B]
        while len(path) < 64:
            w = int(nxt[path[-1]])
            if w < 0:
                break
            path.append(w)
            if shared[w]:
                break
        if path[-1] != A or len(path) < 3 or (border[A] and border[B]):
            continue
        inner = path[1:-1][::-1]  # from A's side to B's
        chord = v[B] - v[A]
        tk = (v[inner] - v[A]) @ chord / (chord @ chord)
        if tri not in replaced and np.all(np.diff(np.r_[0.0, tk, 1.0]) > 1e-6) and not moved.intersection(inner):
            v[inner] = v[A] + tk[:, None] * chord
            moved.update(inner)
            q = [A] + inner + [B]
            new.extend((q[k], q[k + 1], C) for k in range(len(q) - 1))
            replaced.add(tri)
            continue
        fan = _fan([A] + path[:-1], existing)
        if fan is not None:
            new.extend(fan)
    return np.asarray(sorted(replaced), dtype=np.int64), np.asarray(new, dtype=np.int64).reshape(-1, 3)


def _noise_sigma(f, level) -> float:
    """Robust noise standard deviation of the air (values below the level), from a sparse sample."""
    sample = f[::3, ::3, ::3]
    air = sample[sample <= level]
    if air.size < 100:
        return 0.0
    return float(1.4826 * np.median(np.abs(air - np.median(air))))


# ------------------------------------------------------------------------------------------
# pymeshlab cleaning and decimation.


def _quadric(vertices, triangles, target):
    """pymeshlab quadric edge collapse of one mesh to ``target`` triangles."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=triangles.astype(np.int32)))
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(target),
        qualitythr=0.3,
        preserveboundary=True,  # the open border where the surface leaves the scan stays put
        preservenormal=True,  # no flipped triangles: the orientation survives
        preservetopology=True,
        optimalplacement=True,
        autoclean=True,
    )
    m = ms.current_mesh()
    return m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)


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
    m = ms.current_mesh()
    vertices, triangles = m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)
    stage_times["clean"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if options.target_triangles is not None and len(triangles) > options.target_triangles:
        vertices, triangles = _quadric(vertices, triangles, options.target_triangles)
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=triangles.astype(np.int32)))
        ms.meshing_remove_null_faces()
        ms.meshing_repair_non_manifold_edges(method="Remove Faces")
        ms.meshing_remove_unreferenced_vertices()
        m = ms.current_mesh()
        vertices, triangles = m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)
    stage_times["decimate"] = time.perf_counter() - t0
    return vertices, triangles, removed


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
        out = _marching_cubes(f, level, 1)
        times["marching_cubes_full"] = time.perf_counter() - t0
        return out

    route, coarse_missed, fine, fine_fraction = "full", -1, None, 1.0
    if options.step_size == 2:
        t0 = time.perf_counter()
        flags = _coarse_misses(f, level, 4.0 * _noise_sigma(f, level))
        coarse_missed = int(len(flags))
        times["coarse_check"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if coarse_missed == 0:
            v_zyx, tri = _marching_cubes(f, level, 2)
            v_zyx = _refine_on_grid_lines(v_zyx, f, level, 2)
            route, fine_fraction = "coarse", 0.0
        else:
            mesh, fine_fraction = _hybrid(f, level, flags)
            if mesh is not None:
                (v_zyx, tri), route = mesh, "hybrid"
            else:
                log.warning(
                    "%s: thin structures (%d voxels) spread over %.0f %% of the volume, or the hybrid mesh "
                    "did not close; meshing all at full resolution (slower)",
                    ct.source, coarse_missed, 100 * fine_fraction,
                )  # fmt: skip
        times["marching_cubes"] = time.perf_counter() - t0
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
        fine_fraction=fine_fraction,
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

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

The edge. The threshold (-700 HU) cuts a blurred air/tissue edge at 29 % of its
contrast, outside the true surface (by 0.55 blur sigmas: 0.3 mm on the small
phantom, and every depth to it is short by as much). With ``edge="half_maximum"``
(the default) the final vertices, after decimation, move along the CT gradient
to the half-maximum of their profile, the true edge of a blurred step, wherever
the profile has an air and a tissue plateau and nothing the mask overruled
nearby (:mod:`.surface_refine`); elsewhere (thin structures, crevices, edits,
the endoscope's surroundings) they stay on the iso-surface. ``"threshold"``
keeps the iso-surface. The distances to the full-resolution iso-surface are
measured before the move: they are what meshing and decimation cost.

The steps live by topic in :mod:`.marching` (marching cubes, the coarse and
hybrid routes), :mod:`.mesh_weld` (closing the patches' cracks),
:mod:`.mesh_clean` (cleaning, decimation), :mod:`.surface_refine` (the
half-maximum edge), :mod:`.surface_accuracy` and :mod:`.mesh_io`; this module
holds the options, the result and the field.
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import optioncheck as check
from ..errors import InputError
from .io import CTVolume
from .marching import coarse_misses, hybrid_mesh, marching_cubes_mesh, noise_sigma, refine_on_grid_lines
from .mesh_clean import clean_and_decimate
from .mesh_io import MESH_SUFFIXES, write_mesh  # noqa: F401 - re-exported: part of this module's API
from .segment import bounding_box
from .surface_accuracy import mesh_distances, outward_fraction
from .edited_field import EditedFieldOptions, edited_field
from .surface_refine import HalfMaximumOptions, half_maximum_vertices

#: Where the surface is put: ``"half_maximum"`` (the blurred edge's true place) or ``"threshold"`` (the iso-surface).
EDGES = ("half_maximum", "threshold")

log = logging.getLogger(__name__)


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
        Measure the distance from the full-resolution iso-surface to the
        (decimated, not yet edge-moved) mesh: full-resolution marching cubes
        plus distance queries, a few seconds on a full CT.
    edge : str
        ``"half_maximum"``: the final vertices move along the CT gradient to
        the half-maximum of their profile, the true edge of a blurred step,
        where the profile allows it (:mod:`.surface_refine`); the threshold's
        iso-surface lies outside it by about 0.55 blur sigmas. ``"threshold"``:
        the iso-surface at the level, unmoved.
    half_maximum : HalfMaximumOptions
        The rules of the ``"half_maximum"`` edge.
    edits : str
        Where the mask overrules the CT: ``"subvoxel"`` places thin painted
        structures on the CT's partial-volume ridge and anti-aliases the other
        mask boundaries (:mod:`.edited_field`); ``"mask"`` gives the forced
        voxels typical tissue/air values (:func:`masked_field`: a voxel staircase).
    edited : EditedFieldOptions
        The rules of ``"subvoxel"``.
    """

    step_size: int = 2
    target_triangles: int | None = 200_000
    min_piece_diameter_mm: float = 5.0
    measure_accuracy: bool = True
    edge: str = "half_maximum"
    half_maximum: HalfMaximumOptions = field(default_factory=HalfMaximumOptions)
    edits: str = "subvoxel"
    edited: EditedFieldOptions = field(default_factory=EditedFieldOptions)

    def __post_init__(self):
        self.validate()  # refused when made, before any CT is read

    def validate(self) -> SurfaceOptions:
        if self.step_size not in (1, 2):
            raise InputError("step_size", "must be 1 or 2")
        if self.target_triangles is not None and self.target_triangles < 4:
            raise InputError("target_triangles", "must be at least 4 (or None: no decimation)")
        if not self.min_piece_diameter_mm >= 0:
            raise InputError("min_piece_diameter_mm", "must be >= 0")
        check.choice("edge", self.edge, EDGES)
        check.instance("half_maximum", self.half_maximum, HalfMaximumOptions)
        check.choice("edits", self.edits, ("subvoxel", "mask"))
        check.instance("edited", self.edited, EditedFieldOptions)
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
        Iso-value the surface was meshed at.
    edge : str
        ``"half_maximum"`` (vertices moved to the half-maximum edge where the
        profile allows it) or ``"threshold"`` (the iso-surface at ``level_hu``).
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
        before the edge move: what meshing and decimation cost (NaN when not
        measured).
    outward_fraction : float
        Fraction of sampled triangles whose normal points down the CT gradient
        (into the air).
    edge_moved_fraction : float
        Share of the vertices moved to the half-maximum (0 for ``"threshold"``).
    edge_move_median_mm, edge_move_p5_mm, edge_move_p95_mm : float
        Signed move of the moved vertices along the outward normal (negative:
        into the tissue); NaN if none moved.
    edge_blur_mm : tuple
        Blur sigma per array axis (z, y, x) the edge rule used (empty for
        ``"threshold"``).
    edge_left : dict
        Vertices the edge rule left where they were, by reason
        (:data:`.surface_refine.REASONS`).
    approximate_triangles : (F,) ndarray of bool or None
        Triangles whose place is not the CT profile's half-maximum edge: with a
        vertex within a voxel of a voxel the mask overruled (hand edits, filled
        cavities, the endoscope's surroundings: the mask places them), or one the
        edge rule left on the iso-surface (thin structures, crevices; every
        triangle with ``edge="threshold"``). The reference's uncertainty gives
        them their own accuracy.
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
    edge: str = "threshold"
    edge_moved_fraction: float = 0.0
    edge_move_median_mm: float = float("nan")
    edge_move_p5_mm: float = float("nan")
    edge_move_p95_mm: float = float("nan")
    edge_blur_mm: tuple = ()
    edge_left: dict = field(default_factory=dict)
    approximate_triangles: np.ndarray | None = None
    seconds: dict = field(default_factory=dict)

    @property
    def n_triangles(self) -> int:
        return int(len(self.triangles))

    def summary(self) -> dict:
        out = {k: v for k, v in self.__dict__.items() if k not in ("vertices", "triangles", "approximate_triangles")}
        out["approximate_triangles"] = None if self.approximate_triangles is None else \
            int(self.approximate_triangles.sum())
        out["edge_blur_mm"] = list(self.edge_blur_mm)
        out["edge_left"] = dict(self.edge_left)
        out["triangles"] = self.n_triangles
        out["vertices"] = int(len(self.vertices))
        return out

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.triangles, process=False)

    def write(self, path, force: bool = False) -> Path:
        """Write the mesh (PLY, STL or OBJ by extension) atomically; see :func:`write_mesh`."""
        return write_mesh(path, self.vertices, self.triangles, force=force)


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


def overruled_triangles(vertices_zyx, triangles, mask, values, level_hu: float) -> np.ndarray:
    """Triangles with a vertex within one voxel (26-neighbourhood) of a voxel where
    ``mask`` and the threshold disagree (``mask != (values > level_hu)``).

    Parameters
    ----------
    vertices_zyx : (V, 3) array_like
        Vertex positions in (z, y, x) voxel indices of the whole CT.
    triangles : (F, 3) array_like of int
    mask : (z, y, x) array_like of bool
    values : (z, y, x) array_like
    level_hu : float

    Returns
    -------
    (F,) ndarray of bool
    """
    from scipy import ndimage

    over = np.asarray(mask, bool) != (np.asarray(values) > level_hu)
    box = bounding_box(over, 2, over.shape)
    if box is None:
        return np.zeros(len(triangles), bool)
    near = ndimage.binary_dilation(over[box], structure=np.ones((3, 3, 3), bool))
    lo = np.array([b.start for b in box])
    idx = np.rint(np.asarray(vertices_zyx, dtype=np.float64)).astype(np.int64) - lo
    inside = np.all((idx >= 0) & (idx < np.array(near.shape)), axis=1)
    flag = np.zeros(len(idx), bool)
    flag[inside] = near[tuple(idx[inside].T)]
    return flag[np.asarray(triangles)].any(axis=1)


def _crop_box(region, shape, pad=2):
    """Bounding box of ``region`` (where the surface can be) grown by ``pad``, as [lo, hi) pairs."""
    box = bounding_box(region, pad, shape)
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



def extract_surface(
    ct: CTVolume,
    mask=None,
    level_hu: float = -700.0,
    options: SurfaceOptions | None = None,
    inside_hu: float | None = None,
    outside_hu: float | None = None,
    front_mm=None,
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
    front_mm : (3,) array_like, optional
        An LPS point on the side the surface is seen from (the endoscope's tip):
        thin painted structures put their face towards it on the true face
        (:func:`~servct_reg.ct.edited_field.edited_field`).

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
    if mask is None or options.edits == "mask":
        f = masked_field(values[sl], None if mask is None else mask[sl], level, inside_hu, outside_hu)
    else:
        front = None if front_mm is None else ct.physical_to_zyx(np.asarray(front_mm, dtype=np.float64)) - \
            np.array([lo for lo, _ in box], dtype=np.float64)
        f = edited_field(values[sl], mask[sl], level, inside_hu, outside_hu, ct.spacing[::-1], options.edited,
                         front_zyx=front)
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
        out = marching_cubes_mesh(f, level, 1)
        times["marching_cubes_full"] = time.perf_counter() - t0
        return out

    noise = noise_sigma(f, level)
    route, coarse_missed, fine, fine_fraction = "full", -1, None, 1.0
    if options.step_size == 2:
        t0 = time.perf_counter()
        flags = coarse_misses(f, level, 4.0 * noise)
        coarse_missed = int(len(flags))
        times["coarse_check"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if coarse_missed == 0:
            v_zyx, tri = marching_cubes_mesh(f, level, 2)
            v_zyx = refine_on_grid_lines(v_zyx, f, level, 2)
            route, fine_fraction = "coarse", 0.0
        else:
            mesh, fine_fraction = hybrid_mesh(f, level, flags)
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
    pending = None
    if options.measure_accuracy and fine is None:
        # pymeshlab releases the GIL while it decimates: the accuracy figure's
        # full-resolution marching cubes runs beside it.
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="marching-cubes")
        pending = pool.submit(full_resolution)
        pool.shutdown(wait=False)
    vertices, triangles, removed = clean_and_decimate(vertices, triangles, options, times)
    if pending is not None:
        fine = pending.result()
    if len(triangles) == 0:
        raise InputError(ct.source, "the surface is empty after removing pieces smaller than min_piece_diameter_mm")

    t0 = time.perf_counter()
    v_back = ct.physical_to_zyx(vertices) - offset
    stats = {}
    if options.measure_accuracy:
        fine_v = fine[0]
        stats["fullres_vertices"] = int(len(fine_v))
        # Every vertex of a ~1 M-vertex reference is more than the figure needs.
        d = mesh_distances(to_mm(fine_v[:: max(1, len(fine_v) // 250_000)].astype(np.float64)), vertices, triangles)
        stats.update(
            distance_mean_mm=float(d.mean()),
            distance_p99_mm=float(np.percentile(d, 99)),
            distance_max_mm=float(d.max()),
        )
    times["measure"] = time.perf_counter() - t0

    if options.edge == "half_maximum":
        # On the whole CT, so that profiles reach past the meshed box. Where the mask overruled
        # the CT the field is synthetic: vertices near those voxels stay, and the others'
        # profiles see the CT's own values.
        t0 = time.perf_counter()
        skip = None if mask is None else mask != (values > level)  # mask & (ct <= level) | ~mask & (ct > level)
        v_ct = v_back + offset
        moved_zyx, moved, edge = half_maximum_vertices(
            v_ct, values, level, ct.spacing[::-1], skip, options.half_maximum, noise_hu=noise, triangles=triangles
        )
        del skip
        vertices = vertices.copy()
        vertices[moved] = moved_zyx[moved] @ ct_from_zyx[:3, :3].T + ct_from_zyx[:3, 3]
        v_back[moved] = moved_zyx[moved] - offset
        stats.update(
            edge_moved_fraction=edge.moved_fraction,
            edge_move_median_mm=edge.move_median_mm,
            edge_move_p5_mm=edge.move_p5_mm,
            edge_move_p95_mm=edge.move_p95_mm,
            edge_blur_mm=edge.blur_mm,
            edge_left=edge.left,
        )
        times["edge"] = time.perf_counter() - t0
    outward = outward_fraction(v_back, triangles, f, sign)
    approximate = np.zeros(len(triangles), bool) if mask is None else \
        overruled_triangles(v_back + offset, triangles, mask, values, level)
    if options.edge == "half_maximum":
        approximate |= ~moved[triangles].all(axis=1)
    else:
        approximate[:] = True  # every vertex on the iso-surface, outside the true edge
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
        edge=options.edge,
        approximate_triangles=approximate,
        seconds={k: round(v, 3) for k, v in times.items()},
        **stats,
    )
    log.info(
        "surface at %g HU: %s route, %d marching-cubes triangles -> %d after cleaning/decimation, "
        "%d triangles of small pieces removed; distance to the full-resolution iso-surface "
        "mean %.3f / p99 %.3f / max %.3f mm; "
        "%.1f %% of triangles face the air; %.1f s",
        level, route, mc_triangles, surface.n_triangles, removed, surface.distance_mean_mm,
        surface.distance_p99_mm, surface.distance_max_mm, 100 * outward, times["total"],
    )  # fmt: skip
    if options.edge == "half_maximum":
        log.info(
            "edge at the half-maximum: %.1f %% of vertices moved, median %.3f mm (p5 %.3f, p95 %.3f; negative: "
            "into the tissue), blur sigma %s mm (z, y, x); left: %s",
            100 * surface.edge_moved_fraction, surface.edge_move_median_mm, surface.edge_move_p5_mm,
            surface.edge_move_p95_mm, "/".join(f"{b:.2f}" for b in surface.edge_blur_mm),
            ", ".join(f"{k} {v}" for k, v in surface.edge_left.items() if v) or "none",
        )  # fmt: skip
    return surface


def surface_from_segmentation(ct: CTVolume, segmentation, options: SurfaceOptions | None = None,
                              front_mm=None) -> Surface:
    """:func:`extract_surface` of a :class:`~servct_reg.ct.segment.Segmentation`'s tissue mask at its threshold."""
    level = segmentation.options.tissue_threshold_hu
    contrast_lo = max(level - segmentation.air_hu, 50.0) if np.isfinite(segmentation.air_hu) else 300.0
    contrast_hi = max(segmentation.tissue_hu - level, 50.0) if np.isfinite(segmentation.tissue_hu) else 300.0
    return extract_surface(
        ct, segmentation.tissue, level, options, inside_hu=level + contrast_lo, outside_hu=level - contrast_hi,
        front_mm=front_mm,
    )

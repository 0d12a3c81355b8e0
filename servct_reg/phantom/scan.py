"""The phantom's textured structured-light scan of the opened torso (paper sections 2.1, 2.6).

The paper's second sample was also scanned with a hand-held structured-light
scanner (Creaform Go SCAN 20), giving a textured surface mesh. The phantom makes
the same kind of mesh from its true surface, as a range image seen from above:

* rays on a regular grid in a plane above the body, looking down the anatomy's
  anterior-posterior axis (+y of the anatomy frame), hit the true surface of the
  state without the kidney fascia; so the scan holds what a scanner sees from
  above: the cut body surface around the opening and, through the opening, the
  cavity's floor and organs; never the undersides of overhangs (liver edges,
  the peritoneal fold, the cavity's rim) that the endoscope sees from inside;
* a grid point is kept where the surface faces both the projector (the ray) and
  the scanner's camera (tilted by the triangulation angle) within
  ``max_incidence_deg``, where the camera's line of sight is not blocked (holes
  in deep crevices), where the wet film's highlight under the scanner's own light
  does not saturate (holes at specular spots), and inside a ragged border;
* positions get Gaussian noise along the ray; cells whose four corners are kept
  and whose depth jump is small become two triangles; a few small loose
  fragments float a few mm off the surface;
* the grid is the texture parameterisation: the atlas is an orthographic image
  of the tissue albedo (:func:`.texture.surface_albedo`, with the endoscope's
  smooth material boundaries) lit by the scanner's diffuse light from its
  viewing direction plus ambient, ``texels_per_spacing`` texels per vertex step,
  shaded with the smooth normals (the micro-relief, which only tilts normals by
  1-4 %, shapes the highlights but is left out of the diffuse atlas) and only
  where triangles can sample it (black elsewhere); each vertex sits on a texel
  centre.

The mesh is then moved into the scanner's own frame by a seeded random rigid
transform; the truth records ``ct_from_scan``. Files (:func:`write_scan`):
``scan.obj`` + ``scan.mtl`` + ``scan_texture.png`` (sRGB) and a vertex-coloured
binary ``scan.ply``.
"""

from __future__ import annotations

import io
import time
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_dilation, distance_transform_edt, gaussian_filter
from scipy.spatial.transform import Rotation

from .. import frames, pngio
from ..errors import InputError
from ..outputs import atomic_file
from ..scan.mesh import ScanMesh
from .imaging import blend_materials, vertex_material_fractions, vertex_normals
from .texture import surface_albedo, surface_relief, surface_specularity

SCAN_OBJ, SCAN_MTL, SCAN_TEXTURE, SCAN_PLY = "scan.obj", "scan.mtl", "scan_texture.png", "scan.ply"
_GAMMA = 2.2  # sRGB-like encoding of the atlas, as the endoscope images are encoded


@dataclass(frozen=True)
class ScanOptions:
    """How the phantom's scanner samples the surface.

    Attributes
    ----------
    spacing_mm : float
        Grid step between vertices (0.2-0.5 mm for a Go SCAN 20-like scanner).
    noise_mm : float
        Standard deviation of the vertex noise along the viewing direction.
    max_incidence_deg : float
        Largest angle between the surface normal and the projector's or the
        camera's direction at which the scanner still measures.
    baseline_deg : float
        Angle between the projector and the camera (triangulation).
    specular_limit : float
        A point whose highlight under the scanner's light exceeds this fraction
        of a white diffuse surface's radiance saturates: no measurement.
    border_mm : float
        Mean width of the ragged band lost along the scan's outline.
    coverage : float
        The scanned outline's half-axes as fractions of the surface's footprint.
    n_fragments : int
        Small loose patches floating off the surface.
    texels_per_spacing : int
        Atlas resolution: texels per vertex step.
    ambient : float
        Ambient fraction of the scanner's light (the rest is diffuse from its direction).
    offset_mm : (float, float)
        Range of the distance of the scanner's frame origin from the scan's centre.
    """

    spacing_mm: float = 0.22
    noise_mm: float = 0.07
    max_incidence_deg: float = 72.0
    baseline_deg: float = 12.0
    specular_limit: float = 0.5
    border_mm: float = 3.0
    coverage: float = 0.47
    n_fragments: int = 6
    texels_per_spacing: int = 2
    ambient: float = 0.3
    offset_mm: tuple = (20.0, 60.0)

    def __post_init__(self):
        src = "scan options"
        if not 0.05 <= self.spacing_mm <= 5.0:
            raise InputError(src, f"spacing_mm must be in [0.05, 5], got {self.spacing_mm!r}")
        if not 0.0 <= self.noise_mm <= 1.0:
            raise InputError(src, f"noise_mm must be in [0, 1], got {self.noise_mm!r}")
        if not 10.0 <= self.max_incidence_deg < 90.0 or not 0.0 <= self.baseline_deg < 45.0:
            raise InputError(src, "max_incidence_deg must be in [10, 90) and baseline_deg in [0, 45)")
        if not (isinstance(self.texels_per_spacing, int) and 1 <= self.texels_per_spacing <= 4):
            raise InputError(src, "texels_per_spacing must be an integer from 1 to 4")
        if not 0.0 < self.coverage <= 0.5 or self.n_fragments < 0 or not 0.0 <= self.ambient <= 1.0:
            raise InputError(src, "coverage must be in (0, 0.5], n_fragments >= 0, ambient in [0, 1]")


@dataclass(frozen=True, eq=False)
class PhantomScan:
    """A simulated scan and how it was made.

    Attributes
    ----------
    mesh : ScanMesh
        Vertices in the scanner's frame (mm), per-corner UVs, the RGB atlas and
        per-vertex colours (the atlas at each vertex's texel).
    vertex_uvs : (N, 2) ndarray
        One UV per vertex (OBJ convention, v up); ``mesh.triangle_uvs`` is it per corner.
    ct_from_scan : (4, 4) ndarray
        The truth: scanner frame to CT (LPS) mm.
    stats : dict
        Vertex and triangle counts, spacing, noise, hole fraction, fragments, seconds.
    """

    mesh: ScanMesh
    vertex_uvs: np.ndarray
    ct_from_scan: np.ndarray
    stats: dict


def scanner_light(albedo, normals, towards_scanner, ambient: float) -> np.ndarray:
    """Linear radiance of surface points under the scanner's light: a diffuse
    light from the scanner's direction plus ambient (1 = white, facing it)."""
    n_dot_l = np.clip(normals @ np.asarray(towards_scanner, dtype=np.float64), 0.0, None)
    return albedo * (ambient + (1.0 - ambient) * n_dot_l)[:, None]


def _encode(radiance) -> np.ndarray:
    return np.round(255.0 * np.clip(radiance, 0.0, 1.0) ** (1.0 / _GAMMA)).astype(np.uint8)


def _smooth_noise(rng, shape, sigma_cells) -> np.ndarray:
    """A smooth random field of about unit standard deviation."""
    field = gaussian_filter(rng.normal(size=shape), sigma_cells, mode="wrap")
    return field / max(float(field.std()), 1e-12)


def _grid_cells(keep, depth, max_jump):
    """Two triangles per grid cell whose four corners are kept and whose depth
    range is below ``max_jump`` (flat indices into the grid)."""
    rows, cols = keep.shape
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, 1:]
    corners = np.stack([keep[:-1, :-1], keep[1:, :-1], keep[:-1, 1:], keep[1:, 1:]])
    depth = np.where(keep, depth, 0.0)
    z = np.stack([depth[:-1, :-1], depth[1:, :-1], depth[:-1, 1:], depth[1:, 1:]])
    ok = corners.all(axis=0) & (z.max(axis=0) - z.min(axis=0) < max_jump)
    # Row index grows down the image (caudal), column to the patient's left:
    # (a, b, c) is counter-clockwise seen from the scanner (checked by the caller).
    first = np.stack([a[ok], b[ok], c[ok]], axis=1)
    second = np.stack([c[ok], b[ok], d[ok]], axis=1)
    return np.concatenate([first, second])


def _shading_normals(scene, materials, ids, bary, points_ct, texture_seed, relief: bool):
    """Material (with the endoscope's smooth boundaries) and unit shading normal at ray hits:
    interpolated vertex normals, facing like the hit face, optionally with the micro-relief."""
    bary = np.asarray(bary, dtype=np.float64)
    fractions, mixed = vertex_material_fractions(scene, materials)
    mats = blend_materials(scene, materials, fractions, mixed, ids, bary, points_ct, texture_seed, 0.15)
    tri = scene.triangles[ids]
    vn = vertex_normals(scene)
    normal = ((1 - bary[:, 0] - bary[:, 1])[:, None] * vn[tri[:, 0]] + bary[:, 0:1] * vn[tri[:, 1]]
              + bary[:, 1:2] * vn[tri[:, 2]])
    face = scene.face_normals[ids]
    normal *= np.where(np.einsum("ij,ij->i", normal, face) < 0, -1.0, 1.0)[:, None]
    length = np.linalg.norm(normal, axis=1)
    normal = np.where((length > 1e-6)[:, None], normal / np.maximum(length, 1e-12)[:, None], face)
    if relief:
        tilt = surface_relief(points_ct, mats, texture_seed).astype(np.float64)
        tilt -= np.einsum("ij,ij->i", tilt, normal)[:, None] * normal
        normal = normal + tilt
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    return mats, normal


def simulate_scan(anatomy, surface, scene, texture_seed: int, rng: np.random.Generator,
                  options: ScanOptions = ScanOptions()) -> PhantomScan:
    """Scan the phantom's true surface from above (see the module notes).

    Parameters
    ----------
    anatomy : Anatomy
        Gives the body frame: the scanner looks along the anatomy's +y (posterior).
    surface : TrueSurface
        The surface scanned (the state without the kidney fascia).
    scene : SurfaceScene
        ``surface.scene()``.
    texture_seed : int
        The phantom's texture seed (the endoscope images use the same).
    rng : numpy.random.Generator
        Noise, holes, border, fragments and the scanner's frame.
    options : ScanOptions

    Returns
    -------
    PhantomScan
    """
    start = time.perf_counter()
    k = options.texels_per_spacing
    h = options.spacing_mm / k
    rot = anatomy.ct_from_anatomy[:3, :3]
    down = rot[:, 1]  # the viewing direction in CT: anatomy +y, into the body
    towards = -down
    local = anatomy.to_anatomy(surface.vertices)
    lo, hi = local.min(axis=0), local.max(axis=0)
    # Texel grid: column along anatomy x (patient left), row down anatomy z (cranial at the top).
    n_cols = int(np.floor((hi[0] - lo[0]) / options.spacing_mm)) * k + 1
    n_rows = int(np.floor((hi[2] - lo[2]) / options.spacing_mm)) * k + 1
    x = lo[0] + h * np.arange(n_cols)
    z = hi[2] - h * np.arange(n_rows)
    xx, zz = np.meshgrid(x, z)
    plane = np.stack([xx, np.full_like(xx, lo[1] - 20.0), zz], axis=-1)
    origins = anatomy.to_ct(plane.reshape(-1, 3)).reshape(n_rows, n_cols, 3)
    # Vertex grid (every k-th texel) first: what the scanner measures.
    vsel = (slice(0, None, k), slice(0, None, k))
    v_origins = origins[vsel]
    hits = scene.cast(v_origins, np.broadcast_to(down, v_origins.shape))
    v_hit = hits.hit
    v_t = np.where(v_hit, hits.t, np.nan)
    v_pts = v_origins + np.nan_to_num(v_t)[..., None] * down
    v_face = np.zeros(v_pts.shape)
    v_face[v_hit] = scene.face_normals[hits.triangle_ids[v_hit]]
    camera = Rotation.from_rotvec(np.radians(options.baseline_deg) * rot[:, 2]).apply(towards)
    cos_max = np.cos(np.radians(options.max_incidence_deg))
    facing = v_hit & (v_face @ towards > cos_max) & (v_face @ camera > cos_max)
    blocked = np.zeros_like(v_hit)
    probe = v_pts[facing] + 0.05 * v_face[facing]
    blocked[facing] = scene.segment_blocked(probe, probe + 400.0 * camera, 0.0)
    # The wet film's highlight: the scanner's camera looks along its light, so the
    # half vector is the light direction; the micro-relief breaks it into spots.
    mats, normal = _shading_normals(scene, surface.materials, hits.triangle_ids[v_hit],
                                    hits.barycentric[v_hit], v_pts[v_hit], texture_seed, relief=True)
    ks, shininess = surface_specularity(mats)
    highlight = np.zeros(v_hit.shape)
    highlight[v_hit] = ks * (shininess + 8) / 8 * np.clip(normal @ towards, 0.0, 1.0) ** shininess
    specular = highlight > options.specular_limit
    # The scanned outline: a superellipse over the footprint with a ragged edge.
    rows, cols = v_hit.shape
    vx, vz = xx[vsel], zz[vsel]
    cx, cz = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[2] + hi[2])
    ax, az = options.coverage * (hi[0] - lo[0]), options.coverage * (hi[2] - lo[2])
    ragged = _smooth_noise(rng, (rows, cols), 8.0 / options.spacing_mm)
    radius = (np.abs((vx - cx) / ax) ** 4 + np.abs((vz - cz) / az) ** 4) ** 0.25
    inside = radius < 1.0 + 0.04 * ragged
    fine = _smooth_noise(rng, (rows, cols), 1.5 / options.spacing_mm)
    edge = distance_transform_edt(inside & v_hit) * options.spacing_mm
    border = edge < options.border_mm * np.clip(1.0 + 0.7 * fine, 0.1, None)
    keep = facing & ~blocked & ~specular & inside & ~border

    noise = rng.normal(0.0, options.noise_mm, (rows, cols))
    depth = np.where(keep, v_t + noise, np.nan)
    ct_grid = v_pts + noise[..., None] * down
    tris = _grid_cells(keep, depth, max(5.0 * options.spacing_mm, 1.0))
    used = np.unique(tris)
    remap = np.full(rows * cols, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    vertices = ct_grid.reshape(-1, 3)[used]
    triangles = remap[tris]
    r_tex, c_tex = np.divmod(used, cols)
    texel = np.stack([r_tex * k, c_tex * k], axis=1)

    # Loose fragments: small patches of surface a few mm off it, tilted.
    frag_v, frag_t, frag_texel = [vertices], [triangles], [texel]
    n_v = len(vertices)
    kept_cells = np.flatnonzero(keep.ravel())
    n_frag = 0
    for _ in range(options.n_fragments):
        centre = kept_cells[rng.integers(len(kept_cells))]
        r0, c0 = divmod(int(centre), cols)
        radius_cells = int(np.ceil(rng.uniform(1.0, 2.5) / options.spacing_mm))
        rr, cc = np.mgrid[-radius_cells:radius_cells + 1, -radius_cells:radius_cells + 1]
        disc = (rr**2 + cc**2 <= radius_cells**2)
        rr, cc = rr + r0, cc + c0
        inb = (rr >= 0) & (rr < rows) & (cc >= 0) & (cc < cols)
        patch = np.zeros((rows, cols), dtype=bool)
        patch[rr[disc & inb], cc[disc & inb]] = True
        patch &= v_hit
        p_tris = _grid_cells(patch, np.where(patch, v_t, np.nan), max(5.0 * options.spacing_mm, 1.0))
        if len(p_tris) == 0:
            continue
        p_used = np.unique(p_tris)
        p_map = np.full(rows * cols, -1, dtype=np.int64)
        p_map[p_used] = np.arange(len(p_used)) + n_v
        p_pts = v_pts.reshape(-1, 3)[p_used]
        mid = p_pts.mean(axis=0)
        turn = Rotation.from_rotvec(np.radians(rng.uniform(10.0, 30.0)) * _unit(rng.normal(size=3)))
        lift = rng.uniform(2.0, 6.0)
        p_pts = turn.apply(p_pts - mid) + mid + lift * towards
        p_pts += rng.normal(0.0, options.noise_mm, (len(p_pts), 1)) * down
        pr, pc = np.divmod(p_used, cols)
        frag_v.append(p_pts)
        frag_t.append(p_map[p_tris])
        frag_texel.append(np.stack([pr * k, pc * k], axis=1))
        n_v += len(p_used)
        n_frag += 1
    vertices = np.concatenate(frag_v)
    triangles = np.concatenate(frag_t)
    texel = np.concatenate(frag_texel)

    # The atlas, where triangles can sample it: texels of the cells around used vertices.
    used_grid = np.zeros((rows, cols), dtype=bool)
    used_grid[texel[:, 0] // k, texel[:, 1] // k] = True
    near = binary_dilation(used_grid, np.ones((3, 3), dtype=bool))
    need = near[np.arange(n_rows) // k][:, np.arange(n_cols) // k]
    t_hits = scene.cast(origins[need], np.broadcast_to(down, (int(need.sum()), 3)), exact=False)
    got = t_hits.hit
    sel = np.flatnonzero(need.ravel())[got]
    t_pts = origins[need][got] + t_hits.t[got, None] * down
    mats, normal = _shading_normals(scene, surface.materials, t_hits.triangle_ids[got], t_hits.barycentric[got],
                                    t_pts, texture_seed, relief=False)
    albedo = surface_albedo(t_pts, mats, texture_seed).astype(np.float64)
    atlas = np.zeros((n_rows * n_cols, 3), dtype=np.uint8)
    atlas[sel] = _encode(scanner_light(albedo, normal, towards, options.ambient))
    atlas = atlas.reshape(n_rows, n_cols, 3)
    # Face the scanner: flip the winding if the grid's order points away from it.
    e1 = vertices[triangles[:, 1]] - vertices[triangles[:, 0]]
    e2 = vertices[triangles[:, 2]] - vertices[triangles[:, 0]]
    if np.median(np.cross(e1, e2) @ towards) < 0:
        triangles = triangles[:, ::-1].copy()

    # The scanner's own frame: a random rotation, its origin tens of mm from the scan's centre.
    centre = vertices.mean(axis=0)
    turn = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    offset = _unit(rng.normal(size=3)) * rng.uniform(*options.offset_mm)
    scan_from_ct = frames.rigid(turn, offset - turn @ centre)
    ct_from_scan = frames.invert(scan_from_ct)
    uv = np.stack([(texel[:, 1] + 0.5) / n_cols, 1.0 - (texel[:, 0] + 0.5) / n_rows], axis=1)
    mesh = ScanMesh(frames.apply(scan_from_ct, vertices), triangles, uv[triangles], atlas,
                    atlas[texel[:, 0], texel[:, 1]], source="phantom scan")
    scanned = inside & v_hit & ~border
    stats = {
        "n_vertices": int(len(vertices)), "n_triangles": int(len(triangles)),
        "spacing_mm": options.spacing_mm, "noise_mm": options.noise_mm,
        "texture_size": [n_cols, n_rows], "texel_mm": h,
        "hole_fraction": float(1.0 - np.sum(keep & scanned) / max(int(np.sum(scanned)), 1)),
        "holes": {"grazing": int(np.sum(scanned & ~facing)), "occluded": int(np.sum(scanned & blocked)),
                  "specular": int(np.sum(scanned & facing & ~blocked & specular))},
        "n_fragments": n_frag,
        "seconds": round(time.perf_counter() - start, 2),
    }
    return PhantomScan(mesh, uv, ct_from_scan, stats)


def _unit(v):
    return np.asarray(v, dtype=np.float64) / np.linalg.norm(v)


def _format_rows(fmt: str, values) -> str:
    """Format an (N, K) array as N lines in one C-level operation (fast for 10^6 rows)."""
    values = np.asarray(values)
    return (fmt * len(values)) % tuple(values.ravel().tolist()) if len(values) else ""


def obj_text(scan: PhantomScan, mtl_name: str = SCAN_MTL) -> str:
    """The OBJ text of a scan: positions (4 decimals, mm), one UV per vertex
    (6 decimals), faces ``v/vt`` (1-based)."""
    mesh = scan.mesh
    buf = io.StringIO()
    buf.write("# servct-reg phantom structured-light scan, scanner frame, millimetres\n")
    buf.write(f"mtllib {mtl_name}\n")
    buf.write(_format_rows("v %.4f %.4f %.4f\n", mesh.vertices))
    buf.write(_format_rows("vt %.6f %.6f\n", scan.vertex_uvs))
    buf.write("usemtl scan\n")
    f = mesh.triangles + 1
    buf.write(_format_rows("f %d/%d %d/%d %d/%d\n", np.repeat(f, 2, axis=1)))
    return buf.getvalue()


def write_scan(folder, scan: PhantomScan) -> dict:
    """Write ``scan.obj``, ``scan.mtl``, ``scan_texture.png`` and ``scan.ply`` into ``folder``.

    Returns
    -------
    dict
        The file names by role (``obj``, ``mtl``, ``texture``, ``ply``).
    """
    from pathlib import Path

    folder = Path(folder)
    mesh = scan.mesh
    pngio.write_bgr8(folder / SCAN_TEXTURE, np.ascontiguousarray(mesh.texture[..., ::-1]))  # RGB -> BGR
    with atomic_file(folder / SCAN_MTL, force=True) as tmp:
        tmp.write_text("# servct-reg phantom scan material\nnewmtl scan\nKa 1.0 1.0 1.0\nKd 1.0 1.0 1.0\n"
                       f"Ks 0.0 0.0 0.0\nillum 1\nmap_Kd {SCAN_TEXTURE}\n", encoding="ascii")
    with atomic_file(folder / SCAN_OBJ, force=True) as tmp:
        tmp.write_text(obj_text(scan), encoding="ascii")
    n, m = mesh.n_vertices, mesh.n_triangles
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        "comment servct-reg phantom structured-light scan, scanner frame, millimetres\n"
        f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {m}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    verts = np.zeros(n, dtype=[("p", "<f4", (3,)), ("c", "u1", (3,))])
    verts["p"] = mesh.vertices
    verts["c"] = mesh.vertex_colors
    faces = np.zeros(m, dtype=[("n", "u1"), ("v", "<i4", (3,))])
    faces["n"] = 3
    faces["v"] = mesh.triangles
    with atomic_file(folder / SCAN_PLY, force=True) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header)
            fh.write(verts.tobytes())
            fh.write(faces.tobytes())
    return {"obj": SCAN_OBJ, "mtl": SCAN_MTL, "texture": SCAN_TEXTURE, "ply": SCAN_PLY}

"""Exact ray casting of the calibration object on its table (plane, box, cylinders, spheres).

Rays are given in board coordinates (origins and unit directions); every hit reports
its distance, surface normal (facing the ray), and what was hit, so the photos and the
endoscope images shade the same geometry that the CT is made of.
"""

from __future__ import annotations

import numpy as np

from .layout import Solid

# Hit kinds
MISS, TABLE, PLATE, PRINT, POST, BEAD = 0, 1, 2, 3, 4, 5


def _sphere(o, d, centre, radius):
    oc = o - centre
    b = np.einsum("ij,ij->i", oc, d)
    c = np.einsum("ij,ij->i", oc, oc) - radius * radius
    disc = b * b - c
    t = np.full(len(o), np.inf)
    ok = disc >= 0
    root = np.sqrt(np.where(ok, disc, 0.0))
    near = -b - root
    t[ok & (near > 1e-9)] = near[ok & (near > 1e-9)]
    return t


def _post(o, d, xy, radius, z_top):
    """Vertical cylinder side from z = z_top (< 0) to z = 0."""
    ox, oy = o[:, 0] - xy[0], o[:, 1] - xy[1]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = ox * d[:, 0] + oy * d[:, 1]
    c = ox * ox + oy * oy - radius * radius
    with np.errstate(divide="ignore", invalid="ignore"):
        disc = b * b - a * c
        ok = (disc >= 0) & (a > 1e-12)
        t = (-b - np.sqrt(np.where(ok, disc, 0.0))) / np.where(a > 1e-12, a, 1.0)
    z = o[:, 2] + t * d[:, 2]
    hit = ok & (t > 1e-9) & (z >= z_top) & (z <= 0.0)
    return np.where(hit, t, np.inf)


def _box(o, d, lo, hi):
    """Entry distance into an axis-aligned box and the axis of the entry face (slabs, one axis at a time)."""
    n = len(d)
    entry = np.full(n, -np.inf)
    leave = np.full(n, np.inf)
    axis = np.zeros(n, dtype=np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in range(3):
            inv = 1.0 / d[:, a]
            t1 = (lo[a] - o[:, a]) * inv
            t2 = (hi[a] - o[:, a]) * inv
            near = np.fmin(t1, t2)  # fmin/fmax skip the NaN of a ray along a slab face
            farther = np.fmax(t1, t2)
            later = near > entry
            entry = np.where(later, near, entry)
            axis[later] = a
            leave = np.fmin(leave, farther)
    hit = (entry <= leave) & (entry > 1e-9)
    return np.where(hit, entry, np.inf), axis


def cast(geom: Solid, origins, dirs, table: bool = True, objects: bool = True):
    """Nearest hit of each ray.

    Parameters
    ----------
    geom : Solid
    origins : (N, 3) or (3,) array_like
        Ray origins, board mm.
    dirs : (N, 3) array_like
        Unit directions, board frame.
    table : bool
        Include the table plane z = plate thickness (the photos); the endoscope
        images and the CT see the object alone.
    objects : bool
        Include the plate, posts and beads (False: rays known to miss them, the table alone).

    Returns
    -------
    t : (N,) ndarray
        Distance along the ray (inf: miss).
    kind : (N,) int ndarray
        MISS, TABLE, PLATE, PRINT, POST or BEAD.
    index : (N,) int ndarray
        Bead / post index (-1 otherwise).
    normal : (N, 3) ndarray
        Unit outward normal at the hit.
    """
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape)
    n = len(d)
    best = np.full(n, np.inf)
    kind = np.zeros(n, dtype=np.int64)
    index = np.full(n, -1, dtype=np.int64)
    normal = np.zeros((n, 3))

    if table:
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = (geom.thickness - o[:, 2]) / d[:, 2]
        tt = np.where((tt > 1e-9) & np.isfinite(tt), tt, np.inf)
        upd = tt < best
        best[upd], kind[upd] = tt[upd], TABLE
        normal[upd] = (0.0, 0.0, -1.0)

    if not objects:
        return best, kind, index, normal
    # Only rays that enter the object's bounding box can hit the plate, posts or beads.
    lo, hi = bounds(geom)
    inside = np.all((o > lo) & (o < hi), axis=1)
    near = np.flatnonzero(np.isfinite(_box(o, d, lo, hi)[0]) | inside)
    parts = _object_hits(geom, o[near], d[near], best[near], kind[near], index[near], normal[near])
    for full, part in zip((best, kind, index, normal), parts):
        full[near] = part
    return best, kind, index, normal


def bounds(geom: Solid):
    """(lo, hi) corners of a box around the plate, posts and beads."""
    lo = np.minimum(geom.plate_lo, (geom.bead_centres - geom.bead_radii[:, None]).min(axis=0)) - 1e-3
    hi = np.maximum(geom.plate_hi, (geom.bead_centres + geom.bead_radii[:, None]).max(axis=0)) + 1e-3
    return lo, hi


def _object_hits(geom, o, d, best, kind, index, normal):
    tb, axis = _box(o, d, geom.plate_lo, geom.plate_hi)
    upd = tb < best
    best[upd], kind[upd] = tb[upd], PLATE
    face = np.zeros((int(upd.sum()), 3))
    face[np.arange(len(face)), axis[upd]] = -np.sign(d[upd, axis[upd]])
    normal[upd] = face

    for k in range(len(geom.bead_radii)):
        tp = _post(o, d, geom.post_xy[k], geom.post_radius, geom.post_top_z[k])
        upd = tp < best
        if upd.any():
            best[upd], kind[upd], index[upd] = tp[upd], POST, k
            p = o[upd] + tp[upd, None] * d[upd]
            radial = np.c_[p[:, 0] - geom.post_xy[k, 0], p[:, 1] - geom.post_xy[k, 1], np.zeros(len(p))]
            normal[upd] = radial / np.linalg.norm(radial, axis=1, keepdims=True)
        ts = _sphere(o, d, geom.bead_centres[k], geom.bead_radii[k])
        upd = ts < best
        if upd.any():
            best[upd], kind[upd], index[upd] = ts[upd], BEAD, k
            p = o[upd] + ts[upd, None] * d[upd]
            normal[upd] = (p - geom.bead_centres[k]) / geom.bead_radii[k]

    # The plate's top face inside the printed sheet is the print.
    top = kind == PLATE
    if top.any():
        p = o[top] + best[top, None] * d[top]
        on_print = ((np.abs(p[:, 2]) < 1e-6) & (p[:, 0] >= geom.print_lo[0]) & (p[:, 0] <= geom.print_hi[0])
                    & (p[:, 1] >= geom.print_lo[1]) & (p[:, 1] <= geom.print_hi[1]))
        sel = np.flatnonzero(top)[on_print]
        kind[sel] = PRINT
    return best, kind, index, normal


def shadowed(geom: Solid, points, to_light) -> np.ndarray:
    """Whether the beads or posts block the light (unit direction ``to_light``) at ``points``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    d = np.broadcast_to(np.asarray(to_light, dtype=np.float64), p.shape)
    o = p + 1e-4 * d
    blocked = np.zeros(len(p), dtype=bool)
    lo, hi = bounds(geom)
    inside = np.all((o > lo) & (o < hi), axis=1)
    near = np.flatnonzero(np.isfinite(_box(o, d, lo, hi)[0]) | inside)
    o, d = o[near], d[near]
    hit = np.zeros(len(near), dtype=bool)
    for k in range(len(geom.bead_radii)):
        hit |= np.isfinite(_sphere(o, d, geom.bead_centres[k], geom.bead_radii[k]))
        hit |= np.isfinite(_post(o, d, geom.post_xy[k], geom.post_radius, geom.post_top_z[k]))
    blocked[near] = hit
    return blocked


# Linear RGB reflectance of the plastics (the beads' colours are their own).
PLATE_RGB = np.array([0.64, 0.62, 0.60])
POST_RGB = np.array([0.70, 0.74, 0.75])
PAPER_RGB = np.array([1.0, 1.0, 0.97])


def srgb_to_linear(c):
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def materials(geom: Solid, points, kind, index):
    """Linear RGB albedo (N, 3), specular strength (N,) and Blinn-Phong exponent (N,)
    of hits on the object (the table's texture is the caller's)."""
    n = len(kind)
    albedo = np.zeros((n, 3))
    spec = np.zeros(n)
    shin = np.full(n, 20.0)
    m = kind == PLATE
    albedo[m], spec[m] = PLATE_RGB, 0.08
    m = kind == PRINT
    albedo[m] = print_albedo(geom, points[m, :2])[:, None] * PAPER_RGB
    spec[m] = 0.04
    m = kind == POST
    albedo[m], spec[m] = POST_RGB, 0.1
    m = kind == BEAD
    albedo[m] = srgb_to_linear(geom.bead_rgb[index[m]])
    spec[m], shin[m] = 0.5, 60.0  # glazed ceramic
    return albedo, spec, shin


def print_albedo(geom: Solid, xy) -> np.ndarray:
    """Reflectance of the printed sheet at board (x, y): black squares, white paper."""
    s = geom.square_mm
    cols, rows = geom.board
    i = np.floor(xy[:, 0] / s).astype(np.int64)
    j = np.floor(xy[:, 1] / s).astype(np.int64)
    # Squares span i in [-1, cols - 1], j in [-1, rows - 1]; square (-1, -1) is dark, so
    # inner corner (0, 0) is where four squares meet, as cv2.findChessboardCorners sees it.
    dark = (i >= -1) & (i <= cols - 1) & (j >= -1) & (j <= rows - 1) & ((i + j) % 2 == 0)
    return np.where(dark, 0.04, 0.85)

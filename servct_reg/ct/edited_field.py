"""The surface field where the segmentation overrules the CT (paper section 2.3).

The tissue surface is the ``level`` iso-surface of a field that is the CT where
the tissue mask and the threshold agree. Where they disagree (voxels a user
painted in or out, filled enclosed air, the removed endoscope and its streaks),
:func:`edited_field` writes values whose ``level`` crossing lies where the edit
means the surface to be, to a fraction of a voxel, instead of the hard values of
:func:`~servct_reg.ct.surface.masked_field` (a binary voxel staircase):

1. Thin painted structures with a ridge. A membrane far thinner than a voxel
   shows in the CT as a faint partial-volume ridge below the threshold, and the
   user paints it as a brush stroke about two voxels thick. Forced-in voxels
   (mask, CT at or below the level) are thin unless the mask there holds a ball
   of ``thin_voxels`` (the mask's opening: a filled pocket under its roof is
   thick, a membrane two voxels off a bowel loop thin). Round them the CT,
   with thick tissue and its rim read as air, is smoothed; the ridge is found
   along the Hessian's most negative eigenvector (the sheet normal) by an
   intensity-weighted centroid across the sheet, kept where its peak stands
   ``ridge_snr`` noise deviations above the local air, and averaged over its
   neighbours (plane, normal, thickness; points at the sheet's rim, where the
   smoothed ridge bends round, are dropped). The thickness is the signal's
   integral across the sheet, ``t = integral (I - air) ds / (tissue - air)``,
   which partial volume and smoothing conserve. The field in the stroke and the
   air next to it is a tent ``level + slope (w - |s - c|)`` of the signed
   distance ``s`` to the ridge: faces at ``c +- w``, ``w = max(t / 2, closure)``.
   Without ``front_zyx`` the band is centred (``c = 0``); with it (the side the
   camera sees the sheets from, e.g. the endoscope's tip) the face towards it is
   put on the true face (``c = t / 2 - w``) and the rest of the band, which only
   closure needs, lies behind. The stroke's own voxels above the level keep their
   CT value unless the tent's is higher; stroke voxels the ridge does not cover
   (more than ``RIM_VOXELS`` past its points) are left to 2.

   Closure. A sheet thinner than the grid resolves gets holes in marching cubes.
   Measured (scikit-image's Lewiner marching cubes on tent fields of planes in
   about 120 random orientations at random offsets, in an isotropic and a
   0.9/0.7/0.5 mm grid): no ray passes through the sheet for half-widths from
   ``0.51 (p1 + p2)`` on, and no tunnel at all (Euler characteristic 2) from
   ``0.52 (p1 + p2 + p3)``, where ``p1 >= p2 >= p3`` are ``|n_i| h_i``, the
   voxel steps projected on the normal (:func:`closure_half_width`). For
   isotropic voxels that is 0.51 voxel for a sheet facing a grid axis and up to
   0.72 (see-through) or 0.90 (tunnel-free) for a diagonal one; below, holes open
   at some offsets of the sheet to the grid, not monotonically (near-diagonal
   sheets close at 0.36 voxel at some offsets and open again up to 0.58). The
   see-through bound leaves sub-voxel tunnels (in ten random orientations at
   most 3e-5 of rays cast at random passed). ``tunnel_free`` chooses; by
   default tunnel-free when the front is given (the back face is free to move)
   and see-through-free when it is not (the faces then stay as close to the
   ridge as they can). So the symmetric
   sheet's faces lie about 0.5-0.7 voxel from the ridge whatever the true
   thickness; only the front face can be put on the true face.

2. Other mask boundaries (filled cavities and pockets, removed streaks and
   tissue next to the endoscope, strokes without a ridge): the mask smoothed by
   a Gaussian of ``boundary_sigma_voxels`` mapped back to a signed distance
   through the inverse normal CDF, with the shift smoothing gives a curved
   boundary undone (:func:`_smoothed_distance`), so the crossing is the
   anti-aliased boundary instead of the voxel staircase. It is written in the
   forced voxels within two voxels of a forced voxel at the boundary, and in the
   unforced voxels of the mask's other side next to one. Structures one voxel
   thin that smoothing would erase are kept on their side. Steps longer than
   about three voxels (a boundary within some 20 degrees of a grid plane) are
   rounded, not removed; another boundary within about two voxels (a thin
   shell) pulls the smoothed one towards it.

3. Every other voxel keeps its CT value, so the unedited surface does not move;
   forced voxels with no face neighbour on the mask's other side (enclosed
   fills, the endoscope's halo in the air) take no part in the surface and keep
   the hard values ``inside_hu`` / ``outside_hu``.

The work is done in the bounding boxes of the forced voxels at the mask's
boundary (16-voxel blocks grouped by connectivity), so a CT with a few edits
costs about as much as its edits: 1-2 s for a 300 x 300 x 200 crop with three
membrane strokes and an endoscope, 0.3 s for the small phantom's CT.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree
from scipy.special import ndtri

from .. import optioncheck as check
from ..errors import InputError

log = logging.getLogger(__name__)

#: Measured closure of tent sheets in marching cubes (module notes): no ray sees through from
#: this times (p1 + p2) on; no tunnel at all (Euler characteristic 2) from the second times (p1 + p2 + p3).
SEE_THROUGH_FREE = 0.51
TUNNEL_FREE = 0.52

#: The sheet covers the stroke this far (voxels) in its plane past the ridge points round it.
RIM_VOXELS = 2.0

#: Smoothing (voxels) of the mask for the boundary's normal and curvature.
CURVATURE_SIGMA_VOXELS = 1.5

_BLOCK = 16  # voxels per block edge when grouping forced voxels into boxes
_PAD = 8  # voxels of context around the forced voxels (smoothing, profiles, rings)
_CUBE = np.ones((3, 3, 3), bool)


@dataclass(frozen=True)
class EditedFieldOptions:
    """Parameters of :func:`edited_field`.

    Attributes
    ----------
    ridge_sigma_voxels : float
        Gaussian smoothing of the CT before its ridges are found.
    ridge_snr : float
        A ridge is kept where its smoothed peak is this many (smoothed) noise
        standard deviations above the local air.
    thin_voxels : float
        Forced-in voxels are thin unless they lie in a part of the mask that
        holds a ball of this radius (in geometric-mean voxels).
    boundary_sigma_voxels : float
        Gaussian smoothing of the mask at the other boundaries.
    closure_factor : float
        The sheets' half-width is at least this times the measured minimum for
        a closed marching-cubes sheet (a margin for the ridge's own noise).
    tunnel_free : bool or None
        Which minimum (:func:`closure_half_width`): True, no tunnel through the
        sheet at all; False, none a ray can see through (thinner, but sub-voxel
        tunnels remain); None, True when the sheets' front side is given (their
        back face is free to move) and False otherwise.
    """

    ridge_sigma_voxels: float = 0.8
    ridge_snr: float = 4.0
    thin_voxels: float = 2.5
    boundary_sigma_voxels: float = 1.0
    closure_factor: float = 1.05
    tunnel_free: bool | None = None

    def __post_init__(self):
        self.validate()  # refused when made, before any CT is read

    def validate(self) -> EditedFieldOptions:
        check.number("ridge_sigma_voxels", self.ridge_sigma_voxels, minimum=0.7, maximum=3.0)
        check.number("ridge_snr", self.ridge_snr, minimum=0.0, strict=True)
        check.number("thin_voxels", self.thin_voxels, minimum=0.5, maximum=6.0)
        check.number("boundary_sigma_voxels", self.boundary_sigma_voxels, minimum=0.3, maximum=3.0)
        check.number("closure_factor", self.closure_factor, minimum=1.0, maximum=3.0)
        if self.tunnel_free not in (None, True, False):
            raise InputError("tunnel_free", f"must be True, False or None, got {self.tunnel_free!r}")
        return self


def closure_half_width(normals, spacing, tunnel_free: bool = False) -> np.ndarray:
    """Smallest half-width (mm) of a tent sheet with these unit normals that
    marching cubes meshes closed on a grid of ``spacing`` (measured; module notes).

    Parameters
    ----------
    normals : (..., 3) array_like
        Unit normals in the grid's axes (z, y, x), mm space.
    spacing : (3,) array_like
        Voxel size along (z, y, x), mm.
    tunnel_free : bool
        False: no ray passes through the sheet, ``SEE_THROUGH_FREE (p1 + p2)``;
        True: no tunnel at all, ``TUNNEL_FREE (p1 + p2 + p3)``, where ``p1 >= p2
        >= p3`` are ``|n_i| h_i``, the voxel steps projected on the normal.

    Returns
    -------
    (...) ndarray
    """
    p = np.sort(np.abs(np.asarray(normals, dtype=np.float64)) * np.asarray(spacing, dtype=np.float64), axis=-1)
    if tunnel_free:
        return TUNNEL_FREE * p.sum(axis=-1)
    return SEE_THROUGH_FREE * (p[..., 2] + p[..., 1])


def edited_field(values, mask, level_hu: float, inside_hu: float, outside_hu: float, spacing,
                 options: EditedFieldOptions | None = None, *, air_hu: float | None = None,
                 tissue_hu: float | None = None, front_zyx=None) -> np.ndarray:  # fmt: skip
    """The field to mesh at ``level_hu``: the CT, with the mask's edits placed sub-voxel (paper 2.3).

    A drop-in replacement for :func:`~servct_reg.ct.surface.masked_field` that
    also needs the voxel size: thin painted structures are meshed as a sheet
    about the CT's partial-volume ridge, other mask boundaries as the smoothed
    mask, and the unedited CT is left as it is (module notes).

    Parameters
    ----------
    values : (z, y, x) array_like
        CT values, HU.
    mask : (z, y, x) bool array or None
        Tissue mask; None: the CT itself (a float32 copy).
    level_hu : float
        Iso-value the field will be meshed at (the tissue threshold).
    inside_hu, outside_hu : float
        Values of forced-in / forced-out voxels away from any boundary, either
        side of the level (as for ``masked_field``).
    spacing : (3,) array_like
        Voxel size along (z, y, x), mm.
    options : EditedFieldOptions, optional
    air_hu : float, optional
        Air value for the ridges' signal; default: the median CT value of the
        air around each group of edits.
    tissue_hu : float, optional
        Value of the thin tissue, for its thickness; default ``2 level_hu -
        outside_hu`` (the callers mirror the tissue's contrast about the level
        to make ``outside_hu``).
    front_zyx : (3,) array_like, optional
        A point (array index coordinates, z, y, x) on the side the sheets are
        seen from (the camera, the endoscope). Given, each sheet's face towards
        it is put on the true face and the band needed for closure extends
        behind it; None: the two faces are placed symmetrically.

    Returns
    -------
    (z, y, x) ndarray of float32

    Raises
    ------
    InputError
        Mask of another shape, a bad spacing, or ``inside_hu``/``outside_hu``
        not either side of the level.
    """
    t0 = time.perf_counter()
    ct = np.asarray(values)
    f = np.array(ct, dtype=np.float32)  # always a copy, made once
    if mask is None:
        return f
    mask = np.asarray(mask, bool)
    if mask.shape != f.shape or f.ndim != 3:
        raise InputError("mask", f"shape {mask.shape} differs from the CT's {f.shape}")
    spacing = np.asarray(spacing, dtype=np.float64).reshape(-1)
    if spacing.shape != (3,) or not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
        raise InputError("spacing", f"must be three positive voxel sizes (z, y, x) in mm, got {spacing.tolist()}")
    level = float(level_hu)
    if not float(inside_hu) > level > float(outside_hu):
        raise InputError("inside_hu/outside_hu", "must lie either side of the level")
    options = (options or EditedFieldOptions()).validate()
    tissue = 2.0 * level - float(outside_hu) if tissue_hu is None else float(tissue_hu)
    front = None if front_zyx is None else np.asarray(front_zyx, dtype=np.float64).reshape(3)

    forced_in = mask & (f <= level)
    forced_out = ~mask & (f > level)
    f[forced_in] = inside_hu
    f[forced_out] = outside_hu
    forced = forced_in | forced_out
    # Only forced voxels at the mask's boundary (a face neighbour on its other side) take part in
    # the surface; the rest (enclosed fills, the endoscope's halo in the air) keep the hard values.
    at_boundary = (forced_in & _touches(~mask)) | (forced_out & _touches(mask))
    stats = {"boxes": 0, "ridge_points": 0, "sheet_voxels": 0, "smoothed_voxels": 0}
    for box in _boxes(at_boundary, _PAD):
        stats["boxes"] += 1
        _edit_box(f, ct, mask, forced_in, forced_out, box, level, float(inside_hu), float(outside_hu),
                  spacing, options, air_hu, tissue, front, stats)  # fmt: skip
    log.info(
        "edited field: %d forced voxels, %d at the mask's boundary in %d boxes; %d ridge points, "
        "%d voxels on thin sheets, %d voxels of smoothed mask boundary; %.2f s",
        int(np.count_nonzero(forced)), int(np.count_nonzero(at_boundary)), stats["boxes"],
        stats["ridge_points"], stats["sheet_voxels"], stats["smoothed_voxels"], time.perf_counter() - t0,
    )  # fmt: skip
    return f


# ------------------------------------------------------------------------------------------
# Boxes


def _boxes(flags, pad: int, block: int = _BLOCK):
    """Bounding boxes (slices) of groups of ``flags``, grown by ``pad``: the groups are
    the connected sets of ``block``-voxel blocks holding flags."""
    shape = np.asarray(flags.shape)
    nb = -(-shape // block)
    padded = np.zeros(tuple(nb * block), bool)
    padded[: shape[0], : shape[1], : shape[2]] = flags
    occupied = padded.reshape(nb[0], block, nb[1], block, nb[2], block).any(axis=(1, 3, 5))
    labels, _ = ndimage.label(occupied, _CUBE)
    for coarse in ndimage.find_objects(labels):
        if coarse is None:
            continue
        outer = tuple(slice(s.start * block, min(n, s.stop * block)) for s, n in zip(coarse, shape))
        sub = flags[outer]
        box = []
        for axis in range(3):
            hit = np.flatnonzero(sub.any(axis=tuple(a for a in range(3) if a != axis)))
            lo, hi = outer[axis].start + hit[0], outer[axis].start + hit[-1] + 1
            box.append(slice(max(0, lo - pad), min(int(shape[axis]), hi + pad)))
        yield tuple(box)


def _edt(inside, spacing):
    """Distance (mm) from each ``inside`` voxel to the nearest voxel outside (inf if none)."""
    if inside.all():
        return np.full(inside.shape, np.inf)
    return ndimage.distance_transform_edt(inside, sampling=spacing)


def _touches(region):
    """Voxels with a face neighbour in ``region`` (array shifts: cheap on a whole CT)."""
    out = np.zeros(region.shape, bool)
    for axis in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(0, -1), slice(1, None)
        out[tuple(lo)] |= region[tuple(hi)]
        out[tuple(hi)] |= region[tuple(lo)]
    return out


def _aligned(vectors, reference):
    """``vectors`` (..., 3) with their sign flipped where they point away from ``reference``."""
    return vectors * np.where(np.einsum("...i,...i->...", vectors, reference) < 0, -1.0, 1.0)[..., None]


def _robust_sigma(x) -> float:
    x = np.asarray(x, dtype=np.float64)
    return float(1.4826 * np.median(np.abs(x - np.median(x)))) if x.size else float("nan")


# ------------------------------------------------------------------------------------------
# One box


def _edit_box(f, ct, mask, forced_in, forced_out, box, level, inside_hu, outside_hu, spacing, options,
              air_hu, tissue, front, stats):  # fmt: skip
    v = ct[box].astype(np.float32)
    m, fi, fo = mask[box], forced_in[box], forced_out[box]
    out = f[box]  # a view: writes land in f
    hg = float(np.prod(spacing) ** (1.0 / 3.0))
    d_in, d_out = _edt(m, spacing), _edt(~m, spacing)
    done = np.zeros(m.shape, bool)
    # Thick: the mask's parts that hold a ball of radius thin_voxels (its opening by that ball), so
    # that a filled pocket under a thin roof is thick, and a membrane two voxels off a bowel loop thin.
    radius = options.thin_voxels * hg
    core = d_in > radius
    thick = m & (_edt(~core, spacing) <= radius + 0.5 * hg) if core.any() else np.zeros(m.shape, bool)
    thin_in = fi & ~thick
    if thin_in.any():
        origin = np.array([s.start for s in box], dtype=np.float64)
        front_mm = None if front is None else (front - origin) * spacing
        done = _sheets(out, v, m, thin_in, thick, d_out, level, inside_hu, spacing, hg, options, air_hu, tissue,
                       front_mm, stats)  # fmt: skip
    _boundaries(out, m, fi & ~done, fo & ~done, ~done, d_in, d_out, level, inside_hu, outside_hu, spacing, hg,
                options, stats)  # fmt: skip


# ------------------------------------------------------------------------------------------
# 1. Thin sheets about the CT's ridge


def _sheets(out, v, m, thin_in, thick, d_out, level, inside_hu, spacing, hg, options, air_hu, tissue, front_mm,
            stats):  # fmt: skip
    """Write the tent field of the ridge sheets through the thin forced-in voxels; return where written."""
    done = np.zeros(m.shape, bool)
    air_voxels = ~m & (v <= level)
    clear = air_voxels & (d_out >= 3.0 * hg)
    if np.count_nonzero(clear) < 200:
        clear = air_voxels & ~ndimage.binary_dilation(thin_in, _CUBE, iterations=2)
    if np.count_nonzero(clear) < 20:
        return done
    air = float(np.median(v[clear])) if air_hu is None else float(air_hu)
    # Thick tissue and the air voxels touching it (its partial-volume rim) would pull the ridge's
    # profile: they read as air here (a membrane two voxels off a bowel loop keeps its ridge).
    shield = thick | (ndimage.binary_dilation(thick, _CUBE) & ~m)
    shielded = np.where(shield, np.float32(air), v)
    smooth = ndimage.gaussian_filter(shielded, options.ridge_sigma_voxels, mode="nearest")
    noise = _robust_sigma(smooth[clear])
    if not noise > 0:
        noise = 1.0
    candidates = ndimage.binary_dilation(thin_in, _CUBE) & ~thick
    ridge = _ridge_points(shielded, options.ridge_sigma_voxels, smooth, candidates, spacing, hg, air, noise,
                          options.ridge_snr)  # fmt: skip
    if ridge is None:
        return done
    points, normals, signal, peak = ridge
    contrast = tissue - air
    thickness = signal / contrast if contrast > 0 else np.zeros(len(signal))
    refined = _refine(points, normals, thickness, peak, hg)
    if refined is None:
        return done
    points, normals, thickness = refined
    stats["ridge_points"] += len(points)

    # Where the sheet is written: the thin forced-in voxels and the air right next to them; the
    # stroke's voxels above the level (the ridge's own peak) keep their CT value unless the sheet's is higher.
    next_to = ndimage.binary_dilation(thin_in, _CUBE)
    peak_voxels = next_to & m & (v > level) & ~thick
    ring = next_to & ~m & (v <= level)
    region = thin_in | ring | peak_voxels
    idx = np.argwhere(region)
    x = idx * spacing
    k = min(6, len(points))
    dist, near = cKDTree(points).query(x, k=k, distance_upper_bound=3.0 * hg)
    dist, near = dist.reshape(len(x), k), near.reshape(len(x), k)
    found = np.isfinite(dist)
    near = np.where(found, near, 0)
    n_k = normals[near]  # (V, k, 3)
    if front_mm is not None:  # each sheet's normal towards the viewer's side
        towards = np.einsum("vki,vki->vk", front_mm - points[near], n_k)
        n_k = n_k * np.where(towards < 0, -1.0, 1.0)[..., None]
    else:  # the neighbours' normals aligned with the nearest one's
        n_k = _aligned(n_k, n_k[:, :1, :])
    s_k = np.einsum("vki,vki->vk", x[:, None, :] - points[near], n_k)
    tunnel_free = (front_mm is not None) if options.tunnel_free is None else options.tunnel_free
    closure = options.closure_factor * closure_half_width(n_k, spacing, tunnel_free)
    half_k = np.maximum(0.5 * thickness[near], closure)
    # The band's centre: the ridge, or behind the true front face by the half-width.
    centre_k = 0.0 if front_mm is None else 0.5 * thickness[near] - half_k
    weight = np.where(found, np.exp(-0.5 * (np.where(found, dist, 0.0) / hg) ** 2), 0.0)
    total = weight.sum(axis=1)
    total = np.maximum(total, 1e-12)
    # How far the voxel lies beyond the ridge points round it, in the sheet's plane (the offset
    # of their weighted centroid): about 0 inside the sheet, growing past its last points. The
    # sheet covers the stroke up to RIM_VOXELS past them (across gaps in the ridge, and to the
    # stroke's end at the rim) and the air next to it up to one voxel; the stroke's voxels
    # beyond are left to the mask's smoothed boundary (2.), the air beyond keeps its CT value.
    centroid = np.einsum("vk,vki->vi", weight, points[near]) / total[:, None]
    rel = x - centroid
    n0 = n_k[:, 0]
    rho = np.linalg.norm(rel - np.einsum("vi,vi->v", rel, n0)[:, None] * n0, axis=1)
    ok = found[:, 0] & (rho <= np.where(ring[tuple(idx.T)], 1.0, RIM_VOXELS) * hg)
    s = np.einsum("vk,vk->v", weight, s_k - centre_k) / total
    half = np.einsum("vk,vk->v", weight, half_k) / total
    step = np.sqrt(np.einsum("vi,vi->v", n0 * n0, np.broadcast_to(spacing * spacing, n0.shape)))
    slope = (inside_hu - level) / (0.5 * step)  # HU per mm: air half a voxel beyond each face
    value = level + slope * (half - np.abs(s))
    sel = tuple(idx[ok].T)
    out[sel] = np.where(peak_voxels[sel], np.maximum(v[sel], value[ok]), value[ok]).astype(np.float32)
    done[sel] = True
    stats["sheet_voxels"] += int(np.count_nonzero(ok))
    return done


def _ridge_points(image, sigma, smooth, candidates, spacing, hg, air, noise, snr):
    """Ridge points of the smoothed CT near the candidate voxels.

    At each candidate the Hessian (derivatives of the Gaussian of ``sigma``
    voxels of ``image``, whose smoothing ``smooth`` is) gives the sheet normal
    (eigenvector of the most negative eigenvalue, which must dominate the other
    two); the ridge is the intensity-weighted centroid of the profile along the
    normal (two passes, recentred), kept when it lies in the candidate's own
    voxel and its peak is ``snr`` noise deviations above air.

    Returns (points mm, normals, signal integral across the sheet HU mm, peak HU
    above air) or None.
    """
    shape = np.asarray(smooth.shape)
    idx = np.argwhere(candidates)
    idx = idx[np.all((idx >= 1) & (idx <= shape - 2), axis=1)]
    if len(idx) == 0:
        return None
    sel = tuple(idx.T)
    h = spacing
    hess = np.empty((len(idx), 3, 3))
    for a in range(3):
        for b in range(a, 3):
            order = [0, 0, 0]
            order[a] += 1
            order[b] += 1
            d = ndimage.gaussian_filter(image, sigma, order=order, mode="nearest")[sel]
            hess[:, a, b] = hess[:, b, a] = d / (h[a] * h[b])
    lam, vec = np.linalg.eigh(hess)
    normals = vec[:, :, 0]
    sheet = (lam[:, 0] < 0) & (np.maximum(np.abs(lam[:, 1]), np.abs(lam[:, 2])) < 0.5 * -lam[:, 0])

    du = 0.25 * hg
    u = np.arange(-10, 11) * du  # +-2.5 voxels across the sheet
    base = idx * h
    offset = np.zeros(len(idx))
    for _ in range(2):
        profile = _profile(smooth, base, normals, offset, u, h) - air
        weights = np.clip(profile - noise, 0.0, None)
        total = weights.sum(axis=1)
        shift = np.where(total > 0, (weights * u).sum(axis=1) / np.maximum(total, 1e-12), 0.0)
        offset += np.clip(shift, -hg, hg)
    profile = _profile(smooth, base, normals, offset, u, h) - air
    signal = profile.sum(axis=1) * du
    peak = profile[:, 8:13].max(axis=1)  # within half a voxel of the ridge
    in_cell = np.all(np.abs(offset[:, None] * normals) <= 0.5 * h + 1e-9, axis=1)
    keep = sheet & in_cell & (peak >= snr * noise) & (signal > 0)
    if np.count_nonzero(keep) < 4:
        return None
    return base[keep] + offset[keep, None] * normals[keep], normals[keep], signal[keep], peak[keep]


def _profile(smooth, base, normals, offset, u, h):
    """Trilinear samples of ``smooth`` along each normal at ``offset + u`` mm from ``base`` mm."""
    pts = base[:, None, :] + (offset[:, None] + u[None, :])[..., None] * normals[:, None, :]
    coords = (pts / h).reshape(-1, 3).T
    return ndimage.map_coordinates(smooth, coords, order=1, mode="nearest").reshape(len(base), len(u))


def _refine(points, normals, thickness, peak, hg, rounds: int = 2):
    """Average each ridge point with its neighbours (within 2.5 voxels, weighted by
    a Gaussian of the distance and the square of their peak).

    The normal is the neighbours' plane (least-squares, where they spread over
    the sheet) or else their Hessian normals' principal direction; each round
    moves every point along it onto the neighbours' weighted mean plane. The
    thickness is the neighbours' median. Dropped first: points with fewer than
    six neighbours, off their neighbours' plane by over half a voxel, or at a
    sheet's rim (their neighbours' centroid over half a voxel inside the sheet
    from them: the smoothed ridge bends round the rim, off the sheet's plane).
    """
    keep = np.ones(len(points), bool)
    for r in range(rounds + 1):
        if np.count_nonzero(keep) < 6:
            return None
        points, normals, thickness, peak = points[keep], normals[keep], thickness[keep], peak[keep]
        if r == 0:
            moved = points
        else:
            moved = moved[keep]
        k = min(24, len(points))
        dist, near = cKDTree(moved).query(moved, k=k)
        valid = dist <= 2.5 * hg
        spread = np.where(valid, np.exp(-0.5 * (dist / (1.25 * hg)) ** 2), 0.0)
        weight = spread * (peak[near] / peak.max()) ** 2
        total = weight.sum(axis=1)
        nn = _aligned(normals[near], normals[:, None, :])
        _, vec = np.linalg.eigh(np.einsum("pk,pki,pkj->pij", weight, nn, nn))
        hessian_normal = _aligned(vec[:, :, 2], normals)
        centroid = np.einsum("pk,pki->pi", weight, moved[near]) / total[:, None]
        rel = moved[near] - centroid[:, None, :]
        evals, evecs = np.linalg.eigh(np.einsum("pk,pki,pkj->pij", weight, rel, rel) / total[:, None, None])
        planar = (evals[:, 1] > 6.0 * evals[:, 0]) & (evals[:, 1] > (0.4 * hg) ** 2)
        fitted = _aligned(evecs[:, :, 0], hessian_normal)
        normal = np.where(planar[:, None], fitted, hessian_normal)
        off = moved - centroid
        off_plane = np.einsum("pi,pi->p", off, normal)
        if r == 0:  # one-sided: the neighbours' centroid (by distance alone) off in the sheet's plane
            rim = moved - np.einsum("pk,pki->pi", spread, moved[near]) / spread.sum(axis=1)[:, None]
            in_plane = np.linalg.norm(rim - np.einsum("pi,pi->p", rim, normal)[:, None] * normal, axis=1)
            keep = (valid.sum(axis=1) >= 6) & (np.abs(off_plane) <= 0.5 * hg) & (in_plane <= 0.5 * hg)
            continue
        moved = moved - off_plane[:, None] * normal
        keep = np.ones(len(moved), bool)
    t = np.nanmedian(np.where(valid, thickness[near], np.nan), axis=1)
    return moved, normal, np.clip(t, 0.0, None)


# ------------------------------------------------------------------------------------------
# 2. Smoothed mask boundaries


def _boundaries(out, m, fi, fo, free, d_in, d_out, level, inside_hu, outside_hu, spacing, hg, options, stats):
    """Write the smoothed mask's signed distance at the boundaries the forced voxels make."""
    edge_in = fi & _touches(~m)
    edge_out = fo & _touches(m)
    if not (edge_in.any() or edge_out.any()):
        return
    phi = _smoothed_distance(m, options.boundary_sigma_voxels, spacing, hg)
    unforced = free & ~fi & ~fo
    written = np.zeros(m.shape, bool)
    for edge, forced, other, contrast, sign in (
        (edge_in, fi, ~m, inside_hu - level, 1.0),
        (edge_out, fo, m, level - outside_hu, -1.0),
    ):
        if not edge.any():
            continue
        near = ndimage.binary_dilation(edge, _CUBE)
        region = ((forced & ndimage.binary_dilation(near, _CUBE)) | (unforced & other & near)) & ~written
        # One voxel thin (in or out): smoothing would erase it; it stays on its side.
        thickness = d_in if sign > 0 else d_out
        thin = forced & region & (sign * phi <= 0) & (ndimage.maximum_filter(thickness, size=3) <= 1.5 * hg)
        value = level + (contrast / (0.5 * hg)) * np.where(thin, sign * 0.1 * hg, phi)
        out[region] = value[region].astype(np.float32)
        written |= region
    stats["smoothed_voxels"] += int(np.count_nonzero(written))


def _smoothed_distance(m, sigma, spacing, hg):
    """Signed distance (mm, + inside) to the boundary of the mask ``m`` smoothed by a Gaussian.

    ``sigma_n Phi^-1(G * m)`` with ``G`` a Gaussian of ``sigma`` voxels, exact for a
    plane (``sigma_n`` the smoothing along its normal), plus ``sigma_n^2 / 2`` times
    the boundary's curvature (the divergence of its normal, from a wider smoothing),
    which undoes the shift smoothing gives a curved boundary (a ball would shrink
    by ``sigma_n^2 / R``).
    """
    wide = ndimage.gaussian_filter(m.astype(np.float32), CURVATURE_SIGMA_VOXELS, mode="nearest")
    grad = np.gradient(wide, *spacing)
    norm = np.sqrt(sum(g * g for g in grad))
    tiny = 1e-6 / hg
    normal = [np.where(norm > tiny, -g / np.maximum(norm, tiny), 0.0) for g in grad]  # out of the mask
    curvature = sum(np.gradient(normal[a], spacing[a], axis=a) for a in range(3))
    sigma_n = sigma * np.sqrt(sum((n * h) ** 2 for n, h in zip(normal, spacing)))
    sigma_n = np.where(norm > tiny, sigma_n, sigma * hg)
    limit = 1.0 / (sigma * hg)
    smooth = ndimage.gaussian_filter(m.astype(np.float32), sigma, mode="nearest")
    return sigma_n * ndtri(np.clip(smooth, 1e-3, 1.0 - 1e-3)) + 0.5 * sigma_n**2 * np.clip(curvature, -limit, limit)

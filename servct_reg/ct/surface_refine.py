"""The tissue-air surface moved from the threshold's iso-surface to the half-maximum edge (paper section 2.3).

A sharp air/tissue edge blurred by the scanner's point spread is a profile that
rises from the air value A to the tissue value T; for a symmetric blur the true
edge is where the profile crosses the half-maximum (A + T) / 2. The tissue
threshold (-700 HU) lies at 29 % of the air-tissue contrast, so its iso-surface
sits outside the true surface, by 0.55 blur sigmas for a Gaussian blur (a
quarter voxel on the phantom's scanner model): every depth measured to it is
short, and silhouettes bulge.

:func:`half_maximum_vertices` moves each vertex of a surface mesh along the
local CT gradient to its profile's half-maximum crossing, and leaves it where
the profile does not allow that rule: no tissue or no air plateau (structures
thinner than the blur: membranes, thin plates, fins, whose peak is not full
tissue; narrow gaps), a profile that rises again on its way out (two surfaces
close together, a crevice), too little contrast against the noise, a move
longer than ``max_move_voxels``, a voxel whose value the mask overruled near
the profile (the field is synthetic there), or a profile that leaves the volume.
Given the triangles, a vertex also stays when its move would turn a triangle
over (where moved vertices meet ones left at the iso-surface, a small triangle
can fold across the step between them).

The blur is an anisotropic Gaussian: along a unit normal n (physical, array
axes) its sigma is ``sqrt(sum n_i^2 sigma_i^2)``, which also describes the
phantom's box-and-Gaussian voxel response and thick slices. The per-axis
sigmas are measured on the surface itself (:func:`measure_blur`) unless given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.optimize import nnls
from scipy.special import ndtri

from .. import optioncheck as check
from ..errors import InputError
from .marching import noise_sigma
from .segment import bounding_box

#: Why a vertex was left where it was, in the order the checks apply (a vertex counts once, first reason).
REASONS = ("no_gradient", "outside_volume", "mask_overruled", "low_contrast", "no_plateau", "not_monotone",
           "too_far", "would_fold")  # fmt: skip

#: The 25-75 % rise of a Gaussian-blurred step, in sigmas.
_QUARTILE_WIDTH = 2.0 * 0.6744897501960817


@dataclass(frozen=True)
class HalfMaximumOptions:
    """Parameters of :func:`half_maximum_vertices`.

    Attributes
    ----------
    blur_mm : float, (3,) tuple or None
        Blur sigma of the CT, mm: one value (isotropic) or one per array axis
        (z, y, x); None: measured on the surface (:func:`measure_blur`).
    plateau_sigmas : float
        The air and tissue values are the profile's means over windows that
        start this many blur sigmas either side of the expected edge.
    window_sigmas : float
        Length of those windows, in blur sigmas.
    step_sigmas : float
        Spacing of the profile's samples, in blur sigmas.
    min_contrast_noise : float
        Tissue minus air must exceed this many noise standard deviations.
    rise_noise, rise_fraction : float
        A profile is monotone, and a window a plateau, when no sample rises
        outward above an earlier one (or spreads within a window) by more than
        the larger of ``rise_noise`` noise sigmas and ``rise_fraction`` of its
        contrast.
    max_move_voxels : float
        Moves longer than this many voxel extents along the normal
        (``sqrt(sum n_i^2 s_i^2)`` for spacings s) are not made.
    skip_margin_voxels : int
        A vertex stays where it is when a ``skip`` voxel lies within this many
        voxels (chessboard distance) of a sample of its profile.
    """

    blur_mm: float | tuple | None = None
    plateau_sigmas: float = 2.5
    window_sigmas: float = 0.5
    step_sigmas: float = 0.5
    min_contrast_noise: float = 10.0
    rise_noise: float = 4.0
    rise_fraction: float = 0.03
    max_move_voxels: float = 1.0
    skip_margin_voxels: int = 2

    def __post_init__(self):
        if self.blur_mm is not None:
            values = np.atleast_1d(np.asarray(self.blur_mm, dtype=object))
            if values.ndim != 1 or len(values) not in (1, 3):
                raise InputError("blur_mm", f"must be one number or three (z, y, x), got {self.blur_mm!r}")
            for value in values:
                check.number("blur_mm", value, 0, strict=True)
        check.number("plateau_sigmas", self.plateau_sigmas, 1, 6)
        check.number("window_sigmas", self.window_sigmas, 0, 4, strict=True)
        check.number("step_sigmas", self.step_sigmas, 0, 1, strict=True)
        if self.step_sigmas > self.window_sigmas:
            raise InputError("step_sigmas", "must not exceed window_sigmas")
        check.number("min_contrast_noise", self.min_contrast_noise, 0)
        check.number("rise_noise", self.rise_noise, 0)
        check.number("rise_fraction", self.rise_fraction, 0, 1)
        check.number("max_move_voxels", self.max_move_voxels, 0, strict=True)
        check.integer("skip_margin_voxels", self.skip_margin_voxels, 0)


@dataclass(frozen=True)
class EdgeRefinement:
    """What :func:`half_maximum_vertices` did.

    Attributes
    ----------
    vertices : int
        Vertices examined.
    moved_fraction : float
        Share of them moved to the half-maximum.
    move_median_mm, move_p5_mm, move_p95_mm : float
        Signed move of the moved vertices along the outward normal (negative:
        into the tissue), median and 5th/95th percentiles (NaN if none moved).
    abs_move_p95_mm : float
        95th percentile of the moved vertices' move length.
    blur_mm : tuple
        Blur sigma per array axis (z, y, x), mm.
    blur_measured : bool
        Whether it was measured on the surface (else given).
    noise_hu : float
        Noise standard deviation used in the checks.
    air_hu, tissue_hu : float
        Median air and tissue plateaus of the moved vertices' profiles.
    left : dict
        Vertices left where they were, by reason (see :data:`REASONS`).
    """

    vertices: int
    moved_fraction: float
    move_median_mm: float
    move_p5_mm: float
    move_p95_mm: float
    abs_move_p95_mm: float
    blur_mm: tuple
    blur_measured: bool
    noise_hu: float
    air_hu: float
    tissue_hu: float
    left: dict

    def summary(self) -> dict:
        out = dict(self.__dict__)
        out["blur_mm"] = list(self.blur_mm)
        out["left"] = dict(self.left)
        return out


# ------------------------------------------------------------------------------------------
# Sampling


def _sample(field, points):
    """Trilinear samples of ``field`` at (..., 3) array coordinates (clamped to the volume)."""
    shape = points.shape[:-1]
    flat = points.reshape(-1, 3).T
    return ndimage.map_coordinates(field, flat, output=np.float32, order=1, mode="nearest", prefilter=False).reshape(
        shape
    )


_AXES = np.concatenate([np.eye(3), -np.eye(3)])


def outward_normals(vertices_zyx, field, spacing_zyx):
    """Unit outward normals (down the field's gradient) in physical mm along the array axes.

    The gradient is the central difference, one voxel either way, of the
    trilinearly sampled field, divided by the spacing (per mm), so that the
    normal is the physical one on anisotropic voxels. Returns ``(normals,
    ok)``; ``ok`` is False where the gradient vanishes.
    """
    spacing = np.asarray(spacing_zyx, dtype=np.float64)
    s = _sample(field, np.asarray(vertices_zyx, dtype=np.float64)[:, None, :] + _AXES)
    g = (s[:, :3] - s[:, 3:]) / (2.0 * spacing)
    length = np.linalg.norm(g, axis=1)
    ok = length > 1e-6
    n = np.zeros_like(g)
    n[ok] = -g[ok] / length[ok, None]
    return n, ok


def voxel_extent(normals_mm, spacing_zyx):
    """The voxel's extent ``sqrt(sum n_i^2 s_i^2)`` (mm) along each unit normal."""
    return np.sqrt(((normals_mm * np.asarray(spacing_zyx, dtype=np.float64)) ** 2).sum(axis=1))


def _profiles(field, vertices_zyx, normals_mm, spacing_zyx, t_mm):
    """Field along each vertex's normal at outward distances ``t_mm`` (V, K) mm; returns (values, positions)."""
    step = normals_mm / np.asarray(spacing_zyx, dtype=np.float64)  # array coordinates per mm
    pos = vertices_zyx[:, None, :] + t_mm[..., None] * step[:, None, :]
    return _sample(field, pos), pos


def _outside(pos, shape):
    top = np.asarray(shape, dtype=np.float64) - 1
    return ((pos < 0) | (pos > top)).any(axis=(1, 2))


def _near_skip(skip, pos, margin):
    """Whether a ``skip`` voxel lies within ``margin`` voxels (chessboard) of any sample of each profile."""
    box = bounding_box(skip, margin + 1, skip.shape)
    if box is None:
        return np.zeros(len(pos), bool)
    grown = ndimage.maximum_filter(skip[box].view(np.uint8), size=2 * margin + 1, mode="constant").view(bool)
    idx = np.rint(pos).astype(np.int64) - np.array([s.start for s in box])
    inside = ((idx >= 0) & (idx < grown.shape)).all(axis=-1)
    hit = np.zeros(idx.shape[:-1], bool)
    sel = idx[inside]
    hit[inside] = grown[sel[:, 0], sel[:, 1], sel[:, 2]]
    return hit.any(axis=1)


def _first_below(prof, value, u):
    """Linear crossing (in ``u``) where each profile first falls below ``value``; NaN if never, or at once."""
    value = np.broadcast_to(np.asarray(value, dtype=np.float64), (len(prof),))
    below = prof < value[:, None]
    k = np.argmax(below, axis=1)
    rows = np.arange(len(prof))
    ok = below[rows, k] & (k > 0)
    out = np.full(len(prof), np.nan)
    i, k = rows[ok], k[ok]
    p0, p1 = prof[i, k - 1], prof[i, k]
    out[i] = u[k - 1] + (p0 - value[i]) / (p0 - p1) * (u[k] - u[k - 1])
    return out


def _rise(prof):
    """Largest rise of each profile over an earlier (more inward) sample."""
    return (prof - np.minimum.accumulate(prof, axis=1)).max(axis=1)


def directional_sigma(normals_mm, blur_zyx_mm):
    """Blur sigma (mm) along each unit normal of an anisotropic Gaussian with per-axis sigmas."""
    return np.sqrt((normals_mm**2) @ (np.asarray(blur_zyx_mm, dtype=np.float64) ** 2))


# ------------------------------------------------------------------------------------------
# The blur


def typical_values(field, level):
    """Median air and tissue values: of a sparse sample of the voxels either side of ``level`` (NaN if none)."""
    sample = np.asarray(field)[::3, ::3, ::3]
    lo, hi = sample[sample <= level], sample[sample > level]
    return (float(np.median(lo)) if lo.size else float("nan")), (float(np.median(hi)) if hi.size else float("nan"))


def measure_blur(vertices_zyx, field, level, spacing_zyx, normals_mm=None, noise_hu=0.0, n_max=6000):
    """The CT's blur on a surface: per-axis Gaussian sigmas (mm) fitted to the edge widths.

    Each profile (of at most ``n_max`` vertices spread over the list) is
    sampled from 5 voxel extents inside to 5 outside. The air and tissue
    values are the medians of the outermost and innermost voxel of the
    profiles that are monotone within the noise (thin structures and gaps are
    not). On each of those, the distance between its crossings of 25 % and
    75 % of that contrast is 1.349 sigmas of a Gaussian blur. The per-axis
    variances are the non-negative least-squares fit of ``sigma(n)^2 = sum
    n_i^2 sigma_i^2`` to them (weakly tied to an isotropic blur, so that axes
    the normals do not sample take the others' value), refitted once without
    the profiles more than three median deviations off (other tissues, noise).
    The width is that of the trilinearly sampled field, which is what the
    profiles see: a little wider than the scanner's.

    Returns
    -------
    blur_zyx_mm : (3,) ndarray
        NaN when fewer than 50 profiles qualify.
    air_hu, tissue_hu : float
    """
    nan3 = np.full(3, np.nan)
    air, tissue = typical_values(field, level)  # a first guess, for the monotony tolerance
    v = np.asarray(vertices_zyx, dtype=np.float64)
    stride = max(1, len(v) // n_max)
    v = v[::stride]
    if normals_mm is None:
        normals_mm, ok = outward_normals(v, field, spacing_zyx)
    else:
        normals_mm = np.asarray(normals_mm)[::stride]
        ok = np.linalg.norm(normals_mm, axis=1) > 0.5
    v, normals_mm = v[ok], normals_mm[ok]
    u = np.arange(-5.0, 5.0 + 1e-9, 0.1)  # voxel extents, outward
    prof, pos = _profiles(field, v, normals_mm, spacing_zyx, voxel_extent(normals_mm, spacing_zyx)[:, None] * u)
    keep = ~_outside(pos, field.shape)
    prof, normals_mm = prof[keep], normals_mm[keep]
    mono = _rise(prof) <= max(4.0 * noise_hu, 0.03 * abs(tissue - air))
    if np.count_nonzero(mono) < 50:
        return nan3, air, tissue
    air, tissue = float(np.median(prof[mono][:, u >= 4.0])), float(np.median(prof[mono][:, u <= -4.0]))
    contrast = tissue - air
    if not tissue > level > air:
        return nan3, air, tissue
    t75 = _first_below(prof, air + 0.75 * contrast, u)
    t25 = _first_below(prof, air + 0.25 * contrast, u)
    good = mono & np.isfinite(t25) & np.isfinite(t75) & (t25 > t75)
    if np.count_nonzero(good) < 50:
        return nan3, air, tissue
    h = voxel_extent(normals_mm[good], spacing_zyx)
    width2 = ((t25 - t75)[good] * h / _QUARTILE_WIDTH) ** 2
    design = normals_mm[good] ** 2
    # Weak pull towards an isotropic blur: axes the normals do not sample (a plane) take the others' value.
    tie = 0.1 * np.sqrt(len(width2)) * np.array([[1.0, -1.0, 0.0], [0.0, 1.0, -1.0], [1.0, 0.0, -1.0]])
    use = np.ones(len(width2), bool)
    for _ in range(2):
        var, _ = nnls(np.vstack([design[use], tie]), np.concatenate([width2[use], np.zeros(3)]))
        resid = width2 - design @ var
        mad = 1.4826 * np.median(np.abs(resid[use] - np.median(resid[use])))
        use = np.abs(resid) <= 3.0 * max(mad, 1e-9)
        if np.count_nonzero(use) < 50:
            break
    return np.sqrt(var), air, tissue


# ------------------------------------------------------------------------------------------
# The move


def half_maximum_vertices(vertices_zyx, field, level, spacing_zyx, skip=None,
                          options: HalfMaximumOptions | None = None, noise_hu: float | None = None,
                          triangles=None):  # fmt: skip
    """Move surface vertices to the half-maximum edge of the CT's profile (paper section 2.3).

    Each vertex moves along its outward normal (the field's gradient, in mm) to
    where the profile crosses half-way between its air and tissue plateaus,
    both measured on the profile ``plateau_sigmas`` blur sigmas either side of
    the edge expected from the level. Vertices whose profile does not allow
    this (see the module notes) stay where they are.

    Parameters
    ----------
    vertices_zyx : (V, 3) array
        Vertices in array coordinates of ``field``, on (or near) its
        ``level`` iso-surface.
    field : (z, y, x) array
        The CT values the surface was meshed from.
    level : float
        The iso-level the vertices lie on (the tissue threshold).
    spacing_zyx : (3,) array
        Voxel spacing along the array axes, mm.
    skip : (z, y, x) bool array, optional
        Voxels whose value is not the CT's (where a mask overruled the
        threshold); vertices whose profile comes within ``skip_margin_voxels``
        of one stay where they are.
    options : HalfMaximumOptions, optional
    noise_hu : float, optional
        Noise standard deviation; None: measured in the field's air
        (:func:`~servct_reg.ct.marching.noise_sigma`).
    triangles : (F, 3) int array, optional
        The mesh's triangles: vertices whose move would turn one over stay.

    Returns
    -------
    vertices : (V, 3) ndarray of float64
        The vertices, moved or not (array coordinates).
    moved : (V,) bool ndarray
    stats : EdgeRefinement
    """
    options = options or HalfMaximumOptions()
    f = np.asarray(field)  # any real dtype (an int16 CT is sampled as it is, without a copy)
    if f.ndim != 3:
        raise InputError("field", f"must be a 3D array, got shape {f.shape}")
    v = np.asarray(vertices_zyx, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError("vertices_zyx", f"must be (V, 3), got shape {v.shape}")
    spacing = np.asarray(spacing_zyx, dtype=np.float64)
    if spacing.shape != (3,) or not np.all(spacing > 0):
        raise InputError("spacing_zyx", f"must be three positive numbers, got {spacing_zyx!r}")
    if skip is not None:
        skip = np.asarray(skip, bool)
        if skip.shape != f.shape:
            raise InputError("skip", f"shape {skip.shape} differs from the field's {f.shape}")
    level = float(level)
    noise = float(noise_sigma(f, level) if noise_hu is None else noise_hu)
    left = dict.fromkeys(REASONS, 0)
    out, moved = v.copy(), np.zeros(len(v), bool)

    normals, ok = outward_normals(v, f, spacing) if len(v) else (np.zeros((0, 3)), np.zeros(0, bool))
    blur, air_g, tissue_g = measure_blur(v[ok], f, level, spacing, normals[ok], noise)
    if options.blur_mm is not None:
        blur = np.broadcast_to(np.asarray(options.blur_mm, dtype=np.float64), (3,)).copy()
    sig = directional_sigma(normals, blur)
    left["no_gradient"] = int(np.count_nonzero(~ok))
    ok &= np.isfinite(sig) & (sig > 0)
    left["no_plateau"] += int(len(v) - left["no_gradient"] - np.count_nonzero(ok))  # no blur measured
    idx = np.flatnonzero(ok)

    # The expected edge, in sigmas inward of the level's iso-surface (a Gaussian-blurred step).
    z_level = 0.0
    if np.isfinite(air_g) and np.isfinite(tissue_g) and tissue_g > level > air_g:
        z_level = float(np.clip(-ndtri((level - air_g) / (tissue_g - air_g)), -2.0, 2.0))
    p, w, step = options.plateau_sigmas, options.window_sigmas, options.step_sigmas
    n_side = int(np.ceil((p + w) / step - 1e-9))
    s = np.arange(-n_side, n_side + 1) * step  # sigmas outward from the expected edge
    u = s - z_level  # sigmas outward from the vertex
    inner, outer = s <= -p + 1e-9, s >= p - 1e-9

    sig = sig[idx]
    prof, pos = _profiles(f, v[idx], normals[idx], spacing, sig[:, None] * u)
    alive = np.ones(len(idx), bool)

    def drop(bad, reason):
        bad = bad & alive
        left[reason] += int(np.count_nonzero(bad))
        alive[bad] = False

    drop(_outside(pos, f.shape), "outside_volume")
    if skip is not None:
        drop(_near_skip(skip, pos, options.skip_margin_voxels), "mask_overruled")
    tissue = prof[:, inner].mean(axis=1)
    air = prof[:, outer].mean(axis=1)
    contrast = tissue - air
    drop(~((tissue > level) & (level > air) & (contrast > options.min_contrast_noise * noise)), "low_contrast")
    tol = np.maximum(options.rise_noise * noise, options.rise_fraction * np.abs(contrast))
    spread = np.maximum(np.ptp(prof[:, inner], axis=1), np.ptp(prof[:, outer], axis=1))
    drop(spread > tol, "no_plateau")
    drop(_rise(prof) > tol, "not_monotone")
    move = _first_below(prof, 0.5 * (air + tissue), u) * sig  # mm, outward
    drop(~np.isfinite(move) | (np.abs(move) > options.max_move_voxels * voxel_extent(normals[idx], spacing)),
         "too_far")  # fmt: skip

    sel = idx[alive]
    out[sel] = v[sel] + move[alive, None] * (normals[sel] / spacing)
    moved[sel] = True
    if triangles is not None:
        _unfold(v, out, np.asarray(triangles, dtype=np.int64), moved, spacing)
        put_back = np.zeros(len(idx), bool)
        put_back[alive] = ~moved[sel]
        left["would_fold"] = int(np.count_nonzero(put_back))
        alive &= ~put_back
    return out, moved, _stats(len(v), move[alive], blur, options.blur_mm is None, noise, air[alive],
                              tissue[alive], left)  # fmt: skip


def _unfold(before, after, triangles, moved, spacing, rounds=20):
    """Put back moved vertices of triangles the move turned over (``after`` and ``moved`` in place)."""
    p0, p1 = before * spacing, after * spacing  # physical lengths: orientation compared as it is
    n0 = _triangle_normals(p0, triangles)
    for _ in range(rounds):
        bad = np.einsum("ij,ij->i", n0, _triangle_normals(p1, triangles)) < 0
        back = np.unique(triangles[bad])
        back = back[moved[back]]
        if len(back) == 0:
            break
        after[back] = before[back]
        p1[back] = p0[back]
        moved[back] = False


def _triangle_normals(p, triangles):
    t = p[triangles]
    return np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])


def _stats(n, move, blur, measured, noise, air, tissue, left):
    nan = float("nan")
    some = len(move) > 0
    return EdgeRefinement(
        vertices=int(n),
        moved_fraction=float(len(move) / n) if n else nan,
        move_median_mm=float(np.median(move)) if some else nan,
        move_p5_mm=float(np.percentile(move, 5)) if some else nan,
        move_p95_mm=float(np.percentile(move, 95)) if some else nan,
        abs_move_p95_mm=float(np.percentile(np.abs(move), 95)) if some else nan,
        blur_mm=tuple(float(b) for b in blur),
        blur_measured=bool(measured),
        noise_hu=noise,
        air_hu=float(np.median(air)) if some else nan,
        tissue_hu=float(np.median(tissue)) if some else nan,
        left=left,
    )

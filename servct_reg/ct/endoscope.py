"""Where the endoscope is in the CT: shaft axis, tip end, tip face and radius (paper section 2.4).

The paper marks the left and right camera positions on the end of the
endoscope by hand. Here the endoscope segment gives the geometry those marks
sit on, measured, so that marks can be checked or proposed:

1. shaft axis: principal axis of the segment's voxel positions (mm), refined
   by a line through the centroids of its full cross-sections (slabs across
   the axis; the bevelled tip and a cut by the scan's border are left out by
   their smaller voxel count);
2. tip end: the end away from the volume border (the shaft leaves the scan
   at the other end); when neither or both ends touch it, the end with more
   tissue around it; a hint point overrides both;
3. surface level: half-way between the metal plateau and the air around the
   tip, the sub-voxel boundary of the blurred metal (the segmentation
   threshold, near the saturated value, lies inside the metal);
4. tip face: rays parallel to the axis through the face disc give face points
   where the CT crosses that level; a plane fit gives its normal (along the
   axis for a 0 degree scope, tilted by the bevel for a 30 degree scope) and
   its intersection with the axis is the face centre;
5. radius: radial rays across the shaft, the median crossing.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from .. import optioncheck as check
from ..errors import InputError
from ..jsonio import read_json, to_jsonable
from ..outputs import atomic_file
from .io import CTVolume

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EndoscopeOptions:
    """Parameters of :func:`locate_endoscope`.

    Attributes
    ----------
    surface_level_hu : float or None
        CT value of the metal-air boundary; None: half-way between the metal
        plateau and the air around the tip, measured.
    tip_near_mm : (3,) point or None
        An LPS point near the tip (e.g. the left camera mark): decides which
        end is the tip.
    scope_angle_deg : float or None
        0 forces the face normal onto the axis; any other value only warns
        when the measured bevel differs from it by more than 8 degrees.
    tissue_search_mm : float
        Radius around each end in which tissue is counted (tip rule 2).
    shaft_diameter_mm : float or None
        The endoscope's known diameter (12 mm for the da Vinci scope). When
        given, the face is moved inward by the amount the measured radius
        exceeds it: a scanner that clips the metal's CT values puts the
        half-level boundary outside the metal by a fraction of the blur, the
        same on the face as on the shaft wall (0.4 mm on the phantom).
    """

    surface_level_hu: float | None = None
    tip_near_mm: tuple | None = None
    scope_angle_deg: float | None = None
    tissue_search_mm: float = 30.0
    shaft_diameter_mm: float | None = None

    def __post_init__(self):
        if self.surface_level_hu is not None:
            check.number("surface_level_hu", self.surface_level_hu)
        if self.tip_near_mm is not None:
            if len(self.tip_near_mm) != 3:
                raise InputError("tip_near_mm", f"must be an LPS point (x, y, z), got {self.tip_near_mm!r}")
            for x in self.tip_near_mm:
                check.number("tip_near_mm", x)
        if self.scope_angle_deg is not None:
            check.number("scope_angle_deg", self.scope_angle_deg, 0)
            check.number("scope_angle_deg", self.scope_angle_deg, maximum=89)
        check.number("tissue_search_mm", self.tissue_search_mm, 0, strict=True)
        if self.shaft_diameter_mm is not None:
            check.number("shaft_diameter_mm", self.shaft_diameter_mm, 0, strict=True)


@dataclass(frozen=True, eq=False)
class EndoscopeGeometry:
    """The endoscope's shaft and tip in LPS millimetres.

    Attributes
    ----------
    axis : (3,) unit vector
        Shaft direction, pointing out of the tip.
    axis_point : (3,)
        A point on the axis (centroid of the full cross-sections).
    tip_face_centre : (3,)
        Where the axis pierces the distal face.
    tip_face_normal : (3,) unit vector
        Outward normal of the distal face (the viewing direction of the scope).
    tip_point : (3,)
        The most distal point of the face rim (the toe of a bevel).
    radius_mm, length_mm : float
        Shaft radius; length of the shaft inside the scan.
    bevel_deg : float
        Angle between face normal and axis.
    level_hu : float
        CT value of the boundary used (NaN: mask boundary).
    tip_rule : str
        How the tip end was chosen: ``"hint"``, ``"border"`` or ``"tissue"``.
    axis_rms_mm, face_rms_mm, radius_spread_mm : float
        RMS distance of the cross-section centroids from the axis; RMS distance
        of the face points from the face plane; median absolute deviation of
        the radial crossings.
    face_points, voxels : int
    """

    axis: np.ndarray
    axis_point: np.ndarray
    tip_face_centre: np.ndarray
    tip_face_normal: np.ndarray
    tip_point: np.ndarray
    radius_mm: float
    length_mm: float
    bevel_deg: float
    level_hu: float
    tip_rule: str
    axis_rms_mm: float
    face_rms_mm: float
    radius_spread_mm: float
    face_points: int
    voxels: int

    def to_dict(self) -> dict:
        return {"coordinate_system": "LPS", "units": "mm", **to_jsonable(self)}  # NaN -> None (strict JSON)

    @classmethod
    def from_dict(cls, d: dict, source="endoscope") -> EndoscopeGeometry:
        try:
            kw = {}
            for name, f in cls.__dataclass_fields__.items():
                v = d[name]
                if f.type == "np.ndarray":
                    v = np.asarray(v, dtype=np.float64).reshape(3)
                elif f.type == "float":
                    v = float("nan") if v is None else float(v)
                kw[name] = v
            return cls(**kw)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(source, f"not an endoscope geometry ({exc})") from None

    def write_json(self, path, force: bool = False) -> Path:
        path = Path(path)
        with atomic_file(path, force=force) as tmp:
            tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n", encoding="utf-8")
        return path


def read_endoscope_json(path) -> EndoscopeGeometry:
    """Read what :meth:`EndoscopeGeometry.write_json` wrote."""
    path = Path(path)
    return EndoscopeGeometry.from_dict(read_json(path), path)


# ------------------------------------------------------------------------------------------


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _perpendicular_basis(a):
    """Two unit vectors completing ``a`` to a right-handed orthonormal basis."""
    helper = np.eye(3)[np.argmin(np.abs(a))]
    e1 = _unit(np.cross(a, helper))
    return e1, np.cross(a, e1)


def _fit_line(points, weights):
    w = weights / weights.sum()
    c = (points * w[:, None]).sum(0)
    _, _, vt = np.linalg.svd((points - c) * np.sqrt(w)[:, None], full_matrices=False)
    return c, vt[0]


def _full_slabs(P, c, a, h):
    """Cross-section slabs of thickness ``h`` along ``a``; the ones holding a whole section."""
    s = (P - c) @ a
    k = np.floor((s - s.min()) / h).astype(np.int64)
    counts = np.bincount(k).astype(np.float64)
    sums = np.stack([np.bincount(k, weights=P[:, i], minlength=len(counts)) for i in range(3)], 1)
    occupied = counts > 0
    ref = np.percentile(counts[occupied], 75)
    full = occupied & (np.abs(counts - ref) <= 0.15 * ref)
    centroids = sums[full] / counts[full, None]
    return centroids, counts[full], (np.flatnonzero(full) + 0.5) * h + s.min()


class _Sampler:
    """Trilinear CT values at LPS points, on a float32 crop around them."""

    def __init__(self, ct: CTVolume, points, field=None):
        zyx = ct.physical_to_zyx(points.reshape(-1, 3))
        lo = np.maximum(np.floor(zyx.min(0)).astype(int) - 2, 0)
        hi = np.minimum(np.ceil(zyx.max(0)).astype(int) + 3, np.asarray(ct.shape))
        src = ct.array if field is None else field
        self.crop = np.asarray(src[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]], dtype=np.float32)
        if self.crop.size == 0:
            raise InputError(ct.source, "the endoscope's tip region lies outside the volume")
        self.lo = lo
        self.ct = ct

    def __call__(self, points):
        shape = points.shape[:-1]
        zyx = self.ct.physical_to_zyx(points.reshape(-1, 3)) - self.lo
        vals = ndimage.map_coordinates(self.crop, zyx.T, order=1, mode="nearest")
        return vals.reshape(shape)


def _last_exit(values, level):
    """Per row, the fractional sample index of the last crossing from >= level to < level (NaN: none)."""
    inside = values >= level
    exits = inside[:, :-1] & ~inside[:, 1:]
    any_exit = exits.any(axis=1)
    last = values.shape[1] - 2 - np.argmax(exits[:, ::-1], axis=1)
    rows = np.arange(len(values))
    v0, v1 = values[rows, last], values[rows, last + 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (v0 - level) / (v0 - v1)
    return np.where(any_exit, last + t, np.nan)


def _tip_end(ct, mask_zyx, s, s_lo, s_hi, ends, tissue_mask, options):
    """Which end (0: low s, 1: high s) is the tip, and by which rule."""
    if options.tip_near_mm is not None:
        hint = np.asarray(options.tip_near_mm, dtype=np.float64).reshape(3)
        return int(np.argmin(np.linalg.norm(ends - hint, axis=1))), "hint"
    shape = np.asarray(ct.shape)
    on_border = np.any((mask_zyx == 0) | (mask_zyx == shape - 1), axis=1)
    length = s_hi - s_lo
    if on_border.any():
        sb = s[on_border]
        at_lo = np.any(sb < s_lo + 0.25 * length)
        at_hi = np.any(sb > s_hi - 0.25 * length)
        if at_lo and not at_hi:
            return 1, "border"
        if at_hi and not at_lo:
            return 0, "border"
        if at_lo and at_hi:
            raise InputError(
                ct.source, "both ends of the endoscope segment touch the volume border: its tip is not in the scan"
            )
    if tissue_mask is None:
        raise InputError(ct.source, "cannot tell which end of the endoscope is the tip; give a point near the tip")
    counts = []
    spacing_zyx = ct.spacing[::-1]
    for end in ends:
        centre = ct.physical_to_zyx(end)
        half = options.tissue_search_mm / spacing_zyx
        lo = np.maximum(np.floor(centre - half).astype(int), 0)
        hi = np.minimum(np.ceil(centre + half).astype(int) + 1, shape)
        if np.any(hi <= lo):
            counts.append(0)
            continue
        sub = tissue_mask[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
        grid = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi)], indexing="ij"), -1)
        near = np.linalg.norm(ct.zyx_to_physical(grid) - end, axis=-1) <= options.tissue_search_mm
        counts.append(int(np.count_nonzero(sub & near)))
    if max(counts) == 0 or min(counts) * 1.5 > max(counts):
        raise InputError(
            ct.source,
            f"cannot tell which end of the endoscope is the tip (tissue voxels near the ends: {counts}); "
            "give a point near the tip",
        )
    return int(np.argmax(counts)), "tissue"


def locate_endoscope(
    ct: CTVolume, endoscope_mask, tissue_mask=None, options: EndoscopeOptions | None = None
) -> EndoscopeGeometry:
    """Measure the endoscope's shaft axis, tip face and radius from its segment (paper section 2.4).

    Parameters
    ----------
    ct : CTVolume
        The scan (its values give the sub-voxel metal boundary).
    endoscope_mask : (z, y, x) bool array
        The endoscope segment (e.g. :attr:`Segmentation.endoscope`).
    tissue_mask : (z, y, x) bool array, optional
        Used to tell the tip end when the volume border does not.
    options : EndoscopeOptions, optional

    Returns
    -------
    EndoscopeGeometry

    Raises
    ------
    InputError
        Empty or not elongated segment; tip end undecidable; no face found.
    """
    options = options or EndoscopeOptions()
    mask = np.asarray(endoscope_mask, bool)
    if mask.shape != ct.shape:
        raise InputError("endoscope_mask", f"shape {mask.shape} differs from the CT's {ct.shape}")
    mask_zyx = np.argwhere(mask)
    if len(mask_zyx) < 20:
        raise InputError(ct.source, f"the endoscope segment has {len(mask_zyx)} voxels; too few to measure")
    P = ct.zyx_to_physical(mask_zyx.astype(np.float64))
    h = float(ct.spacing.max())

    # 1. Axis: PCA, then a line through full cross-sections (twice, re-slabbing on the new axis).
    c = P.mean(0)
    evals, evecs = np.linalg.eigh(np.cov((P - c).T))
    a = evecs[:, 2]
    if evals[2] < 4.0 * evals[1]:
        raise InputError(ct.source, "the endoscope segment is not elongated enough to have a shaft axis")
    for _ in range(2):
        centroids, counts, _ = _full_slabs(P, c, a, h)
        if len(centroids) < 3:
            raise InputError(ct.source, "the endoscope segment has fewer than 3 whole cross-sections")
        c, a_new = _fit_line(centroids, counts)
        a = a_new if a_new @ a > 0 else -a_new
    off = (centroids - c) - np.outer((centroids - c) @ a, a)
    axis_rms = float(np.sqrt(np.mean(np.sum(off**2, axis=1))))
    area = np.median(counts) * ct.voxel_volume_mm3 / h
    r_mask = float(np.sqrt(area / np.pi))

    # 2. Tip end.
    s = (P - c) @ a
    s_lo, s_hi = float(s.min()), float(s.max())
    ends = np.stack([c + s_lo * a, c + s_hi * a])
    end, rule = _tip_end(ct, mask_zyx, s, s_lo, s_hi, ends, tissue_mask, options)
    if end == 0:
        a, s = -a, -s
        s_lo, s_hi = -s_hi, -s_lo
    s_end = s_hi
    _, _, s_full = _full_slabs(P, c, a, h)
    e1, e2 = _perpendicular_basis(a)


    step = 0.1 * float(ct.spacing.min())
    theta = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2

    # Sample positions. Face: rays along the axis through the face disc, from behind the
    # heel of any bevel up to beyond the tip.
    rho = [0.0] + [f * r_mask for f in (0.25, 0.45, 0.65)]
    disc = np.concatenate(
        [np.zeros((1, 3))]
        + [r * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)
           for k, r in enumerate(rho[1:], 1) for t in [np.linspace(0, 2 * np.pi, 8 * k, endpoint=False)]]
    )  # fmt: skip
    s_start = s_end - 2.5 * r_mask - 2 * h
    ts = np.arange(s_start, s_end + 3 * h, step)
    face_rays = c + disc[:, None, :] + ts[None, :, None] * a
    # Radius: radial rays across the whole cross-sections behind the tip.
    # (within 40 mm of the tip: the sampled crop stays small even for a long oblique shaft)
    s_rad = s_full[(s_full < s_end - 3 * r_mask) & (s_full > s_end - 3 * r_mask - 40.0)]
    if len(s_rad) == 0:
        s_rad = np.array([s_end - 3 * r_mask])
    s_rad = s_rad[np.linspace(0, len(s_rad) - 1, min(8, len(s_rad))).astype(int)]
    rs = np.arange(0.3 * r_mask, 1.5 * r_mask + 3 * h, step)
    radial_rays = (c + s_rad[:, None, None, None] * a + rs[None, None, :, None] * ring[None, :, None, :]).reshape(
        -1, len(rs), 3
    )
    # Air: a ring around the shaft near the tip and points beyond the face.
    stations = s_end - np.linspace(1.0, 3.0, 5) * r_mask
    air_probe = np.concatenate(
        [(c + stations[:, None, None] * a + (r_mask + 3 * h) * ring[None]).reshape(-1, 3),
         c + (s_end + np.linspace(2, 4, 5)[:, None] * h) * a]
    )  # fmt: skip
    air_probe = air_probe[ct.contains(air_probe)]
    every = np.concatenate([face_rays.reshape(-1, 3), radial_rays.reshape(-1, 3), air_probe])

    # 3. Boundary level: half-way between the metal plateau and the air near the tip.
    if options.surface_level_hu is not None:
        level = float(options.surface_level_hu)
    else:
        plateau = float(np.median(ct.array[mask]))
        air = float(np.median(_Sampler(ct, air_probe)(air_probe))) if len(air_probe) else np.nan
        if np.isfinite(air) and plateau - air > 500:
            level = 0.5 * (plateau + air)
        else:
            log.warning("%s: no clear metal-air contrast at the tip; using the segment's boundary", ct.source)
            level = float("nan")
    if np.isfinite(level):
        sample, boundary = _Sampler(ct, every), level
    else:
        sample, boundary = _Sampler(ct, every, field=mask), 0.5

    # 4. Tip face: plane through the face crossings; its normal and where the axis meets it.
    exit_idx = _last_exit(sample(face_rays), boundary)
    ok = np.isfinite(exit_idx)
    if ok.sum() < 6:
        raise InputError(ct.source, "could not find the endoscope's distal face")
    s_exit = s_start + exit_idx[ok] * step
    face = c + disc[ok] + s_exit[:, None] * a
    q = face.mean(0)
    _, _, vt = np.linalg.svd(face - q)
    n = vt[2] if vt[2] @ a > 0 else -vt[2]
    res = (face - q) @ n
    mad = np.median(np.abs(res - np.median(res)))
    keep = np.abs(res - np.median(res)) <= max(3 * 1.4826 * mad, 0.25 * h)
    if keep.sum() >= 6 and not keep.all():
        face = face[keep]
        q = face.mean(0)
        _, _, vt = np.linalg.svd(face - q)
        n = vt[2] if vt[2] @ a > 0 else -vt[2]
    if options.scope_angle_deg is not None and float(options.scope_angle_deg) == 0.0:
        n = a.copy()
    face_rms = float(np.sqrt(np.mean(((face - q) @ n) ** 2)))
    centre = c + (((q - c) @ n) / (a @ n)) * a
    bevel = float(np.degrees(np.arccos(np.clip(n @ a, -1, 1))))
    if options.scope_angle_deg is not None and abs(bevel - float(options.scope_angle_deg)) > 8:
        log.warning(
            "%s: measured tip bevel %.1f deg, expected %.0f deg", ct.source, bevel, float(options.scope_angle_deg)
        )

    # 5. Radius: the median radial crossing.
    r_idx = _last_exit(sample(radial_rays), boundary)
    r_cross = 0.3 * r_mask + r_idx[np.isfinite(r_idx)] * step
    if len(r_cross) >= 8:
        radius = float(np.median(r_cross))
        spread = float(np.median(np.abs(r_cross - radius)))
    else:
        radius, spread = r_mask, float("nan")

    if options.shaft_diameter_mm is not None:
        # The boundary's outward offset, measured on the wall, moved off the face too.
        offset = radius - 0.5 * float(options.shaft_diameter_mm)
        centre = centre - (offset / float(a @ n)) * a
        log.info("%s: face moved %.2f mm inward (radius %.2f mm measured for a %.1f mm shaft)", ct.source,
                 offset, radius, float(options.shaft_diameter_mm))

    # Toe: the rim point of the face plane farthest along the axis.
    tt = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    u = np.cos(tt)[:, None] * e1 + np.sin(tt)[:, None] * e2
    along = -(radius * (u @ n)) / (a @ n)
    toe = centre + along.max() * a + radius * u[np.argmax(along)]

    geometry = EndoscopeGeometry(
        axis=a,
        axis_point=c,
        tip_face_centre=centre,
        tip_face_normal=n,
        tip_point=toe,
        radius_mm=radius,
        length_mm=float(s_end - s_lo),
        bevel_deg=bevel,
        level_hu=float(level),
        tip_rule=rule,
        axis_rms_mm=axis_rms,
        face_rms_mm=face_rms,
        radius_spread_mm=spread,
        face_points=int(len(face)),
        voxels=int(len(P)),
    )
    log.info(
        "endoscope: radius %.2f mm, %.0f mm of shaft in the scan, tip (%s rule) face centre %s mm, "
        "bevel %.1f deg, boundary %s HU; axis RMS %.3f mm, face RMS %.3f mm",
        radius, geometry.length_mm, rule, np.round(centre, 2).tolist(), bevel,
        "mask" if not np.isfinite(level) else f"{level:.0f}", axis_rms, face_rms,
    )  # fmt: skip
    return geometry

"""The calibration object in CT: bead centres and the board's printed face (paper 2.5).

Ceramic beads are the brightest compact things in the object's CT (alumina and
zirconia are well above 1500 HU and often saturate); the endoscope's metal is as
bright but large, and its streaks cross the beads. :func:`find_ct_beads` finds the
beads in four steps:

1. **Threshold.** Unless given, it is chosen from the image: the bright voxels
   (above ``floor_hu``, default 1000 HU, above any plastic, tissue or streak) are
   labelled, the components small enough to be beads give the bead level (the
   median of their peaks), and the threshold is half way between the plastic/tissue
   level (the median of the voxels between -500 HU and the floor) and that bead
   level, never below the floor.
2. **Components** (face connectivity) and **size filtering**: a component larger
   than a bead (the endoscope, a metal rod) or elongated is rejected.
3. **Sub-voxel centre.** Around each candidate, the local background (median of a
   shell outside the bead) and the plateau (a low quantile of the core) set the bead's
   own half-maximum level; the points where the linearly interpolated CT crosses that
   level between face neighbours are the partial-volume edge of the sphere. A sphere is
   fitted to them by geometric least squares, robustly (a soft-L1 start, then refits
   that drop the points beyond ``outlier_sigmas`` robust standard deviations). Edge
   points where a streak crosses, or where the bead touches its post, are left out
   first: those near which the CT just outside the sphere is not the bead's background
   (or just inside, not its plateau). The edge fit then starts a fit of a
   partial-volume sphere model to the undisturbed voxels themselves
   (:func:`refine_sphere`, robust loss), which removes the edge fit's dependence on
   where the samples fall across a one-voxel edge. An intensity-weighted centroid is
   kept as a diagnostic: streaks and posts pull it.
4. **Acceptance**: the fitted diameter within ``diameter_tolerance`` of the
   expected one (when known), a small fit RMS, enough edge points kept, and the
   sphere inside the volume.

:func:`board_plane` finds the plastic plate's printed face: the plate is the
largest component above the air-plastic half level (bright voxels and their halo
removed), its thinnest principal axis the first normal; the face's sub-voxel
points are the crossings of that half level on the bead side whose CT gradient is
along the normal, and a robust plane fit gives the face.

All positions are CT physical LPS millimetres, through the volume's origin,
spacing and direction cosines (:class:`servct_reg.ct.io.CTVolume`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import SimpleITK as sitk
from scipy import ndimage
from scipy.optimize import least_squares
from scipy.special import ndtr
from scipy.spatial import cKDTree

from servct_reg.ct.io import CTVolume, from_sitk
from servct_reg.errors import InputError

log = logging.getLogger(__name__)

HU_AIR = -1000.0


@dataclass(frozen=True)
class CTBeadOptions:
    """Parameters of :func:`find_ct_beads`.

    Attributes
    ----------
    threshold_hu : float or None
        Detection threshold; None chooses it from the image (module notes, step 1).
    floor_hu : float
        The chosen threshold is never below this (plastic, tissue and streaks stay under it).
    diameter_tolerance : float
        A bead's fitted diameter may differ from the expected one by this fraction
        (or by one voxel, whichever is larger).
    min_diameter_mm, max_diameter_mm : float
        The accepted diameters when none is expected.
    max_elongation : float
        Largest ratio of a component's principal standard deviations.
    outlier_sigmas : float
        Edge points farther from the sphere than this many robust standard
        deviations are dropped.
    max_fit_rms : float
        Largest RMS of the kept edge points about the sphere, as a fraction of the radius.
    min_inlier_fraction : float
        At least this fraction of a bead's edge points must fit the sphere.
    streak_sigmas, streak_fraction : float
        An edge point is streaked, and left out, when the CT two voxels outside the
        sphere differs from the bead's background (or two voxels inside, from its
        plateau) by more than ``streak_sigmas`` noise standard deviations and more
        than ``streak_fraction`` of the bead's contrast.
    refine : bool
        Refine the edge fit by fitting a partial-volume sphere to the voxels
        (:func:`refine_sphere`); False keeps the edge fit.
    """

    threshold_hu: float | None = None
    floor_hu: float = 1000.0
    diameter_tolerance: float = 0.3
    min_diameter_mm: float = 1.0
    max_diameter_mm: float = 15.0
    max_elongation: float = 1.8
    outlier_sigmas: float = 3.0
    max_fit_rms: float = 0.1
    min_inlier_fraction: float = 0.6
    streak_sigmas: float = 4.0
    streak_fraction: float = 0.05
    refine: bool = True

    def __post_init__(self):
        for name in ("floor_hu", "diameter_tolerance", "min_diameter_mm", "max_diameter_mm", "max_elongation",
                     "outlier_sigmas", "max_fit_rms", "min_inlier_fraction", "streak_sigmas", "streak_fraction"):
            if not np.isfinite(getattr(self, name)):
                raise InputError(name, "must be finite")
        if self.threshold_hu is not None and not np.isfinite(self.threshold_hu):
            raise InputError("threshold_hu", "must be finite")
        if not 0 < self.min_diameter_mm < self.max_diameter_mm:
            raise InputError("min_diameter_mm", "must be positive and below max_diameter_mm")
        if not 0 < self.diameter_tolerance < 1 or not 0 < self.min_inlier_fraction <= 1:
            raise InputError("diameter_tolerance", "diameter_tolerance and min_inlier_fraction must be in (0, 1)")
        if self.streak_sigmas <= 0 or self.streak_fraction <= 0:
            raise InputError("streak_sigmas", "streak_sigmas and streak_fraction must be > 0")
        if self.max_elongation < 1 or self.outlier_sigmas <= 0 or self.max_fit_rms <= 0:
            raise InputError("max_elongation", "max_elongation >= 1, outlier_sigmas and max_fit_rms > 0")


@dataclass(frozen=True, eq=False)
class CTBeads:
    """Beads found in a CT, in CT LPS mm.

    Attributes
    ----------
    centres_mm : (K, 3) ndarray
        Sphere-fit centres (the measurement).
    radii_mm : (K,) ndarray
        Fitted radii (of the sphere; of its half-maximum surface without the refinement).
    fit_rms_mm : (K,) ndarray
        RMS distance of the kept edge points from the sphere.
    centroids_mm : (K, 3) ndarray
        Intensity-weighted centroids (a diagnostic: streaks and posts pull them).
    edge_centres_mm : (K, 3) ndarray
        The edge fit's centres, before the intensity-model refinement.
    model_rms_hu : (K,) ndarray
        Robust RMS of the refinement's value residuals (NaN without it).
    n_points, n_rejected : (K,) ndarray of int
        Edge points kept and dropped (as streaked or as outliers of the fit).
    n_streaked : (K,) ndarray of int
        Edge points dropped as streaked.
    level_hu, peak_hu, background_hu : (K,) ndarray
        Each bead's half-maximum level, plateau and local background.
    threshold_hu : float
        The detection threshold used.
    n_components : int
        Bright components seen at that threshold.
    rejected : tuple of dict
        Each rejected component's centroid (``centre_mm``), voxel volume and reason.
    source : str
    """

    centres_mm: np.ndarray
    radii_mm: np.ndarray
    fit_rms_mm: np.ndarray
    centroids_mm: np.ndarray
    edge_centres_mm: np.ndarray
    model_rms_hu: np.ndarray
    n_points: np.ndarray
    n_rejected: np.ndarray
    n_streaked: np.ndarray
    level_hu: np.ndarray
    peak_hu: np.ndarray
    background_hu: np.ndarray
    threshold_hu: float
    n_components: int
    rejected: tuple = field(default_factory=tuple)
    source: str = "CT"

    def __len__(self) -> int:
        return len(self.centres_mm)

    def summary(self) -> dict:
        """JSON-ready figures."""
        return {
            "source": self.source,
            "threshold_hu": float(self.threshold_hu),
            "n_components": int(self.n_components),
            "beads": [
                {"centre_mm": c.tolist(), "radius_mm": float(r), "fit_rms_mm": float(f),
                 "centroid_mm": m.tolist(), "edge_centre_mm": ec.tolist(), "n_points": int(n),
                 "n_rejected": int(x), "n_streaked": int(st),
                 "level_hu": float(lv), "peak_hu": float(p), "background_hu": float(b)}
                for c, r, f, m, ec, n, x, st, lv, p, b in zip(
                    self.centres_mm, self.radii_mm, self.fit_rms_mm, self.centroids_mm, self.edge_centres_mm,
                    self.n_points,
                    self.n_rejected, self.n_streaked, self.level_hu, self.peak_hu, self.background_hu)
            ],
            "rejected": [dict(r) for r in self.rejected],
        }


@dataclass(frozen=True)
class Plane:
    """A plane in CT LPS mm: ``normal`` (unit, out of the printed face towards the beads),
    a ``point`` on it, the RMS of the fitted points about it, and how it was measured."""

    normal: np.ndarray
    point: np.ndarray
    rms_mm: float
    n_points: int = 0
    n_rejected: int = 0
    level_hu: float = float("nan")
    plastic_hu: float = float("nan")
    air_hu: float = float("nan")
    thickness_mm: float = float("nan")

    def signed_distance(self, points) -> np.ndarray:
        """Signed distance (mm) of points (..., 3): positive on the beads' side."""
        return (np.asarray(points, dtype=np.float64) - self.point) @ self.normal

    def summary(self) -> dict:
        return {"normal": self.normal.tolist(), "point_mm": self.point.tolist(), "rms_mm": float(self.rms_mm),
                "n_points": int(self.n_points), "n_rejected": int(self.n_rejected),
                "level_hu": float(self.level_hu), "plastic_hu": float(self.plastic_hu),
                "air_hu": float(self.air_hu), "thickness_mm": float(self.thickness_mm)}


@dataclass(frozen=True)
class PlaneOptions:
    """Parameters of :func:`board_plane`.

    Attributes
    ----------
    plastic_hu : float or None
        The plate's HU; None: the median of the voxels between ``plastic_range_hu``.
    plastic_range_hu : (float, float)
        Where the plastic is looked for (acrylic, PLA, polycarbonate: about 50-250 HU).
    max_normal_angle_deg : float
        Face points whose CT gradient leans more than this from the plate's normal
        (the plate's rim, the posts) are not used.
    outlier_sigmas : float
        Points beyond this many robust standard deviations from the plane are dropped.
    bead_clearance_mm : float
        Face points within this distance of a bright voxel (bead, metal, their halo) are not used.
    """

    plastic_hu: float | None = None
    plastic_range_hu: tuple = (-400.0, 800.0)
    max_normal_angle_deg: float = 30.0
    outlier_sigmas: float = 3.0
    bead_clearance_mm: float = 2.0

    def __post_init__(self):
        lo, hi = (float(v) for v in self.plastic_range_hu)
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise InputError("plastic_range_hu", f"must be an increasing pair of HU, got {self.plastic_range_hu}")
        if self.plastic_hu is not None and not np.isfinite(self.plastic_hu):
            raise InputError("plastic_hu", "must be finite")
        if not 0 < self.max_normal_angle_deg < 90 or self.outlier_sigmas <= 0 or self.bead_clearance_mm < 0:
            raise InputError("max_normal_angle_deg", "must be in (0, 90); outlier_sigmas > 0; bead_clearance_mm >= 0")


# -- shared helpers -----------------------------------------------------------------------------


def as_volume(image, source=None) -> CTVolume:
    """A :class:`CTVolume` from a SimpleITK image (or a CTVolume, returned as is)."""
    if isinstance(image, CTVolume):
        return image
    if not isinstance(image, sitk.Image):
        raise InputError(source or "CT", f"expected a SimpleITK image or a CTVolume, got {type(image).__name__}")
    return from_sitk(image, source or "CT image")


def level_crossings(values, level, both=None):
    """Sub-voxel points where ``values`` crosses ``level`` between face neighbours.

    The crossing between two neighbours on opposite sides of the level is placed
    by linear interpolation: the partial-volume edge of an object at that level.

    Parameters
    ----------
    values : (nz, ny, nx) ndarray
    level : float
    both : (nz, ny, nx) bool ndarray or None
        When given, only pairs whose two voxels are both True.

    Returns
    -------
    zyx : (P, 3) ndarray
        Continuous array positions (z, y, x) of the crossings.
    voxel : (P, 3) ndarray of int
        The nearer voxel of each pair.
    """
    values = np.asarray(values, dtype=np.float64)
    out, near = [], []
    for ax in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[ax], hi[ax] = slice(0, -1), slice(1, None)
        a0, a1 = values[tuple(lo)], values[tuple(hi)]
        hit = (a0 - level) * (a1 - level) < 0
        if both is not None:
            hit &= both[tuple(lo)] & both[tuple(hi)]
        idx = np.nonzero(hit)
        v0, v1 = a0[idx], a1[idx]
        t = (level - v0) / (v1 - v0)
        pos = np.stack(idx, axis=1).astype(np.float64)
        pos[:, ax] += t
        vox = np.stack(idx, axis=1)
        vox[:, ax] += (t > 0.5).astype(vox.dtype)
        out.append(pos)
        near.append(vox)
    return np.concatenate(out), np.concatenate(near)


def _robust_sigma(r) -> float:
    return 1.4826 * float(np.median(np.abs(r - np.median(r)))) if len(r) else 0.0


def fit_sphere(points, outlier_sigmas: float = 3.0, floor_mm: float = 0.0, iterations: int = 8):
    """Robust geometric least-squares sphere through points (P, 3).

    An algebraic fit starts a soft-L1 geometric fit; refits on the points within
    ``max(outlier_sigmas * robust sigma, floor_mm)`` of the sphere follow until the
    kept set stops changing.

    Returns
    -------
    centre (3,), radius, rms of the kept points (mm), kept mask (P,)
    """
    p = np.asarray(points, dtype=np.float64)
    shift = p.mean(axis=0)
    q = p - shift  # fit near the origin: the algebraic system stays well conditioned
    a = np.column_stack([2.0 * q, np.ones(len(q))])
    sol = np.linalg.lstsq(a, (q * q).sum(axis=1), rcond=None)[0]
    c0 = sol[:3]
    r0 = float(np.sqrt(max(sol[3] + c0 @ c0, 1e-12)))

    def residuals(x, pts):
        return np.linalg.norm(pts - x[:3], axis=1) - x[3]

    def jac(x, pts):
        d = pts - x[:3]
        n = np.linalg.norm(d, axis=1, keepdims=True)
        return np.column_stack([-d / np.maximum(n, 1e-12), -np.ones(len(pts))])

    scale = max(0.05 * r0, floor_mm, 1e-6)
    x = least_squares(residuals, np.r_[c0, r0], jac=jac, args=(q,), loss="soft_l1", f_scale=scale).x
    keep = np.ones(len(q), dtype=bool)
    for _ in range(iterations):
        r = residuals(x, q)
        sigma = _robust_sigma(r[keep])
        new = np.abs(r - np.median(r[keep])) <= max(outlier_sigmas * sigma, floor_mm)
        if new.sum() < 4:
            break
        if np.array_equal(new, keep):
            break
        keep = new
        x = least_squares(residuals, x, jac=jac, args=(q[keep],)).x
    r = residuals(x, q)
    rms = float(np.sqrt(np.mean(r[keep] ** 2)))
    return x[:3] + shift, float(x[3]), rms, keep


def _physical_positions(ct: CTVolume, zyx) -> np.ndarray:
    return ct.zyx_to_physical(zyx)


def _sample(ct: CTVolume, roi, offset, points) -> np.ndarray:
    """Trilinear CT values of a box (array ``roi`` starting at ``offset`` zyx) at LPS points."""
    zyx = ct.physical_to_zyx(points) - offset
    return ndimage.map_coordinates(roi, zyx.T, order=1, mode="nearest")


def _box_around(ct: CTVolume, centre_mm, radius_mm):
    """Array slices (z, y, x) of the index box holding a ball; and whether it was clipped."""
    ijk = ct.physical_to_index(np.asarray(centre_mm, dtype=np.float64))
    half = np.ceil(radius_mm / ct.spacing).astype(int)
    lo = np.floor(ijk).astype(int) - half
    hi = np.ceil(ijk).astype(int) + half + 1
    size = np.asarray(ct.size)
    clipped = bool(np.any(lo < 0) or np.any(hi > size))
    lo, hi = np.maximum(lo, 0), np.minimum(hi, size)
    return tuple(slice(int(a), int(b)) for a, b in zip(lo[::-1], hi[::-1])), clipped


def _roi_points(ct: CTVolume, box) -> np.ndarray:
    """Physical positions of every voxel of an array box, shape (nz, ny, nx, 3)."""
    z, y, x = np.meshgrid(*[np.arange(s.start, s.stop, dtype=np.float64) for s in box], indexing="ij")
    return ct.zyx_to_physical(np.stack([z, y, x], axis=-1))


# -- beads ---------------------------------------------------------------------------------------


def _components(mask):
    labels, n = ndimage.label(mask)
    return labels, n, ndimage.find_objects(labels)


def _choose_threshold(ct: CTVolume, a, options: CTBeadOptions, max_voxels: float) -> float:
    bright = a > options.floor_hu
    labels, n, boxes = _components(bright)
    peaks = []
    for lab, box in enumerate(boxes, start=1):
        comp = labels[box] == lab
        if comp.sum() <= max_voxels:
            peaks.append(float(a[box][comp].max()))
    if not peaks:
        return float(options.floor_hu)
    sub = a[::2, ::2, ::2]  # a robust level needs no more than every other voxel
    material = sub[(sub > -500.0) & (sub <= options.floor_hu)]
    material_hu = float(np.median(material)) if material.size else HU_AIR
    return float(max(options.floor_hu, 0.5 * (material_hu + float(np.median(peaks)))))


def find_ct_beads(image, n_expected=None, diameter_mm=None, options: CTBeadOptions = CTBeadOptions(),
                  source=None) -> CTBeads:
    """Find the calibration object's beads in its CT (paper 2.5), sub-voxel, in CT LPS mm.

    Parameters
    ----------
    image : SimpleITK.Image or servct_reg.ct.io.CTVolume
        The object's CT (HU).
    n_expected : int or None
        How many beads the object has; finding fewer is logged (the registration
        works with three or more), finding more keeps all (the registration picks).
    diameter_mm : float or None
        The beads' diameter; when given, components and fits of another size are rejected.
    options : CTBeadOptions
    source : str or None
        The CT's file name, for messages.

    Returns
    -------
    CTBeads

    Raises
    ------
    InputError
        No voxel bright enough for a bead, or fewer than three beads accepted.
    """
    ct = as_volume(image, source)
    source = source or ct.source
    if n_expected is not None and (int(n_expected) != n_expected or n_expected < 1):
        raise InputError(source, f"n_expected must be a positive integer, got {n_expected}")
    if diameter_mm is not None and not (np.isfinite(diameter_mm) and diameter_mm > 0):
        raise InputError(source, f"bead diameter must be positive, got {diameter_mm}")
    a = ct.array
    voxel_mm3 = ct.voxel_volume_mm3
    h_max = float(ct.spacing.max())
    d_max = float(diameter_mm) if diameter_mm is not None else options.max_diameter_mm
    # At any threshold above the half level a bead's component is at most the sphere
    # plus a voxel's shell; 2.5x allows for blur and noise.
    max_voxels = 2.5 * (np.pi / 6.0 * (d_max + h_max) ** 3) / voxel_mm3
    # Well above the half level a bead keeps most of its volume; specks of a few voxels
    # (streak or noise peaks next to the metal) are not beads.
    d_min = float(diameter_mm) if diameter_mm is not None else options.min_diameter_mm
    min_voxels = max(1.0, 0.05 * (np.pi / 6.0 * d_min**3) / voxel_mm3)

    if not np.any(a > options.floor_hu):
        raise InputError(source, f"no voxel above {options.floor_hu:.0f} HU: no ceramic beads in this CT")
    threshold = (float(options.threshold_hu) if options.threshold_hu is not None
                 else _choose_threshold(ct, a, options, max_voxels))
    labels, n, boxes = _components(a > threshold)

    found, rejected = [], []
    for lab, box in enumerate(boxes, start=1):
        comp = labels[box] == lab
        zyx = np.argwhere(comp) + np.array([s.start for s in box])
        pts = _physical_positions(ct, zyx.astype(np.float64))
        centroid = pts.mean(axis=0)
        volume = comp.sum() * voxel_mm3

        def reject(reason, centre=centroid, volume=volume):
            rejected.append({"centre_mm": [round(float(v), 3) for v in centre],
                             "volume_mm3": round(float(volume), 2), "reason": reason})

        if comp.sum() > max_voxels:
            reject(f"too large for a bead ({volume:.0f} mm^3)")
            continue
        if comp.sum() < min_voxels:
            reject(f"too small for a bead ({volume:.2f} mm^3)")
            continue
        if len(pts) >= 30:
            ev = np.linalg.eigvalsh(np.cov(pts.T))
            # A sphere's voxels have equal spreads up to the voxel's own variance.
            ev = ev + (ct.spacing.min() ** 2) / 12.0
            if np.sqrt(ev[-1] / ev[0]) > options.max_elongation:
                reject(f"elongated (principal spreads {np.sqrt(ev[0]):.2f}..{np.sqrt(ev[-1]):.2f} mm)")
                continue
        result = _fit_bead(ct, a, labels, lab, centroid, volume, diameter_mm, options)
        if isinstance(result, str):
            reject(result)
            continue
        found.append(result)

    if len(found) < 3:
        why = "; ".join(f"{k} {v}" for k, v in _reasons(rejected).items())
        raise InputError(source, f"found {len(found)} bead(s) in the CT, need at least 3 "
                                 f"(threshold {threshold:.0f} HU, {n} bright component(s)"
                                 + (f"; rejected: {why}" if why else "") + ")")
    if n_expected is not None and len(found) != n_expected:
        log.warning("%s: found %d beads in the CT, the object has %d", source, len(found), n_expected)

    cols = {k: np.array([f[k] for f in found]) for k in found[0]}
    return CTBeads(
        centres_mm=cols["centre"].reshape(-1, 3), radii_mm=cols["radius"], fit_rms_mm=cols["rms"],
        centroids_mm=cols["centroid"].reshape(-1, 3), edge_centres_mm=cols["edge_centre"].reshape(-1, 3),
        model_rms_hu=cols["model_rms"], n_points=cols["n_points"].astype(int),
        n_rejected=cols["n_rejected"].astype(int), n_streaked=cols["n_streaked"].astype(int),
        level_hu=cols["level"], peak_hu=cols["peak"],
        background_hu=cols["background"], threshold_hu=threshold, n_components=int(n),
        rejected=tuple(rejected), source=str(source),
    )


def _reasons(rejected) -> dict:
    """Rejections counted by kind (the reason up to its parenthesis)."""
    out = {}
    for r in rejected:
        key = r["reason"].split(" (")[0]
        out[key] = out.get(key, 0) + 1
    return {f"{v}x": k for k, v in out.items()}


def _fit_bead(ct: CTVolume, a, labels, lab, centroid, volume, diameter_mm, options: CTBeadOptions):
    """One component's sub-voxel sphere; a string says why it is not a bead."""
    h_max, h_min = float(ct.spacing.max()), float(ct.spacing.min())
    r_guess = 0.5 * float(diameter_mm) if diameter_mm is not None else float((3.0 * volume / (4 * np.pi)) ** (1 / 3))
    reach = r_guess + 4.0 * h_max
    box, clipped = _box_around(ct, centroid, reach)
    if clipped:
        return "cut by the volume's edge"
    roi = a[box].astype(np.float64)
    grid = _roi_points(ct, box)
    dist = np.linalg.norm(grid - centroid, axis=-1)
    others = (labels[box] != 0) & (labels[box] != lab)

    shell = (dist > r_guess + 2.0 * h_max) & ~others
    background = float(np.median(roi[shell]))
    core = (dist <= r_guess - 1.5 * h_max) & ~others
    # The plateau: a low quantile of the core, which a bright streak through part of it does not lift.
    peak = float(np.quantile(roi[core], 0.25)) if core.any() else float(roi[labels[box] == lab].max())
    if peak <= background:
        return "no plateau above its background"
    level = 0.5 * (background + peak)

    near = (dist <= r_guess + 2.0 * h_max) & ~others
    zyx, _ = level_crossings(roi, level, both=near)
    if len(zyx) < 12:
        return f"too few edge points ({len(zyx)})"
    offset = np.array([s.start for s in box], dtype=np.float64)
    pts = _physical_positions(ct, zyx + offset)
    centre, radius, rms, keep = fit_sphere(pts, options.outlier_sigmas, floor_mm=0.05 * h_min)

    # Streaks and attachments (the post, the plate): an edge point near which the CT just
    # outside the sphere is not the bead's background (or just inside, not its plateau)
    # has its level crossing shifted by them, so it is left out of the fit. "Near" is
    # within 1.5 voxels of its radial projection onto a shell 1.5-3 voxels outside; at
    # least half of the points are kept (the least disturbed).
    noise = _robust_sigma(roi[shell])
    tolerance = max(options.streak_sigmas * noise, options.streak_fraction * (peak - background))
    u = pts - centre
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    d_fit = np.linalg.norm(grid - centre, axis=-1)
    ring = (d_fit >= radius + 1.5 * h_max) & (d_fit <= radius + 3.0 * h_max)
    disturbed = grid[ring & (np.abs(roi - background) > tolerance)]
    reach_mm = 1.5 * h_max
    if len(disturbed):
        gap = cKDTree(disturbed).query(centre + u * (radius + 2.25 * h_max), distance_upper_bound=4 * reach_mm)[0]
    else:
        gap = np.full(len(pts), np.inf)
    score = reach_mm / np.maximum(gap, 1e-9)
    if radius >= 4.0 * h_max:  # a plateau two voxels deep: a dark or bright streak inside shows there
        inside = _sample(ct, roi, offset, centre + u * (radius - 2.0 * h_max))
        score = np.maximum(score, np.abs(inside - peak) / tolerance)
    clean = score <= 1.0
    if clean.sum() < 0.5 * len(pts):
        clean = score <= np.quantile(score, 0.5)
    n_streaked = int((~clean).sum())
    if n_streaked:
        centre, radius, rms, kept = fit_sphere(pts[clean], options.outlier_sigmas, floor_mm=0.05 * h_min)
        keep = np.zeros(len(pts), dtype=bool)
        keep[np.flatnonzero(clean)[kept]] = True
    edge_centre = centre
    model_rms = float("nan")
    if options.refine:
        usable = (np.linalg.norm(grid - centre, axis=-1) <= radius + 2.5 * h_max) & ~others
        usable &= _undisturbed(grid, centre, radius, h_max, disturbed, reach_mm)
        if usable.sum() >= 20:
            c_model, r_model, model_rms = refine_sphere(ct, grid[usable], roi[usable], centre, radius, background,
                                                        peak, saturation=float(a.max()), noise=noise)
            # A refinement is a fraction of a voxel; a larger move means the model did not fit.
            if np.linalg.norm(c_model - centre) <= 0.5 * h_max and abs(r_model - radius) <= 0.5 * h_max:
                centre, radius = c_model, r_model
                rms = float(np.sqrt(np.mean((np.linalg.norm(pts[keep] - centre, axis=1) - radius) ** 2)))
            else:
                log.debug("bead near %s: the intensity model moved %.2f mm; keeping the edge fit",
                          np.round(centre, 2).tolist(), float(np.linalg.norm(c_model - centre)))
                model_rms = float("nan")

    if diameter_mm is not None:
        tol = max(options.diameter_tolerance * diameter_mm, h_max)
        if abs(2.0 * radius - diameter_mm) > tol:
            return f"wrong diameter (fitted {2 * radius:.2f} mm, expected {diameter_mm:.2f} mm)"
    elif not options.min_diameter_mm <= 2.0 * radius <= options.max_diameter_mm:
        return (f"wrong diameter (fitted {2 * radius:.2f} mm, outside "
                f"{options.min_diameter_mm}..{options.max_diameter_mm} mm)")
    if np.linalg.norm(centre - centroid) > radius:
        return "sphere fit left the component"
    if rms > options.max_fit_rms * radius + 0.05 * h_min:
        return f"not spherical (fit rms {rms:.2f} mm for radius {radius:.2f} mm)"
    fits = keep.sum() / max(len(pts) - n_streaked, 1)  # of the points the streaks left
    if fits < options.min_inlier_fraction:
        return f"edge not spherical (only {fits:.0%} of it fits a sphere)"

    # The intensity-weighted centroid over the same neighbourhood, for comparison.
    window = (np.linalg.norm(grid - centre, axis=-1) <= radius + 1.5 * h_max) & ~others
    w = np.clip(roi - background, 0.0, peak - background) * window
    weighted = (grid * w[..., None]).reshape(-1, 3).sum(axis=0) / max(float(w.sum()), 1e-12)
    return {"centre": centre, "radius": radius, "rms": rms, "centroid": weighted, "edge_centre": edge_centre,
            "model_rms": model_rms, "n_points": int(keep.sum()),
            "n_rejected": int((~keep).sum()), "n_streaked": n_streaked, "level": level, "peak": peak,
            "background": background}


def _undisturbed(grid, centre, radius, h_max, disturbed, reach_mm):
    """Voxels whose radial projection onto the outer shell is farther than ``reach_mm`` from
    every disturbed shell voxel (streaks, posts): the voxels the bead alone explains."""
    out = np.ones(grid.shape[:-1], dtype=bool)
    if not len(disturbed):
        return out
    u = grid - centre
    u /= np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-12)
    q = (centre + u * (radius + 2.25 * h_max)).reshape(-1, 3)
    gap = cKDTree(disturbed).query(q, distance_upper_bound=4 * reach_mm)[0]
    return (gap >= reach_mm).reshape(out.shape)


def refine_sphere(ct: CTVolume, points, values, centre, radius, background, peak, saturation=np.inf, noise=1.0):
    """Fit a partial-volume sphere to CT values: centre, radius, background, plateau, blur.

    The model is ``b + (p - b) * Phi((R - |x - c|) / sigma(n))`` (clipped at the
    scanner's ``saturation``), with ``sigma(n)^2 = k * sum_i (n . d_i)^2 h_i^2`` the
    blur along the surface normal ``n`` (voxel ``h_i`` along grid axis ``d_i``: thick
    slices blur surfaces facing along them more; ``k`` is fitted, 1/12 for the box
    alone). A robust (soft-L1) loss keeps a streak's voxels from pulling it. It starts
    from the edge fit and removes that fit's dependence on where the voxel samples fall
    on the edge (linear interpolation across a one-voxel edge).

    Returns
    -------
    centre (3,), radius, robust RMS of the value residuals (HU)
    """
    points = np.asarray(points, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    h2 = ct.spacing**2

    def model(x):
        d = points - x[:3]
        r = np.linalg.norm(d, axis=1)
        n = d / np.maximum(r, 1e-12)[:, None]
        sigma = np.sqrt(np.exp(x[6]) * ((n @ ct.direction) ** 2 @ h2))
        return np.minimum(x[4] + (x[5] - x[4]) * ndtr((x[3] - r) / np.maximum(sigma, 1e-6)), saturation)

    x0 = np.r_[centre, radius, background, peak, np.log(0.17)]
    fit = least_squares(lambda x: model(x) - values, x0, loss="soft_l1", f_scale=3.0 * max(noise, 1.0),
                        x_scale=np.r_[np.full(4, 0.1), 100.0, 100.0, 0.1])
    return fit.x[:3].copy(), float(fit.x[3]), 1.4826 * float(np.median(np.abs(fit.fun)))


# -- the board's printed face ----------------------------------------------------------------------


def board_plane(image, beads=None, options: PlaneOptions = PlaneOptions(), source=None,
                bead_options: CTBeadOptions = CTBeadOptions()) -> Plane:
    """The plastic plate's printed face in CT (paper 2.5): a sub-voxel plane fit.

    Parameters
    ----------
    image : SimpleITK.Image or CTVolume
        The object's CT.
    beads : CTBeads or (K, 3) array_like or None
        The beads in CT (they stand on the printed face's side and orient the
        normal); None finds them with :func:`find_ct_beads`.
    options : PlaneOptions
    source : str or None
        The CT's file name, for messages.
    bead_options : CTBeadOptions
        Used when ``beads`` is None, and for the bright threshold (beads and metal
        are masked out of the plastic).

    Returns
    -------
    Plane
        ``normal`` out of the printed face (towards the beads), ``point`` on the face
        (the mean of the fitted points), ``rms_mm`` of the fitted points,
        ``thickness_mm`` the plate's extent along the normal at the half level.

    Raises
    ------
    InputError
        No plastic found, or too few face points.
    """
    ct = as_volume(image, source)
    source = source or ct.source
    if beads is None:
        beads = find_ct_beads(ct, options=bead_options, source=source)
    bead_points = beads.centres_mm if isinstance(beads, CTBeads) else np.asarray(beads, dtype=np.float64).reshape(-1, 3)
    bright_hu = bead_options.threshold_hu if bead_options.threshold_hu is not None else bead_options.floor_hu
    a = ct.array
    sub = a[::2, ::2, ::2]
    air = sub[sub < -500.0]
    air_hu = float(np.median(air)) if air.size else HU_AIR
    if options.plastic_hu is not None:
        plastic_hu = float(options.plastic_hu)
    else:
        lo, hi = options.plastic_range_hu
        plastic = sub[(sub > lo) & (sub < hi)]
        if plastic.size == 0:
            raise InputError(source, f"no voxel between {lo:.0f} and {hi:.0f} HU: no plastic board in this CT")
        plastic_hu = float(np.median(plastic))
    if plastic_hu <= air_hu + 100.0:
        raise InputError(source, f"the plastic ({plastic_hu:.0f} HU) is not above the air ({air_hu:.0f} HU)")
    level = 0.5 * (air_hu + plastic_hu)

    # Bright things (beads, metal) and their partial-volume halo are not plastic.
    steps = np.maximum(1, np.ceil(options.bead_clearance_mm / ct.spacing)).astype(int)[::-1]
    bright = (a > bright_hu).view(np.uint8)
    for ax, step in enumerate(steps):  # a box dilation, one axis at a time
        bright = ndimage.maximum_filter1d(bright, 2 * int(step) + 1, axis=ax)
    bright = bright.view(bool)
    labels, n, boxes = _components((a > level) & ~bright)
    if n == 0:
        raise InputError(source, f"nothing above the air-plastic level {level:.0f} HU: no board in this CT")
    lab = int(np.argmax(np.bincount(labels.ravel(), minlength=n + 1)[1:])) + 1
    box = boxes[lab - 1]
    pad = 2
    box = tuple(slice(max(s.start - pad, 0), min(s.stop + pad, dim)) for s, dim in zip(box, a.shape))
    plate = labels[box] == lab
    offset = np.array([s.start for s in box], dtype=np.float64)
    vox = _physical_positions(ct, np.argwhere(plate) + offset)
    centre = vox.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov(vox.T))
    normal = evecs[:, 0]
    if len(bead_points) and (bead_points.mean(axis=0) - centre) @ normal < 0:
        normal = -normal

    roi = a[box].astype(np.float64)
    if options.plastic_hu is None:
        # The plate's own interior is a better plastic level than the range's median
        # (which partial-volume voxels and other plastics lower or raise).
        interior = ndimage.binary_erosion(plate)
        if interior.sum() >= 100:
            plastic_hu = float(np.median(roi[interior]))
            level = 0.5 * (air_hu + plastic_hu)
    grown = ndimage.binary_dilation(plate, iterations=2) & ~bright[box]
    zyx, near = level_crossings(roi, level, both=grown)
    pts = _physical_positions(ct, zyx + offset)
    grad = _gradient_at(ct, roi, near)
    gnorm = np.linalg.norm(grad, axis=1)
    cos = -(grad @ normal) / np.maximum(gnorm, 1e-12)  # the printed face: CT falls towards the beads
    side = (pts - centre) @ normal
    face = (cos >= np.cos(np.radians(options.max_normal_angle_deg))) & (side > 0)
    back = (-cos >= np.cos(np.radians(options.max_normal_angle_deg))) & (side < 0)
    if face.sum() < 10:
        raise InputError(source, f"only {int(face.sum())} points on the board's printed face: no plate face found")
    normal_fit, point, rms, keep = fit_plane(pts[face], options.outlier_sigmas, floor_mm=0.02 * float(ct.spacing.min()))
    if normal_fit @ normal < 0:
        normal_fit = -normal_fit
    thickness = float(np.median((point - pts[back]) @ normal_fit)) if back.any() else float("nan")
    return Plane(normal=normal_fit, point=point, rms_mm=rms, n_points=int(keep.sum()),
                 n_rejected=int((~keep).sum()), level_hu=level, plastic_hu=plastic_hu, air_hu=air_hu,
                 thickness_mm=thickness)


def _gradient_at(ct: CTVolume, values, zyx_int) -> np.ndarray:
    """Physical CT gradient (HU/mm) at voxels, by central differences."""
    g = np.zeros((len(zyx_int), 3))
    shape = np.asarray(values.shape)
    for ax in range(3):
        up = zyx_int.copy()
        dn = zyx_int.copy()
        up[:, ax] = np.minimum(up[:, ax] + 1, shape[ax] - 1)
        dn[:, ax] = np.maximum(dn[:, ax] - 1, 0)
        steps = (up[:, ax] - dn[:, ax]).astype(np.float64)
        g[:, ax] = (values[tuple(up.T)] - values[tuple(dn.T)]) / np.maximum(steps, 1.0)
    g_ijk = g[:, ::-1] / ct.spacing  # per mm along each index axis
    return g_ijk @ ct.direction.T


def fit_plane(points, outlier_sigmas: float = 3.0, floor_mm: float = 0.0, iterations: int = 8):
    """Robust total-least-squares plane through points (P, 3).

    Returns
    -------
    normal (3,), point (3,), rms (mm) of the kept points, kept mask (P,)
    """
    p = np.asarray(points, dtype=np.float64)
    keep = np.ones(len(p), dtype=bool)
    for _ in range(iterations):
        point = p[keep].mean(axis=0)
        normal = np.linalg.eigh(np.cov((p[keep] - point).T))[1][:, 0]
        r = (p - point) @ normal
        sigma = _robust_sigma(r[keep])
        new = np.abs(r - np.median(r[keep])) <= max(outlier_sigmas * sigma, floor_mm)
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
    point = p[keep].mean(axis=0)
    normal = np.linalg.eigh(np.cov((p[keep] - point).T))[1][:, 0]
    rms = float(np.sqrt(np.mean(((p[keep] - point) @ normal) ** 2)))
    return normal, point, rms, keep

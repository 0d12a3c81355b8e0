"""The per-pixel uncertainty of a reference: what the pose and the CT surface contribute
(paper section 2.7, extended to the whole image).

The paper's averaging gives the spread of the repeated alignments. That spread says
how well the alignments agree, not how far the reference lies from the anatomy: the
starts of an automatic alignment converge to one minimum, and the surface the
reference renders has an error of its own. Here the standard deviation of a pixel's
reference disparity (and depth) is the root sum of squares of

* **spread**: the standard deviation across the inlier alignments (the paper's);
* **pose**: the change of the pixel's value when the pose moves by one standard
  deviation of each constrained parameter (rotations about the camera axes, the
  shift along the endoscope), from renders at the pose plus and minus that step. A
  silhouette between two surfaces that the step moves over a pixel gives that pixel
  the size of the jump;
* **surface**: the CT surface's accuracy along its normal (a share of the voxel,
  larger on triangles placed by the segmentation's edits and fills, or left on the
  threshold's iso-surface, rather than at the CT profile's half-maximum), seen
  along the pixel's ray (divided by the cosine of the viewing angle), taken in
  z-depth (times the ray's z-component) and converted to disparity by ``d / Z``;
* **outline**: within the distance an outline error of the CT surface spans in the
  image (``f * outline / Z`` pixels), a pixel next to a depth discontinuity may see
  the other surface: half the local range of the reference there.

The defaults are calibrated on the phantom (docs/alignment.md gives the figures:
the share of pixels whose error against the truth lies within one and two standard
deviations, per frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from . import frames
from . import optioncheck as check
from .reference import depth_edges
from .render import SurfaceScene
from .stereo import RectifiedStereo


@dataclass(frozen=True)
class UncertaintyOptions:
    """What the per-pixel uncertainty adds to the spread of the alignments.

    Attributes
    ----------
    rotation_deg : float
        The smallest standard deviation of the pose's rotation about each camera
        axis (degrees): what the spread of the alignments and the objective's
        curvature do not show.
    shift_mm : float
        The same for the shift along the endoscope (mm).
    cost_noise : float
        The rise of the alignment's objective (1 - mean ZNCC) within which poses
        are indistinguishable: sets the pose's standard deviations from the
        objective's curvature (:func:`curvature_sigma`).
    probe_px : float
        The curvature's finite-difference step, as image motion in full-resolution
        pixels (wide enough that the objective's noise does not decide it).
    probe_widenings : int
        Where a probe finds no positive curvature, it is repeated up to this many
        times, twice as wide each time; still none, the standard deviation is the cap.
    max_rotation_deg, max_shift_mm : float
        The largest pose standard deviations (a flat objective).
    surface_voxels : float
        Standard deviation of the CT surface along its normal, in voxels (the
        largest spacing), where the surface follows the CT's own profile.
    approximate_voxels : float
        The same on the surface's approximate triangles
        (:attr:`~servct_reg.ct.surface.Surface.approximate_triangles`: placed by
        the mask where it overruled the CT, or left on the threshold's
        iso-surface, about a third of a voxel outside the true edge).
    outline_voxels : float
        Standard deviation of the CT surface's outline (silhouettes, thin edges),
        in voxels: sets the band next to depth discontinuities.
    max_obliquity_deg : float
        Viewing angles beyond this count as this (a grazing ray's depth error is
        bounded by the outline term, not by 1 / cos).
    """

    rotation_deg: float = 0.02
    shift_mm: float = 0.12
    cost_noise: float = 2e-4
    probe_px: float = 2.0
    probe_widenings: int = 2
    max_rotation_deg: float = 1.0
    max_shift_mm: float = 2.0
    surface_voxels: float = 0.03
    approximate_voxels: float = 0.15
    outline_voxels: float = 0.5
    max_obliquity_deg: float = 75.0

    def __post_init__(self):
        for name in ("rotation_deg", "shift_mm", "cost_noise", "surface_voxels", "approximate_voxels",
                     "outline_voxels"):
            check.number(name, getattr(self, name), 0)
        check.number("probe_px", self.probe_px, 0, strict=True)
        check.integer("probe_widenings", self.probe_widenings, 0)
        check.number("max_rotation_deg", self.max_rotation_deg, self.rotation_deg)
        check.number("max_shift_mm", self.max_shift_mm, self.shift_mm)
        check.number("max_obliquity_deg", self.max_obliquity_deg, 0, 89.9)


@dataclass(frozen=True, eq=False)
class Uncertainty:
    """Per-pixel standard deviations of a reference and their parts.

    Attributes
    ----------
    disparity_std, depth_std : (H, W) ndarray
        Total (px, mm); NaN where the reference has no value.
    parts : dict of str -> (H, W) ndarray
        The disparity standard deviation of each part: ``spread``, ``pose``,
        ``surface``, ``outline`` (px).
    pose_sigma : (4,) ndarray
        The pose's standard deviations used (rx, ry, rz in radians, shift in mm).
    options : UncertaintyOptions
    """

    disparity_std: np.ndarray
    depth_std: np.ndarray
    parts: dict
    pose_sigma: np.ndarray
    options: UncertaintyOptions

    def summary(self) -> dict:
        """Medians of the total and of each part over the pixels with a value, JSON-ready."""
        ok = np.isfinite(self.disparity_std)

        def median(a):
            return float(np.median(a[ok])) if ok.any() else None

        return {"disparity_std_px_median": median(self.disparity_std),
                "disparity_std_px_p90": float(np.percentile(self.disparity_std[ok], 90)) if ok.any() else None,
                "depth_std_mm_median": median(self.depth_std),
                "parts_px_median": {k: median(v) for k, v in self.parts.items()},
                "pose_sigma": {"rotation_deg": np.rad2deg(self.pose_sigma[:3]).round(5).tolist(),
                               "shift_mm": round(float(self.pose_sigma[3]), 5)}}


def floor_sigma(options: UncertaintyOptions) -> np.ndarray:
    """The pose's standard deviations (rx, ry, rz in radians, shift in mm) below which
    no frame goes: ``rotation_deg`` and ``shift_mm``."""
    return np.r_[np.full(3, np.deg2rad(options.rotation_deg)), options.shift_mm]


def pose_steps(pose, cam_from_ct, steps) -> list:
    """The poses ``steps`` either side of ``cam_from_ct`` along each constrained
    parameter: pairs ``(minus, plus)`` for rx, ry, rz (radians) and the shift (mm).

    ``pose`` is the frame's :class:`~servct_reg.pose.ConstrainedPose`; its
    parametrisation (rotations about the camera axes with the camera kept on the
    tip's rule, the shift along the shaft) moves the pose as the alignment does.
    """
    p0 = pose.params(cam_from_ct)
    base = pose.cam_from_ct(p0)
    back = frames.invert(base)
    steps = np.asarray(steps, dtype=np.float64)
    out = []
    for k, step in enumerate(steps):
        pair = []
        for sign in (-1.0, 1.0):
            p = p0.copy()
            p[k] += sign * step
            # The change applied to the pose itself, which may lie a hair off the shaft line.
            pair.append(pose.cam_from_ct(p) @ back @ np.asarray(cam_from_ct, dtype=np.float64))
        out.append(tuple(pair))
    return out


def curvature_sigma(cost, pose, cam_from_ct, probe, options: UncertaintyOptions):
    """The pose's standard deviations from the curvature of the alignment's objective.

    With the objective ``c`` near its minimum ``c(p) = c0 + H (p - p0)^2 / 2`` along
    each parameter, the poses whose cost lies within ``cost_noise`` of the minimum
    are those within ``sqrt(2 cost_noise / H)``: a flat objective (a view with little
    texture to hold the pose) gives a large standard deviation, a sharp one a small
    one (a Laplace approximation, diagonal). Bounded below by :func:`floor_sigma`
    and above by ``max_rotation_deg`` / ``max_shift_mm``.

    Parameters
    ----------
    cost : callable
        ``cost(cam_from_ct) -> float``, the objective the alignment minimised.
    pose : ConstrainedPose
    cam_from_ct : (4, 4) array_like
        The reference pose.
    probe : (4,) array_like
        The finite-difference steps (radians, mm), e.g. two pixels of image motion
        (widened where no bowl is found: ``probe_widenings``).
    options : UncertaintyOptions

    Returns
    -------
    sigma : (4,) ndarray
        Radians (rx, ry, rz) and mm (shift).
    curvature : (4,) ndarray
        ``H`` per parameter (cost per radian^2, per mm^2).
    """
    c0 = float(cost(np.asarray(cam_from_ct, dtype=np.float64)))
    probe = np.asarray(probe, dtype=np.float64)
    curvature = np.full(4, np.nan)
    for widen in 2.0 ** np.arange(options.probe_widenings + 1):
        # A parameter whose probe found no bowl (the objective's texture-scale noise, a
        # local bump) is probed again twice as wide.
        again = ~(curvature > 0)
        if not again.any():
            break
        step = probe * widen
        for k, (minus, plus) in enumerate(pose_steps(pose, cam_from_ct, step)):
            if again[k]:
                curvature[k] = (float(cost(minus)) + float(cost(plus)) - 2.0 * c0) / step[k] ** 2
    cap = np.r_[np.full(3, np.deg2rad(options.max_rotation_deg)), options.max_shift_mm]
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = np.where(curvature > 0, np.sqrt(2.0 * options.cost_noise / curvature), cap)
    return np.clip(sigma, floor_sigma(options), cap), curvature


def _half_difference(minus, plus):
    """Half the difference of two maps; where one is missing, the one-sided difference is unknown: 0.

    So a pixel that one of the steps moves off the surface's edge (into no reference)
    gets no pose part there: the outline part covers edges between two surfaces, and
    past the surface's own edge the truth usually has no value either."""
    with np.errstate(invalid="ignore"):
        d = 0.5 * (plus - minus)
    return np.where(np.isfinite(d), d, 0.0)


def _local_range(values, radius: int):
    """Max minus min of the finite values within a (2r+1) square window."""
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    v = values.astype(np.float32)
    hi = cv2.dilate(np.where(np.isfinite(v), v, -np.inf).astype(np.float32), k)
    lo = cv2.erode(np.where(np.isfinite(v), v, np.inf).astype(np.float32), k)
    return np.asarray(hi - lo, dtype=np.float64)


def reference_uncertainty(scene: SurfaceScene, stereo: RectifiedStereo, pose, cam_from_ct, voxel_mm: float,
                          spread_disparity_std=None, spread_depth_std=None, approximate_triangles=None,
                          pose_sigma=None, options: UncertaintyOptions = UncertaintyOptions()) -> Uncertainty:
    """Per-pixel standard deviations of the reference rendered at ``cam_from_ct``.

    Parameters
    ----------
    scene : SurfaceScene
        The CT surface the reference renders.
    stereo : RectifiedStereo
    pose : ConstrainedPose
        The frame's constrained pose (for the pose part's steps).
    cam_from_ct : (4, 4) array_like
        The reference pose (the consensus).
    voxel_mm : float
        The CT's largest voxel spacing.
    spread_disparity_std, spread_depth_std : (H, W) array_like, optional
        The spread across the inlier alignments (NaN: undefined, counted as 0).
    approximate_triangles : (M,) array_like of bool, optional
        Triangles whose place is less certain (``approximate_voxels``).
    pose_sigma : (4,) array_like, optional
        The pose's standard deviations (radians, mm), e.g. from
        :func:`curvature_sigma`; default :func:`floor_sigma`.
    options : UncertaintyOptions

    Returns
    -------
    Uncertainty
    """
    view = scene.render_view(cam_from_ct, stereo.K1, stereo.image_size)
    depth = view.depth
    disparity = stereo.depth_to_disparity(depth)
    has = np.isfinite(depth)

    # Pose: renders one standard deviation either side along each parameter.
    pose_d2 = np.zeros(depth.shape)
    pose_z2 = np.zeros(depth.shape)
    pose_sigma = floor_sigma(options) if pose_sigma is None else np.asarray(pose_sigma, dtype=np.float64)
    for minus, plus in pose_steps(pose, cam_from_ct, pose_sigma):
        zm = scene.render_view(minus, stereo.K1, stereo.image_size).depth
        zp = scene.render_view(plus, stereo.K1, stereo.image_size).depth
        pose_z2 += _half_difference(zm, zp) ** 2
        pose_d2 += _half_difference(stereo.depth_to_disparity(zm), stereo.depth_to_disparity(zp)) ** 2

    # Surface: its accuracy along the normal, seen along the ray.
    sigma_n = np.full(depth.shape, options.surface_voxels * voxel_mm)
    if approximate_triangles is not None:
        edited = np.asarray(approximate_triangles, bool)[np.maximum(view.triangle_ids, 0)] & has
        sigma_n[edited] = options.approximate_voxels * voxel_mm
    rays = view.directions / np.linalg.norm(view.directions, axis=-1, keepdims=True)
    cos = np.abs(np.einsum("hwk,hwk->hw", np.nan_to_num(view.normals), rays))
    cos = np.maximum(cos, np.cos(np.deg2rad(options.max_obliquity_deg)))
    # Moved sigma_n along its normal, the hit moves sigma_n / cos along the ray: its z-depth by r_z times that.
    surface_z = sigma_n / cos * rays[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        surface_d = np.abs(disparity - stereo.doffs) / depth * surface_z

    # Outline: next to a depth discontinuity, half the local range within the band.
    z_typical = float(np.median(depth[has])) if has.any() else 1.0
    radius = int(np.ceil(stereo.f * options.outline_voxels * voxel_mm / z_typical))
    outline_d = outline_z = np.zeros(depth.shape)
    if radius > 0:
        near = cv2.dilate(depth_edges(depth).astype(np.uint8), np.ones((2 * radius + 1,) * 2, np.uint8)) > 0
        outline_d = np.where(near, 0.5 * np.nan_to_num(_local_range(disparity, radius), posinf=0.0, neginf=0.0), 0.0)
        outline_z = np.where(near, 0.5 * np.nan_to_num(_local_range(depth, radius), posinf=0.0, neginf=0.0), 0.0)

    spread_d = np.zeros(depth.shape) if spread_disparity_std is None else np.nan_to_num(spread_disparity_std)
    spread_z = np.zeros(depth.shape) if spread_depth_std is None else np.nan_to_num(spread_depth_std)
    parts = {"spread": spread_d, "pose": np.sqrt(pose_d2), "surface": np.nan_to_num(surface_d),
             "outline": outline_d}
    total_d = np.sqrt(sum(p**2 for p in parts.values()))
    total_z = np.sqrt(spread_z**2 + pose_z2 + np.nan_to_num(surface_z) ** 2 + outline_z**2)
    parts = {k: np.where(has, v, np.nan) for k, v in parts.items()}
    return Uncertainty(np.where(has, total_d, np.nan), np.where(has, total_z, np.nan), parts, pose_sigma, options)

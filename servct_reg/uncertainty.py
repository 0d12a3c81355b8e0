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
  silhouette the step moves over a pixel gives that pixel the size of the jump;
* **surface**: the CT surface's accuracy along its normal (a share of the voxel,
  larger on triangles the segmentation's edits or fills made rather than the CT's
  own profile), seen along the pixel's ray (divided by the cosine of the viewing
  angle) and converted to disparity by ``d / Z``;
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
        Standard deviation of the pose's rotation about each camera axis that the
        spread of the alignments does not show (degrees).
    shift_mm : float
        The same for the shift along the endoscope (mm).
    surface_voxels : float
        Standard deviation of the CT surface along its normal, in voxels (the
        largest spacing), where the surface follows the CT's own profile.
    edited_voxels : float
        The same on triangles next to voxels the segmentation overruled (hand
        edits, filled cavities): their position comes from the mask, not the CT.
    outline_voxels : float
        Standard deviation of the CT surface's outline (silhouettes, thin edges),
        in voxels: sets the band next to depth discontinuities.
    max_obliquity_deg : float
        Viewing angles beyond this count as this (a grazing ray's depth error is
        bounded by the outline term, not by 1 / cos).
    """

    rotation_deg: float = 0.02
    shift_mm: float = 0.1
    surface_voxels: float = 0.15
    edited_voxels: float = 0.5
    outline_voxels: float = 0.5
    max_obliquity_deg: float = 75.0

    def __post_init__(self):
        for name in ("rotation_deg", "shift_mm", "surface_voxels", "edited_voxels", "outline_voxels"):
            check.number(name, getattr(self, name), 0)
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
    options : UncertaintyOptions
    """

    disparity_std: np.ndarray
    depth_std: np.ndarray
    parts: dict
    options: UncertaintyOptions

    def summary(self) -> dict:
        """Medians of the total and of each part over the pixels with a value, JSON-ready."""
        ok = np.isfinite(self.disparity_std)

        def median(a):
            return float(np.median(a[ok])) if ok.any() else None

        return {"disparity_std_px_median": median(self.disparity_std),
                "disparity_std_px_p90": float(np.percentile(self.disparity_std[ok], 90)) if ok.any() else None,
                "depth_std_mm_median": median(self.depth_std),
                "parts_px_median": {k: median(v) for k, v in self.parts.items()}}


def pose_steps(pose, cam_from_ct, options: UncertaintyOptions) -> list:
    """The poses one standard deviation either side of ``cam_from_ct`` along each
    constrained parameter: pairs ``(minus, plus)`` for rx, ry, rz and the shift.

    ``pose`` is the frame's :class:`~servct_reg.pose.ConstrainedPose`; its
    parametrisation (rotations about the camera axes with the camera kept on the
    tip's rule, the shift along the shaft) moves the pose as the alignment does.
    """
    p0 = pose.params(cam_from_ct)
    base = pose.cam_from_ct(p0)
    back = frames.invert(base)
    steps = np.r_[np.full(3, np.deg2rad(options.rotation_deg)), options.shift_mm]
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


def _half_difference(minus, plus):
    """Half the difference of two maps; where one is missing, the one-sided difference is unknown: 0."""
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
                          spread_disparity_std=None, spread_depth_std=None, edited_triangles=None,
                          options: UncertaintyOptions = UncertaintyOptions()) -> Uncertainty:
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
    edited_triangles : (M,) array_like of bool, optional
        Triangles next to voxels the segmentation overruled.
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
    for minus, plus in pose_steps(pose, cam_from_ct, options):
        zm = scene.render_view(minus, stereo.K1, stereo.image_size).depth
        zp = scene.render_view(plus, stereo.K1, stereo.image_size).depth
        pose_z2 += _half_difference(zm, zp) ** 2
        pose_d2 += _half_difference(stereo.depth_to_disparity(zm), stereo.depth_to_disparity(zp)) ** 2

    # Surface: its accuracy along the normal, seen along the ray.
    sigma_n = np.full(depth.shape, options.surface_voxels * voxel_mm)
    if edited_triangles is not None:
        edited = np.asarray(edited_triangles, bool)[np.maximum(view.triangle_ids, 0)] & has
        sigma_n[edited] = options.edited_voxels * voxel_mm
    rays = view.directions / np.linalg.norm(view.directions, axis=-1, keepdims=True)
    cos = np.abs(np.einsum("hwk,hwk->hw", np.nan_to_num(view.normals), rays))
    cos = np.maximum(cos, np.cos(np.deg2rad(options.max_obliquity_deg)))
    surface_z = sigma_n / cos
    with np.errstate(invalid="ignore", divide="ignore"):
        surface_d = np.abs(disparity - stereo.doffs) / depth * surface_z

    # Outline: next to a depth discontinuity, half the local range within the band.
    z_typical = float(np.median(depth[has])) if has.any() else 1.0
    radius = max(1, int(np.ceil(stereo.f * options.outline_voxels * voxel_mm / z_typical)))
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
    return Uncertainty(np.where(has, total_d, np.nan), np.where(has, total_z, np.nan), parts, options)

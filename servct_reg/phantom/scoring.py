"""Scoring a built reference against the phantom's truth, pixel for pixel.

A pipeline rectifies the raw images with its OWN calibration, so its rectified
pixels are not exactly the truth's. To score its reference maps fairly, the true
maps are computed in the pipeline's rectified frame:

1. a rectified left pixel (u, v) goes back to the raw pixel it was resampled
   from, through the pipeline's calibration (exactly what
   ``cv2.initUndistortRectifyMap`` does);
2. that raw pixel's TRUE ray (true intrinsics and distortion) meets the TRUE
   surface at X;
3. the true depth is X's z in the pipeline's rectified left frame (R1 applied to
   the raw left frame), and the true disparity is u minus the column where the
   pipeline's rectified right image shows X (X through the true right camera
   and lens, then through the pipeline's right rectification).

Calibration errors therefore count against the reference, as they would on real
data.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .. import frames
from ..rectify import rectify_points
from ..reference import Occlusion, near_depth_edges
from ..render import SurfaceScene, pinhole_directions
from .truth import FrameTruth, Truth


@dataclass(frozen=True, eq=False)
class TrueMaps:
    """True left depth and disparity in a pipeline's rectified frame (NaN = none),
    the residual row offset of the correspondence (0 for a perfect calibration),
    and the material seen at each pixel (0 = none)."""

    depth: np.ndarray
    disparity: np.ndarray
    row_offset: np.ndarray
    materials: np.ndarray


def true_maps(truth: Truth, frame: FrameTruth, calibration, scene: SurfaceScene | None = None) -> TrueMaps:
    """True maps of ``frame`` for images rectified with ``calibration``.

    Parameters
    ----------
    truth : Truth
    frame : FrameTruth
    calibration : servct_reg.calibration.StereoCalibration
        The calibration the pipeline used (K1, D1, R1, P1, K2, D2, R2, P2).
    scene : SurfaceScene, optional
        The frame's true surface, if already built.

    Returns
    -------
    TrueMaps
    """
    surface = frame.surface()
    if scene is None:
        scene = surface.scene(source=str(frame.surface_path))
    rig = truth.rig
    w, h = calibration.image_size
    # 1. rectified pixel -> raw pixel through the pipeline's calibration
    rect_dirs = pinhole_directions(calibration.P1[:, :3], (w, h)).reshape(-1, 3)
    raw_dirs_cal = rect_dirs @ calibration.R1  # R1^T applied to row vectors
    raw_px, _ = cv2.projectPoints(raw_dirs_cal, np.zeros(3), np.zeros(3), calibration.K1, calibration.D1)
    # 2. the true ray of that raw pixel, and the true surface point
    true_dirs = rig.directions_at("left", raw_px.reshape(-1, 2))
    ct_from_raw = frames.invert(frame.left_raw_from_ct)
    hits = scene.cast(ct_from_raw[:3, 3], frames.rotate(ct_from_raw, true_dirs))
    x_raw = true_dirs * hits.t[:, None]  # true raw-left frame
    x_raw[~hits.hit] = np.nan
    # 3. depth in the pipeline's rectified frame; disparity through the true right camera
    depth = (x_raw @ calibration.R1.T)[:, 2]
    x_right = x_raw @ rig.R.T + rig.T.reshape(3)
    ok = hits.hit
    disparity = np.full(len(x_raw), np.nan)
    row = np.full(len(x_raw), np.nan)
    if ok.any():
        q, _ = cv2.projectPoints(x_right[ok], np.zeros(3), np.zeros(3), rig.K2, rig.D2)
        rect_r = rectify_points(calibration, q.reshape(-1, 2), "right")  # what the pipeline's rectification does
        v, u = np.divmod(np.flatnonzero(ok), w)
        disparity[ok] = u - rect_r[:, 0]
        row[ok] = rect_r[:, 1] - v
    materials = np.where(hits.hit, surface.materials[np.maximum(hits.triangle_ids, 0)], 0).astype(np.uint8)
    return TrueMaps(depth.reshape(h, w), disparity.reshape(h, w), row.reshape(h, w), materials.reshape(h, w))


def scoring_mask(scene: SurfaceScene, cam_from_ct, stereo, truth_maps: TrueMaps, tolerance_mm: float,
                 band_px: int = 3) -> np.ndarray:
    """Where a reference built on the pipeline's CT surface can be scored for its
    alignment: the CT surface, seen from the TRUE pose, lies within
    ``tolerance_mm`` (along the ray) of the true surface, and the pixel is more than
    ``band_px`` from a depth discontinuity of either.

    Elsewhere the CT surface itself is wrong, whatever the pose: its outline near
    silhouettes is off by up to a voxel (several pixels at endoscope distances),
    narrow crevices are bridged by the partial-volume blur, and hand-painted
    membranes are as thick as the brush; and next to a depth edge a sub-pixel
    shift swaps surfaces, so a pixel's error is the size of the jump (Middlebury
    scores such "disc" regions apart). The mask depends on the surfaces and the
    true pose only, never on the pose being scored.

    Parameters
    ----------
    scene : SurfaceScene
        The pipeline's CT surface.
    cam_from_ct : (4, 4) array_like
        The true rectified-left pose in the pipeline's rectified frame.
    stereo : RectifiedStereo
        The pipeline's rectified rig.
    truth_maps : TrueMaps
    tolerance_mm : float
        For example one voxel.
    band_px : int
    """
    depth = scene.render_view(cam_from_ct, stereo.K1, stereo.image_size).depth
    with np.errstate(invalid="ignore"):
        agree = np.abs(depth - truth_maps.depth) <= tolerance_mm
    return agree & ~near_depth_edges(depth, band_px) & ~near_depth_edges(truth_maps.depth, band_px)


@dataclass(frozen=True)
class ReferenceError:
    """Error of a reference against the truth on its non-occluded (black) pixels."""

    rms_disparity_px: float
    rms_depth_mm: float
    median_abs_disparity_px: float
    n_pixels: int
    bad1_pct: float = float("nan")  # % of the pixels with |disparity error| > 1 px
    bad3_pct: float = float("nan")  # ... > 3 px


def reference_error(disparity, depth, occlusion_left, truth_maps: TrueMaps, mask=None) -> ReferenceError:
    """RMS disparity and depth error of a reference on pixels it marks valid
    (black: visible in both views) where the truth has a value, within ``mask``."""
    ok = (np.asarray(occlusion_left) == Occlusion.VALID) & np.isfinite(disparity) & np.isfinite(truth_maps.disparity)
    if mask is not None:
        ok &= mask
    if not ok.any():
        return ReferenceError(float("nan"), float("nan"), float("nan"), 0)
    dd = disparity[ok] - truth_maps.disparity[ok]
    dz = depth[ok] - truth_maps.depth[ok]
    return ReferenceError(float(np.sqrt(np.mean(dd**2))), float(np.sqrt(np.mean(dz**2))),
                          float(np.median(np.abs(dd))), int(ok.sum()),
                          float(100.0 * np.mean(np.abs(dd) > 1.0)), float(100.0 * np.mean(np.abs(dd) > 3.0)))

"""Rectify raw stereo images and points with a stereo calibration.

Paper section 2.2: once calibrated, every raw pair is resampled into the
rectified rig (P1, P2, Q) in which corresponding points share an image row.
Images go through ``cv2.initUndistortRectifyMap`` + ``cv2.remap`` (bilinear);
points through ``cv2.undistortPoints`` with R1/P1 (R2/P2).

The calibration argument is anything with the attributes ``K1, D1, K2, D2, R1,
R2, P1, P2, image_size`` (a :class:`~servct_reg.calibration.StereoCalibration`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import InputError

# undistortPoints runs 5 fixed-point iterations by default: measured at the image
# corners, 5e-6 px short of convergence for the phantom's lens and 2e-3 px for a
# wide lens (k3 = 0.6); iterating to convergence costs nothing here.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)


@dataclass(frozen=True, eq=False)
class RectificationMaps:
    """Per-pixel source coordinates of the rectified images (float32, H x W).

    ``left_x[v, u], left_y[v, u]`` is where rectified left pixel (u, v) samples
    the raw left image; likewise for the right camera.
    """

    left_x: np.ndarray
    left_y: np.ndarray
    right_x: np.ndarray
    right_y: np.ndarray


def _side(calibration, side):
    if side == "left":
        return calibration.K1, calibration.D1, calibration.R1, calibration.P1
    if side == "right":
        return calibration.K2, calibration.D2, calibration.R2, calibration.P2
    raise ValueError(f"side must be 'left' or 'right', got {side!r}")


def rectification_maps(calibration) -> RectificationMaps:
    """Remap tables from the raw to the rectified images (paper section 2.2).

    Parameters
    ----------
    calibration : StereoCalibration
        Raw intrinsics (K, D), rectifying rotations (R1, R2) and projections
        (P1, P2) with the raw ``image_size`` (width, height).

    Returns
    -------
    RectificationMaps
        Float32 maps of the calibration's image size (not the 16-bit
        fixed-point form, which rounds positions to 1/32 px).
    """
    maps = []
    for side in ("left", "right"):
        K, D, R, P = _side(calibration, side)
        mx, my = cv2.initUndistortRectifyMap(
            K, D, R, P, tuple(int(s) for s in calibration.image_size), cv2.CV_32FC1
        )
        maps += [mx, my]
    return RectificationMaps(*maps)


def _maps(calibration, maps):
    """``maps``, else the calibration's cached ones (``calibration.maps``) if it has them, else computed."""
    if maps is None:
        maps = getattr(calibration, "maps", None) or rectification_maps(calibration)
    return maps


def rectify_image(calibration, image, side, source=None, maps=None) -> np.ndarray:
    """Resample one raw image into the rectified rig.

    Parameters
    ----------
    calibration : StereoCalibration
    image : (H, W) or (H, W, C) ndarray
        Raw image (BGR for colour), of the calibration's image size.
    side : {"left", "right"}
    source : str, optional
        File name used in error messages.
    maps : RectificationMaps, optional
        Precomputed maps (:func:`rectification_maps`); by default the
        calibration's cached maps are used when it has them
        (``calibration.maps``), else they are computed.

    Returns
    -------
    ndarray
        Same shape and dtype; pixels that fall outside the raw image are 0.

    Raises
    ------
    InputError
        The image size differs from the calibration's.
    """
    _side(calibration, side)
    image = np.asarray(image)
    if image.ndim not in (2, 3) or image.size == 0:
        raise InputError(source or f"{side} image", f"expected an image array, got shape {image.shape}")
    calibration.rectified.check_image_size(image.shape, source or f"{side} image")  # raw and rectified: one size
    maps = _maps(calibration, maps)
    mx, my = (maps.left_x, maps.left_y) if side == "left" else (maps.right_x, maps.right_y)
    return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def rectify_pair(calibration, left_bgr, right_bgr, sources=(None, None), maps=None):
    """Rectify a raw stereo pair (paper section 2.2).

    Parameters
    ----------
    calibration : StereoCalibration
    left_bgr, right_bgr : ndarray
        Raw left and right images (8-bit BGR, or any image ``cv2.remap`` takes).
    sources : (str, str), optional
        File names of the two images, for error messages.
    maps : RectificationMaps, optional
        Precomputed maps; by default the calibration's cached maps are used
        when it has them (``calibration.maps``), else they are computed.

    Returns
    -------
    (left_rectified, right_rectified) : tuple of ndarray

    Raises
    ------
    InputError
        An image whose size is not the calibration's (naming that image).
    """
    maps = _maps(calibration, maps)  # resolved once for both images
    left = rectify_image(calibration, left_bgr, "left", sources[0], maps)
    right = rectify_image(calibration, right_bgr, "right", sources[1], maps)
    return left, right


def rectify_points(calibration, points, side) -> np.ndarray:
    """Map raw pixel coordinates into the rectified image of one camera.

    Parameters
    ----------
    calibration : StereoCalibration
    points : (N, 2) array_like
        Raw (distorted) pixel coordinates, OpenCV convention (integer = pixel centre).
    side : {"left", "right"}

    Returns
    -------
    (N, 2) ndarray of float64
        Rectified pixel coordinates (undistorted, rotated by R1/R2, projected by P1/P2).
    """
    K, D, R, P = _side(calibration, side)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 1, 2)
    if pts.shape[0] == 0:
        return np.zeros((0, 2))
    out = cv2.undistortPoints(pts, K, D, R=R, P=P, criteria=_UNDISTORT_CRITERIA)
    return out.reshape(-1, 2)

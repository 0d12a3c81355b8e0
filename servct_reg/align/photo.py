"""Stereo photo-consistency of a candidate pose (the automatic counterpart of the
paper's interactive overlay, section 2.6).

For a candidate ``cam_from_ct`` the CT surface is rendered into the rectified
left camera; its depth gives the disparity ``d = f*b/Z + (cx1 - cx2)``; the
right rectified image is resampled at ``(u - d, v)`` into the left view and
compared with the left image by zero-mean normalised cross-correlation (ZNCC)
in small windows. ZNCC is insensitive to the gain and offset differences
between the two endoscope cameras (paper section 5). Pixels with no reference,
pixels the right camera cannot see (occluded by the surface itself, found
from the left disparity by the ordering constraint, or outside the right
image), saturated or specular pixels, and textureless windows are left out.

Work is done on an image pyramid (coarse to fine): at level L the images are
``cv2.pyrDown``-ed L times, which keeps pixel centres: x_L = x / 2**L, so
f_L = f / 2**L and cx_L = cx / 2**L.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from .. import optioncheck as check
from ..errors import InputError
from ..render import SurfaceScene, pinhole_directions
from ..stereo import RectifiedStereo


@dataclass(frozen=True)
class PhotoOptions:
    """Options of the photo-consistency score.

    Attributes
    ----------
    window : int
        Side of the square ZNCC window in pixels at every level (odd).
    saturation : int
        A pixel whose brightest channel reaches this value is a specular
        highlight or saturated, and is left out (with a small dilation).
    whiteness : float
        A bright pixel whose colour saturation is below this fraction of the
        image's median tissue saturation is a (non-saturated) highlight.
    min_texture : float
        Windows whose grey-level standard deviation (0-255 scale) is below this
        carry no usable texture and are left out.
    """

    window: int = 9
    saturation: int = 245
    whiteness: float = 0.6
    min_texture: float = 1.5

    def __post_init__(self):
        check.integer("window", self.window, 3)
        if self.window % 2 == 0:
            raise InputError("window", f"must be an odd number >= 3, got {self.window}")
        check.integer("saturation", self.saturation, 1)
        check.number("saturation", self.saturation, maximum=255)
        check.number("whiteness", self.whiteness, 0, 1)
        check.number("min_texture", self.min_texture, 0)


@dataclass(frozen=True, eq=False)
class PyramidLevel:
    """One level of the rectified stereo pyramid."""

    level: int
    stereo: RectifiedStereo
    left: np.ndarray  # float32 grey, 0-255
    right: np.ndarray
    left_ok: np.ndarray  # bool: not saturated / specular
    right_ok: np.ndarray
    directions: np.ndarray  # pinhole rays of this level (z = 1)


def _grey(bgr) -> np.ndarray:
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)


def _unsaturated(bgr, threshold, whiteness) -> np.ndarray:
    """Pixels free of saturation and specular highlights.

    A highlight reflects the light's (white) colour, so besides saturated pixels
    it shows as pixels brighter than their surroundings and of low colour
    saturation on tissue that is otherwise strongly coloured; highlights sit at
    different surface points in
    the two eyes and would pull the disparity, so they are masked with a margin.
    """
    top = bgr.max(axis=2).astype(np.float32)
    low = bgr.min(axis=2).astype(np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        chroma = np.where(top > 0, (top - low) / top, 0.0)
    tissue_chroma = np.median(chroma[top > 40]) if np.any(top > 40) else 0.0
    # ... and brighter than its surroundings: pale tissue (fat, membranes) is not.
    surround = cv2.GaussianBlur(top, (0, 0), 8.0)
    specular = (top >= threshold) | ((top > 1.12 * surround) & (chroma < whiteness * tissue_chroma))
    specular = cv2.dilate(specular.astype(np.uint8), np.ones((11, 11), np.uint8)) > 0
    return ~specular


def scaled_stereo(stereo: RectifiedStereo, level: int, size) -> RectifiedStereo:
    """The rig seen at pyramid ``level`` (pixel coordinates divided by 2**level)."""
    s = 0.5**level
    scale = np.diag([s, s, 1.0])
    return RectifiedStereo.from_matrices(scale @ stereo.P1, scale @ stereo.P2, size)


def build_pyramid(left_bgr, right_bgr, stereo: RectifiedStereo, levels, options: PhotoOptions):
    """Pyramid levels of a rectified pair, keyed by level number.

    Parameters
    ----------
    left_bgr, right_bgr : (H, W, 3) uint8
        Rectified images, BGR.
    stereo : RectifiedStereo
    levels : iterable of int
        Levels wanted (0 = full resolution).

    Returns
    -------
    dict of int -> PyramidLevel
    """
    stereo.check_image_size(left_bgr.shape, "left rectified image")
    stereo.check_image_size(right_bgr.shape, "right rectified image")
    out = {}
    left, right = left_bgr, right_bgr
    for level in range(max(levels) + 1):
        if level:
            left, right = cv2.pyrDown(left), cv2.pyrDown(right)
        if level in levels:
            h, w = left.shape[:2]
            rig = scaled_stereo(stereo, level, (w, h))
            out[level] = PyramidLevel(
                level, rig, _grey(left), _grey(right),
                _unsaturated(left, options.saturation, options.whiteness),
                _unsaturated(right, options.saturation, options.whiteness),
                pinhole_directions(rig.K1, (w, h)),
            )
    return out


def visible_in_right(disparity, tolerance_px: float = 0.5) -> np.ndarray:
    """Left pixels whose surface point the right camera can see, from the left
    disparity alone (a z-buffer in the right image).

    Every left pixel is splatted onto the two right-image columns around
    ``u - d``; each right pixel keeps the largest disparity (the nearest
    surface) that lands on it, and a left pixel is visible when its own
    disparity is within ``tolerance_px`` of that, and it lands inside the image.
    """
    h, w = disparity.shape
    x_right = np.arange(w, dtype=np.float64)[None, :] - disparity
    with np.errstate(invalid="ignore"):  # NaN (no reference) is not inside
        inside = (x_right >= -0.5) & (x_right < w - 0.5)
    # Only the pixels that land in the right image are splatted (the same z-buffer, fewer temporaries).
    idx = np.flatnonzero(inside)
    x = x_right.ravel()[idx]
    d = np.asarray(disparity, dtype=np.float64).ravel()[idx]
    row_start = idx - idx % w
    lo = np.clip(np.floor(x), 0, w - 1).astype(np.int64)
    zbuf = np.full(h * w, -np.inf)
    np.maximum.at(zbuf, row_start + lo, d)
    np.maximum.at(zbuf, row_start + np.minimum(lo + 1, w - 1), d)
    nearest = np.clip(np.rint(x), 0, w - 1).astype(np.int64)
    out = np.zeros(h * w, bool)
    out[idx] = d >= zbuf[row_start + nearest] - tolerance_px
    return out.reshape(h, w)


@dataclass(frozen=True)
class PhotoScore:
    """Photo-consistency of one pose at one level.

    Attributes
    ----------
    cost : float
        1 - weighted mean ZNCC over the usable pixels (0 is perfect, 2 worst);
        2.0 when no pixel is usable.
    zncc : float
        Weighted mean ZNCC.
    usable_fraction : float
        Share of the level's pixels that entered the score.
    render_seconds, seconds : float
        Time spent rendering the depth, and in all.
    """

    cost: float
    zncc: float
    usable_fraction: float
    render_seconds: float = 0.0
    seconds: float = 0.0


def window_moments(image, window: int, weight=None, weight_sum=None):
    """Mean and variance of an image over square box windows.

    Parameters
    ----------
    image : (H, W) ndarray of float32
    window : int
        Side of the window, pixels.
    weight : (H, W) ndarray of float32, optional
        Per-pixel weights: the moments are then weighted, and pixels beyond the
        image's border weigh 0 (NaN where a window holds no weight). Without
        weights every pixel counts and the border is reflected.
    weight_sum : (H, W) ndarray of float32, optional
        The weights' window sums, when already computed (:func:`zncc_map` needs
        them for both images).

    Returns
    -------
    mean, variance : (H, W) ndarrays of float32
        The variance is clipped at 0 (the one-pass formula can dip below it).
    """
    k = (window, window)
    if weight is None:
        mean = cv2.boxFilter(image, cv2.CV_32F, k)
        return mean, np.maximum(cv2.boxFilter(image * image, cv2.CV_32F, k) - mean * mean, 0.0)
    wsum = _box_sum(weight, window) if weight_sum is None else weight_sum
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = _box_sum(weight * image, window) / wsum
        return mean, np.maximum(_box_sum(weight * image * image, window) / wsum - mean * mean, 0.0)


def _box_sum(x, window):
    return cv2.boxFilter(x, cv2.CV_32F, (window, window), normalize=False, borderType=cv2.BORDER_CONSTANT)


def zncc_map(a, b, weight, window: int):
    """Windowed ZNCC of two images with per-pixel weights (box windows).

    Returns the ZNCC map, the per-window weight sum and the windowed standard
    deviations of ``a`` and ``b``.
    """
    # float32 is ample: window sums of at most 31x31 values of 0-255 squared.
    a = a.astype(np.float32)
    b = b.astype(np.float32)
    weight = weight.astype(np.float32)
    wsum = _box_sum(weight, window)
    ma, va = window_moments(a, window, weight, wsum)
    mb, vb = window_moments(b, window, weight, wsum)
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = _box_sum(weight * a * b, window) / wsum - ma * mb
        rho = cov / np.sqrt(va * vb)
    return rho, wsum, np.sqrt(va), np.sqrt(vb)


def photo_score(scene: SurfaceScene, cam_from_ct, level: PyramidLevel, options: PhotoOptions) -> PhotoScore:
    """Score a candidate rectified-left pose by stereo photo-consistency.

    Parameters
    ----------
    scene : SurfaceScene
        The CT surface.
    cam_from_ct : (4, 4) ndarray
        Candidate pose of the rectified left camera.
    level : PyramidLevel
        The images and rig at one pyramid level.
    options : PhotoOptions

    Returns
    -------
    PhotoScore
    """
    t0 = time.perf_counter()
    rig = level.stereo
    view = scene.render_view(cam_from_ct, rig.K1, rig.image_size, directions=level.directions, exact=False)
    t_render = time.perf_counter() - t0
    return score_depth(view.depth, level, options, t_render, t0)


def score_depth(depth, level: PyramidLevel, options: PhotoOptions, render_seconds: float = 0.0,
                t0: float | None = None) -> PhotoScore:
    """:func:`photo_score` of a left depth map already rendered at ``level``
    (the optimiser reuses the render its last step made).

    Parameters
    ----------
    depth : (H, W) ndarray
        z-depth of the CT surface in the level's left camera, NaN where none.
    level : PyramidLevel
    options : PhotoOptions
    render_seconds : float
        What rendering ``depth`` took (reported in the score).
    t0 : float, optional
        ``time.perf_counter()`` when the work began (default: now).

    Returns
    -------
    PhotoScore
    """
    t0 = time.perf_counter() if t0 is None else t0
    t_render = render_seconds
    rig = level.stereo
    disparity = rig.depth_to_disparity(depth)
    h, w = disparity.shape
    map_x = (np.arange(w, dtype=np.float32)[None, :] - disparity.astype(np.float32))
    map_y = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w))
    warped = cv2.remap(level.right, np.nan_to_num(map_x, nan=-1e4), np.ascontiguousarray(map_y),
                       cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    ok_r = cv2.remap(level.right_ok.astype(np.uint8), np.nan_to_num(map_x, nan=-1e4), np.ascontiguousarray(map_y),
                     cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    usable = visible_in_right(disparity) & level.left_ok & ok_r
    weight = usable.astype(np.float32)
    rho, wsum, sa, sb = zncc_map(level.left, warped, weight, options.window)
    full = wsum >= 0.5 * options.window**2
    good = usable & full & (sa >= options.min_texture) & (sb >= options.min_texture) & np.isfinite(rho)
    n = int(np.count_nonzero(good))
    seconds = time.perf_counter() - t0
    if n == 0:
        return PhotoScore(2.0, -1.0, 0.0, t_render, seconds)
    zncc = float(rho[good].mean())
    return PhotoScore(1.0 - zncc, zncc, n / (h * w), t_render, seconds)


def texture_fraction(left_bgr, has_reference, options: PhotoOptions = PhotoOptions(), min_std: float = 4.0) -> float:
    """Share of the pixels with a reference whose neighbourhood has texture to
    align on: at half resolution, a ZNCC window's grey-level standard deviation
    of at least ``min_std`` (0-255 scale, well above sensor noise), away from
    specular highlights.

    Parameters
    ----------
    left_bgr : (H, W, 3) uint8
        Rectified left image.
    has_reference : (H, W) bool
        Pixels where the CT surface is seen.
    """
    half = cv2.pyrDown(left_bgr)
    grey = _grey(half)
    std = np.sqrt(window_moments(grey, options.window)[1])
    textured = (std >= min_std) & _unsaturated(half, options.saturation, options.whiteness)
    ref = cv2.resize(np.asarray(has_reference, np.uint8), (half.shape[1], half.shape[0]),
                     interpolation=cv2.INTER_NEAREST) > 0
    return float(np.count_nonzero(textured & ref) / max(np.count_nonzero(ref), 1))

"""Classical stereo baselines on a SERV-CT dataset (paper section 3.1).

Two matchers from OpenCV compute left-to-right disparities
``d = u_left - u_right`` (NaN where they give none) on the rectified pairs:

* ``sgbm``: semi-global block matching, ``cv2.StereoSGBM``. Its search range
  starts at ``floor(cx1 - cx2)`` (the disparity of a point at infinity), so
  rigs rectified without CALIB_ZERO_DISPARITY are handled; results carry
  OpenCV's 1/16 px precision, and OpenCV's invalid marker
  (``(minDisparity - 1) * 16``) becomes NaN.
* ``quasidense``: the quasi-dense matcher of Stoyanov et al. (the paper's
  "Stereo-UCL"), ``cv2.stereo.QuasiDenseStereo`` from opencv-contrib. Its
  ``getDisparity()`` is the unsigned length ``sqrt(dx^2 + dy^2)`` of each
  match with NaN for none, so the signed disparity is taken from
  ``getDenseMatches()`` instead: ``p0.x - p1.x`` for matches whose rows differ
  by at most ``max_row_offset``. Matches are integer pixels.

:func:`write_baseline` writes the estimates as ``<out>/<Experiment>/<NNN>.png``
(16-bit, value * 256, 0 = none), the layout ``servct-reg evaluate`` reads.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from . import optioncheck as check
from . import pngio
from .dataset import index_dataset
from .errors import InputError
from .outputs import atomic_dir
from .stereo import RectifiedStereo

log = logging.getLogger(__name__)

_SGBM_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
               "hh": cv2.STEREO_SGBM_MODE_HH}


@dataclass(frozen=True)
class SGBMOptions:
    """Parameters of ``cv2.StereoSGBM`` for 720x576 endoscope pairs.

    Attributes
    ----------
    num_disparities : int
        Search range above ``floor(cx1 - cx2)``; a multiple of 16. 160 covers
        the ~150 px of SERV-CT's nearest tissue.
    block_size : int
        Odd matching window; P1 = 8 * 3 * block_size^2, P2 = 32 * 3 * block_size^2
        (OpenCV's suggested smoothness penalties for colour images).
    mode : {"3way", "sgbm", "hh"}
        OpenCV's SGBM variant: 8-direction single pass ("3way", fast), the
        5-direction default ("sgbm") or full 8-direction ("hh", more memory).
    uniqueness_ratio, speckle_window, speckle_range, disp12_max_diff : int
        OpenCV's post-filters: best match margin (%), speckle filter region
        size and disparity range, left-right consistency tolerance (px).
    """

    num_disparities: int = 160
    block_size: int = 5
    mode: str = "3way"
    uniqueness_ratio: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1

    def __post_init__(self):
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise InputError("num_disparities", f"must be a positive multiple of 16, got {self.num_disparities}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise InputError("block_size", f"must be odd and positive, got {self.block_size}")
        if self.mode not in _SGBM_MODES:
            raise InputError("mode", f"must be one of {sorted(_SGBM_MODES)}, got {self.mode!r}")
        check.integer("uniqueness_ratio", self.uniqueness_ratio, 0)
        check.number("uniqueness_ratio", self.uniqueness_ratio, maximum=100)
        check.integer("speckle_window", self.speckle_window, 0)
        check.integer("speckle_range", self.speckle_range, 0)
        check.integer("disp12_max_diff", self.disp12_max_diff, -1)  # -1: OpenCV's "no check"


@dataclass(frozen=True)
class QuasiDenseOptions:
    """Parameters of ``cv2.stereo.QuasiDenseStereo`` (None keeps OpenCV's default).

    Attributes
    ----------
    max_row_offset : int
        Largest |row difference| of a match kept (rectified pairs should have 0;
        the matcher's propagation allows +-1 and bad seeds give more).
    correlation_threshold : float, optional
        Minimum ZNCC of a match (OpenCV default 0.5).
    correlation_window : int, optional
        Half size of the ZNCC window (OpenCV default 5, an 11x11 window).
    lk_template_size, lk_pyramid_levels : int
        Window and pyramid depth of the Lucas-Kanade tracker that finds the
        seed matches. OpenCV's 3 pyramid levels cannot follow the 60-150 px
        disparities of endoscope images: on 16 textured 720x576 planes with
        disparities of 60-118 px, 3 levels left frames with under 25% coverage
        and Bad3 above 10%, 4 levels failed on 3 of 5 frames checked, while 5
        levels gave 88-94% coverage and Bad3 < 0.1% on all 16, and ran about
        three times faster. A larger window (15) did not help and failed on a
        small 160x128 test pair, so the window stays at OpenCV's 3.
    """

    max_row_offset: int = 1
    correlation_threshold: float | None = None
    correlation_window: int | None = None
    lk_template_size: int = 3
    lk_pyramid_levels: int = 5

    def __post_init__(self):
        check.integer("max_row_offset", self.max_row_offset, 0)
        if self.correlation_threshold is not None:
            check.number("correlation_threshold", self.correlation_threshold, -1, 1)
        if self.correlation_window is not None:
            check.integer("correlation_window", self.correlation_window, 1)
        check.integer("lk_template_size", self.lk_template_size, 3)
        check.integer("lk_pyramid_levels", self.lk_pyramid_levels, 0)


def _check_pair(left_bgr, right_bgr, stereo: RectifiedStereo | None):
    left = np.asarray(left_bgr)
    right = np.asarray(right_bgr)
    for name, img in (("left image", left), ("right image", right)):
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise InputError(name, f"must be (H, W, 3) uint8 BGR, got {img.dtype} {img.shape}")
        if stereo is not None:
            stereo.check_image_size(img.shape, name)
    if left.shape != right.shape:
        raise InputError("right image", f"shape {right.shape} differs from the left image's {left.shape}")
    return left, right


def sgbm_disparity(left_bgr, right_bgr, stereo: RectifiedStereo, options: SGBMOptions | None = None) -> np.ndarray:
    """Left-to-right disparity by semi-global block matching.

    Parameters
    ----------
    left_bgr, right_bgr : (H, W, 3) uint8
        Rectified pair, BGR.
    stereo : RectifiedStereo
        Gives cx1 - cx2, where the search range starts.
    options : SGBMOptions, optional

    Returns
    -------
    (H, W) ndarray of float64
        Disparity in px (multiples of 1/16); NaN where SGBM gives none.
    """
    options = options or SGBMOptions()
    left, right = _check_pair(left_bgr, right_bgr, stereo)
    min_disparity = int(math.floor(stereo.doffs))
    # OpenCV needs the searched columns to leave more than half a block of image.
    width = left.shape[1]
    room = width + min(min_disparity, 0) - max(min_disparity, 0) - options.block_size // 2 - 1
    num_disparities = min(options.num_disparities, room // 16 * 16)
    if num_disparities < 16:
        raise InputError("left image", f"{width} px is too narrow for SGBM from disparity {min_disparity}")
    if num_disparities < options.num_disparities:
        log.debug("SGBM search range cut to %d px to fit a %d px wide image", num_disparities, width)
    p1 = 8 * 3 * options.block_size ** 2
    matcher = cv2.StereoSGBM.create(
        minDisparity=min_disparity, numDisparities=num_disparities, blockSize=options.block_size,
        P1=p1, P2=4 * p1, disp12MaxDiff=options.disp12_max_diff, uniquenessRatio=options.uniqueness_ratio,
        speckleWindowSize=options.speckle_window, speckleRange=options.speckle_range,
        mode=_SGBM_MODES[options.mode],
    )
    raw = matcher.compute(left, right)  # int16, disparity * 16
    disparity = raw.astype(np.float64) / 16.0
    disparity[raw < min_disparity * 16] = np.nan
    return disparity


def quasidense_disparity(left_bgr, right_bgr, options: QuasiDenseOptions | None = None) -> np.ndarray:
    """Left-to-right disparity by quasi-dense propagation (Stereo-UCL).

    Parameters
    ----------
    left_bgr, right_bgr : (H, W, 3) uint8
        Rectified pair, BGR (the matcher converts to grey).
    options : QuasiDenseOptions, optional

    Returns
    -------
    (H, W) ndarray of float64
        Integer disparities ``u_left - u_right``; NaN where no match.
    """
    options = options or QuasiDenseOptions()
    left, right = _check_pair(left_bgr, right_bgr, None)
    h, w = left.shape[:2]
    matcher = cv2.stereo.QuasiDenseStereo.create((w, h))
    params = matcher.Param
    if options.correlation_threshold is not None:
        params.correlationThreshold = float(options.correlation_threshold)
    if options.correlation_window is not None:
        params.corrWinSizeX = params.corrWinSizeY = int(options.correlation_window)
    params.lkTemplateSize = int(options.lk_template_size)
    params.lkPyrLvl = int(options.lk_pyramid_levels)
    matcher.Param = params
    matcher.process(left, right)
    matches = matcher.getDenseMatches()
    disparity = np.full((h, w), np.nan)
    if not matches:
        return disparity
    pts = np.array([(m.p0[0], m.p0[1], m.p1[0], m.p1[1]) for m in matches], dtype=np.int64)
    keep = np.abs(pts[:, 1] - pts[:, 3]) <= options.max_row_offset
    pts = pts[keep]
    disparity[pts[:, 1], pts[:, 0]] = (pts[:, 0] - pts[:, 2]).astype(np.float64)
    return disparity


METHODS = ("sgbm", "quasidense")


def compute_disparity(method: str, left_bgr, right_bgr, stereo: RectifiedStereo, options=None) -> np.ndarray:
    """Disparity of one pair by ``method`` ("sgbm" or "quasidense")."""
    if method == "sgbm":
        return sgbm_disparity(left_bgr, right_bgr, stereo, options)
    if method == "quasidense":
        _check_pair(left_bgr, right_bgr, stereo)
        return quasidense_disparity(left_bgr, right_bgr, options)
    raise InputError("method", f"must be one of {', '.join(METHODS)}, got {method!r}")


@dataclass(frozen=True)
class BaselineReport:
    """What :func:`write_baseline` wrote: estimate files and their coverage."""

    out_dir: Path
    method: str
    coverage: dict  # "Experiment/NNN" -> fraction of pixels with a disparity
    dropped: int  # disparities that did not fit the 16-bit range (written as 0)


def write_baseline(dataset_root, out_dir, method: str, options=None, force: bool = False,
                   flat: bool = False) -> BaselineReport:
    """Run a baseline on every frame and write its disparity PNGs.

    Parameters
    ----------
    dataset_root : str or Path
        A SERV-CT dataset.
    out_dir : str or Path
        Created with ``<Experiment>/<NNN>.png``: uint16 = round(d * 256),
        0 = no estimate (the layout ``servct-reg evaluate`` reads).
    method : {"sgbm", "quasidense"}
    options : SGBMOptions or QuasiDenseOptions, optional
    force : bool
        Replace an existing ``out_dir``.
    flat : bool
        Write ``<out>/<NNN>.png`` instead (frame ids are global), the single
        folder that servcttk's scripts read.

    Returns
    -------
    BaselineReport
    """
    if method not in METHODS:
        raise InputError("method", f"must be one of {', '.join(METHODS)}, got {method!r}")
    out_dir = Path(out_dir)
    index = index_dataset(dataset_root)
    coverage, dropped = {}, pngio.EncodeCounts()
    with atomic_dir(out_dir, force=force, inputs=(dataset_root,)) as tmp:
        for experiment, frames in index:
            for f in frames:
                stereo = f.read_stereo()
                left = pngio.read_bgr8(f.left)
                stereo.check_image_size(left.shape, f.left)
                right = pngio.read_bgr8(f.right)
                stereo.check_image_size(right.shape, f.right)
                disparity = compute_disparity(method, left, right, stereo, options)
                encoded, counts = pngio.encode_subpixel(disparity)
                dropped = dropped + counts
                pngio.write_uint16(tmp / f"{f.name}.png" if flat else tmp / experiment / f"{f.name}.png", encoded)
                coverage[f"{experiment}/{f.name}"] = float(np.count_nonzero(encoded) / encoded.size)
                log.info("%s %s/%s: %.1f%% of pixels have a disparity", method, experiment, f.name,
                         100 * coverage[f"{experiment}/{f.name}"])
    if dropped.total:
        log.warning("%s: %d disparities do not fit the 16-bit range (%s) and were written as 0",
                    out_dir, dropped.total, dropped.describe())
    return BaselineReport(out_dir=out_dir, method=method, coverage=coverage, dropped=dropped.total)

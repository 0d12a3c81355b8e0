"""Texture consistency of a candidate pose with the registered scan (paper 2.6).

The paper aligned the smooth, featureless kidney views by hand on the texture
of the structured-light scan ("a route to automated alignment"). Here the
registered scan's texture is rendered into the rectified left camera at the
candidate pose and into the right camera of the rectified rig
(:func:`~servct_reg.scan.texture.render_texture`), and each is compared with
the endoscope image of that eye.

The two images are lit differently: the endoscope's light sits at its tip, so
its images darken with distance and with the surface's slant away from the
camera, while the scanner lit the tissue from elsewhere. Both lightings vary
slowly over the surface compared with the albedo (vessels, colour patches), so
the comparison is local and normalised: windowed ZNCC (9x9 windows, as in
the photo-consistency score) of the grey images' gradient magnitudes
(``measure="gradient"``, the default) or of the grey images themselves
(``measure="grey"``). Both ignore a gain and offset per window; gradient
magnitudes also ignore a slowly varying additive term. docs/alignment.md
gives the measured comparison.
"""

from __future__ import annotations

import time
import weakref
from dataclasses import dataclass

import cv2
import numpy as np

from .. import optioncheck as check
from ..render import SurfaceScene, pinhole_directions
from ..scan.mesh import ScanMesh
from ..scan.texture import render_texture, scan_scene
from .photo import PyramidLevel, window_moments, zncc_map

_GREY = np.array([0.299, 0.587, 0.114])  # RGB weights of cv2's BGR2GRAY, 0-1 -> 0-255 below


@dataclass(frozen=True)
class TextureOptions:
    """Options of the texture score.

    Attributes
    ----------
    measure : str
        "gradient" (windowed ZNCC of grey gradient magnitudes) or "grey"
        (windowed ZNCC of grey levels).
    window : int
        Side of the ZNCC window, pixels (odd).
    min_contrast : float
        Windows where either image's feature has a standard deviation below this
        (0-255 grey scale, or its Sobel magnitude) carry nothing and are left out.
    """

    measure: str = "gradient"
    window: int = 9
    min_contrast: float = 1.0

    def __post_init__(self):
        check.choice("measure", self.measure, ("gradient", "grey"))
        check.integer("window", self.window, 3)
        if self.window % 2 == 0:
            from ..errors import InputError

            raise InputError("window", f"must be an odd number >= 3, got {self.window}")
        check.number("min_contrast", self.min_contrast, 0)


@dataclass(frozen=True)
class TextureScore:
    """Texture consistency of one pose at one level.

    Attributes
    ----------
    cost : float
        1 - mean ZNCC over the usable pixels of both views (0 perfect); 2.0 when
        none is usable.
    zncc : float
        Mean ZNCC (-1 when no pixel is usable).
    coverage : float
        Share of the left view's pixels where the scan is seen.
    usable_fraction : float
        Share of the two views' pixels that entered the score.
    seconds : float
    """

    cost: float
    zncc: float
    coverage: float
    usable_fraction: float
    seconds: float = 0.0


def _grey(rgb) -> np.ndarray:
    """0-255 grey of an RGB [0, 1] render; NaN where no hit."""
    return (np.asarray(rgb, np.float64) @ _GREY * 255.0).astype(np.float32)


def _feature(grey, measure):
    """The compared feature of a grey image (NaN-free input)."""
    if measure == "grey":
        return grey
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)
    return np.sqrt(gx * gx + gy * gy)


@dataclass(frozen=True, eq=False)
class _Prepared:
    left: np.ndarray  # features of the endoscope images
    right: np.ndarray
    left_ok: np.ndarray
    right_ok: np.ndarray
    right_directions: np.ndarray


class TextureTarget:
    """The registered scan in CT coordinates, ready for the texture score.

    Build one per frame (the scan's pose in CT is per frame): the ray-casting
    scene of the scan is built once, and the endoscope images' features once per
    pyramid level (cached on the level object).

    Parameters
    ----------
    scan_in_ct : ScanMesh
        The scan moved into the frame's CT by its ``ct_from_scan``.
    scene : SurfaceScene, optional
        Its scene, if already built (:func:`~servct_reg.scan.texture.scan_scene`).
    options : TextureOptions
    """

    def __init__(self, scan_in_ct: ScanMesh, scene: SurfaceScene | None = None,
                 options: TextureOptions = TextureOptions()):
        check.instance("scan_in_ct", scan_in_ct, ScanMesh)
        check.instance("options", options, TextureOptions)
        self.scan = scan_in_ct
        self.scene = scene if scene is not None else scan_scene(scan_in_ct)
        self.options = options
        self._levels = weakref.WeakKeyDictionary()

    # The per-level features are a cache: a target sent to another process starts without them.
    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "_levels"}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._levels = weakref.WeakKeyDictionary()

    def _prepare(self, level: PyramidLevel) -> _Prepared:
        prep = self._levels.get(level)
        if prep is None:
            m = self.options.measure
            rig = level.stereo
            prep = _Prepared(_feature(level.left, m), _feature(level.right, m), level.left_ok, level.right_ok,
                             pinhole_directions(rig.K2, rig.image_size))
            self._levels[level] = prep
        return prep

    def render(self, cam_from_ct, level: PyramidLevel):
        """The scan's texture as grey images (0-255, NaN where no hit) in the left
        and right rectified cameras of ``level`` at a left pose."""
        rig = level.stereo
        prep = self._prepare(level)
        left = render_texture(self.scan, self.scene, cam_from_ct, rig.K1, rig.image_size, level.directions)
        right = render_texture(self.scan, self.scene, rig.right_from_left @ np.asarray(cam_from_ct, float),
                               rig.K2, rig.image_size, prep.right_directions)
        return _grey(left), _grey(right)

    def score(self, cam_from_ct, level: PyramidLevel) -> TextureScore:
        """Texture consistency of a rectified-left pose at one pyramid level.

        Parameters
        ----------
        cam_from_ct : (4, 4) array_like
        level : PyramidLevel
            From :func:`~servct_reg.align.photo.build_pyramid`.

        Returns
        -------
        TextureScore
        """
        t0 = time.perf_counter()
        prep = self._prepare(level)
        o = self.options
        rendered = self.render(cam_from_ct, level)
        total, n_good, n_pix = 0.0, 0, 0
        coverage = 0.0
        for k, (grey, image, ok) in enumerate(zip(rendered, (prep.left, prep.right), (prep.left_ok, prep.right_ok))):
            hit = np.isfinite(grey)
            if k == 0:
                coverage = float(hit.mean())
            n_pix += hit.size
            if o.measure == "gradient":  # the Sobel kernel must lie on the scan
                hit = cv2.erode(hit.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0) > 0
            feat = _feature(np.where(np.isfinite(grey), grey, 0.0).astype(np.float32), o.measure)
            weight = (hit & ok).astype(np.float32)
            rho, wsum, sa, sb = zncc_map(image, feat, weight, o.window)
            good = (weight > 0) & (wsum >= 0.5 * o.window**2) & (sa >= o.min_contrast) & (sb >= o.min_contrast)
            good &= np.isfinite(rho)
            total += float(rho[good].sum())
            n_good += int(np.count_nonzero(good))
        seconds = time.perf_counter() - t0
        if n_good == 0:
            return TextureScore(2.0, -1.0, coverage, 0.0, seconds)
        zncc = total / n_good
        return TextureScore(1.0 - zncc, zncc, coverage, n_good / n_pix, seconds)

    def support(self, cam_from_ct, level: PyramidLevel):
        """How much the scan's texture can hold the left view at a pose.

        Pass the half-resolution level (1) to measure as
        :func:`~servct_reg.align.photo.texture_fraction` does on the view.

        Returns
        -------
        coverage : float
            Share of the view's pixels where the scan is seen.
        textured_fraction : float
            Share of those where the texture score can use the rendered scan:
            its compared feature (``options.measure``) varies by at least
            ``options.min_contrast`` (standard deviation) over the score's
            window, the test :meth:`score` applies. Faint vessels on a smooth
            organ pass it while failing the grey-level test of
            :func:`~servct_reg.align.photo.texture_fraction` (a standard
            deviation of 4 grey levels), and they are what holds the pose
            (docs/alignment.md).
        """
        rig = level.stereo  # the left view only, and none of the score's image features
        o = self.options
        grey = _grey(render_texture(self.scan, self.scene, cam_from_ct, rig.K1, rig.image_size, level.directions))
        hit = np.isfinite(grey)
        if not hit.any():
            return 0.0, 0.0
        inner = hit
        if o.measure == "gradient":  # as in score: the Sobel kernel must lie on the scan
            inner = cv2.erode(hit.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0) > 0
        feat = _feature(np.where(hit, grey, 0.0).astype(np.float32), o.measure)
        mean, var = window_moments(feat, o.window, inner.astype(np.float32))
        textured = inner & (np.sqrt(np.nan_to_num(var)) >= o.min_contrast)
        return float(hit.mean()), float(textured.sum() / hit.sum())


def use_texture(mode: str, has_scan: bool, texture_fraction: float | None = None,
                scan_coverage: float | None = None, scan_textured_fraction: float | None = None,
                min_texture_fraction: float = 0.25, min_coverage: float = 0.25,
                min_scan_textured: float = 0.1) -> bool:
    """Whether the alignment of a frame uses the scan's texture (``build --texture``).

    Parameters
    ----------
    mode : str
        "on", "off" or "auto".
    has_scan : bool
        A registered scan is available for the frame.
    texture_fraction : float, optional
        The endoscope view's own texture fraction
        (:func:`~servct_reg.align.photo.texture_fraction`).
    scan_coverage, scan_textured_fraction : float, optional
        From :meth:`TextureTarget.support` at the initial pose.

    Returns
    -------
    bool
        "on": whenever a scan is given; "off": never; "auto": when a scan is
        given, covers at least ``min_coverage`` of the view with at least
        ``min_scan_textured`` of it textured, and the view's own texture is
        below ``min_texture_fraction`` (the low-texture confidence threshold),
        i.e. where photo-consistency alone is low-confidence. docs/alignment.md
        has the measurements behind it.
    """
    check.choice("texture", mode, ("auto", "on", "off"))
    if mode == "off" or not has_scan:
        return False
    if mode == "on":
        return True
    if scan_coverage is None or scan_textured_fraction is None:
        return False
    if scan_coverage < min_coverage or scan_textured_fraction < min_scan_textured:
        return False
    return texture_fraction is None or texture_fraction < min_texture_fraction

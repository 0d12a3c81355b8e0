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
from ..errors import InputError
from ..scan.texture import scan_scene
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


def _weighted(rgb) -> np.ndarray:
    """The grey of RGB values (0-255), channel by channel (no BLAS on a busy machine)."""
    return rgb[..., 0] * _GREY[0] + rgb[..., 1] * _GREY[1] + rgb[..., 2] * _GREY[2]


class _GreyLookup:
    """The scan's colour at ray hits as one grey channel (0-255), what every texture
    measure compares: the grey of a bilinear blend is the blend of the greys, so the
    atlas (or the vertex colours) is turned grey once and each lookup gathers one
    float32 channel instead of three bytes per corner
    (:meth:`~servct_reg.scan.mesh.ScanMesh.colour_at` then ``_grey``, to float32 rounding)."""

    def __init__(self, scan: ScanMesh):
        if scan.triangle_uvs is not None:
            self.atlas = _weighted(np.asarray(scan.texture, np.float64)).astype(np.float32)
            h, w = self.atlas.shape
            uv = scan.triangle_uvs
            # Per triangle, the atlas column and row (pixel centres at integers) of its first
            # corner and their changes along the two barycentric coordinates: one gather a hit.
            col = uv[:, :, 0] * w - 0.5
            row = (1.0 - uv[:, :, 1]) * h - 0.5
            self.corners = np.stack([col[:, 0], col[:, 1] - col[:, 0], col[:, 2] - col[:, 0],
                                     row[:, 0], row[:, 1] - row[:, 0], row[:, 2] - row[:, 0]], axis=1)
            self.vertex_grey = None
        else:
            self.atlas = None
            self.vertex_grey = _weighted(np.asarray(scan.vertex_colors, np.float64))[scan.triangles]  # (M, 3)

    def __call__(self, triangle_ids, barycentric) -> np.ndarray:
        ids = np.asarray(triangle_ids)
        hit = ids >= 0
        b = np.asarray(barycentric, np.float64)
        b1, b2 = b[..., 0], b[..., 1]
        # Every pixel is looked up (the misses at triangle 0) and the misses set to NaN
        # after: cheaper than selecting the hits first.
        t = np.where(hit, ids, 0)
        if self.atlas is None:
            g = np.take(self.vertex_grey, t, axis=0)
            out = ((1.0 - b1 - b2) * g[..., 0] + b1 * g[..., 1] + b2 * g[..., 2]).astype(np.float32)
        else:
            c = np.take(self.corners, t, axis=0)
            h, w = self.atlas.shape
            col = np.clip(c[..., 0] + b1 * c[..., 1] + b2 * c[..., 2], 0.0, w - 1.0)
            row = np.clip(c[..., 3] + b1 * c[..., 4] + b2 * c[..., 5], 0.0, h - 1.0)
            r0 = np.minimum(row.astype(np.int64), max(h - 2, 0))  # floor: both are >= 0
            c0 = np.minimum(col.astype(np.int64), max(w - 2, 0))
            r1, c1 = np.minimum(r0 + 1, h - 1) - r0, np.minimum(c0 + 1, w - 1) - c0  # 1, or 0 on a 1-pixel side
            fr, fc = row - r0, col - c0  # float64: the blend rounds once, to float32 below
            flat = self.atlas.ravel()
            i = r0 * w + c0
            top = flat[i] * (1 - fc) + flat[i + c1] * fc
            bottom = flat[i + r1 * w] * (1 - fc) + flat[i + r1 * w + c1] * fc
            out = (top * (1 - fr) + bottom * fr).astype(np.float32)
        out[~hit] = np.nan
        return out


@dataclass(frozen=True, eq=False)
class _Prepared:
    left: np.ndarray  # features of the endoscope images
    right: np.ndarray
    left_ok: np.ndarray
    right_ok: np.ndarray
    right_directions: np.ndarray


class EyeResidual:
    """The texture residual of one eye at one pose (:meth:`TextureTarget.residuals`).

    Attributes
    ----------
    residual : (H, W) ndarray
        Endoscope feature minus rendered feature, each normalised over its window.
    usable : (H, W) ndarray of bool
        The pixels the score uses.
    grey : (H, W) ndarray
        The rendered scan's grey (0-255, NaN where no hit), as :meth:`TextureTarget.render`.
    """

    def __init__(self, residual, usable, grey, rendered, view, eye_from_left, K, rig):
        self.residual, self.usable, self.grey = residual, usable, grey
        self._rendered, self._view, self._eye_from_left, self._K, self._rig = rendered, view, eye_from_left, K, rig

    def jacobian(self, twists) -> np.ndarray:
        """The residual's derivative per pose parameter.

        The rendered texture moves with the surface, so the render at a moved pose
        is the current one displaced by the image motion ``m`` of the seen surface
        points (:func:`~servct_reg.align.motion.image_motion`), and
        ``dr/dp = grad(rendered) . m``. Pixels next to the scan's edge or a depth
        jump of it are left out (NaN: there the render does not move as one piece).

        Parameters
        ----------
        twists : (4, 3, 4) ndarray
            The left camera's motion per parameter
            (:func:`~servct_reg.align.motion.pose_twists`).

        Returns
        -------
        (H, W, 4) ndarray
        """
        from .motion import image_motion, jump_mask

        good, rig, view = self.usable, self._rig, self._view
        b0 = np.where(good, self._rendered, 0.0).astype(np.float32)
        gx = cv2.Sobel(b0, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
        gy = cv2.Sobel(b0, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)
        flow = image_motion(view.depth, view.directions, self._K, _conjugate(twists, self._eye_from_left))
        jac = gx[..., None] * flow[..., 0] + gy[..., None] * flow[..., 1]
        # The Sobel kernel must lie on usable pixels, away from the scan's own depth jumps.
        inner = cv2.erode(good.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0) > 0
        with np.errstate(invalid="ignore", divide="ignore"):
            inverse_depth = rig.f * rig.baseline / view.depth
        near_jump = cv2.dilate(jump_mask(inverse_depth, 1.0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        inner &= ~near_jump
        return np.where(inner[..., None], jac, np.nan)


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
        self._grey = None

    # The per-level features and the grey atlas are caches: a target sent to another process starts without them.
    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k not in ("_levels", "_grey")}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._levels = weakref.WeakKeyDictionary()
        self._grey = None

    def _grey_view(self, cam_from_ct, K, image_size, directions):
        """The scan's grey (0-255, NaN where no hit) seen from one camera, and the view."""
        if self._grey is None:
            if self.scene.n_triangles != self.scan.n_triangles:
                raise InputError(self.scan.source, f"the scene has {self.scene.n_triangles} triangles, the scan "
                                                   f"{self.scan.n_triangles}: build it from the scan")
            self._grey = _GreyLookup(self.scan)
        # Embree's float32 hit is ample for a colour lookup (as render_texture does).
        view = self.scene.render_view(cam_from_ct, K, image_size, directions=directions, exact=False)
        return self._grey(view.triangle_ids, view.barycentric), view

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
        left, _ = self._grey_view(cam_from_ct, rig.K1, rig.image_size, level.directions)
        right, _ = self._grey_view(rig.right_from_left @ np.asarray(cam_from_ct, float), rig.K2, rig.image_size,
                                   prep.right_directions)
        return left, right

    def score(self, cam_from_ct, level: PyramidLevel, rendered=None) -> TextureScore:
        """Texture consistency of a rectified-left pose at one pyramid level.

        Parameters
        ----------
        cam_from_ct : (4, 4) array_like
        level : PyramidLevel
            From :func:`~servct_reg.align.photo.build_pyramid`.
        rendered : (left, right) of (H, W) ndarray, optional
            :meth:`render` at this pose and level, if already made (the ``grey`` of
            :meth:`residuals` at the pose): not rendered again.

        Returns
        -------
        TextureScore
        """
        t0 = time.perf_counter()
        prep = self._prepare(level)
        o = self.options
        if rendered is None:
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

    def residuals(self, cam_from_ct, level: PyramidLevel) -> list:
        """The texture term as least squares, for a Gauss-Newton finish (one entry per eye).

        The residual of a pixel is the difference of the endoscope's and the
        rendered scan's compared features (``options.measure``), each normalised
        by its mean and standard deviation over the score's window, on the pixels
        :meth:`score` uses: for normalised signals the mean squared difference is
        ``2 (1 - ZNCC)``, so this is the score's cost to second order about the
        match. Its derivative (:meth:`EyeResidual.jacobian`, computed only when
        asked: a line search needs the residual alone) follows from the render.

        Parameters
        ----------
        cam_from_ct : (4, 4) array_like
            The rectified-left pose.
        level : PyramidLevel

        Returns
        -------
        list of EyeResidual
            The left eye's, then the right eye's.
        """
        prep = self._prepare(level)
        o = self.options
        rig = level.stereo
        cam = np.asarray(cam_from_ct, float)
        out = []
        for cam_eye, K, dirs, image, ok in ((cam, rig.K1, level.directions, prep.left, prep.left_ok),
                                             (rig.right_from_left @ cam, rig.K2, prep.right_directions, prep.right,
                                              prep.right_ok)):
            grey, view = self._grey_view(cam_eye, K, rig.image_size, dirs)
            hit = np.isfinite(grey)
            if o.measure == "gradient":  # the Sobel kernel must lie on the scan
                hit = cv2.erode(hit.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0) > 0
            feat = _feature(np.where(np.isfinite(grey), grey, 0.0).astype(np.float32), o.measure)
            weight = (hit & ok).astype(np.float32)
            wsum = cv2.boxFilter(weight, cv2.CV_32F, (o.window, o.window), normalize=False,
                                 borderType=cv2.BORDER_CONSTANT)
            m_a, v_a = window_moments(image, o.window, weight, wsum)
            m_b, v_b = window_moments(feat, o.window, weight, wsum)
            s_a, s_b = np.sqrt(v_a), np.sqrt(v_b)
            good = (weight > 0) & (wsum >= 0.5 * o.window**2) & (s_a >= o.min_contrast) & (s_b >= o.min_contrast)
            with np.errstate(invalid="ignore", divide="ignore"):
                a_n = (image - m_a) / np.maximum(s_a, o.min_contrast)
                b_n = (feat - m_b) / np.maximum(s_b, o.min_contrast)
            r = a_n - b_n
            good &= np.isfinite(r)
            out.append(EyeResidual(r, good, grey, b_n, view, cam_eye @ np.linalg.inv(cam), K, rig))
        return out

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
        grey, _ = self._grey_view(cam_from_ct, rig.K1, rig.image_size, level.directions)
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


def _conjugate(twists, eye_from_left) -> np.ndarray:
    """The left camera's motions per parameter, seen in another camera of the rig."""
    m = np.asarray(eye_from_left, float)
    back = np.linalg.inv(m)
    out = np.empty_like(twists)
    for k, a in enumerate(twists):
        full = np.vstack([a, [0.0, 0.0, 0.0, 0.0]])
        out[k] = (m @ full @ back)[:3]
    return out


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

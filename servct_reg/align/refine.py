"""Gauss-Newton refinement of a constrained pose on the stereo pair (direct alignment).

Nelder-Mead on the windowed ZNCC finds the basin but crawls along its flat
valleys; near the minimum the photo-consistency is a smooth least-squares
problem, and Gauss-Newton converges in a few iterations. The residual of a
pixel is the difference of the two images after local normalisation (each
image minus its windowed mean, divided by its windowed standard deviation, so
that gain and offset differences between the eyes cancel, as in ZNCC):

    r(p) = L_n(u, v) - R_n(u - d(u, v; theta), v)

and its derivative with respect to the pose parameters theta is
``dR_n/dx * dd/dtheta``, with ``dd/dtheta`` from renders of the CT surface at
slightly moved poses (one per parameter). Pixels are left out as in the score
(no reference, hidden from the right camera, specular, textureless), and those
next to a depth edge, where the disparity derivative is that of a moving
silhouette rather than of the surface. A Huber weight keeps pixels the model
does not explain (a translucent membrane, a highlight's halo) from pulling.
Levenberg-Marquardt damping keeps each accepted step downhill.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from .. import optioncheck as check
from ..pose import ConstrainedPose
from ..render import SurfaceScene
from .photo import PhotoOptions, PyramidLevel, visible_in_right, window_moments


@dataclass(frozen=True)
class RefineOptions:
    """Options of :func:`refine_pose`.

    Attributes
    ----------
    iterations : int
        Gauss-Newton iterations at most.
    huber : float
        Residual (in normalised units, where a perfect match of noisy images
        gives about 0.3) beyond which a pixel's weight falls as 1/|r|.
    derivative_px : float
        Image motion of the finite-difference steps, full-resolution pixels.
    tolerance_px : float
        Stop when a step moves the view by less than this (full-resolution px).
    """

    iterations: int = 8
    huber: float = 0.5
    derivative_px: float = 0.3
    tolerance_px: float = 0.005

    def __post_init__(self):
        check.integer("iterations", self.iterations, 0)
        check.number("huber", self.huber, 0, strict=True)
        check.number("derivative_px", self.derivative_px, 0, strict=True)
        check.number("tolerance_px", self.tolerance_px, 0)


def _normalise(image, window, min_std):
    mean, var = window_moments(image, window)
    std = np.sqrt(var)
    return (image - mean) / np.maximum(std, min_std), std


@dataclass(frozen=True, eq=False)
class _Prepared:
    left: np.ndarray
    left_std: np.ndarray
    right: np.ndarray
    right_dx: np.ndarray
    right_ok: np.ndarray


def prepare(level: PyramidLevel, options: PhotoOptions) -> _Prepared:
    """Normalised images and the right image's horizontal derivative for one level."""
    left, left_std = _normalise(level.left, options.window, options.min_texture)
    right, _ = _normalise(level.right, options.window, options.min_texture)
    right_dx = cv2.Sobel(right, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
    return _Prepared(left, left_std, right, right_dx, level.right_ok.astype(np.float32))


class _Renderer:
    """Disparity maps of poses at one level, counting renders and their time."""

    def __init__(self, scene, pose, level):
        self.scene, self.pose, self.level = scene, pose, level
        self.n, self.seconds = 0, 0.0

    def __call__(self, params):
        t0 = time.perf_counter()
        rig = self.level.stereo
        view = self.scene.render_view(self.pose.cam_from_ct(params), rig.K1, rig.image_size,
                                      directions=self.level.directions, exact=False)
        self.n += 1
        self.seconds += time.perf_counter() - t0
        return rig.depth_to_disparity(view.depth)


def _sample(image, x_right):
    h, w = image.shape
    map_y = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w))
    return cv2.remap(image, np.nan_to_num(x_right, nan=-1e4).astype(np.float32), np.ascontiguousarray(map_y),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


@dataclass(frozen=True)
class Refinement:
    """Result of :func:`refine_pose`: parameters, final robust cost, iterations, renders
    (and the seconds spent rendering), whether it converged."""

    params: np.ndarray
    cost: float
    iterations: int
    renders: int
    render_seconds: float
    converged: bool


def refine_pose(scene: SurfaceScene, level: PyramidLevel, pose: ConstrainedPose, params, scales,
                photo: PhotoOptions = PhotoOptions(), options: RefineOptions = RefineOptions()) -> Refinement:
    """Levenberg-Marquardt on the normalised stereo residual (see the module docstring).

    Parameters
    ----------
    scene : SurfaceScene
    level : PyramidLevel
    pose : ConstrainedPose
    params : (4,) array_like
        Starting parameters (radians, mm), e.g. from Nelder-Mead.
    scales : (4,) array_like
        Full-resolution image motion per unit parameter
        (:func:`~servct_reg.align.optimise.pixel_scales`).
    photo : PhotoOptions
    options : RefineOptions

    Returns
    -------
    Refinement
    """
    prep = prepare(level, photo)
    render = _Renderer(scene, pose, level)
    lo, hi = pose.lower_upper()
    h, w = prep.left.shape
    u = np.arange(w, dtype=np.float64)[None, :]
    scales = np.asarray(scales, dtype=np.float64)
    steps = options.derivative_px / scales
    params = np.asarray(params, dtype=np.float64).copy()
    damping = 1e-3

    def residual(d):
        x_r = u - d
        r = prep.left - _sample(prep.right, x_r)
        ok = (visible_in_right(d) & level.left_ok & (_sample(prep.right_ok, x_r) > 0.99)
              & (prep.left_std >= photo.min_texture) & np.isfinite(r))
        return r, ok, x_r

    def cost_of(r, ok):
        a = np.abs(r[ok])
        return float(np.sum(np.where(a <= options.huber, 0.5 * a * a, options.huber * (a - 0.5 * options.huber))))

    d0 = render(params)
    r, ok, x_r = residual(d0)
    cost = cost_of(r, ok)
    converged = False
    it = 0
    for it in range(1, options.iterations + 1):  # noqa: B007 - the count is reported after the loop
        derivs = []
        for k in range(4):
            p = params.copy()
            p[k] += steps[k]
            derivs.append((render(p) - d0) / steps[k])
        D = np.stack(derivs, axis=-1)
        # Next to a depth edge the derivative is that of a moving silhouette.
        motion = np.abs(D * steps).max(axis=-1)  # disparity change of one step, level px
        smooth = np.isfinite(motion) & (motion < 4 * options.derivative_px)
        use = ok & smooth
        gx = _sample(prep.right_dx, x_r)
        J = (gx[use][:, None] * D[use]).astype(np.float64)
        res = r[use].astype(np.float64)
        a = np.abs(res)
        wgt = np.where(a <= options.huber, 1.0, options.huber / np.maximum(a, 1e-12))
        H = (J * wgt[:, None]).T @ J
        g = (J * wgt[:, None]).T @ res
        improved = False
        for _ in range(6):
            delta = -np.linalg.solve(H + damping * np.diag(np.diag(H)), g)
            trial = np.clip(params + delta, lo, hi)
            d_t = render(trial)
            r_t, ok_t, x_t = residual(d_t)
            c_t = cost_of(r_t, ok_t & ok)  # same pixel set, so costs compare
            c_0 = cost_of(r, ok_t & ok)
            if c_t < c_0:
                params, d0, r, ok, x_r, cost = trial, d_t, r_t, ok_t, x_t, cost_of(r_t, ok_t)
                damping = max(damping / 3, 1e-6)
                improved = True
                break
            damping *= 10
        if not improved:
            converged = True
            break
        if np.max(np.abs(delta * scales)) < options.tolerance_px:
            converged = True
            break
    return Refinement(params, cost, it, render.n, render.seconds, converged)

"""Constrained alignment by photo-consistency: coarse to fine, multi-start.

Paper sections 2.6-2.7: a person rotates the CT surface about the left camera
(and shifts it slightly along the shaft) until it matches the stereo view, and
repeats the alignment several times. Here each alignment is a bounded
Nelder-Mead search of the four constrained parameters, scaled to pixels of
image motion, over an image pyramid; several starts perturbed from the
initial pose play the part of the repeated manual alignments.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from .. import optioncheck as check
from ..errors import InputError
from ..pose import ConstrainedPose
from ..render import SurfaceScene
from .photo import PhotoOptions, PhotoScore, build_pyramid, photo_score
from .refine import RefineOptions, refine_pose

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AlignOptions:
    """Options of one alignment and of the multi-start set.

    Attributes
    ----------
    levels : tuple of int
        Pyramid levels of the Nelder-Mead search, coarse to fine (0 = full
        resolution).
    steps : tuple of float
        Initial simplex step per level, in full-resolution pixels of image motion
        (see :func:`pixel_scales`).
    max_evals : tuple of int
        Cost evaluations allowed per level.
    refine_levels : tuple of int
        Levels of the Gauss-Newton refinement that follows
        (:func:`~servct_reg.align.refine.refine_pose`).
    refine : RefineOptions
    n_starts : int
        Number of alignments in the multi-start set (the first starts at the
        initial pose itself).
    start_spread_deg, start_spread_mm : float
        Standard deviation of the perturbation of the other starts.
    seed : int
        Seed of the start perturbations.
    photo : PhotoOptions
    texture_weight : float
        Weight of the scan-texture cost against the photo-consistency cost when a
        :class:`~servct_reg.align.texture.TextureTarget` is given: the search
        minimises ``photo.cost + texture_weight * texture.cost`` (both are
        1 - mean ZNCC). Measured on an analytic featureless scene and a textured
        one (docs/alignment.md).
    texture_finish_step : float
        With texture, the finish at ``refine_levels`` is Nelder-Mead on the
        combined cost (instead of Gauss-Newton on the stereo residual, which
        would slide back along the valley the texture closes); its initial
        simplex step in full-resolution pixels at the first refine level,
        halved at each next one.
    texture_finish_evals : int
        Cost evaluations of that finish per level.
    texture_max_level : int
        The texture cost enters the Nelder-Mead levels up to this one; the
        coarser levels search on photo-consistency alone. Away from its optimum
        the texture cost is a plateau with shallow local minima (thin vessels
        decorrelate within a few pixels) that trap the simplex, while the
        photo-consistency brings every start into the texture's basin
        (docs/alignment.md).
    """

    levels: tuple = (3, 2, 1)
    steps: tuple = (24.0, 8.0, 3.0)
    max_evals: tuple = (160, 120, 90)
    # Gauss-Newton then finishes at half and full resolution: the full-resolution
    # level decides the result (coarser levels are pulled by the CT surface's
    # smoothing more than it is), and Nelder-Mead would crawl there.
    refine_levels: tuple = (1, 0)
    refine: RefineOptions = field(default_factory=RefineOptions)
    n_starts: int = 6
    start_spread_deg: float = 2.0
    start_spread_mm: float = 1.5
    seed: int = 0
    photo: PhotoOptions = field(default_factory=PhotoOptions)
    texture_weight: float = 1.0
    texture_finish_step: float = 1.0
    texture_finish_evals: int = 60
    texture_max_level: int = 2

    def __post_init__(self):
        if not (len(self.levels) == len(self.steps) == len(self.max_evals)) or not (self.levels or self.refine_levels):
            raise InputError("levels", "levels, steps and max_evals must have the same length, not all empty")
        for level in self.levels:
            check.integer("levels", level, 0)
        for level in self.refine_levels:
            check.integer("refine_levels", level, 0)
        for step in self.steps:
            check.number("steps", step, 0, strict=True)
        for evals in self.max_evals:
            check.integer("max_evals", evals, 1)
        check.integer("n_starts", self.n_starts, 1)
        check.number("start_spread_deg", self.start_spread_deg, 0)
        check.number("start_spread_mm", self.start_spread_mm, 0)
        check.integer("seed", self.seed, 0)  # NumPy refuses negative seeds, but only when the starts are drawn
        check.instance("refine", self.refine, RefineOptions)
        check.instance("photo", self.photo, PhotoOptions)
        check.number("texture_weight", self.texture_weight, 0)
        check.number("texture_finish_step", self.texture_finish_step, 0, strict=True)
        check.integer("texture_finish_evals", self.texture_finish_evals, 1)
        check.integer("texture_max_level", self.texture_max_level, 0)


@dataclass(frozen=True, eq=False)
class Alignment:
    """One alignment and its quality figures.

    Attributes
    ----------
    cam_from_ct : (4, 4) ndarray
        The aligned rectified-left pose.
    params : (4,) ndarray
        (rx, ry, rz) in radians and the shift s in mm, relative to the initial pose.
    start_params : (4,) ndarray
        Where this alignment started (same units).
    cost : float
        Photo-consistency cost at the finest level (1 - mean ZNCC).
    zncc : float
        Mean ZNCC at the finest level.
    usable_fraction : float
        Share of the finest level's pixels that entered the score.
    level_costs : dict of int -> float
        Final cost at each pyramid level.
    n_evals : int
        Cost evaluations used.
    seconds : float
        Wall time, and ``render_seconds`` of it spent rendering.
    texture_cost, texture_zncc : float or None
        Scan-texture cost and ZNCC at the finest level (None without texture).
    objective : float or None
        What the search minimised at the finest level, ``cost + texture_weight *
        texture_cost`` (None without texture, where it is ``cost``).
    """

    cam_from_ct: np.ndarray
    params: np.ndarray
    start_params: np.ndarray
    cost: float
    zncc: float
    usable_fraction: float
    level_costs: dict
    n_evals: int
    seconds: float
    render_seconds: float
    texture_cost: float | None = None
    texture_zncc: float | None = None
    objective: float | None = None


def pixel_scales(scene: SurfaceScene, pose: ConstrainedPose, stereo) -> np.ndarray:
    """Image motion (full-resolution pixels) caused by a unit change of each
    parameter (per radian of rx, ry, rz; per mm of shift), at the initial pose.

    The search runs in these units so that one step moves the view by about the
    same number of pixels whichever parameter it changes: a degree of tilt moves
    the image by f*pi/180 (about 17 px), a degree of roll only by the mean
    distance from the principal point times pi/180 (about 4 px), a millimetre of
    shift rescales the image by r/Z and changes the disparity by f*b/Z^2.
    """
    view = scene.render_view(pose.cam_from_ct(np.zeros(4)), stereo.K1, stereo.image_size)
    z = float(np.median(view.depth[view.hit])) if view.hit.any() else 100.0
    h, w = view.depth.shape
    v, u = np.mgrid[0:h, 0:w]
    r = float(np.mean(np.hypot(u - stereo.cx1, v - stereo.cy)))
    shift = max(r / z, stereo.f * stereo.baseline / z**2)
    return np.array([stereo.f, stereo.f, r, shift])


def _to_x(params, scales):
    return np.asarray(params, dtype=np.float64) * scales


def _to_params(x, scales):
    return np.asarray(x, dtype=np.float64) / scales


class _Counted:
    """Wraps the score to count evaluations and the time spent rendering."""

    def __init__(self, scene, pose, level, options, scales):
        self.scene, self.pose, self.level, self.options, self.scales = scene, pose, level, options, scales
        self.n = 0
        self.render_seconds = 0.0

    def __call__(self, x) -> PhotoScore:
        self.n += 1
        score = photo_score(self.scene, self.pose.cam_from_ct(_to_params(x, self.scales)), self.level, self.options)
        self.render_seconds += score.render_seconds
        return score


class _Combined(_Counted):
    """Photo-consistency plus the weighted scan-texture cost."""

    def __init__(self, scene, pose, level, options, scales, texture, weight):
        super().__init__(scene, pose, level, options, scales)
        self.texture, self.weight = texture, weight

    def cost(self, x) -> float:
        photo = self(x)
        tex = self.texture.score(self.pose.cam_from_ct(_to_params(x, self.scales)), self.level)
        self.render_seconds += tex.seconds  # nearly all of it is the two texture renders
        return photo.cost + self.weight * tex.cost


def _nelder_mead(fn, x, step, max_evals, bounds):
    simplex = np.vstack([x, x + step * np.eye(4)])
    return minimize(fn, x, method="Nelder-Mead", bounds=bounds,
                    options=dict(initial_simplex=simplex, maxfev=max_evals, xatol=step / 100, fatol=1e-9))


def align_once(scene: SurfaceScene, pyramid: dict, pose: ConstrainedPose, start_params,
               options: AlignOptions = AlignOptions(), texture=None) -> Alignment:
    """One constrained alignment from ``start_params`` (paper 2.6, automated).

    Parameters
    ----------
    scene : SurfaceScene
        The CT surface.
    pyramid : dict of int -> PyramidLevel
        From :func:`~servct_reg.align.photo.build_pyramid` with ``options.levels``
        and ``options.refine_levels``.
    pose : ConstrainedPose
        The initial pose, shaft direction and bounds.
    start_params : (4,) array_like
        Starting parameters (radians, mm).
    options : AlignOptions
    texture : TextureTarget, optional
        The registered scan of the frame: its texture cost is added with
        ``options.texture_weight`` at every Nelder-Mead level, and the finish
        at ``options.refine_levels`` is Nelder-Mead on the combined cost.
        None (the default) aligns on photo-consistency alone.

    Returns
    -------
    Alignment
    """
    if texture is not None:
        return _align_with_texture(scene, pyramid, pose, start_params, options, texture)
    t0 = time.perf_counter()
    scales, bounds, x = _search_space(scene, pyramid, pose, start_params)
    level_costs, n_evals, render_s = {}, 0, 0.0
    for level, step, max_evals in zip(options.levels, options.steps, options.max_evals):
        fn = _Counted(scene, pose, pyramid[level], options.photo, scales)
        simplex = np.vstack([x, x + step * np.eye(4)])
        res = minimize(lambda z, fn=fn: fn(z).cost, x, method="Nelder-Mead", bounds=bounds,
                       options=dict(initial_simplex=simplex, maxfev=max_evals, xatol=step / 100, fatol=1e-9))
        x = res.x
        level_costs[level] = float(res.fun)  # the cost at res.x, already evaluated
        n_evals += fn.n
        render_s += fn.render_seconds
        log.debug("level %d: cost %.4f after %d evaluations, params %s", level, res.fun, fn.n, np.round(x, 3))
    params = _to_params(x, scales)
    for level in options.refine_levels:
        t_ref = time.perf_counter()
        refined = refine_pose(scene, pyramid[level], pose, params, scales, options.photo, options.refine)
        params = refined.params
        n_evals += refined.renders
        render_s += refined.render_seconds
        log.debug("refinement at level %d: %d iterations, %d renders, %.1f s", level, refined.iterations,
                  refined.renders, time.perf_counter() - t_ref)
    final = min(pyramid)
    score = photo_score(scene, pose.cam_from_ct(params), pyramid[final], options.photo)
    level_costs[final] = score.cost
    return Alignment(pose.cam_from_ct(params), params, np.asarray(start_params, float), score.cost, score.zncc,
                     score.usable_fraction, level_costs, n_evals, time.perf_counter() - t0, render_s)


def _search_space(scene, pyramid, pose: ConstrainedPose, start_params):
    """The optimiser's pixel-scaled parameters: their scales, bounds and the clipped start."""
    scales = pixel_scales(scene, pose, pyramid[min(pyramid)].stereo) * 2.0 ** min(pyramid)
    lo, hi = pose.lower_upper()
    bounds = list(zip(_to_x(lo, scales), _to_x(hi, scales)))
    return scales, bounds, np.clip(_to_x(start_params, scales), _to_x(lo, scales), _to_x(hi, scales))


def _align_with_texture(scene, pyramid, pose, start_params, options, texture) -> Alignment:
    """:func:`align_once` with the scan-texture term (see there)."""
    t0 = time.perf_counter()
    scales, bounds, x = _search_space(scene, pyramid, pose, start_params)
    level_costs, n_evals, render_s = {}, 0, 0.0
    finish = [(lv, options.texture_finish_step * 0.5**i, options.texture_finish_evals)
              for i, lv in enumerate(options.refine_levels)]
    for level, step, max_evals in list(zip(options.levels, options.steps, options.max_evals)) + finish:
        if level > options.texture_max_level:
            fn = _Counted(scene, pose, pyramid[level], options.photo, scales)
            res = _nelder_mead(lambda z, fn=fn: fn(z).cost, x, step, max_evals, bounds)
        else:
            fn = _Combined(scene, pose, pyramid[level], options.photo, scales, texture, options.texture_weight)
            res = _nelder_mead(fn.cost, x, step, max_evals, bounds)
        x = res.x
        level_costs[level] = float(res.fun)
        n_evals += fn.n
        render_s += fn.render_seconds
        log.debug("level %d (texture): cost %.4f after %d evaluations", level, res.fun, fn.n)
    params = _to_params(x, scales)
    final = min(pyramid)
    cam = pose.cam_from_ct(params)
    score = photo_score(scene, cam, pyramid[final], options.photo)
    tex = texture.score(cam, pyramid[final])
    objective = score.cost + options.texture_weight * tex.cost
    level_costs[final] = objective
    return Alignment(cam, params, np.asarray(start_params, float), score.cost, score.zncc, score.usable_fraction,
                     level_costs, n_evals, time.perf_counter() - t0, render_s, tex.cost, tex.zncc, objective)


def start_points(options: AlignOptions) -> np.ndarray:
    """The multi-start parameters: the initial pose, then seeded perturbations."""
    rng = np.random.default_rng(options.seed)
    starts = np.zeros((options.n_starts, 4))
    if options.n_starts > 1:
        starts[1:, :3] = np.deg2rad(rng.normal(0.0, options.start_spread_deg, (options.n_starts - 1, 3)))
        starts[1:, 3] = rng.normal(0.0, options.start_spread_mm, options.n_starts - 1)
    return starts


def align_multistart(scene: SurfaceScene, left_bgr, right_bgr, stereo, pose: ConstrainedPose,
                     options: AlignOptions = AlignOptions(), texture=None) -> list:
    """The multi-start set of alignments (the automatic repeated alignments, paper 2.7).

    ``texture`` (a :class:`~servct_reg.align.texture.TextureTarget`, optional)
    adds the registered scan's texture term to every alignment (:func:`align_once`).

    Returns
    -------
    list of Alignment
        One per start, in start order.
    """
    pyramid = build_pyramid(left_bgr, right_bgr, stereo, tuple(options.levels) + tuple(options.refine_levels),
                            options.photo)
    out = []
    for i, start in enumerate(start_points(options)):
        a = align_once(scene, pyramid, pose, start, options, texture=texture)
        log.info("alignment %d/%d: cost %.4f, ZNCC %.3f, rotation %s deg, shift %.2f mm (%.1f s)",
                 i + 1, options.n_starts, a.cost, a.zncc, np.round(np.rad2deg(a.params[:3]), 2), a.params[3], a.seconds)
        out.append(a)
    return out

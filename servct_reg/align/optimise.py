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
from collections import Counter
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from .. import optioncheck as check
from ..errors import InputError
from ..pose import ConstrainedPose
from ..render import SurfaceScene
from .motion import jump_mask
from .photo import PhotoOptions, PhotoScore, build_pyramid, photo_score, score_depth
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
    simplex_tolerance : float or None
        A level's Nelder-Mead search ends once its simplex spans at most this many
        of the level's pixels of image motion (on every parameter) and its costs
        differ by at most ``cost_tolerance``: the next level only needs to start
        within its own basin. None runs every level to ``max_evals`` (the
        tolerances then are a hundredth of the step and 1e-9).
    cost_tolerance : float
        See ``simplex_tolerance``.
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
    stop_agreeing : int
        0 (the default) runs every start. Otherwise the multi-start set ends once
        this many alignments (at least 2: the consensus needs two inliers) agree
        with the best one (:func:`agreeing`): their disparity within ``agree_px``
        RMS of the best one's (the consensus's spread measure) and their cost
        within ``agree_cost`` of its cost (the consensus's cost margin); further
        starts would add samples of the same minimum.
    agree_px : float
        Full-resolution pixels of RMS disparity difference (see ``stop_agreeing``).
    agree_cost : float
        See ``stop_agreeing`` (the default is ``ConsensusOptions.cost_margin``).
    photo : PhotoOptions
    texture_weight : float
        Weight of the scan-texture cost against the photo-consistency cost when a
        :class:`~servct_reg.align.texture.TextureTarget` is given: the search
        minimises ``photo.cost + texture_weight * texture.cost`` (both are
        1 - mean ZNCC). Measured on an analytic featureless scene and a textured
        one (docs/alignment.md).
    texture_finish : str
        With texture, the finish at ``refine_levels``: "gauss-newton" (the
        default: Levenberg-Marquardt on the stereo residual and the texture's
        least-squares residual together, :func:`~servct_reg.align.refine.refine_pose`;
        the stereo residual alone would slide back along the valley the texture
        closes) or "nelder-mead" on the combined cost (the earlier finish, about
        ten times the renders).
    texture_finish_step : float
        The "nelder-mead" finish's initial simplex step in full-resolution pixels
        at the first refine level, halved at each next one.
    texture_finish_evals : int
        Cost evaluations of that finish per level.
    texture_max_level : int
        The texture cost may enter the Nelder-Mead levels up to this one (see
        ``texture_capture_cost``); the coarser levels search on photo-consistency
        alone. Away from its optimum
        the texture cost is a plateau with shallow local minima (thin vessels
        decorrelate within a few pixels) that trap the simplex, while the
        photo-consistency brings every start into the texture's basin
        (docs/alignment.md).
    texture_capture_cost : float or None
        At each Nelder-Mead level with the texture term, photo-consistency alone
        searches first (it stops early; the texture cost keeps the combined
        simplex from closing, so that search runs to its budget). When the texture
        cost at its result is at most this, the pose is in the texture's basin and
        the level ends there (the Gauss-Newton finish then uses both terms);
        otherwise the combined search runs from the level's start, as it would
        without this test. Measured at 1/4 resolution (docs/alignment.md): 0.48-0.71
        where photo-consistency alone ended on the full preset's bare kidney (the
        finish then reached the texture's minimum from every start; the combined
        search from there trapped half of them), 0.88-0.95 on a featureless plane,
        where photo-consistency leaves the roll free. None: always the combined
        search.

    Notes
    -----
    :meth:`classic` gives the search as it was before the speed-up
    (docs/alignment.md, "Speed"): Nelder-Mead also at half resolution, every
    level run to its budget, finite-difference derivatives in the Gauss-Newton
    finish.
    """

    levels: tuple = (3, 2)
    steps: tuple = (24.0, 8.0)
    max_evals: tuple = (160, 120)
    simplex_tolerance: float | None = 0.25
    cost_tolerance: float = 1e-4
    # Gauss-Newton then finishes at half and full resolution: the full-resolution
    # level decides the result (coarser levels are pulled by the CT surface's
    # smoothing more than it is), and Nelder-Mead would crawl there.
    refine_levels: tuple = (1, 0)
    refine: RefineOptions = field(default_factory=RefineOptions)
    n_starts: int = 6
    start_spread_deg: float = 2.0
    start_spread_mm: float = 1.5
    seed: int = 0
    stop_agreeing: int = 0
    agree_px: float = 0.1
    agree_cost: float = 0.01
    photo: PhotoOptions = field(default_factory=PhotoOptions)
    texture_weight: float = 1.0
    texture_finish: str = "gauss-newton"
    texture_finish_step: float = 1.0
    texture_finish_evals: int = 60
    texture_max_level: int = 2
    texture_capture_cost: float | None = 0.8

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
        if self.simplex_tolerance is not None:
            check.number("simplex_tolerance", self.simplex_tolerance, 0, strict=True)
        check.number("cost_tolerance", self.cost_tolerance, 0)
        check.integer("n_starts", self.n_starts, 1)
        check.number("start_spread_deg", self.start_spread_deg, 0)
        check.number("start_spread_mm", self.start_spread_mm, 0)
        check.integer("seed", self.seed, 0)  # NumPy refuses negative seeds, but only when the starts are drawn
        check.integer("stop_agreeing", self.stop_agreeing, 0)
        if self.stop_agreeing == 1:
            raise InputError("stop_agreeing", "must be 0 (run every start) or at least 2 (the consensus needs two)")
        check.number("agree_px", self.agree_px, 0)
        check.number("agree_cost", self.agree_cost, 0)
        check.instance("refine", self.refine, RefineOptions)
        check.instance("photo", self.photo, PhotoOptions)
        check.number("texture_weight", self.texture_weight, 0)
        check.choice("texture_finish", self.texture_finish, ("gauss-newton", "nelder-mead"))
        check.number("texture_finish_step", self.texture_finish_step, 0, strict=True)
        check.integer("texture_finish_evals", self.texture_finish_evals, 1)
        check.integer("texture_max_level", self.texture_max_level, 0)
        if self.texture_capture_cost is not None:
            check.number("texture_capture_cost", self.texture_capture_cost, 0, strict=True)

    @classmethod
    def classic(cls, **changes) -> AlignOptions:
        """The search before the speed-up (kept to measure against, docs/alignment.md):
        Nelder-Mead at 1/8, 1/4 and 1/2 resolution with 160, 120 and 90 evaluations,
        each level run to its budget, and the Gauss-Newton finish's derivatives from
        four renders per iteration; with texture, Nelder-Mead also at 1/2, every texture
        level on the combined cost and the finish Nelder-Mead on it. ``changes`` replace fields as ``replace`` does."""
        base = dict(levels=(3, 2, 1), steps=(24.0, 8.0, 3.0), max_evals=(160, 120, 90), simplex_tolerance=None,
                    refine=RefineOptions(derivatives="renders", line_search=0, tolerance_px=0.005,
                                         normalise="images", cost_tolerance=0.0),
                    texture_finish="nelder-mead", texture_capture_cost=None)
        return cls(**{**base, **changes})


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
    rays : int
        Rays cast into the CT surface and the scan (what the time mostly goes to;
        unlike ``seconds`` it does not depend on the machine's load), and
        ``level_rays`` of them per pyramid level.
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
    rays: int = 0
    level_rays: dict = field(default_factory=dict)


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
    """Wraps the score to count evaluations, rays and the time spent rendering."""

    def __init__(self, scene, pose, level, options, scales):
        self.scene, self.pose, self.level, self.options, self.scales = scene, pose, level, options, scales
        self.n = 0
        self.rays = 0
        self.render_seconds = 0.0

    def __call__(self, x) -> PhotoScore:
        self.n += 1
        self.rays += self.level.left.size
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
        self.rays += 2 * self.level.left.size
        self.render_seconds += tex.seconds  # nearly all of it is the two texture renders
        return photo.cost + self.weight * tex.cost


def _nelder_mead(fn, x, step, max_evals, bounds, level, options: AlignOptions):
    """Bounded Nelder-Mead from a simplex of ``step`` (full-resolution px) about ``x``.

    With ``options.simplex_tolerance`` the search ends once the simplex spans that
    many of the level's pixels and its costs agree within ``cost_tolerance``;
    without, it runs to ``max_evals`` (tolerances of a hundredth of the step, 1e-9)."""
    simplex = np.vstack([x, x + step * np.eye(4)])
    if options.simplex_tolerance is None:
        xatol, fatol = step / 100, 1e-9
    else:
        xatol, fatol = options.simplex_tolerance * 2.0**level, options.cost_tolerance
    return minimize(fn, x, method="Nelder-Mead", bounds=bounds,
                    options=dict(initial_simplex=simplex, maxfev=max_evals, xatol=xatol, fatol=fatol))


def align_once(scene: SurfaceScene, pyramid: dict, pose: ConstrainedPose, start_params,
               options: AlignOptions = AlignOptions(), texture=None, scales=None) -> Alignment:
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
        ``options.texture_weight`` at the Nelder-Mead levels up to
        ``options.texture_max_level`` (unless ``texture_capture_cost`` finds the
        pose already in its basin) and in the finish at ``options.refine_levels``
        (``options.texture_finish``). None (the default) aligns on
        photo-consistency alone.
    scales : (4,) array_like, optional
        :func:`pixel_scales` of the pose (computed here when not given; a
        multi-start set computes it once).

    Returns
    -------
    Alignment
    """
    if scales is None:
        scales = pixel_scales(scene, pose, pyramid[min(pyramid)].stereo)
    if texture is not None:
        return _align_with_texture(scene, pyramid, pose, start_params, options, texture, scales)
    t0 = time.perf_counter()
    scales, bounds, x = _search_space(scales, pyramid, pose, start_params)
    level_costs, n_evals, rays, render_s = {}, 0, Counter(), 0.0
    for level, step, max_evals in zip(options.levels, options.steps, options.max_evals):
        fn = _Counted(scene, pose, pyramid[level], options.photo, scales)
        res = _nelder_mead(lambda z, fn=fn: fn(z).cost, x, step, max_evals, bounds, level, options)
        x = res.x
        level_costs[level] = float(res.fun)  # the cost at res.x, already evaluated
        n_evals += fn.n
        rays[level] += fn.rays
        render_s += fn.render_seconds
        log.debug("level %d: cost %.4f after %d evaluations, params %s", level, res.fun, fn.n, np.round(x, 3))
    params = _to_params(x, scales)
    final = min(pyramid)
    depth = None  # the finest level's render at params, once the finish made one
    for level in options.refine_levels:
        t_ref = time.perf_counter()
        refined = refine_pose(scene, pyramid[level], pose, params, scales, options.photo, options.refine)
        params = refined.params
        n_evals += refined.renders
        rays[level] += refined.rays
        render_s += refined.render_seconds
        depth = refined.depth if level == final else None
        log.debug("refinement at level %d: %d iterations, %d renders, %.1f s", level, refined.iterations,
                  refined.renders, time.perf_counter() - t_ref)
    if depth is None:
        score = photo_score(scene, pose.cam_from_ct(params), pyramid[final], options.photo)
        rays[final] += pyramid[final].left.size
    else:  # the finish's last render is at these parameters: the same depth, to the bit
        score = score_depth(depth, pyramid[final], options.photo)
    level_costs[final] = score.cost
    return Alignment(pose.cam_from_ct(params), params, np.asarray(start_params, float), score.cost, score.zncc,
                     score.usable_fraction, level_costs, n_evals, time.perf_counter() - t0, render_s,
                     rays=sum(rays.values()), level_rays=dict(rays))


def _search_space(scales, pyramid, pose: ConstrainedPose, start_params):
    """The optimiser's pixel-scaled parameters: their scales, bounds and the clipped start."""
    scales = np.asarray(scales, dtype=np.float64) * 2.0 ** min(pyramid)
    lo, hi = pose.lower_upper()
    bounds = list(zip(_to_x(lo, scales), _to_x(hi, scales)))
    return scales, bounds, np.clip(_to_x(start_params, scales), _to_x(lo, scales), _to_x(hi, scales))


def _align_with_texture(scene, pyramid, pose, start_params, options, texture, scales) -> Alignment:
    """:func:`align_once` with the scan-texture term (see there)."""
    if options.texture_finish == "gauss-newton" and options.refine.derivatives != "analytic":
        raise InputError("texture_finish", "the Gauss-Newton finish with texture needs refine.derivatives "
                                           "= 'analytic'")
    t0 = time.perf_counter()
    scales, bounds, x = _search_space(scales, pyramid, pose, start_params)
    level_costs, n_evals, rays, render_s = {}, 0, Counter(), 0.0
    search = [(lv, step, evals, True) for lv, step, evals in zip(options.levels, options.steps, options.max_evals)]
    if options.texture_finish == "nelder-mead":  # the finish always searches the combined cost
        search += [(lv, options.texture_finish_step * 0.5**i, options.texture_finish_evals, False)
                   for i, lv in enumerate(options.refine_levels)]
    for level, step, max_evals, may_capture in search:
        photo_only = level > options.texture_max_level or (may_capture and options.texture_capture_cost is not None)
        if photo_only:
            fn = _Counted(scene, pose, pyramid[level], options.photo, scales)
            res = _nelder_mead(lambda z, fn=fn: fn(z).cost, x, step, max_evals, bounds, level, options)
            n_evals, rays[level], render_s = n_evals + fn.n, rays[level] + fn.rays, render_s + fn.render_seconds
            fun = float(res.fun)
            if level <= options.texture_max_level:  # has photo-consistency brought it into the texture's basin?
                tex = texture.score(pose.cam_from_ct(_to_params(res.x, scales)), pyramid[level])
                rays[level] += 2 * pyramid[level].left.size
                render_s += tex.seconds
                fun += options.texture_weight * tex.cost
                photo_only = tex.cost <= options.texture_capture_cost
                log.debug("level %d: photo-consistency alone %.4f after %d evaluations, texture cost there %.3f%s",
                          level, res.fun, fn.n, tex.cost, "" if photo_only else ": the combined search")
        if not photo_only:
            fn = _Combined(scene, pose, pyramid[level], options.photo, scales, texture, options.texture_weight)
            res = _nelder_mead(fn.cost, x, step, max_evals, bounds, level, options)
            n_evals, rays[level], render_s = n_evals + fn.n, rays[level] + fn.rays, render_s + fn.render_seconds
            fun = float(res.fun)
        x = res.x
        level_costs[level] = fun
        log.debug("level %d (texture): cost %.4f", level, fun)
    params = _to_params(x, scales)
    final = min(pyramid)
    depth = rendered = None
    if options.texture_finish == "gauss-newton":
        for level in options.refine_levels:
            refined = refine_pose(scene, pyramid[level], pose, params, scales, options.photo, options.refine,
                                  texture=texture, texture_weight=options.texture_weight)
            params = refined.params
            n_evals += refined.renders
            rays[level] += refined.rays
            render_s += refined.render_seconds
            depth = refined.depth if level == final else None
            rendered = [t.grey for t in refined.texture_terms] if level == final else None
            log.debug("refinement at level %d (texture): %d iterations, %d renders", level, refined.iterations,
                      refined.renders)
    cam = pose.cam_from_ct(params)
    if depth is None:
        score = photo_score(scene, cam, pyramid[final], options.photo)
        rays[final] += pyramid[final].left.size
    else:
        score = score_depth(depth, pyramid[final], options.photo)
    if rendered is None:
        rays[final] += 2 * pyramid[final].left.size
    tex = texture.score(cam, pyramid[final], rendered)  # the finish's last texture renders are at cam
    objective = score.cost + options.texture_weight * tex.cost
    level_costs[final] = objective
    return Alignment(cam, params, np.asarray(start_params, float), score.cost, score.zncc, score.usable_fraction,
                     level_costs, n_evals, time.perf_counter() - t0, render_s, tex.cost, tex.zncc, objective,
                     sum(rays.values()), dict(rays))


def start_points(options: AlignOptions) -> np.ndarray:
    """The multi-start parameters: the initial pose, then seeded perturbations."""
    rng = np.random.default_rng(options.seed)
    starts = np.zeros((options.n_starts, 4))
    if options.n_starts > 1:
        starts[1:, :3] = np.deg2rad(rng.normal(0.0, options.start_spread_deg, (options.n_starts - 1, 3)))
        starts[1:, 3] = rng.normal(0.0, options.start_spread_mm, options.n_starts - 1)
    return starts


def agreeing(alignments, disparities, options: AlignOptions, scale: float = 1.0) -> np.ndarray:
    """Which alignments agree with the best one (lowest objective, the best one included).

    Parameters
    ----------
    alignments : sequence of Alignment
    disparities : sequence of (H, W) ndarray
        Each alignment's rendered disparity (any level; NaN where none).
    options : AlignOptions
        ``agree_px`` (RMS disparity difference, full-resolution px) and ``agree_cost``.
    scale : float
        Full-resolution pixels per pixel of ``disparities`` (2**level).

    Returns
    -------
    (n,) ndarray of bool
        The RMS disparity difference from the best one, over the pixels both see
        away from its depth jumps, at most ``agree_px``, and the objective within
        ``agree_cost`` of the best one's.
    """
    costs = np.array([a.cost if a.objective is None else a.objective for a in alignments])
    best = int(np.argmin(costs))
    ref = disparities[best]
    smooth = ~jump_mask(ref, 1.0)
    rms = np.empty(len(alignments))
    for i, d in enumerate(disparities):
        ok = smooth & np.isfinite(d) & np.isfinite(ref)
        rms[i] = scale * np.sqrt(np.mean((d[ok] - ref[ok]) ** 2)) if ok.any() else np.inf
    return (rms <= options.agree_px) & (costs <= costs[best] + options.agree_cost)


def align_multistart(scene: SurfaceScene, left_bgr, right_bgr, stereo, pose: ConstrainedPose,
                     options: AlignOptions = AlignOptions(), texture=None, progress=None, workers: int = 1) -> list:
    """The multi-start set of alignments (the automatic repeated alignments, paper 2.7).

    Parameters
    ----------
    scene : SurfaceScene
    left_bgr, right_bgr : (H, W, 3) uint8
        The rectified pair.
    stereo : RectifiedStereo
    pose : ConstrainedPose
    options : AlignOptions
        ``n_starts`` starts (:func:`start_points`); with ``stop_agreeing`` the set
        ends early once that many agree (:func:`agreeing`).
    texture : TextureTarget, optional
        Adds the registered scan's texture term to every alignment (:func:`align_once`).
    progress : callable, optional
        ``progress(number, n_starts, alignment)`` after each start (``number``
        counts the starts ended, from 1), e.g. for the build to report starts as they end.
    workers : int
        Starts run at once on threads: their renders release the GIL and use
        every core, the scoring between them one core, so two starts side by side
        fill the gaps. Each start is computed as it would be alone, so the result
        does not depend on this. With ``stop_agreeing`` the starts run one by one.

    Returns
    -------
    list of Alignment
        One per start run, in start order.
    """
    check.integer("workers", workers, 1)
    pyramid = build_pyramid(left_bgr, right_bgr, stereo, tuple(options.levels) + tuple(options.refine_levels),
                            options.photo)
    # once: every start searches in the same units (at the finest level's rig, as align_once does)
    scales = pixel_scales(scene, pose, pyramid[min(pyramid)].stereo)
    starts = start_points(options)

    def run(i, start):
        a = align_once(scene, pyramid, pose, start, options, texture=texture, scales=scales)
        log.info("alignment %d/%d: cost %.4f, ZNCC %.3f, rotation %s deg, shift %.2f mm (%.1f s, %.1f M rays)",
                 i + 1, options.n_starts, a.cost if a.objective is None else a.objective, a.zncc,
                 np.round(np.rad2deg(a.params[:3]), 2), a.params[3], a.seconds, a.rays / 1e6)
        return a

    if workers > 1 and not options.stop_agreeing and len(starts) > 1:
        if texture is not None:  # the scan's scene is committed and its grey atlas made before threads share them
            texture.render(pose.cam_from_ct(np.zeros(4)), pyramid[max(pyramid)])
        with ThreadPoolExecutor(max_workers=min(workers, len(starts)), thread_name_prefix="alignment") as pool:
            futures = [pool.submit(run, i, start) for i, start in enumerate(starts)]
            try:
                for n, future in enumerate(as_completed(futures), start=1):
                    if progress is not None:
                        progress(n, options.n_starts, future.result())
            except BaseException:
                for f in futures:  # the starts not begun are dropped; the running ones end
                    f.cancel()
                raise
            return [f.result() for f in futures]
    # Agreement is judged on a coarse render (a quarter of the rays of half resolution, or coarser).
    judge = pyramid[max(lv for lv in pyramid if lv <= min(pyramid) + 2)]
    out, disparities = [], []
    for i, start in enumerate(starts):
        a = run(i, start)
        out.append(a)
        if progress is not None:
            progress(i + 1, options.n_starts, a)
        if not options.stop_agreeing or i + 1 == options.n_starts:
            continue
        rig = judge.stereo
        disparities.append(rig.depth_to_disparity(scene.render_view(a.cam_from_ct, rig.K1, rig.image_size,
                                                                    directions=judge.directions, exact=False).depth))
        if len(out) >= options.stop_agreeing:
            agree = agreeing(out, disparities, options, 2.0 ** (judge.level - min(pyramid)))
            if agree.sum() >= options.stop_agreeing:
                log.info("alignment: %d of %d starts agree (within %.2f px RMS disparity and %.3g of cost): "
                         "the other %d are not run", int(agree.sum()), len(out), options.agree_px, options.agree_cost,
                         options.n_starts - len(out))
                break
    return out

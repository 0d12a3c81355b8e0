"""Gauss-Newton refinement of a constrained pose on the stereo pair (direct alignment).

Nelder-Mead on the windowed ZNCC finds the basin but crawls along its flat
valleys; near the minimum the photo-consistency is a smooth least-squares
problem, and Gauss-Newton converges in a few iterations. The residual of a
pixel is the difference of the two images after local normalisation (minus
the windowed mean, divided by the windowed standard deviation, so that gain and
offset differences between the eyes cancel, as in ZNCC):

    r(p) = L_n(u, v) - W_n(u, v),  W(u, v) = R(u - d(u, v; theta), v)

By default (``normalise="windows"``) the right image is warped into the left
view first and both are normalised over each ZNCC window of the pixels the
score uses, so that the residual's mean square is about ``2 (1 - ZNCC)`` and its
minimum the score's. Its derivative with respect to the pose parameters theta
is ``dR/dx / s_W * dd/dtheta`` (the window's mean and deviation held).

``dd/dtheta`` is analytic by default: a pixel's ray meets the hit triangle's
plane, and moving the camera by a small rigid motion that moves the hit point X
(camera frame) by ``dX`` changes the depth along the fixed ray by
``n . dX / (n . r)`` (n the plane's normal, r the ray with z = 1), hence the
disparity by ``-(d - doffs) / Z`` times that (:mod:`.motion`): exactly the
derivative of the rendered (piecewise planar) surface, from the render the
residual needs anyway. The alternative (``derivatives="renders"``) renders the
surface at slightly moved poses, four renders per iteration.

Pixels are left out as in the score (no reference, hidden from the right camera,
specular, textureless), and those next to a depth edge, where the disparity
derivative is that of a moving silhouette rather than of the surface. A Huber
weight keeps pixels the model does not explain (a translucent membrane, a
highlight's halo) from pulling. Levenberg-Marquardt damping keeps each accepted
step downhill. The residual stays large at the optimum (the CT surface is not
the anatomy), where Gauss-Newton's steps fall short by several times along the
objective's valleys, and the sharp images' cost has small bumps that a step of
a pixel does not pass: a line search along each step's direction (``line_search``)
takes it up to 16 times as far while the cost keeps falling.

``RefineOptions(derivatives="renders", line_search=0, normalise="images",
tolerance_px=0.005, cost_tolerance=0)`` is the earlier method (images normalised once each,
finite differences, no line search), kept to measure against.
"""

from __future__ import annotations

import time
import weakref
from dataclasses import dataclass

import cv2
import numpy as np

from .. import optioncheck as check
from ..errors import InputError
from ..pose import ConstrainedPose
from ..render import SurfaceScene
from .motion import disparity_derivatives, jump_mask, pose_twists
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
        Stop when a step moves the view by less than this (full-resolution px;
        with a line search, no render is spent on a step below it).
    cost_tolerance : float
        Stop when an iteration lowers the cost by less than this share of it (the
        objective's flat floor, where steps of a tenth of a pixel wander about the
        minimum; 0: never, the earlier method).
    derivatives : str
        "analytic" (from the hit triangles' planes, no extra render) or
        "renders" (finite differences over ``derivative_px``, four renders per
        iteration: the earlier method, kept for comparison).
    normalise : str
        How the residual's images are normalised. "windows" (the default): the
        right image is warped into the left view first, then both are normalised
        by their mean and standard deviation over each ZNCC window of the usable
        pixels, exactly as :func:`~servct_reg.align.photo.photo_score` does, so
        the residual's mean square is about ``2 (1 - ZNCC)``, and the pixels are
        the score's. "images" (the earlier method): each image normalised once over
        all its pixels' windows, highlights and occluded pixels included; on the
        specular kidney that residual has minima the score does not (docs/alignment.md).
    line_search : int
        Steps along each Gauss-Newton direction up to ``2**line_search`` times the
        Gauss-Newton step, one render each: after an accepted step, twice as far
        while the cost keeps falling; the next iteration first tries the length
        that worked; and while the step is more than ten times ``tolerance_px``, a
        rejected step is tried longer before the damping rises. 0: none (the
        earlier method).
    """

    iterations: int = 8
    huber: float = 0.5
    derivative_px: float = 0.3
    tolerance_px: float = 0.05
    derivatives: str = "analytic"
    line_search: int = 4
    normalise: str = "windows"
    cost_tolerance: float = 1e-4

    def __post_init__(self):
        check.integer("iterations", self.iterations, 0)
        check.number("huber", self.huber, 0, strict=True)
        check.number("derivative_px", self.derivative_px, 0, strict=True)
        check.number("tolerance_px", self.tolerance_px, 0)
        check.choice("derivatives", self.derivatives, ("analytic", "renders"))
        check.integer("line_search", self.line_search, 0)
        check.choice("normalise", self.normalise, ("windows", "images"))
        check.number("cost_tolerance", self.cost_tolerance, 0)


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
    raw_right_dx: np.ndarray


def prepare(level: PyramidLevel, options: PhotoOptions) -> _Prepared:
    """Normalised images and the right image's horizontal derivatives for one level."""
    left, left_std = _normalise(level.left, options.window, options.min_texture)
    right, _ = _normalise(level.right, options.window, options.min_texture)
    right_dx = cv2.Sobel(right, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
    raw_right_dx = cv2.Sobel(level.right, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
    return _Prepared(left, left_std, right, right_dx, level.right_ok.astype(np.float32), raw_right_dx)


class _Renderer:
    """Left views of poses at one level, counting renders, rays and their time."""

    def __init__(self, scene, pose, level):
        self.scene, self.pose, self.level = scene, pose, level
        self.n, self.rays, self.seconds = 0, 0, 0.0

    def __call__(self, params):
        t0 = time.perf_counter()
        rig = self.level.stereo
        view = self.scene.render_view(self.pose.cam_from_ct(params), rig.K1, rig.image_size,
                                      directions=self.level.directions, exact=False)
        self.n += 1
        self.rays += view.depth.size
        self.seconds += time.perf_counter() - t0
        return view


def _sample(image, x_right):
    h, w = image.shape
    map_y = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w))
    return cv2.remap(image, np.nan_to_num(x_right, nan=-1e4).astype(np.float32), np.ascontiguousarray(map_y),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


@dataclass(frozen=True, eq=False)
class Refinement:
    """Result of :func:`refine_pose`: parameters, final robust cost, iterations, renders
    (the rays they cast and the seconds spent rendering), whether it converged, the
    left depth rendered at the final parameters (NaN where no hit) and, with texture,
    the texture residuals there (:meth:`~servct_reg.align.texture.TextureTarget.residuals`)."""

    params: np.ndarray
    cost: float
    iterations: int
    renders: int
    render_seconds: float
    converged: bool
    rays: int = 0
    depth: np.ndarray | None = None
    texture_terms: list | None = None


_PREPARED = weakref.WeakKeyDictionary()


def prepared(level: PyramidLevel, options: PhotoOptions) -> _Prepared:
    """:func:`prepare`, computed once per pyramid level and photo options (every start
    of a multi-start set refines on the same images)."""
    per_level = _PREPARED.setdefault(level, {})
    if options not in per_level:
        per_level[options] = prepare(level, options)
    return per_level[options]


def refine_pose(scene: SurfaceScene, level: PyramidLevel, pose: ConstrainedPose, params, scales,
                photo: PhotoOptions = PhotoOptions(), options: RefineOptions = RefineOptions(),
                texture=None, texture_weight: float = 1.0) -> Refinement:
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
    texture : TextureTarget, optional
        Adds the registered scan's texture term
        (:meth:`~servct_reg.align.texture.TextureTarget.residuals`, both eyes):
        the objective is the stereo term plus ``texture_weight`` times the
        texture term, each per usable pixel (both are about ``2 (1 - ZNCC)``
        per pixel), as the Nelder-Mead levels weigh the two scores. Needs
        ``options.derivatives == "analytic"``.
    texture_weight : float

    Returns
    -------
    Refinement
    """
    if texture is not None and options.derivatives != "analytic":
        raise InputError("derivatives", "the texture term's derivatives are analytic only")
    prep = prepared(level, photo)
    render = _Renderer(scene, pose, level)
    rig = level.stereo
    lo, hi = pose.lower_upper()
    h, w = prep.left.shape
    u = np.arange(w, dtype=np.float64)[None, :]
    scales = np.asarray(scales, dtype=np.float64)
    steps = options.derivative_px / scales
    params = np.asarray(params, dtype=np.float64).copy()
    damping = 1e-3

    def residual(d):
        """The residual, its pixels, where they sample the right image, and the scale
        of the right image's values in the residual (its derivative's factor)."""
        x_r = u - d
        if options.normalise == "images":
            r = prep.left - _sample(prep.right, x_r)
            ok = (visible_in_right(d) & level.left_ok & (_sample(prep.right_ok, x_r) > 0.99)
                  & (prep.left_std >= photo.min_texture) & np.isfinite(r))
            return r, ok, x_r, None
        warped = _sample(level.right, x_r)
        usable = visible_in_right(d) & level.left_ok & (_sample(prep.right_ok, x_r) > 0.99)
        weight = usable.astype(np.float32)
        wsum = cv2.boxFilter(weight, cv2.CV_32F, (photo.window,) * 2, normalize=False,
                             borderType=cv2.BORDER_CONSTANT)
        m_l, v_l = window_moments(level.left, photo.window, weight, wsum)
        m_w, v_w = window_moments(warped, photo.window, weight, wsum)
        s_l, s_w = np.sqrt(v_l), np.sqrt(v_w)
        with np.errstate(invalid="ignore", divide="ignore"):
            r = (level.left - m_l) / s_l - (warped - m_w) / s_w
        ok = (usable & (wsum >= 0.5 * photo.window**2) & (s_l >= photo.min_texture) & (s_w >= photo.min_texture)
              & np.isfinite(r))
        return r, ok, x_r, s_w

    def cost_of(r, ok):
        a = np.abs(r[ok])
        return float(np.sum(np.where(a <= options.huber, 0.5 * a * a, options.huber * (a - 0.5 * options.huber))))

    def huber_normal(J, res):
        a = np.abs(res)
        wgt = np.where(a <= options.huber, 1.0, options.huber / np.maximum(a, 1e-12))
        return (J * wgt[:, None]).T @ J, (J * wgt[:, None]).T @ res

    def texture_terms(p):
        t0 = time.perf_counter()
        terms = texture.residuals(pose.cam_from_ct(p), level)
        render.n += 2
        render.rays += 2 * h * w
        render.seconds += time.perf_counter() - t0
        return terms

    def evaluate(p):
        view = render(p)
        d = rig.depth_to_disparity(view.depth)
        r, ok, x_r, scale = residual(d)
        return {"params": p, "view": view, "d": d, "r": r, "ok": ok, "x_r": x_r, "scale": scale,
                "tex": texture_terms(p) if texture is not None else None}

    def full_cost(state):
        c = cost_of(state["r"], state["ok"])
        if state["tex"] is not None:
            c += tex_scale * sum(cost_of(t.residual, t.usable) for t in state["tex"])
        return c

    def attempt(p, base, pixels):
        """The state at ``p`` when its cost is below ``base``'s on ``pixels`` that both use, else None."""
        state = evaluate(np.clip(p, lo, hi))
        both = state["ok"] & base["ok"] & pixels
        c_t, c_0 = cost_of(state["r"], both), cost_of(base["r"], both)  # same pixel set, so costs compare
        if state["tex"] is not None:
            c_t += tex_scale * sum(cost_of(a.residual, a.usable & b.usable) for a, b in zip(state["tex"], base["tex"]))
            c_0 += tex_scale * sum(cost_of(b.residual, a.usable & b.usable) for a, b in zip(state["tex"], base["tex"]))
        if not c_t < c_0:
            return None
        state["cost"] = full_cost(state)
        state["gain"] = (c_0 - c_t) / max(c_0, 1e-12)
        return state

    tex_scale = None
    current = evaluate(params)
    if texture is not None:
        # Per usable pixel, as the scores are means: the stereo term's count is kept as it is.
        tex_scale = texture_weight * max(int(current["ok"].sum()), 1) / max(
            sum(int(t.usable.sum()) for t in current["tex"]), 1)
    current["cost"] = full_cost(current)
    view0, d0, r, ok, x_r, tex0 = (current[k] for k in ("view", "d", "r", "ok", "x_r", "tex"))
    converged = False
    boost = 1.0
    it = 0
    for it in range(1, options.iterations + 1):  # noqa: B007 - the count is reported after the loop
        if options.derivatives == "analytic":
            twists = pose_twists(pose, params)
            D = disparity_derivatives(view0, rig, twists)
            # A pixel next to a depth jump may see the other surface after a step: its
            # derivative is that of a moving silhouette, not the plane's.
            edge = jump_mask(d0, 4 * options.derivative_px)
        else:
            derivs = []
            for k in range(4):
                p = params.copy()
                p[k] += steps[k]
                derivs.append((rig.depth_to_disparity(render(p).depth) - d0) / steps[k])
            D = np.stack(derivs, axis=-1)
            edge = np.zeros(d0.shape, bool)  # the finite differences see the jumps themselves
        # Next to a depth edge the derivative is that of a moving silhouette.
        motion = np.abs(D * steps).max(axis=-1)  # disparity change of one step, level px
        smooth = np.isfinite(motion) & (motion < 4 * options.derivative_px) & ~edge
        use = ok & smooth
        # The costs of a step compare on the pixels both poses use; with "windows", only
        # on those the model describes (a silhouette's pixels, left out of the
        # derivative, would veto steps that every other pixel favours).
        pixels = use if options.normalise == "windows" else True
        if options.normalise == "images":
            gx = _sample(prep.right_dx, x_r)
        else:  # the warped image's derivative over its window's scale (the window's moments held)
            with np.errstate(invalid="ignore", divide="ignore"):
                gx = _sample(prep.raw_right_dx, x_r) / current["scale"]
        J = (gx[use][:, None] * D[use]).astype(np.float64)
        H, g = huber_normal(J, r[use].astype(np.float64))
        if tex0 is not None:  # derivatives at the iterates only, not at the line search's trials
            for term in tex0:
                jac = term.jacobian(twists)
                use_t = term.usable & np.isfinite(jac).all(axis=-1)
                H_t, g_t = huber_normal(jac[use_t].astype(np.float64), term.residual[use_t].astype(np.float64))
                H, g = H + tex_scale * H_t, g + tex_scale * g_t
        improved = small = False
        for _ in range(6):
            delta = -np.linalg.solve(H + damping * np.diag(np.diag(H)), g)
            if options.line_search and np.max(np.abs(delta * scales)) < options.tolerance_px:
                small = True  # a step below the tolerance would end the search anyway: no render for it
                break
            # The length that worked last time first, then the Gauss-Newton step; and while
            # far from converged, longer ones too: the sharp images' cost has small bumps
            # a step of a pixel or less does not pass, where the smooth model's direction
            # leads on downhill.
            factors = ([boost] if boost > 1 else []) + [1.0]
            if options.line_search and np.max(np.abs(delta * scales)) > 10 * options.tolerance_px:
                factors += [f for f in 2.0 ** np.arange(1, options.line_search + 1) if f != boost]
            state = factor = None
            for factor in factors:
                state = attempt(params + factor * delta, current, pixels)
                if state is not None:
                    break
            if state is not None:
                start, current, gain = params, state, state["gain"]
                # The stereo residual is large (the CT surface is not the anatomy), so
                # Gauss-Newton under-steps along the objective's valleys: go on along
                # the same direction while the cost keeps falling.
                while factor * 2 <= 2.0**options.line_search:
                    further = attempt(start + 2 * factor * delta, current, pixels)
                    if further is None:
                        break
                    current, factor, gain = further, 2 * factor, gain + further["gain"]
                boost = factor
                moved = current["params"] - start
                params = current["params"]
                damping = max(damping / 3, 1e-6)
                improved = True
                break
            boost = 1.0
            damping *= 10
        if not improved or small:
            converged = True
            break
        view0, d0, r, ok, x_r, tex0 = (current[k] for k in ("view", "d", "r", "ok", "x_r", "tex"))
        if np.max(np.abs(moved * scales)) < options.tolerance_px or gain < options.cost_tolerance:
            converged = True
            break
    cost = current["cost"]
    return Refinement(params, cost, it, render.n, render.seconds, converged, render.rays, view0.depth, tex0)

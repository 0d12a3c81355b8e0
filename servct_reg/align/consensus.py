"""From repeated alignments to one reference pose, with outliers, confidence and
per-pixel uncertainty (paper section 2.7).

The paper averaged six manual alignments per frame after removing those with
more than 20 % Bad3 against BOTH of two independent stereo networks. Here the
same rule applies to automatic (multi-start) or manual alignments, with any
independent disparity estimates (for example SGBM and the quasi-dense
"Stereo-UCL" matcher); alignments whose photo-consistency cost is far from the
best are outliers too. The inliers are averaged about a CT point near the
middle of the view (:func:`~servct_reg.pose.mean_pose`), and their spread gives
the per-pixel uncertainty and the frame's confidence.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .. import frames
from .. import optioncheck as check
from ..errors import InputError
from ..pose import mean_pose
from ..reference import near_depth_edges
from ..render import SurfaceScene
from ..stereo import RectifiedStereo


@dataclass(frozen=True)
class ConsensusOptions:
    """Outlier rules and confidence thresholds.

    Attributes
    ----------
    bad3_outlier_pct : float
        An alignment whose Bad3 (% of pixels with |d - d_est| > 3 px) exceeds
        this against EVERY independent estimate is an outlier (paper: 20 %).
    cost_margin : float
        An alignment whose cost exceeds the best by more than this is an
        outlier (cost = 1 - mean ZNCC; ignored for alignments without a cost).
    max_spread_px : float
        The frame is low-confidence when an inlier's RMS disparity difference
        from the mean pose exceeds this.
    min_texture_fraction : float
        With ``consensus(..., texture_decides=True)`` (the function's default;
        the build passes False and records it as a note) the frame is
        low-confidence when fewer of the pixels with a reference
        than this carry texture to align on (see
        :func:`~servct_reg.align.photo.texture_fraction`). On the phantom the
        view of bowel, membrane and fat has 0.31, the bare specular kidney 0.20
        (its alignment is biased by up to 1 px): 0.25 tells them apart.
    min_inliers : int
        The frame is low-confidence with fewer inliers than this.
    min_scan_coverage, min_scan_textured : float
        With the registered scan's texture in the alignment, the low-texture
        reason is lifted only when the scan covers at least this share of the
        view, and at least ``min_scan_textured`` of that is usable by the texture
        score (:meth:`~servct_reg.align.texture.TextureTarget.support`). On the
        phantom's full preset (seed 0, at the true poses) the bare kidney views
        have 0.37-0.58 coverage, 0.19-0.21 usable; the textured views 0.2-0.7; a
        scan of one flat colour 0 ...
    min_texture_zncc : float
        ... and every inlier's texture ZNCC (at full resolution) reaches this:
        the texture confirms the pose. On the bare kidney views 0.55-0.58 at the
        poses found, 0.1-0.2 a few tenths of a degree away; on the analytic
        textured plane 0.997 at the truth, 0.39 and below at the in-plane slides
        (0.4-20 degrees) that photo-consistency alone leaves.
    max_predicted_median_px, max_predicted_bad3_pct : float
        The build's frame is low-confidence when its per-pixel uncertainty
        predicts a median absolute disparity error or a Bad3 above these
        (:func:`frame_confidence`).

    Notes
    -----
    When the Bad3 rule would reject every alignment it is not applied (it cannot
    tell outliers then) and the frame is low-confidence: no independent estimate
    confirms any alignment.
    """

    bad3_outlier_pct: float = 20.0
    cost_margin: float = 0.01
    max_spread_px: float = 0.5
    min_texture_fraction: float = 0.25
    min_inliers: int = 2
    min_scan_coverage: float = 0.25
    min_scan_textured: float = 0.1
    min_texture_zncc: float = 0.4
    max_predicted_median_px: float = 0.2
    max_predicted_bad3_pct: float = 4.4

    def __post_init__(self):
        # Refused here, when the options are made, not frames later.
        check.number("bad3_outlier_pct", self.bad3_outlier_pct, 0, 100)
        check.number("cost_margin", self.cost_margin, 0)
        check.number("max_spread_px", self.max_spread_px, 0)
        check.number("min_texture_fraction", self.min_texture_fraction, 0, 1)
        check.integer("min_inliers", self.min_inliers, 1)
        check.number("min_scan_coverage", self.min_scan_coverage, 0, 1)
        check.number("min_scan_textured", self.min_scan_textured, 0, 1)
        check.number("min_texture_zncc", self.min_texture_zncc, -1, 1)
        check.number("max_predicted_median_px", self.max_predicted_median_px, 0)
        check.number("max_predicted_bad3_pct", self.max_predicted_bad3_pct, 0, 100)


@dataclass(frozen=True, eq=False)
class Consensus:
    """The averaged pose of one frame and what was measured on the way.

    Attributes
    ----------
    cam_from_ct : (4, 4) ndarray
        Mean of the inlier alignments (Markley rotation, C_ct translation).
    centre_ct : (3,) ndarray
        The centre of rotation C_ct used for the mean translation.
    inliers : (n,) ndarray of bool
    outlier_reasons : list of str
        Empty string for inliers.
    spread_px : (n,) ndarray
        RMS disparity difference of each alignment from the mean pose (px), on
        the pixels more than 3 px from a depth edge of the mean pose's render.
    bad3_pct : dict of str -> (n,) ndarray
        Bad3 of each alignment against each independent estimate.
    disparity_std, depth_std : (H, W) ndarray
        Per-pixel standard deviation across the inliers (px, mm); NaN where
        fewer than two inliers have a reference.
    confidence : str
        "high" or "low".
    low_confidence_reasons : list of str
    notes : list of str
        What was measured but did not decide anything (e.g. a rule not applied).
    predicted : dict or None
        The error the per-pixel uncertainty predicts (:func:`frame_confidence`),
        once known.
    """

    cam_from_ct: np.ndarray
    centre_ct: np.ndarray
    inliers: np.ndarray
    outlier_reasons: list
    spread_px: np.ndarray
    bad3_pct: dict
    disparity_std: np.ndarray
    depth_std: np.ndarray
    confidence: str
    low_confidence_reasons: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    predicted: dict | None = None

    def summary(self) -> dict:
        """Per-frame figures, JSON-ready."""
        ins = self.inliers
        return {
            "n_alignments": int(len(ins)),
            "n_inliers": int(ins.sum()),
            "outlier_reasons": [r for r in self.outlier_reasons if r],
            "inlier_spread_px_max": float(np.max(self.spread_px[ins])) if ins.any() else None,
            "inlier_spread_px_rms": float(np.sqrt(np.mean(self.spread_px[ins] ** 2))) if ins.any() else None,
            "disparity_std_px_median": _nanmedian(self.disparity_std),
            "depth_std_mm_median": _nanmedian(self.depth_std),
            "bad3_pct": {k: [float(x) for x in v] for k, v in self.bad3_pct.items()},
            "confidence": self.confidence,
            "low_confidence_reasons": list(self.low_confidence_reasons),
            "notes": list(self.notes),
            "predicted_error": self.predicted,
            "centre_ct": [float(x) for x in self.centre_ct],
        }


def _nanmedian(a):
    a = a[np.isfinite(a)]
    return float(np.median(a)) if a.size else None


def choose_centre(scene: SurfaceScene, cam_from_ct, stereo: RectifiedStereo) -> np.ndarray:
    """A CT surface point near the image centre at about the view's average depth
    (paper 2.7's C_ct), chosen from a render of the given pose.

    Among the pixels of the central half of the image with a reference, the one
    minimising ``|Z - median Z| / median Z + distance to the centre / diagonal``.
    """
    view = scene.render_view(cam_from_ct, stereo.K1, stereo.image_size)
    h, w = view.depth.shape
    v, u = np.mgrid[0:h, 0:w]
    central = (np.abs(u - (w - 1) / 2) <= w / 4) & (np.abs(v - (h - 1) / 2) <= h / 4) & view.hit
    if not central.any():
        central = view.hit
    if not central.any():
        raise InputError("alignment", "the CT surface is not in view: cannot choose a centre of rotation")
    z = view.depth[central]
    zm = np.median(z)
    score = np.abs(z - zm) / zm + np.hypot(u[central] - (w - 1) / 2, v[central] - (h - 1) / 2) / np.hypot(w, h)
    k = np.argmin(score)
    p_cam = view.points()[central][k]
    return frames.apply(frames.invert(cam_from_ct), p_cam)


def disparity_map(scene: SurfaceScene, cam_from_ct, stereo: RectifiedStereo):
    """Left depth and disparity of a pose (NaN where no reference)."""
    depth = scene.render_view(cam_from_ct, stereo.K1, stereo.image_size).depth
    return depth, stereo.depth_to_disparity(depth)


def bad3_pct(disparity, estimate) -> float:
    """% of pixels with a reference and an estimate (> 0) whose error exceeds 3 px."""
    est = np.asarray(estimate, dtype=np.float64)
    ok = np.isfinite(disparity) & np.isfinite(est) & (est > 0)
    if not ok.any():
        return float("nan")
    return float(100.0 * np.mean(np.abs(disparity[ok] - est[ok]) > 3.0))


def _rms_diff(a, b, mask) -> float:
    ok = np.isfinite(a) & np.isfinite(b) & mask
    return float(np.sqrt(np.mean((a[ok] - b[ok]) ** 2))) if ok.any() else float("inf")


def _pixel_std(maps) -> np.ndarray:
    """Sample standard deviation per pixel over the maps that have a value there;
    NaN where fewer than two do."""
    stack = np.stack(maps)
    ok = np.isfinite(stack)
    count = ok.sum(0)
    values = np.where(ok, stack, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = values.sum(0) / count
        var = (np.where(ok, stack - mean, 0.0) ** 2).sum(0) / (count - 1)
    return np.where(count >= 2, np.sqrt(var), np.nan)


def consensus(scene: SurfaceScene, stereo: RectifiedStereo, poses, costs=None, texture_fraction=None,
              estimates=None, centre_ct=None, options: ConsensusOptions = ConsensusOptions(),
              texture_zncc=None, scan_support=None, texture_decides: bool = True) -> Consensus:
    """Reject outliers, average the rest, and measure their spread (paper 2.7).

    Parameters
    ----------
    scene : SurfaceScene
    stereo : RectifiedStereo
    poses : sequence of (4, 4) array_like
        The alignments (rectified-left ``cam_from_ct``).
    costs : sequence of float, optional
        Cost of each alignment (automatic alignments): the photo-consistency
        cost, or with the scan's texture the combined objective
        (``Alignment.objective``).
    texture_fraction : float, optional
        Share of the view's pixels with texture to align on (texture check).
    estimates : dict of str -> (H, W) array, optional
        Independent disparity estimates (0 or NaN = none), e.g. SGBM and quasi-dense.
    centre_ct : (3,) array_like, optional
        Override the automatic centre of rotation.
    options : ConsensusOptions
    texture_zncc : sequence of float, optional
        Scan-texture ZNCC of each alignment (``Alignment.texture_zncc``), when
        the scan's texture took part in the alignment.
    scan_support : (float, float), optional
        The scan's coverage of the view and its textured share
        (:meth:`~servct_reg.align.texture.TextureTarget.support`).
    texture_decides : bool
        Whether too little view texture makes the frame low-confidence (the
        phantom-tuned rule of ``min_texture_fraction``). The build passes False
        and lets the predicted error decide (:func:`frame_confidence`); the
        texture figure is then a note.

    Returns
    -------
    Consensus

    Notes
    -----
    With the scan's texture the low-texture reason is lifted when the texture
    holds the view and confirms the pose: the scan covers the view with
    contrast (``scan_support`` above ``min_scan_coverage`` and
    ``min_scan_textured``) and every inlier's texture ZNCC reaches
    ``min_texture_zncc``. The spread and the per-pixel uncertainty are those of
    the inlier alignments, texture-driven ones included.
    """
    poses = [frames.validate_rigid(p, "alignment") for p in poses]
    n = len(poses)
    if n == 0:
        raise InputError("alignments", "no alignment to average")
    estimates = estimates or {}
    maps = [disparity_map(scene, p, stereo) for p in poses]
    reasons = [""] * n

    low, notes = [], []
    bad3 = {name: np.array([bad3_pct(d, est) for _, d in maps]) for name, est in estimates.items()}
    if bad3:
        table = np.vstack(list(bad3.values()))
        failing = np.all(table > options.bad3_outlier_pct, axis=0)
        if failing.all():
            # The estimates disagree with every alignment alike, so the rule cannot
            # tell outliers and is not applied. Usually the matchers fail on the view,
            # but nothing independent confirms the alignment either: the frame is
            # low-confidence, for a person to check its overlays.
            low.append(f"no alignment is confirmed by an independent estimate (every one has Bad3 above "
                       f"{options.bad3_outlier_pct:g} % against every estimate)")
            notes.append("the Bad3 outlier rule was not applied: it would reject every alignment")
        else:
            for i in np.flatnonzero(failing):
                reasons[i] = f"Bad3 above {options.bad3_outlier_pct:g} % against every estimate"
    if costs is not None:
        costs = np.asarray(costs, dtype=np.float64)
        best = np.nanmin(costs)
        for i in np.flatnonzero(costs > best + options.cost_margin):
            reasons[i] = reasons[i] or (f"cost {costs[i]:.4f} exceeds the best {best:.4f} "
                                        f"by more than {options.cost_margin:g}")
    inliers = np.array([r == "" for r in reasons])
    if not inliers.any():
        # Nothing passes: keep the best-cost (or the first) alignment rather than none,
        # and say so through the confidence.
        keep = int(np.nanargmin(costs)) if costs is not None else 0
        inliers[keep] = True
        reasons[keep] = ""

    inlier_poses = [p for p, ok in zip(poses, inliers) if ok]
    if centre_ct is None:
        centre_ct = choose_centre(scene, inlier_poses[0], stereo)
    centre_ct = np.asarray(centre_ct, dtype=np.float64)
    mean = mean_pose(inlier_poses, centre_ct)
    mean_depth, mean_disp = disparity_map(scene, mean, stereo)
    # Away from depth edges, where a sub-pixel move of a silhouette swaps surfaces.
    smooth = ~near_depth_edges(mean_depth)
    spread = np.array([_rms_diff(d, mean_disp, smooth) for _, d in maps])

    disparity_std = _pixel_std([d for (_, d), ok in zip(maps, inliers) if ok])
    depth_std = _pixel_std([z for (z, _), ok in zip(maps, inliers) if ok])

    if inliers.sum() < options.min_inliers:
        low.append(f"only {int(inliers.sum())} inlier alignment(s)")
    if inliers.any() and spread[inliers].max() > options.max_spread_px:
        low.append(f"inlier alignments disagree by up to {spread[inliers].max():.2f} px RMS disparity")
    lifted = False
    if texture_fraction is not None and texture_fraction < options.min_texture_fraction and texture_zncc is not None:
        lifted, why = _texture_holds(np.asarray(texture_zncc, dtype=np.float64)[inliers], scan_support, options)
        notes.append(why)
    if texture_fraction is not None and texture_fraction < options.min_texture_fraction and not lifted:
        (low if texture_decides else notes).append(
            f"only {100 * texture_fraction:.0f} % of the view has texture to align on "
            f"(below {100 * options.min_texture_fraction:.0f} %)")
    return Consensus(mean, centre_ct, inliers, reasons, spread, bad3, disparity_std, depth_std,
                     "low" if low else "high", low, notes)


def _texture_holds(inlier_zncc, scan_support, options: ConsensusOptions):
    """Whether the scan's texture lifts the low-texture reason, and why (a note)."""
    if scan_support is None:
        return False, "the scan's texture was used, but its coverage of the view is unknown"
    coverage, textured = (float(x) for x in scan_support)
    if coverage < options.min_scan_coverage or textured < options.min_scan_textured:
        return False, (f"the scan's texture covers {100 * coverage:.0f} % of the view, {100 * textured:.0f} % "
                       f"of it with contrast: too little to hold the alignment")
    worst = float(np.nanmin(inlier_zncc)) if np.isfinite(inlier_zncc).any() else -1.0
    if worst < options.min_texture_zncc:
        return False, (f"the scan's texture does not confirm the pose (texture ZNCC {worst:.3f} "
                       f"below {options.min_texture_zncc:g})")
    return True, (f"low view texture, but the scan's texture holds the alignment (coverage {100 * coverage:.0f} %, "
                  f"texture ZNCC at least {worst:.3f})")


def predicted_error(disparity_std, valid) -> dict:
    """What a per-pixel standard deviation map predicts of a frame's error over its
    valid pixels, reading each pixel's error as Gaussian: the median absolute error
    (0.674 sigma at the median pixel) and Bad3 (the mean probability of |error| > 3 px).
    """
    sigma = np.asarray(disparity_std, dtype=np.float64)[np.asarray(valid, bool) & np.isfinite(disparity_std)]
    if sigma.size == 0:
        return {"median_abs_px": float("nan"), "bad3_pct": float("nan")}
    from scipy.special import ndtr

    p_bad3 = 2.0 * ndtr(-3.0 / np.maximum(sigma, 1e-12))
    return {"median_abs_px": float(0.6745 * np.median(sigma)), "bad3_pct": float(100.0 * np.mean(p_bad3))}


def frame_confidence(cons: Consensus, disparity_std, valid, options: ConsensusOptions = ConsensusOptions()):
    """The frame's confidence from what predicts its error (paper 2.7, extended).

    Low when the consensus found a reason (too few inliers, inliers that disagree,
    no alignment an independent estimate confirms), or when the reference's per-pixel
    uncertainty (the alignments' spread, the pose's standard deviations from the
    objective's curvature, the CT surface, the outlines;
    :func:`~servct_reg.uncertainty.reference_uncertainty`) predicts a median absolute
    error above ``max_predicted_median_px`` or a Bad3 above
    ``max_predicted_bad3_pct`` on the valid pixels.

    Parameters
    ----------
    cons : Consensus
    disparity_std : (H, W) array_like
        The reference's DisparityStd.
    valid : (H, W) array_like of bool
        The pixels the reference marks valid.
    options : ConsensusOptions

    Returns
    -------
    Consensus
        ``cons`` with the confidence, its reasons and the predicted figures
        (``predicted``) replaced.
    """
    predicted = predicted_error(disparity_std, valid)
    low = list(cons.low_confidence_reasons)
    if not predicted["median_abs_px"] <= options.max_predicted_median_px:
        low.append(f"the uncertainty predicts a median error of {predicted['median_abs_px']:.2f} px "
                   f"(above {options.max_predicted_median_px:g})")
    if not predicted["bad3_pct"] <= options.max_predicted_bad3_pct:
        low.append(f"the uncertainty predicts {predicted['bad3_pct']:.2f} % of pixels off by more than 3 px "
                   f"(above {options.max_predicted_bad3_pct:g} %)")
    return replace(cons, confidence="low" if low else "high", low_confidence_reasons=low, predicted=predicted)

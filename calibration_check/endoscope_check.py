"""The endoscope's stereo reconstruction of the chessboard against the CT (paper 2.5, Fig. 5c).

The endoscope pair of the calibration object is rectified with the case's own
calibration, the chessboard corners found in both images are triangulated through
``Q`` (paper eq. 1) into the rectified left camera, and compared with the same corners
mapped into the CT through the bead registration, under the pose ``servct_reg`` starts
its alignment from: orientation from the marks, the two pinholes symmetric about the
endoscope axis on the tip face measured in the CT (the "tip" camera-centre rule of
:class:`servct_reg.pose.ConstrainedPose`). The constrained fit then moves only what the
alignment may move (three rotations, the pinholes kept symmetric about the measured
tip centre, and the shift along the shaft) to minimise the 3D error. The paper found a small scale error of the
reconstruction under the marked pose that moving the cameras back into the endoscope
corrected; the fitted shift is that depth, the effective pinhole offset, which
:func:`write_pinhole_offset` writes for ``case.toml`` to name (``servct_reg.pinhole``).

Scale error: the stereo corners ``p`` against the CT corners seen from the pose ``q``
(both in the camera frame) by a similarity about the camera centre, ``p ~ k R q`` (no
translation): a camera placed ``s`` mm in front of its true pinhole sees the board
nearer, ``k ~ Z / (Z - s)`` at depth ``Z``, and ``k - 1`` is the scale error the paper
saw; the fit brings it to ~0. A free similarity (with translation) between the two
point sets measures the reconstruction's own scale (the calibration's), which no pose
can change (``reconstruction_scale_error``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.optimize import least_squares

from servct_reg import frames
from servct_reg.calibration.corners import grid_symmetries, detect_chessboard, match_corner_order
from servct_reg.errors import InputError
from servct_reg.jsonio import to_jsonable
from servct_reg.outputs import atomic_file
from servct_reg.pinhole import pinhole_offset_document
from servct_reg.pose import ConstrainedPose
from servct_reg.rectify import rectify_pair

log = logging.getLogger(__name__)

#: Bootstrap resamples of the corners for the offset's uncertainty (seeded: same bytes).
BOOTSTRAP = 200


class StereoCorners(NamedTuple):
    """Chessboard corners seen by the rectified endoscope pair, triangulated.

    A tuple whose first item is the points, so ``points, disparity = ...[:2]`` works.

    Attributes
    ----------
    points : (N, 3) ndarray
        Corners in the rectified left camera (mm), OpenCV's detection order of the
        left image (row by row, columns fastest).
    disparity : (N,) ndarray
        ``u_left - u_right`` (pixels).
    left_px, right_px : (N, 2) ndarray
        Rectified corner pixels (right reordered to match the left).
    row_error_px : (N,) ndarray
        ``v_right - v_left`` (0 for a perfect calibration).
    """

    points: np.ndarray
    disparity: np.ndarray
    left_px: np.ndarray
    right_px: np.ndarray
    row_error_px: np.ndarray


def triangulate_corners(left_px, right_px, Q) -> tuple:
    """Rectified corner pairs through ``Q`` (paper eq. 1): ``(points (N, 3) mm, disparity (N,))``.

    The left pixel and the disparity ``u_left - u_right`` give the point; the rows
    should agree (their difference is the calibration's row error, reported by
    :func:`stereo_corners`, not used here).
    """
    left = np.asarray(left_px, dtype=np.float64).reshape(-1, 2)
    right = np.asarray(right_px, dtype=np.float64).reshape(-1, 2)
    d = left[:, 0] - right[:, 0]
    xyzw = np.column_stack([left, d, np.ones(len(d))]) @ np.asarray(Q, dtype=np.float64).T
    return xyzw[:, :3] / xyzw[:, 3:4], d


def stereo_corners(left_bgr, right_bgr, calibration, board, sources=("left image", "right image"),
                   rectified: bool = False) -> StereoCorners:
    """Chessboard corners of an endoscope pair, triangulated in the rectified left camera (paper 2.2, 2.5).

    Parameters
    ----------
    left_bgr, right_bgr : ndarray
        The raw endoscope pair (8-bit BGR), of the calibration's image size.
    calibration : servct_reg.calibration.StereoCalibration
        The case's stereo calibration (its rectification and ``Q``).
    board : (int, int)
        Inner corners (columns, rows).
    sources : (str, str)
        The images' names for errors.
    rectified : bool
        The pair is already rectified (only checked for size, not resampled).

    Returns
    -------
    StereoCorners

    Raises
    ------
    InputError
        An image of another size than the calibration's; the board not found in an
        image (naming it); corner grids whose orders cannot be matched; a corner with
        no positive disparity (behind the rig).
    """
    if rectified:
        for image, src in zip((left_bgr, right_bgr), sources):
            calibration.rectified.check_image_size(np.asarray(image).shape, src)
        left, right = left_bgr, right_bgr
    else:
        left, right = rectify_pair(calibration, left_bgr, right_bgr, sources)
    board = tuple(int(n) for n in board)
    found = []
    for image, src in zip((left, right), sources):
        detection = detect_chessboard(image, board, source=src)
        if not detection.found:
            raise InputError(src, f"no {board[0]}x{board[1]} chessboard found in the rectified image "
                                  "(is the whole board in view and in focus?)")
        found.append(detection.corners.astype(np.float64))
    right_px, _ = match_corner_order(found[0], found[1], board)
    if right_px is None:
        raise InputError(sources[1], "the chessboard's corner order cannot be matched to the left image's")
    points, d = triangulate_corners(found[0], right_px, calibration.rectified.Q)
    if not np.all(d - calibration.rectified.doffs > 0):
        raise InputError(sources[1], "a chessboard corner has no positive disparity: the pair does not match")
    return StereoCorners(points, d, found[0], right_px, right_px[:, 1] - found[0][:, 1])


def similarity(source, target, centred: bool = True):
    """Least-squares similarity ``target ~ k R source + t`` (Umeyama 1991).

    Parameters
    ----------
    source, target : (N, 3) array_like, matched rows
    centred : bool
        False: no translation (``t = 0``), the similarity about the origin.

    Returns
    -------
    scale : float
    rotation : (3, 3) ndarray
    translation : (3,) ndarray
    """
    x = np.asarray(source, dtype=np.float64)
    y = np.asarray(target, dtype=np.float64)
    mx, my = (x.mean(0), y.mean(0)) if centred else (np.zeros(3), np.zeros(3))
    xc, yc = x - mx, y - my
    u, d, vt = np.linalg.svd(yc.T @ xc)
    s = np.diag([1.0, 1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt))])
    rot = u @ s @ vt
    scale = float(np.trace(np.diag(d) @ s) / np.sum(xc * xc))
    return scale, rot, my - scale * rot @ mx


def central_scale_error(corners_cam, corners_ct, cam_from_ct) -> float:
    """``k - 1`` of the similarity about the camera centre, stereo ``~ k R (CT corners seen from the pose)``."""
    seen = frames.apply(cam_from_ct, corners_ct)
    return similarity(seen, corners_cam, centred=False)[0] - 1.0


@dataclass(frozen=True, eq=False)
class EndoscopeCheck:
    """The endoscope's reconstruction of the board against the CT, before and after the fit.

    Attributes
    ----------
    rms_before_mm, rms_rotations_only_mm, rms_after_mm : float
        RMS 3D distance between the stereo corners mapped to the CT and the CT corners:
        under the pose from the tip and the marks (zero shift); after fitting the
        rotations alone; after the constrained fit (rotations and shift).
    scale_error_before, scale_error_rotations_only, scale_error_after : float
        ``k - 1`` of the similarity about the camera centre under each pose (see the
        module's notes): what the misplaced pinhole looks like.
    reconstruction_scale_error : float
        ``k - 1`` of a free similarity from the CT corners to the stereo corners: the
        reconstruction's own scale, pose-independent.
    pinhole_offset_mm : float
        The fitted shift: depth of the effective pinholes behind the measured tip face.
    pinhole_offset_std_mm : float
        Its uncertainty, the larger of the two estimates below.
    pinhole_offset_std_jacobian_mm, pinhole_offset_std_bootstrap_mm : float
        From the fit's Jacobian (covariance ``sigma^2 (J^T J)^-1``, ``sigma^2`` the residual
        variance) and from a seeded bootstrap over the corners.
    params : (4,) ndarray
        The fitted (rx, ry, rz) radians and shift mm.
    rotation_deg : float
        Angle of the fitted rotation away from the marks' orientation.
    at_bound : bool
        A fitted parameter sits on the pose's search bounds (the fit is then not a minimum).
    cam_from_ct_before, cam_from_ct_after : (4, 4) ndarray
    residuals_before_mm, residuals_after_mm : (N, 3) ndarray
        Per corner, stereo corner mapped to CT minus CT corner (CT mm).
    n_corners : int
    corner_order : (N,) ndarray of int
        The stereo corners' rows matched to the CT corners (``corners_cam[corner_order]``):
        a detector may number the grid from another corner (see :func:`check_endoscope`).
    """

    rms_before_mm: float
    rms_rotations_only_mm: float
    rms_after_mm: float
    scale_error_before: float
    scale_error_rotations_only: float
    scale_error_after: float
    reconstruction_scale_error: float
    pinhole_offset_mm: float
    pinhole_offset_std_mm: float
    pinhole_offset_std_jacobian_mm: float
    pinhole_offset_std_bootstrap_mm: float
    params: np.ndarray
    rotation_deg: float
    at_bound: bool
    cam_from_ct_before: np.ndarray
    cam_from_ct_after: np.ndarray
    residuals_before_mm: np.ndarray
    residuals_after_mm: np.ndarray
    n_corners: int
    corner_order: np.ndarray

    @property
    def distances_before_mm(self) -> np.ndarray:
        """Per-corner 3D error (mm) under the starting pose."""
        return np.linalg.norm(self.residuals_before_mm, axis=1)

    @property
    def distances_after_mm(self) -> np.ndarray:
        """Per-corner 3D error (mm) after the fit."""
        return np.linalg.norm(self.residuals_after_mm, axis=1)

    def summary(self) -> dict:
        """The figures, JSON-ready (per-corner distances rounded to a micrometre)."""
        keys = ("rms_before_mm", "rms_rotations_only_mm", "rms_after_mm", "scale_error_before",
                "scale_error_rotations_only", "scale_error_after", "reconstruction_scale_error",
                "pinhole_offset_mm", "pinhole_offset_std_mm", "pinhole_offset_std_jacobian_mm",
                "pinhole_offset_std_bootstrap_mm", "rotation_deg", "at_bound", "n_corners")
        out = {k: to_jsonable(getattr(self, k)) for k in keys}
        out["rotation_deg_xyz"] = np.rad2deg(self.params[:3]).round(6).tolist()
        out["max_after_mm"] = float(self.distances_after_mm.max())
        out["corners_renumbered"] = bool(np.any(self.corner_order != np.arange(self.n_corners)))
        out["distances_before_mm"] = self.distances_before_mm.round(6).tolist()
        out["distances_after_mm"] = self.distances_after_mm.round(6).tolist()
        return out


def _points(value, name) -> np.ndarray:
    p = np.asarray(value, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise InputError(name, f"must be finite (N, 3) points, got shape {p.shape}")
    return p


def _fit(pose: ConstrainedPose, cam, ct, start, lo, hi, free=4):
    """Least squares of the first ``free`` parameters (the rest held at ``start``'s)."""
    start = np.asarray(start, dtype=np.float64)

    def residual(x):
        params = np.r_[x, start[free:]]
        return (frames.apply(frames.invert(pose.cam_from_ct(params)), cam) - ct).ravel()

    # Rotations in radians and the shift in mm differ in scale by the board's distance.
    res = least_squares(residual, start[:free], bounds=(lo[:free], hi[:free]), x_scale="jac", method="trf",
                        xtol=1e-12, ftol=1e-12, gtol=1e-12)
    res.x = np.r_[res.x, start[free:]]
    return res


def _rms(residual_flat) -> float:
    return float(np.sqrt(np.mean(np.sum(residual_flat.reshape(-1, 3) ** 2, axis=1))))


def _orders(n, board):
    """Candidate numberings of the grid: its symmetries with the board's shape, else as given or reversed."""
    if board is None:
        return [np.arange(n), np.arange(n)[::-1]]  # a 180 degree turn of any grid reverses the order
    cols, rows = (int(v) for v in board)
    if cols * rows != n:
        raise InputError("stereo corners", f"{n} corners, but a {cols}x{rows} board has {cols * rows}")
    return grid_symmetries((cols, rows))


def check_endoscope(corners_cam, corners_ct, constrained: ConstrainedPose, bootstrap: int = BOOTSTRAP,
                    seed: int = 0, board=None) -> EndoscopeCheck:
    """Compare the endoscope's reconstruction of the board with the CT, and fit the pinhole offset (paper 2.5).

    Parameters
    ----------
    corners_cam : (N, 3) array_like
        The stereo corners in the rectified left camera (mm), e.g. ``stereo_corners(...).points``.
    corners_ct : (N, 3) array_like
        The same corners in the CT (mm), e.g. mapped by the bead registration's ``ct_from_board``.
    constrained : servct_reg.pose.ConstrainedPose
        The pose from the CT endoscope and the marks in the "tip" rule, its
        ``tip_centre`` the measured tip face centre (so the fitted shift is the depth
        behind that face); its bounds bound the fit.
    bootstrap : int
        Bootstrap resamples of the corners for the offset's uncertainty (0: none).
    seed : int
        Seed of the bootstrap.
    board : (int, int), optional
        Inner corners (columns, rows). The chessboard detector may number the grid from
        another corner than the board frame's origin (a planar grid looks the same turned
        by 180 degrees or flipped over, so no rigid fit can tell); the numbering whose
        rotations-only fit from the pose is best is used. Without ``board`` the order as
        given and its reverse (the 180 degree turn) are tried.

    Returns
    -------
    EndoscopeCheck

    Raises
    ------
    InputError
        Point sets of different or bad shapes, fewer than 4 corners, a pose in the
        "marks" rule (the pinhole offset is defined against the tip face).
    """
    cam = _points(corners_cam, "stereo corners")
    ct = _points(corners_ct, "CT corners")
    if cam.shape != ct.shape:
        raise InputError("CT corners", f"{len(ct)} corners, but the stereo reconstruction has {len(cam)}")
    if len(cam) < 4:
        raise InputError("stereo corners", f"{len(cam)} corners; the fit of 4 parameters needs at least 4")
    if constrained.tip_centre is None:
        raise InputError("constrained pose", "the pinhole offset is the shift behind the measured tip face: "
                                             "the pose must use the 'tip' camera-centre rule")
    lo, hi = constrained.lower_upper()
    zero = np.zeros(4)
    before = constrained.cam_from_ct(zero)

    fits = [(_fit(constrained, cam[order], ct, zero, lo, hi, free=3), order) for order in _orders(len(cam), board)]
    rot_only, order = min(fits, key=lambda f: f[0].cost)  # the rotations alone, shift 0
    cam = cam[order]
    r_before = frames.apply(frames.invert(before), cam) - ct
    fit = _fit(constrained, cam, ct, rot_only.x, lo, hi)
    params = fit.x
    after = constrained.cam_from_ct(params)
    at_bound = bool(np.any(np.isclose(params, lo, atol=1e-9) | np.isclose(params, hi, atol=1e-9)))
    if at_bound:
        log.warning("the constrained fit stopped on its bounds (params %s); widen PoseBounds", np.round(params, 4))

    # Uncertainty: the Jacobian's covariance scaled by the residual variance ...
    dof = fit.fun.size - 4
    sigma2 = float(fit.fun @ fit.fun) / max(dof, 1)
    cov = sigma2 * np.linalg.pinv(fit.jac.T @ fit.jac)
    std_jac = float(np.sqrt(max(cov[3, 3], 0.0)))
    # ... and a seeded bootstrap over the corners (errors of neighbouring corners correlate).
    shifts = []
    rng = np.random.default_rng(seed)
    for _ in range(int(bootstrap)):
        pick = rng.integers(0, len(cam), len(cam))
        shifts.append(_fit(constrained, cam[pick], ct[pick], params, lo, hi).x[3])
    std_boot = float(np.std(shifts, ddof=1)) if len(shifts) > 1 else 0.0

    return EndoscopeCheck(
        rms_before_mm=_rms(r_before), rms_rotations_only_mm=_rms(rot_only.fun), rms_after_mm=_rms(fit.fun),
        scale_error_before=central_scale_error(cam, ct, before),
        scale_error_rotations_only=central_scale_error(cam, ct, constrained.cam_from_ct(rot_only.x)),
        scale_error_after=central_scale_error(cam, ct, after),
        reconstruction_scale_error=similarity(ct, cam)[0] - 1.0,
        pinhole_offset_mm=float(params[3]), pinhole_offset_std_mm=max(std_jac, std_boot),
        pinhole_offset_std_jacobian_mm=std_jac, pinhole_offset_std_bootstrap_mm=std_boot,
        params=params, rotation_deg=float(np.rad2deg(np.linalg.norm(params[:3]))), at_bound=at_bound,
        cam_from_ct_before=before, cam_from_ct_after=after,
        residuals_before_mm=r_before, residuals_after_mm=fit.fun.reshape(-1, 3), n_corners=len(cam),
        corner_order=np.asarray(order))


def write_pinhole_offset(path, check: EndoscopeCheck, force: bool = True, inputs=(), **provenance):
    """Write the fitted pinhole offset as the JSON a ``case.toml`` names (``pinhole_offset = "..."``).

    The file (format: :func:`servct_reg.pinhole.pinhole_offset_document`) holds
    ``pinhole_offset_mm``, ``pinhole_offset_std_mm``, ``rule: "tip"`` and the check's
    residuals before and after the fit, plus ``provenance`` (for example the files the
    check read); it is written atomically (whole or not at all).

    Parameters
    ----------
    path : str or os.PathLike
    check : EndoscopeCheck
    force : bool
        Replace an existing file.
    inputs : sequence of paths
        Files the output must never overwrite.
    **provenance
        Further keys, JSON-ready.

    Returns
    -------
    pathlib.Path
    """
    import json

    doc = pinhole_offset_document(
        check.pinhole_offset_mm, check.pinhole_offset_std_mm,
        fit={"rms_before_mm": check.rms_before_mm, "rms_after_mm": check.rms_after_mm,
             "scale_error_before": check.scale_error_before, "scale_error_after": check.scale_error_after,
             "n_corners": check.n_corners, "at_bound": check.at_bound},
        **to_jsonable(provenance))
    with atomic_file(path, force=force, inputs=inputs) as tmp:
        tmp.write_text(json.dumps(to_jsonable(doc), indent=1) + "\n", encoding="utf-8")
    return Path(path)

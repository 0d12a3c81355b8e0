"""Stereo calibration from chessboard views (paper 2.2): per camera, stereo, rectification."""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from dataclasses import dataclass
from collections.abc import Iterable

import cv2
import numpy as np

from ..errors import InputError, listed
from ..rectify import rectify_points
from ..stereo import RectifiedStereo
from .corners import SB_FLAGS, to_gray, detect_chessboard, match_corner_order
from .result import RejectedView, StereoCalibration, ViewResult, format_vector

log = logging.getLogger(__name__)

# Flags that need an initial guess or fix the whole intrinsics: not per-camera options.
_FORBIDDEN_FLAGS = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_INTRINSIC | cv2.CALIB_ZERO_DISPARITY
#: ``flags`` for the 8-coefficient rational distortion model (wide-angle lenses).
RATIONAL_MODEL = cv2.CALIB_RATIONAL_MODEL

_LM_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)


@dataclass(frozen=True)
class CalibrationOptions:
    """Settings of :func:`calibrate_stereo`.

    Parameters
    ----------
    board : (int, int)
        Inner corners of the chessboard, (columns, rows), e.g. (9, 6).
    square_mm : float
        Side of one chessboard square in millimetres (sets the scale of T).
    flags : int
        ``cv2.calibrateCamera`` flags for each camera (e.g.
        ``cv2.CALIB_RATIONAL_MODEL``, ``cv2.CALIB_FIX_K3``); 0 is OpenCV's
        5-coefficient model. They also constrain the joint refinement.
    k3 : {"auto", "free", "fixed"}
        The radial k3 term of the 5-coefficient model. "auto" (default)
        frees it only if that lowers the residual of both cameras by more than
        the Bayesian information criterion's penalty (a free k3 fitted to
        views that miss the image periphery extrapolates badly there);
        ignored when ``flags`` hold ``CALIB_FIX_K3`` or ``CALIB_RATIONAL_MODEL``.
    refine_intrinsics : bool
        True (default): ``cv2.stereoCalibrate`` refines both cameras'
        intrinsics jointly with R, T, starting from the per-camera results.
        False: intrinsics are kept fixed (``CALIB_FIX_INTRINSIC``).
    alpha : float
        ``cv2.stereoRectify`` free scaling: 0 (default) zooms so that every
        rectified pixel is valid, 1 keeps all raw pixels (black borders), -1
        OpenCV's own default scaling.
    zero_disparity : bool
        ``CALIB_ZERO_DISPARITY``: the principal points of the rectified images
        coincide (cx1 == cx2). Default True.
    min_views : int
        Fewest usable views (per camera, and pairs for the stereo step).
    outlier_factor : float
        A view is an outlier when its reprojection RMS exceeds
        ``outlier_factor`` times the median over the views ...
    outlier_floor_px : float
        ... and also exceeds this absolute RMS (pixels), so that a set of very
        good views does not lose views to noise.
    detector_flags : int
        ``cv2.findChessboardCornersSB`` flags of the first attempt (default 0;
        with ``CALIB_CB_ACCURACY`` SB's own sub-pixel corners are kept).
    fallback : bool
        When SB fails, try ``cv2.findChessboardCorners``, then an exhaustive SB search.
    subpixel : bool
        Refine the corners with ``cv2.cornerSubPix`` (:func:`refine_corners`).
    """

    board: tuple
    square_mm: float
    flags: int = 0
    k3: str = "auto"
    refine_intrinsics: bool = True
    alpha: float = 0.0
    zero_disparity: bool = True
    min_views: int = 6
    outlier_factor: float = 3.0
    outlier_floor_px: float = 0.3
    detector_flags: int = SB_FLAGS
    fallback: bool = True
    subpixel: bool = True

    def __post_init__(self):
        try:
            cols, rows = (int(n) for n in self.board)
            ok = (cols, rows) == tuple(self.board)
        except (TypeError, ValueError):
            ok = False
        if not ok or cols < 3 or rows < 3:
            raise InputError("board", f"must be (columns, rows) inner corners, each >= 3, got {self.board!r}")
        object.__setattr__(self, "board", (cols, rows))
        if not (isinstance(self.square_mm, (int, float)) and math.isfinite(self.square_mm) and self.square_mm > 0):
            raise InputError("square_mm", f"must be a positive number of mm, got {self.square_mm!r}")
        if self.k3 not in ("auto", "free", "fixed"):
            raise InputError("k3", f"must be 'auto', 'free' or 'fixed', got {self.k3!r}")
        if int(self.flags) & _FORBIDDEN_FLAGS:
            raise InputError("flags", "USE_INTRINSIC_GUESS, FIX_INTRINSIC and ZERO_DISPARITY are not per-camera flags")
        if not (math.isfinite(self.alpha) and (self.alpha == -1 or 0 <= self.alpha <= 1)):
            raise InputError("alpha", f"must be -1 or in [0, 1], got {self.alpha!r}")
        if int(self.min_views) < 3:
            raise InputError("min_views", f"must be at least 3, got {self.min_views!r}")
        if not self.outlier_factor > 1:
            raise InputError("outlier_factor", f"must be > 1, got {self.outlier_factor!r}")
        if not self.outlier_floor_px >= 0:
            raise InputError("outlier_floor_px", f"must be >= 0, got {self.outlier_floor_px!r}")

    @property
    def object_points(self) -> np.ndarray:
        """(N, 3) float32 board corners in mm, row by row (z = 0), as OpenCV orders them."""
        cols, rows = self.board
        grid = np.zeros((rows * cols, 3), np.float32)
        grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * np.float32(self.square_mm)
        return grid


@dataclass(frozen=True)
class StereoView:
    """One chessboard image pair handed to :func:`calibrate_stereo`.

    ``left`` and ``right`` are 8-bit grey or BGR arrays; ``left_source`` and
    ``right_source`` name them in the report (file names when read from disk).
    """

    name: str
    left: np.ndarray
    right: np.ndarray
    left_source: str = ""
    right_source: str = ""

    def source(self, side: str) -> str:
        """The name of one image in messages."""
        return (self.left_source if side == "left" else self.right_source) or f"{self.name} ({side})"

    @property
    def pair_source(self) -> str:
        """The name of the pair in messages: both file names when known."""
        if self.left_source and self.right_source:
            return f"{self.left_source} + {self.right_source}"
        return self.name


def _calibrate_camera(obj, points, image_size, flags):
    rms, K, D, _, _, _, _, per_view = cv2.calibrateCameraExtended(
        [obj] * len(points), points, image_size, None, None, flags=int(flags), criteria=_LM_CRITERIA
    )
    return float(rms), K, D, per_view.reshape(-1)


def _worst_outlier(errors, options) -> int | None:
    """Index of the worst view if it is an outlier, else None."""
    errors = np.asarray(errors, dtype=np.float64)
    limit = max(options.outlier_factor * float(np.median(errors)), options.outlier_floor_px)
    worst = int(np.argmax(errors))
    return worst if errors[worst] > limit else None


NOT_FOUND = "chessboard not found"


def _folder_of(names) -> str | None:
    """The folder all named images are in, when their names are paths with a folder.

    ``names`` are image names or pair names (``"left + right"``).
    """
    paths = [p for name in names for p in name.split(" + ")]
    folders = [os.path.dirname(p) for p in paths]
    if not paths or not all(folders):
        return None
    try:
        return os.path.commonpath(folders) or None
    except ValueError:  # absolute and relative names mixed
        return None


def _too_few(what, n_usable, options, failures, n_images, source=None) -> InputError:
    """One line: what fell short, how many images had no chessboard (the first few named), other rejections."""
    folder = os.fspath(source) if source is not None else _folder_of(r.source for r in failures)

    def name(r):
        # Names are shown relative to the folder; a relative name given with an explicit
        # source is already relative to it (iter_views names files by their place in the folder).
        def short(p):
            if folder and (source is None or os.path.isabs(p)) and os.path.isabs(p) == os.path.isabs(folder):
                rel = os.path.relpath(p, folder)
                return p if rel.startswith("..") else rel
            return p
        return " + ".join(short(p) for p in r.source.split(" + "))

    missing = [name(r) for r in failures if r.reason == NOT_FOUND]
    other = [f"{name(r)}: {r.reason}" for r in failures if r.reason != NOT_FOUND]
    parts = []
    if missing:
        parts.append(f"chessboard not found in {len(missing)} of {n_images} images: {listed(missing)}")
    if other:
        parts.append(f"{len(other)} other rejection{'s' if len(other) > 1 else ''}: {listed(other)}")
    if not parts:
        parts.append(f"{n_images // 2} image pairs given" if n_images else "no views given")
    return InputError(
        folder,
        f"only {n_usable} usable chessboard views for {what}, at least {options.min_views} needed "
        f"(board {options.board[0]}x{options.board[1]} inner corners); " + "; ".join(parts),
    )


def _stereo_flags(options, flags) -> int:
    if options.refine_intrinsics:
        return int(flags) | cv2.CALIB_USE_INTRINSIC_GUESS
    return int(flags) | cv2.CALIB_FIX_INTRINSIC


@dataclass
class _Record:
    """Working state of one view during calibration."""

    name: str
    sources: dict  # "left", "right", "pair" -> name in messages
    corners: dict  # side -> (N, 2) float32 or None
    methods: str
    grids_match: bool = True


@dataclass
class _Camera:
    """One camera's calibration on its kept views."""

    rms: float
    K: np.ndarray
    D: np.ndarray
    per_view: dict  # view name -> RMS
    kept: list  # records used


def _fit_camera(obj, kept, side, image_size, flags) -> _Camera:
    rms, K, D, errors = _calibrate_camera(obj, [r.corners[side] for r in kept], image_size, flags)
    return _Camera(rms, K, D, {r.name: float(e) for r, e in zip(kept, errors)}, kept)


def _camera_stage(side, records, obj, image_size, flags, options, rejected, source=None) -> _Camera:
    """Calibrate one camera on all its views, dropping outliers worst first."""
    keep = [r for r in records if r.corners[side] is not None]
    while True:
        if len(keep) < options.min_views:
            raise _too_few(f"the {side} camera", len(keep), options, rejected, 2 * len(records), source)
        cam = _fit_camera(obj, keep, side, image_size, flags)
        errors = np.array([cam.per_view[r.name] for r in keep])
        worst = _worst_outlier(errors, options)
        if worst is None:
            return cam
        record = keep.pop(worst)
        record.corners[side] = None
        reason = (f"{side} reprojection RMS {errors[worst]:.3f} px is an outlier "
                  f"(median {np.median(errors):.3f} px over {len(errors)} views)")
        log.info("rejecting %s: %s", record.sources[side], reason)
        rejected.append(RejectedView(record.sources[side], reason))


def _choose_k3(cams, obj, image_size, flags, options):
    """Keep k3 free only where the data need it (Bayesian information criterion).

    With views that do not reach the image periphery, a free k3 fits noise
    and extrapolates wildly towards the corners (measured on the phantom:
    k3 = -1.7 for a true 0, 0.3 px row error over the whole image). Freeing
    k3 in both cameras adds two parameters; it is kept only if it lowers the
    residual by more than BIC's penalty: ``sum_i n_i ln(RSS_fixed_i / RSS_free_i)
    > 2 ln(n)``, with n_i the number of residuals (2 per corner).

    Returns
    -------
    flags, cams, note
    """
    if options.k3 == "fixed" or flags & cv2.CALIB_FIX_K3:
        return flags | cv2.CALIB_FIX_K3, cams, "k3 fixed at 0"
    if options.k3 == "free" or flags & cv2.CALIB_RATIONAL_MODEL:
        return flags, cams, "k3 free"
    fixed = {side: _fit_camera(obj, cam.kept, side, image_size, flags | cv2.CALIB_FIX_K3)
             for side, cam in cams.items()}
    counts = {side: 2 * obj.shape[0] * len(cam.kept) for side, cam in cams.items()}
    gain = sum(counts[s] * math.log(fixed[s].rms ** 2 / cams[s].rms ** 2) for s in cams)
    penalty = 2 * math.log(sum(counts.values()))
    if gain > penalty:
        return flags, cams, f"k3 free (freeing it lowers the residual by {gain:.1f} > BIC penalty {penalty:.1f})"
    return (flags | cv2.CALIB_FIX_K3, fixed,
            f"k3 fixed at 0 (freeing it lowers the residual by only {gain:.1f} <= BIC penalty {penalty:.1f})")


def _stereo_stage(records, obj, image_size, cams, flags, options, rejected, source=None):
    """R, T (and refined intrinsics) from the pairs seen by both cameras, dropping outliers."""
    keep = [r for r in records if r.grids_match and r.corners["left"] is not None
            and r.corners["right"] is not None]
    flags = _stereo_flags(options, flags)
    while True:
        if len(keep) < options.min_views:
            raise _too_few("the stereo fit (pairs found in both images)", len(keep), options, rejected,
                           2 * len(records), source)
        # Each round starts from the per-camera intrinsics, so the result does
        # not depend on the order in which outliers were removed.
        K1, D1, K2, D2 = cams["left"].K, cams["left"].D, cams["right"].K, cams["right"].D
        rms, K1, D1, K2, D2, R, T, E, F, _, _, per_view = cv2.stereoCalibrateExtended(
            [obj] * len(keep), [r.corners["left"] for r in keep], [r.corners["right"] for r in keep],
            K1.copy(), D1.copy(), K2.copy(), D2.copy(), image_size, None, None,
            flags=flags, criteria=_LM_CRITERIA,
        )
        per_view = np.asarray(per_view, dtype=np.float64).reshape(len(keep), 2)
        errors = np.sqrt((per_view ** 2).mean(axis=1))
        worst = _worst_outlier(errors, options)
        if worst is None:
            return float(rms), K1, D1, K2, D2, R, T.reshape(3, 1), E, F, keep, errors
        record = keep.pop(worst)
        reason = (f"stereo reprojection RMS {errors[worst]:.3f} px is an outlier "
                  f"(median {np.median(errors):.3f} px over {len(errors)} pairs); pair not used for R, T")
        log.info("rejecting %s: %s", record.sources["pair"], reason)
        rejected.append(RejectedView(record.sources["pair"], reason))


def _rectify(K1, D1, K2, D2, image_size, R, T, options, source):
    """The rectified rig of a horizontal stereo pair; ``source`` names the views in errors."""
    t = T.ravel()
    if abs(t[1]) > abs(t[0]) or abs(t[2]) > abs(t[0]):
        raise InputError(source, f"the cameras are not side by side (T = {format_vector(t)} mm): "
                               "only horizontal stereo rigs are supported")
    if t[0] > 0:
        raise InputError(source, f"the right camera is left of the left camera (T_x = {t[0]:+.3f} mm): "
                               "are the left and right images swapped?")
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        K1, D1, K2, D2, image_size, R, T,
        flags=cv2.CALIB_ZERO_DISPARITY if options.zero_disparity else 0, alpha=float(options.alpha),
    )
    return R1, R2, P1, P2, Q


def calibrate_stereo(views: Iterable[StereoView], options: CalibrationOptions, source=None) -> StereoCalibration:
    """Calibrate and rectify a stereo rig from chessboard image pairs (paper 2.2).

    Steps: corners in every image (:func:`detect_chessboard`); right corner
    order matched to the left (:func:`match_corner_order`); each camera
    calibrated on all the views it sees (``cv2.calibrateCamera``), dropping
    outlier views; the pairs seen by both cameras give R, T
    (``cv2.stereoCalibrate``, intrinsics refined jointly or fixed), again
    dropping outliers; ``cv2.stereoRectify`` (``alpha``,
    ``CALIB_ZERO_DISPARITY``) gives R1, R2, P1, P2, Q; the corners of the used
    pairs, rectified, give the row error.

    Parameters
    ----------
    views : iterable of StereoView
        Image pairs (consumed once, so a generator that reads files lazily
        keeps memory flat). All images must have the same size.
    options : CalibrationOptions
    source : str or os.PathLike, optional
        The folder the views come from, named in the error when too few views
        are usable or the rig is not horizontal (default: the folder common to
        the images' names, when they are paths).

    Returns
    -------
    StereoCalibration

    Raises
    ------
    InputError
        Images of different sizes or not 8-bit; fewer than ``min_views``
        usable views for a camera or for the stereo fit (one line naming the
        folder, counting the images without a chessboard and the other
        rejections, and naming the first :data:`~servct_reg.errors.LISTED` of each); a rig
        that is not horizontal.
    """
    if not isinstance(options, CalibrationOptions):
        raise TypeError("options must be a CalibrationOptions")
    obj = options.object_points
    records: list = []
    rejected: list = []
    image_size = first_source = None
    for view in views:
        sources = {"left": view.source("left"), "right": view.source("right"), "pair": view.pair_source}
        if any(r.name == view.name for r in records):
            raise InputError(sources["left"], f"duplicate view name {view.name!r}")
        detections = {}
        for side, image in (("left", view.left), ("right", view.right)):
            gray = to_gray(image, sources[side])
            size = (gray.shape[1], gray.shape[0])
            if image_size is None:
                image_size, first_source = size, sources[side]
            elif size != image_size:
                raise InputError(
                    sources[side],
                    f"image is {size[0]}x{size[1]} but {first_source} is {image_size[0]}x{image_size[1]}",
                )
            detections[side] = detect_chessboard(gray, options.board, options.detector_flags,
                                                 options.fallback, options.subpixel, sources[side])
            if not detections[side].found:
                rejected.append(RejectedView(sources[side], NOT_FOUND))
        record = _Record(view.name, sources, {s: d.corners for s, d in detections.items()},
                         "/".join(d.method or "-" for d in detections.values()))
        if record.corners["left"] is not None and record.corners["right"] is not None:
            matched, changed = match_corner_order(record.corners["left"], record.corners["right"], options.board)
            if matched is None:
                # Each image still serves its own camera's intrinsics.
                record.grids_match = False
                rejected.append(RejectedView(
                    sources["pair"], "left and right corner grids differ in orientation by more than 45 deg; "
                                     "pair not used for R, T"))
            else:
                if changed:
                    log.info("%s: corner order changed to match %s", sources["right"], sources["left"])
                record.corners["right"] = matched
        records.append(record)
        log.debug("%s: detectors %s", view.name, record.methods)
    if image_size is None:
        raise InputError(source, "no chessboard image pairs given")
    log.info("chessboard found in %d of %d left and %d of %d right images",
             sum(r.corners["left"] is not None for r in records), len(records),
             sum(r.corners["right"] is not None for r in records), len(records))

    flags = int(options.flags) | (cv2.CALIB_FIX_K3 if options.k3 == "fixed" else 0)
    cams = {side: _camera_stage(side, records, obj, image_size, flags, options, rejected, source)
            for side in ("left", "right")}
    flags, cams, distortion_note = _choose_k3(cams, obj, image_size, flags, options)
    log.info("distortion model: %s", distortion_note)
    rms_stereo, K1, D1, K2, D2, R, T, E, F, used, stereo_errors = _stereo_stage(
        records, obj, image_size, cams, flags, options, rejected, source)
    where = source if source is not None else (_folder_of(r.sources["pair"] for r in records) or "stereo calibration")
    R1, R2, P1, P2, Q = _rectify(K1, D1, K2, D2, image_size, R, T, options, where)
    rectified = RectifiedStereo.from_matrices(P1, P2, image_size, Q=Q, source="stereo calibration")

    calib = StereoCalibration(
        K1=K1, D1=D1.reshape(1, -1), K2=K2, D2=D2.reshape(1, -1), R=R, T=T, E=E, F=F,
        image_size=tuple(image_size), R1=R1, R2=R2, P1=P1, P2=P2, Q=Q, rectified=rectified,
        rms_left=cams["left"].rms, rms_right=cams["right"].rms, rms_stereo=rms_stereo,
        rejected=tuple(rejected), board=options.board, square_mm=float(options.square_mm),
        flags=int(flags), stereo_flags=_stereo_flags(options, flags), alpha=float(options.alpha),
        zero_disparity=bool(options.zero_disparity), distortion_note=distortion_note,
    )
    # Row error: the used pairs' corners, rectified with the final model.
    stereo_rms = {r.name: float(e) for r, e in zip(used, stereo_errors)}
    row = {r.name: rectify_points(calib, r.corners["left"], "left")[:, 1]
           - rectify_points(calib, r.corners["right"], "right")[:, 1] for r in used}
    all_dv = np.concatenate(list(row.values()))
    views = tuple(
        ViewResult(
            name=r.name,
            rms_left=cams["left"].per_view.get(r.name, math.nan),
            rms_right=cams["right"].per_view.get(r.name, math.nan),
            rms_stereo=stereo_rms.get(r.name, math.nan),
            row_rms=float(np.sqrt(np.mean(row[r.name] ** 2))) if r.name in row else math.nan,
            row_max=float(np.abs(row[r.name]).max()) if r.name in row else math.nan,
            method=r.methods,
        )
        for r in records
    )
    result = dataclasses.replace(
        calib, views=views,
        row_error_rms=float(np.sqrt(np.mean(all_dv ** 2))), row_error_max=float(np.abs(all_dv).max()),
    )
    log.info("stereo calibration: %d pairs, RMS %.4f px, baseline %.4f mm, row error RMS %.4f px",
             len(used), rms_stereo, result.baseline, result.row_error_rms)
    return result



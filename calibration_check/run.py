"""The whole calibration check, stage by stage (paper 2.5, Fig. 5).

:func:`run_check` reads a checked :class:`~calibration_check.check_file.CheckSpec` and
runs, each stage timed:

1. the stereo calibration and the object's CT with its marks;
2. the endoscope in the CT (shaft, tip face) and the constrained pose it gives with the
   marks (``servct_reg``'s own: three rotations with the pinholes kept symmetric about the
   measured tip centre, a shift along the shaft: the build's "tip" rule);
3. photogrammetry: COLMAP on the photos, beads and corners triangulated, the metric scale
   from the square size, the beads in board coordinates;
4. the beads and the board plane in the CT;
5. the bead landmark registration (rigid, with the similarity as a scale diagnostic), its
   FRE and the predicted TRE at every chessboard point;
6. the chessboard points mapped to the CT and their distance to the CT's board plane;
7. the endoscope's stereo reconstruction of the board against those points, before and
   after the constrained fit: the scale error, the residuals and the pinhole offset;
8. the report (:mod:`calibration_check.report`), written with the pinhole-offset JSON
   that ``case.toml`` can name.

The output folder appears whole or not at all, never over an input; same inputs, same
bytes, except ``timings.json`` (the seconds per stage).
"""

from __future__ import annotations

import json
import logging
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from servct_reg import optioncheck
from servct_reg.errors import InputError
from servct_reg.outputs import atomic_dir, prepare_output
from servct_reg.pose import ConstrainedPose, PoseBounds
from servct_reg.stopwatch import Stopwatch

from .check_file import CheckSpec

log = logging.getLogger(__name__)

#: The similarity scale of the bead registration may differ from 1 by this much before the
#: square size is called contradicted by the CT (the CT is metric; the photogrammetric scale
#: comes from the square size alone). A 0.3 mm FRE over beads 50 mm apart moves it ~0.5 %.
SCALE_TOLERANCE = 0.02

#: The stages, in the order they run (keys of ``timings.json``).
STAGES = ("calibration and CT", "endoscope in CT", "beads in CT", "endoscope pair", "photogrammetry",
          "registration and TRE", "chessboard in CT", "endoscope fit", "report")


@dataclass(frozen=True)
class CheckOptions:
    """How :func:`run_check` runs.

    Attributes
    ----------
    matching : str
        COLMAP's feature matching: ``"exhaustive"`` (every pair), ``"sequential"``
        (neighbours in name order) or ``"spatial"``.
    threads : int
        COLMAP threads; 1 keeps the model, and so ``report.json``, byte-identical
        between runs (several threads are only nearly reproducible).
    seed : int
        COLMAP's random seed.
    first_octave : int
        SIFT's first octave: 0 (the default) starts at the photo's full size; -1
        (COLMAP's default) doubles each photo first, to find the smallest features.
    max_features : int
        SIFT features per photo (4096; COLMAP's default is 8192). On the full-preset
        phantom these two defaults halve the check's time (to about 90 s of CPU for 24
        photos, within the 3-minute budget) and leave every finding as it was to the
        micrometre (docs/calibration_check.md, "Measured on the phantom"): the poses need
        far fewer features than COLMAP finds, the beads and corners are measured in the
        photos by OpenCV at full resolution.
    bounds : servct_reg.pose.PoseBounds
        Search bounds of the constrained fit (rotations, shift along the shaft).
    figures : bool
        Draw the Fig. 5 panels.
    """

    matching: str = "exhaustive"
    threads: int = 1
    seed: int = 0
    first_octave: int = 0
    max_features: int = 4096
    bounds: PoseBounds = field(default_factory=PoseBounds)
    figures: bool = True

    def __post_init__(self):
        optioncheck.choice("matching", self.matching, ("exhaustive", "sequential", "spatial"))
        optioncheck.integer("threads", self.threads, minimum=1)
        optioncheck.integer("seed", self.seed, minimum=0)
        optioncheck.choice("first_octave", self.first_octave, (-1, 0))
        optioncheck.integer("max_features", self.max_features, minimum=100)
        optioncheck.instance("bounds", self.bounds, PoseBounds)


@dataclass(frozen=True, eq=False)
class CheckResult:
    """What every stage measured (the content the report draws and tabulates).

    Attributes
    ----------
    spec : CheckSpec
    calibration : servct_reg.calibration.StereoCalibration
    ct : servct_reg.ct.io.CTVolume
    endoscope : servct_reg.ct.endoscope.EndoscopeGeometry
    pose : servct_reg.pose.ConstrainedPose
        The constrained pose from the CT endoscope and the marks.
    photo_model : calibration_check.photo_points.PhotoModel
    ct_beads : calibration_check.ct_beads.CTBeads
    plane : calibration_check.ct_beads.Plane
    registration : calibration_check.landmarks.BeadRegistration
    tre_mm : (N,) ndarray
        Predicted RMS TRE at each chessboard corner.
    fle_mm : float
        The FLE the TRE is predicted from (from the FRE: <FLE^2> = <FRE^2> / (1 - 2/N)).
    corners_ct : (N, 3) ndarray
        The chessboard corners mapped to the CT by the registration.
    plane_distance_mm : (N,) ndarray
        Their signed distance to the CT board plane (positive: out of the printed face).
    corners_cam : (N, 3) ndarray
        The endoscope's reconstruction of the corners (rectified left camera, mm), in the
        board's corner order (row k matches ``corners_ct[k]``).
    check : calibration_check.endoscope_check.EndoscopeCheck
    seconds : dict
        Seconds per stage.
    """

    spec: CheckSpec
    calibration: object
    ct: object
    endoscope: object
    pose: ConstrainedPose
    photo_model: object
    ct_beads: object
    plane: object
    registration: object
    tre_mm: np.ndarray
    fle_mm: float
    corners_ct: np.ndarray
    plane_distance_mm: np.ndarray
    corners_cam: np.ndarray
    check: object
    seconds: dict


@dataclass(frozen=True, eq=False)
class CheckReport:
    """A finished check: where it was written and what it says.

    Attributes
    ----------
    out : pathlib.Path
    summary : dict
        The content of ``out/report.json``.
    seconds : dict
        The content of ``out/timings.json``: seconds per stage and in total.
    result : CheckResult
    """

    out: Path
    summary: dict
    seconds: dict
    result: CheckResult


def load_calibration(spec: CheckSpec):
    """The check's stereo calibration: read from its file, or computed from its chessboards."""
    from servct_reg.calibration import CalibrationOptions, StereoCalibration
    from servct_reg.calibration.pairs import calibrate_stereo_folder

    src = spec.calibration
    if src.file is not None:
        return StereoCalibration.read_json(src.file)
    return calibrate_stereo_folder(src.chessboard_dir, CalibrationOptions(board=src.board, square_mm=src.square_mm))


def endoscope_pose(spec: CheckSpec, ct, marks, calibration, bounds: PoseBounds):
    """The endoscope measured in the object's CT and the constrained pose it gives (paper 2.4, 2.6).

    As ``servct-reg build`` does for a frame in its "tip" camera-centre rule: the endoscope
    segmented and measured (the left-camera mark tells the tip end), the orientation from
    the marks, the pinholes placed about the tip face's centre with the calibrated baseline,
    and the shift along the shaft free; that shift is the pinhole offset the check fits.

    Returns
    -------
    (EndoscopeGeometry, ConstrainedPose)
    """
    from servct_reg.ct.endoscope import EndoscopeOptions, locate_endoscope
    from servct_reg.ct.segment import SegmentationOptions, segment
    from servct_reg.initial_pose import initial_pose

    seg = segment(ct, SegmentationOptions())
    options = EndoscopeOptions(scope_angle_deg=spec.scope_angle_deg, shaft_diameter_mm=spec.endoscope_diameter_mm,
                               tip_near_mm=tuple(float(x) for x in marks.left_camera))
    geometry = locate_endoscope(ct, seg.endoscope, seg.tissue, options)
    init = initial_pose(marks)
    pose = ConstrainedPose(init.cam_from_ct, geometry.axis, bounds, tip_centre=geometry.tip_face_centre,
                           baseline_mm=calibration.rectified.baseline)
    return geometry, pose


def _registered_beads(model, spec: CheckSpec):
    """The beads the photos found, in the object's order: (names, (K, 3) board mm)."""
    names = [n for n in spec.object.bead_names if n in model.beads_board_mm]
    missing = [n for n in spec.object.bead_names if n not in model.beads_board_mm]
    if len(names) < 3:
        raise InputError(spec.photos, f"{len(names)} of {spec.n_beads} beads found in the photos "
                                      f"(missing: {', '.join(missing)}); the registration needs at least 3")
    if missing:
        log.warning("%s: beads not found in the photos: %s", spec.photos, ", ".join(missing))
    return names, np.array([model.beads_board_mm[n] for n in names], dtype=np.float64)


def check_square_size(registration, spec: CheckSpec) -> None:
    """Refuse a square size that the CT contradicts.

    The photogrammetric model is scaled by the square size alone, the CT is metric: the
    bead registration's similarity scale (CT mm per board mm) is 1 when the square size
    is right, and the square size the CT implies otherwise.

    Raises
    ------
    InputError
        Naming the check file, when the scale is more than ``SCALE_TOLERANCE`` from 1.
    """
    scale = float(registration.similarity_scale)
    if abs(scale - 1.0) > SCALE_TOLERANCE:
        square = spec.object.square_mm
        raise InputError(spec.path, f"square_mm {square:g} contradicts the CT: the beads lie {scale:.3f} times as far "
                                    f"apart in the CT as the photos measure them with it (expected 1 within "
                                    f"{SCALE_TOLERANCE:.0%}; the CT suggests square_mm = {square * scale:.3g})")


def measure(spec: CheckSpec, options: CheckOptions, work_dir, lap, sfm=None) -> CheckResult:
    """Run every stage of the check (no output written); ``lap(name)`` after each.

    The CT and the endoscope pair are measured before the photos, so that a CT without
    beads or a pair without the board is refused in seconds, not after COLMAP's minutes.
    """
    from servct_reg.ct.io import read_ct
    from servct_reg.markups import read_marks
    from servct_reg.pngio import read_bgr8

    from . import ct_beads, endoscope_check, landmarks, photo_points, tre
    from .photogrammetry import SfMOptions

    calibration = load_calibration(spec)
    ct = read_ct(spec.ct)
    marks = read_marks(spec.marks).check_inside(ct)
    left, right = read_bgr8(spec.left), read_bgr8(spec.right)
    lap("calibration and CT")

    geometry, pose = endoscope_pose(spec, ct, marks, calibration, options.bounds)
    lap("endoscope in CT")

    diameter = float(np.median([b.diameter_mm for b in spec.object.beads]))
    beads = ct_beads.find_ct_beads(ct, n_expected=spec.n_beads, diameter_mm=diameter)
    plane = ct_beads.board_plane(ct, beads)
    lap("beads in CT")

    corners_cam = endoscope_check.stereo_corners(left, right, calibration, spec.object.board,
                                                 sources=(str(spec.left), str(spec.right))).points
    lap("endoscope pair")

    sfm_options = SfMOptions(matching=options.matching, threads=options.threads, seed=options.seed,
                             first_octave=options.first_octave, max_features=options.max_features)
    model = photo_points.measure_object(spec.photos, spec.object, work_dir, sfm_options, sfm=sfm)
    lap("photogrammetry")

    names, board_beads = _registered_beads(model, spec)
    registration = landmarks.register_beads(board_beads, names, beads.centres_mm,
                                            source=f"{spec.ct} (beads) and {spec.photos}")
    check_square_size(registration, spec)
    corners_board = spec.object.corner_points()
    matched = [names.index(n) for n, _ in registration.pairs]  # the fiducials the fit used
    fle = tre.fle_from_fre(registration.fre_mm, len(matched))
    tre_mm = tre.predicted_tre(board_beads[matched], corners_board, fle)
    lap("registration and TRE")

    on_plane = landmarks.board_on_plane(registration, corners_board, plane)
    corners_ct, distance = on_plane.points_ct, on_plane.distances_mm
    lap("chessboard in CT")

    check = endoscope_check.check_endoscope(corners_cam, corners_ct, pose, board=spec.object.board)
    corners_cam = np.asarray(corners_cam, dtype=np.float64)[check.corner_order]  # renumbered as the board's
    lap("endoscope fit")
    return CheckResult(spec, calibration, ct, geometry, pose, model, beads, plane, registration,
                       np.asarray(tre_mm, dtype=np.float64), fle, corners_ct, distance,
                       np.asarray(corners_cam, dtype=np.float64), check, {})


def run_check(spec: CheckSpec, out, options: CheckOptions | None = None, force: bool = False,
              sfm=None) -> CheckReport:
    """Run the calibration check of paper 2.5 on ``spec`` and write its report to ``out``.

    Parameters
    ----------
    spec : CheckSpec
        From :func:`calibration_check.check_file.read_check`.
    out : str or os.PathLike
        The output folder: ``report.md``, ``report.json``, ``pinhole_offset.json`` (the
        file a ``case.toml`` names), ``figures/fig5a_model.png``, ``fig5b_ct.png``,
        ``fig5c_endoscope.png`` and ``timings.json``.
    options : CheckOptions, optional
    force : bool
        Replace an existing ``out`` (never an input).
    sfm : calibration_check.photogrammetry.SfMResult, optional
        A COLMAP model of these photos already built (not rebuilt; tests share one).

    Returns
    -------
    CheckReport

    Raises
    ------
    InputError
        Refused output place (checked before any work); COLMAP registering too few
        photos; fewer than three beads found in the photos or the CT; an ambiguous bead
        correspondence; a square size the CT contradicts; no board in the endoscope
        pair; and every problem of the inputs themselves. Nothing is written then.
    """
    from .report import write_report

    options = CheckOptions() if options is None else options
    out = Path(out)
    prepare_output(out, inputs=spec.inputs(), force=force)
    t0 = time.perf_counter()
    lap = Stopwatch()
    # COLMAP's database and models are work files: kept out of the output (not byte-stable).
    with tempfile.TemporaryDirectory(prefix="calibration-check-colmap.") as work:
        result = measure(spec, options, Path(work), lap, sfm=sfm)
    with atomic_dir(out, force=force, inputs=spec.inputs()) as tmp:
        # report.md carries the seconds (like timings.json it differs between runs; report.json does not).
        summary = write_report(tmp, result, options, seconds=dict(lap.seconds))
        lap("report")
        seconds = {"stages": dict(lap.seconds), "total_seconds": round(time.perf_counter() - t0, 2),
                   "photogrammetry": {k: round(float(v), 3) for k, v in result.photo_model.seconds.items()}}
        (tmp / "timings.json").write_text(json.dumps(seconds, indent=2) + "\n", encoding="utf-8")
    result = replace(result, seconds=dict(lap.seconds))
    return CheckReport(out, summary, seconds, result)

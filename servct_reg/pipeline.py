"""Case folder -> SERV-CT dataset: every stage of the paper, frame by frame.

For each frame of a case (docs/case-format.md): read the CT (2.3), segment the
tissue and the endoscope (with the hand edits), extract the tissue surface,
measure the endoscope shaft and tip (2.4), read the marks and form the initial
pose, rectify the stereo pair with the calibration (2.2), align the CT surface
to the stereo view with only the rotations about the left camera and the shift
along the shaft free (2.6, automated and repeated from several starts, or the
user's manual alignments), reject outliers and average the rest (2.7), render
the reference maps (2.8) and write the dataset (2.10), with the per-pixel
uncertainty, overlay images and a report beside the SERV-CT folders.
"""

from __future__ import annotations

import hashlib
import json
import logging
import platform
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import __version__, frames, pngio
from .align.consensus import ConsensusOptions, consensus
from .align.optimise import AlignOptions, align_multistart
from .align.overlay import overlay_pair
from .align.photo import build_pyramid, photo_score, texture_fraction
from .baselines import METHODS, compute_disparity
from .calibration import CalibrationOptions, StereoCalibration, calibrate_stereo_folder
from .case import Case, FrameInputs, read_case
from .ct.endoscope import EndoscopeGeometry, EndoscopeOptions, locate_endoscope
from .ct.io import read_ct
from .ct.segment import Segmentation, SegmentationOptions, read_edits, segment
from .ct.surface import Surface, SurfaceOptions, extract_surface, surface_from_segmentation
from .dataset import Experiment, Frame, ReferenceMaps, write_dataset
from .errors import InputError
from .initial_pose import InitialPose, initial_pose, propose_marks
from .jsonio import read_json, to_jsonable
from .markups import read_marks
from .outputs import refuse_existing
from .pose import ConstrainedPose, PoseBounds
from .rectify import rectify_pair
from .reference import ReferenceOptions, render_reference
from .render import SurfaceScene

log = logging.getLogger(__name__)

UNCERTAINTY_DIR = "Uncertainty"
OVERLAY_DIR = "Overlays"


@dataclass(frozen=True)
class BuildOptions:
    """Everything ``servct-reg build`` can be told, with the paper's defaults."""

    segmentation: SegmentationOptions = field(default_factory=SegmentationOptions)
    surface: SurfaceOptions = field(default_factory=SurfaceOptions)
    endoscope: EndoscopeOptions = field(default_factory=EndoscopeOptions)
    bounds: PoseBounds = field(default_factory=PoseBounds)
    align: AlignOptions = field(default_factory=AlignOptions)
    consensus: ConsensusOptions = field(default_factory=ConsensusOptions)
    reference: ReferenceOptions = field(default_factory=ReferenceOptions)
    estimates: tuple = ("sgbm", "quasidense")  # independent disparities for the outlier rule
    alignment: str = "auto"  # "auto" (multi-start), "manual" (the case's file), or "both" pooled
    camera_centre: str = "tip"  # "tip": pinholes symmetric about the measured tip; "marks": the paper's clicked point
    surface_level_hu: float | None = None  # iso-level of the surface; None: the tissue threshold (paper)
    naming: str = "reference"
    overlays: bool = True

    def __post_init__(self):
        # Checked here, before any frame's CT is read.
        if self.alignment not in ("auto", "manual", "both"):
            raise InputError("alignment", f"must be auto, manual or both, got {self.alignment!r}")
        if self.camera_centre not in ("tip", "marks"):
            raise InputError("camera_centre", f"must be 'tip' or 'marks', got {self.camera_centre!r}")
        unknown = [m for m in self.estimates if m not in METHODS]
        if unknown:
            raise InputError("estimates", f"must be among {', '.join(METHODS)}, got {unknown}")


@dataclass
class FrameReport:
    """What was measured on one frame (also written to ``build_report.json``)."""

    id: int
    figures: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)


def load_calibration(case: Case) -> StereoCalibration:
    """The case's stereo calibration: read from its file, or computed from its chessboards."""
    src = case.calibration
    if src.file is not None:
        return StereoCalibration.read_json(src.file)
    options = CalibrationOptions(board=src.board, square_mm=src.square_mm)
    calibration = calibrate_stereo_folder(src.chessboard_dir, options)
    log.info("calibration from %s:\n%s", src.chessboard_dir, calibration.report())
    return calibration


def read_manual_alignments(path, pose: ConstrainedPose) -> list:
    """Manual alignments from JSON, as rectified-left ``cam_from_ct`` (paper 2.7).

    Each entry is ``{"cam_from_ct": 4x4}`` or ``{"rotation_deg": [rx, ry, rz],
    "shift_mm": s}`` relative to the initial pose from the marks.
    """
    path = Path(path)
    doc = read_json(path)
    items = doc.get("alignments") if isinstance(doc, dict) else None
    if not isinstance(items, list) or not items:
        raise InputError(path, 'expected {"alignments": [...]} with at least one entry')
    out = []
    for i, item in enumerate(items):
        where = f"{path} alignment #{i + 1}"
        if isinstance(item, dict) and "cam_from_ct" in item:
            out.append(frames.validate_rigid(item["cam_from_ct"], where))
        elif isinstance(item, dict) and "rotation_deg" in item:
            try:
                rot = np.deg2rad(np.asarray(item["rotation_deg"], dtype=np.float64).reshape(3))
                shift = float(item.get("shift_mm", 0.0))
            except (TypeError, ValueError):
                raise InputError(where, "rotation_deg must be three numbers and shift_mm a number") from None
            if not np.all(np.isfinite(rot)) or not np.isfinite(shift):
                raise InputError(where, "non-finite parameters")
            out.append(pose.cam_from_ct(np.r_[rot, shift]))
        else:
            raise InputError(where, "needs cam_from_ct, or rotation_deg and shift_mm")
    return out


def read_rectified_pair(inputs: FrameInputs, calibration: StereoCalibration):
    """A frame's image pair, rectified with ``calibration`` (or checked, if already rectified)."""
    left = pngio.read_bgr8(inputs.left)
    right = pngio.read_bgr8(inputs.right)
    if inputs.images == "raw":
        return rectify_pair(calibration, left, right, sources=(str(inputs.left), str(inputs.right)))
    calibration.rectified.check_image_size(left.shape, inputs.left)
    calibration.rectified.check_image_size(right.shape, inputs.right)
    return left, right


def case_options(case: Case, options: BuildOptions) -> BuildOptions:
    """``options`` with what the case file says about its endoscope (scope angle,
    shaft diameter) filled in where the options leave it open."""
    endo = options.endoscope
    if endo.scope_angle_deg is None and case.scope_angle_deg is not None:
        endo = replace(endo, scope_angle_deg=case.scope_angle_deg)
    if endo.shaft_diameter_mm is None and case.endoscope_diameter_mm is not None:
        endo = replace(endo, shaft_diameter_mm=case.endoscope_diameter_mm)
    return replace(options, endoscope=endo)


@dataclass
class FrameGeometry:
    """The CT side of one frame: what the alignment starts from (paper 2.3-2.4)."""

    segmentation: Segmentation
    surface: Surface
    scene: SurfaceScene
    endoscope: EndoscopeGeometry
    initial_pose: InitialPose
    pose: ConstrainedPose  # the initial pose with the shaft axis and the bounds
    ct_spacing_mm: tuple  # the CT's voxel size (x, y, z), the scale of the surface's own error


def frame_geometry(inputs: FrameInputs, calibration: StereoCalibration, options: BuildOptions,
                   lap=lambda name: None) -> FrameGeometry:
    """Segment the frame's CT, extract the surface, locate the endoscope, form the initial pose.

    Parameters
    ----------
    inputs : FrameInputs
        The frame's files (CT, hand edits, marks).
    calibration : StereoCalibration
        Gives the baseline that places the pinholes about the tip centre.
    options : BuildOptions
    lap : callable, optional
        Called with a stage name after each stage (the build's timings).

    Returns
    -------
    FrameGeometry
    """
    stereo = calibration.rectified
    ct = read_ct(inputs.ct)
    edits = read_edits(inputs.segmentation_edits, ct) if inputs.segmentation_edits else None
    seg = segment(ct, options.segmentation, edits)
    lap("segmentation")
    if options.surface_level_hu is None:
        surface = surface_from_segmentation(ct, seg, options.surface)
    else:
        surface = extract_surface(ct, seg.tissue, options.surface_level_hu, options.surface)
    scene = SurfaceScene(surface.vertices, surface.triangles, source=f"{inputs.ct} surface")
    lap("surface")
    endoscope = locate_endoscope(ct, seg.endoscope, seg.tissue, options.endoscope)
    if inputs.marks is not None:
        marks = read_marks(inputs.marks).check_inside(ct)
    else:
        marks = propose_marks(endoscope, baseline_mm=stereo.baseline, source=f"{inputs.ct} (proposed marks)")
        log.warning("frame %03d: no marks; camera points proposed from the tip geometry", inputs.id)
    init = initial_pose(marks)
    if options.camera_centre == "tip":
        pose = ConstrainedPose(init.cam_from_ct, endoscope.axis, options.bounds,
                               tip_centre=endoscope.tip_face_centre, baseline_mm=stereo.baseline)
    else:  # "marks"
        pose = ConstrainedPose(init.cam_from_ct, endoscope.axis, options.bounds)
    lap("endoscope and marks")
    return FrameGeometry(seg, surface, scene, endoscope, init, pose, tuple(ct.spacing))


def build_frame(inputs: FrameInputs, calibration: StereoCalibration, options: BuildOptions):
    """Run every stage on one frame.

    Returns
    -------
    frame : dataset.Frame
    result : dict
        ``consensus`` (:class:`~servct_reg.align.consensus.Consensus`), ``scene``,
        ``endoscope``, ``initial_pose``, ``alignments``, the overlay images,
        ``reference``, and the ``calibration`` and ``ct_spacing_mm`` it was built with.
    report : FrameReport
    """
    if options.alignment in ("manual", "both") and inputs.manual_alignments is None:
        raise InputError(f"frame {inputs.id}", "manual alignment asked for but the case lists no manual_alignments")
    report = FrameReport(inputs.id)
    stereo = calibration.rectified
    t = time.perf_counter()

    def lap(name):
        nonlocal t
        now = time.perf_counter()
        report.seconds[name] = round(now - t, 3)
        t = now

    geometry = frame_geometry(inputs, calibration, options, lap)
    seg, surface, scene, endoscope = geometry.segmentation, geometry.surface, geometry.scene, geometry.endoscope
    init, pose = geometry.initial_pose, geometry.pose

    left, right = read_rectified_pair(inputs, calibration)
    estimates = {name: compute_disparity(name, left, right, stereo) for name in options.estimates}
    lap("independent estimates")

    poses, costs, alignments = [], [], None
    if options.alignment in ("manual", "both"):
        manual = read_manual_alignments(inputs.manual_alignments, pose)
        pyramid = build_pyramid(left, right, stereo, (0,), options.align.photo)
        scores = [photo_score(scene, p, pyramid[0], options.align.photo) for p in manual]
        poses += manual
        costs += [s.cost for s in scores]
    if options.alignment in ("auto", "both"):
        alignments = align_multistart(scene, left, right, stereo, pose, options.align)
        poses += [a.cam_from_ct for a in alignments]
        costs += [a.cost for a in alignments]
    report.figures["alignment_source"] = options.alignment
    lap("alignment")

    best_view = scene.render_view(poses[int(np.argmin(costs))], stereo.K1, stereo.image_size)
    texture = texture_fraction(left, best_view.hit, options.align.photo)
    cons = consensus(scene, stereo, poses, costs, texture, estimates, options=options.consensus)
    ref = render_reference(scene, cons.cam_from_ct, stereo, options.reference)
    lap("averaging and reference")

    overlays = overlay_pair(scene, cons.cam_from_ct, stereo, left, right) if options.overlays else None
    report.figures.update(
        segmentation=seg.summary(),
        surface={k: v for k, v in surface.summary().items() if k != "seconds"},  # times go to timings.json
        endoscope={k: v for k, v in endoscope.to_dict().items() if k in (
            "axis", "tip_face_centre", "tip_face_normal", "radius_mm", "bevel_deg", "axis_rms_mm")},
        initial_pose={"baseline_mm": init.baseline_mm, "target_distance_mm": init.target_distance_mm,
                      "target_angle_deg": init.target_angle_deg, "proposed_marks": init.proposed},
        alignments=[{"rotation_deg": np.rad2deg(pose.params(p)[:3]).round(4).tolist(),
                     "shift_mm": round(float(pose.params(p)[3]), 4), "cost": round(float(c), 6)}
                    for p, c in zip(poses, costs)],
        consensus=cons.summary(),
        final_params={"rotation_deg": np.rad2deg(pose.params(cons.cam_from_ct)[:3]).round(4).tolist(),
                      "shift_mm": round(float(pose.params(cons.cam_from_ct)[3]), 4)},
        cam_from_ct=cons.cam_from_ct.tolist(),
        coverage=float(np.mean(np.isfinite(ref.disparity))),
        texture_fraction=texture,
    )
    log.info("frame %03d: %d/%d inlier alignments, spread %.3f px, confidence %s, shift %.2f mm",
             inputs.id, cons.inliers.sum(), len(poses), float(np.max(cons.spread_px[cons.inliers])),
             cons.confidence, report.figures["final_params"]["shift_mm"])
    frame = Frame(inputs.id, left, right, stereo, {"CT": ReferenceMaps.from_reference(ref)})
    return frame, {"consensus": cons, "scene": scene, "endoscope": endoscope, "initial_pose": init,
                   "alignments": alignments, "overlays": overlays, "reference": ref, "calibration": calibration,
                   "ct_spacing_mm": geometry.ct_spacing_mm}, report


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    paths = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for p in paths:
        with open(p, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def manifest(case: Case, options: BuildOptions) -> dict:
    """Inputs' hashes, parameters and versions (for the run's ``manifest.json``)."""
    import cv2
    import open3d
    import scipy
    import SimpleITK
    import skimage

    inputs = {"case.toml": _sha256(case.path)}
    cal = case.calibration.file or case.calibration.chessboard_dir
    inputs[str(cal.relative_to(case.folder)) if cal.is_relative_to(case.folder) else str(cal)] = _sha256(cal)
    for f in case.frames:
        for p in (f.ct, f.left, f.right, f.marks, f.segmentation_edits, f.manual_alignments):
            if p is not None:
                key = str(p.relative_to(case.folder)) if p.is_relative_to(case.folder) else str(p)
                inputs[key] = _sha256(p)
    return {
        "servct_reg": __version__,
        "python": platform.python_version(),
        "libraries": {"numpy": np.__version__, "scipy": scipy.__version__, "open3d": open3d.__version__,
                      "opencv": cv2.__version__, "SimpleITK": SimpleITK.Version_VersionString(),
                      "scikit-image": skimage.__version__},
        "case": case.name,
        "inputs_sha256": inputs,
        "options": to_jsonable(options),
    }


def build_dataset(case_paths, out, options: BuildOptions = BuildOptions(), force: bool = False) -> dict:
    """Build one SERV-CT dataset from one or more cases (paper section 2, end to end).

    Each case is one experiment folder of the dataset; frame ids are global.

    Parameters
    ----------
    case_paths : path or sequence of paths
        The cases' ``case.toml`` files.
    out : path
        Dataset folder to create (refused if it exists, unless ``force``).
    options : BuildOptions
    force : bool

    Returns
    -------
    dict
        The build report (also written to ``out/build_report.json``) with
        per-frame figures; the per-frame results (consensus, scene, ...) are under
        ``"_results"`` (not written). Timings go to ``out/timings.json``, the one
        output that is not byte-identical between runs.
    """
    if isinstance(case_paths, (str, Path)):
        case_paths = [case_paths]
    cases = [read_case(p) for p in case_paths]
    names = [c.name for c in cases]
    if len(set(names)) != len(names):
        raise InputError(cases[0].path, f"two cases have the same name: {names}")
    refuse_existing(out, force)
    t0 = time.perf_counter()
    experiments, report, timings, results = [], {"cases": []}, {"frames": {}}, {}
    for case in cases:
        calibration = load_calibration(case)
        built, frame_reports = [], []
        for inputs in case.frames:
            log.info("%s frame %03d: %s", case.name, inputs.id, inputs.ct.name)
            frame, result, fr = build_frame(inputs, calibration, case_options(case, options))
            built.append(frame)
            frame_reports.append({"id": fr.id, **fr.figures})
            timings["frames"][f"{inputs.id:03d}"] = fr.seconds
            results[inputs.id] = (case.name, result)
        experiments.append(Experiment(case.name, built))
        report["cases"].append({
            "case": case.name,
            "calibration": {"rms_stereo_px": calibration.rms_stereo, "row_error_rms_px": calibration.row_error_rms,
                            "f_px": calibration.rectified.f, "baseline_mm": calibration.rectified.baseline},
            "frames": frame_reports,
        })
    manifests = [manifest(c, options) for c in cases]
    timings["total_seconds"] = round(time.perf_counter() - t0, 2)

    def extras(tmp: Path):
        for fid, (exp, result) in results.items():
            cons = result["consensus"]
            name = f"{fid:03d}"
            # Standard deviations across the inlier alignments, in the dataset's 16-bit
            # scaling (x256): DisparityStd in px, DepthStd in mm; 0 = undefined.
            for kind, values in (("DisparityStd", cons.disparity_std), ("DepthStd", cons.depth_std)):
                encoded, _ = pngio.encode_subpixel(values)
                pngio.write_uint16(tmp / UNCERTAINTY_DIR / exp / kind / f"{name}.png", encoded)
            if result["overlays"] is not None:
                blended, edges = result["overlays"]
                pngio.write_bgr8(tmp / OVERLAY_DIR / exp / f"{name}_blend.png", blended)
                pngio.write_bgr8(tmp / OVERLAY_DIR / exp / f"{name}_edges.png", edges)
        (tmp / "build_report.json").write_text(json.dumps(to_jsonable(report), indent=2) + "\n", encoding="utf-8")
        (tmp / "manifest.json").write_text(json.dumps(to_jsonable(manifests), indent=2) + "\n", encoding="utf-8")
        (tmp / "timings.json").write_text(json.dumps(timings, indent=2) + "\n", encoding="utf-8")

    write_dataset(out, experiments, naming=options.naming, force=force, extras=extras)
    report["_results"] = results
    return report

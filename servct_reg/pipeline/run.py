"""Cases -> one SERV-CT dataset (paper section 2 end to end): :func:`build_dataset`."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

from ..calibration import StereoCalibration
from ..case import read_case
from ..dataset import Experiment, write_dataset
from ..errors import InputError
from ..outputs import prepare_output
from ..provenance import case_inputs, manifest
from ..scan.io import read_scan
from .extras import frame_confident, write_json, write_overlays, write_scan_residuals, write_uncertainty
from .frame import FrameResult, build_frame
from .inputs import check_image_sizes, check_inputs, check_scan_units, load_calibration, scan_landmark_pairs
from .options import BuildOptions, case_options

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class CaseResult:
    """One case (one experiment folder of the dataset) as built."""

    name: str
    calibration: StereoCalibration
    frames: tuple  # of FrameResult, in frame-id order
    scan: object = None  # the case's ScanMesh (its own frame), or None


@dataclass(frozen=True, eq=False)
class BuildResult:
    """What :func:`build_dataset` built.

    Attributes
    ----------
    out : Path
        The dataset folder written.
    cases : tuple of CaseResult
    report : dict
        The content of ``out/build_report.json``.
    timings : dict
        The content of ``out/timings.json`` (the one output that differs between runs).
    """

    out: Path
    cases: tuple
    report: dict
    timings: dict

    def frame(self, frame_id: int) -> FrameResult:
        """The result of the frame with this (global) id."""
        for case in self.cases:
            for result in case.frames:
                if result.id == frame_id:
                    return result
        raise KeyError(frame_id)


def _read_cases(case_paths) -> list:
    if isinstance(case_paths, (str, Path)):
        case_paths = [case_paths]
    cases = [read_case(p) for p in case_paths]
    names = [c.name for c in cases]
    if len(set(names)) != len(names):
        raise InputError(cases[0].path, f"two cases have the same name: {names}")
    return cases


def _case_report(case: CaseResult) -> dict:
    cal = case.calibration
    return {
        "case": case.name,
        "calibration": {"rms_stereo_px": cal.rms_stereo, "row_error_rms_px": cal.row_error_rms,
                        "f_px": cal.rectified.f, "baseline_mm": cal.rectified.baseline},
        "frames": [{"id": r.id, **r.figures} for r in case.frames],
    }


def build_dataset(case_paths, out, options: BuildOptions | None = None, force: bool = False) -> BuildResult:
    """Build one SERV-CT dataset from one or more cases (paper section 2, end to end).

    Each case is one experiment folder of the dataset; frame ids are global.
    Before any work the output's place is checked (never over, inside or around
    an input; its parent writable) and every frame's inputs are read or checked
    (:func:`~servct_reg.pipeline.check_inputs`); each calibration is checked
    against its case's images before any CT is read.

    Parameters
    ----------
    case_paths : path or sequence of paths
        The cases' ``case.toml`` files.
    out : path
        Dataset folder to create (refused if it exists, unless ``force``).
    options : BuildOptions, optional
        Default: ``BuildOptions()``, the paper's settings.
    force : bool

    Returns
    -------
    BuildResult
        The per-frame results and the report written to ``out/build_report.json``.
        Timings go to ``out/timings.json``, the one output that is not
        byte-identical between runs.
    """
    t0 = time.perf_counter()
    options = BuildOptions() if options is None else options
    cases = _read_cases(case_paths)
    sources = [p for case in cases for p in case_inputs(case)]  # never written over, even with force
    prepare_output(out, inputs=sources, force=force)
    sizes = check_inputs(cases, options)
    case_opts = [case_options(case, options) for case in cases]  # a case's refusals before any work
    scans = [read_scan(case.scan) if case.scan is not None else None for case in cases]  # before any CT work
    for case, scan in zip(cases, scans):
        if scan is not None:
            check_scan_units(case, scan)
    calibrations = [load_calibration(case) for case in cases]
    for case, calibration in zip(cases, calibrations):
        check_image_sizes(case, sizes[case.name], calibration)

    built, confident = [], {}
    for case, calibration, scan, opts in zip(cases, calibrations, scans, case_opts):
        frames = []
        for inputs in case.frames:
            log.info("%s frame %03d: %s", case.name, inputs.id, inputs.ct.name)
            result = build_frame(inputs, calibration, opts, scan=scan,
                                 scan_landmarks=scan_landmark_pairs(case, inputs))
            # The confident mask from the DisparityStd the dataset gets; its share goes in the report.
            confident[result.id] = frame_confident(result, opts.confident_max_std_px)
            frames.append(result)
        built.append(CaseResult(case.name, calibration, tuple(frames), scan))
    report = {"cases": [_case_report(c) for c in built]}
    manifests = [manifest(c, options) for c in cases]
    timings = {"frames": {f"{r.id:03d}": r.seconds for c in built for r in c.frames},
               "total_seconds": round(time.perf_counter() - t0, 2)}

    def extras(tmp: Path):
        for case in built:
            for result in case.frames:
                write_uncertainty(tmp, case.name, result, confident[result.id])
                write_overlays(tmp, case.name, result)
                write_scan_residuals(tmp, case.name, result, case.scan)
        write_json(tmp / "build_report.json", report)
        write_json(tmp / "manifest.json", manifests)
        write_json(tmp / "timings.json", timings)

    experiments = [Experiment(c.name, [r.frame for r in c.frames]) for c in built]
    write_dataset(out, experiments, naming=options.naming, force=force, extras=extras, inputs=sources)
    return BuildResult(Path(out), tuple(built), report, timings)

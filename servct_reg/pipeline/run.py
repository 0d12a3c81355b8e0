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
from ..progress import BuildProgress
from .extras import frame_confident, write_json, write_overlays, write_scan_residuals, write_uncertainty
from .frame import FrameResult
from .inputs import (
    check_image_sizes,
    check_inputs,
    check_scan_units,
    load_calibration,
    load_scan,
    scan_landmark_pairs,
)
from .options import BuildOptions, case_options
from .parallel import ExecutionOptions, FrameTask, run_frames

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
    failures : tuple of FrameFailed
        The frames that failed (only with ``ExecutionOptions(keep_going=True)``;
        also listed in the report's ``failed_frames``).
    """

    out: Path
    cases: tuple
    report: dict
    timings: dict
    failures: tuple = ()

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


def build_dataset(case_paths, out, options: BuildOptions | None = None, force: bool = False, *,
                  execution: ExecutionOptions | None = None, cache=None) -> BuildResult:
    """Build one SERV-CT dataset from one or more cases (paper section 2, end to end).

    Each case is one experiment folder of the dataset; frame ids are global.
    Before any work the output's place is checked (never over, inside or around
    an input; its parent writable) and every frame's inputs are read or checked
    (:func:`~servct_reg.pipeline.check_inputs`); each calibration is checked
    against its case's images before any CT is read. The frames then run as
    tasks (:func:`~servct_reg.pipeline.parallel.run_frames`: in this process or
    on Dask workers; the same bytes either way) and the dataset is written once
    they all succeeded.

    Parameters
    ----------
    case_paths : path or sequence of paths
        The cases' ``case.toml`` files.
    out : path
        Dataset folder to create (refused if it exists, unless ``force``).
    options : BuildOptions, optional
        Default: ``BuildOptions()``, the paper's settings.
    force : bool
    execution : ExecutionOptions, optional
        Where the frames run, whether failures stop the build, progress display.
        Default: in-process, frame after frame, stop at the first failure.
    cache : StageCache, optional
        Reuse the stages a previous build computed from the same inputs,
        options and source (:mod:`servct_reg.cache`); None: compute everything.

    Returns
    -------
    BuildResult
        The per-frame results and the report written to ``out/build_report.json``.
        Timings go to ``out/timings.json``, the one output that is not
        byte-identical between runs.

    Raises
    ------
    FrameFailed
        A frame failed (its name first in the message); nothing is written
        unless ``execution.keep_going``. With ``keep_going`` the others are
        written and the failures returned; all frames failing is still an error.
    """
    t0 = time.perf_counter()
    options = BuildOptions() if options is None else options
    execution = ExecutionOptions() if execution is None else execution
    cases = _read_cases(case_paths)
    sources = [p for case in cases for p in case_inputs(case)]  # never written over, even with force
    prepare_output(out, inputs=sources, force=force)
    sizes = check_inputs(cases, options)
    case_opts = [case_options(case, options) for case in cases]  # a case's refusals before any work
    scans = [load_scan(case, cache=cache) for case in cases]  # before any CT work
    for case, scan in zip(cases, scans):
        if scan is not None:
            check_scan_units(case, scan)
    calibrations = [load_calibration(case, cache=cache) for case in cases]
    for case, calibration in zip(cases, calibrations):
        check_image_sizes(case, sizes[case.name], calibration)

    tasks = [FrameTask(case.name, inputs, calibration, opts, scan, scan_landmark_pairs(case, inputs))
             for case, calibration, scan, opts in zip(cases, calibrations, scans, case_opts)
             for inputs in case.frames]
    starts = options.align.n_starts if options.alignment in ("auto", "both") else 0
    progress = None
    if execution.progress != "off":
        progress = BuildProgress(len(tasks), starts, execution.progress)
    try:
        results, failures = run_frames(tasks, execution, cache, progress)
    finally:
        if progress is not None:
            progress.close()
    if not results:
        raise failures[0]  # keep_going, and nothing to keep

    built, confident = [], {}
    for case, calibration, scan in zip(cases, calibrations, scans):
        frames = []
        for task in tasks:
            result = results.get(task.label) if task.case == case.name else None
            if result is None:
                continue
            # The confident mask from the DisparityStd the dataset gets; its share goes in the report.
            confident[result.id] = frame_confident(result, task.options.confident_max_std_px)
            frames.append(result)
        if frames:
            built.append(CaseResult(case.name, calibration, tuple(frames), scan))
    report = {"cases": [_case_report(c) for c in built]}
    if failures:
        report["failed_frames"] = [{"frame": f.label, "error": f.problem} for f in failures]
    manifests = [manifest(c, options) for c in cases]
    timings = {"frames": {f"{r.id:03d}": r.seconds for c in built for r in c.frames},
               "total_seconds": round(time.perf_counter() - t0, 2),
               "execution": {"jobs": execution.jobs, "scheduler": execution.scheduler}}
    if cache is not None:
        for c in built:  # the frames' lookups, made here or in worker processes on copies of the cache
            for r in c.frames:
                cache.merge(r.cache_record)
        timings["cache"] = cache.summary()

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
    return BuildResult(Path(out), tuple(built), report, timings, tuple(failures))

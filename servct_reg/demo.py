"""The end-to-end demonstration: phantom -> dataset -> baselines -> evaluation.

What ``make demo`` runs (``servct-reg demo``): it generates the digital-twin
phantom for both experiments, builds the SERV-CT dataset from the phantom's case
folders exactly as from a user's (calibration from the chessboards, CT
segmentation with the hand edits, endoscope and marks, automatic constrained
alignment, averaging, reference maps), scores that reference against the
phantom's truth, runs the two stereo baselines on the dataset, and prints the
paper's evaluation table.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from . import frames, optioncheck
from .jsonio import to_jsonable
from .align.optimise import AlignOptions
from .baselines import write_baseline
from .case import read_case
from .evaluate import DISPARITY, evaluate_dataset
from .outputs import atomic_dir
from .phantom.generate import PRESETS, PhantomOptions, generate_phantom
from .phantom.scoring import reference_error, scoring_mask, true_maps
from .phantom.truth import load_truth
from .pipeline import BuildOptions, ExecutionOptions, build_dataset
from .pipeline.extras import confident_mask, reference_valid
from .reference import near_depth_edges, render_reference
from .report import write_report
from .scan.register import rotation_angle_deg

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoOptions:
    """What ``servct-reg demo`` runs: frames per experiment, phantom preset, starts, seed."""

    frames: int = 2  # per experiment
    preset: str = "small"
    starts: int = 3
    seed: int = 0
    jobs: int = 1  # frames built in parallel (a local Dask cluster when > 1; docs/scale.md)

    def __post_init__(self):
        # Checked before minutes of phantom generation, not after.
        optioncheck.integer("frames", self.frames, minimum=1)
        optioncheck.choice("preset", self.preset, tuple(PRESETS))
        optioncheck.integer("starts", self.starts, minimum=1)
        optioncheck.integer("seed", self.seed, minimum=0)
        optioncheck.integer("jobs", self.jobs, minimum=1)

    def build_options(self) -> BuildOptions:
        return replace(BuildOptions(), align=replace(AlignOptions(), n_starts=self.starts, seed=self.seed))


def reference_accuracy(case, build, truth) -> list:
    """Per-frame error of the built reference against the phantom's truth.

    Parameters
    ----------
    case : Case
        One of the built cases.
    build : BuildResult
        What :func:`~servct_reg.pipeline.build_dataset` returned: each frame's
        result holds the calibration and CT spacing it was built with, so
        nothing is recomputed here.
    truth : servct_reg.phantom.truth.Truth
        The case's phantom truth.
    """
    rows = []
    for inputs in case.frames:
        result = build.frame(inputs.id)
        calibration = result.calibration
        ft = truth.frame(inputs.id)
        true_scene = ft.surface().scene(source=str(ft.surface_path))
        tm = true_maps(truth, ft, calibration, true_scene)
        true_pose = frames.rigid(calibration.R1, np.zeros(3)) @ ft.left_raw_from_ct
        voxel = max(result.ct_spacing_mm)
        mask = scoring_mask(result.scene, true_pose, calibration.rectified, tm, voxel)
        ref = result.reference
        scored = reference_error(ref.disparity, ref.depth_left, ref.occlusion_left, tm, mask)
        everywhere = reference_error(ref.disparity, ref.depth_left, ref.occlusion_left, tm)
        init = render_reference(result.scene, result.initial_pose.cam_from_ct, calibration.rectified)
        start = reference_error(init.disparity, init.depth_left, init.occlusion_left, tm, mask)
        cons = result.consensus
        smooth = ~near_depth_edges(tm.depth, 2)  # more than 2 px from a true depth discontinuity
        # The floor: the TRUE surface at the built pose (the pose's share of the error).
        floor = render_reference(true_scene, cons.cam_from_ct, calibration.rectified)
        extra = {"away_from_edges": _figures(reference_error(ref.disparity, ref.depth_left, ref.occlusion_left,
                                                             tm, smooth)),
                 "floor_whole_image": _figures(reference_error(floor.disparity, floor.depth_left,
                                                               floor.occlusion_left, tm)),
                 "floor_away_from_edges": _figures(reference_error(floor.disparity, floor.depth_left,
                                                                   floor.occlusion_left, tm, smooth))}
        if result.uncertainty is not None:
            extra["uncertainty"] = uncertainty_calibration(ref, result.uncertainty.disparity_std, tm)
            max_std = result.figures.get("confident", {}).get("max_std_px")
            if max_std is not None:
                kept = confident_mask(ref.occlusion_left, ref.disparity, result.uncertainty.disparity_std, max_std)
                extra["confident"] = {**_figures(reference_error(ref.disparity, ref.depth_left, ref.occlusion_left,
                                                                 tm, kept)),
                                      "kept_fraction": result.figures["confident"]["kept_fraction"]}
        rows.append({"id": inputs.id, "experiment": case.name, "rms_disparity_px": scored.rms_disparity_px,
                     "rms_depth_mm": scored.rms_depth_mm, "all_rms_disparity_px": everywhere.rms_disparity_px,
                     "scored_fraction": scored.n_pixels / max(everywhere.n_pixels, 1),
                     "initial_rms_disparity_px": start.rms_disparity_px,
                     "confidence": cons.confidence, "spread_px": float(np.max(cons.spread_px[cons.inliers])),
                     "whole_image": _figures(everywhere), "pose_only": _figures(scored),
                     "initial_pose": _figures(start), **extra})
        if result.reference_rgb is not None:  # the scan's reference, against the same truth
            rgb = result.reference_rgb
            rows[-1]["rgb_whole_image"] = _figures(reference_error(rgb.disparity, rgb.depth_left,
                                                                   rgb.occlusion_left, tm))
            rows[-1]["texture"] = result.texture.summary()
            ct_from_scan = result.scan.registration.ct_from_scan
            rows[-1]["scan_registration"] = scan_registration_error(ct_from_scan, ft.ct_from_scan,
                                                                    result.scan.scan_in_ct.vertices)
    return rows


def uncertainty_calibration(ref, disparity_std, truth_maps) -> dict:
    """How the reference's DisparityStd predicts its error against the truth, over every
    pixel valid in both: the shares with ``|error| <= sigma`` and ``<= 2 sigma`` (68 % and
    95 % for a calibrated Gaussian), the median ratio ``|error| / sigma`` and the sigma's
    median."""
    ok = (reference_valid(ref.occlusion_left, ref.disparity) & np.isfinite(truth_maps.disparity)
          & np.isfinite(disparity_std))
    if not ok.any():
        return {"n_pixels": 0}
    err = np.abs(ref.disparity[ok] - truth_maps.disparity[ok])
    sigma = disparity_std[ok]
    return {"within_1_sigma": float(np.mean(err <= sigma)), "within_2_sigma": float(np.mean(err <= 2 * sigma)),
            "median_error_over_sigma": float(np.median(err / np.maximum(sigma, 1e-12))),
            "sigma_px_median": float(np.median(sigma)), "n_pixels": int(ok.sum())}


def scan_registration_error(ct_from_scan, true_ct_from_scan, scan_in_ct_vertices) -> dict:
    """RMS over the scan's vertices (mm) and rotation (degrees) of a registration against the truth."""
    true_points = frames.apply(true_ct_from_scan @ frames.invert(ct_from_scan), scan_in_ct_vertices)
    rms = float(np.sqrt(np.mean(np.sum((true_points - scan_in_ct_vertices) ** 2, axis=1))))
    return {"rms_mm": rms, "rotation_deg": rotation_angle_deg(ct_from_scan, true_ct_from_scan)}


def _figures(error) -> dict:
    return {"median_abs_disparity_px": error.median_abs_disparity_px, "bad1_pct": error.bad1_pct,
            "bad3_pct": error.bad3_pct, "rms_disparity_px": error.rms_disparity_px,
            "rms_depth_mm": error.rms_depth_mm, "n_pixels": error.n_pixels}


TRUTH_ERROR_KEYS = ("whole_image", "away_from_edges", "pose_only", "initial_pose", "floor_whole_image",
                    "floor_away_from_edges", "uncertainty", "confident", "rgb_whole_image", "scan_registration",
                    "texture")


def truth_error_document(rows) -> dict:
    """``truth_error.json``: each frame's reference against the phantom's truth.

    Written by the demo beside the dataset (the build itself never reads truth):
    ``whole_image`` over every pixel valid (black) in both the reference and the
    truth; ``away_from_edges`` on those more than 2 px from a depth discontinuity of
    the truth; ``floor_whole_image`` / ``floor_away_from_edges`` the same for the TRUE
    surface rendered at the built pose (the pose's share of the error; the rest is
    the CT surface's); ``pose_only`` on the scored pixels (the CT surface within a
    voxel of the true surface, away from depth edges); ``initial_pose`` the same at
    the pose from the clicked marks; ``uncertainty`` how the written DisparityStd
    predicts the error (shares within one and two sigma); ``confident`` the figures
    on the pixels the confident mask keeps, and its share of the valid ones. With a
    textured scan (Experiment 2): ``rgb_whole_image`` for Reference_RGB,
    ``scan_registration`` (``ct_from_scan`` against the truth) and ``texture``
    (whether the alignment used the scan's texture).
    """
    return {"meaning": "reference maps against the phantom's truth, per frame",
            "frames": {f"{r['id']:03d}": {"experiment": r["experiment"], "confidence": r["confidence"],
                                          **{k: r[k] for k in TRUTH_ERROR_KEYS if k in r}}
                       for r in rows}}


def whole_image_lines(rows) -> list:
    """The demo's table of the reference over the whole image against the truth."""
    lines = ["The reference over the whole image against the truth (every pixel valid in both; 'away': more than",
             "2 px from a true depth edge; 'floor': the TRUE surface at the built pose, the pose's share; sigma:",
             "the written DisparityStd; 'confident': the pixels Uncertainty/.../Confident keeps):",
             f"{'frame':>6} {'median px':>9} {'Bad3 %':>6} {'RMS px':>6} {'away RMS':>8} {'away Bad3':>9} "
             f"{'floor med':>9} {'in 1 sigma':>10} {'in 2 sigma':>10} {'confident':>9} {'conf Bad3':>9}"]
    for r in rows:
        w, a, f = r["whole_image"], r["away_from_edges"], r["floor_whole_image"]
        u, c = r.get("uncertainty", {}), r.get("confident", {})
        lines.append(f"{r['id']:03d}".rjust(6) + f" {w['median_abs_disparity_px']:>9.3f} {w['bad3_pct']:>6.2f} "
                     f"{w['rms_disparity_px']:>6.2f} {a['rms_disparity_px']:>8.2f} {a['bad3_pct']:>9.2f} "
                     f"{f['median_abs_disparity_px']:>9.3f} {100 * u.get('within_1_sigma', np.nan):>9.0f}% "
                     f"{100 * u.get('within_2_sigma', np.nan):>9.1f}% {100 * c.get('kept_fraction', np.nan):>8.1f}% "
                     f"{c.get('bad3_pct', np.nan):>9.2f}")
    return lines


def run_demo(out, options: DemoOptions = DemoOptions(), force: bool = False, cache=None,
             progress: str = "off") -> str:
    """Run the demonstration into ``out`` and return the printed report.

    ``cache`` (a :class:`~servct_reg.cache.StageCache`) lets a rerun reuse the
    build's stages (the phantom is the same bytes for the same options);
    ``progress`` is the build's :class:`~servct_reg.progress.BuildProgress` mode.
    The QA report goes to ``out/dataset/report/index.html``.
    """
    out = Path(out)
    build = options.build_options()  # every option checked before the phantoms are made
    lines = []
    t0 = time.perf_counter()
    with atomic_dir(out, force=force) as tmp:
        cases, truths = [], []
        for experiment in (1, 2):
            log.info("demo: phantom for Experiment %d (%s preset, %d frames)", experiment, options.preset,
                     options.frames)
            result = generate_phantom(tmp / f"phantom_expt{experiment}", PhantomOptions(
                experiment=experiment, frames=options.frames, seed=options.seed, preset=options.preset))
            cases.append(result.case_path)
            truths.append(result.truth_dir)
        # Experiment 2's ids must follow Experiment 1's (ids are global in SERV-CT).
        built = build_dataset(cases, tmp / "dataset", build, cache=cache,
                              execution=ExecutionOptions(jobs=options.jobs, progress=progress))

        accuracy = []
        for case_path, truth_dir in zip(cases, truths):
            accuracy += reference_accuracy(read_case(case_path), built, load_truth(truth_dir))
        lines.append("Reference built from the phantom's case folders, against the phantom's truth")
        lines.append("(scored where the CT surface is within a voxel of the true surface, away from depth edges;")
        lines.append(" 'marks px' is the initial pose from the clicked marks, 'all px' every valid pixel):")
        lines.append(f"{'frame':>6} {'experiment':<13} {'marks px':>8} {'RMS disp px':>11} {'RMS depth mm':>12} "
                     f"{'all px':>7} {'scored':>6} {'spread px':>9}  confidence")
        for r in accuracy:
            lines.append(f"{r['id']:03d}".rjust(6) + f" {r['experiment']:<13} {r['initial_rms_disparity_px']:>8.2f} "
                         f"{r['rms_disparity_px']:>11.3f} "
                         f"{r['rms_depth_mm']:>12.3f} {r['all_rms_disparity_px']:>7.2f} {r['scored_fraction']:>6.0%} "
                         f"{r['spread_px']:>9.3f}  {r['confidence']}")
        good = [r for r in accuracy if r["confidence"] == "high"]
        if good:
            lines.append(f"median over high-confidence frames: "
                         f"{np.median([r['rms_disparity_px'] for r in good]):.3f} px, "
                         f"{np.median([r['rms_depth_mm'] for r in good]):.3f} mm")
        rgb_rows = [r for r in accuracy if "rgb_whole_image" in r]
        if rgb_rows:
            lines.append("")
            lines.append("Reference_RGB (the registered scan) against the truth, every valid pixel, "
                         "beside Reference_CT:")
            lines.append(f"{'frame':>6} {'scan RMS mm':>11} {'scan rot deg':>12} {'texture':>7} "
                         f"{'CT median px':>12} {'CT RMS px':>9} {'RGB median px':>13} {'RGB RMS px':>10} "
                         f"{'RGB Bad3 %':>10}")
            for r in rgb_rows:
                ct, rgb, reg = r["whole_image"], r["rgb_whole_image"], r["scan_registration"]
                lines.append(f"{r['id']:03d}".rjust(6) + f" {reg['rms_mm']:>11.3f} {reg['rotation_deg']:>12.3f} "
                             f"{'on' if r['texture']['used'] else 'off':>7} "
                             f"{ct['median_abs_disparity_px']:>12.3f} {ct['rms_disparity_px']:>9.3f} "
                             f"{rgb['median_abs_disparity_px']:>13.3f} {rgb['rms_disparity_px']:>10.3f} "
                             f"{rgb['bad3_pct']:>10.2f}")
        lines.append("")
        lines += whole_image_lines(accuracy)
        lines.append("")
        (tmp / "truth_error.json").write_text(json.dumps(to_jsonable(truth_error_document(accuracy)), indent=2)
                                              + "\n", encoding="utf-8")

        for method in ("sgbm", "quasidense"):
            write_baseline(tmp / "dataset", tmp / "estimates" / method, method)
            evaluation = evaluate_dataset(tmp / "dataset", tmp / "estimates" / method, DISPARITY)
            evaluation.write(tmp / "evaluation" / method)
            lines.append(f"Baseline {method} against the built reference (paper Tables 2-4 layout):")
            lines.append(evaluation.text_table())
        write_report(tmp / "dataset", [tmp / "estimates" / m for m in ("sgbm", "quasidense")],
                     truth_error=tmp / "truth_error.json")
        lines.append(f"QA report: {out / 'dataset' / 'report' / 'index.html'}")
        lines.append(f"total {time.perf_counter() - t0:.0f} s; outputs in {out}")
        text = "\n".join(lines) + "\n"
        (tmp / "demo_report.txt").write_text(text, encoding="utf-8")
    return text

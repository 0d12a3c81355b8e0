"""Benchmark: the 6-start alignment of one full-preset phantom frame, with and without the scan's texture.

Times the default multi-start set (``AlignOptions()``: Nelder-Mead at 1/8 and 1/4
resolution, each level ending once its simplex is small, then the Gauss-Newton
finish at 1/2 and 1/1 with analytic derivatives and a line search; with texture
the finish is Gauss-Newton on the stereo and texture residuals together) beside
the previous search measured in the same run (``AlignOptions.classic()``:
Nelder-Mead also at 1/2 resolution, every level to its budget, finite-difference
derivatives; with texture a Nelder-Mead finish at 1/2 and 1/1), alternating the
two so that both see the same load. Each run is scored against the phantom's
truth beside its time: the pose error of the pooled pose (the consensus's cost
rule and mean; no independent estimates here) against the true pose, the
reference's disparity error over every valid pixel (median, RMS, Bad3) and on the
pixels the alignment can be held to (pose-only RMS: the CT surface within a voxel
of the true one, away from depth edges). Also the rays cast per start at each
pyramid level, what the time goes to whatever the machine's load.

The frame: Experiment 2 (the one with a textured scan), seed 0, its first frame
(the bare kidney), generated here on the full preset (about 5 minutes), or
``--phantom DIR`` (a folder written by ``servct-reg phantom``, its case/ and
truth/) and ``--frame N``. ``--table FILE`` also writes the table docs/alignment.md
shows (for ``benchmarks/run.py --docs``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from servct_reg import frames
from servct_reg.align.consensus import consensus
from servct_reg.align.optimise import AlignOptions, align_multistart
from servct_reg.case import read_case
from servct_reg.phantom.generate import PhantomOptions, generate_phantom
from servct_reg.phantom.scoring import reference_error, scoring_mask, true_maps
from servct_reg.phantom.truth import TRUTH_FILE, load_truth
from servct_reg.pipeline import BuildOptions, case_options, frame_geometry, load_calibration, read_rectified_pair
from servct_reg.pipeline.inputs import scan_landmark_pairs
from servct_reg.pipeline.scan_stage import scan_stage
from servct_reg.reference import render_reference
from servct_reg.scan.io import read_scan


class Frame:
    """One phantom frame ready to align, with its truth."""

    def __init__(self, phantom: Path, frame_id: int | None):
        case = read_case(phantom / "case" / "case.toml")
        truth = load_truth(phantom / "truth")
        inputs = case.frames[0] if frame_id is None else next(f for f in case.frames if f.id == frame_id)
        calibration = load_calibration(case)
        options = case_options(case, BuildOptions())
        geometry = frame_geometry(inputs, calibration, options)
        self.id = inputs.id
        self.scene, self.pose, self.stereo = geometry.scene, geometry.pose, calibration.rectified
        self.left, self.right = read_rectified_pair(inputs, calibration)
        self.target = None
        if case.scan is not None:
            stage = scan_stage(read_scan(case.scan), geometry, options.registration, options.texture_options,
                               scan_landmark_pairs(case, inputs))
            self.target = stage.target
        ft = truth.frame(inputs.id)
        self.truth_maps = true_maps(truth, ft, calibration)
        self.true_pose = frames.rigid(calibration.R1, np.zeros(3)) @ ft.left_raw_from_ct
        self.mask = scoring_mask(self.scene, self.true_pose, self.stereo, self.truth_maps,
                                 max(geometry.ct_spacing_mm))
        self.n_triangles = self.scene.n_triangles
        g = json.loads((phantom / "truth" / TRUTH_FILE).read_text(encoding="utf-8"))["generator"]
        self.source = f"a {g['preset']}-preset Experiment {g['experiment']} phantom (seed {g['seed']})"


def measure(frame: Frame, options: AlignOptions, texture: bool) -> dict:
    """One multi-start set: its time, rays, and its pooled pose scored against the truth."""
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    # as the build runs them: as many starts at once as the machine has ray-casting threads
    starts = align_multistart(frame.scene, frame.left, frame.right, frame.stereo, frame.pose, options,
                              texture=frame.target if texture else None, workers=o3d.utility.get_max_threads())
    seconds = time.perf_counter() - t0
    costs = [a.cost if a.objective is None else a.objective for a in starts]
    cons = consensus(frame.scene, frame.stereo, [a.cam_from_ct for a in starts], costs)
    ref = render_reference(frame.scene, cons.cam_from_ct, frame.stereo)
    whole = reference_error(ref.disparity, ref.depth_left, ref.occlusion_left, frame.truth_maps)
    held = reference_error(ref.disparity, ref.depth_left, ref.occlusion_left, frame.truth_maps, frame.mask)
    error = frame.pose.params(cons.cam_from_ct) - frame.pose.params(frame.true_pose)
    levels = sorted({lv for a in starts for lv in a.level_rays}, reverse=True)
    return {"seconds": seconds, "per_start": statistics.median(a.seconds for a in starts),
            "render_share": sum(a.render_seconds for a in starts) / sum(a.seconds for a in starts),
            "rays": statistics.median(a.rays for a in starts),
            "level_rays": {lv: statistics.median(a.level_rays.get(lv, 0) for a in starts) for lv in levels},
            "n": len(starts), "rotation_deg": float(np.rad2deg(np.abs(error[:3])).max()),
            "shift_mm": float(abs(error[3])), "pose_only_rms": held.rms_disparity_px,
            "median": whole.median_abs_disparity_px, "rms": whole.rms_disparity_px, "bad3": whole.bad3_pct,
            "spread": float(np.max(cons.spread_px[cons.inliers])), "load": (load, os.getloadavg()[0])}


def _scale(level) -> str:
    return "1/1" if level == 0 else f"1/{2 ** level}"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--phantom", type=Path, help="a phantom folder (case/ and truth/) instead of a new one")
    parser.add_argument("--frame", type=int, help="the frame's id (default: the case's first)")
    parser.add_argument("--starts", type=int, default=6)
    parser.add_argument("--no-texture", action="store_true", help="only the runs without the scan's texture")
    parser.add_argument("--table", type=Path, help="also write the docs' table (Markdown) to this file")
    parser.add_argument("--summary", type=Path, help="also write the speed target's rows as JSON to this file")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        phantom = args.phantom
        if phantom is None:
            phantom = generate_phantom(Path(tmp) / "phantom", PhantomOptions(experiment=2, frames=1, seed=0,
                                                                           preset="full")).root
        frame = Frame(phantom, args.frame)
    # the default; the set ending once 3 starts agree (AlignOptions.stop_agreeing, off by default); the classic search
    searches = {"default": AlignOptions(n_starts=args.starts),
                "default, stop at 3 agreeing": AlignOptions(n_starts=args.starts, stop_agreeing=3),
                "classic": AlignOptions.classic(n_starts=args.starts)}
    cases = [False] + ([True] if frame.target is not None and not args.no_texture else [])
    results = {}
    for texture in cases:
        for name, options in searches.items():  # the searches back to back: the same load
            results[texture, name] = measure(frame, options, texture)
            r = results[texture, name]
            print(f"# texture {'on' if texture else 'off'}, {name}: {r['seconds']:.1f} s, {r['n']} starts, "
                  f"{r['rays'] / 1e6:.1f} M rays per start, load {r['load'][0]:.1f}-{r['load'][1]:.1f}", flush=True)
    lines = [f"| texture | search | the {args.starts}-start set s (starts run) | per start s (median) "
             "| rays per start (M): by level | share rendering "
             "| rotation error deg | shift error mm | pose-only RMS px | whole image: median px | RMS px | Bad3 % "
             "| spread px |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for (texture, name), r in results.items():
        by_level = ", ".join(f"{_scale(lv)} {n / 1e6:.1f}" for lv, n in r["level_rays"].items())
        lines.append(f"| {'on' if texture else 'off'} | {name} | {r['seconds']:.1f} ({r['n']}) | {r['per_start']:.2f} "
                     f"| {r['rays'] / 1e6:.1f}: {by_level} | {100 * r['render_share']:.0f} % | {r['rotation_deg']:.3f} "
                     f"| {r['shift_mm']:.3f} | {r['pose_only_rms']:.3f} | {r['median']:.3f} | {r['rms']:.2f} "
                     f"| {r['bad3']:.2f} | {r['spread']:.3f} |")
    loads = [x for r in results.values() for x in r["load"]]
    def ratio(t, key):
        return results[t, "classic"][key] / results[t, "default"][key]

    ratios = "; ".join(f"texture {'on' if t else 'off'}: {ratio(t, 'seconds'):.1f}x faster, "
                       f"{ratio(t, 'rays'):.1f}x fewer rays" for t in cases)
    table = "\n".join(lines) + (
        f"\n\nFrame {frame.id:03d} of {frame.source}, 720x576, "
        f"{frame.n_triangles:,} triangles, {args.starts} starts; the default search against the classic one: "
        f"{ratios}. Rotation error: the largest of the three axes; errors of the pooled pose (the "
        f"consensus's cost rule and mean). Load average {min(loads):.1f}-{max(loads):.1f} on {os.cpu_count()} CPUs "
        f"during the runs.")
    print(table)
    if args.table:
        args.table.write_text(table + "\n", encoding="utf-8")
    if args.summary:
        early = "default, stop at 3 agreeing"
        rows = [{"target": f"{args.starts}-start alignment, texture {'on' if t else 'off'}",
                 "measured_s": round(results[t, "default"]["seconds"], 1), "bound_s": 20 if t == cases[-1] else None,
                 "beside": f"classic search {results[t, 'classic']['seconds']:.1f} s ({ratio(t, 'seconds'):.1f}x); "
                           f"whole-image median {results[t, 'default']['median']:.3f} px "
                           f"(classic {results[t, 'classic']['median']:.3f}), RMS {results[t, 'default']['rms']:.2f} "
                           f"({results[t, 'classic']['rms']:.2f}); stopping once 3 agree "
                           f"{results[t, early]['seconds']:.1f} s ({results[t, early]['n']} starts), median "
                           f"{results[t, early]['median']:.3f} px, RMS {results[t, early]['rms']:.2f}"}
                for t in cases]
        args.summary.write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark: constrained alignment of one phantom frame at full resolution.

Times one alignment (the pyramid 1/8 -> 1/1 with the default budget) and the
default multi-start set, on a small-preset phantom frame generated here, and
splits the time between rendering the CT surface and scoring the
photo-consistency. The alternative measured in the same run is a single-level
search at full resolution only (no pyramid), with the same evaluation budget as
the pyramid's full-resolution level plus all the coarse levels' evaluations.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from servct_reg.align.optimise import AlignOptions, align_once, start_points
from servct_reg.align.photo import build_pyramid
from servct_reg.case import read_case
from servct_reg.ct.endoscope import locate_endoscope
from servct_reg.ct.io import read_ct
from servct_reg.ct.segment import read_edits, segment
from servct_reg.ct.surface import surface_from_segmentation
from servct_reg.initial_pose import initial_pose
from servct_reg.markups import read_marks
from servct_reg.phantom.generate import PhantomOptions, generate_phantom
from servct_reg.pipeline import read_rectified_pair, load_calibration
from servct_reg.pose import ConstrainedPose
from servct_reg.render import SurfaceScene


def prepare(root: Path):
    result = generate_phantom(root / "phantom", PhantomOptions(experiment=1, frames=1, seed=0, preset="small"))
    case = read_case(result.case_path)
    calibration = load_calibration(case)
    inputs = case.frames[0]
    ct = read_ct(inputs.ct)
    seg = segment(ct, None, read_edits(inputs.segmentation_edits, ct))
    surface = surface_from_segmentation(ct, seg)
    scene = SurfaceScene(surface.vertices, surface.triangles)
    endo = locate_endoscope(ct, seg.endoscope, seg.tissue)
    init = initial_pose(read_marks(inputs.marks))
    stereo = calibration.rectified
    pose = ConstrainedPose(init.cam_from_ct, endo.axis, tip_centre=endo.tip_face_centre, baseline_mm=stereo.baseline)
    left, right = read_rectified_pair(inputs, calibration)
    return scene, stereo, pose, left, right


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        scene, stereo, pose, left, right = prepare(Path(tmp))
    options = AlignOptions()
    pyramid = build_pyramid(left, right, stereo, options.levels, options.photo)
    starts = start_points(options)

    singles, renders, evals = [], [], []
    for i in range(args.repeats):
        a = align_once(scene, pyramid, pose, starts[i % len(starts)], options)
        singles.append(a.seconds)
        renders.append(a.render_seconds / a.seconds)
        evals.append(a.n_evals)
    t0 = time.perf_counter()
    multi = [align_once(scene, pyramid, pose, s, options) for s in starts]
    multi_s = time.perf_counter() - t0

    flat = replace(options, levels=(0,), steps=(options.steps[0],), max_evals=(sum(options.max_evals),))
    flat_pyr = build_pyramid(left, right, stereo, (0,), options.photo)
    flat_times = [align_once(scene, flat_pyr, pose, starts[i % len(starts)], flat).seconds for i in range(args.repeats)]

    print(f"# Alignment of one small-preset phantom frame, 720x576, {scene.n_triangles:,} triangles")
    print("| run | median s | share rendering |")
    print("|---|---|---|")
    print(f"| one alignment, pyramid {options.levels} ({int(np.median(evals))} evaluations) | "
          f"{statistics.median(singles):.1f} | {100 * statistics.median(renders):.0f} % |")
    print(f"| multi-start set ({options.n_starts} alignments) | {multi_s:.1f} | "
          f"{100 * sum(a.render_seconds for a in multi) / sum(a.seconds for a in multi):.0f} % |")
    print(f"| alternative: one alignment at full resolution only ({sum(options.max_evals)} evaluations) | "
          f"{statistics.median(flat_times):.1f} | |")
    print(f"ratio: the pyramid is {statistics.median(flat_times) / statistics.median(singles):.1f}x faster "
          "than the single-level search")
    return 0


if __name__ == "__main__":
    sys.exit(main())

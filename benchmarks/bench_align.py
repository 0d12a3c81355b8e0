"""Benchmark: constrained alignment of one phantom frame at full resolution.

Times one alignment (the default Nelder-Mead pyramid 1/8 -> 1/2 and the
Gauss-Newton finish at 1/2 and 1/1, on the 720x576 images) and the default
multi-start set, on a full-preset phantom frame generated here (about 70 s;
``--case CASE.toml`` reuses one, ``--preset small`` is quicker), and splits the
time between rendering the CT surface and scoring the photo-consistency. The
alternative measured in the same run is the same search without the pyramid:
Nelder-Mead at full resolution only, with the pyramid's total evaluation budget,
then the same Gauss-Newton finish at full resolution. ``--table FILE`` also writes
the table docs/alignment.md shows (for ``benchmarks/run.py --docs``).
"""

from __future__ import annotations

import argparse
import os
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
from servct_reg.phantom.generate import PhantomOptions, generate_phantom
from servct_reg.pipeline import BuildOptions, case_options, frame_geometry, load_calibration, read_rectified_pair


def prepare(case_path: Path):
    case = read_case(case_path)
    calibration = load_calibration(case)
    inputs = case.frames[0]
    geometry = frame_geometry(inputs, calibration, case_options(case, BuildOptions()))
    left, right = read_rectified_pair(inputs, calibration)
    return geometry.scene, calibration.rectified, geometry.pose, left, right


def _fractions(levels, sep=", ") -> str:
    """Pyramid levels as image scales: (3, 2, 1) -> "1/8, 1/4, 1/2"."""
    return sep.join("1/1" if level == 0 else f"1/{2 ** level}" for level in levels)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--preset", choices=("small", "full"), default="full")
    parser.add_argument("--case", type=Path, help="an existing case.toml (its first frame) instead of a new phantom")
    parser.add_argument("--table", type=Path, help="also write the docs' table (Markdown) to this file")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        case_path = args.case or generate_phantom(
            Path(tmp) / "phantom", PhantomOptions(experiment=1, frames=1, seed=0, preset=args.preset)).case_path
        scene, stereo, pose, left, right = prepare(case_path)
    options = AlignOptions()
    pyramid = build_pyramid(left, right, stereo, options.levels + options.refine_levels, options.photo)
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

    flat = replace(options, levels=(0,), steps=(options.steps[0],), max_evals=(sum(options.max_evals),),
                   refine_levels=(0,))
    flat_pyr = build_pyramid(left, right, stereo, (0,), options.photo)
    flat_times = [align_once(scene, flat_pyr, pose, starts[i % len(starts)], flat).seconds for i in range(args.repeats)]

    source = args.case or f"one {args.preset}-preset phantom frame"
    single, flat_s = statistics.median(singles), statistics.median(flat_times)
    multi_render = 100 * sum(a.render_seconds for a in multi) / sum(a.seconds for a in multi)
    table = "\n".join([
        "| run | median s | share rendering |",
        "|---|---|---|",
        f"| one alignment: Nelder-Mead at {_fractions(options.levels)} and the Gauss-Newton finish at "
        f"{_fractions(options.refine_levels, ' and ')} ({int(np.median(evals))} evaluations) | {single:.1f} | "
        f"{100 * statistics.median(renders):.0f} % |",
        f"| the default multi-start set ({options.n_starts} alignments) | {multi_s:.1f} | {multi_render:.0f} % |",
        f"| alternative: Nelder-Mead at full resolution only, same budget, same finish | {flat_s:.1f} | |",
    ])
    print(f"# Alignment of {source}, 720x576, {scene.n_triangles:,} triangles, medians of {args.repeats} runs")
    print(table)
    print(f"ratio: the pyramid is {flat_s / single:.1f}x faster than the single-level search")
    if args.table:
        args.table.write_text(table + f"\n\nMedians of {args.repeats} runs (load average {os.getloadavg()[0]:.1f} on "
                              f"{os.cpu_count()} CPUs at the end).\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())

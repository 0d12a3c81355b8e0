"""Benchmark: registration of a 1 M-vertex scan to a ~200 k-triangle CT surface.

Ours: servct_reg.scan.register_scan with its defaults (FPFH on a 2 mm voxel grid,
Fast Global Registration plus a seeded RANSAC rival and three turned rivals,
coarse ICP, then Tukey point-to-plane ICP of a 100 k-point seeded subsample of
the scan against the full CT vertices; residuals on every scan vertex), Open3D
single-threaded for reproducible bytes.
Alternative, measured in the same run: the same pipeline with the fine ICP on
every scan vertex (``subsample=0``, Open3D's legacy ICP at full resolution).

The scene is analytic (tests/scan_analytic.py): a closed bumpy ellipsoid as the CT
surface, the scan sampled from the same function over its top cap, with holes, a
loose fragment and 0.05 mm normal noise, a random rigid transform away. Prints
medians and the ratio, each one's error against the truth, and the success count
from 20 random initial errors (rotations up to 45 degrees, offsets up to 50 mm).
``--table FILE`` also writes the table docs/scan.md shows (for ``benchmarks/run.py --docs``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from scan_analytic import ct_surface, pose_error, random_transform, scan_of  # noqa: E402

from servct_reg import frames  # noqa: E402
from servct_reg.errors import InputError  # noqa: E402
from servct_reg.scan.register import RegistrationOptions, register_scan  # noqa: E402


def timed(fn, repeats):
    """Median wall and CPU seconds (the machine is shared: CPU time is the load-free figure;
    the registration runs Open3D on one thread)."""
    wall, cpu, out = [], [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return (statistics.median(wall), statistics.median(cpu)), out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--scan-grid", type=int, default=1560, help="1560 gives ~1.0 M scan vertices")
    parser.add_argument("--table", type=Path, help="also write the docs' table (Markdown) to this file")
    args = parser.parse_args(argv)
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # keep the report a clean table

    v, f = ct_surface(224, 448)
    scan, truth, _ = scan_of(args.scan_grid, 2 * args.scan_grid, seed=0)
    ours_opt = RegistrationOptions()
    full_opt = replace(ours_opt, subsample=0)
    ours_s, ours = timed(lambda: register_scan(scan, v, f, ours_opt), args.repeats)
    full_s, full = timed(lambda: register_scan(scan, v, f, full_opt), max(1, args.repeats // 2 + 1))
    again = register_scan(scan, v, f, ours_opt)
    same = again.ct_from_scan.tobytes() == ours.ct_from_scan.tobytes() and \
        np.array_equal(again.residual_mm, ours.residual_mm, equal_nan=True)
    e_ours = pose_error(ours.ct_from_scan, truth, scan.vertices)
    e_full = pose_error(full.ct_from_scan, truth, scan.vertices)
    e_between = pose_error(ours.ct_from_scan, full.ct_from_scan, scan.vertices)

    lines = [f"{scan.n_vertices:,} scan vertices against {len(f):,} CT triangles ({len(v):,} vertices), "
             f"{args.repeats} runs each; deterministic (same bytes twice): {same}.", "",
             "| implementation | median wall s | median CPU s | rotation error deg | centroid error mm "
             "| RMS over scan vertices mm | fitness | overlap |",
             "|---|---|---|---|---|---|---|---|"]
    for name, s, r, e in (("register_scan, 100 k subsample (default)", ours_s, ours, e_ours),
                          ("the same, fine ICP on every vertex (`subsample=0`)", full_s, full, e_full)):
        lines.append(f"| {name} | {s[0]:.2f} | {s[1]:.2f} | {e[0]:.4f} | {e[1]:.4f} | {e[2]:.4f} "
                     f"| {r.fitness:.3f} | {r.overlap_fraction:.3f} |")
    lines += ["", f"Ratio (CPU): the default is {full_s[1] / ours_s[1]:.1f} times faster than the fine ICP on "
                  f"every vertex; the subsample's cost: {e_between[2]:.4f} mm RMS over the scan vertices from "
                  "the full-resolution result."]

    rng = np.random.default_rng(1)
    ok, worst, times = 0, (0.0, 0.0, 0.0), []
    for _ in range(args.trials):
        start = random_transform(rng, 45.0, 50.0)  # the scan's initial error: a fresh pose each trial
        trial_scan, trial_truth = scan.transformed(start @ truth), frames.invert(start)
        c0 = time.process_time()
        try:
            r = register_scan(trial_scan, v, f, ours_opt)
        except InputError:
            times.append(time.process_time() - c0)
            continue
        times.append(time.process_time() - c0)
        e = pose_error(r.ct_from_scan, trial_truth, trial_scan.vertices)
        worst = tuple(max(a, b) for a, b in zip(worst, e))
        ok += e[0] <= 0.1 and e[2] <= 0.25
    lines += ["", f"From {args.trials} random initial errors (rotations up to 45 degrees, offsets up to 50 mm): "
                  f"{ok}/{args.trials} within 0.1 degree and 0.25 mm RMS; the worst success {worst[0]:.4f} "
                  f"degrees, {worst[2]:.4f} mm RMS; median {statistics.median(times):.2f} CPU s a trial."]
    table = "\n".join(lines)
    print("# Scan registration\n")
    print(table)
    if args.table:
        args.table.write_text(table + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())

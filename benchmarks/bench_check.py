"""Benchmark: the whole calibration check (paper 2.5) on the full-preset phantom (24 photos).

Ours: ``calibration_check.run.run_check`` with its defaults (COLMAP exhaustive matching,
SIFT from the photo at full size with 4096 features, single-threaded so the report is
byte-identical between runs), each stage timed. Alternatives, measured in the same run
on the same phantom: the same check with sequential matching (each photo against its
name-order neighbours), the cheaper matching COLMAP offers for an ordered walk around
the object, and with COLMAP's own SIFT defaults (the photo doubled first, 8192 features).
Prints the wall and CPU seconds per stage (medians of ``--repeats`` runs, interleaved)
and, per setting, the check's
figures and its errors against the phantom's truth, so the speed-up is seen with the
accuracy it keeps. The budget: the whole check for 24 photos within 3 minutes.

``--table FILE`` also writes the table docs/calibration_check.md shows ("Measured on
the phantom", for ``benchmarks/run.py --docs``); ``--figures DIR`` copies the exhaustive
run's Fig. 5 panels there (``docs/figures/calibration_check_fig5*.png``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from calibration_check.check_file import read_check
from calibration_check.cli import truth_errors
from calibration_check.phantom import CheckPhantomOptions, generate_check_phantom, load_check_truth
from calibration_check.run import STAGES, CheckOptions, run_check

BUDGET_S = 180.0
#: The check's default and its alternatives, measured in the same run on the same phantom.
DEFAULT = "defaults: exhaustive, SIFT first octave 0, 4096 features"
MODES = {DEFAULT: CheckOptions(), "sequential matching": CheckOptions(matching="sequential"),
         "COLMAP's SIFT defaults: first octave -1, 8192 features": CheckOptions(first_octave=-1, max_features=8192)}


def figures_row(mode, summary, errors, seconds) -> str:
    p, r, e = summary["photogrammetry"], summary["registration"], summary["endoscope"]
    b, c, o = errors["beads_in_photos_mm"], errors["corners_mapped_to_ct_mm"], errors["pinhole_offset_mm"]
    return (f"| {mode} | {p['n_registered']}/{p['n_photos']} | {b['max']:.3f} | {r['fre_mm']:.3f} | "
            f"{summary['chessboard_to_ct_plane_mm']['rms']:.3f} | {c['rms']:.3f} | "
            f"{e['rms_before_mm']:.3f} / {e['rms_after_mm']:.3f} | {o['measured']:.3f} +/- {o['std']:.3f} "
            f"(true {o['true']:.3f}) | {seconds:.0f} |")


FIGURES_HEADER = ("| COLMAP setting | photos registered | beads vs truth, max mm | FRE mm | corners to CT plane, RMS mm"
                  " | corners in CT vs truth, RMS mm | endoscope residual before / after mm | pinhole offset mm "
                  "| check s |\n|---|---|---|---|---|---|---|---|---|")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=1, help="runs per matching mode (default 1: ~3 min each)")
    parser.add_argument("--preset", choices=("small", "full"), default="full")
    parser.add_argument("--experiment", type=int, choices=(1, 2), default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--table", type=Path, help="also write the docs' table (Markdown) to this file")
    parser.add_argument("--figures", type=Path, help="also copy the exhaustive run's Fig. 5 panels into this folder")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="bench-check.") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        generate_check_phantom(tmp / "phantom", CheckPhantomOptions(experiment=args.experiment, seed=args.seed,
                                                                    preset=args.preset))
        t_gen = time.perf_counter() - t0
        spec = read_check(tmp / "phantom" / "check" / "check.toml")
        truth = load_check_truth(tmp / "phantom" / "truth")
        n_photos = len(spec.photo_files)
        runs = {m: [] for m in MODES}
        for i in range(args.repeats):
            for mode in MODES:  # interleaved, so load changes hit both alike
                c0 = time.process_time()  # COLMAP runs in this process, single-threaded
                report = run_check(spec, tmp / f"check_{list(MODES).index(mode)}_{i}", MODES[mode], force=True)
                runs[mode].append((report.summary, {**report.seconds, "cpu_seconds": time.process_time() - c0}))
                if args.figures and mode == DEFAULT and i == 0:
                    args.figures.mkdir(parents=True, exist_ok=True)
                    for png in sorted((report.out / "figures").glob("*.png")):
                        shutil.copyfile(png, args.figures / f"calibration_check_{png.name}")

    def med(mode, key):
        return statistics.median(s["stages"].get(key, 0.0) if key in STAGES else s[key] for _, s in runs[mode])

    photo_keys = sorted({k for _, s in runs[DEFAULT] for k in s.get("photogrammetry", {})
                         if isinstance(s["photogrammetry"][k], (int, float))})
    lines = [f"The whole check: Experiment {args.experiment} phantom, {args.preset} preset "
             f"({n_photos} photos; generated in {t_gen:.0f} s), medians of {args.repeats} run(s), "
             "COLMAP single-threaded", "",
             "| stage | " + " | ".join(f"{m} s" for m in MODES) + " |", "|---|" + "---|" * len(MODES)]
    for stage in STAGES:
        lines.append(f"| {stage} | " + " | ".join(f"{med(m, stage):.1f}" for m in MODES) + " |")
    for key in photo_keys:  # COLMAP's own split of the photogrammetry stage
        vals = [statistics.median(s.get("photogrammetry", {}).get(key, 0.0) for _, s in runs[m]) for m in MODES]
        lines.append(f"| photogrammetry: {key} | " + " | ".join(f"{v:.1f}" for v in vals) + " |")
    lines.append("| **total (wall)** | " + " | ".join(f"**{med(m, 'total_seconds'):.0f}**" for m in MODES) + " |")
    lines.append("| total CPU | " + " | ".join(f"{med(m, 'cpu_seconds'):.0f}" for m in MODES) + " |")
    total = {m: med(m, "total_seconds") for m in MODES}
    cpu = {m: med(m, "cpu_seconds") for m in MODES}

    def verdict(x):
        return "within" if x <= BUDGET_S else "OVER"

    lines += ["", "ratios (same run, CPU): " + "; ".join(
        f"{m} {cpu[DEFAULT] / cpu[m]:.2f}x the speed of the defaults" for m in MODES if m != DEFAULT)
        + f". Budget {BUDGET_S:.0f} s for the whole check (CPU time is the load-free figure: COLMAP runs on one "
        "thread): " + "; ".join(f"{m} {verdict(cpu[m])} ({cpu[m]:.0f} s CPU, {total[m]:.0f} s wall)" for m in MODES)
        + ".", ""]
    figures = [FIGURES_HEADER]
    for mode in MODES:
        summary, seconds = runs[mode][-1]
        figures.append(figures_row(mode, summary, truth_errors(summary, truth), seconds["total_seconds"]))
    load = f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs at the end"
    table = "\n".join(lines + figures) + f"\n\n({load}.)\n"
    print(table)
    if args.table:
        args.table.write_text(table, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())

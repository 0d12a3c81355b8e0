"""Benchmark: the build at scale on the full preset (docs/scale.md).

Measured in one run, on the phantom's full preset (seed 5):

1. the full demo, both experiments (generation, build, baselines, evaluation,
   report), ``servct-reg demo --preset full --frames F --jobs 2`` with a fresh
   cache folder (so, cold), then ``calibration-check demo --preset full`` (the
   second command of ``make demo``): wall time of both;
2. the same build rerun from the demo's case folders with that cache (no change):
   wall time against the demo build's own, the ratio;
3. the first frame of each experiment (Experiment 2's with its scan and the texture
   term) rebuilt in-process (``--jobs 1``, no cache, the default six starts): seconds
   per frame and of its alignment, from ``timings.json`` and ``build_report.json``;
4. the same two frames on a LocalCluster of two workers: wall time against 3's;
5. one experiment's phantom of F frames generated alone: wall time.

Prints one table of the targets (measured, bound, the alternative beside it).
``--summary FILE`` also writes its rows as JSON for ``benchmarks/run.py``'s table of
every target, ``--table FILE`` the table for docs/scale.md. Allow about 40 minutes on two otherwise idle cores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent


def _run(argv) -> float:
    t0 = time.perf_counter()
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _frame_seconds(dataset: Path) -> dict:
    timings = json.loads((dataset / "timings.json").read_text(encoding="utf-8"))
    return timings


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=8, help="frames per experiment (default 8)")
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--preset", default="full")
    parser.add_argument("--work", type=Path, help="keep the outputs here (default: a temporary folder)")
    parser.add_argument("--summary", type=Path, help="also write the rows as JSON to this file")
    parser.add_argument("--table", type=Path, help="also write the table (Markdown) to this file")
    args = parser.parse_args(argv)
    servct = str(BIN / "servct-reg")
    load = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        cache = work / "cache"
        demo = work / "demo"
        demo_s = _run([servct, "demo", "--out", str(demo), "--force", "--preset", args.preset, "--frames",
                       str(args.frames), "--seed", str(args.seed), "--jobs", "2", "--cache", str(cache),
                       "--progress", "off"])
        # make demo's second command, at the full preset as well
        check_s = _run([str(BIN / "calibration-check"), "demo", "--out", str(work / "calibration_check"),
                        "--preset", args.preset, "--force"])
        cases = [str(demo / f"phantom_expt{e}" / "case" / "case.toml") for e in (1, 2)]
        first = _frame_seconds(demo / "dataset")["total_seconds"]
        rerun_s = _run([servct, "build", *cases, "--out", str(work / "rerun"), "--force", "--starts", "3",
                        "--seed", str(args.seed), "--cache", str(cache), "--progress", "off"])
        rerun = _frame_seconds(work / "rerun")
        # The first frame of each experiment with the build's defaults (six starts), in-process, then on two workers.
        two = [str(_first_frames_case(Path(c), 1)) for c in cases]
        one_s = _run([servct, "build", *two, "--out", str(work / "jobs1"), "--force", "--no-cache",
                      "--progress", "off"])
        jobs1 = _frame_seconds(work / "jobs1")
        two_s = _run([servct, "build", *two, "--out", str(work / "jobs2"), "--force", "--no-cache",
                      "--progress", "off", "--jobs", "2"])
        gen_s = _run([servct, "phantom", str(work / "phantom"), "--experiment", "1", "--frames", str(args.frames),
                      "--preset", args.preset, "--seed", str(args.seed), "--force"])
    frames = list(jobs1["frames"].values())
    per_frame = [sum(f.values()) for f in frames]
    align = [f["alignment"] for f in frames]
    rows = [
        {"target": f"full demo, {2 * args.frames} frames, --jobs 2 (cold), with the calibration check",
         "measured_s": round(demo_s + check_s, 1), "bound_s": 1200,
         "beside": f"servct-reg demo {demo_s:.0f} s, calibration-check demo {check_s:.0f} s"},
        {"target": "build rerun, no change (cache warm)", "measured_s": round(rerun["total_seconds"], 1),
         "bound_s": round(0.05 * first, 1),
         "beside": f"first build {first:.0f} s in the demo: {100 * rerun['total_seconds'] / first:.1f} % "
                   f"({rerun_s:.0f} s with start-up)"},
        {"target": "one frame, in-process, 6 starts (slower of Expt 1's and Expt 2's first)",
         "measured_s": round(max(per_frame), 1), "bound_s": 30,
         "beside": "frames " + ", ".join(f"{t:.1f}" for t in per_frame) + " s"},
        {"target": "its 6-start alignment (slower of the two)", "measured_s": round(max(align), 1), "bound_s": 20,
         "beside": "alignments " + ", ".join(f"{t:.1f}" for t in align) + " s"},
        {"target": "two frames on 2 workers (wall)", "measured_s": round(two_s, 1), "bound_s": None,
         "beside": f"in-process {one_s:.0f} s: {one_s / two_s:.2f}x"},
        {"target": f"phantom, one experiment, {args.frames} frames", "measured_s": round(gen_s, 1),
         "bound_s": 180, "beside": ""},
    ]
    lines = ["| target | measured s | bound s | met | beside it |", "|---|---|---|---|---|"]
    for r in rows:
        met = "" if r["bound_s"] is None else ("yes" if r["measured_s"] <= r["bound_s"] else "no")
        bound = "" if r["bound_s"] is None else f"{r['bound_s']:g}"
        lines.append(f"| {r['target']} | {r['measured_s']:.1f} | {bound} | {met} | {r['beside']} |")
    lines += ["", f"{args.preset.capitalize()} preset, seed {args.seed}, {args.frames} frames per experiment; "
                  f"load average {load[0]:.1f} at the start, {os.getloadavg()[0]:.1f} at the end, "
                  f"on {os.cpu_count()} CPUs."]
    table = "\n".join(lines)
    print(table)
    if args.table:
        args.table.write_text(table + "\n", encoding="utf-8")
    if args.summary:
        args.summary.write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    return 0


def _first_frames_case(case_toml: Path, n: int) -> Path:
    """A case file beside ``case_toml`` (so that its relative paths still resolve) that
    lists only its first ``n`` frames."""
    text = case_toml.read_text(encoding="utf-8")
    head, *frames = text.split("[[frames]]")
    out = case_toml.with_name(f"case_first{n}.toml")
    out.write_text(head + "".join("[[frames]]" + f for f in frames[:n]), encoding="utf-8")
    return out

if __name__ == "__main__":
    sys.exit(main())

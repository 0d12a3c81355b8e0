"""Benchmark: one full-preset phantom experiment of 8 frames (``servct-reg phantom``).

Ours: ``generate_phantom`` with its defaults (a worker process per core, at most 4:
the true surface's marching-cubes blocks, the CT's tissue occupancy, the frames and
the chessboard pairs run side by side; the tissue occupancy is computed once per
anatomy state and shared by the frames).
Alternative, measured in the same run: the same generator in one process
(``PhantomOptions(workers=1)``), which still shares the tissue occupancy.

Each run is a fresh process writing Experiment 1, seed 0, 8 frames and 18 chessboard
pairs to a temporary folder; runs alternate between the two, so load changes hit both
alike. Reports the median wall and CPU seconds (CPU of the run and its workers: the
load-free figure), the ratio, the per-stage seconds (with workers, each stage's
seconds are summed over the processes, so they add up to more than the wall time)
and whether both give the same bytes (every file hashed).
``--table FILE`` also writes the table (for ``benchmarks/run.py --docs``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MODES = {"default workers": None, "one process (workers=1)": 1}
DEFAULT = "default workers"
STAGES = ("setup", "surface", "tissue", "ct", "views", "images", "reference", "scan", "calibration", "write")


def _child(args) -> int:
    """One generation in this process (run by the parent as a fresh process): prints its timings."""
    from servct_reg.phantom.generate import PhantomOptions, generate_phantom

    options = PhantomOptions(experiment=args.experiment, frames=args.frames, seed=args.seed, preset=args.preset,
                             workers=args.workers)
    t0 = time.perf_counter()
    result = generate_phantom(args.child, options)
    print(json.dumps({"wall": time.perf_counter() - t0, "timings": result.timings,
                      "workers": options.n_workers}))
    return 0


def _tree_hash(root: Path) -> str:
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(hashlib.sha256(path.read_bytes()).digest())
    return digest.hexdigest()


def _run(out: Path, workers, args) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(out), "--preset", args.preset,
           "--frames", str(args.frames), "--experiment", str(args.experiment), "--seed", str(args.seed)]
    if workers is not None:
        cmd += ["--workers", str(workers)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    run = json.loads(proc.stdout.strip().splitlines()[-1])
    run["process_wall"] = wall
    run["cpu"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    run["hash"] = _tree_hash(out)
    return run


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--preset", choices=("small", "full"), default="full")
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--experiment", type=int, choices=(1, 2), default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--table", type=Path, help="also write the table (Markdown) to this file")
    parser.add_argument("--summary", type=Path, help="also write the speed target's row as JSON to this file")
    args = parser.parse_args(argv)
    if args.child:
        return _child(args)

    runs = {mode: [] for mode in MODES}
    load_start = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench-phantom.") as tmp:
        for i in range(args.repeats):
            for k, (mode, workers) in enumerate(MODES.items()):  # interleaved
                runs[mode].append(_run(Path(tmp) / f"run_{k}_{i}", workers, args))
                print(f"# {mode}, run {i + 1}: {runs[mode][-1]['wall']:.0f} s wall, "
                      f"{runs[mode][-1]['cpu']:.0f} s CPU, load {os.getloadavg()[0]:.1f}", file=sys.stderr)
    load_end = os.getloadavg()[0]

    def med(mode, key):
        return statistics.median(r[key] for r in runs[mode])

    def stage(mode, name):
        return statistics.median(r["timings"].get(name, 0.0) for r in runs[mode])

    hashes = {r["hash"] for rs in runs.values() for r in rs}
    n_workers = runs[DEFAULT][0]["workers"]
    lines = [f"Experiment {args.experiment}, {args.preset} preset, {args.frames} frames, seed {args.seed}, "
             f"the default calibration pairs; medians of {args.repeats} run(s) each, fresh processes, "
             f"alternating; default workers here: {n_workers} on {os.cpu_count()} CPUs.", "",
             "| stage | " + " | ".join(f"{m} s" for m in MODES) + " |", "|---|" + "---|" * len(MODES)]
    for name in STAGES:
        if any(name in r["timings"] for rs in runs.values() for r in rs):
            lines.append(f"| {name} | " + " | ".join(f"{stage(m, name):.1f}" for m in MODES) + " |")
    lines.append("| **total (wall)** | " + " | ".join(f"**{med(m, 'wall'):.0f}**" for m in MODES) + " |")
    lines.append("| total CPU (with workers) | " + " | ".join(f"{med(m, 'cpu'):.0f}" for m in MODES) + " |")
    alt = [m for m in MODES if m != DEFAULT][0]
    lines += ["", f"Ratio (wall): the default is {med(alt, 'wall') / med(DEFAULT, 'wall'):.2f} times as fast as "
                  f"one process (CPU {med(alt, 'cpu') / med(DEFAULT, 'cpu'):.2f}); same bytes in every run: "
                  f"{len(hashes) == 1}. Stage seconds with workers are summed over the processes.",
              "", f"(load average {load_start:.1f} at the start, {load_end:.1f} at the end, on "
                  f"{os.cpu_count()} CPUs.)"]
    table = "\n".join(lines)
    print("# Phantom generation\n")
    print(table)
    if args.table:
        args.table.write_text(table + "\n", encoding="utf-8")
    if args.summary:
        rows = [{"target": f"phantom, Experiment {args.experiment}, {args.frames} frames ({args.preset} preset)",
                 "measured_s": round(med(DEFAULT, "wall"), 1), "bound_s": 180 if args.frames == 8 else None,
                 "beside": f"one process {med(alt, 'wall'):.0f} s: {med(alt, 'wall') / med(DEFAULT, 'wall'):.2f}x; "
                           f"same bytes: {len(hashes) == 1}"}]
        args.summary.write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    return 0 if len(hashes) == 1 else 1


if __name__ == "__main__":
    sys.exit(main())

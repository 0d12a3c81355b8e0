"""Run every benchmark (``benchmarks/bench_*.py``) and keep their reports.

    python benchmarks/run.py [--only bench_render ...] [--docs docs]

Each benchmark prints a Markdown table with medians and the ratio against an
alternative measured in the same run. Reports are written to
``bench-output/<name>.md``. Speed is measured here, never in the test suite.

With ``--docs DIR`` the benchmarks that a page shows (``PAGES``) also write their
table (``--table``), and it goes into that page between the lines
``<!-- BEGIN <name> ... -->`` and ``<!-- END <name> -->`` (``examples/_common.py``'s
``publish_table``, the mechanism the example scripts use), so that the pages show
what the last ``--docs`` run measured, never a pasted copy. ``make bench`` leaves
docs/ alone; ``make bench-docs`` publishes.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "examples"))
import _common  # noqa: E402

# benchmark -> the page (in --docs) whose table it measures; the table's marker name is the benchmark's
PAGES = {"bench_render": "rendering.md", "bench_ct": "ct.md", "bench_align": "alignment.md",
         "bench_check": "calibration_check.md", "bench_scan": "scan.md", "bench_phantom": "phantom.md",
         "bench_scale": "scale.md"}
REGENERATE = "python benchmarks/run.py --docs docs"
# benchmarks that also write their rows of the speed targets (``--summary FILE``: a JSON list of
# {"target", "measured_s", "bound_s", "beside"}); run.py prints them as one table at the end
SUMMARY = ("bench_render", "bench_align", "bench_phantom", "bench_scale")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--only", nargs="+", metavar="NAME", help="run only these benchmarks (e.g. bench_render)")
    parser.add_argument("--docs", type=Path, help="also write the measured tables into the pages in this folder")
    parser.add_argument("--out", type=Path, default=HERE.parent / "bench-output", help="reports folder")
    args = parser.parse_args(argv)
    scripts = sorted(HERE.glob("bench_*.py"))
    if args.only:
        unknown = sorted(set(args.only) - {s.stem for s in scripts})
        if unknown:
            parser.error(f"no benchmark {', '.join(unknown)} (have {', '.join(s.stem for s in scripts)})")
        scripts = [s for s in scripts if s.stem in args.only]
    if args.docs:  # before hours of measuring, not after
        for script in scripts:
            if script.stem in PAGES:
                _common.check_markers(args.docs / PAGES[script.stem], script.stem)
    args.out.mkdir(parents=True, exist_ok=True)
    failed = []
    for script in scripts:
        print(f"\n## {script.stem}\n", flush=True)
        table = args.out / f"{script.stem}.table.md"
        table.unlink(missing_ok=True)
        extra = ["--table", str(table)] if args.docs and script.stem in PAGES else []
        summary = args.out / f"{script.stem}.summary.json"
        summary.unlink(missing_ok=True)
        if script.stem in SUMMARY:
            extra += ["--summary", str(summary)]
        proc = subprocess.run([sys.executable, str(script), *extra], capture_output=True, text=True)
        sys.stdout.write(proc.stdout)
        (args.out / f"{script.stem}.md").write_text(proc.stdout)
        if proc.returncode != 0:
            sys.stdout.write(proc.stderr)
            failed.append(script.name)
        elif extra:  # a failed run publishes nothing
            _common.publish_table(args, PAGES[script.stem], script.stem, table.read_text(encoding="utf-8"),
                                  REGENERATE)
    print_targets(args.out, [s.stem for s in scripts if s.stem in SUMMARY])
    if failed:
        print(f"\nfailed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


def print_targets(out: Path, names) -> None:
    """One table of the speed targets the benchmarks measured (their ``--summary`` rows)."""
    import json

    rows = []
    for name in names:
        path = out / f"{name}.summary.json"
        if path.is_file():
            rows += [{**r, "benchmark": name} for r in json.loads(path.read_text(encoding="utf-8"))]
    if not rows:
        return
    print("\n## Speed targets\n")
    print("| target | measured s | bound s | met | beside it | benchmark |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        bound = r.get("bound_s")
        met = "" if bound is None else ("yes" if r["measured_s"] <= bound else "no")
        print(f"| {r['target']} | {_seconds(r['measured_s'])} | {'' if bound is None else _seconds(bound)} | {met} | "
              f"{r.get('beside', '')} | {r['benchmark']} |")


def _seconds(x: float) -> str:
    """Seconds with a useful precision: 1005.3 -> "1005.3", 0.2374 -> "0.237"."""
    return f"{x:.1f}" if x >= 10 else f"{x:.3g}"


if __name__ == "__main__":
    sys.exit(main())

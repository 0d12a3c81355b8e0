"""Run every benchmark (``benchmarks/bench_*.py``) and keep their reports.

Each benchmark prints a Markdown table with medians and the ratio against an
alternative measured in the same run. Reports are also written to
``bench-output/<name>.md``. Speed is measured here, never in the test suite.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    out_dir = HERE.parent / "bench-output"
    out_dir.mkdir(exist_ok=True)
    failed = []
    for script in sorted(HERE.glob("bench_*.py")):
        print(f"\n## {script.stem}\n", flush=True)
        proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True)
        sys.stdout.write(proc.stdout)
        if proc.returncode != 0:
            sys.stdout.write(proc.stderr)
            failed.append(script.name)
        (out_dir / f"{script.stem}.md").write_text(proc.stdout)
    if failed:
        print(f"\nfailed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

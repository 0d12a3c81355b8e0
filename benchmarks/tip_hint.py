"""Which rule should tell the endoscope's tip end: the left camera mark, or the scan alone?

    python benchmarks/tip_hint.py [--docs docs]            # generates the six phantoms
    python benchmarks/tip_hint.py PHANTOM_DIR [PHANTOM_DIR ...]

Without folders it generates, in a temporary folder, the six phantoms the table of
docs/ct.md is measured on (Experiments 1 and 2, seeds 1-3, small preset, two frames
each: what ``servct-reg phantom OUT --preset small --experiment E --seed S --frames 2``
writes; several minutes on two cores). Each PHANTOM_DIR is such a folder (case/ and
truth/). For every frame the CT is segmented with the
hand edits and the endoscope located twice: with the left camera mark as
``tip_near_mm`` (what ``servct_reg.pipeline.ct_stage`` does with marks) and without
(the border and tissue rules). Both are scored against the phantom's true tip-face
centre and shaft direction, on the scan as written and on the scan padded with air so
that the shaft no longer reaches the volume border. Prints the Markdown table of
docs/ct.md ("Which rule tells the tip end, with marks"); with ``--docs DIR`` also
writes it into DIR/ct.md between the ``tip_hint`` markers (generated phantoms only,
so that the page's command reproduces the table).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from servct_reg.case import read_case
from servct_reg.ct.endoscope import EndoscopeOptions, locate_endoscope
from servct_reg.ct.io import CTVolume, read_ct
from servct_reg.ct.segment import SegmentationOptions, read_edits, segment
from servct_reg.errors import InputError
from servct_reg.markups import read_marks
from servct_reg.phantom.generate import PhantomOptions, generate_phantom
from servct_reg.phantom.truth import load_truth

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples"))
import _common  # noqa: E402  (the one table-publishing mechanism, shared with the examples)

PAD = 12  # voxels of air on every side: the shaft no longer touches the border
PHANTOMS = [(experiment, seed) for experiment in (1, 2) for seed in (1, 2, 3)]
FRAMES = 2


def padded(ct: CTVolume, edits):
    origin = ct.origin - ct.direction @ (ct.spacing * PAD)
    ct = CTVolume(np.pad(ct.array, PAD, constant_values=-1000), origin, ct.spacing, ct.direction, ct.source)
    return ct, None if edits is None else np.pad(edits, PAD)


def errors(ct, edits, options, ft):
    """(face centre error mm, axis error deg), or the reason no end was chosen."""
    seg = segment(ct, SegmentationOptions(), edits)
    try:
        g = locate_endoscope(ct, seg.endoscope, seg.tissue, options)
    except InputError as exc:
        return str(exc.problem)
    axis = np.degrees(np.arccos(np.clip(g.axis @ ft.shaft_direction, -1, 1)))
    return float(np.linalg.norm(g.tip_face_centre - ft.tip_centre)), float(axis)


def measure(folder: Path) -> list:
    case, truth = read_case(folder / "case" / "case.toml"), load_truth(folder / "truth")
    base = EndoscopeOptions(scope_angle_deg=case.scope_angle_deg, shaft_diameter_mm=case.endoscope_diameter_mm)
    rows = []
    for f in case.frames:
        ct = read_ct(f.ct)
        edits = read_edits(f.segmentation_edits, ct) if f.segmentation_edits else None
        hint = replace(base, tip_near_mm=tuple(float(x) for x in read_marks(f.marks).left_camera))
        for scan, (volume, labels) in (("as scanned", (ct, edits)), ("padded", padded(ct, edits))):
            for rule, options in (("scan only", base), ("left mark", hint)):
                rows.append({"phantom": folder.name, "frame": f.id, "scan": scan, "rule": rule,
                             "result": errors(volume, labels, options, truth.frame(f.id))})
    return rows


def table(rows) -> str:
    lines = ["| scan | rule | frames decided | face centre error (mm) | axis error (deg) | same as the other rule |",
             "|---|---|---|---|---|---|"]
    for scan in ("as scanned", "padded"):
        for rule in ("scan only", "left mark"):
            mine = [r for r in rows if r["scan"] == scan and r["rule"] == rule]
            other = {(r["phantom"], r["frame"]): r["result"] for r in rows if r["scan"] == scan and r["rule"] != rule}
            ok = [r["result"] for r in mine if isinstance(r["result"], tuple)]
            same = sum(r["result"] == other[(r["phantom"], r["frame"])] for r in mine)
            c, a = np.array([x[0] for x in ok]), np.array([x[1] for x in ok])
            lines.append(f"| {scan} | {rule} | {len(ok)} / {len(mine)} | {c.min():.3f}-{c.max():.3f}, median "
                         f"{np.median(c):.3f} | {a.min():.3f}-{a.max():.3f}, median {np.median(a):.3f} | "
                         f"{same} / {len(mine)} |")
    return "\n".join(lines)


def generated_phantoms(folder: Path) -> list:
    """The six small-preset phantoms of the docs' table, written under ``folder``."""
    out = []
    for experiment, seed in PHANTOMS:
        options = PhantomOptions(experiment=experiment, frames=FRAMES, seed=seed, preset="small")
        out.append(generate_phantom(folder / f"expt{experiment}_seed{seed}", options).root)
        print(f"generated {out[-1]}", flush=True)
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("phantoms", nargs="*", type=Path,
                        help="phantom folders (case/ and truth/); none: generate the docs' six")
    parser.add_argument("--docs", type=Path, help="also write the table into DIR/ct.md (generated phantoms only)")
    args = parser.parse_args(argv)
    if args.docs and args.phantoms:
        parser.error("--docs publishes the table of the generated phantoms only: give no folders")
    if args.docs:
        _common.check_markers(args.docs / "ct.md", "tip_hint")
    with tempfile.TemporaryDirectory() as tmp:
        folders = args.phantoms or generated_phantoms(Path(tmp))
        rows = [row for folder in folders for row in measure(folder)]
    for r in rows:
        if not isinstance(r["result"], tuple):
            print(f"{r['phantom']} frame {r['frame']:03d}, {r['scan']}, {r['rule']}: {r['result']}")
    print(table(rows))
    if args.docs:
        _common.publish_table(args, "ct.md", "tip_hint", table(rows), "python benchmarks/tip_hint.py --docs docs")


if __name__ == "__main__":
    main()

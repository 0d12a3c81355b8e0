"""Measure the built reference against the phantom's truth (the figures in docs/alignment.md).

    python examples/reference_accuracy.py --out OUT [--preset small|full] [--frames N] [--starts 6]
        [--phantom EXPT1_DIR --phantom EXPT2_DIR] [--docs docs]

Generates the phantom for both experiments in OUT (or reuses the phantom folders given
with ``--phantom``, one per experiment), builds one SERV-CT dataset from
the two case folders with ``servct_reg.pipeline.build_dataset`` (exactly what
``servct-reg build`` does), and scores every frame with
``servct_reg.demo.reference_accuracy``: RMS disparity and depth error on the
pixels where the CT surface is within a voxel of the true surface and away from
depth edges, the all-pixel error, the inlier spread and the confidence. Writes
OUT/accuracy.json and the Markdown table ``reference_accuracy_<preset>``
(OUT/tables/; with ``--docs`` and the full preset, into docs/alignment.md).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from servct_reg.align.optimise import AlignOptions
from servct_reg.case import read_case
from servct_reg.demo import reference_accuracy
from servct_reg.phantom.generate import PhantomOptions, generate_phantom
from servct_reg.phantom.truth import load_truth
from servct_reg.pipeline import BuildOptions, build_dataset

import _common


def main(argv=None):
    parser = _common.parser(__doc__, phantom=True, out="accuracy-output")
    parser.add_argument("--frames", type=int, help="frames per experiment (default 8 on the full preset, 1 on small)")
    parser.add_argument("--starts", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.docs is not None and args.preset != "full":
        parser.error("--docs writes the full-preset table of docs/alignment.md: use --preset full")
    if args.phantom and len(args.phantom) != 2:
        parser.error("--phantom: give one phantom folder per experiment (two)")
    frames = args.frames or (8 if args.preset == "full" else 1)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if args.phantom:
        results = [_common.reuse_phantom(folder) for folder in args.phantom]
    else:
        results = [generate_phantom(out / f"expt{experiment}", PhantomOptions(
            experiment=experiment, frames=frames, seed=args.seed, preset=args.preset), force=True)
                   for experiment in (1, 2)]
    t_phantom = time.perf_counter() - t0
    options = replace(BuildOptions(), align=replace(AlignOptions(), n_starts=args.starts, seed=args.seed))
    built = build_dataset([r.case_path for r in results], out / "dataset", options, force=True)
    rows = []
    for r in results:
        truth = load_truth(r.truth_dir)
        case_rows = reference_accuracy(read_case(r.case_path), built, truth)
        for row in case_rows:
            row["true_offset_mm"] = truth.frame(row["id"]).pinhole_offset_mm
        rows += case_rows
    for row in rows:
        figures = built.frame(row["id"]).figures
        row["shift_mm"] = figures["final_params"]["shift_mm"]
        row["texture_fraction"] = figures["texture_fraction"]
    summary = {"preset": args.preset, "frames": rows, "phantom_seconds": round(t_phantom),
               "build_seconds": round(time.perf_counter() - t0 - t_phantom)}
    high = [r for r in rows if r["confidence"] == "high"]
    for key in ("rms_disparity_px", "rms_depth_mm"):
        summary[f"median_{key}"] = float(np.median([r[key] for r in rows]))
        summary[f"median_{key}_high_confidence"] = float(np.median([r[key] for r in high])) if high else None
    (out / "accuracy.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    lines = ["| frame | experiment | marks (px) | RMS disparity (px) | RMS depth (mm) | all-pixel RMS (px) | scored "
             "| spread (px) | shift (mm) | true offset (mm) | texture | confidence |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['id']:03d} | {r['experiment'].removeprefix('Experiment_')} "
                     f"| {r['initial_rms_disparity_px']:.2f} "
                     f"| {r['rms_disparity_px']:.3f} | {r['rms_depth_mm']:.3f} | "
                     f"{r['all_rms_disparity_px']:.2f} | {r['scored_fraction']:.0%} | {r['spread_px']:.3f} | "
                     f"{r['shift_mm']:.2f} | {r['true_offset_mm']:.2f} | {r['texture_fraction']:.2f} "
                     f"| {r['confidence']} |")
    table = "\n".join(lines)
    print(table)
    regenerate = _common.command("reference_accuracy.py", args, "--frames", str(frames), "--starts", str(args.starts))
    _common.publish_table(args, "alignment.md", f"reference_accuracy_{args.preset}", table, regenerate)
    print(f"median over frames: {summary['median_rms_disparity_px']:.3f} px, {summary['median_rms_depth_mm']:.3f} mm;"
          f" phantom {summary['phantom_seconds']} s, build {summary['build_seconds']} s")


if __name__ == "__main__":
    main()

"""Measure the built reference against the phantom's truth (the figures in docs/alignment.md).

    python examples/reference_accuracy.py OUT [--preset full] [--frames 8] [--starts 6]

Generates the phantom for both experiments in OUT, builds one SERV-CT dataset from
the two case folders with ``servct_reg.pipeline.build_dataset`` (exactly what
``servct-reg build`` does), and scores every frame with
``servct_reg.demo.reference_accuracy``: RMS disparity and depth error on the
pixels where the CT surface is within a voxel of the true surface and away from
depth edges, the all-pixel error, the inlier spread and the confidence. Writes
OUT/accuracy.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from servct_reg.align.optimise import AlignOptions
from servct_reg.case import read_case
from servct_reg.demo import reference_accuracy
from servct_reg.phantom.generate import PhantomOptions, PhantomResult, generate_phantom
from servct_reg.phantom.truth import load_truth
from servct_reg.pipeline import BuildOptions, build_dataset


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out")
    parser.add_argument("--preset", default="full")
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--starts", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reuse", action="store_true", help="reuse phantoms already in OUT (same options)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    out = Path(args.out)
    t0 = time.perf_counter()
    results = []
    for experiment in (1, 2):
        folder = out / f"expt{experiment}"
        phantom = PhantomOptions(experiment=experiment, frames=args.frames, seed=args.seed, preset=args.preset)
        if args.reuse and (folder / "case" / "case.toml").exists():
            ids = phantom.frame_ids()
            results.append(PhantomResult(folder, folder / "case" / "case.toml", folder / "truth", ids, {}))
        else:
            results.append(generate_phantom(folder, phantom, force=True))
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
    print("| frame | experiment | marks (px) | RMS disparity (px) | RMS depth (mm) | all-pixel RMS (px) | scored "
          "| spread (px) | shift (mm) | true offset (mm) | texture | confidence |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['id']:03d} | {r['experiment']} | {r['initial_rms_disparity_px']:.2f} | {r['rms_disparity_px']:.3f} | {r['rms_depth_mm']:.3f} | "
              f"{r['all_rms_disparity_px']:.2f} | {r['scored_fraction']:.0%} | {r['spread_px']:.3f} | "
              f"{r['shift_mm']:.2f} | {r['true_offset_mm']:.2f} | {r['texture_fraction']:.2f} | {r['confidence']} |")
    print(f"median over frames: {summary['median_rms_disparity_px']:.3f} px, {summary['median_rms_depth_mm']:.3f} mm;"
          f" phantom {summary['phantom_seconds']} s, build {summary['build_seconds']} s")


if __name__ == "__main__":
    main()

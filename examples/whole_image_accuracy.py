"""Measure the reference over the whole image against the phantom's truth (docs/alignment.md,
"The reference over the whole image").

    python examples/whole_image_accuracy.py --out OUT [--preset small|full] [--seed S ...] [--frames N]
        [--starts 3] [--phantom EXPT1_DIR --phantom EXPT2_DIR ...] [--arrays] [--docs docs]

For each seed (default 5 and 0), generates the phantom of both experiments (or reuses
the phantom folders given with ``--phantom``: two per seed, in the order of the
seeds), builds one SERV-CT dataset with ``servct_reg.pipeline.build_dataset`` (what
``servct-reg build`` does) and scores every frame with
``servct_reg.demo.reference_accuracy``, which is what the demo writes to
``truth_error.json``:

* over every pixel valid in both the reference and the truth: median absolute
  disparity error, Bad1, Bad3 and RMS; the same more than 2 px from a depth
  discontinuity of the truth;
* the floor: the TRUE surface rendered at the built pose, scored the same way (what
  the pose alone contributes; the rest is the CT surface's);
* the pose-only RMS (the scored pixels: CT surface within a voxel of the truth, away
  from depth edges);
* the uncertainty's calibration: the shares of pixels within one and two DisparityStd;
  the confident mask's share of the valid pixels and its Bad3;
* the frame's confidence and how it ranks the frames by their true error.

Writes OUT/whole_image.json, the Markdown table ``whole_image_<preset>`` (OUT/tables/;
with ``--docs`` and the full preset, into docs/alignment.md), and with ``--arrays`` each
frame's maps (reference, truth, floor, uncertainty and its parts) as
OUT/arrays/seed<S>_<id>.npz.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from servct_reg import frames
from servct_reg.align.optimise import AlignOptions
from servct_reg.case import read_case
from servct_reg.demo import reference_accuracy
from servct_reg.phantom.generate import PhantomOptions, generate_phantom
from servct_reg.phantom.scoring import true_maps
from servct_reg.phantom.truth import load_truth
from servct_reg.pipeline import BuildOptions, build_dataset
from servct_reg.reference import render_reference

import _common


def dump_arrays(path: Path, result, truth) -> None:
    """One frame's maps for a closer look (float32, NaN = none)."""
    ft = truth.frame(result.id)
    scene = ft.surface().scene(source=str(ft.surface_path))
    tm = true_maps(truth, ft, result.calibration, scene)
    floor = render_reference(scene, result.consensus.cam_from_ct, result.calibration.rectified)
    ref = result.reference
    arrays = {"disparity": ref.disparity, "depth": ref.depth_left, "occlusion": ref.occlusion_left,
              "true_disparity": tm.disparity, "true_depth": tm.depth, "floor_disparity": floor.disparity,
              "floor_occlusion": floor.occlusion_left}
    if result.uncertainty is not None:
        arrays["disparity_std"] = result.uncertainty.disparity_std
        arrays.update({f"std_{k}": v for k, v in result.uncertainty.parts.items()})
    np.savez_compressed(path, **{k: np.asarray(v, np.float32 if np.asarray(v).dtype.kind == "f" else None)
                                 for k, v in arrays.items()})


def pose_error(result, truth) -> dict:
    """The built pose's parameters minus the true pose's (rotations about the camera
    axes in degrees, shift along the shaft in mm), as the alignment parametrises them."""
    cal = result.calibration
    true_pose = frames.rigid(cal.R1, np.zeros(3)) @ truth.frame(result.id).left_raw_from_ct
    d = result.pose.params(result.consensus.cam_from_ct) - result.pose.params(true_pose)
    return {"rotation_deg": np.rad2deg(d[:3]).round(5).tolist(), "shift_mm": round(float(d[3]), 5)}


def spearman(a, b) -> float:
    """Spearman's rank correlation (ties averaged)."""
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def main(argv=None):
    parser = _common.parser(__doc__, phantom=True, preset="full", out="whole-image-output")
    parser.add_argument("--seed", type=int, action="append", help="phantom seed (repeatable; default 5 and 0)")
    parser.add_argument("--frames", type=int, help="frames per experiment (default 8 on the full preset, 1 on small)")
    parser.add_argument("--starts", type=int, default=3)
    parser.add_argument("--arrays", action="store_true", help="also write each frame's maps as .npz")
    parser.add_argument("--experiment", type=int, choices=(1, 2), action="append",
                        help="only this experiment (repeatable; default both)")
    args = parser.parse_args(argv)
    seeds = args.seed or [5, 0]
    if args.docs is not None and args.preset != "full":
        parser.error("--docs writes the full-preset table of docs/alignment.md: use --preset full")
    experiments = args.experiment or [1, 2]
    if args.phantom and len(args.phantom) != len(experiments) * len(seeds):
        parser.error("--phantom: give one phantom folder per experiment and seed")
    frames = args.frames or (8 if args.preset == "full" else 1)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.arrays:
        (out / "arrays").mkdir(exist_ok=True)
    rows, seconds = [], {}
    for n, seed in enumerate(seeds):
        t0 = time.perf_counter()
        if args.phantom:
            k = len(experiments)
            results = [_common.reuse_phantom(folder) for folder in args.phantom[k * n: k * n + k]]
        else:
            results = [generate_phantom(out / f"seed{seed}_expt{experiment}", PhantomOptions(
                experiment=experiment, frames=frames, seed=seed, preset=args.preset), force=True)
                       for experiment in experiments]
        options = replace(BuildOptions(), align=replace(AlignOptions(), n_starts=args.starts, seed=seed))
        t1 = time.perf_counter()
        built = build_dataset([r.case_path for r in results], out / f"dataset_seed{seed}", options, force=True)
        seconds[f"seed{seed}"] = {"phantom": round(t1 - t0), "build": round(time.perf_counter() - t1)}
        for r in results:
            truth = load_truth(r.truth_dir)
            for row in reference_accuracy(read_case(r.case_path), built, truth):
                result = built.frame(row["id"])
                row.update(seed=seed, low_confidence_reasons=result.consensus.low_confidence_reasons,
                           predicted=result.figures.get("uncertainty"), pose_error=pose_error(result, truth))
                rows.append(row)
                if args.arrays:
                    dump_arrays(out / "arrays" / f"seed{seed}_{row['id']:03d}.npz", result, truth)
    (out / "whole_image.json").write_text(json.dumps({"preset": args.preset, "starts": args.starts,
                                                      "seconds": seconds, "frames": rows}, indent=2) + "\n",
                                          encoding="utf-8")
    table = whole_image_table(rows)
    print(table)
    regenerate = _common.command("whole_image_accuracy.py", args, *sum((["--seed", str(s)] for s in seeds), []),
                                 *sum((["--experiment", str(e)] for e in args.experiment or ()), []),
                                 "--frames", str(frames), "--starts", str(args.starts))
    _common.publish_table(args, "alignment.md", f"whole_image_{args.preset}", table, regenerate)


def _f(x, fmt):
    return "-" if x is None or not np.isfinite(x) else format(x, fmt)


def whole_image_table(rows) -> str:
    """The per-frame table and a ranking line."""
    lines = ["| seed | frame | expt | median px | Bad1 % | Bad3 % | RMS px | away: RMS px | away: Bad3 % "
             "| floor median px | floor away RMS px | pose-only RMS px | within 1 sigma | within 2 sigma "
             "| sigma median px | confidence |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        w, a, fw, fa, u = (r[k] for k in ("whole_image", "away_from_edges", "floor_whole_image",
                                          "floor_away_from_edges", "uncertainty"))
        lines.append(
            f"| {r['seed']} | {r['id']:03d} | {r['experiment'].removeprefix('Experiment_')} "
            f"| {_f(w['median_abs_disparity_px'], '.3f')} | {_f(w['bad1_pct'], '.2f')} | {_f(w['bad3_pct'], '.2f')} "
            f"| {_f(w['rms_disparity_px'], '.2f')} | {_f(a['rms_disparity_px'], '.2f')} "
            f"| {_f(a['bad3_pct'], '.2f')} | {_f(fw['median_abs_disparity_px'], '.3f')} "
            f"| {_f(fa['rms_disparity_px'], '.2f')} | {_f(r['rms_disparity_px'], '.3f')} "
            f"| {_f(100 * u.get('within_1_sigma', np.nan), '.0f')} % "
            f"| {_f(100 * u.get('within_2_sigma', np.nan), '.1f')} % "
            f"| {_f(u.get('sigma_px_median', np.nan), '.3f')} | {r['confidence']} |")
    pose_only = [r["rms_disparity_px"] for r in rows]
    lines.append("")
    lines.append(f"Median over frames of the pose-only RMS: {np.median(pose_only):.3f} px.")
    return "\n".join(lines)


if __name__ == "__main__":
    main()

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
from servct_reg.reference import depth_edges, near_depth_edges, render_reference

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
    parser.add_argument("--tables-from", type=Path, metavar="JSON",
                        help="print (and with --docs publish) the table of an earlier run's whole_image.json")
    args = parser.parse_args(argv)
    if args.docs is not None:  # before a long run, not after it
        _common.check_markers(args.docs / "alignment.md", f"whole_image_{args.preset}")
    if args.tables_from is not None:
        run = json.loads(args.tables_from.read_text(encoding="utf-8"))
        return publish(args, run["frames"], run["command"], args.tables_from.parent / "arrays")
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
                           predicted=result.figures.get("uncertainty"), predicted_error=result.consensus.predicted,
                           texture_fraction=result.figures["texture_fraction"], pose_error=pose_error(result, truth))
                rows.append(row)
                if args.arrays:
                    dump_arrays(out / "arrays" / f"seed{seed}_{row['id']:03d}.npz", result, truth)
    regenerate = _common.command("whole_image_accuracy.py", args, *sum((["--seed", str(s)] for s in seeds), []),
                                 *sum((["--experiment", str(e)] for e in args.experiment or ()), []),
                                 "--frames", str(frames), "--starts", str(args.starts),
                                 *(["--arrays"] if args.arrays else []))
    (out / "whole_image.json").write_text(json.dumps({"preset": args.preset, "starts": args.starts,
                                                      "command": regenerate, "seconds": seconds, "frames": rows},
                                                     indent=2) + "\n", encoding="utf-8")
    publish(args, rows, regenerate, out / "arrays")


def outline_figures(arrays_dir: Path, rows) -> list:
    """Where the CT surface's outline differs from the truth's, per frame, from the maps
    ``--arrays`` wrote: the pixels within 3 px of a true depth discontinuity whose
    reference sees another surface (|error| > 3 px), per pixel of outline (the mean
    outline offset, px), and the share of them where the reference's nearer surface
    reaches past the true outline (an outward offset of the front surface)."""
    out = []
    for r in rows:
        path = arrays_dir / f"seed{r['seed']}_{r['id']:03d}.npz"
        if not path.is_file():
            continue
        a = np.load(path)
        e = a["disparity"] - a["true_disparity"]
        ok = (a["occlusion"] == 0) & np.isfinite(e)
        edges = depth_edges(a["true_depth"])
        band = near_depth_edges(a["true_depth"], 3)
        wrong = ok & band & (np.abs(e) > 3.0)
        length = edges.sum() / 2.0  # an edge is marked two pixels wide
        out.append({"seed": r["seed"], "id": r["id"], "outline_px": float(length),
                    "offset_px": float(wrong.sum() / max(length, 1.0)),
                    "outward_share": float(np.mean(e[wrong] > 0)) if wrong.any() else float("nan")})
    return out


def publish(args, rows, regenerate, arrays_dir=None):
    table = whole_image_table(rows)
    if arrays_dir is not None and arrays_dir.is_dir():
        figures = outline_figures(arrays_dir, rows)
        if figures:
            offsets = [f["offset_px"] for f in figures]
            outward = [f["outward_share"] for f in figures if np.isfinite(f["outward_share"])]
            table += (f"\n\nOutlines (pixels within 3 px of a true depth discontinuity whose reference sees "
                      f"another surface, per pixel of outline): median {np.median(offsets):.2f} px, "
                      f"{min(offsets):.2f}-{max(offsets):.2f} px over the frames; the reference's nearer surface "
                      f"reaches past the true outline on {100 * np.median(outward):.0f} % of them (median).")
    print(table)
    _common.publish_table(args, "alignment.md", f"whole_image_{args.preset}", table, regenerate)


def _f(x, fmt):
    return "-" if x is None or not np.isfinite(x) else format(x, fmt)


def whole_image_table(rows) -> str:
    """The per-frame table and a ranking line."""
    lines = ["| seed | frame | expt | median px | Bad1 % | Bad3 % | RMS px | away: RMS px | away: Bad3 % "
             "| floor median px | floor away RMS px | pose-only RMS px | within 1 sigma | within 2 sigma "
             "| sigma median px | confident: kept | confident: Bad3 % | confidence |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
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
            f"| {_f(u.get('sigma_px_median', np.nan), '.3f')} "
            f"| {_f(100 * r.get('confident', {}).get('kept_fraction', np.nan), '.1f')} % "
            f"| {_f(r.get('confident', {}).get('bad3_pct', np.nan), '.3f')} | {r['confidence']} |")
    pose_only = [r["rms_disparity_px"] for r in rows]
    lines.append("")
    lines.append(f"Median over frames of the pose-only RMS: {np.median(pose_only):.3f} px.")
    lines.append("")
    lines += ranking_lines(rows)
    return "\n".join(lines)


def ranking_lines(rows) -> list:
    """How the build's predictions rank the frames by their true error (Spearman), and
    the true errors of the frames it flags against the others."""
    true = {"median": [r["whole_image"]["median_abs_disparity_px"] for r in rows],
            "Bad3": [r["whole_image"]["bad3_pct"] for r in rows],
            "RMS": [r["whole_image"]["rms_disparity_px"] for r in rows]}
    predicted = {"predicted median": [r["predicted_error"]["median_abs_px"] for r in rows],
                 "predicted Bad3": [r["predicted_error"]["bad3_pct"] for r in rows],
                 "texture fraction (reversed)": [-r["texture_fraction"] for r in rows]}
    lines = ["| rank correlation (Spearman) | " + " | ".join(f"true {k}" for k in true) + " |",
             "|---|" + "---|" * len(true)]
    for name, values in predicted.items():
        lines.append(f"| {name} | " + " | ".join(f"{spearman(values, t):.2f}" for t in true.values()) + " |")
    low = [r for r in rows if r["confidence"] == "low"]
    high = [r for r in rows if r["confidence"] != "low"]
    lines.append("")
    for name, group in (("low", low), ("high", high)):
        if group:
            w = [r["whole_image"] for r in group]
            lines.append(f"- {len(group)} frames {name}-confidence: true median "
                         f"{min(x['median_abs_disparity_px'] for x in w):.3f}-"
                         f"{max(x['median_abs_disparity_px'] for x in w):.3f} px, Bad3 "
                         f"{min(x['bad3_pct'] for x in w):.2f}-{max(x['bad3_pct'] for x in w):.2f} %, RMS "
                         f"{min(x['rms_disparity_px'] for x in w):.2f}-{max(x['rms_disparity_px'] for x in w):.2f} px.")
    return lines


if __name__ == "__main__":
    main()

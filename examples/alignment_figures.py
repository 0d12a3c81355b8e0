"""Figures and the small-preset table for docs/alignment.md: overlays, the error against the truth.

    python examples/alignment_figures.py [--out docs/figures] [--phantom DIR] [--preset small] [--docs docs]

Generates a phantom (Experiment 1, one frame; or reuses ``--phantom DIR``) in a temporary
folder, runs the frame pipeline (servct_reg.pipeline.build_frame, 3 starts) and writes the
table ``alignment_small`` (RMS error against the truth of the initial pose, of the CT surface
at the true pose, of the built reference) and saves, at 40 % size:
``alignment_overlay.png`` (cross-eyed blended overlay and edges: right image on the
left), ``alignment_error.png`` (left image | signed disparity error of the built
reference against the truth on the scored pixels, -1..+1 px | the same for the
initial pose from the marks, -10..+10 px).
"""

from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from servct_reg import frames
from servct_reg.align.optimise import AlignOptions
from servct_reg.case import read_case
from servct_reg.phantom.generate import PhantomOptions, generate_phantom
from servct_reg.phantom.scoring import reference_error, scoring_mask, true_maps
from servct_reg.phantom.truth import load_truth
from servct_reg.pipeline import BuildOptions, build_frame, case_options, load_calibration
from servct_reg.reference import Occlusion, render_reference

import _common


def signed_error_image(error, valid, limit):
    """Blue (negative) to red (positive) error map, black where not scored."""
    t = np.clip(np.nan_to_num(error) / limit, -1, 1)
    img = np.zeros(error.shape + (3,), np.uint8)
    img[..., 2] = (255 * np.clip(t, 0, 1)).astype(np.uint8) + (255 * (1 - np.abs(t)) * 0.5).astype(np.uint8)
    img[..., 0] = (255 * np.clip(-t, 0, 1)).astype(np.uint8) + (255 * (1 - np.abs(t)) * 0.5).astype(np.uint8)
    img[..., 1] = (255 * (1 - np.abs(t)) * 0.5).astype(np.uint8)
    img[~valid] = 0
    return img


def shrink(img, scale=0.4):
    return cv2.resize(img, (round(img.shape[1] * scale), round(img.shape[0] * scale)), interpolation=cv2.INTER_AREA)


def save(path, img):
    cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def accuracy_table(res, tm, mask, true_pose) -> str:
    """RMS error against the truth of the initial pose, the CT surface at the true pose and
    the built reference (Markdown)."""
    stereo = res.calibration.rectified

    def error(ref, scored=True):
        return reference_error(ref.disparity, ref.depth_left, ref.occlusion_left, tm, mask if scored else None)

    init = error(render_reference(res.scene, res.initial_pose.cam_from_ct, stereo))
    at_truth = error(render_reference(res.scene, true_pose, stereo))
    built, everywhere = error(res.reference), error(res.reference, scored=False)
    share = built.n_pixels / max(everywhere.n_pixels, 1)
    rows = [("initial pose from the clicked marks", init.rms_disparity_px, None),
            ("CT surface at the TRUE pose (surface error alone)", at_truth.rms_disparity_px, at_truth.rms_depth_mm),
            (f"built reference (scored pixels, {share:.0%} of the valid ones)", built.rms_disparity_px,
             built.rms_depth_mm),
            ("built reference, every valid pixel", everywhere.rms_disparity_px, None)]
    lines = ["| | RMS disparity (px) | RMS depth (mm) |", "|---|---|---|"]
    lines += [f"| {label} | {disp:.2f} | {'-' if depth is None else f'{depth:.2f}'} |" for label, disp, depth in rows]
    return "\n".join(lines)


def main(argv=None):
    args = _common.parser(__doc__, phantom=True).parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        if args.phantom:
            result = _common.reuse_phantom(args.phantom[-1])
        else:
            result = generate_phantom(Path(tmp) / "p", PhantomOptions(experiment=1, frames=1, seed=0,
                                                                      preset=args.preset))
        case = read_case(result.case_path)
        truth = load_truth(result.truth_dir)
        calibration = load_calibration(case)
        inputs = case.frames[0]
        options = replace(BuildOptions(), align=replace(AlignOptions(), n_starts=3))
        res = build_frame(inputs, calibration, case_options(case, options))
        ft = truth.frame(inputs.id)
        tm = true_maps(truth, ft, calibration)
        true_pose = frames.rigid(calibration.R1, np.zeros(3)) @ ft.left_raw_from_ct
        mask = scoring_mask(res.scene, true_pose, calibration.rectified, tm, max(res.ct_spacing_mm))
        table = accuracy_table(res, tm, mask, true_pose)
        print(table)
        _common.publish_table(args, "alignment.md", "alignment_small", table,
                              _common.command("alignment_figures.py", args))
        ref = res.reference
        init = render_reference(res.scene, res.initial_pose.cam_from_ct, calibration.rectified)
        blended, edges = res.overlays
        save(out / "alignment_overlay.png", shrink(np.vstack([blended, edges]), 0.3))
        panels = [res.frame.left_bgr]
        for r, limit in ((ref, 1.0), (init, 10.0)):
            valid = mask & (r.occlusion_left == Occlusion.VALID) & np.isfinite(r.disparity)
            panels.append(signed_error_image(r.disparity - tm.disparity, valid, limit))
        save(out / "alignment_error.png", shrink(np.hstack(panels)))
    print(f"wrote {out / 'alignment_overlay.png'} and {out / 'alignment_error.png'}")


if __name__ == "__main__":
    main()

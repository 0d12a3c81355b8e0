"""Figures and the table for docs/scan.md: the scan's texture over a view, the CT and RGB references.

    python examples/scan_figures.py [--out docs/figures] [--phantom DIR] [--preset small]
                                    [--frames 1] [--starts 2] [--docs docs]

Generates an Experiment 2 phantom (``--frames`` frames, seed 0; or reuses ``--phantom DIR``)
in a temporary folder and builds its dataset twice with the library
(servct_reg.pipeline.build_dataset, ``--starts`` alignment starts), once with the scan's
texture left out of the alignment (``BuildOptions(texture="off")``) and once with it
(``texture="on"``). It writes the table ``scan_texture`` (per frame: ``ct_from_scan``
against the truth; texture off against on: the pose-only and whole-image error of
Reference_CT and the whole-image error of Reference_RGB, confidence) and saves, at 40 %
size, for the first frame of the texture-on build:

``scan_texture_overlay.png``: the registered scan's texture rendered into the rectified
left view and blended half and half over the endoscope image, at the initial pose (from
the clicked marks, left) and at the final pose (right); the endoscope image alone where
the scan has no surface.

``scan_references.png``: top row Reference_CT's disparity, Reference_RGB's disparity (one
colour scale, the true disparity's 1st to 99th percentile; black: no disparity) and the
scale bar's range in the image; middle row their left occlusion maps (SERV-CT colours:
black valid, red occluded, yellow outside the right view, blue no reference); bottom row
the signed disparity error of each against the phantom's truth on the pixels valid in
both (blue -1 px to red +1 px; black: not valid) and the left image.
"""

from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from servct_reg.align.optimise import AlignOptions
from servct_reg.case import read_case
from servct_reg.demo import scan_registration_error
from servct_reg.phantom.generate import PhantomOptions, generate_phantom
from servct_reg.phantom.scoring import reference_error, scoring_mask, true_maps
from servct_reg.phantom.truth import load_truth
from servct_reg.pipeline import BuildOptions, build_dataset
from servct_reg import frames
from servct_reg.reference import Occlusion, occlusion_to_bgr
from servct_reg.scan.texture import render_texture

import _common
from alignment_figures import save, shrink, signed_error_image


def texture_overlay(result, cam_from_ct):
    """The registered scan's texture in the left rectified view, blended over the image."""
    stereo = result.calibration.rectified
    stage = result.scan
    rgb = render_texture(stage.scan_in_ct, stage.target.scene, cam_from_ct, stereo.K1, stereo.image_size)
    left = result.frame.left_bgr.astype(np.float32)
    hit = np.isfinite(rgb[..., 0])
    tex = np.nan_to_num(rgb[..., ::-1]) * 255.0  # RGB [0, 1] -> BGR 0-255
    out = left.copy()
    out[hit] = 0.5 * left[hit] + 0.5 * tex[hit]
    return np.clip(out, 0, 255).astype(np.uint8)


def label(img, text):
    img = img.copy()
    cv2.putText(img, text, (20, 60), cv2.FONT_HERSHEY_SIMPLEX, 1.8, (255, 255, 255), 4, cv2.LINE_AA)
    return img


def disparity_image(disparity, lo, hi):
    """Disparity in a fixed colour scale (viridis), black where there is none."""
    t = np.clip((np.nan_to_num(disparity, nan=lo) - lo) / max(hi - lo, 1e-9), 0, 1)
    img = cv2.applyColorMap((255 * t).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    img[~np.isfinite(disparity)] = 0
    return img


def colour_bar(shape, lo, hi):
    """A vertical scale bar for :func:`disparity_image`, its ends labelled in px."""
    h, w = shape[:2]
    ramp = np.linspace(1, 0, h)[:, None].repeat(w // 6, axis=1)
    bar = cv2.applyColorMap((255 * ramp).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    img = np.full((h, w, 3), 40, np.uint8)
    img[:, w // 12: w // 12 + bar.shape[1]] = bar
    x = w // 12 + bar.shape[1] + 20
    for y, value in ((60, hi), (h - 30, lo)):
        cv2.putText(img, f"{value:.0f} px", (x, y), cv2.FONT_HERSHEY_SIMPLEX, 1.8, (255, 255, 255), 4, cv2.LINE_AA)
    cv2.putText(img, "disparity", (x, h // 2), cv2.FONT_HERSHEY_SIMPLEX, 1.8, (255, 255, 255), 4, cv2.LINE_AA)
    return img


def frame_figures(result, truth_frame, tm):
    """Per-frame errors against the truth (the demo's measures) for one build's frame."""
    calibration = result.calibration
    true_pose = frames.rigid(calibration.R1, np.zeros(3)) @ truth_frame.left_raw_from_ct
    mask = scoring_mask(result.scene, true_pose, calibration.rectified, tm, max(result.ct_spacing_mm))
    ref, rgb = result.reference, result.reference_rgb
    pose_only = reference_error(ref.disparity, ref.depth_left, ref.occlusion_left, tm, mask)
    whole = reference_error(ref.disparity, ref.depth_left, ref.occlusion_left, tm)
    whole_rgb = reference_error(rgb.disparity, rgb.depth_left, rgb.occlusion_left, tm)
    reg = scan_registration_error(result.scan.registration.ct_from_scan, truth_frame.ct_from_scan,
                                  result.scan.scan_in_ct.vertices)
    return {"pose_only": pose_only, "whole": whole, "whole_rgb": whole_rgb, "registration": reg,
            "confidence": result.consensus.confidence, "texture_used": result.texture.used}


def _e(error):
    return f"{error.median_abs_disparity_px:.2f} / {error.rms_disparity_px:.2f} / {error.bad3_pct:.1f}"


def texture_table(rows) -> str:
    """Markdown: one row per frame and build (texture off / on)."""
    lines = ["| frame | texture | `ct_from_scan` RMS mm / deg | Reference_CT pose-only | Reference_CT whole image "
             "| Reference_RGB whole image | confidence |",
             "|---|---|---|---|---|---|---|"]
    for frame_id, mode, f in rows:
        reg = f["registration"]
        used = mode if f["texture_used"] == (mode == "on") else f"{mode} (used: {f['texture_used']})"
        lines.append(f"| {frame_id:03d} | {used} | {reg['rms_mm']:.3f} / {reg['rotation_deg']:.3f} | "
                     f"{_e(f['pose_only'])} | {_e(f['whole'])} | {_e(f['whole_rgb'])} | {f['confidence']} |")
    lines.append("")
    lines.append("Errors against the phantom's truth as median |error| px / RMS px / Bad3 %; pose-only on the "
                 "scored pixels (the CT surface within a voxel of the true one, away from depth edges), whole "
                 "image on every pixel valid in both the reference and the truth.")
    return "\n".join(lines)


def references_figure(result, tm):
    ct, rgb = result.reference, result.reference_rgb
    finite = tm.disparity[np.isfinite(tm.disparity)]
    lo, hi = np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0)
    top = [label(disparity_image(ct.disparity, lo, hi), "Reference_CT disparity"),
           label(disparity_image(rgb.disparity, lo, hi), "Reference_RGB disparity"),
           colour_bar(ct.disparity.shape, lo, hi)]
    middle = [label(occlusion_to_bgr(ct.occlusion_left, "left"), "CT occlusion (left)"),
              label(occlusion_to_bgr(rgb.occlusion_left, "left"), "RGB occlusion (left)"),
              label(result.frame.left_bgr, "left image")]
    bottom = []
    for name, r in (("CT", ct), ("RGB", rgb)):
        valid = (r.occlusion_left == Occlusion.VALID) & np.isfinite(r.disparity) & np.isfinite(tm.disparity)
        bottom.append(label(signed_error_image(r.disparity - tm.disparity, valid, 1.0), f"{name} - truth, +-1 px"))
    bottom.append(np.full_like(result.frame.left_bgr, 40))
    return np.vstack([np.hstack(top), np.hstack(middle), np.hstack(bottom)])


def main(argv=None):
    p = _common.parser(__doc__, phantom=True)
    p.add_argument("--frames", type=int, default=1, help="frames of the generated phantom (default 1)")
    p.add_argument("--starts", type=int, default=2, help="alignment starts per frame (default 2)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.docs is not None:
        _common.check_markers(Path(args.docs) / "scan.md", "scan_texture")
    with tempfile.TemporaryDirectory() as tmp:
        if args.phantom:
            phantom = _common.reuse_phantom(args.phantom[-1])
        else:
            phantom = generate_phantom(Path(tmp) / "p", PhantomOptions(experiment=2, frames=args.frames, seed=0,
                                                                       preset=args.preset))
        case = read_case(phantom.case_path)
        if case.scan is None:
            raise SystemExit(f"{phantom.case_path}: the case names no [scan] (an Experiment 2 phantom has one)")
        truth = load_truth(phantom.truth_dir)
        builds = {}
        for mode in ("off", "on"):
            options = replace(BuildOptions(), texture=mode, align=replace(AlignOptions(), n_starts=args.starts))
            builds[mode] = build_dataset([phantom.case_path], Path(tmp) / f"dataset_{mode}", options)
        rows, maps = [], {}
        for inputs in case.frames:
            ft = truth.frame(inputs.id)
            for mode in ("off", "on"):
                result = builds[mode].frame(inputs.id)
                tm = maps.setdefault(inputs.id, true_maps(truth, ft, result.calibration))
                rows.append((inputs.id, mode, frame_figures(result, ft, tm)))
        table = texture_table(rows)
        print(table)
        extra = ["--frames", str(args.frames), "--starts", str(args.starts)]
        _common.publish_table(args, "scan.md", "scan_texture", table,
                              _common.command("scan_figures.py", args, *extra))

        first = builds["on"].frame(case.frames[0].id)
        overlays = [label(texture_overlay(first, first.initial_pose.cam_from_ct), "initial pose (marks)"),
                    label(texture_overlay(first, first.consensus.cam_from_ct), "final pose")]
        save(out / "scan_texture_overlay.png", shrink(np.hstack(overlays)))
        save(out / "scan_references.png", shrink(references_figure(first, maps[first.id]), 0.3))
    print(f"wrote {out / 'scan_texture_overlay.png'} and {out / 'scan_references.png'}")


if __name__ == "__main__":
    main()

"""Figures and the table for docs/scan.md: the scan's texture over a view, the CT and RGB references.

    python examples/scan_figures.py [--out docs/figures] [--phantom DIR] [--preset small]
                                    [--frames 1] [--starts 2] [--docs docs]

Generates an Experiment 2 phantom (``--frames`` frames, seed 0; or reuses ``--phantom DIR``)
in a temporary folder and builds its dataset twice with the library
(servct_reg.pipeline.build_dataset, ``--starts`` alignment starts), once with the scan's
texture left out of the alignment (``BuildOptions(texture="off")``) and once as
``--texture auto`` decides (``texture="auto"``: the texture on the low-texture views the
scan covers). It writes the table ``scan_texture`` (per frame: ``ct_from_scan`` against
the truth; off against auto: the pose-only and whole-image error of Reference_CT and the
whole-image error of Reference_RGB, confidence; what ``auto`` judged; the build times)
and saves, for the first frame of the ``auto`` build:

``scan_texture_overlay.png`` (half size): the registered scan's texture rendered into the
rectified left view at the initial pose (from the clicked marks, left) and at the final
pose (right). Top row: blended half and half over the endoscope image (the image alone
where the scan has no surface). Bottom row: the thin dark lines (vessels, black-hat
filter) of the endoscope image in magenta and of the rendered scan texture in green over
the grey image, white where they coincide; away from the scan's border and the image's
specular highlights.

``scan_references.png`` (30 % size): top row Reference_CT's disparity, Reference_RGB's
disparity (one colour scale, the true disparity's 1st to 99th percentile; black: no
disparity) and the scale; middle row their left occlusion maps (SERV-CT colours) and the
left image; bottom row the signed disparity error of each against the phantom's truth on
the pixels valid in both (blue -1 px to red +1 px; black: not valid) and the occlusion
colours' legend.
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

#: The builds compared in the same run: the texture never used, and ``--texture auto``.
MODES = ("off", "auto")


def _vessels(grey, mask):
    """Thin dark lines (vessels): the black-hat of the grey image, 0-1 between its 90th and
    99.5th percentile inside ``mask`` (so the image's noise stays dark)."""
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (11, 11))
    hat = cv2.morphologyEx(cv2.GaussianBlur(grey, (0, 0), 1.0), cv2.MORPH_BLACKHAT, kernel).astype(np.float32)
    hat[~mask] = 0
    lo, hi = np.percentile(hat[mask], [90, 99.5]) if mask.any() else (0.0, 1.0)
    return np.clip((hat - lo) / max(hi - lo, 1e-6), 0, 1)


def texture_overlay(result, cam_from_ct):
    """The registered scan's texture in the left rectified view at ``cam_from_ct``:
    (blended half and half over the image, vessel lines: the image's magenta, the scan's
    green, white where they coincide)."""
    stereo = result.calibration.rectified
    stage = result.scan
    rgb = render_texture(stage.scan_in_ct, stage.target.scene, cam_from_ct, stereo.K1, stereo.image_size)
    left = result.frame.left_bgr
    hit = np.isfinite(rgb[..., 0])
    tex = np.nan_to_num(rgb[..., ::-1]) * 255.0  # RGB [0, 1] -> BGR 0-255
    blend = left.astype(np.float32)
    blend[hit] = 0.5 * blend[hit] + 0.5 * tex[hit]
    # Lines away from the scan's border and the image's highlights (their edges are not texture).
    grey = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
    inner = cv2.erode(hit.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    inner &= ~cv2.dilate((grey > 200).astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    tex_grey = cv2.cvtColor(np.clip(tex, 0, 255).astype(np.uint8), cv2.COLOR_BGR2GRAY)
    image_lines, scan_lines = _vessels(grey, inner), _vessels(tex_grey, inner)
    lines = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR).astype(np.float32) * 0.5
    lines[hit] += 25
    lines[..., 0] += 255 * image_lines
    lines[..., 2] += 255 * image_lines
    lines[..., 1] += 255 * scan_lines
    return [np.clip(img, 0, 255).astype(np.uint8) for img in (blend, lines)]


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


def texture_table(rows, notes=()) -> str:
    """Markdown: one row per frame and build (texture off / on)."""
    lines = ["| frame | texture | `ct_from_scan` RMS mm / deg | Reference_CT pose-only | Reference_CT whole image "
             "| Reference_RGB whole image | confidence |",
             "|---|---|---|---|---|---|---|"]
    for frame_id, mode, f in rows:
        reg = f["registration"]
        used = f"{mode}: {'used' if f['texture_used'] else 'not used'}" if mode == "auto" else mode
        lines.append(f"| {frame_id:03d} | {used} | {reg['rms_mm']:.3f} / {reg['rotation_deg']:.3f} | "
                     f"{_e(f['pose_only'])} | {_e(f['whole'])} | {_e(f['whole_rgb'])} | {f['confidence']} |")
    lines.append("")
    lines.append("Errors against the phantom's truth as median |error| px / RMS px / Bad3 %; pose-only on the "
                 "scored pixels (the CT surface within a voxel of the true one, away from depth edges), whole "
                 "image on every pixel valid in both the reference and the truth.")
    lines += ["", *notes]
    return "\n".join(lines).strip()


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
    legend = np.full_like(result.frame.left_bgr, 40)
    for i, (text, colour) in enumerate((("valid", (0, 0, 0)), ("occluded in the right view", (0, 0, 255)),
                                        ("outside the right view", (0, 255, 255)), ("no reference", (255, 0, 0)))):
        y = 40 + 90 * i
        cv2.rectangle(legend, (20, y), (80, y + 60), colour, -1)
        cv2.rectangle(legend, (20, y), (80, y + 60), (200, 200, 200), 2)
        cv2.putText(legend, text, (100, y + 48), cv2.FONT_HERSHEY_SIMPLEX, 1.5, (255, 255, 255), 4, cv2.LINE_AA)
    bottom.append(legend)
    return np.vstack([np.hstack(top), np.hstack(middle), np.hstack(bottom)])


def main(argv=None):
    p = _common.parser(__doc__, phantom=True)
    p.add_argument("--frames", type=int, default=1,
                   help="frames of the generated phantom (default 1; ignored with --phantom)")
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
        for mode in MODES:
            options = replace(BuildOptions(), texture=mode, align=replace(AlignOptions(), n_starts=args.starts))
            builds[mode] = build_dataset([phantom.case_path], Path(tmp) / f"dataset_{mode}", options)
        rows, maps = [], {}
        for inputs in case.frames:
            ft = truth.frame(inputs.id)
            for mode in MODES:
                result = builds[mode].frame(inputs.id)
                tm = maps.setdefault(inputs.id, true_maps(truth, ft, result.calibration))
                rows.append((inputs.id, mode, frame_figures(result, ft, tm)))
        notes = ["What `--texture auto` judged at each frame's initial pose (the view's texture fraction; the "
                 "share of the view the scan covers; the share of that the texture score can use):"]
        for inputs in case.frames:
            d = builds["auto"].frame(inputs.id).texture
            notes.append(f"{inputs.id:03d}: {d.view_texture_fraction:.2f}, {d.scan_coverage:.0%}, "
                         f"{d.scan_textured_fraction:.0%}: {'used' if d.used else 'not used'}.")
        seconds = {mode: b.timings["total_seconds"] for mode, b in builds.items()}
        notes.append("Build time (every frame, this machine, shared with other jobs): texture off "
                     f"{seconds['off']:.0f} s, auto {seconds['auto']:.0f} s.")
        table = texture_table(rows, notes)
        print(table)
        extra = ["--frames", str(args.frames), "--starts", str(args.starts)]
        _common.publish_table(args, "scan.md", "scan_texture", table,
                              _common.command("scan_figures.py", args, *extra))

        first = builds["auto"].frame(case.frames[0].id)
        (b0, l0), (b1, l1) = (texture_overlay(first, pose) for pose in (first.initial_pose.cam_from_ct,
                                                                          first.consensus.cam_from_ct))
        overlays = np.vstack([np.hstack([label(b0, "initial pose (marks)"), label(b1, "final pose")]),
                              np.hstack([label(l0, "initial: vessel lines"), label(l1, "final: vessel lines")])])
        save(out / "scan_texture_overlay.png", shrink(overlays, 0.5))
        save(out / "scan_references.png", shrink(references_figure(first, maps[first.id]), 0.3))
    print(f"wrote {out / 'scan_texture_overlay.png'} and {out / 'scan_references.png'}")


if __name__ == "__main__":
    main()

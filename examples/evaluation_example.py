"""The example of docs/evaluation.md: both baselines scored on 16 textured planes.

Builds a synthetic SERV-CT dataset through the public API (``write_dataset``):
16 frames of 720x576 (f = 780 px, b = 5 mm, cx1 - cx2 = 8 px), each a plane with
a band-limited random texture, tilted by -25 to 25 degrees about the image's
vertical axis at 40-60 mm; frames 1-8 are Experiment_1 (a CT reference), frames
9-16 Experiment_2 (a CT reference and an "RGB" one 0.5 mm behind it). The images
and the reference maps are analytic (ray-plane intersections), not rendered by
the package. Then runs ``write_baseline`` with ``sgbm`` and ``quasidense`` and
scores both with ``evaluate_dataset``.

    python examples/evaluation_example.py [--out evaluation-output] [--docs docs]

Tables (docs/evaluation.md): ``evaluation_sgbm`` and ``evaluation_quasidense``
(the paper-layout tables), each with the baseline's time and coverage.
No phantom case is generated, so ``--preset`` changes nothing here.
"""

from __future__ import annotations

import os
import shutil
import time

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates

import servct_reg as sr

import _common

SIZE, F, B, DOFFS, CY = (720, 576), 780.0, 5.0, 8.0, 287.5
CX1 = 359.5
RGB_BEHIND_MM = 0.5
N_FRAMES = 16


def rig() -> sr.RectifiedStereo:
    P1 = np.array([[F, 0, CX1, 0], [0, F, CY, 0], [0, 0, 1, 0]])
    P2 = np.array([[F, 0, CX1 - DOFFS, -B * F], [0, F, CY, 0], [0, 0, 1, 0]])
    return sr.RectifiedStereo.from_matrices(P1, P2, SIZE)


def plane_hits(cx, centre_x, tilt, z0):
    """Depth and left-frame (x, y) of each pixel's ray from the camera at (centre_x, 0, 0)
    on the plane z = z0 + tan(tilt) x (left camera frame, rectified views share axes)."""
    w, h = SIZE
    dx = (np.arange(w) - cx)[None, :] / F
    dy = (np.arange(h) - CY)[:, None] / F
    t = np.tan(tilt)
    depth = np.broadcast_to((z0 + t * centre_x) / (1 - t * dx), (h, w))
    return depth, centre_x + depth * dx, depth * dy


def texture(seed, texels=320, extent_mm=80.0):
    """A band-limited random grey texture over the plane's (x, y), 0.25 mm texels."""
    tex = gaussian_filter(np.random.default_rng(seed).random((texels, texels)), 1.2)
    tex = (tex - tex.min()) / (tex.max() - tex.min())

    def sample(x, y):
        c = (np.stack([y, x]) + extent_mm / 2) / extent_mm * (texels - 1)
        return map_coordinates(tex, c.reshape(2, -1), order=3, mode="nearest").reshape(x.shape)

    return sample


def reference(stereo, tilt, z0) -> sr.ReferenceMaps:
    """Analytic maps; yellow (outside) where the corresponding pixel leaves the other image."""
    w = SIZE[0]
    depth_l, _, _ = plane_hits(stereo.cx1, 0.0, tilt, z0)
    depth_r, _, _ = plane_hits(stereo.cx2, B, tilt, z0)
    disparity = stereo.depth_to_disparity(depth_l)
    u = np.arange(w)[None, :]
    occ = []
    for col in (u - disparity, u + stereo.depth_to_disparity(depth_r)):
        codes = np.full(depth_l.shape, sr.Occlusion.VALID, np.uint8)
        codes[(col < -0.5) | (col >= w - 0.5)] = sr.Occlusion.OUTSIDE
        occ.append(codes)
    return sr.ReferenceMaps(np.array(depth_l), np.array(depth_r), disparity, occ[0], occ[1])


def frame(fid, stereo, tilt_deg, z0) -> sr.Frame:
    tilt = np.radians(tilt_deg)
    sample = texture(seed=fid)
    images = []
    for cx, centre_x in ((stereo.cx1, 0.0), (stereo.cx2, B)):
        _, x, y = plane_hits(cx, centre_x, tilt, z0)
        grey = np.clip(np.rint(sample(x, y) * 220 + 20), 0, 255).astype(np.uint8)
        images.append(np.repeat(grey[..., None], 3, axis=2))
    refs = {"CT": reference(stereo, tilt, z0)}
    if fid > N_FRAMES // 2:
        refs["RGB"] = reference(stereo, tilt, z0 + RGB_BEHIND_MM)
    return sr.Frame(fid, images[0], images[1], stereo, refs)


def experiments():
    stereo = rig()
    tilts = np.linspace(-25.0, 25.0, N_FRAMES)
    depths = 40.0 + 20.0 * ((5 * np.arange(N_FRAMES)) % N_FRAMES) / (N_FRAMES - 1)  # 40-60 mm, mixed with tilt
    frames = [frame(k + 1, stereo, tilts[k], depths[k]) for k in range(N_FRAMES)]
    disparities = np.concatenate([f.references["CT"].disparity.ravel() for f in frames])
    half = N_FRAMES // 2
    return [sr.Experiment("Experiment_1", frames[:half]), sr.Experiment("Experiment_2", frames[half:])], disparities


def main(argv=None):
    args = _common.parser(__doc__, preset_help="accepted for uniformity; no phantom is generated",
                          out="evaluation-output").parse_args(argv)
    out = args.out
    for sub in ("dataset", "sgbm", "quasidense", "scores_sgbm", "scores_quasidense"):
        shutil.rmtree(out / sub, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    exps, disparities = experiments()
    sr.write_dataset(out / "dataset", exps)
    dataset = f"{N_FRAMES} frames, reference disparities {disparities.min():.0f}-{disparities.max():.0f} px"
    print(dataset)
    regenerate = _common.command("evaluation_example.py", args)
    for method in ("sgbm", "quasidense"):
        t0 = time.perf_counter()
        report = sr.write_baseline(out / "dataset", out / method, method)
        seconds = time.perf_counter() - t0
        coverage = 100 * float(np.mean(list(report.coverage.values())))
        t0 = time.perf_counter()
        evaluation = sr.evaluate_dataset(out / "dataset", out / method)
        scoring = time.perf_counter() - t0
        evaluation.write(out / f"scores_{method}")
        summary = (f"{dataset}; `{method}`: {seconds:.0f} s for the {N_FRAMES} frames, {coverage:.0f} % of pixels "
                   f"with a disparity; scoring the {len(evaluation.samples)} samples took {scoring:.1f} s "
                   f"(wall clock; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs).")
        print(summary)
        print(evaluation.markdown_table())
        _common.publish_table(args, "evaluation.md", f"evaluation_{method}",
                              evaluation.markdown_table() + "\n" + summary + "\n", regenerate)


if __name__ == "__main__":
    main()

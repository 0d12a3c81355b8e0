"""Figures for docs/phantom.md: a phantom case and its truth.

Generates a one-frame small phantom (or reads an existing one) and draws

* ``phantom_ct.png``: CT slices: through the endoscope tip (metal streaks), and
  through an air pocket and a membrane, with the -700 HU contour (red), the
  true surface (green) and the hand edits (yellow add, blue remove);
* ``phantom_case_pair.png``: the raw stereo pair of the case;
* ``phantom_truth_maps.png``: the true rectified left image, disparity and
  left occlusion map, in the SERV-CT layout of ``truth/reference``;
* ``phantom_scan.png`` (Experiment 2, which has the textured scan): the scan's
  texture atlas and a rendering of the scan mesh in its own frame, textured and
  shaded, seen obliquely (holes and loose fragments show).

    python examples/phantom_figures.py [--out docs/figures] [--phantom DIR] [--preset small] [--seed S] [--experiment E]
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import SimpleITK as sitk

from servct_reg.case import read_case
from servct_reg.dataset import read_dataset
from servct_reg.phantom.anatomy import make_anatomy
from servct_reg.phantom.generate import PhantomOptions, generate_phantom
from servct_reg.phantom.truth import load_truth

import _common


def _window(hu, lo=-1000.0, hi=400.0):
    return (np.clip((hu.astype(np.float32) - lo) / (hi - lo), 0, 1) * 255).astype(np.uint8)


def _slice_index(image, point):
    i, j, k = image.TransformPhysicalPointToIndex(tuple(float(v) for v in point))
    return i, j, k


def _true_distance(anatomy, image, k, i0, j0, shape, scale, fascia):
    """Signed distance to the true surface (membranes included) at the pixel
    centres of an upscaled crop of slice k that starts at voxel (i0, j0)."""
    y, x = np.mgrid[0 : shape[0] * scale, 0 : shape[1] * scale]
    index = np.stack([i0 + (x.ravel() + 0.5) / scale - 0.5, j0 + (y.ravel() + 0.5) / scale - 0.5,
                      np.full(x.size, float(k))], axis=1)
    origin = np.array(image.GetOrigin())
    direction = np.array(image.GetDirection()).reshape(3, 3)
    points = origin + (index * np.array(image.GetSpacing())) @ direction.T
    d = anatomy.distance(points, fascia=fascia)[0]
    p = anatomy.to_anatomy(points)
    for membrane in anatomy.membranes:
        s, t, edge = membrane.sheet.mid_distance(p)
        d = np.minimum(d, np.where(edge > 0, np.abs(s) - 0.5 * t, np.inf))
    return d.reshape(y.shape)


def _contours(rgb, mask, colour):
    padded = np.pad(mask.astype(np.uint8), 1, mode="edge")
    contours, _ = cv2.findContours(padded, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE, offset=(-1, -1))
    # Drop the crop's own border, which is not a surface.
    h, w = mask.shape
    kept = [c[(c[:, 0, 0] > 0) & (c[:, 0, 0] < w - 1) & (c[:, 0, 1] > 0) & (c[:, 0, 1] < h - 1)][:, None]
            .reshape(-1, 1, 2) for c in contours]
    for c in kept:
        for p in c[:, 0]:
            rgb[p[1], p[0]] = colour


def _panel(anatomy, image, hu, labels, k, centre_ij, half, scale, fascia, title):
    """An RGB crop of slice k around (i, j): CT, edits, -700 HU contour, true surface."""
    i, j = centre_ij
    j0, j1 = max(j - half, 0), min(j + half, hu.shape[1])
    i0, i1 = max(i - half, 0), min(i + half, hu.shape[2])
    gray = _window(hu[k, j0:j1, i0:i1])
    big = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    rgb = cv2.cvtColor(big, cv2.COLOR_GRAY2BGR)
    lab = cv2.resize(labels[k, j0:j1, i0:i1], None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    tint = rgb.copy()
    tint[lab == 1] = (0, 220, 255)
    tint[lab == 2] = (255, 120, 0)
    rgb = cv2.addWeighted(rgb, 0.65, tint, 0.35, 0)
    # The threshold contour on the linearly interpolated CT, the true surface exactly.
    crop = hu[k, j0:j1, i0:i1].astype(np.float32)
    y, x = np.mgrid[0 : crop.shape[0] * scale, 0 : crop.shape[1] * scale]
    thr = cv2.remap(crop, ((x + 0.5) / scale - 0.5).astype(np.float32), ((y + 0.5) / scale - 0.5).astype(np.float32),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    true_d = _true_distance(anatomy, image, k, i0, j0, crop.shape, scale, fascia)
    _contours(rgb, true_d < 0, (0, 220, 0))
    _contours(rgb, thr > -700, (0, 0, 255))
    cv2.putText(rgb, title, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return rgb


def ct_figure(phantom_dir: Path, out: Path) -> None:
    truth = load_truth(phantom_dir / "truth")
    case = read_case(phantom_dir / "case" / "case.toml")
    frame, inputs = truth.frames[0], case.frames[0]
    anatomy = make_anatomy(truth.doc["generator"]["experiment"], truth.doc["generator"]["seed"])
    image = sitk.ReadImage(str(inputs.ct))
    hu = sitk.GetArrayFromImage(image)
    labels = sitk.GetArrayFromImage(sitk.ReadImage(str(inputs.segmentation_edits)))
    panels = []
    i, j, k = _slice_index(image, frame.tip_centre)
    whole = _window(hu[k])
    whole = cv2.cvtColor(cv2.resize(whole, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR), cv2.COLOR_GRAY2BGR)
    cv2.putText(whole, "axial slice through the endoscope tip", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (255, 255, 255), 1, cv2.LINE_AA)
    panels.append(whole)
    for name, title in (("pocket_fat", "air pocket under a fat lobule"), ("membrane_1", "membrane across a gap")):
        point = anatomy.landmark_ct(name)
        pi, pj, pk = _slice_index(image, point)
        panel = _panel(anatomy, image, hu, labels, pk, (pi, pj), 20, 8, frame.fascia, title)
        panels.append(cv2.resize(panel, (whole.shape[0], whole.shape[0]), interpolation=cv2.INTER_AREA))
    figure = np.concatenate(panels, axis=1)
    cv2.imwrite(str(out / "phantom_ct.png"), figure, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def pair_figure(phantom_dir: Path, out: Path) -> None:
    inputs = read_case(phantom_dir / "case" / "case.toml").frames[0]
    left, right = cv2.imread(str(inputs.left)), cv2.imread(str(inputs.right))
    pair = np.concatenate([left, right], axis=1)
    pair = cv2.resize(pair, None, fx=0.45, fy=0.45, interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(out / "phantom_case_pair.png"), pair, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def truth_figure(phantom_dir: Path, out: Path) -> None:
    truth = load_truth(phantom_dir / "truth")
    [experiment] = read_dataset(truth.reference_dir)
    files = experiment.files[0]
    stereo = files.read_stereo()
    maps = files.read_reference("CT", stereo)
    left = cv2.imread(str(files.left))
    disparity = maps.disparity
    valid = np.isfinite(disparity)
    lo, hi = np.percentile(disparity[valid], [1, 99])
    colour = cv2.applyColorMap((np.clip((disparity - lo) / (hi - lo), 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    colour[~valid] = 0
    cv2.putText(colour, f"disparity {lo:.0f}-{hi:.0f} px", (8, 26), cv2.FONT_HERSHEY_SIMPLEX, 0.8,
                (255, 255, 255), 2, cv2.LINE_AA)
    occlusion = cv2.imread(str(files.map_path("CT", "OcclusionL")))
    figure = np.concatenate([left, colour, occlusion], axis=1)
    figure = cv2.resize(figure, None, fx=0.4, fy=0.4, interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(out / "phantom_truth_maps.png"), figure, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def scan_figure(phantom_dir: Path, out: Path) -> bool:
    from servct_reg.render import SurfaceScene
    from servct_reg.scan.mesh import ScanMesh
    from servct_reg import frames

    truth = load_truth(phantom_dir / "truth")
    if truth.scan is None:
        return False
    import trimesh

    mesh = trimesh.load(phantom_dir / "case" / truth.scan["mesh"], process=False, force="mesh")
    uv = np.asarray(mesh.visual.uv)
    texture = np.asarray(mesh.visual.material.image.convert("RGB"), dtype=np.uint8)
    faces = np.asarray(mesh.faces)
    scan = ScanMesh(np.asarray(mesh.vertices), faces, uv[faces], texture, source="scan.obj")
    # View the scan as it sits over the CT: from 300 mm above the cavity, tilted 20 degrees.
    in_ct = scan.transformed(truth.frames[0].ct_from_scan)
    anatomy = make_anatomy(truth.doc["generator"]["experiment"], truth.doc["generator"]["seed"])
    towards = -anatomy.ct_from_anatomy[:3, 1]
    target = anatomy.to_ct([0.0, 30.0, 0.0])[0]
    tilt = anatomy.ct_from_anatomy[:3, 2]
    eye = target + 300.0 * (np.cos(np.radians(20)) * towards + np.sin(np.radians(20)) * tilt)
    forward = (target - eye) / np.linalg.norm(target - eye)
    up = anatomy.ct_from_anatomy[:3, 2]
    right = np.cross(forward, -up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward])
    cam_from_ct = frames.rigid(rot, -rot @ eye)
    size = (900, 700)
    K = np.array([[1100.0, 0, size[0] / 2], [0, 1100.0, size[1] / 2], [0, 0, 1]])
    scene = SurfaceScene(in_ct.vertices, in_ct.triangles, source="scan")
    view = scene.render_view(cam_from_ct, K, size)
    colour = scan.colour_at(view.triangle_ids, view.barycentric)
    rays = view.directions / np.linalg.norm(view.directions, axis=-1, keepdims=True)
    lambert = np.abs(np.einsum("hwk,hwk->hw", view.normals, rays))
    render = np.nan_to_num(colour * (0.35 + 0.65 * lambert[..., None]), nan=0.0)
    render = np.ascontiguousarray((np.clip(render, 0, 1) * 255).astype(np.uint8)[..., ::-1])
    atlas = np.ascontiguousarray(texture[..., ::-1])
    scale = size[1] / atlas.shape[0]
    atlas = cv2.resize(atlas, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    figures = truth.scan["figures"]
    cv2.putText(atlas, f"texture atlas {texture.shape[1]}x{texture.shape[0]}", (8, 22),
                cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(render, f"scan: {figures['n_vertices']} vertices at {figures['spacing_mm']} mm, "
                f"{100 * figures['hole_fraction']:.0f}% holes", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                (255, 255, 255), 1, cv2.LINE_AA)
    figure = np.concatenate([atlas, render], axis=1)
    cv2.imwrite(str(out / "phantom_scan.png"), figure, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return True


def main():
    parser = _common.parser(__doc__, phantom=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--experiment", type=int, default=1)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        phantom_dir = _common.reuse_phantom(args.phantom[-1]).root if args.phantom else None
        if phantom_dir is None:
            phantom_dir = Path(tmp) / "phantom"
            start = time.perf_counter()
            result = generate_phantom(phantom_dir, PhantomOptions(experiment=args.experiment, frames=1,
                                                                  seed=args.seed, preset=args.preset))
            print(f"generated a one-frame {args.preset} phantom in {time.perf_counter() - start:.1f} s: "
                  + ", ".join(f"{k} {v:.1f} s" for k, v in result.timings.items()))
        ct_figure(phantom_dir, args.out)
        pair_figure(phantom_dir, args.out)
        truth_figure(phantom_dir, args.out)
        names = ["phantom_ct.png", "phantom_case_pair.png", "phantom_truth_maps.png"]
        if scan_figure(phantom_dir, args.out):
            names.append("phantom_scan.png")
    for name in names:
        path = args.out / name
        print(f"{path}: {path.stat().st_size // 1024} KiB")


if __name__ == "__main__":
    main()

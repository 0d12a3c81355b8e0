"""Figures for docs/ct.md: segmentation, surface and endoscope geometry on a phantom frame.

Generates (or reads) a phantom case (``servct-reg phantom``: Experiment 1, a
30-degree scope viewing bowel loops with a membrane), runs the CT stages as
``servct-reg segment`` does, prints what they measured against the phantom's
truth, and writes:

- ``ct_slice.png``: the CT resliced through the shaft axis, with the tissue
  mask (yellow), the hand edits (green: added, magenta: removed), the endoscope
  mask (blue), the surface mesh's cut (red) and the measured axis, tip face
  centre and normal (white);
- ``ct_endoscope.png``: the meshed surfaces from the side (cut away in front of
  the tip), with the measured
  shaft axis (yellow), tip face normal (magenta), the marks (left red, right
  green) and the initial camera axes from them (x red, y green, z blue);
- ``ct_initial_view.png``: the surface seen from the initial pose of the marks.

    python examples/ct_figures.py [--out docs/figures] [--phantom DIR | --case CASE.toml] [--preset small]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import trimesh
from scipy import ndimage

from servct_reg import frames
from servct_reg.case import read_case
from servct_reg.ct.endoscope import EndoscopeOptions, locate_endoscope
from servct_reg.ct.io import read_ct
from servct_reg.ct.segment import read_edits, segment
from servct_reg.ct.surface import SurfaceOptions, extract_surface, surface_from_segmentation
from servct_reg.initial_pose import initial_pose, marks_on_tip
from servct_reg.markups import read_marks
from servct_reg.render import SurfaceScene

import _common


def save(path, img):
    cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def unit(v):
    return np.asarray(v, float) / np.linalg.norm(v)


def side_frame(g):
    """Unit vectors: ``look`` across the shaft (the bevel seen in profile), ``down`` along the shaft."""
    tilt = g.tip_face_normal - (g.tip_face_normal @ g.axis) * g.axis
    if np.linalg.norm(tilt) < 1e-3:
        tilt = np.cross(g.axis, [0.0, 0.0, 1.0])
    look = unit(np.cross(g.axis, tilt))
    down = unit(g.axis - (g.axis @ look) * look)
    return look, down


def slice_figure(ct, seg, edits, surface, g, path, half=(60.0, 55.0), px=0.2):
    look, down = side_frame(g)
    across = np.cross(down, look)
    centre = g.tip_face_centre + 40.0 * g.tip_face_normal  # the anatomy in view
    us = np.arange(-half[0], half[0], px)
    vs = np.arange(-half[1], half[1], px)
    V, U = np.meshgrid(vs, us, indexing="ij")
    pts = centre + U[..., None] * across + V[..., None] * down
    zyx = ct.physical_to_zyx(pts.reshape(-1, 3)).T
    hu = ndimage.map_coordinates(ct.array.astype(np.float32), zyx, order=1, mode="nearest").reshape(V.shape)

    def nearest(mask):
        return ndimage.map_coordinates(mask.astype(np.uint8), zyx, order=0, mode="constant").reshape(V.shape)

    img = cv2.cvtColor(np.clip((hu + 1000) / 1400 * 255, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    blue = img.copy()
    blue[nearest(seg.endoscope) > 0] = (200, 90, 20)
    img = cv2.addWeighted(img, 0.5, blue, 0.5, 0)

    def contour(mask, colour):
        cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, cs, -1, colour, 1, cv2.LINE_AA)

    contour(nearest(seg.tissue), (0, 220, 255))
    contour(nearest(edits == 1), (60, 230, 60))
    contour(nearest(edits == 2), (230, 60, 230))

    def to_px(p):
        rel = np.atleast_2d(p) - centre
        return np.stack([(rel @ across + half[0]) / px, (rel @ down + half[1]) / px], -1)

    mesh = trimesh.Trimesh(surface.vertices, surface.triangles, process=False)
    segments = trimesh.intersections.mesh_plane(mesh, look, centre)
    for a, b in to_px(segments.reshape(-1, 3)).reshape(-1, 2, 2):
        cv2.line(img, tuple(np.rint(a).astype(int)), tuple(np.rint(b).astype(int)), (40, 40, 255), 1, cv2.LINE_AA)
    a0, a1 = to_px([g.tip_face_centre - 80 * g.axis, g.tip_face_centre])
    cv2.line(img, tuple(np.rint(a0).astype(int)), tuple(np.rint(a1).astype(int)), (255, 255, 255), 1, cv2.LINE_AA)
    c0, c1 = to_px([g.tip_face_centre, g.tip_face_centre + 12 * g.tip_face_normal])
    cv2.arrowedLine(img, tuple(np.rint(c0).astype(int)), tuple(np.rint(c1).astype(int)), (255, 255, 255), 1,
                    cv2.LINE_AA, tipLength=0.25)  # fmt: skip
    bar = int(round(20 / px))
    h = img.shape[0]
    cv2.line(img, (15, h - 20), (15 + bar, h - 20), (255, 255, 255), 2)
    cv2.putText(img, "20 mm", (15, h - 28), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    save(path, img)


def shaded(scene, n_tissue, cam_from_ct, K, size):
    view = scene.render_view(cam_from_ct, K, size)
    d = view.directions / np.linalg.norm(view.directions, axis=-1, keepdims=True)
    lam = np.abs(np.einsum("hwc,hwc->hw", np.nan_to_num(view.normals), d))
    colour = np.where((view.triangle_ids < n_tissue)[..., None], [150, 175, 225], [210, 150, 90])
    img = (colour * (0.25 + 0.75 * lam[..., None])).astype(np.uint8)
    img[~view.hit] = (40, 30, 30)
    return np.ascontiguousarray(img)


def project(points, cam_from_ct, K):
    p = frames.apply(cam_from_ct, np.atleast_2d(points))
    uv = (p[:, :2] / p[:, 2:]) * [K[0, 0], K[1, 1]] + K[:2, 2]
    return [tuple(int(round(c)) for c in q) for q in uv]


def main(argv=None) -> int:
    parser = _common.parser(__doc__, phantom=True)
    parser.add_argument("--case", help="a case.toml of one's own (no truth to compare with)")
    args = parser.parse_args(argv)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        truth = None
        if args.case:
            case = read_case(args.case)
        elif args.phantom:
            from servct_reg.phantom.truth import load_truth

            result = _common.reuse_phantom(args.phantom[-1])
            case, truth = read_case(result.case_path), load_truth(result.truth_dir)
        else:
            from servct_reg.phantom.generate import PhantomOptions, generate_phantom
            from servct_reg.phantom.truth import load_truth

            t0 = time.perf_counter()
            result = generate_phantom(Path(tmp) / "phantom", PhantomOptions(experiment=1, frames=1,
                                                                                  preset=args.preset))
            case, truth = read_case(result.case_path), load_truth(result.truth_dir)
            print(f"phantom generated in {time.perf_counter() - t0:.0f} s")
        frame = case.frames[0]
        ct = read_ct(frame.ct)
        edits = read_edits(frame.segmentation_edits, ct) if frame.segmentation_edits else np.zeros(ct.shape, np.uint8)
        marks = read_marks(frame.marks)
    seg = segment(ct, edits=edits)
    surface = surface_from_segmentation(ct, seg)
    g = locate_endoscope(ct, seg.endoscope, seg.tissue, EndoscopeOptions(scope_angle_deg=case.scope_angle_deg))
    pose = initial_pose(marks)
    scope_mesh = extract_surface(ct, seg.endoscope, g.level_hu, SurfaceOptions(target_triangles=20_000))
    print(f"tissue {seg.tissue_voxels} voxels (edits +{seg.edit_added} -{seg.edit_removed}); surface "
          f"{surface.n_triangles} triangles, {surface.route} route, {surface.seconds['total']:.1f} s")  # fmt: skip
    print(f"endoscope: radius {g.radius_mm:.2f} mm, bevel {g.bevel_deg:.1f} deg; "
          f"marks vs tip: {marks_on_tip(marks, g)}")
    if truth is not None:
        ft = truth.frame(frame.id)
        print(f"vs truth: axis {np.degrees(np.arccos(min(1.0, g.axis @ ft.shaft_direction))):.2f} deg, tip face "
              f"centre {np.linalg.norm(g.tip_face_centre - ft.tip_centre):.2f} mm")  # fmt: skip

    slice_figure(ct, seg, edits, surface, g, out_dir / "ct_slice.png")

    look, down = side_frame(g)
    # Cut-away: the tissue on the viewer's side of the tip is left out of the side view.
    tri_c = surface.vertices[surface.triangles].mean(axis=1)
    behind = surface.triangles[(tri_c - g.tip_face_centre) @ look > -8.0]
    both = SurfaceScene(np.concatenate([surface.vertices, scope_mesh.vertices]),
                        np.concatenate([behind, scope_mesh.triangles + len(surface.vertices)]))  # fmt: skip
    size, K = (640, 480), np.array([[640.0, 0, 319.5], [0, 640.0, 239.5], [0, 0, 1]])
    eye = g.tip_face_centre + 15 * g.axis - 130 * look
    x = np.cross(down, look)
    rot = np.stack([x, down, look])
    side = frames.rigid(rot, -rot @ eye)
    img = shaded(both, len(behind), side, K, size)
    a0, a1 = project([g.tip_face_centre - 60 * g.axis, g.tip_face_centre + 25 * g.axis], side, K)
    cv2.line(img, a0, a1, (0, 230, 255), 1, cv2.LINE_AA)
    c, n = project([g.tip_face_centre, g.tip_face_centre + 15 * g.tip_face_normal], side, K)
    cv2.arrowedLine(img, c, n, (255, 0, 255), 2, cv2.LINE_AA, tipLength=0.2)
    ct_from_cam = frames.invert(pose.cam_from_ct)
    for axis_vec, colour in zip(ct_from_cam[:3, :3].T, [(0, 0, 255), (0, 200, 0), (255, 80, 0)]):
        p0, p1 = project([ct_from_cam[:3, 3], ct_from_cam[:3, 3] + 10 * axis_vec], side, K)
        cv2.arrowedLine(img, p0, p1, colour, 2, cv2.LINE_AA, tipLength=0.25)
    for p, colour in ((marks.left_camera, (0, 0, 255)), (marks.right_camera, (0, 200, 0))):
        cv2.circle(img, project(p, side, K)[0], 3, colour, -1, cv2.LINE_AA)
    save(out_dir / "ct_endoscope.png", img)

    K2 = np.array([[560.0, 0, 359.5], [0, 560.0, 287.5], [0, 0, 1]])
    tissue = SurfaceScene(surface.vertices, surface.triangles)  # the camera sits on the scope's face
    save(out_dir / "ct_initial_view.png", shaded(tissue, surface.n_triangles, pose.cam_from_ct, K2, (720, 576)))
    print("wrote", ", ".join(str(p) for p in sorted(out_dir.glob("ct_*.png"))))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Figures for docs/phantom-imaging.md: a demo scene seen by the phantom's endoscope.

The scene is built here from trimesh primitives (a bumpy cavity wall, a kidney,
a liver lobe, bowel loops, fat lobules, a membrane), not from the phantom's
anatomy, so the figure shows the optics and imaging alone.

    python examples/phantom_imaging_figures.py [--out docs/figures] [--docs docs]

Table (docs/phantom-imaging.md): ``phantom_chessboard_calibration``, the rendered
chessboards of rig (1, 0) (16 pairs) and rig (2, 0) (14 pairs) detected with plain
``cv2.findChessboardCornersSB`` and calibrated with ``cv2.stereoCalibrate(..., flags=0)``,
against the true corners and rig. No phantom case is generated, so ``--preset``
changes nothing here.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import trimesh

from servct_reg.calibration import match_corner_order
from servct_reg.phantom.chessboard import render_chessboard_pairs
from servct_reg.phantom.imaging import ImagingOptions, render_raw_pair
from servct_reg.phantom.materials import Material
from servct_reg.phantom.optics import da_vinci_rig
from servct_reg.phantom.texture import surface_albedo
from servct_reg.render import SurfaceScene

import _common


def _ellipsoid(centre, radii, subdivisions=5):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return trimesh.Trimesh(m.vertices * radii + centre, m.faces, process=False)


def demo_scene(seed: int = 0):
    """Meshes in camera-like coordinates (z forward from an endoscope at the origin)."""
    rng = np.random.default_rng(seed)
    parts = []
    # Cavity wall: a bumpy bowl behind everything, facing the camera.
    n = 220
    x, y = np.meshgrid(np.linspace(-120, 120, n), np.linspace(-100, 100, n))
    z = 120 - 0.004 * (x**2 + y**2) + 3 * np.sin(x / 9) * np.cos(y / 11) + rng.normal(0, 0.05, x.shape)
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
    parts.append((trimesh.Trimesh(v, faces, process=False), Material.CAVITY_WALL))
    parts.append((_ellipsoid([-18, 8, 75], [16, 24, 11]), Material.KIDNEY))
    parts.append((_ellipsoid([30, -28, 70], [34, 18, 8]), Material.LIVER))
    for cx, cy, cz, r in ((10, 30, 62, 9), (35, 25, 66, 8)):
        tube = trimesh.creation.capsule(height=40, radius=r, count=[48, 48])
        tube.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2.3, [0, 1, 0.3]))
        tube.apply_translation([cx, cy, cz])
        parts.append((tube, Material.BOWEL))
    for cx, cy, cz in ((-42, -20, 88), (-40, 32, 84), (0, -5, 84)):
        parts.append((_ellipsoid([cx, cy, cz], [9, 7, 6], 4), Material.FAT))
    sheet = trimesh.creation.cylinder(radius=9.0, height=0.2, sections=64)  # a thin membrane disc
    sheet.apply_translation([24, 26, 56])
    parts.append((sheet, Material.MEMBRANE))
    vertices, faces, materials, offset = [], [], [], 0
    for mesh, material in parts:
        vertices.append(mesh.vertices)
        faces.append(mesh.faces + offset)
        materials.append(np.full(len(mesh.faces), int(material)))
        offset += len(mesh.vertices)
    return np.concatenate(vertices), np.concatenate(faces), np.concatenate(materials)


def texture_swatches(size_mm=30.0, n=180):
    """One 30 mm square of each material's albedo (display gamma), labelled."""
    y, x = np.mgrid[0:n, 0:n] * (size_mm / n)
    points = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1) + [-140.0, 90.0, 230.0]
    tiles = []
    for material in Material:
        albedo = surface_albedo(points, np.full(len(points), int(material)), seed=7)
        tile = np.ascontiguousarray((albedo ** (1 / 2.2) * 255).round().astype(np.uint8).reshape(n, n, 3)[..., ::-1])
        cv2.putText(tile, material.name.lower(), (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
        tiles.append(tile)
    return np.concatenate(tiles, 1)


def chessboard_calibration(experiment, seed, n_pairs):
    """Plain OpenCV on the rendered boards of ``da_vinci_rig(experiment, seed)``: one table row."""
    rig = da_vinci_rig(experiment, seed)
    pairs = render_chessboard_pairs(rig, n_poses=n_pairs, seed=seed)
    obj, left, right, found, errors = [], [], [], 0, []
    for p in pairs:
        corners = []
        for image, truth in ((p.left_bgr, p.corners_left), (p.right_bgr, p.corners_right)):
            ok, c = cv2.findChessboardCornersSB(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), p.board)
            found += bool(ok)
            if ok:  # the detector may number the symmetric board from another corner
                c, _ = match_corner_order(np.asarray(truth, np.float64), c.reshape(-1, 2).astype(np.float64), p.board)
                errors.append(np.linalg.norm(c - truth, axis=1))
            corners.append(c.astype(np.float32) if ok else None)
        if all(c is not None for c in corners):
            obj.append(p.object_points.astype(np.float32))
            left.append(corners[0])
            right.append(corners[1])
    rms, K1, _, K2, _, _, T, _, _ = cv2.stereoCalibrate(obj, left, right, None, None, None, None, rig.image_size,
                                                        flags=0)
    f_err = [100 * abs(K[i, i] / Kt[i, i] - 1) for K, Kt in ((K1, rig.K1), (K2, rig.K2)) for i in (0, 1)]
    pp = max(np.linalg.norm(K[:2, 2] - Kt[:2, 2]) for K, Kt in ((K1, rig.K1), (K2, rig.K2)))
    e = np.concatenate(errors)
    return (f"| Expt. {experiment} (rig seed {seed}), {n_pairs} pairs | {found}/{2 * n_pairs} | "
            f"{np.sqrt(np.mean(e ** 2)):.2f} px | {rms:.2f} px | {min(f_err):.2f}-{max(f_err):.2f} % | "
            f"{pp:.1f} px | {100 * abs(np.linalg.norm(T) / rig.baseline - 1):.2f} % |")


def main(argv=None):
    args = _common.parser(__doc__, preset_help="accepted for uniformity; no phantom is generated").parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rig = da_vinci_rig(1, 0)
    vertices, faces, materials = demo_scene()
    # Put the demo in CT coordinates far from the origin, as a real scan would be.
    ct_from_cam = np.eye(4)
    ct_from_cam[:3, 3] = [-142.0, 87.5, 230.0]
    ct_from_cam[2, 3] -= 35.0  # camera 35 mm farther back
    scene = SurfaceScene(vertices + [-142.0, 87.5, 230.0], faces)
    left_raw_from_ct = np.linalg.inv(ct_from_cam)
    t = time.time()
    pair = render_raw_pair(scene, materials, rig, left_raw_from_ct, seed=1, texture_seed=7)
    print(f"raw pair ({scene.n_triangles} triangles): {time.time() - t:.2f} s")
    half = dict(fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    raw_pair = np.concatenate([pair.left_bgr, pair.right_bgr], 1)
    cv2.imwrite(str(out / "phantom_raw_pair.png"), cv2.resize(raw_pair, None, **half))
    cv2.imwrite(str(out / "phantom_textures.png"), texture_swatches())
    t = time.time()
    boards = render_chessboard_pairs(rig, n_poses=4, seed=0, options=ImagingOptions())
    print(f"4 chessboard pairs: {time.time() - t:.2f} s")
    grid = np.concatenate([np.concatenate([b.left_bgr for b in boards[:2]], 1),
                           np.concatenate([b.left_bgr for b in boards[2:]], 1)], 0)
    grid = cv2.cvtColor(cv2.resize(grid, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY)
    cv2.imwrite(str(out / "phantom_chessboards.png"), grid)  # grey keeps the figure small
    t = time.time()
    rows = [chessboard_calibration(1, 0, 16), chessboard_calibration(2, 0, 14)]  # Expt. 2: the paper's 14 pairs
    print(f"chessboard calibrations (30 pairs): {time.time() - t:.1f} s")
    table = "\n".join(["| rig, pairs | found | corner error (RMS) | reprojection RMS | f error | principal point "
                       "| baseline |", "| --- | --- | --- | --- | --- | --- | --- |", *rows])
    print(table)
    _common.publish_table(args, "phantom-imaging.md", "phantom_chessboard_calibration", table,
                          _common.command("phantom_imaging_figures.py", args, "--out", "docs/figures"))


if __name__ == "__main__":
    main()

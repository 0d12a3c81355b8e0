"""The phantom's case folder and truth (servct-reg phantom, small preset).

The test run's small one-frame Experiment 1 phantom (tests/conftest.py) is read
back only through public formats (NIfTI via SimpleITK, PNG via OpenCV, Slicer markups, JSON,
TOML). Ground truth is the phantom's own truth folder, except where a test says
"analytic" or uses an independent route (OpenCV projection, SimpleITK
geometry, the CT's voxels) to check the truth itself.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import open3d as o3d
import pytest
import SimpleITK as sitk
import trimesh
from scipy.ndimage import binary_dilation, map_coordinates
from scipy.spatial.transform import Rotation
from skimage.measure import marching_cubes

import analytic
from servct_reg import frames, markups
from servct_reg.cli import main
from servct_reg.dataset import read_dataset
from servct_reg.initial_pose import cam_from_marks
from servct_reg.phantom.anatomy import make_anatomy
from servct_reg.phantom.ct import CTGeometry, CTModel, ct_grid, synthesize_ct, tissue_occupancy
from servct_reg.phantom.generate import PhantomOptions, generate_phantom
from servct_reg.phantom.materials import Material
from servct_reg.phantom.optics import da_vinci_rig
from servct_reg.phantom.truth import load_truth
from servct_reg.reference import Occlusion, render_reference
from servct_reg.render import SurfaceScene, pinhole_directions
from servct_reg.stereo import RectifiedStereo

SEED = 0


@pytest.fixture(scope="module")
def phantom(phantom_expt1):
    # The test run's Experiment 1 phantom (tests/conftest.py): small preset, one frame, seed 0.
    result, truth, case = phantom_expt1.result, phantom_expt1.truth, phantom_expt1.case
    inputs = case.frames[0]
    image = sitk.ReadImage(str(inputs.ct))
    edits_image = sitk.ReadImage(str(inputs.segmentation_edits))
    return SimpleNamespace(
        result=result, truth=truth, case=case, inputs=inputs, frame=truth.frames[0],
        image=image, hu=sitk.GetArrayFromImage(image), edits=sitk.GetArrayFromImage(edits_image),
        edits_image=edits_image, anatomy=make_anatomy(1, SEED),
    )


def voxel_points(image, index_kji) -> np.ndarray:
    """Physical (LPS mm) points of array indices (k, j, i) through the image's geometry."""
    origin = np.array(image.GetOrigin())
    direction = np.array(image.GetDirection()).reshape(3, 3)
    spacing = np.array(image.GetSpacing())
    return origin + (np.asarray(index_kji, dtype=np.float64)[:, ::-1] * spacing) @ direction.T


def sample_hu(image, hu, points) -> np.ndarray:
    """Trilinear HU at physical points."""
    origin = np.array(image.GetOrigin())
    direction = np.array(image.GetDirection()).reshape(3, 3)
    spacing = np.array(image.GetSpacing())
    ijk = ((np.asarray(points) - origin) @ direction) / spacing
    return map_coordinates(hu.astype(np.float32), ijk[:, ::-1].T, order=1, mode="nearest")


@pytest.fixture(scope="module")
def ct_surface(phantom):
    """The CT's -700 HU iso-surface in LPS mm (as a threshold segmentation gives it)."""
    v, f, _, _ = marching_cubes(phantom.hu.astype(np.float32), -700.0)
    return voxel_points(phantom.image, v), f


def spacing_mm(phantom) -> float:
    return float(np.prod(phantom.image.GetSpacing()) ** (1 / 3))


# -- the case folder ---------------------------------------------------------
def test_case_folder_holds_every_input_in_public_formats(phantom):
    # Ground truth: the phantom's truth.json.
    case, inputs, frame, truth = phantom.case, phantom.inputs, phantom.frame, phantom.truth
    assert case.name == "Experiment_1" and case.experiment == 1 and case.scope_angle_deg == 30
    assert inputs.id == frame.id == 1 and inputs.images == "raw"
    assert not phantom.result.truth_dir.resolve().is_relative_to(case.folder.resolve())
    left_dir, right_dir = case.calibration.chessboard_dir / "left", case.calibration.chessboard_dir / "right"
    names = sorted(p.name for p in left_dir.glob("*.png"))
    assert len(names) == 18 and names == sorted(p.name for p in right_dir.glob("*.png"))  # as in the paper
    assert case.calibration.board == (9, 6) and case.calibration.square_mm == 2.5

    for path in (inputs.left, inputs.right):
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        assert image.shape == (576, 720, 3) and image.dtype == np.uint8

    img, lab = phantom.image, phantom.edits_image
    assert img.GetPixelID() == sitk.sitkInt16 and lab.GetPixelID() == sitk.sitkUInt8
    assert set(np.unique(phantom.edits)) == {0, 1, 2}
    for getter in ("GetSize", "GetOrigin", "GetSpacing", "GetDirection"):
        assert np.allclose(getattr(img, getter)(), getattr(lab, getter)(), atol=1e-6)
    assert np.allclose(img.GetOrigin(), truth.doc["ct"]["origin"], atol=1e-3)
    assert np.allclose(img.GetSpacing(), truth.doc["ct"]["spacing"], atol=1e-6)
    assert np.allclose(np.array(img.GetDirection()).reshape(3, 3), truth.doc["ct"]["direction"], atol=1e-6)
    assert max(img.GetSize()) <= 200 and 0.9 < spacing_mm(phantom) < 1.2  # the small preset

    marks = markups.read_marks(inputs.marks)  # the Slicer file, read by the toolkit's reader
    true = frame.marks_true
    for name in ("left_camera", "right_camera"):
        assert np.linalg.norm(getattr(marks, name) - getattr(true, name)) < 3.0
        assert np.allclose(getattr(marks, name), getattr(frame.marks_clicked, name))
    direction = lambda m: (m.target - m.left_camera) / np.linalg.norm(m.target - m.left_camera)  # noqa: E731
    assert np.degrees(np.arccos(direction(marks) @ direction(true))) < 8.0

    alignments = json.loads(Path(inputs.manual_alignments).read_text(encoding="utf-8"))["alignments"]
    assert len(alignments) == 5
    for a in alignments:
        pose = frames.validate_rigid(a["cam_from_ct"])
        err = Rotation.from_matrix(pose[:3, :3] @ frame.cam_from_ct[:3, :3].T).magnitude()
        assert np.degrees(err) < 3.0
        assert np.linalg.norm(frames.camera_centre(pose) - frames.camera_centre(frame.cam_from_ct)) < 2.0


def test_nifti_voxels_map_to_their_millimetre_positions(phantom):
    # Ground truth: the grid recorded in the truth (an oblique direction) and
    # landmarks whose tissue is known (metal, liver, room air).
    img, hu, truth, frame = phantom.image, phantom.hu, phantom.truth, phantom.frame
    direction = np.array(truth.doc["ct"]["direction"])
    assert np.degrees(Rotation.from_matrix(direction).magnitude()) > 4.0  # oblique
    assert np.linalg.norm(truth.doc["ct"]["origin"]) > 100.0  # a non-zero origin, as a scanner writes
    origin, spacing = np.array(truth.doc["ct"]["origin"]), np.array(truth.doc["ct"]["spacing"])
    for index in [(0, 0, 0), (195, 0, 0), (17, 101, 64), (195, 195, 142)]:
        expected = origin + direction @ (spacing * np.array(index))
        assert np.allclose(img.TransformIndexToPhysicalPoint(index), expected, atol=1e-3)

    def hu_at(point):
        i, j, k = img.TransformPhysicalPointToIndex(tuple(float(v) for v in point))
        return hu[k, j, i]

    assert hu_at(frame.tip_centre - 3.0 * frame.shaft_direction) == 3071  # inside the metal: saturated
    liver = truth.doc["anatomy"]["landmarks"]["liver_lobe_1"]  # the centre of a liver lobe
    assert 0 < hu_at(liver) < 120
    above = phantom.anatomy.to_ct(np.array([[90.0, -80.0, 0.0]]))[0]  # room air over the body
    assert hu_at(above) < -900


def test_ct_hu_values_are_those_of_an_o_arm_scan(phantom):
    # Ground truth: the anatomy (material and depth of each voxel centre).
    img, hu = phantom.image, phantom.hu
    rng = np.random.default_rng(0)
    index = np.stack([rng.integers(0, n, 60000) for n in hu.shape], axis=1)
    points = voxel_points(img, index)
    values = hu[tuple(index.T)].astype(float)
    d, nearest = phantom.anatomy.distance(points, fascia=phantom.frame.fascia)
    material = phantom.anatomy.materials_of(nearest, phantom.frame.fascia)
    shaft = np.linalg.norm(np.cross(points - phantom.frame.tip_centre, phantom.frame.shaft_direction), axis=1)
    air = (d > 8.0) & (shaft > 40.0)
    assert abs(np.median(values[air]) + 1000) < 5 and 10 < values[air].std() < 30
    for mat, lo, hi in ((Material.LIVER, 48, 68), (Material.FAT, -110, -90), (Material.BOWEL, 30, 50)):
        inside = (material == int(mat)) & (d < -3.0)
        assert inside.sum() > 30 and lo < np.median(values[inside]) < hi, mat
    metal = hu >= 3071
    assert 1000 < metal.sum() < 100000  # the saturated shaft inside the field of view


def test_ct_threshold_surface_lies_within_half_a_voxel_of_the_true_surface(phantom, ct_surface):
    # Ground truth: the true surface mesh; away from the hand-edit regions and the scope.
    vertices, _ = ct_surface
    h = spacing_mm(phantom)
    edited = binary_dilation(phantom.edits > 0, iterations=3)
    inner = np.ones_like(edited)
    inner[3:-3, 3:-3, 3:-3] = False
    origin = np.array(phantom.image.GetOrigin())
    direction = np.array(phantom.image.GetDirection()).reshape(3, 3)
    kji = np.rint(((vertices - origin) @ direction / np.array(phantom.image.GetSpacing()))[:, ::-1]).astype(int)
    kji = np.clip(kji, 0, np.array(edited.shape) - 1)
    keep = ~edited[tuple(kji.T)] & ~inner[tuple(kji.T)]
    keep &= phantom.hu.astype(float)[tuple(kji.T)] < 2000
    sample = vertices[keep][::7]
    surface = phantom.frame.surface()
    scene = o3d.t.geometry.RaycastingScene()
    centre = surface.vertices.mean(axis=0)
    scene.add_triangles(o3d.core.Tensor((surface.vertices - centre).astype(np.float32)),
                        o3d.core.Tensor(surface.triangles.astype(np.uint32)))
    unsigned = scene.compute_distance(o3d.core.Tensor((sample - centre).astype(np.float32))).numpy()
    assert len(sample) > 5000
    assert np.median(unsigned) < 0.35 * h and np.percentile(unsigned, 95) < 0.5 * h
    # The offset is the partial-volume one the truth records (the level sits outside).
    signed = phantom.anatomy.distance(sample, fascia=phantom.frame.fascia)[0]
    offsets = phantom.truth.doc["ct"]["threshold_offset_mm"].values()
    assert min(offsets) - 0.05 < np.median(signed) < max(offsets) + 0.05


def test_a_threshold_gets_membranes_pockets_and_metal_wrong_and_the_edits_fix_them(phantom):
    # Ground truth: the anatomy's membranes and pockets, the truth shaft.
    img, hu, labels, anatomy = phantom.image, phantom.hu, phantom.edits, phantom.anatomy
    origin = np.array(img.GetOrigin())
    direction = np.array(img.GetDirection()).reshape(3, 3)
    spacing = np.array(img.GetSpacing())

    def voxel(points):
        kji = np.rint(((points - origin) @ direction / spacing)[:, ::-1]).astype(int)
        return tuple(np.clip(kji, 0, np.array(hu.shape) - 1).T)

    for membrane in anatomy.membranes:
        sheet = membrane.sheet
        t1, t2 = np.meshgrid(np.linspace(-0.3, 0.3, 15) * sheet.half_angles[0],
                             np.linspace(-0.5, 0.5, 9) * sheet.half_angles[1])
        mid = anatomy.to_ct(sheet.point(t1.ravel(), t2.ravel()))
        assert np.mean(hu[voxel(mid)] > -700) < 0.5, membrane.name  # lost or broken by the threshold
        assert np.mean(labels[voxel(mid)] == 1) > 0.95, membrane.name  # painted back

    for pocket in anatomy.pockets:
        top = anatomy.landmark_ct(pocket.name)  # just under its 0.1 mm roof
        normal = anatomy.ct_from_anatomy[:3, :3] @ pocket.shape.rotation[:, 1]
        below = top - 1.0 * normal
        assert sample_hu(img, hu, below[None])[0] < -700, pocket.name  # the roof is lost: a crater
        assert labels[voxel(below[None])][0] == 1, pocket.name

    # Streak fragments above -700 HU in the air around the scope, all removed.
    index = np.argwhere((hu > -700) & (hu < 2885))
    points = voxel_points(img, index)
    frame = phantom.frame
    rel = points - frame.tip_centre
    along = rel @ frame.shaft_direction
    radial = np.linalg.norm(rel - along[:, None] * frame.shaft_direction, axis=1)
    near = np.flatnonzero((radial < frame.doc["edits"][-1]["radius_mm"] - 1.0) & (along < 0.0))
    near = near[anatomy.distance(points[near], fascia=frame.fascia)[0] > 4.0]
    assert len(near) > 20  # the threshold does pick up streaks
    assert np.mean(labels[tuple(index[near].T)] == 2) > 0.99


def test_ct_endoscope_agrees_with_the_true_pose(phantom):
    # Ground truth: the truth pose; measured independently from the saturated voxels.
    frame, img = phantom.frame, phantom.image
    metal = voxel_points(img, np.argwhere(phantom.hu >= 2885))
    axis = np.linalg.svd(metal - metal.mean(axis=0), full_matrices=False)[2][0]
    axis *= np.sign(axis @ frame.shaft_direction)
    along = metal @ axis
    # The cylinder alone: without the bevelled tip or the cut where it leaves the volume.
    shaft = metal[(along < along.max() - 15.0) & (along > along.min() + 15.0)]
    assert len(shaft) > 500
    centre = shaft.mean(axis=0)
    axis = np.linalg.svd(shaft - centre, full_matrices=False)[2][0]
    axis *= np.sign(axis @ frame.shaft_direction)
    assert np.degrees(np.arccos(axis @ frame.shaft_direction)) < 0.5
    # The pinholes lie inside the shaft, half a baseline off the CT axis.
    for pinhole in frame.pinholes:
        off_axis = np.linalg.norm(np.cross(pinhole - centre, axis))
        assert off_axis == pytest.approx(0.5 * np.linalg.norm(frame.pinholes[1] - frame.pinholes[0]), abs=0.3)
    # The CT's tip face is where the pupils are, and it is bevelled by 30 degrees.
    view = frame.tip_normal
    face_level = np.percentile(metal @ view, 99.5)
    h = spacing_mm(phantom)
    assert abs(face_level - frame.pupils.mean(axis=0) @ view) < h
    assert np.degrees(np.arccos(axis @ view)) == pytest.approx(30.0, abs=0.5)
    behind = (frame.pupils - frame.pinholes) @ frame.shaft_direction
    assert np.allclose(behind, frame.pinhole_offset_mm) and 2.0 <= frame.pinhole_offset_mm <= 4.5


def _projected_colours(image, rig_K, rig_D, cam_from_ct, points):
    rvec, _ = cv2.Rodrigues(cam_from_ct[:3, :3])
    uv, _ = cv2.projectPoints(points.reshape(-1, 1, 3), rvec, cam_from_ct[:3, 3], rig_K, rig_D)
    uv = uv.reshape(-1, 2)
    h, w = image.shape[:2]
    ok = (uv[:, 0] > 2) & (uv[:, 0] < w - 3) & (uv[:, 1] > 2) & (uv[:, 1] < h - 3)
    blurred = cv2.GaussianBlur(image.astype(np.float32), (5, 5), 1.0)
    u, v = np.rint(uv[:, 0]).astype(int).clip(0, w - 1), np.rint(uv[:, 1]).astype(int).clip(0, h - 1)
    return blurred[v, u], ok


def _fat_accuracy(phantom, ct_surface, cam_from_ct, side):
    """How well the CT's fat/soft-tissue label at visible CT surface points
    predicts the image colour where OpenCV projects them."""
    vertices, faces = ct_surface
    frame, img, hu = phantom.frame, phantom.image, phantom.hu
    rel = vertices - frame.tip_centre
    along = np.minimum(rel @ frame.shaft_direction, 0.0)
    radial = np.linalg.norm(rel - along[:, None] * frame.shaft_direction, axis=1)
    # The tissue surface only: drop the endoscope (and its streaks) from the CT surface.
    tissue = radial > 15.0
    scene = SurfaceScene(vertices, faces[tissue[faces].all(axis=1)], source="CT surface")
    centre = frames.camera_centre(cam_from_ct)
    in_cam = frames.apply(cam_from_ct, vertices)
    candidates = np.flatnonzero(tissue & (in_cam[:, 2] > 20.0))[::2]
    visible = ~scene.segment_blocked(centre, vertices[candidates], 1.0)
    points = vertices[candidates[visible]]
    # Translucent membranes (lost in the CT) tint what lies behind them: skip those points.
    surface = phantom.frame.surface()
    sheets = surface.triangles[surface.materials == int(Material.MEMBRANE)]
    points = points[~SurfaceScene(surface.vertices, sheets).segment_blocked(centre, points, 0.5)]
    # The tissue class from the CT alone: HU 1.5 and 3 mm inside, along the HU gradient.
    steps = np.eye(3) * 0.5
    grad = np.stack([sample_hu(img, hu, points + e) - sample_hu(img, hu, points - e) for e in steps], axis=1)
    grad /= np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-9)
    inner = np.stack([sample_hu(img, hu, points + depth * grad) for depth in (1.5, 3.0)], axis=1)
    fat, soft = np.all(inner < -40, axis=1), np.all(inner > 0, axis=1)
    K, D = phantom.truth.rig.camera(side)
    image = cv2.imread(str(phantom.inputs.left if side == "left" else phantom.inputs.right))
    colours, ok = _projected_colours(image, K, D, cam_from_ct, points)
    b, g, r = colours.T
    yellow = (g - b) / np.maximum(r, 1.0)  # fat is yellow-white; wall, liver, bowel and membrane are not
    keep = ok & (fat | soft)
    labels, yellow = fat[keep], yellow[keep]
    assert labels.sum() > 100 and (~labels).sum() > 100
    threshold = 0.5 * (np.median(yellow[labels]) + np.median(yellow[~labels]))
    return float(np.mean((yellow > threshold) == labels))


def test_ct_anatomy_projects_where_the_images_show_it(phantom, ct_surface):
    # Independent route: the CT's own surface and HU, projected by OpenCV with
    # the true pose and lens; the image must show fat where the CT has fat.
    frame, rig = phantom.frame, phantom.truth.rig
    right_from_ct = frames.rigid(rig.R, rig.T) @ frame.left_raw_from_ct
    assert np.allclose(right_from_ct, frame.right_raw_from_ct)
    accuracy_left = _fat_accuracy(phantom, ct_surface, frame.left_raw_from_ct, "left")
    accuracy_right = _fat_accuracy(phantom, ct_surface, right_from_ct, "right")
    assert accuracy_left > 0.9 and accuracy_right > 0.9
    # A pose 3 degrees off puts the colours in the wrong places.
    turned = frames.rigid(Rotation.from_rotvec(np.radians([0.0, 3.0, 0.0])), np.zeros(3)) @ frame.left_raw_from_ct
    assert _fat_accuracy(phantom, ct_surface, turned, "left") < accuracy_left - 0.05


def test_truth_geometry_is_consistent(phantom):
    # Ground truth: phantom (its truth.json), checked against OpenCV's stereoRectify and the marks rule.
    frame, truth = phantom.frame, phantom.truth
    rig, rect_R1 = truth.rig, truth.R1
    assert np.allclose(frames.camera_centre(frame.left_raw_from_ct), frame.pinholes[0], atol=1e-9)
    assert np.allclose(frames.camera_centre(frame.right_raw_from_ct), frame.pinholes[1], atol=1e-9)
    assert np.linalg.norm(frame.pupils[1] - frame.pupils[0]) == pytest.approx(rig.baseline)
    assert np.allclose(frame.cam_from_ct, frames.rigid(rect_R1, np.zeros(3)) @ frame.left_raw_from_ct)
    assert np.allclose(frame.marks_true.left_camera, frame.pupils[0])
    assert np.allclose(frame.marks_true.right_camera, frame.pupils[1])
    # The true target is on the left optical axis and on the true surface.
    ray = frame.marks_true.target - frame.pinholes[0]
    assert np.linalg.norm(np.cross(ray / np.linalg.norm(ray), frames.invert(frame.left_raw_from_ct)[:3, 2])) < 1e-9
    surface = frame.surface()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(surface.vertices.astype(np.float32)),
                        o3d.core.Tensor(surface.triangles.astype(np.uint32)))
    gap = scene.compute_distance(o3d.core.Tensor(frame.marks_true.target[None].astype(np.float32))).numpy()[0]
    assert gap < 0.01
    # The rectified rig in the truth is OpenCV's rectification of the true raw rig.
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(rig.K1.copy(), rig.D1.copy(), rig.K2.copy(), rig.D2.copy(),
                                               rig.image_size, rig.R.copy(), rig.T.reshape(3, 1).copy(),
                                               flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0)
    assert np.allclose(P1, truth.P1) and np.allclose(P2, truth.P2) and np.allclose(R1, truth.R1)
    # The clicked marks give an initial pose near the truth (paper section 2.4).
    m = frame.marks_clicked
    initial = cam_from_marks(m.left_camera, m.right_camera, m.target)
    err = np.degrees(Rotation.from_matrix(initial[:3, :3] @ frame.cam_from_ct[:3, :3].T).magnitude())
    assert err < 20.0
    assert np.linalg.norm(frames.camera_centre(initial) - frame.pinholes[0]) < frame.pinhole_offset_mm + 2.5


def test_reference_maps_are_the_true_surface_rendered_in_the_true_rectified_rig(phantom):
    # Ground truth: phantom (the true surface, rig and pose; OpenCV's remap for the images).
    truth, frame = phantom.truth, phantom.frame
    [experiment] = read_dataset(truth.reference_dir)
    assert experiment.name == "Experiment_1" and experiment.frame_ids == [1]
    files = experiment.files[0]
    stereo = files.read_stereo()
    assert np.allclose(stereo.P1, truth.P1) and np.allclose(stereo.P2, truth.P2)
    maps = files.read_reference("CT", stereo)
    # Read back: the stored maps are the true surface cast at the rectified left camera's
    # pixel centres. This uses the caster that made the truth, so it checks the rig, the
    # pose and the writing; the caster itself is checked against closed form in
    # test_truth_renderer_matches_a_closed_form_scene.
    surface = SurfaceScene(frame.surface().vertices, frame.surface().triangles)
    rng = np.random.default_rng(1)
    u, v = rng.integers(0, 720, 400), rng.integers(0, 576, 400)
    dirs = pinhole_directions(stereo.K1, stereo.image_size)[v, u]
    ct_from_cam = frames.invert(frame.cam_from_ct)
    hits = surface.cast(ct_from_cam[:3, 3], frames.rotate(ct_from_cam, dirs))
    z = np.where(hits.hit, hits.t, np.nan)  # directions have z = 1
    depth = maps.depth_left[v, u]
    both = np.isfinite(z) & np.isfinite(depth)
    assert both.mean() > 0.95
    assert np.abs(depth[both] - z[both]).max() < 1.0 / 256 + 1e-6  # the PNG's resolution
    disparity = maps.disparity[v, u]
    expected = stereo.f * stereo.baseline / depth + stereo.doffs
    assert np.nanmax(np.abs(disparity - expected)[both]) < 2.0 / 256
    codes = np.unique(maps.occlusion_left)
    assert 0 in codes and len(codes) >= 2
    # The rectified images are the raw ones through the true rectification.
    raw = cv2.imread(str(phantom.inputs.left))
    mx, my = cv2.initUndistortRectifyMap(truth.rig.K1, truth.rig.D1, truth.R1, truth.P1, (720, 576), cv2.CV_32FC1)
    rectified = cv2.remap(raw, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    stored = cv2.imread(str(files.left))
    assert np.abs(rectified.astype(int) - stored.astype(int)).max() <= 1


def test_truth_renderer_matches_a_closed_form_scene(phantom):
    # Ground truth: analytic. The truth maps are render_reference's output in the true
    # rectified rig and pose (phantom.generate). Here the same call renders, in that rig and
    # pose, a sphere in front of a plane that ends below the view, and every pixel centre of
    # both views is checked against the ray-sphere and ray-plane intersections and the
    # segment-sphere visibility test in closed form (tests/analytic.py: NumPy only, no
    # SurfaceScene or Open3D).
    truth, frame = phantom.truth, phantom.frame
    stereo = RectifiedStereo.from_matrices(truth.P1, truth.P2, (720, 576))
    centre, radius, plane_z = np.array([4.0, -6.0, 60.0]), 12.0, 100.0
    y_max = 0.6 * (575 - stereo.cy) / stereo.f * plane_z  # the bottom rows see past the plane: blue
    quad = [[-600, -600, plane_z], [600, -600, plane_z], [600, y_max, plane_z], [-600, y_max, plane_z]]
    sphere = analytic.sphere_mesh(centre, radius)
    mesh = trimesh.util.concatenate([trimesh.Trimesh(quad, [[0, 2, 1], [0, 3, 2]], process=False), sphere])
    scene = SurfaceScene(*analytic.to_ct(mesh, frames.invert(frame.cam_from_ct)))
    ref = render_reference(scene, frame.cam_from_ct, stereo)
    oracle = analytic.sphere_plane_truth(stereo, centre, radius, plane_z, y_max)
    sagitta = analytic.sphere_sagitta(sphere, centre, radius)  # faces lie this far inside the sphere
    assert sagitta < 1e-3
    for side in ("left", "right"):
        ambiguous = oracle[f"ambiguous_{side}"]
        assert ambiguous.mean() < 0.01
        expected, rendered = oracle[f"occlusion_{side}"], getattr(ref, f"occlusion_{side}")
        assert set(np.unique(expected[~ambiguous])) == {0, 1, 2, 3}  # every class is in the test
        assert np.array_equal(rendered[~ambiguous], expected[~ambiguous]), side
        z, z_ref = oracle[f"depth_{side}"], getattr(ref, f"depth_{side}")
        assert np.array_equal(np.isfinite(z)[~ambiguous], np.isfinite(z_ref)[~ambiguous])
        ok = ~ambiguous & np.isfinite(z) & (oracle[f"cos_{side}"] > 0.2)
        assert ok.mean() > 0.7  # the rows past the plane (blue) have no depth
        bound = sagitta / oracle[f"cos_{side}"][ok] + 2e-4  # facets, plus float32 ray casting
        assert np.all(np.abs(z_ref[ok] - z[ok]) <= bound), side
    ok = ~oracle["ambiguous_left"] & np.isfinite(oracle["depth_left"]) & (oracle["cos_left"] > 0.2)
    d_bound = stereo.f * stereo.baseline * (sagitta / oracle["cos_left"][ok] + 2e-4) / oracle["depth_left"][ok] ** 2
    assert np.all(np.abs(ref.disparity[ok] - oracle["disparity"][ok]) <= d_bound + 1e-9)
    assert np.count_nonzero(ref.occlusion_left == Occlusion.OCCLUDED) > 2000  # a real band beside the sphere


def test_depths_span_the_papers_range(phantom):
    # Ground truth: phantom (truth/reference) against the paper's depth range.
    # On the reference depth map read back from truth/, not the numbers the
    # generator recorded (sample_view already required those before accepting the pose).
    [experiment] = read_dataset(phantom.truth.reference_dir)
    files = experiment.files[0]
    depth = files.read_reference("CT", files.read_stereo()).depth_left
    finite = depth[np.isfinite(depth)]
    lo, hi = np.percentile(finite, [2.0, 98.0])
    assert 40.0 <= lo < hi <= 150.0 and finite.size / depth.size >= 0.97
    lo_ref, hi_ref = finite.min(), finite.max()
    assert 35.0 < lo_ref and hi_ref < 170.0 and hi_ref - lo_ref > 25.0


def test_images_are_plausible(phantom):
    # Ground truth: none (image statistics of the phantom's raw pair).
    left = cv2.imread(str(phantom.inputs.left))
    right = cv2.imread(str(phantom.inputs.right))
    for image in (left, right):
        for c in range(3):
            channel = image[..., c]
            assert channel.std() > 15 and len(np.unique(channel)) > 150
        assert np.mean(image.max(axis=2) == 0) < 0.01  # the anatomy fills the view
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        highlights = gray >= 215  # specular glints, about twice the median brightness
        assert np.median(gray) < 140 and 100 < highlights.sum() < 0.02 * highlights.size
        assert cv2.connectedComponents(highlights.astype(np.uint8))[0] - 1 >= 2  # glints, not one washed-out area
    assert np.abs(left.astype(int) - right.astype(int)).mean() > 5


def test_chessboards_are_found_by_opencv(phantom):
    # Ground truth: none (OpenCV's detector must find the phantom's boards).
    folder = phantom.case.calibration.chessboard_dir
    paths = sorted(folder.glob("left/*.png")) + sorted(folder.glob("right/*.png"))
    found = [cv2.findChessboardCornersSB(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), (9, 6))[0] for p in paths]
    assert len(paths) == 36 and np.mean(found) >= 0.9


# -- determinism and the command line ------------------------------------------
def _tree_digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes(tmp_path):
    # Ground truth: none (determinism: two generations, byte for byte).
    # A coarse Experiment 2 phantom (0 degree scope), twice.
    options = PhantomOptions(experiment=2, frames=1, seed=3, preset="small", calibration_pairs=1,
                             ct_geometry=CTGeometry((108, 108, 80), (2.0, 2.0, 1.9)), surface_spacing_mm=1.2)
    a = generate_phantom(tmp_path / "a", options)
    b = generate_phantom(tmp_path / "b", options)
    digest_a, digest_b = _tree_digest(a.root), _tree_digest(b.root)
    assert len(digest_a) > 15 and digest_a == digest_b
    # Experiment 2 continues the frame ids and uses the straight scope.
    doc = tomllib.loads(a.case_path.read_text(encoding="utf-8"))
    assert doc["scope_angle_deg"] == 0 and [f["id"] for f in doc["frames"]] == [2]
    truth = load_truth(a.truth_dir)
    assert np.allclose(truth.frames[0].tip_normal, truth.frames[0].shaft_direction)


def test_worker_processes_give_the_same_bytes_as_one_process(tmp_path):
    # Ground truth: none (equivalence: the same phantom in one process and in two workers, byte for byte).
    # Two Experiment 2 frames: the bare kidney, then the kidney with its fascia, so two anatomy states (two true
    # surfaces and two shared tissue occupancies), the scan and three chessboard pairs, on a coarse grid.
    options = PhantomOptions(experiment=2, frames=2, seed=1, preset="small", calibration_pairs=3, workers=1,
                             ct_geometry=CTGeometry((108, 108, 80), (2.0, 2.0, 1.9)), surface_spacing_mm=1.2)
    one = generate_phantom(tmp_path / "one", options)
    two = generate_phantom(tmp_path / "two", replace(options, workers=2))
    digest_one, digest_two = _tree_digest(one.root), _tree_digest(two.root)
    assert {"truth/surface_003.ply", "truth/surface_004.ply", "case/scan/scan.obj",
            "case/calibration/right/03.png"} <= set(digest_one)
    assert [k for k in digest_one if digest_one[k] != digest_two.get(k)] == [] and set(digest_two) == set(digest_one)
    # The frames differ where their anatomy and endoscope differ: the shared tissue is not one frame's scan.
    assert digest_one["case/frames/003/ct.nii.gz"] != digest_one["case/frames/004/ct.nii.gz"]
    assert {"setup", "surface", "tissue", "ct", "images", "calibration"} <= set(two.timings)


def test_shared_tissue_occupancy_gives_the_frames_own_scan():
    # Ground truth: the scan computed without the shared occupancy (byte for byte), on a coarse grid.
    anatomy = make_anatomy(1, 0)
    grid = ct_grid(anatomy, CTGeometry((48, 48, 36), (4.5, 4.5, 4.2)), 0, 1)
    model = CTModel()
    tissue = tissue_occupancy(anatomy, True, grid, model, block=8)  # small blocks: some are air
    assert 0 < tissue.near.sum() < len(tissue.near) and len(tissue.occupancy) == tissue.offsets[-1]
    for seed in (0, 1):
        alone = synthesize_ct(anatomy, True, None, grid, model, seed, block=8)
        shared = synthesize_ct(anatomy, True, None, grid, model, seed, block=8, tissue=tissue)
        assert alone.hu.tobytes() == shared.hu.tobytes()
    with pytest.raises(ValueError, match="anatomy state"):
        synthesize_ct(anatomy, False, None, grid, model, 0, block=8, tissue=tissue)


def test_another_seed_differs():
    # Every seeded part changes with the seed (the rig, the animal, the scan).
    rig0, rig1 = da_vinci_rig(1, np.random.default_rng([0, 1, 1])), da_vinci_rig(1, np.random.default_rng([1, 1, 1]))
    assert not np.allclose(rig0.K1, rig1.K1)
    a0, a1 = make_anatomy(1, 0), make_anatomy(1, 1)
    assert np.linalg.norm(a0.landmarks["kidney"] - a1.landmarks["kidney"]) > 0.5
    geometry = CTGeometry((40, 40, 30), (5.0, 5.0, 5.0))
    scans = [synthesize_ct(a0, True, None, ct_grid(a0, geometry, 0, 1), CTModel(), s).hu for s in (0, 0, 1)]
    assert scans[0].tobytes() == scans[1].tobytes() and scans[0].tobytes() != scans[2].tobytes()


def test_command_line_refuses_an_existing_output_and_bad_options(tmp_path, capsys):
    # Ground truth: none (the command line's refusals).
    (tmp_path / "exists").mkdir()
    assert main(["phantom", str(tmp_path / "exists"), "--preset", "small"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["phantom", str(tmp_path / "new"), "--frames", "0"]) == 2
    assert not (tmp_path / "new").exists()

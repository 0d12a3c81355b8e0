"""CT stages measured on the digital-twin phantom (paper 2.3-2.4). Ground truth: the phantom's
truth folder (true surface with materials, shaft axis, tip face, pupils, rectified camera).

Experiment 1: bowel loops, a membrane, fat with an air pocket; 30 degree scope.
Experiment 2: the smooth kidney; 0 degree scope. Small preset (about 1.1 mm voxels).
"""

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial.transform import Rotation

import ct_synthetic as S
from servct_reg import frames
from servct_reg.ct.endoscope import EndoscopeOptions, locate_endoscope
from servct_reg.ct.io import read_ct
from servct_reg.ct.segment import read_edits, segment
from servct_reg.ct.surface import SurfaceOptions, surface_from_segmentation
from servct_reg.ct.surface_accuracy import mesh_distances
from servct_reg.initial_pose import cam_from_marks, initial_pose, propose_marks
from servct_reg.markups import read_marks
from servct_reg.phantom.materials import Material


class Measured:
    """One frame run through the CT stages, and points spread over its true surface."""

    def __init__(self, phantom):
        self.case = phantom.case
        self.frame = phantom.case.frames[0]
        self.truth = phantom.truth.frame(self.frame.id)
        self.ct = read_ct(self.frame.ct)
        self.edits = read_edits(self.frame.segmentation_edits, self.ct)
        self.voxel = float(self.ct.spacing.min())
        self.plain = segment(self.ct)
        self.edited = segment(self.ct, edits=self.edits)
        self.surface_plain = surface_from_segmentation(self.ct, self.plain)
        self.surface_edited = surface_from_segmentation(self.ct, self.edited)
        true = self.truth.surface()
        pts = S.mesh_sample_points(true.vertices, true.triangles, per_triangle=1, seed=0)
        inside = self.ct.contains(pts, margin_voxels=-2)  # away from where the scan cuts the anatomy
        self.points, self.materials = pts[inside], true.materials[inside]
        self.true_vertices, self.true_triangles = true.vertices, true.triangles
        zyx = np.clip(np.rint(self.ct.physical_to_zyx(self.points)).astype(int), 0, np.asarray(self.ct.shape) - 1)
        edited_region = ndimage.binary_dilation(self.edits > 0, iterations=3)
        self.near_edits = edited_region[tuple(zyx.T)]
        self.membrane = self.materials == Material.MEMBRANE

    def truth_to(self, surface):
        """Distance (voxels) from the true surface's points to ``surface``."""
        return mesh_distances(self.points, surface.vertices, surface.triangles) / self.voxel


@pytest.fixture(scope="module")
def expt1(phantom_expt1):
    return Measured(phantom_expt1)


@pytest.fixture(scope="module")
def expt2(phantom_expt2):
    return Measured(phantom_expt2)


@pytest.fixture(params=["expt1", "expt2"])
def measured(request):
    return request.getfixturevalue(request.param)


def test_surface_within_half_a_voxel_of_the_truth_away_from_hand_edits(measured):
    m = measured
    for surface in (m.surface_plain, m.surface_edited):
        d = m.truth_to(surface)
        assert d[~m.near_edits].mean() <= 0.5
        assert np.mean(d[~m.near_edits] > 1.0) < 0.01
        # And the other way: nothing extra (the endoscope and its streaks are not tissue).
        rng = np.random.default_rng(1)
        sample = surface.vertices[rng.choice(len(surface.vertices), 20000, replace=False)]
        back = mesh_distances(sample, m.true_vertices, m.true_triangles) / m.voxel
        zyx = np.clip(np.rint(m.ct.physical_to_zyx(sample)).astype(int), 0, np.asarray(m.ct.shape) - 1)
        away = ~ndimage.binary_dilation(m.edits > 0, iterations=3)[tuple(zyx.T)] & m.ct.contains(sample, -2)
        assert back[away].mean() <= 0.5


def test_membranes_need_and_get_the_hand_edits(expt1):
    # The threshold loses the membranes; the painted strokes (about 1.8 voxels thick, so
    # their faces sit about 0.8 voxel off the true sheet) bring them back.
    m = expt1
    assert m.membrane.sum() > 1000
    plain = m.truth_to(m.surface_plain)[m.membrane]
    edited = m.truth_to(m.surface_edited)[m.membrane]
    assert plain.mean() > 3.0
    assert edited.mean() <= 1.0 and np.mean(edited < 1.5) > 0.9
    assert m.edited.edit_added > 0


def test_painted_membranes_lie_on_their_true_face_seen_from_the_tip(expt1):
    """Small-preset truth: with the endoscope's tip as the front (what the build passes), the
    painted membranes' faces towards the camera lie on the true sheet's face (within 0.3 voxel,
    median); the hard mask values of the stroke put them about a voxel off."""
    m = expt1
    marks = read_marks(m.frame.marks)
    tip = locate_endoscope(m.ct, m.edited.endoscope, m.edited.tissue,
                           EndoscopeOptions(tip_near_mm=tuple(marks.left_camera))).tip_face_centre
    sub = surface_from_segmentation(m.ct, m.edited, front_mm=tip)
    hard = surface_from_segmentation(m.ct, m.edited, SurfaceOptions(edits="mask"), front_mm=tip)
    tri = m.true_vertices[m.true_triangles]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inside = m.ct.contains(S.mesh_sample_points(m.true_vertices, m.true_triangles, per_triangle=1, seed=0),
                           margin_voxels=-2)
    camera = frames.camera_centre(m.truth.left_raw_from_ct)
    facing = np.einsum("ij,ij->i", normals[inside], camera - m.points) > 0
    front = m.membrane & facing
    assert front.sum() > 500
    d_sub, d_hard = np.median(m.truth_to(sub)[front]), np.median(m.truth_to(hard)[front])
    assert d_sub <= 0.3 and d_hard >= 0.6, (d_sub, d_hard)


def test_endoscope_axis_and_tip_centre(measured):
    m = measured
    g = locate_endoscope(m.ct, m.edited.endoscope, m.edited.tissue,
                         EndoscopeOptions(scope_angle_deg=m.case.scope_angle_deg))  # fmt: skip
    assert np.degrees(np.arccos(np.clip(g.axis @ m.truth.shaft_direction, -1, 1))) < 1.0
    assert np.linalg.norm(g.tip_face_centre - m.truth.tip_centre) < m.voxel
    assert g.bevel_deg == pytest.approx(m.case.scope_angle_deg, abs=2.0)
    assert np.degrees(np.arccos(np.clip(g.tip_face_normal @ m.truth.tip_normal, -1, 1))) < 2.0


def test_marks_and_initial_pose(measured):
    m = measured
    marks = read_marks(m.frame.marks).check_inside(m.ct)
    np.testing.assert_allclose(marks.left_camera, m.truth.marks_clicked.left_camera, atol=1e-9)
    np.testing.assert_allclose(marks.target, m.truth.marks_clicked.target, atol=1e-9)

    def angle(cam_from_ct):
        r = cam_from_ct[:3, :3] @ m.truth.cam_from_ct[:3, :3].T
        return np.degrees(np.linalg.norm(Rotation.from_matrix(r).as_rotvec()))

    # From the noise-free marks (pupils, target on the optical axis) the pose is the true
    # rectified camera up to the rectification's small rotation.
    t = m.truth.marks_true
    assert angle(cam_from_marks(t.left_camera, t.right_camera, t.target)) < 2.0
    clicked = m.truth.marks_clicked
    assert initial_pose(marks).baseline_mm == pytest.approx(
        np.linalg.norm(clicked.right_camera - clicked.left_camera), abs=1e-6
    )


def test_proposed_marks_from_the_measured_tip(measured):
    m = measured
    g = locate_endoscope(m.ct, m.edited.endoscope, m.edited.tissue,
                         EndoscopeOptions(scope_angle_deg=m.case.scope_angle_deg))  # fmt: skip
    baseline = float(np.linalg.norm(m.truth.pupils[1] - m.truth.pupils[0]))
    prop = propose_marks(g, baseline_mm=baseline, target_distance_mm=60.0)
    cam = cam_from_marks(prop.left_camera, prop.right_camera, prop.target)
    z_error = np.degrees(np.arccos(np.clip(cam[2, :3] @ m.truth.cam_from_ct[2, :3], -1, 1)))
    assert z_error < 2.0
    centre = 0.5 * (prop.left_camera + prop.right_camera)
    assert np.linalg.norm(centre - m.truth.pupils.mean(axis=0)) < m.voxel
    if m.case.scope_angle_deg:  # the bevel fixes the roll: the whole pose is close
        r = cam[:3, :3] @ m.truth.cam_from_ct[:3, :3].T
        assert np.degrees(np.linalg.norm(Rotation.from_matrix(r).as_rotvec())) < 5.0
        assert np.linalg.norm(prop.left_camera - m.truth.pupils[0]) < m.voxel

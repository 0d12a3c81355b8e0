"""Initial cam_from_ct from the marks, and marks proposed from the tip (paper 2.4).
Ground truth: analytic (marks placed in a known camera frame, and a synthetic bevelled scope)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import ct_synthetic as S
from servct_reg import frames
from servct_reg.ct.endoscope import locate_endoscope
from servct_reg.ct.segment import segment
from servct_reg.errors import InputError
from servct_reg.initial_pose import cam_from_marks, initial_pose, marks_on_tip, propose_marks
from servct_reg.markups import Marks


def test_identity_when_marks_are_the_camera_axes():
    # Left at the origin, right along +x, target along +z: the CT frame is the camera frame.
    np.testing.assert_allclose(cam_from_marks([0, 0, 0], [5.5, 0, 0], [0, 0, 80]), np.eye(4), atol=1e-15)
    # Image "down" is +y: a target below the optical axis keeps y = 0 after orthogonalising.
    m = cam_from_marks([0, 0, 0], [5.5, 0, 0], [2.0, 0, 80])
    np.testing.assert_allclose(m, np.eye(4), atol=1e-15)


@pytest.mark.parametrize("seed", range(5))
def test_marks_map_to_origin_x_axis_and_z_axis(seed):
    rng = np.random.default_rng(seed)
    ct_from_cam = frames.rigid(Rotation.random(random_state=seed), rng.uniform(-200, 200, 3))
    baseline, depth = 5.5, rng.uniform(20, 120)
    along = rng.uniform(-3, 3)  # a target off the perpendicular through the left camera
    left, right = frames.apply(ct_from_cam, [[0, 0, 0], [baseline, 0, 0]])
    target = frames.apply(ct_from_cam, [along, 0, depth])
    cam_from_ct = cam_from_marks(left, right, target)
    frames.validate_rigid(cam_from_ct)
    assert np.linalg.det(cam_from_ct[:3, :3]) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(frames.apply(cam_from_ct, left), [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(frames.apply(cam_from_ct, right), [baseline, 0, 0], atol=1e-9)
    np.testing.assert_allclose(frames.apply(cam_from_ct, target), [along, 0, depth], atol=1e-9)
    np.testing.assert_allclose(cam_from_ct, frames.invert(ct_from_cam), atol=1e-9)
    pose = initial_pose(Marks(left, right, target))
    assert pose.baseline_mm == pytest.approx(baseline) and not pose.proposed
    assert pose.target_distance_mm == pytest.approx(np.hypot(along, depth))
    assert pose.target_angle_deg == pytest.approx(np.degrees(np.arctan2(depth, along)))


def test_degenerate_marks_are_refused():
    with pytest.raises(InputError, match="coincide"):
        cam_from_marks([1, 2, 3], [1, 2, 3], [0, 0, 50], source="marks.mrk.json")
    with pytest.raises(InputError, match="baseline's line"):
        cam_from_marks([0, 0, 0], [5, 0, 0], [50, 0.1, 0])
    with pytest.raises(InputError, match="target coincides"):
        cam_from_marks([0, 0, 0], [5, 0, 0], [0, 0, 0])


@pytest.fixture(scope="module")
def bevelled_scope():
    shape = (70, 90, 110)
    c = S.centre_of(shape)
    axis = S.DIRECTION @ np.array([0.55, -0.35, 0.76])
    axis /= np.linalg.norm(axis)
    scope = S.Scope(back=c - 55 * axis, axis=axis, length=55.0, radius=4.0, bevel_deg=30.0)
    tissue = (lambda p: S.sphere_sdf(p, c + 26 * axis, 9.0), S.TISSUE)
    ct = S.ct_volume(S.volume(shape, [(scope.sdf, S.METAL), tissue], sigma=0.5, noise_hu=15))
    seg = segment(ct)
    return locate_endoscope(ct, seg.endoscope, seg.tissue), scope


def test_proposed_marks_sit_on_the_face_and_look_along_its_normal(bevelled_scope):
    geometry, scope = bevelled_scope
    marks = propose_marks(geometry, baseline_mm=5.5, target_distance_mm=60.0)
    assert marks.proposed
    pose = initial_pose(marks)
    assert pose.proposed and pose.baseline_mm == pytest.approx(5.5)
    R = pose.cam_from_ct[:3, :3]
    x, y, z = R
    # Both cameras on the measured face plane, symmetric about its centre.
    for p in (marks.left_camera, marks.right_camera):
        assert abs((p - geometry.tip_face_centre) @ geometry.tip_face_normal) < 1e-9
    np.testing.assert_allclose(0.5 * (marks.left_camera + marks.right_camera), geometry.tip_face_centre, atol=1e-9)
    # Viewing along the face normal; the baseline across both axis and normal; image down = bevel tilt.
    np.testing.assert_allclose(z, geometry.tip_face_normal, atol=1e-9)
    assert abs(x @ geometry.axis) < 1e-9
    true_y = scope.tilt - (scope.tilt @ scope.face_normal) * scope.face_normal
    true_y /= np.linalg.norm(true_y)
    assert np.degrees(np.arccos(np.clip(y @ true_y, -1, 1))) < 1.0
    checks = marks_on_tip(marks, geometry)
    assert checks["left_face_mm"] < 1e-9 and checks["view_to_normal_deg"] < 1e-6
    assert checks["left_axis_mm"] == pytest.approx(2.75, abs=1e-6)
    # roll 180: the same pair swapped, looking the same way.
    flipped = propose_marks(geometry, 5.5, 60.0, roll_deg=180.0)
    np.testing.assert_allclose(flipped.left_camera, marks.right_camera, atol=1e-9)


def test_flat_face_proposal_is_deterministic():
    class Flat:
        axis = np.array([0.0, 0.0, 1.0])
        tip_face_normal = np.array([0.0, 0.0, 1.0])
        tip_face_centre = np.array([10.0, 20.0, 30.0])

    marks = propose_marks(Flat, baseline_mm=4.0)
    x, y, z = cam_from_marks(marks.left_camera, marks.right_camera, marks.target)[:3, :3]
    np.testing.assert_allclose(y, [0, 1, 0], atol=1e-12)  # image down = CT posterior
    np.testing.assert_allclose(z, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(x, [1, 0, 0], atol=1e-12)  # x = y cross z
    with pytest.raises(InputError):
        propose_marks(Flat, baseline_mm=0.0)

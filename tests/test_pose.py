"""ConstrainedPose and the averaging of alignments (ground truth analytic)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from servct_reg import frames
from servct_reg.errors import InputError
from servct_reg.pose import ConstrainedPose, mean_pose, mean_rotation


def _initial():
    rot = Rotation.from_rotvec([0.4, -0.2, 1.1]).as_matrix()
    centre = np.array([120.0, -85.0, 310.0])
    return frames.rigid(rot, -rot @ centre), centre


def test_parameters_rotate_about_the_camera_and_shift_along_the_shaft():
    cam0, centre = _initial()
    shaft = np.array([0.3, 0.5, 0.8])
    pose = ConstrainedPose(cam0, shaft)
    assert np.allclose(pose.cam_from_ct([0, 0, 0, 0]), cam0)
    p = np.array([0.05, -0.03, 0.2, 2.5])
    cam = pose.cam_from_ct(p)
    # the centre moved 2.5 mm back along the shaft, nowhere else
    moved = frames.camera_centre(cam) - centre
    assert np.allclose(moved, -2.5 * shaft / np.linalg.norm(shaft))
    # the orientation change is the rotation vector, expressed in the camera frame
    assert np.allclose(Rotation.from_matrix(cam[:3, :3] @ cam0[:3, :3].T).as_rotvec(), p[:3])
    assert np.allclose(pose.params(cam), p)
    assert pose.off_axis_mm(cam) < 1e-9


def test_tip_rule_puts_the_pinholes_symmetric_about_the_tip():
    # Analytic: the left centre is tip - (b/2) x - s a for the ROTATED camera's x, so
    # the midpoint of the two pinholes stays on the shaft, shifted by s, whatever the rotation.
    cam0, centre = _initial()
    shaft = np.array([0.3, 0.5, 0.8])
    a = shaft / np.linalg.norm(shaft)
    tip, b = centre + np.array([0.7, -0.4, 0.2]), 5.5
    pose = ConstrainedPose(cam0, shaft, tip_centre=tip, baseline_mm=b)
    p = np.array([0.05, -0.03, 0.2, 2.5])
    cam = pose.cam_from_ct(p)
    left = frames.camera_centre(cam)
    x_axis = cam[0, :3]  # the camera's x axis in CT coordinates
    assert np.allclose(left + 0.5 * b * x_axis, tip - 2.5 * a, atol=1e-12)
    # only the rotation of the initial pose is used, and the parameters round-trip
    assert np.allclose(Rotation.from_matrix(cam[:3, :3] @ cam0[:3, :3].T).as_rotvec(), p[:3])
    assert np.allclose(pose.params(cam), p, atol=1e-12)
    assert pose.off_axis_mm(cam) < 1e-9
    with pytest.raises(InputError, match="baseline"):
        ConstrainedPose(cam0, shaft, tip_centre=tip)


def test_rotation_about_x_tilts_the_view_vertically():
    pose = ConstrainedPose(np.eye(4), [0, 0, 1])
    point = np.array([0.0, 0.0, 100.0])
    # a positive rotation about camera x moves a point on the optical axis up the image (-y)
    moved = frames.apply(pose.cam_from_ct([0.01, 0, 0, 0]), point)
    assert moved[1] == pytest.approx(-100 * np.sin(0.01)) and moved[0] == pytest.approx(0)


def _markley(quats, w):
    M = (w[:, None, None] * quats[:, :, None] * quats[:, None, :]).sum(0)
    vals, vecs = np.linalg.eigh(M)
    return Rotation.from_quat(vecs[:, -1])


def test_scipy_mean_is_markleys_eigen_method():
    rng = np.random.default_rng(3)
    base = Rotation.from_rotvec([0.3, 1.0, -0.4])
    rots = Rotation.from_rotvec(rng.normal(0, 0.15, (9, 3))) * base
    w = rng.uniform(0.2, 2.0, 9)
    q = rots.as_quat()
    q[::2] *= -1  # quaternion sign must not matter
    ours = mean_rotation(Rotation.from_quat(q), w)
    assert (ours.inv() * _markley(q, w)).magnitude() < 1e-10


def test_mean_pose_about_a_centre_is_not_the_mean_translation():
    rng = np.random.default_rng(4)
    centre = np.array([150.0, -60.0, 250.0])  # the viewed surface, far from the CT origin
    true_rot = Rotation.from_rotvec([0.2, -0.1, 0.3])
    true = frames.rigid(true_rot, [-20.0, 15.0, -240.0])
    poses = []
    for _ in range(6):
        # perturb by rotations about the surface point C: the surface stays put there
        d = Rotation.from_rotvec(rng.normal(0, 0.05, 3)).as_matrix()  # ~3 degrees, like manual repeats
        about_c = frames.rigid(d, centre - d @ centre)
        poses.append(true @ about_c)
    avg = mean_pose(poses, centre)
    naive_t = np.mean([p[:3, 3] for p in poses], axis=0)
    # C maps to the mean of where the alignments put it, exactly
    assert np.allclose(frames.apply(avg, centre), np.mean([frames.apply(p, centre) for p in poses], 0), atol=1e-9)
    # ... and to where the truth puts it (all perturbations fix C)
    assert np.allclose(frames.apply(avg, centre), frames.apply(true, centre), atol=1e-9)
    # averaging T_i instead misplaces C (second order in the spread, times |C|)
    naive = frames.rigid(avg[:3, :3], naive_t)
    assert np.linalg.norm(frames.apply(naive, centre) - frames.apply(true, centre)) > 0.2


def test_bad_input():
    with pytest.raises(InputError, match="non-zero"):
        ConstrainedPose(np.eye(4), [0, 0, 0])
    with pytest.raises(InputError, match="nothing to average"):
        mean_pose([], np.zeros(3))
    bad = np.eye(4)
    bad[0, 0] = 2
    with pytest.raises(InputError, match="proper rotation"):
        mean_pose([bad], np.zeros(3))

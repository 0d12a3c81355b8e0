"""The endoscope check (calibration_check.endoscope_check): corners through Q, the constrained
fit and the pinhole offset (paper 2.5), analytic and on the calibration-check phantom."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration_check.endoscope_check import (
    check_endoscope,
    similarity,
    stereo_corners,
    triangulate_corners,
    write_pinhole_offset,
)
from servct_reg import frames
from servct_reg.errors import InputError
from servct_reg.pinhole import read_pinhole_offset
from servct_reg.pose import ConstrainedPose, PoseBounds
from tests import analytic

ANGLE_DEG = 30.0  # a 30 degree scope: the shaft is not the viewing direction


def _scene(shift_mm, seed=0, noise_px=0.05, marks_error_deg=3.0, board_depth_mm=55.0):
    """A known rig, a board in front of it, corners rendered by projection and triangulated.

    Returns the stereo corners, the CT corners, the tip-rule constrained pose (its
    orientation off by ``marks_error_deg`` like clicked marks) and the true pose.
    """
    rng = np.random.default_rng(seed)
    rig = analytic.rig()
    rot = Rotation.from_rotvec(rng.normal(0, 1, 3)).as_matrix()  # rows: camera axes in CT
    left = np.array([12.0, -40.0, 95.0])  # true left pinhole (CT mm)
    true_cam = frames.rigid(rot, -rot @ left)
    x, y, v = rot
    a = np.cos(np.radians(ANGLE_DEG)) * v - np.sin(np.radians(ANGLE_DEG)) * y
    tip = left + 0.5 * rig.baseline * x + shift_mm * a  # the pupils' midpoint, shift ahead of the pinholes
    # A 9x6 board of 2.5 mm squares, tilted, about board_depth_mm ahead.
    j, i = np.mgrid[0:6, 0:9]
    board = np.stack([i.ravel() * 2.5 - 10.0, j.ravel() * 2.5 - 6.25, np.zeros(54)], 1)
    tilt = Rotation.from_rotvec([0.35, -0.25, 0.1]).as_matrix()
    in_cam = board @ tilt.T + [0.5, 1.0, board_depth_mm]
    corners_ct = frames.apply(frames.invert(true_cam), in_cam)
    u_l = rig.f * in_cam[:, 0] / in_cam[:, 2] + rig.cx1
    u_r = rig.f * (in_cam[:, 0] - rig.baseline) / in_cam[:, 2] + rig.cx2
    v_px = rig.f * in_cam[:, 1] / in_cam[:, 2] + rig.cy
    left_px = np.stack([u_l, v_px], 1) + rng.normal(0, noise_px, (54, 2))
    right_px = np.stack([u_r, v_px], 1) + rng.normal(0, noise_px, (54, 2))
    corners_cam, _ = triangulate_corners(left_px, right_px, rig.Q)
    off = Rotation.from_rotvec(np.radians(marks_error_deg) * np.array([0.6, -0.5, 0.62])).as_matrix()
    initial = frames.rigid(off @ rot, np.zeros(3))
    pose = ConstrainedPose(initial, a, PoseBounds(), tip_centre=tip, baseline_mm=rig.baseline)
    return corners_cam, corners_ct, pose, true_cam, in_cam


def test_triangulation_through_q_recovers_the_points():
    cam, _, _, _, in_cam = _scene(3.0, noise_px=0.0)
    assert np.abs(cam - in_cam).max() < 1e-9


@pytest.mark.parametrize("shift_mm", [2.2, 4.4])
def test_fit_recovers_a_known_pinhole_offset(shift_mm):
    cam, ct, pose, true_cam, _ = _scene(shift_mm, seed=1)
    check = check_endoscope(cam, ct, pose, bootstrap=60)
    # 0.05 px of corner noise at 55 mm is 0.035 mm of depth noise: the offset within 0.05 mm.
    # A sign error gives -shift; shifting along the viewing direction instead of the shaft
    # leaves it 0.3 mm (2.2) and 0.7 mm (4.4) off, the residual at 0.09 and 0.18 mm.
    assert abs(check.pinhole_offset_mm - shift_mm) < 0.05
    assert check.rms_after_mm < 0.05
    assert check.rms_before_mm > 2.0  # the marks' 3 degrees and the pinholes put on the tip face
    assert check.rms_rotations_only_mm > 5 * check.rms_after_mm
    assert np.allclose(check.cam_from_ct_after, true_cam, atol=0.06)
    # The camera on the tip face sees the board nearer: stereo ~ (1 + shift / Z) times the CT's.
    z = 55.0
    assert check.scale_error_rotations_only == pytest.approx(shift_mm / (z - shift_mm), rel=0.3)
    assert abs(check.scale_error_after) < 1e-3
    assert abs(check.reconstruction_scale_error) < 1e-3  # the rig itself is exact
    # The uncertainty is the noise's: neither zero nor far above the actual error.
    assert 0.002 < check.pinhole_offset_std_mm < 0.05
    assert abs(check.pinhole_offset_mm - shift_mm) < 4 * check.pinhole_offset_std_mm
    assert not check.at_bound


def test_a_grid_numbered_from_another_corner_is_renumbered():
    cam, ct, pose, _, _ = _scene(3.0, seed=5)
    grid = np.arange(54).reshape(6, 9)
    for order, board in ((grid[::-1, ::-1].ravel(), None), (grid[:, ::-1].ravel(), (9, 6))):
        check = check_endoscope(cam[order], ct, pose, bootstrap=0, board=board)
        assert abs(check.pinhole_offset_mm - 3.0) < 0.05 and check.rms_after_mm < 0.05
        assert np.array_equal(np.asarray(order)[check.corner_order], np.arange(54))
        assert check.summary()["corners_renumbered"]
    with pytest.raises(InputError, match="a 8x6 board has 48"):
        check_endoscope(cam, ct, pose, board=(8, 6))


def test_the_offset_uncertainty_grows_with_the_corner_noise():
    quiet = check_endoscope(*_scene(3.0, seed=2, noise_px=0.02)[:3], bootstrap=40)
    noisy = check_endoscope(*_scene(3.0, seed=2, noise_px=0.2)[:3], bootstrap=40)
    assert noisy.pinhole_offset_std_mm > 5 * quiet.pinhole_offset_std_mm
    assert noisy.pinhole_offset_std_jacobian_mm == pytest.approx(noisy.pinhole_offset_std_bootstrap_mm, rel=0.6)


def test_similarity_scale_about_the_origin_and_free():
    rng = np.random.default_rng(3)
    p = rng.normal(0, 10, (30, 3)) + [0, 0, 60]
    rot = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    k, r, t = similarity(p, 1.03 * p @ rot.T + [1.0, 2.0, 3.0])
    assert k == pytest.approx(1.03, abs=1e-12) and np.allclose(r, rot) and np.allclose(t, [1, 2, 3])
    k0, r0, t0 = similarity(p, 0.97 * p @ rot.T, centred=False)
    assert k0 == pytest.approx(0.97, abs=1e-12) and np.allclose(t0, 0)


def test_bad_inputs_are_refused():
    cam, ct, pose, _, _ = _scene(3.0)
    with pytest.raises(InputError, match="corners"):
        check_endoscope(cam[:-1], ct, pose)
    marks_rule = ConstrainedPose(pose.initial_cam_from_ct, pose.shaft_direction)
    with pytest.raises(InputError, match="tip"):
        check_endoscope(cam, ct, marks_rule)
    nan = cam.copy()
    nan[3, 1] = np.nan
    with pytest.raises(InputError, match="finite"):
        check_endoscope(nan, ct, pose)


def test_pinhole_offset_file_round_trip(tmp_path):
    check = check_endoscope(*_scene(3.3, seed=4)[:3], bootstrap=20)
    path = write_pinhole_offset(tmp_path / "out" / "pinhole_offset.json", check, check_file="CHECK.toml")
    doc = json.loads(path.read_text())
    assert doc["rule"] == "tip" and doc["check_file"] == "CHECK.toml"
    assert doc["fit"]["rms_after_mm"] == pytest.approx(check.rms_after_mm)
    offset = read_pinhole_offset(path)
    assert offset.offset_mm == pytest.approx(check.pinhole_offset_mm, abs=0)
    assert offset.std_mm == pytest.approx(check.pinhole_offset_std_mm, abs=0)
    assert [p.name for p in path.parent.iterdir()] == ["pinhole_offset.json"]  # no temporary left


def test_stereo_corners_refuses_a_pair_without_the_board():
    from servct_reg.calibration import StereoCalibration  # noqa: F401 - the type the check takes

    blank = np.full((576, 720, 3), 128, np.uint8)

    class _Cal:  # already-rectified images only need the rectified rig
        rectified = analytic.rig()

    with pytest.raises(InputError, match="left.png: no 9x6 chessboard"):
        stereo_corners(blank, blank, _Cal(), (9, 6), sources=("left.png", "right.png"), rectified=True)


def test_stereo_corners_on_rendered_pairs(phantom_expt1):
    """The image path on real renders: the phantom's calibration chessboards (raw pairs through
    its distorted rig), rectified with the case's own calibration, against the true board poses."""
    from servct_reg.pipeline import load_calibration
    from servct_reg.pngio import read_bgr8

    case, truth_dir = phantom_expt1.case, phantom_expt1.result.truth_dir
    calibration = load_calibration(case)
    doc = json.loads((truth_dir / "truth.json").read_text())["calibration"]
    board = tuple(int(n) for n in doc["board"].split("x"))
    j, i = np.mgrid[0:board[1], 0:board[0]]
    points = np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], 1) * doc["square_mm"]
    folder = case.calibration.chessboard_dir
    for k in (0, 5):
        name = sorted(p.name for p in (folder / "left").iterdir())[k]
        found = stereo_corners(read_bgr8(folder / "left" / name), read_bgr8(folder / "right" / name),
                               calibration, board)
        true = frames.apply(frames.rigid(calibration.R1, np.zeros(3)) @ np.asarray(doc["left_raw_from_board"][k]),
                            points)
        # the detector numbers this board from its far corner (a 180 degree turn of the grid)
        err = min(np.sqrt(np.mean(np.sum((found.points[order] - true) ** 2, 1)))
                  for order in (np.arange(len(true)), np.arange(len(true))[::-1]))
        # measured 0.05-0.12 mm at 50-90 mm (a half-pixel slip of one eye would be ~0.4 mm)
        assert err < 0.2
        assert abs(similarity(true, found.points)[0] - 1) < 0.003
        assert np.abs(found.row_error_px).max() < 0.5


def test_the_check_phantom_gives_its_pinhole_offset(check_phantom):
    """Through the real images: the phantom's endoscope pair, its calib.json, its CT's endoscope
    and marks; the CT corners from the truth's ct_from_board (the bead registration is tested
    on its own)."""
    from calibration_check.run import endoscope_pose, load_calibration
    from servct_reg.ct.io import read_ct
    from servct_reg.markups import read_marks
    from servct_reg.pngio import read_bgr8

    spec, truth = check_phantom.spec, check_phantom.truth
    calibration = load_calibration(spec)
    ct = read_ct(spec.ct)
    _, pose = endoscope_pose(spec, ct, read_marks(spec.marks), calibration, PoseBounds())
    found = stereo_corners(read_bgr8(spec.left), read_bgr8(spec.right), calibration, spec.object.board)
    check = check_endoscope(found.points, truth.corners_ct, pose, board=spec.object.board)
    # measured (experiment 1, seed 0): 4.207 mm against the true 4.204, residual 0.065 mm
    # after and 3.6 mm before; the scale error 5.4 % before (offset / depth: 4.2 / 68 mm)
    assert abs(check.pinhole_offset_mm - truth.pinhole_offset_mm) < 0.05
    assert check.rms_after_mm < 0.15 and check.rms_before_mm > 1.0
    depth = float(np.mean(found.points[:, 2]))
    assert check.scale_error_before == pytest.approx(truth.pinhole_offset_mm / depth, rel=0.25)
    assert abs(check.scale_error_after) < 2e-3
    assert check.pinhole_offset_std_mm < 0.1

"""The reference's per-pixel uncertainty (servct_reg.uncertainty). Ground truth analytic:
fronto-parallel planes and a step between two planes, whose disparity changes with
the shift along the optical axis and with the surface's depth are known in closed form."""

import numpy as np
import pytest

import analytic as A
from servct_reg import frames
from servct_reg.errors import InputError
from servct_reg.pose import ConstrainedPose
from servct_reg.render import SurfaceScene
from servct_reg.uncertainty import UncertaintyOptions, curvature_sigma, floor_sigma, pose_steps, reference_uncertainty

Z = 60.0
CT_FROM_CAM = A.ct_from_cam_example()
CAM_FROM_CT = frames.invert(CT_FROM_CAM)
SHAFT = CT_FROM_CAM[:3, 2]  # the camera looks along the shaft


def _scene(*meshes):
    v, f, n = [], [], 0
    for m in meshes:
        vv, ff = A.to_ct(m, CT_FROM_CAM)
        v.append(vv)
        f.append(np.asarray(ff) + n)
        n += len(vv)
    return SurfaceScene(np.vstack(v), np.vstack(f))


def _pose():
    return ConstrainedPose(CAM_FROM_CT, SHAFT)


def test_shift_alone_gives_the_closed_form_disparity_change():
    stereo = A.rig()
    opts = UncertaintyOptions(rotation_deg=0.0, shift_mm=0.2, surface_voxels=0.0, approximate_voxels=0.0,
                              outline_voxels=0.0)
    u = reference_uncertainty(_scene(A.plane(Z)), stereo, _pose(), CAM_FROM_CT, 0.5, options=opts)
    # A shift s along the optical axis moves the plane to Z -/+ s: half the disparity
    # difference is f b s / (Z^2 - s^2).
    expected = A.F * A.BASELINE * 0.2 / (Z**2 - 0.2**2)
    assert np.nanmax(np.abs(u.parts["pose"] - expected)) < 1e-6
    assert np.nanmax(np.abs(u.depth_std - 0.2)) < 1e-6
    assert np.allclose(u.parts["surface"], 0.0) and np.allclose(u.parts["outline"], 0.0)


def test_surface_part_is_the_depth_error_along_the_ray():
    stereo = A.rig()
    voxel, share = 0.8, 0.25
    opts = UncertaintyOptions(rotation_deg=0.0, shift_mm=0.0, surface_voxels=share, outline_voxels=0.0)
    u = reference_uncertainty(_scene(A.plane(Z)), stereo, _pose(), CAM_FROM_CT, voxel, options=opts)
    h, w = u.disparity_std.shape
    v, uu = np.mgrid[0:h, 0:w]
    ray = np.sqrt(((uu - A.CX1) / A.F) ** 2 + ((v - A.CY) / A.F) ** 2 + 1.0)  # 1 / cos of the viewing angle
    # Moved along its normal (the optical axis) by sigma, the plane's z-depth changes by sigma at
    # every pixel: the ray's longer path to it at the corners does not count.
    d = A.F * A.BASELINE / Z
    assert ray.max() > 1.1  # the corners are oblique enough to tell z-depth from range
    assert np.nanmax(np.abs(u.disparity_std - d / Z * share * voxel)) < 1e-6
    assert np.nanmax(np.abs(u.depth_std - share * voxel)) < 1e-6


def test_approximate_triangles_get_their_own_share():
    stereo = A.rig()
    opts = UncertaintyOptions(rotation_deg=0.0, shift_mm=0.0, surface_voxels=0.1, approximate_voxels=0.6,
                              outline_voxels=0.0)
    scene = _scene(A.plane(Z))
    plain = reference_uncertainty(scene, stereo, _pose(), CAM_FROM_CT, 1.0, options=opts)
    # One of the plane's two triangles (split along its diagonal) approximate: only its pixels change.
    edited = reference_uncertainty(scene, stereo, _pose(), CAM_FROM_CT, 1.0,
                                   approximate_triangles=np.array([True, False]), options=opts)
    ids = scene.render_view(CAM_FROM_CT, stereo.K1, stereo.image_size).triangle_ids
    ratio = edited.depth_std / plain.depth_std
    assert (ids == 0).sum() > 1000 and (ids == 1).sum() > 1000
    assert np.allclose(ratio[ids == 0], 6.0) and np.allclose(ratio[ids == 1], 1.0)


def test_outline_band_next_to_a_step_is_half_the_jump():
    stereo = A.rig()
    # A near half-plane (x < 0, in front) over a far plane: a vertical depth step.
    near = A.box(-200.0, 0.0, -200.0, 200.0, Z - 10.0, Z - 9.0)
    opts = UncertaintyOptions(rotation_deg=0.0, shift_mm=0.0, surface_voxels=0.0, outline_voxels=0.5)
    voxel = 1.0
    u = reference_uncertainty(_scene(A.plane(Z), near), stereo, _pose(), CAM_FROM_CT, voxel, options=opts)
    jump = A.F * A.BASELINE * (1 / (Z - 10.0) - 1 / Z)
    column = A.CX1  # where the step's edge is imaged (x = 0)
    row = u.parts["outline"][288]
    cols = np.arange(len(row))
    # f * outline / Z at the typical (median) depth: the band's half-width in pixels
    band = int(np.ceil(A.F * 0.5 * voxel / np.nanmedian(np.where(cols < column, Z - 10, Z))))
    far_from_edge = np.abs(cols - column) > band + 3
    assert np.all(row[far_from_edge] == 0.0)
    at_edge = np.abs(cols - column) < 1.0
    assert np.allclose(row[at_edge], 0.5 * jump, rtol=1e-6)
    # Everything within the band, on both sides, can see the other surface.
    assert np.all(row[np.abs(cols - column) <= band - 1] >= 0.5 * jump * (1 - 1e-6))


def test_no_outline_band_when_its_share_is_zero():
    stereo = A.rig()
    near = A.box(-200.0, 0.0, -200.0, 200.0, Z - 10.0, Z - 9.0)
    opts = UncertaintyOptions(rotation_deg=0.0, shift_mm=0.0, surface_voxels=0.0, outline_voxels=0.0)
    u = reference_uncertainty(_scene(A.plane(Z), near), stereo, _pose(), CAM_FROM_CT, 1.0, options=opts)
    assert np.nanmax(u.parts["outline"]) == 0.0


def test_pose_steps_are_one_sigma_along_each_parameter():
    pose = _pose()
    opts = UncertaintyOptions(rotation_deg=0.05, shift_mm=0.3)
    steps = pose_steps(pose, CAM_FROM_CT, floor_sigma(opts))
    assert len(steps) == 4
    for k, (minus, plus) in enumerate(steps):
        for sign, p in ((-1, minus), (1, plus)):
            d = pose.params(p) - pose.params(CAM_FROM_CT)
            expected = np.zeros(4)
            expected[k] = sign * (np.deg2rad(0.05) if k < 3 else 0.3)
            assert np.allclose(d, expected, atol=1e-9)


def test_curvature_sigma_of_a_quadratic_objective():
    """Analytic: c(p) = 0.1 + sum_k H_k (p_k - p0_k)^2 / 2 gives sigma_k = sqrt(2 noise / H_k),
    whatever the probe; a flat parameter gets the cap, a very sharp one the floor."""
    pose = _pose()
    p0 = pose.params(CAM_FROM_CT)
    H = np.array([4.0e3, 1.0e9, 2.5e3, 0.0])  # per rad^2 (x3), per mm^2
    opts = UncertaintyOptions(cost_noise=2e-4, rotation_deg=0.01, shift_mm=0.05, max_rotation_deg=1.0,
                              max_shift_mm=2.0)

    def cost(cam_from_ct):
        d = pose.params(cam_from_ct) - p0
        return 0.1 + 0.5 * np.sum(H * d**2)

    sigma, curvature = curvature_sigma(cost, pose, CAM_FROM_CT, [1e-3, 1e-3, 2e-3, 0.2], opts)
    assert np.allclose(curvature, H, rtol=1e-5, atol=1e-3)
    assert sigma[0] == pytest.approx(np.sqrt(2 * 2e-4 / 4.0e3), rel=1e-5)
    assert sigma[1] == pytest.approx(np.deg2rad(0.01))  # sharper than the floor
    assert sigma[2] == pytest.approx(np.sqrt(2 * 2e-4 / 2.5e3), rel=1e-5)
    assert sigma[3] == 2.0  # flat: the cap


@pytest.mark.parametrize("bad", [dict(rotation_deg=-1), dict(surface_voxels=np.nan), dict(max_obliquity_deg=90),
                                 dict(max_shift_mm=0.01), dict(cost_noise=-1)])
def test_options_refuse_impossible_values(bad):
    with pytest.raises(InputError):
        UncertaintyOptions(**bad)


def test_predicted_error_of_a_constant_sigma_is_the_gaussian_one():
    """Analytic: a constant sigma predicts a median |error| of 0.6745 sigma and a Bad3 of 2 Phi(-3 / sigma);
    pixels outside the valid set do not count."""
    from scipy.special import ndtr

    from servct_reg.align.consensus import predicted_error

    sigma = np.full((40, 50), 1.5)
    sigma[:, :10] = 100.0  # not valid: ignored
    valid = np.ones(sigma.shape, bool)
    valid[:, :10] = False
    p = predicted_error(sigma, valid)
    assert p["median_abs_px"] == pytest.approx(0.6745 * 1.5, rel=1e-9)
    assert p["bad3_pct"] == pytest.approx(100 * 2 * ndtr(-2.0), rel=1e-9)


def test_frame_confidence_flags_a_frame_whose_uncertainty_predicts_a_large_error():
    from servct_reg.align.consensus import Consensus, ConsensusOptions, frame_confidence

    zero = np.zeros((30, 30))
    cons = Consensus(np.eye(4), np.zeros(3), np.ones(2, bool), ["", ""], np.zeros(2), {}, zero, zero, "high")
    valid = np.ones((30, 30), bool)
    opts = ConsensusOptions(max_predicted_median_px=0.2, max_predicted_bad3_pct=1.0)
    fine = frame_confidence(cons, np.full((30, 30), 0.25), valid, opts)  # median 0.169 px, Bad3 ~0
    assert fine.confidence == "high" and fine.predicted["median_abs_px"] == pytest.approx(0.6745 * 0.25)
    broad = frame_confidence(cons, np.full((30, 30), 0.4), valid, opts)  # median 0.27 px
    assert broad.confidence == "low" and "median error of 0.27 px" in broad.low_confidence_reasons[0]
    tails = np.full((30, 30), 0.1)
    tails[:3] = 5.0  # 10 % of pixels with sigma 5 px: Bad3 5.5 %
    edged = frame_confidence(cons, tails, valid, opts)
    assert edged.confidence == "low" and "off by more than 3 px" in edged.low_confidence_reasons[0]

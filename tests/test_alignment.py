"""Constrained alignment, consensus and the manual path (paper 2.6-2.7).

Ground truth: analytic scenes for the objective and the consensus rules; the
phantom's truth for the accuracy of the whole frame pipeline.
"""

import json
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import analytic
from servct_reg import frames
from servct_reg.align.consensus import consensus
from servct_reg.align.motion import disparity_derivatives, image_motion, jump_mask, pose_twists
from servct_reg.align.optimise import AlignOptions, agreeing, align_multistart, align_once, pixel_scales, start_points
from servct_reg.align.refine import RefineOptions
from servct_reg.align.texture import TextureTarget
from servct_reg.align.photo import PhotoOptions, build_pyramid, photo_score, visible_in_right
from servct_reg.errors import InputError
from servct_reg.phantom.scoring import reference_error, scoring_mask, true_maps
from servct_reg.manual_alignment import read_manual_alignments
from servct_reg.pipeline import BuildOptions, build_frame, case_options, load_calibration
from servct_reg.pose import ConstrainedPose
from servct_reg.reference import render_reference
from servct_reg.render import SurfaceScene
from servct_reg.scan.mesh import ScanMesh

# --------------------------------------------------------------------------
# Analytic: a textured height field seen by the analytic rig
# --------------------------------------------------------------------------


def _terrain(n=240):
    x = np.linspace(-60, 60, n)
    X, Y = np.meshgrid(x, x)
    Z = 90 + 8 * np.sin(X / 7) * np.cos(Y / 9) + 3 * np.sin(X / 2.1 + Y / 3.3)
    V = np.stack([X, Y, Z], -1).reshape(-1, 3)
    i = np.arange(n - 1)
    rows, cols = np.meshgrid(i, i)
    a = (rows * n + cols).ravel()
    F = np.concatenate([np.stack([a, a + n, a + 1], 1), np.stack([a + 1, a + n, a + n + 1], 1)])
    return V, F


def _texture(points):
    """A smooth, band-limited procedural texture (grey 0-255) of CT points."""
    p = points / 1.7
    t = (np.sin(p[:, 0]) * np.cos(1.3 * p[:, 1]) + np.sin(0.7 * p[:, 0] + 1.9 * p[:, 2])
         + np.cos(2.3 * p[:, 1] - p[:, 2]))
    return 128 + 40 * t


def _image(scene, cam_from_ct, K, size):
    view = scene.render_view(cam_from_ct, K, size)
    pts = frames.apply(frames.invert(cam_from_ct), view.points()[view.hit])
    grey = np.zeros(view.depth.shape)
    grey[view.hit] = _texture(pts)
    return np.repeat(np.clip(grey, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


@pytest.fixture(scope="module")
def textured():
    ct_from_cam = analytic.ct_from_cam_example()
    V, F = _terrain()
    scene = SurfaceScene(frames.apply(ct_from_cam, V), F)
    rig = analytic.rig()
    truth = frames.invert(ct_from_cam)
    left = _image(scene, truth, rig.K1, rig.image_size)
    right = _image(scene, rig.right_from_left @ truth, rig.K2, rig.image_size)
    return scene, rig, truth, left, right, frames.rotate(ct_from_cam, [0, 0, 1.0])


def test_visible_in_right_is_a_z_buffer_of_the_left_disparity():
    # row: a near patch (d = 20) at columns 30-34 lands on right-image columns 10-14
    # and hides the far pixels (d = 5) that land there too: columns 15-19 (and at
    # most one more, as splatting covers the column after the patch's last).
    d = np.full((1, 40), 5.0)
    d[0, 30:35] = 20.0
    vis = visible_in_right(d)[0]
    hidden = set(np.flatnonzero(~vis)) - set(range(5))
    assert set(range(15, 20)) <= hidden <= set(range(15, 21))
    assert vis[30:35].all() and vis[21:30].all() and vis[35:].all()
    assert not vis[:5].any()  # columns 0-4 land left of the right image


def test_photo_score_is_lowest_at_the_true_pose(textured):
    scene, rig, truth, left, right, axis = textured
    options = PhotoOptions()
    pyramid = build_pyramid(left, right, rig, (0, 1), options)
    pose = ConstrainedPose(truth, axis)
    for level in (0, 1):
        best = photo_score(scene, truth, pyramid[level], options)
        assert best.zncc > 0.95 and best.usable_fraction > 0.5
        for k in range(4):
            p = np.zeros(4)
            p[k] = np.deg2rad(0.3) if k < 3 else 0.3
            assert photo_score(scene, pose.cam_from_ct(p), pyramid[level], options).cost > best.cost


@pytest.mark.parametrize("refine", [RefineOptions(), RefineOptions(derivatives="renders", line_search=0)],
                         ids=["analytic", "renders"])
def test_align_once_recovers_an_analytic_pose(textured, refine):
    scene, rig, truth, left, right, axis = textured
    options = AlignOptions(levels=(2,), steps=(8.0,), max_evals=(120,), refine_levels=(1, 0), refine=refine)
    pyramid = build_pyramid(left, right, rig, (2, 1, 0), options.photo)
    pose = ConstrainedPose(truth, axis)
    start = np.r_[np.deg2rad([1.2, -0.8, 1.5]), 1.2]  # about 40 px and 1 px of disparity off
    a = align_once(scene, pyramid, pose, start, options)
    # What matters is the disparity: within 0.05 px RMS of the truth (measured 0.03; a
    # half-pixel or baseline-sign slip would be 0.5 px or more).
    d_true = rig.depth_to_disparity(scene.render_view(truth, rig.K1, rig.image_size).depth)
    d_found = rig.depth_to_disparity(scene.render_view(a.cam_from_ct, rig.K1, rig.image_size).depth)
    ok = np.isfinite(d_true) & np.isfinite(d_found)
    assert np.sqrt(np.mean((d_true[ok] - d_found[ok]) ** 2)) < 0.05
    assert np.rad2deg(np.abs(a.params[:3])).max() < 0.05 and abs(a.params[3]) < 0.05
    assert a.n_evals <= sum(options.max_evals) + len(options.levels) + 2 * 55  # + two refinements
    # deterministic: the same start gives the same pose to the last bit
    assert np.array_equal(align_once(scene, pyramid, pose, start, options).cam_from_ct, a.cam_from_ct)


def test_disparity_derivatives_are_those_of_fresh_renders(textured):
    """Analytic scene: the disparity derivative the Gauss-Newton finish takes from the hit
    triangles' planes (no extra render) equals central differences of fresh renders 0.05 px
    of image motion either side, wherever the difference stays on one triangle (a pixel whose
    step crosses a triangle edge of the rough height field differs by the kink)."""
    scene, rig, truth, *_, axis = textured
    pose = ConstrainedPose(truth, axis)
    p = np.r_[np.deg2rad([0.4, -0.3, 0.8]), 0.7]
    view = scene.render_view(pose.cam_from_ct(p), rig.K1, rig.image_size)
    d0 = rig.depth_to_disparity(view.depth)
    D = disparity_derivatives(view, rig, pose_twists(pose, p))
    scales = pixel_scales(scene, pose, rig)
    smooth = ~jump_mask(d0, 0.5)
    for k in range(4):
        h = 0.05 / scales[k]
        fd = []
        for sign in (1, -1):
            q = p.copy()
            q[k] += sign * h
            fd.append(rig.depth_to_disparity(scene.render_view(pose.cam_from_ct(q), rig.K1, rig.image_size).depth))
        fd = (fd[0] - fd[1]) / (2 * h)
        ok = np.isfinite(fd) & np.isfinite(D[..., k]) & smooth
        rel = np.abs(fd - D[..., k])[ok] / np.median(np.abs(D[..., k][ok]))
        # measured: median 5e-10 to 4e-8, 1 % of the pixels above 0.01-0.07 (the kinks)
        assert ok.mean() > 0.99 and np.median(rel) < 1e-6 and np.mean(rel > 0.2) < 0.01, (k, np.median(rel))


def test_image_motion_is_that_of_the_moved_points(textured):
    """Analytic: the image motion per parameter (what the texture term's derivative uses)
    equals the projection of the seen points moved by a tiny change of each parameter."""
    scene, rig, truth, *_, axis = textured
    pose = ConstrainedPose(truth, axis)
    p = np.r_[np.deg2rad([0.4, -0.3, 0.8]), 0.7]
    view = scene.render_view(pose.cam_from_ct(p), rig.K1, rig.image_size)
    motion = image_motion(view.depth, view.directions, rig.K1, pose_twists(pose, p))
    hit = view.hit
    v, u = np.nonzero(hit)
    scales = pixel_scales(scene, pose, rig)
    for k in range(4):
        h = 1e-4 / scales[k]
        q = p.copy()
        q[k] += h
        moved = frames.apply(pose.cam_from_ct(q) @ frames.invert(pose.cam_from_ct(p)), view.points()[hit])
        du = (rig.f * moved[:, 0] / moved[:, 2] + rig.cx1 - u) / h
        dv = (rig.f * moved[:, 1] / moved[:, 2] + rig.cy - v) / h
        err = np.hypot(du - motion[..., k, 0][hit], dv - motion[..., k, 1][hit])
        assert err.max() < 1e-5 * np.median(np.hypot(du, dv))  # measured 9e-7 at most (the forward difference)


def test_multistart_stops_once_starts_agree(textured):
    """Analytic: from starts that all reach the true pose, ``stop_agreeing=2`` ends the set
    after the second start, the two agree (the consensus's two inliers), and the progress
    callback hears of each start as it ends; without it every start runs."""
    scene, rig, truth, left, right, axis = textured
    pose = ConstrainedPose(truth, axis)
    base = AlignOptions(levels=(2,), steps=(8.0,), max_evals=(120,), refine_levels=(1,), n_starts=4,
                        start_spread_deg=0.5, start_spread_mm=0.5)
    heard = []
    early = align_multistart(scene, left, right, rig, pose, replace(base, stop_agreeing=2),
                             progress=lambda i, n, a: heard.append((i, n, a)))
    assert len(early) == 2 and [(i, n) for i, n, _ in heard] == [(1, 4), (2, 4)]
    assert all(a is b for a, (_, _, b) in zip(early, heard))

    def disparity(a):
        return rig.depth_to_disparity(scene.render_view(a.cam_from_ct, rig.K1, rig.image_size).depth)

    maps = [disparity(a) for a in early]
    assert agreeing(early, maps, base).all()
    ok = np.isfinite(maps[0]) & np.isfinite(maps[1])
    assert np.sqrt(np.mean((maps[0][ok] - maps[1][ok]) ** 2)) <= base.agree_px
    assert len(align_multistart(scene, left, right, rig, pose, base)) == 4
    # an alignment 0.2 degrees of tilt away (0.19 px RMS of disparity on this height field) does not agree
    tilted = replace(early[1], cam_from_ct=pose.cam_from_ct(early[1].params + [np.deg2rad(0.2), 0, 0, 0]),
                     cost=early[0].cost + 0.001)
    assert agreeing([early[0], tilted], [maps[0], disparity(tilted)], base).tolist() == [True, False]
    # nor one whose cost exceeds the best one's by more than agree_cost
    worse = replace(early[1], cost=early[0].cost + 2 * base.agree_cost)
    assert agreeing([early[0], worse], maps, base).tolist() == [True, False]


def test_multistart_on_threads_gives_the_same_poses(textured):
    """Analytic: two starts at a time (``workers=2``) give every start's pose to the bit, in
    start order, and the progress callback hears of each start once, counting up."""
    scene, rig, truth, left, right, axis = textured
    pose = ConstrainedPose(truth, axis)
    options = AlignOptions(levels=(2,), steps=(8.0,), max_evals=(120,), refine_levels=(1,), n_starts=4,
                           start_spread_deg=0.5, start_spread_mm=0.5)
    alone = align_multistart(scene, left, right, rig, pose, options)
    heard = []
    together = align_multistart(scene, left, right, rig, pose, options, workers=2,
                                progress=lambda i, n, a: heard.append((i, n, a)))
    assert [np.array_equal(a.cam_from_ct, b.cam_from_ct) and a.cost == b.cost for a, b in zip(alone, together)] \
        == [True] * 4
    assert [(i, n) for i, n, _ in heard] == [(1, 4), (2, 4), (3, 4), (4, 4)]
    assert sorted(id(a) for _, _, a in heard) == sorted(id(a) for a in together)
    with pytest.raises(InputError, match="workers"):
        align_multistart(scene, left, right, rig, pose, options, workers=0)


def test_texture_levels_skip_the_combined_search_where_photo_consistency_holds(textured):
    """Analytic height field, its scan the same mesh with the texture as vertex colours: the
    relief holds the pose, so at the texture level photo-consistency alone ends in the
    texture's basin (texture cost below ``texture_capture_cost``) and the combined search is
    skipped: a fraction of its rays there, the same accuracy after the finish."""
    scene, rig, truth, left, right, axis = textured
    V, F = _terrain()
    points = frames.apply(analytic.ct_from_cam_example(), V)
    grey = np.clip(_texture(points), 0, 255).astype(np.uint8)
    target = TextureTarget(ScanMesh(points, F, vertex_colors=np.repeat(grey[:, None], 3, axis=1)))
    pose = ConstrainedPose(truth, axis)
    start = np.r_[np.deg2rad([0.5, -0.4, 0.8]), 0.5]
    options = AlignOptions(levels=(2,), steps=(8.0,), max_evals=(120,), refine_levels=(1,))
    runs = {cap: align_once(scene, build_pyramid(left, right, rig, (2, 1), options.photo), pose, start,
                            replace(options, texture_capture_cost=cap), texture=target) for cap in (0.8, None)}
    for a in runs.values():
        assert np.rad2deg(np.abs(a.params[:3])).max() < 0.05 and abs(a.params[3]) < 0.05
    assert runs[0.8].level_rays[2] < 0.5 * runs[None].level_rays[2]


def test_start_points_are_seeded():
    a, b = start_points(AlignOptions(n_starts=5, seed=3)), start_points(AlignOptions(n_starts=5, seed=3))
    assert np.array_equal(a, b) and np.all(a[0] == 0)
    assert not np.array_equal(a, start_points(AlignOptions(n_starts=5, seed=4)))


def test_consensus_rejects_the_outlier_and_averages_the_rest(textured):
    scene, rig, truth, *_ = textured
    rng = np.random.default_rng(0)
    good = [frames.rigid(Rotation.from_rotvec(rng.normal(0, 0.001, 3)), np.zeros(3)) @ truth for _ in range(4)]
    bad = frames.rigid(Rotation.from_rotvec([0.0, 0.06, 0.0]), np.zeros(3)) @ truth
    true_disp = rig.depth_to_disparity(scene.render_view(truth, rig.K1, rig.image_size).depth)
    estimates = {"a": true_disp + rng.normal(0, 0.5, true_disp.shape), "b": true_disp + 0.3}
    c = consensus(scene, rig, good + [bad], costs=[0.1, 0.1, 0.1, 0.1, 0.1], texture_fraction=0.8,
                  estimates=estimates)
    assert c.inliers.tolist() == [True, True, True, True, False]
    assert "Bad3" in c.outlier_reasons[4]
    # the mean of near-identical poses is close to the truth, and the frame is confident
    assert Rotation.from_matrix(c.cam_from_ct[:3, :3] @ truth[:3, :3].T).magnitude() < 0.001
    assert c.confidence == "high" and c.spread_px[:4].max() < 0.2 and c.spread_px[4] > 3
    assert c.disparity_std.shape == true_disp.shape and np.nanmedian(c.disparity_std) < 0.2
    # C_ct lies on the surface, near the middle of the view
    centre_cam = frames.apply(truth, c.centre_ct)
    u = rig.f * centre_cam[0] / centre_cam[2] + rig.cx1
    v = rig.f * centre_cam[1] / centre_cam[2] + rig.cy
    assert abs(u - rig.width / 2) < rig.width / 4 and abs(v - rig.height / 2) < rig.height / 4


def test_consensus_cost_rule_and_low_confidence(textured):
    scene, rig, truth, *_ = textured
    tilted = frames.rigid(Rotation.from_rotvec([0.0, 0.01, 0.0]), np.zeros(3)) @ truth
    c = consensus(scene, rig, [truth, tilted], costs=[0.10, 0.10 + 0.05], texture_fraction=0.05)
    assert c.inliers.tolist() == [True, False] and "exceeds the best" in c.outlier_reasons[1]
    assert c.confidence == "low"
    assert any("texture" in r for r in c.low_confidence_reasons)
    assert any("inlier" in r for r in c.low_confidence_reasons)


def test_consensus_unconfirmed_by_every_estimate_is_low_confidence(textured):
    # Both independent estimates are 5 px off everywhere: every alignment fails the
    # Bad3 rule alike. The rule is then not applied (all kept), and the frame is
    # low-confidence for that reason alone (the alignments agree, the texture is good).
    scene, rig, truth, *_ = textured
    tilted = frames.rigid(Rotation.from_rotvec([0.0, 0.0005, 0.0]), np.zeros(3)) @ truth
    true_disp = rig.depth_to_disparity(scene.render_view(truth, rig.K1, rig.image_size).depth)
    estimates = {"a": true_disp + 5.0, "b": true_disp - 5.0}
    c = consensus(scene, rig, [truth, tilted], costs=[0.1, 0.1], texture_fraction=0.8, estimates=estimates)
    assert c.inliers.all() and min(c.bad3_pct["a"].min(), c.bad3_pct["b"].min()) > 90
    assert c.confidence == "low"
    assert len(c.low_confidence_reasons) == 1 and "independent estimate" in c.low_confidence_reasons[0]
    assert c.summary()["confidence"] == "low"
    # One estimate confirming the alignments is enough for the rule (and the confidence).
    c = consensus(scene, rig, [truth, tilted], costs=[0.1, 0.1], texture_fraction=0.8,
                  estimates={"a": true_disp + 5.0, "b": true_disp})
    assert c.confidence == "high" and c.inliers.all(), c.low_confidence_reasons


def test_manual_alignments_in_both_forms(tmp_path, textured):
    scene, rig, truth, *_ = textured
    pose = ConstrainedPose(truth, [0, 0, 1.0])
    path = tmp_path / "alignments.json"
    path.write_text(json.dumps({"alignments": [{"cam_from_ct": truth.tolist()},
                                               {"rotation_deg": [0.5, 0, 0], "shift_mm": 1.0}]}))
    a, b = read_manual_alignments(path, pose)
    assert np.allclose(a, truth)
    assert np.allclose(pose.params(b), [np.deg2rad(0.5), 0, 0, 1.0])
    path.write_text(json.dumps({"alignments": [{"rotation_deg": [0.5, 0]}]}), encoding="utf-8")
    with pytest.raises(InputError, match="alignments.json alignment #1"):
        read_manual_alignments(path, pose)
    path.write_text("[]", encoding="utf-8")
    with pytest.raises(InputError, match="alignments.json"):
        read_manual_alignments(path, pose)


# --------------------------------------------------------------------------
# The phantom: the frame pipeline against the truth
# --------------------------------------------------------------------------

OPTIONS = replace(BuildOptions(overlays=False), align=replace(AlignOptions(), n_starts=4))


def _build_and_score(phantom):
    case = phantom.case
    calibration = load_calibration(case)
    inputs = case.frames[0]
    result = build_frame(inputs, calibration, case_options(case, OPTIONS))
    ft = phantom.truth.frame(inputs.id)
    tm = true_maps(phantom.truth, ft, calibration)
    true_pose = frames.rigid(calibration.R1, np.zeros(3)) @ ft.left_raw_from_ct
    voxel = max(phantom.truth.doc["ct"]["spacing"])
    mask = scoring_mask(result.scene, true_pose, calibration.rectified, tm, voxel)
    ref = result.frame.references["CT"]

    def error(cam_from_ct):
        r = render_reference(result.scene, cam_from_ct, calibration.rectified)
        return reference_error(r.disparity, r.depth_left, r.occlusion_left, tm, mask)

    final = reference_error(ref.disparity, ref.depth_left, ref.occlusion_left, tm, mask)
    scores = {"final": final, "marks": error(result.initial_pose.cam_from_ct), "true_pose": true_pose,
              "truth_maps": tm}
    return scores, result, ft


@pytest.fixture(scope="module")
def expt1_built(phantom_expt1):
    return _build_and_score(phantom_expt1)


def test_alignment_is_within_bounds_of_the_truth(expt1_built):
    scores, result, ft = expt1_built
    final, cons = scores["final"], result.consensus
    # The noisy marks start several px away; the paper's manual alignment reached
    # about 2 px and 2 mm. The project's targets (0.3 px, 0.3 mm, median over frames) are
    # met on the full preset (0.17 px, 0.18 mm over 16 frames, docs/alignment.md); on
    # the small preset's 1.1 mm voxels the CT surface's own shape error leaves about
    # 0.3 px and 0.36 mm, hence the bounds here.
    assert scores["marks"].rms_disparity_px > 3.0
    assert final.rms_disparity_px <= 0.33 and final.rms_depth_mm <= 0.4
    # The pose itself against the true pose (measured 0.64 degrees, nearly all of it roll, and
    # 0.22 mm; the classic search 0.46 degrees and 0.30 mm at the same reference error, 0.23 px:
    # the CT surface's offset pulls the view a little, and roll, which moves the image least,
    # lies in a flat valley; a better surface can only shrink both).
    true_pose = scores["true_pose"]
    rotation_error = Rotation.from_matrix(cons.cam_from_ct[:3, :3] @ true_pose[:3, :3].T).magnitude()
    assert np.rad2deg(rotation_error) < 0.7
    assert np.linalg.norm(frames.camera_centre(cons.cam_from_ct) - frames.camera_centre(true_pose)) < 1.0
    assert final.n_pixels > 0.6 * int(np.count_nonzero(result.reference.occlusion_left == 0))
    # Repeated (multi-start) alignments agree: spread at most 0.2 px RMS disparity, and
    # the frame is not flagged for spread or inliers. On this view the phantom's SGBM and
    # quasi-dense matchers have Bad3 above 20 % against every alignment, so no independent
    # estimate confirms it: that flags it, and so may the error its uncertainty predicts
    # (the small preset's 1.1 mm voxels).
    assert cons.inliers.all() and cons.spread_px.max() <= 0.2
    unconfirmed = all((v > OPTIONS.consensus.bad3_outlier_pct).all() for v in cons.bad3_pct.values())
    other = [r for r in cons.low_confidence_reasons
             if "independent estimate" not in r and "uncertainty predicts" not in r]
    assert not other, cons.low_confidence_reasons
    assert cons.confidence == ("low" if unconfirmed or cons.low_confidence_reasons else "high")
    assert cons.predicted is not None and cons.predicted["median_abs_px"] > 0
    # The shift puts the pinhole inside the shaft, as the paper found (2.5); on the small
    # preset it also absorbs that surface offset (0.8 mm here), so it lands within 1 mm
    # of the true offset (within 0.5 mm on the full preset, docs/alignment.md).
    shift = result.figures["final_params"]["shift_mm"]
    assert abs(shift - ft.pinhole_offset_mm) < 1.0


def test_membrane_frame_over_the_whole_image(expt1_built):
    """Small-preset truth, the view of bowel loops, a painted membrane and fat: the reference
    over every pixel valid in both it and the truth, the share of pixels whose error lies
    within two of its standard deviations, and the confident mask's pixels."""
    from servct_reg.demo import uncertainty_calibration
    from servct_reg.pipeline.extras import confident_mask

    scores, result, ft = expt1_built
    tm, ref, sigma = scores["truth_maps"], result.reference, result.uncertainty.disparity_std
    whole = reference_error(ref.disparity, ref.depth_left, ref.occlusion_left, tm)
    calibration = uncertainty_calibration(ref, sigma, tm)
    kept = confident_mask(ref.occlusion_left, ref.disparity, sigma, OPTIONS.confident_max_std_px)
    confident = reference_error(ref.disparity, ref.depth_left, ref.occlusion_left, tm, kept)
    # Measured: median 0.19 px, Bad3 1.6 %; the confident mask keeps 93 % of the valid pixels,
    # 0.15 % of them off by more than 3 px. The uncertainty's defaults are calibrated on the
    # full preset (docs/alignment.md); on these 1.1 mm voxels the pose error the coarse
    # surface induces exceeds what the objective's curvature predicts, and the standard
    # deviations are too small: 38 % of the pixels within one, 74 % within two.
    assert whole.median_abs_disparity_px <= 0.23 and whole.bad3_pct <= 2.0
    assert calibration["within_1_sigma"] >= 0.33 and calibration["within_2_sigma"] >= 0.7
    assert confident.n_pixels >= 0.88 * whole.n_pixels and confident.bad3_pct <= 0.25


def test_featureless_kidney_is_accurate_or_flagged(phantom_expt2):
    scores, result, ft = _build_and_score(phantom_expt2)
    final, cons = scores["final"], result.consensus
    within = final.rms_disparity_px <= 0.3 and final.rms_depth_mm <= 0.3
    # Outside the bounds it must be flagged, by the error its uncertainty predicts (the flat
    # objective of a view with little texture widens the pose's standard deviations) or for
    # want of an independent confirmation.
    flagged = cons.confidence == "low" and any("uncertainty predicts" in r or "independent estimate" in r
                                               for r in cons.low_confidence_reasons)
    assert within or flagged, (final, cons.low_confidence_reasons)
    assert final.rms_disparity_px < scores["marks"].rms_disparity_px

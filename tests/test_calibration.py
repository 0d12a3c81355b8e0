"""Stereo calibration and rectification (paper section 2.2).

Ground truth, unless a test says "analytic": the phantom's raw da Vinci rig
(``da_vinci_rig(1, 0)``: true K, D, R, T) and 16 chessboard pairs rendered
through it (``render_chessboard_pairs``), whose true rectification is
``cv2.stereoRectify`` on the true rig (``rig.rectify``).

Rendering takes ~30 s, so the pairs are rendered once per module, and tests
that only need to exercise the bookkeeping reuse the corners already found in
an image (:func:`cached_detection`, keyed by the image bytes).
"""

import hashlib
import json
import math

import cv2
import numpy as np
import pytest

from servct_reg.calibration import calibrate as calib_mod
from servct_reg.calibration import (
    CalibrationOptions,
    ChessboardDetection,
    StereoCalibration,
    StereoView,
    calibrate_stereo,
    detect_chessboard,
    find_image_pairs,
    iter_views,
    match_corner_order,
)
from servct_reg.cli import main as cli_main
from servct_reg.errors import InputError
from servct_reg.phantom.chessboard import render_chessboard_pairs
from servct_reg.phantom.optics import RawStereoRig, da_vinci_rig
from servct_reg.rectify import rectify_pair, rectify_points

BOARD = (9, 6)
SQUARE_MM = 2.5
OPTIONS = CalibrationOptions(board=BOARD, square_mm=SQUARE_MM)
_UNDISTORT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)


# --------------------------------------------------------------------------
# fixtures and helpers
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def phantom():
    rig = da_vinci_rig(1, 0)
    pairs = render_chessboard_pairs(rig, board=BOARD, square_mm=SQUARE_MM, n_poses=16, seed=0)
    return rig, pairs


def make_views(pairs):
    return [StereoView(f"{k:02d}", p.left_bgr, p.right_bgr, f"left_{k:02d}.png", f"right_{k:02d}.png")
            for k, p in enumerate(pairs)]


@pytest.fixture(scope="module")
def calibration(phantom):
    _, pairs = phantom
    return calibrate_stereo(make_views(pairs), OPTIONS)


_DETECTIONS = {}
_real_detect = calib_mod.detect_chessboard


def cached_detection(image, *args, **kwargs):
    """detect_chessboard, memoised on the image bytes (same image, same corners)."""
    image = np.ascontiguousarray(image)
    key = (image.shape, hashlib.sha1(image.tobytes()).hexdigest(), args, tuple(sorted(kwargs.items())))
    if key not in _DETECTIONS:
        _DETECTIONS[key] = _real_detect(image, *args, **kwargs)
    return _DETECTIONS[key]


@pytest.fixture
def fast_detection(monkeypatch, calibration):
    """Reuse corners found by earlier detections (after the `calibration` fixture ran for real)."""
    monkeypatch.setattr(calib_mod, "detect_chessboard", cached_detection)


def intrinsic_errors(rig, K1, K2, T):
    """Worst relative focal error, worst principal-point error (px), relative baseline error."""
    f = max(abs(K[i, i] / Kt[i, i] - 1) for K, Kt in ((K1, rig.K1), (K2, rig.K2)) for i in (0, 1))
    pp = max(np.abs(K1[:2, 2] - rig.K1[:2, 2]).max(), np.abs(K2[:2, 2] - rig.K2[:2, 2]).max())
    b = abs(np.linalg.norm(T) / rig.baseline - 1)
    return f, pp, b


def true_row_error(rig, K1, D1, K2, D2, R1, R2, P1, P2, n=4000):
    """Row error of an estimated rectification on exact correspondences.

    Random 3D points 30-120 mm in front of the left camera are projected into
    both raw images through the TRUE rig; their rows after rectification by
    the ESTIMATED model must agree. Unlike the corner row error this measures
    the calibration alone (no detection noise), over the whole image.
    """
    rng = np.random.default_rng(7)
    uv = rng.uniform([0, 0], [rig.width - 1, rig.height - 1], (n, 2))
    pts = rig.directions_at("left", uv) * rng.uniform(30, 120, n)[:, None]
    ur = rig.project("right", pts @ rig.R.T + rig.T)
    ok = (ur >= 0).all(axis=1) & (ur[:, 0] <= rig.width - 1) & (ur[:, 1] <= rig.height - 1)
    a = cv2.undistortPoints(uv[ok].reshape(-1, 1, 2), K1, D1, R=R1, P=P1, criteria=_UNDISTORT).reshape(-1, 2)
    b = cv2.undistortPoints(ur[ok].reshape(-1, 1, 2), K2, D2, R=R2, P=P2, criteria=_UNDISTORT).reshape(-1, 2)
    return float(np.sqrt(np.mean((a[:, 1] - b[:, 1]) ** 2)))


def plain_opencv(pairs):
    """The textbook OpenCV pipeline: findChessboardCorners + cornerSubPix(11x11),
    calibrateCamera and stereoCalibrate with default flags, stereoRectify."""
    obj = OPTIONS.object_points
    left, right = [], []
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
    for p in pairs:
        gl, gr = (cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in (p.left_bgr, p.right_bgr))
        fl, cl = cv2.findChessboardCorners(gl, BOARD)
        fr, cr = cv2.findChessboardCorners(gr, BOARD)
        if fl and fr:
            left.append(cv2.cornerSubPix(gl, cl, (11, 11), (-1, -1), crit))
            right.append(cv2.cornerSubPix(gr, cr, (11, 11), (-1, -1), crit))
    size = (gl.shape[1], gl.shape[0])
    _, K1, D1, _, _ = cv2.calibrateCamera([obj] * len(left), left, size, None, None)
    _, K2, D2, _, _ = cv2.calibrateCamera([obj] * len(right), right, size, None, None)
    _, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate([obj] * len(left), left, right, K1, D1, K2, D2, size)
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(K1, D1, K2, D2, size, R, T, flags=cv2.CALIB_ZERO_DISPARITY,
                                                alpha=OPTIONS.alpha)
    return dict(K1=K1, D1=D1, K2=K2, D2=D2, R=R, T=T, R1=R1, R2=R2, P1=P1, P2=P2, n=len(left))


def rotation_error_deg(Ra, Rb) -> float:
    return math.degrees(np.linalg.norm(cv2.Rodrigues(Ra @ Rb.T)[0]))


# --------------------------------------------------------------------------
# accuracy on the phantom
# --------------------------------------------------------------------------
def test_calibration_recovers_the_phantom_rig(phantom, calibration):
    rig, _ = phantom
    c = calibration
    assert len(c.used_views) == 16 and c.rejected == ()
    f_err, pp_err, b_err = intrinsic_errors(rig, c.K1, c.K2, c.T)
    # The project's accuracy targets (docs/calibration.md) ...
    assert c.rms_stereo <= 0.3 and c.rms_left <= 0.3 and c.rms_right <= 0.3
    assert f_err <= 0.005 and b_err <= 0.01 and pp_err <= 2.0
    # ... and tighter ones, a few times the measured errors (see docs/calibration.md),
    # so that a real regression fails.
    assert c.rms_stereo <= 0.1
    assert f_err <= 0.001 and pp_err <= 1.0 and b_err <= 0.002
    assert rotation_error_deg(c.R, rig.R) <= 0.1
    assert np.allclose(c.T.ravel(), rig.T, atol=0.02)
    # k1 and the tangential terms are well determined; k2 trades off against
    # the views' coverage, and k3 (0 in the truth) is left out by the BIC test.
    for D, Dt in ((c.D1.ravel(), rig.D1), (c.D2.ravel(), rig.D2)):
        assert abs(D[0] - Dt[0]) <= 0.01 and np.allclose(D[2:4], Dt[2:4], atol=3e-4) and D[4] == 0
    assert c.distortion_note.startswith("k3 fixed at 0")


def test_corner_detection_is_unbiased(phantom):
    """Detected corners against the phantom's true corner pixels: a half-pixel
    convention slip (which calibration would absorb into the principal point)
    shows here as a mean offset."""
    _, pairs = phantom
    errors = []
    for p in pairs[::3]:
        for image, truth in ((p.left_bgr, p.corners_left), (p.right_bgr, p.corners_right)):
            det = cached_detection(image, BOARD)
            found, _ = match_corner_order(truth, det.corners, BOARD)
            errors.append(found - truth)
    errors = np.concatenate(errors)
    assert np.sqrt(np.mean(np.sum(errors ** 2, axis=1))) <= 0.1
    assert np.all(np.abs(errors.mean(axis=0)) <= 0.02)


def test_rectified_rig_matches_truth(phantom, calibration):
    rig, _ = phantom
    truth = rig.rectify(alpha=OPTIONS.alpha)
    rect = calibration.rectified
    assert rect.cx1 == rect.cx2  # CALIB_ZERO_DISPARITY
    # A few times the measured errors (f 0.03 %, baseline 0.003 %), as in the test above.
    assert rect.f == pytest.approx(truth.stereo.f, rel=1e-3)
    assert rect.baseline == pytest.approx(truth.stereo.baseline, rel=2e-3)
    assert abs(rect.cx1 - truth.stereo.cx1) <= 2.0 and abs(rect.cy - truth.stereo.cy) <= 2.0
    # The rectifying rotations differ from the truth by a tiny amount.
    assert rotation_error_deg(calibration.R1, truth.R1) <= 0.1


def test_row_error_after_rectification(phantom, calibration):
    rig, _ = phantom
    c = calibration
    # Detected corners, rectified: RMS of v_left - v_right (the project's target;
    # measured 0.073 px, nearly all the corners' own noise of ~0.05 px per image).
    assert c.row_error_rms <= 0.2
    assert c.row_error_max <= 1.0  # measured 0.45 px
    # Exact correspondences from the true rig (no detection noise), over the
    # whole image: measured 0.036 px.
    err = true_row_error(rig, c.K1, c.D1, c.K2, c.D2, c.R1, c.R2, c.P1, c.P2)
    assert err <= 0.1


def test_row_error_is_computed_from_the_rectified_corners(phantom, calibration):
    # Recompute the corner row error independently for one view.
    _, pairs = phantom
    view = calibration.views[3]
    det_l = detect_chessboard(pairs[3].left_bgr, BOARD)
    det_r = detect_chessboard(pairs[3].right_bgr, BOARD)
    right, _ = match_corner_order(det_l.corners, det_r.corners, BOARD)
    dv = rectify_points(calibration, det_l.corners, "left")[:, 1] - rectify_points(calibration, right, "right")[:, 1]
    assert view.row_rms == pytest.approx(np.sqrt(np.mean(dv ** 2)), rel=1e-9)
    assert view.row_max == pytest.approx(np.abs(dv).max(), rel=1e-9)


def test_at_least_as_good_as_plain_opencv(phantom, calibration):
    """Same phantom images through the textbook pipeline: our errors must not be larger
    (a margin of 10 % of the project's tolerance absorbs noise-level ties).
    Measured: f 0.038 % vs 0.056 %, pp 0.64 vs 1.52 px, baseline 0.003 % vs 0.020 %,
    true row error over the whole image 0.036 vs 0.220 px."""
    rig, pairs = phantom
    plain = plain_opencv(pairs)
    assert plain["n"] == 16
    ours = intrinsic_errors(rig, calibration.K1, calibration.K2, calibration.T)
    theirs = intrinsic_errors(rig, plain["K1"], plain["K2"], plain["T"])
    for mine, other, margin in zip(ours, theirs, (0.0005, 0.2, 0.001)):
        assert mine <= other + margin
    c = calibration
    row_ours = true_row_error(rig, c.K1, c.D1, c.K2, c.D2, c.R1, c.R2, c.P1, c.P2)
    row_plain = true_row_error(rig, *(plain[k] for k in ("K1", "D1", "K2", "D2", "R1", "R2", "P1", "P2")))
    assert row_ours <= row_plain + 0.02


def test_per_view_figures_are_consistent(calibration):
    c = calibration
    assert [v.name for v in c.views] == [f"{k:02d}" for k in range(16)]
    stereo = np.array([v.rms_stereo for v in c.views])
    assert np.all(np.isfinite(stereo)) and np.all(stereo < 0.3)
    # Every view has the same number of corners, so the overall RMS is the
    # quadratic mean of the per-view ones (exact relation).
    assert c.rms_stereo == pytest.approx(np.sqrt(np.mean(stereo ** 2)), rel=1e-6)
    left = np.array([v.rms_left for v in c.views])
    assert c.rms_left == pytest.approx(np.sqrt(np.mean(left ** 2)), rel=1e-6)
    assert c.row_error_max == pytest.approx(max(v.row_max for v in c.views))
    text = c.report()
    assert "16 of 16 pairs" in text and "rejected: none" in text and "row error" in text
    assert all(v.name in text for v in c.views)


def test_k3_is_freed_when_the_lens_needs_it():
    """A wider lens with a strong k3 (phantom rig with f 0.7x, k3 = 0.6): the
    BIC test keeps k3, and the whole-image row error is far below the fixed-k3
    model's (measured 0.07 vs 0.44 px)."""
    base = da_vinci_rig(1, 0)
    K1, K2 = base.K1.copy(), base.K2.copy()
    for K in (K1, K2):
        K[0, 0] *= 0.7
        K[1, 1] *= 0.7
    rig = RawStereoRig(K1, [-0.25, 0.08, 3e-4, -2e-4, 0.6], K2, [-0.24, 0.07, -2e-4, 3e-4, 0.6], base.R, base.T)
    pairs = render_chessboard_pairs(rig, board=BOARD, square_mm=SQUARE_MM, n_poses=12, seed=3,
                                    depth_range_mm=(15, 50))
    views = make_views(pairs)
    auto = calibrate_stereo(views, OPTIONS)
    assert auto.distortion_note.startswith("k3 free")
    assert auto.D1.ravel()[4] == pytest.approx(0.6, abs=0.25)
    fixed = calibrate_stereo(views, CalibrationOptions(board=BOARD, square_mm=SQUARE_MM, k3="fixed"))
    assert fixed.D1.ravel()[4] == 0 and fixed.distortion_note == "k3 fixed at 0"
    row_auto = true_row_error(rig, *(getattr(auto, k) for k in ("K1", "D1", "K2", "D2", "R1", "R2", "P1", "P2")))
    row_fixed = true_row_error(rig, *(getattr(fixed, k) for k in ("K1", "D1", "K2", "D2", "R1", "R2", "P1", "P2")))
    assert row_auto <= 0.15 and row_auto <= row_fixed / 3


# --------------------------------------------------------------------------
# robustness: corner order, outliers, bad input
# --------------------------------------------------------------------------
def test_match_corner_order_undoes_grid_symmetries():
    # Analytic: a slightly rotated, shifted grid; the right copy is permuted.
    for board in ((9, 6), (5, 5)):
        cols, rows = board
        j, i = np.mgrid[0:rows, 0:cols]
        grid = np.stack([i.ravel(), j.ravel()], axis=1) * 30.0 + [100, 80]
        theta = np.radians(10)
        rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        left = grid @ rot.T
        right = left + [-40.0, 0.5]  # disparity
        idx = np.arange(cols * rows).reshape(rows, cols)
        perms = [idx[::-1, ::-1], idx[::-1, :], idx[:, ::-1]] + ([idx.T, idx.T[::-1]] if cols == rows else [])
        for perm in perms:
            matched, changed = match_corner_order(left, right[perm.ravel()], board)
            assert changed and np.array_equal(matched, right)
        matched, changed = match_corner_order(left, right, board)
        assert not changed and np.array_equal(matched, right)
    # A right grid turned by 90 degrees (not a stereo pair) cannot be matched.
    board = (9, 6)
    j, i = np.mgrid[0:6, 0:9]
    left = np.stack([i.ravel(), j.ravel()], axis=1) * 30.0
    right = left @ np.array([[0.0, -1.0], [1.0, 0.0]]).T
    assert match_corner_order(left, right, board)[0] is None


def test_flipped_right_corner_order_is_fixed(monkeypatch, phantom, calibration, fast_detection):
    """A detector that starts the right board from the opposite corner (as SB may on
    symmetric boards) must not change the calibration at all."""
    _, pairs = phantom
    flipped = {hashlib.sha1(np.ascontiguousarray(cv2.cvtColor(p.right_bgr, cv2.COLOR_BGR2GRAY)).tobytes()).hexdigest()
               for p in pairs[::2]}

    def flipping(image, *args, **kwargs):
        det = cached_detection(image, *args, **kwargs)
        if hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest() in flipped:
            return ChessboardDetection(det.corners[::-1].copy(), det.method)
        return det

    monkeypatch.setattr(calib_mod, "detect_chessboard", flipping)
    c = calibrate_stereo(make_views(pairs), OPTIONS)
    for name in ("K1", "D1", "K2", "D2", "R", "T", "P1", "P2"):
        assert np.array_equal(getattr(c, name), getattr(calibration, name)), name


def test_outlier_views_are_rejected_and_reported(phantom, fast_detection):
    rig, pairs = phantom
    views = make_views(pairs)
    # Pairs 4 and 9 get each other's right image: each camera alone is fine,
    # but the stereo model cannot explain them.
    v4, v9 = views[4], views[9]
    views[4] = StereoView(v4.name, v4.left, v9.right, v4.left_source, v9.right_source)
    views[9] = StereoView(v9.name, v9.left, v4.right, v9.left_source, v4.right_source)
    # Pair 12's left image is warped by a wave (1 px, 120 px period): its
    # corners leave the lens model (a per-camera outlier).
    k = 12
    v, u = np.mgrid[0:576, 0:720].astype(np.float32)
    wavy = cv2.remap(pairs[k].left_bgr, u + np.sin(2 * np.pi * v / 120).astype(np.float32), v, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
    views[k] = StereoView(views[k].name, wavy, views[k].right, "left_12.png", "right_12.png")
    c = calibrate_stereo(views, OPTIONS)
    reasons = {r.source: r.reason for r in c.rejected}
    swapped = ("left_04.png + right_09.png", "left_09.png + right_04.png")
    assert set(reasons) == {*swapped, "left_12.png"}, reasons
    assert all("stereo reprojection RMS" in reasons[s] and "outlier" in reasons[s] for s in swapped)
    assert "left reprojection RMS" in reasons["left_12.png"]
    assert set(c.used_views) == {f"{i:02d}" for i in range(16)} - {"04", "09", "12"}
    by_name = {v.name: v for v in c.views}
    assert math.isnan(by_name["12"].rms_left) and math.isfinite(by_name["12"].rms_right)
    assert math.isnan(by_name["04"].rms_stereo) and math.isfinite(by_name["04"].rms_left)
    # With the bad views gone the calibration is still accurate.
    f_err, pp_err, b_err = intrinsic_errors(rig, c.K1, c.K2, c.T)
    assert c.rms_stereo <= 0.1 and f_err <= 0.002 and pp_err <= 1.0 and b_err <= 0.003
    assert "left_04.png + right_09.png: stereo reprojection RMS" in c.report()


def test_too_few_usable_views_lists_the_failures(phantom, fast_detection):
    _, pairs = phantom
    views = make_views(pairs[:8])
    blank = np.full((576, 720, 3), 90, np.uint8)
    for k in (1, 3, 5):
        views[k] = StereoView(views[k].name, views[k].left, blank, views[k].left_source, views[k].right_source)
    with pytest.raises(InputError) as err:
        calibrate_stereo(views, OPTIONS)
    message = str(err.value)
    assert message == ("only 5 usable chessboard views for the right camera, at least 6 needed "
                       "(board 9x6 inner corners); chessboard not found in 3 of 16 images: "
                       "right_01.png, right_03.png, right_05.png")
    # With a lower threshold the same views calibrate, and report the failures.
    c = calibrate_stereo(views, CalibrationOptions(board=BOARD, square_mm=SQUARE_MM, min_views=5))
    assert [str(r) for r in c.rejected] == [f"right_{k:02d}.png: chessboard not found" for k in (1, 3, 5)]
    assert len(c.used_views) == 5 and c.views[1].method == "sb/-"


def test_blank_chessboard_folder_is_one_short_line_naming_the_folder(tmp_path):
    # A folder of 16 blank pairs: the line names the folder, counts the 32 failures and
    # lists only the first three (it used to list all 32, about 1,400 characters, and no folder).
    folder = tmp_path / "calibration"
    for side in ("left", "right"):
        (folder / side).mkdir(parents=True)
        for k in range(1, 17):
            cv2.imwrite(str(folder / side / f"{k:02d}.png"), np.full((120, 160), 90 + k, np.uint8))
    pairs = find_image_pairs(folder)
    with pytest.raises(InputError) as err:
        calibrate_stereo(iter_views(pairs), OPTIONS, source=folder)
    expected = (f"{folder}: only 0 usable chessboard views for the left camera, at least 6 needed "
                "(board 9x6 inner corners); chessboard not found in 32 of 32 images: "
                "left/01.png, right/01.png, left/02.png and 29 more")
    assert str(err.value) == expected and len(expected) < 300
    # Without a source the folder common to the failed files is named.
    views = [StereoView(p.name, cv2.imread(str(p.left), 0), cv2.imread(str(p.right), 0), str(p.left), str(p.right))
             for p in pairs]
    with pytest.raises(InputError) as err:
        calibrate_stereo(views, OPTIONS)
    assert str(err.value) == expected


def test_bad_images_are_input_errors(phantom):
    _, pairs = phantom
    p = pairs[0]
    small = cv2.resize(p.right_bgr, (640, 480))
    with pytest.raises(InputError, match=r"right_00.png: image is 640x480 but left_00.png is 720x576"):
        calibrate_stereo([StereoView("00", p.left_bgr, small, "left_00.png", "right_00.png")], OPTIONS)
    with pytest.raises(InputError, match=r"left_00.png: expected an 8-bit grey or BGR image"):
        calibrate_stereo([StereoView("00", p.left_bgr.astype(np.float32), p.right_bgr, "left_00.png")], OPTIONS)
    with pytest.raises(InputError, match="no chessboard image pairs"):
        calibrate_stereo([], OPTIONS)


@pytest.mark.parametrize("kwargs, match", [
    (dict(board=(2, 6)), "board"),
    (dict(board=(9.5, 6)), "board"),
    (dict(square_mm=0.0), "square"),
    (dict(square_mm=float("nan")), "square"),
    (dict(alpha=1.5), "alpha"),
    (dict(flags=cv2.CALIB_USE_INTRINSIC_GUESS), "flags"),
    (dict(min_views=2), "min_views"),
    (dict(outlier_factor=1.0), "outlier_factor"),
])
def test_options_are_validated(kwargs, match):
    args = dict(board=BOARD, square_mm=SQUARE_MM) | kwargs
    with pytest.raises(InputError, match=match):
        CalibrationOptions(**args)


# --------------------------------------------------------------------------
# calibration file
# --------------------------------------------------------------------------
def test_calibration_file_round_trip(tmp_path, calibration):
    path = tmp_path / "calib.json"
    calibration.write_json(path)
    doc = json.loads(path.read_text(encoding="utf-8"))
    assert len(doc["P1"]["data"]) == 12 and doc["image_size"]["data"] == [720, 576]
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert np.array_equal(fs.getNode("K1").mat(), calibration.K1)
    fs.release()
    back = StereoCalibration.read_json(path)
    for name in ("K1", "D1", "K2", "D2", "R", "T", "E", "F", "R1", "R2", "P1", "P2", "Q"):
        assert np.array_equal(getattr(back, name), getattr(calibration, name)), name
    assert back.image_size == calibration.image_size
    assert back.rms_stereo == calibration.rms_stereo and back.row_error_rms == calibration.row_error_rms
    assert back.views == calibration.views and back.board == BOARD and back.alpha == OPTIONS.alpha
    assert back.report() == calibration.report()
    with pytest.raises(InputError, match="already exists"):
        calibration.write_json(path)
    calibration.write_json(path, force=True)
    assert [p.name for p in tmp_path.iterdir()] == ["calib.json"]  # no temporary left behind


def _tampered(tmp_path, calibration, edit):
    path = tmp_path / "calib.json"
    calibration.write_json(path, force=True)
    doc = json.loads(path.read_text(encoding="utf-8"))
    edit(doc)
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path


@pytest.mark.parametrize("edit, match", [
    (lambda d: d.pop("K2"), "missing matrix K2"),
    (lambda d: d["R1"]["data"].__setitem__(0, 2.0), "R1 is not a rotation"),
    (lambda d: d["T"]["data"].__setitem__(0, d["T"]["data"][0] * 1.1), "inconsistent with T"),
    (lambda d: d["P2"]["data"].__setitem__(1, 3.0), "P2 is not in rectified form"),
    (lambda d: d["D1"].update(cols=3, data=[0.0, 0.0, 0.0]), "D1 must hold"),
    (lambda d: d["image_size"].update(data=[720, -5]), "image_size"),
])
def test_calibration_file_is_validated(tmp_path, calibration, edit, match):
    path = _tampered(tmp_path, calibration, edit)
    with pytest.raises(InputError, match=match) as err:
        StereoCalibration.read_json(path)
    assert str(err.value).startswith(str(path))


@pytest.mark.parametrize("spelling, key, words", [
    (".Nan", "P1", "NaN (.Nan) at P1.data[0]"),
    (".Inf", "K2", "infinity (.Inf) at K2.data[0]"),
    ("-.Inf", "rms_left", "-infinity (-.Inf) at rms_left"),
])
def test_opencv_nonfinite_spelling_is_a_nonfinite_value(tmp_path, calibration, spelling, key, words):
    # OpenCV's FileStorage writes NaN and infinities as .Nan / .Inf / -.Inf, which is not JSON:
    # the file is refused for its value, with the key, not as a parse error.
    path = tmp_path / "calib.json"
    calibration.write_json(path, force=True)
    doc = json.loads(path.read_text(encoding="utf-8"))
    if key == "rms_left":
        doc[key] = 12345.5
    else:
        doc[key]["data"][0] = 12345.5
    text = json.dumps(doc, indent=4).replace("12345.5", spelling)
    assert spelling in text and '"name": "00"' in text  # the .Nan sits among strings and numbers
    path.write_text(text, encoding="utf-8")
    with pytest.raises(InputError) as err:
        StereoCalibration.read_json(path)
    assert str(err.value) == f"{path}: non-finite value {words}; every number here must be finite"


def test_opencv_written_nan_is_reported_by_key(tmp_path, calibration):
    # The same through cv2.FileStorage itself: a calibration whose P2 went NaN.
    path = tmp_path / "calib.json"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_JSON)
    for name in ("K1", "D1", "K2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q"):
        value = np.array(getattr(calibration, name), dtype=np.float64)
        if name == "P2":
            value[1, 1] = np.nan
        fs.write(name, value)
    fs.write("image_size", np.array([[720, 576]], dtype=np.int32))
    fs.release()
    assert ".Nan" in path.read_text(encoding="utf-8")
    with pytest.raises(InputError, match=r"calib\.json: non-finite value NaN \(\.Nan\) at P2\.data\[5\]"):
        StereoCalibration.read_json(path)


def test_unreadable_calibration_file(tmp_path):
    path = tmp_path / "calib.json"
    path.write_text("{not json", encoding="utf-8")
    with pytest.raises(InputError, match="not valid JSON"):
        StereoCalibration.read_json(path)
    with pytest.raises(InputError, match="cannot read"):
        StereoCalibration.read_json(tmp_path / "missing.json")


# --------------------------------------------------------------------------
# rectification of images
# --------------------------------------------------------------------------
def test_rectified_images_are_row_aligned(phantom, calibration):
    """Corners detected in the rectified images (cv2.remap of the raw pair) share rows."""
    _, pairs = phantom
    p = pairs[5]
    left, right = rectify_pair(calibration, p.left_bgr, p.right_bgr)
    assert left.shape == p.left_bgr.shape and left.dtype == np.uint8
    det_l, det_r = detect_chessboard(left, BOARD), detect_chessboard(right, BOARD)
    matched, _ = match_corner_order(det_l.corners, det_r.corners, BOARD)
    dv = det_l.corners[:, 1] - matched[:, 1]
    assert np.sqrt(np.mean(dv ** 2)) <= 0.2  # measured 0.11 px (one of the noisier views)
    # Rectified corners agree with the point mapping of the raw corners.
    raw_l = detect_chessboard(p.left_bgr, BOARD).corners
    moved = rectify_points(calibration, raw_l, "left") - det_l.corners
    assert np.sqrt(np.mean(np.sum(moved ** 2, axis=1))) <= 0.15  # measured 0.04 px


def test_rectify_rejects_a_wrong_image_size(calibration):
    img = np.zeros((480, 640, 3), np.uint8)
    with pytest.raises(InputError, match=r"^cam/right.png: image is 640x480 but the calibration is for 720x576"):
        rectify_pair(calibration, np.zeros((576, 720, 3), np.uint8), img, sources=("cam/left.png", "cam/right.png"))


# --------------------------------------------------------------------------
# pairs on disk and the command line
# --------------------------------------------------------------------------
def _touch(folder, *names):
    for name in names:
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"")


def test_find_image_pairs_both_layouts(tmp_path):
    # Analytic: names only.
    a = tmp_path / "a"
    _touch(a, "left_2.png", "right_2.png", "left_10.png", "right_10.png", "notes.txt", "calib.json")
    pairs = find_image_pairs(a)
    assert [(p.name, p.left.name, p.right.name) for p in pairs] == [
        ("2.png", "left_2.png", "right_2.png"), ("10.png", "left_10.png", "right_10.png")]
    b = tmp_path / "b"
    _touch(b, "left/x1.png", "right/x1.png", "left/x2.jpg", "right/x2.jpg")
    pairs = find_image_pairs(b)
    assert [(p.name, str(p.relative_left), str(p.relative_right)) for p in pairs] == [
        ("x1.png", "left/x1.png", "right/x1.png"), ("x2.jpg", "left/x2.jpg", "right/x2.jpg")]


@pytest.mark.parametrize("files, match", [
    (["left_1.png", "right_1.png", "left_2.png"], r"left_2.png: no matching right\* image \(expected right_2.png\)"),
    (["left/a.png", "right/a.png", "right/b.png"], r"right/b.png: no image of the same name in left/"),
    (["left/a.png", "right/a.png", "left_a.png", "right_a.png"], "ambiguous"),
    (["image_1.png", "notes.txt"], "no stereo pairs found"),
])
def test_find_image_pairs_errors(tmp_path, files, match):
    _touch(tmp_path, *files)
    with pytest.raises(InputError, match=match):
        find_image_pairs(tmp_path)


def test_find_image_pairs_missing_folder(tmp_path):
    with pytest.raises(InputError, match="no such folder"):
        find_image_pairs(tmp_path / "nope")


def _write_pairs(folder, pairs, layout):
    for k, p in enumerate(pairs):
        if layout == "prefix":
            names = (f"left_{k:02d}.png", f"right_{k:02d}.png")
        else:
            names = (f"left/{k:02d}.png", f"right/{k:02d}.png")
        for name, image in zip(names, (p.left_bgr, p.right_bgr)):
            (folder / name).parent.mkdir(parents=True, exist_ok=True)
            assert cv2.imwrite(str(folder / name), image)


def test_cli_calibrate_and_rectify_end_to_end(tmp_path, phantom, capsys):
    rig, pairs = phantom
    subset = pairs[:8]
    a, b = tmp_path / "prefix", tmp_path / "folders"
    _write_pairs(a, subset, "prefix")
    _write_pairs(b, subset, "folders")
    args = ["--board", "9x6", "--square", str(SQUARE_MM), "--min-views", "6"]
    assert cli_main(["calibrate", str(a), *args, "--out", str(tmp_path / "a.json")]) == 0
    out = capsys.readouterr().out
    assert "8 of 8 pairs" in out and "row error after rectification" in out and "rejected: none" in out
    assert cli_main(["calibrate", str(b), *args, "--out", str(tmp_path / "b.json")]) == 0
    capsys.readouterr()
    # Same images in either layout: byte-identical calibration files (deterministic).
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    c = StereoCalibration.read_json(tmp_path / "a.json")
    f_err, pp_err, b_err = intrinsic_errors(rig, c.K1, c.K2, c.T)
    assert c.rms_stereo <= 0.3 and f_err <= 0.005 and pp_err <= 2.0 and b_err <= 0.01
    # An existing output is refused without --force.
    assert cli_main(["calibrate", str(a), *args, "--out", str(tmp_path / "a.json")]) == 2
    assert "already exists" in capsys.readouterr().err

    # rectify: same names and layout, images rectified with the file's model.
    for folder, rel in ((a, ["left_03.png", "right_03.png"]), (b, ["left/03.png", "right/03.png"])):
        out_dir = tmp_path / f"rect-{folder.name}"
        assert cli_main(["rectify", str(tmp_path / "a.json"), str(folder), "--out", str(out_dir)]) == 0
        names = sorted(str(p.relative_to(out_dir)) for p in out_dir.rglob("*") if p.is_file())
        expected = sorted(str(p.relative_to(folder)) for p in folder.rglob("*.png")) + ["rectified_calibration.json"]
        assert names == sorted(expected)
        got = [cv2.imread(str(out_dir / r)) for r in rel]
        want = rectify_pair(c, subset[3].left_bgr, subset[3].right_bgr)
        assert all(np.array_equal(g, w) for g, w in zip(got, want))
    capsys.readouterr()
    assert cli_main(["rectify", str(tmp_path / "a.json"), str(a), "--out", str(tmp_path / "rect-prefix")]) == 2
    assert "already exists" in capsys.readouterr().err
    # Inputs are never replaced, even with --force.
    before = sorted(p.read_bytes() for p in a.iterdir())
    assert cli_main(["rectify", str(tmp_path / "a.json"), str(a), "--out", str(a), "--force"]) == 2
    assert "would replace the input folder" in capsys.readouterr().err
    assert cli_main(["calibrate", str(a), *args, "--out", str(a / "left_00.png"), "--force"]) == 2
    assert f"output would go inside the input folder {a}" in capsys.readouterr().err
    assert sorted(p.read_bytes() for p in a.iterdir()) == before


def test_cli_rectify_rejects_a_wrong_size_and_writes_nothing(tmp_path, calibration, phantom, capsys):
    _, pairs = phantom
    folder = tmp_path / "raw"
    _write_pairs(folder, pairs[:2], "prefix")
    cv2.imwrite(str(folder / "right_01.png"), cv2.resize(pairs[1].right_bgr, (640, 480)))
    calibration.write_json(tmp_path / "calib.json")
    out = tmp_path / "rect"
    assert cli_main(["rectify", str(tmp_path / "calib.json"), str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "right_01.png: image is 640x480 but the calibration is for 720x576" in err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["calib.json", "raw"]


def test_cli_calibrate_bad_input(tmp_path, phantom, capsys, fast_detection):
    _, pairs = phantom
    folder = tmp_path / "raw"
    _write_pairs(folder, pairs[:6], "prefix")
    (folder / "right_02.png").write_bytes(b"not a png")
    args = ["calibrate", str(folder), "--board", "9x6", "--square", "2.5", "--out", str(tmp_path / "c.json")]
    assert cli_main(args) == 2
    assert "right_02.png: cannot read image" in capsys.readouterr().err
    cv2.imwrite(str(folder / "right_02.png"), np.full((576, 720, 3), 90, np.uint8))
    assert cli_main(args) == 2
    err = capsys.readouterr().err
    assert "only 5 usable chessboard views for the right camera, at least 6 needed" in err
    assert "chessboard not found in 1 of 12 images: right_02.png" in err and err.count("\n") == 1
    assert not (tmp_path / "c.json").exists()
    with pytest.raises(SystemExit):
        cli_main(["calibrate", str(folder), "--board", "9by6", "--square", "2.5", "--out", "x.json"])


def test_calibration_file_cut_by_the_file_size_limit_is_an_error_and_leaves_nothing(tmp_path, calibration):
    """OpenCV's FileStorage ignores a failed write(); the file is written through Python, which does not."""
    from test_outputs import run_with_file_size_limit

    source = tmp_path / "good.json"
    calibration.write_json(source)
    out = tmp_path / "out" / "calib.json"
    out.parent.mkdir()
    code = ("from servct_reg.calibration import StereoCalibration\n"
            f"StereoCalibration.read_json({str(source)!r}).write_json(OUT)")
    done = run_with_file_size_limit(code, out, 4096)
    assert source.stat().st_size > 4096  # so the limit cuts it
    assert done.returncode == 2, done.stderr
    lines = [ln for ln in done.stderr.splitlines() if ln.startswith("servct-reg:")]
    assert lines == [f"servct-reg: error: {out}: cannot write: File too large"], done.stderr
    assert list(out.parent.iterdir()) == []


@pytest.mark.parametrize("source", ["boards", None])
def test_swapped_rig_is_refused_naming_the_folder(phantom, fast_detection, source):
    """Left and right exchanged put the right camera on the left: refused, naming where the views are."""
    _, pairs = phantom
    views = [StereoView(f"{k:02d}", p.right_bgr, p.left_bgr, f"boards/left_{k:02d}.png", f"boards/right_{k:02d}.png")
             for k, p in enumerate(pairs)]
    with pytest.raises(InputError) as err:
        calibrate_stereo(views, OPTIONS, source=source)
    assert str(err.value).startswith("boards: the right camera is left of the left camera"), str(err.value)

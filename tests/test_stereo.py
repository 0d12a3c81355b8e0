"""RectifiedStereo against OpenCV (ground truth: cv2.stereoRectify and
cv2.reprojectImageTo3D, and the analytic projection of 3D points)."""

import json

import cv2
import numpy as np
import pytest

from servct_reg.errors import InputError
from servct_reg.stereo import RectifiedStereo, q_from_projections

K = np.array([[1040.0, 0, 355.3], [0, 1043.0, 290.1], [0, 0, 1]])
D = np.array([-0.2, 0.05, 0.001, -0.0005, 0.0])
R = cv2.Rodrigues(np.array([0.01, -0.02, 0.004]))[0]
T = np.array([[-5.48], [0.12], [0.07]])


@pytest.fixture(params=[cv2.CALIB_ZERO_DISPARITY, 0], ids=["zero-disparity", "free-cx"])
def rectified(request):
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K, D, K, D, (720, 576), R, T, flags=request.param, alpha=0)
    return RectifiedStereo.from_matrices(P1, P2, (720, 576), Q=Q), P1, P2, Q


def test_quantities_match_opencv(rectified):
    st, P1, P2, Q = rectified
    assert st.f == P1[0, 0]
    assert st.baseline == pytest.approx(np.linalg.norm(T), rel=1e-9)
    assert st.doffs == pytest.approx(P1[0, 2] - P2[0, 2])
    assert np.allclose(q_from_projections(P1, P2), Q, rtol=1e-12, atol=1e-12)
    assert np.array_equal(st.right_centre, [st.baseline, 0, 0])


def test_disparity_is_projection_difference(rectified):
    st, P1, P2, _ = rectified
    rng = np.random.default_rng(1)
    pts = np.c_[rng.uniform(-30, 30, (50, 2)), rng.uniform(40, 150, 50), np.ones(50)]
    u1 = (pts @ P1.T)[:, :2] / (pts @ P1.T)[:, 2:]
    u2 = (pts @ P2.T)[:, :2] / (pts @ P2.T)[:, 2:]
    assert np.allclose(u1[:, 1], u2[:, 1])  # rectified: same row
    assert np.allclose(st.depth_to_disparity(pts[:, 2]), u1[:, 0] - u2[:, 0], atol=1e-9)
    assert np.allclose(st.disparity_to_depth(u1[:, 0] - u2[:, 0]), pts[:, 2], rtol=1e-12)


def test_points_through_q_match_reproject_image_to_3d(rectified):
    st, _, _, Q = rectified
    rng = np.random.default_rng(2)
    disp = rng.uniform(30, 150, (576, 720)).astype(np.float32)
    ours = st.disparity_to_points(disp)
    theirs = cv2.reprojectImageTo3D(disp, Q)
    assert np.allclose(ours, theirs, rtol=1e-5)
    # and the points project back to their pixel
    v, u = 100, 250
    p = ours[v, u]
    assert np.allclose(st.P1[:, :3] @ p / p[2], [u, v, 1], atol=1e-9)


def test_disparity_at_or_below_offset_has_no_depth(rectified):
    st, *_ = rectified
    assert np.isnan(st.disparity_to_depth(st.doffs))
    pts = st.disparity_to_points(np.full((2, 2), st.doffs - 1.0))
    assert np.all(np.isnan(pts))


def test_json_round_trip_is_opencv_filestorage(tmp_path, rectified):
    st, *_ = rectified
    path = tmp_path / "001.json"
    st.write_json(path)
    doc = json.loads(path.read_text(encoding="utf-8"))
    assert len(doc["P1"]["data"]) == 12 and len(doc["P2"]["data"]) == 12 and len(doc["Q"]["data"]) == 16
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    for name in ("P1", "P2", "Q"):
        assert np.array_equal(fs.getNode(name).mat(), getattr(st, name))
    fs.release()
    back = RectifiedStereo.read_json(path, (720, 576))
    for name in ("P1", "P2", "Q"):
        assert np.array_equal(getattr(back, name), getattr(st, name))
    assert list(tmp_path.iterdir()) == [path]  # no temporary left behind


def _good():
    P1 = np.array([[1000.0, 0, 360, 0], [0, 1000, 288, 0], [0, 0, 1, 0]])
    P2 = P1.copy()
    P2[0, 3] = -5500.0
    return P1, P2


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda P1, P2, Q: (P1[:, :3], P2, Q), "P1 must be 3x4"),
        (lambda P1, P2, Q: (P1, P2 * np.where(np.arange(12).reshape(3, 4) == 3, -1, 1), Q),
         "baseline must be positive"),
        (lambda P1, P2, Q: (P1, np.where(np.arange(12).reshape(3, 4) == 0, np.nan, P2), Q), "P2 has non-finite"),
        (lambda P1, P2, Q: (P1 + np.where(np.arange(12).reshape(3, 4) == 5, 3.0, 0.0), P2, Q), "one focal length"),
        (lambda P1, P2, Q: (P1, P2, Q + np.where(np.arange(16).reshape(4, 4) == 15, 0.1, 0.0)), "Q is inconsistent"),
        (lambda P1, P2, Q: (P1, P2 + np.where(np.arange(12).reshape(3, 4) == 6, 2.0, 0.0), Q), "different cy"),
    ],
)
def test_bad_matrices_are_refused(mutate, message):
    P1, P2 = _good()
    args = mutate(P1, P2, q_from_projections(P1, P2))
    with pytest.raises(InputError, match=message):
        RectifiedStereo.from_matrices(args[0], args[1], (720, 576), Q=args[2], source="calib.json")


def test_q_is_accepted_up_to_scale():
    # Q is homogeneous: a scaled Q is the same rig (same points), a zero or distorted one is not.
    P1, P2 = _good()
    Q = q_from_projections(P1, P2)
    plain = RectifiedStereo.from_matrices(P1, P2, (720, 576))
    scaled = RectifiedStereo.from_matrices(P1, P2, (720, 576), Q=-3.0 * Q)
    assert np.array_equal(scaled.Q, -3.0 * Q)
    disparity = np.array([[55.0, 110.0], [220.0, 300.0]])
    np.testing.assert_allclose(scaled.disparity_to_points(disparity), plain.disparity_to_points(disparity),
                               rtol=1e-12)
    assert plain.disparity_to_points(disparity)[0, 0, 2] == pytest.approx(1000.0 * 5.5 / 55.0)
    with pytest.raises(InputError, match="Q is inconsistent"):
        RectifiedStereo.from_matrices(P1, P2, (720, 576), Q=0.0 * Q)
    with pytest.raises(InputError, match="Q is inconsistent"):
        RectifiedStereo.from_matrices(P1, P2, (720, 576), Q=Q * np.r_[1.0, 1.0, 1.0, 2.0][:, None])


def test_bad_json_names_the_file(tmp_path):
    P1, P2 = _good()
    st = RectifiedStereo.from_matrices(P1, P2, (720, 576))
    path = tmp_path / "003.json"
    st.write_json(path)
    doc = json.loads(path.read_text(encoding="utf-8"))
    doc["P1"].update(rows=3, cols=3, data=doc["P1"]["data"][:9])
    path.write_text(json.dumps(doc), encoding="utf-8")
    with pytest.raises(InputError, match=r"003\.json: P1 must be 3x4"):
        RectifiedStereo.read_json(path, (720, 576))
    path.write_text("{ not json", encoding="utf-8")
    with pytest.raises(InputError, match=r"003\.json: not valid JSON"):
        RectifiedStereo.read_json(path, (720, 576))


@pytest.mark.parametrize("spelling, words", [(".Nan", "NaN (.Nan)"), ("-.Inf", "-infinity (-.Inf)")])
def test_opencv_nonfinite_spelling_is_reported_as_a_value(tmp_path, spelling, words):
    P1, P2 = _good()
    path = tmp_path / "004.json"
    RectifiedStereo.from_matrices(P1, P2, (720, 576)).write_json(path)
    text = path.read_text(encoding="utf-8")
    fs_value = "-5500.0"
    assert fs_value in text  # P2[0, 3], as cv2.FileStorage writes it
    path.write_text(text.replace(fs_value, spelling, 1), encoding="utf-8")
    with pytest.raises(InputError) as err:
        RectifiedStereo.read_json(path, (720, 576))
    assert str(err.value) == f"{path}: non-finite value {words} at P2.data[3]; every number here must be finite"


def test_image_size_check():
    P1, P2 = _good()
    st = RectifiedStereo.from_matrices(P1, P2, (720, 576))
    st.check_image_size((576, 720, 3), "ok.png")
    with pytest.raises(InputError, match=r"left\.png: image is 640x480 but the calibration is for 720x576"):
        st.check_image_size((480, 640, 3), "left.png")

"""The calibration-check phantom (paper 2.5): files, truth consistency, determinism.

The truth is checked by oracles that share no code with the generator: OpenCV's
projection and chessboard detector on the photos and the endoscope images, SimpleITK's
index transform and intensity samples on the CT, a permutation search on the layout.
"""

import itertools
import json

import cv2
import numpy as np
import pytest
import SimpleITK as sitk
from scipy.ndimage import map_coordinates

from calibration_check.phantom import (CheckPhantomOptions, default_object, generate_check_phantom,
                                       render_photos)
from servct_reg.calibration import StereoCalibration
from servct_reg.errors import InputError
from servct_reg.markups import read_marks
from servct_reg.phantom.generate import phantom_rig, pinhole_offset


def _apply(T, p):
    p = np.asarray(p, float).reshape(-1, 3)
    return p @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]


def _project(K, cam_from_x, points, dist=None):
    rvec, _ = cv2.Rodrigues(np.asarray(cam_from_x)[:3, :3])
    uv, _ = cv2.projectPoints(np.asarray(points, float), rvec, np.asarray(cam_from_x)[:3, 3], K,
                              None if dist is None else np.asarray(dist, float))
    return uv.reshape(-1, 2)


def _corners(gray, board):
    ok, c = cv2.findChessboardCorners(gray, board)
    if not ok:
        return None
    return cv2.cornerSubPix(gray, c, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-3))


def _match(found, expected):
    """Mean pixel distance under the better of the two orders a chessboard detection may have."""
    found = found.reshape(-1, 2)
    return min(np.linalg.norm(found - expected, axis=1).mean(), np.linalg.norm(found[::-1] - expected, axis=1).mean())


# -- the object ----------------------------------------------------------------------
def test_default_object_beads_distinct_and_layout_unambiguous():
    obj = default_object()
    assert len(obj.beads) == 6 and obj.board == (9, 6)
    heights = np.sort(-obj.bead_centres()[:, 2])
    assert heights.min() > 3 and np.diff(heights).min() >= 2.0  # six different heights above the face
    hues = [cv2.cvtColor(np.uint8([[b.rgb[::-1]]]), cv2.COLOR_BGR2HSV)[0, 0, 0] * 2.0 for b in obj.beads]
    gaps = [min(abs(a - b), 360 - abs(a - b)) for a, b in itertools.combinations(hues, 2)]
    assert min(gaps) >= 25  # distinct colours
    assert all(3.0 <= b.diameter_mm <= 5.0 for b in obj.beads)
    # No relabelling of the beads fits the layout onto itself (rotation or reflection): the
    # correspondence a landmark registration searches for is unique with a wide margin.
    p = obj.bead_centres()
    q = p - p.mean(axis=0)
    worst = np.inf
    for perm in itertools.permutations(range(6)):
        if perm == tuple(range(6)):
            continue
        r = q[list(perm)]
        u, _, vt = np.linalg.svd(r.T @ q)
        for flip in (1.0, -1.0):  # proper rotation and reflection
            d = np.diag([1.0, 1.0, flip * np.sign(np.linalg.det(u @ vt))])
            rot = u @ d @ vt
            worst = min(worst, np.sqrt(np.mean(np.sum((q @ rot.T - r) ** 2, axis=1))))
    assert worst > 3.0
    # The board fills most of a 40 degree endoscope view at 50-80 mm but fits it at 60 mm.
    width = (obj.board[0] + 1) * obj.square_mm
    assert 30.0 <= width <= 2 * 60.0 * np.tan(np.radians(20.0))


def test_render_photos_interface_and_projection():
    obj = default_object()
    photos = render_photos(obj, 2, (640, 480), seed=4)
    assert [p[0] for p in photos] == ["IMG_0001.jpg", "IMG_0002.jpg"]
    for name, bgr, K, cam_from_board in photos:
        assert bgr.shape == (480, 640, 3) and bgr.dtype == np.uint8
        uv = _project(K, cam_from_board, obj.corner_points())
        found = _corners(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), obj.board)
        assert found is not None, name
        assert _match(found, uv) < 0.3, name  # pixel centres at integers, as OpenCV
    again = render_photos(obj, 2, (640, 480), seed=4)
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(photos, again))


def test_bad_options_refused(tmp_path):
    for kwargs in ({"experiment": 3}, {"preset": "huge"}, {"seed": -1}, {"n_photos": 1}, {"calibration": "guess"}):
        with pytest.raises(InputError):
            CheckPhantomOptions(**kwargs)
    (tmp_path / "exists").mkdir()
    with pytest.raises(InputError):
        generate_check_phantom(tmp_path / "exists", CheckPhantomOptions(preset="small"))
    with pytest.raises(InputError):
        render_photos(default_object(), 0, (800, 600), 0)


# -- the phantom's files and truth ------------------------------------------------------
def test_layout_and_check_file(check_phantom):
    d = check_phantom.check_dir
    for rel in ("ct.nii.gz", "calib.json", "marks.mrk.json", "check.toml", "endoscope/left.png",
                "endoscope/right.png"):
        assert (d / rel).is_file(), rel
    assert (check_phantom.root / "truth" / "truth.json").is_file()
    spec = check_phantom.spec
    assert [p.name for p in spec.photo_files] == [f"IMG_{k:04d}.jpg" for k in range(1, 11)]
    assert spec.object.board == (9, 6) and spec.object.square_mm == 3.5
    assert spec.object.bead_names == default_object().bead_names
    assert spec.calibration.file == d / "calib.json" and spec.scope_angle_deg == 30.0
    assert cv2.imread(str(spec.photo_files[0])).shape == (600, 800, 3)
    assert not list(check_phantom.root.parent.glob(".*.tmp"))  # written atomically, no debris


def test_same_rig_endoscope_and_offset_as_servct_phantom(check_phantom):
    truth = check_phantom.truth
    rig = phantom_rig(1, 0)
    assert truth.pinhole_offset_mm == pinhole_offset(1, 0)
    assert 2.0 <= truth.pinhole_offset_mm <= 4.5
    np.testing.assert_allclose(truth.doc["rig"]["K1"], rig.K1)
    np.testing.assert_allclose(truth.doc["rig"]["T"], np.ravel(rig.T))
    cal = StereoCalibration.read_json(check_phantom.check_dir / "calib.json")
    np.testing.assert_allclose(cal.K1, rig.K1, atol=1e-9)  # the small preset writes the true rig
    np.testing.assert_allclose(cal.D2.ravel()[:5], np.ravel(rig.D2)[:5], atol=1e-12)
    assert abs(cal.baseline - rig.baseline) < 1e-9
    e = truth.endoscope
    assert e.angle_deg == 30.0 and e.diameter_mm == 12.0
    # pinholes = pupils - offset * shaft direction; the tip face passes through the pupils
    np.testing.assert_allclose(e.pupils - e.pinholes, np.outer([1, 1], e.pinhole_offset_mm * e.shaft_direction),
                               atol=1e-9)
    np.testing.assert_allclose(e.pupils.mean(axis=0), e.tip_face_centre, atol=1e-9)
    assert abs(np.degrees(np.arccos(e.shaft_direction @ e.face_normal)) - 30.0) < 1e-6
    # the rectified left camera = the calibration's R1 turn of the raw left camera
    np.testing.assert_allclose(e.cam_from_ct[:3, :3], cal.R1 @ e.left_raw_from_ct[:3, :3], atol=1e-9)
    centre = -e.left_raw_from_ct[:3, :3].T @ e.left_raw_from_ct[:3, 3]
    np.testing.assert_allclose(centre, e.pinholes[0], atol=1e-9)


def test_marks_are_the_pupils_and_the_board(check_phantom):
    truth = check_phantom.truth
    marks = read_marks(check_phantom.check_dir / "marks.mrk.json")
    np.testing.assert_allclose(marks.left_camera, truth.endoscope.pupils[0], atol=1e-3)
    np.testing.assert_allclose(marks.right_camera, truth.endoscope.pupils[1], atol=1e-3)
    # the target lies on the printed face
    assert abs((marks.target - truth.board_point_ct) @ truth.board_normal_ct) < 1e-3


def test_photos_show_the_truth(check_phantom):
    """Beads' coloured blobs and the chessboard corners where the truth poses project them."""
    truth = check_phantom.truth
    obj = truth.object
    names = obj.bead_names
    hue = {b.name: cv2.cvtColor(np.uint8([[b.rgb[::-1]]]), cv2.COLOR_BGR2HSV)[0, 0, 0].astype(int) for b in obj.beads}
    centre_errors, detected, corner_errors = [], 0, []
    for photo in truth.photos:
        bgr = cv2.imread(str(check_phantom.check_dir / "photos" / photo.file))
        assert bgr.shape[:2] == (photo.size[1], photo.size[0])
        hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV).astype(int)
        uv = _project(photo.K, photo.cam_from_board, obj.bead_centres())
        depth = _apply(photo.cam_from_board, obj.bead_centres())[:, 2]
        for name, (u, v), z, b in zip(names, uv, depth, obj.beads):
            r = photo.K[0, 0] * 0.5 * b.diameter_mm / z
            win = int(np.ceil(2.5 * r))
            y0, x0 = int(round(v)) - win, int(round(u)) - win
            patch = hsv[y0:y0 + 2 * win + 1, x0:x0 + 2 * win + 1]
            dh = np.abs(patch[..., 0] - hue[name])
            mask = (np.minimum(dh, 180 - dh) <= 8) & (patch[..., 1] > 90) & (patch[..., 2] > 40)
            assert mask.sum() > 0.4 * np.pi * r * r, (photo.file, name)  # the bead is there, in its colour
            ys, xs = np.nonzero(mask)
            centre_errors.append(np.hypot(xs.mean() + x0 - u, ys.mean() + y0 - v) / r)
        found = _corners(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), obj.board)
        if found is not None:
            detected += 1
            corner_errors.append(_match(found, _project(photo.K, photo.cam_from_board, obj.corner_points())))
    # A blob's centroid sits within a fraction of the bead's radius of the projected centre
    # (shading and highlights shift it a little; a wrong pose or a half-pixel slip would not).
    assert np.median(centre_errors) < 0.12 and max(centre_errors) < 0.4
    assert detected >= 8
    assert max(corner_errors) < 0.3


def test_endoscope_pair_shows_the_board_where_the_truth_puts_it(check_phantom):
    truth = check_phantom.truth
    rig = truth.doc["rig"]
    corners_ct = truth.corners_ct
    e = truth.endoscope
    for side, K, D, cam_from_ct in (("left", rig["K1"], rig["D1"], e.left_raw_from_ct),
                                    ("right", rig["K2"], rig["D2"], e.right_raw_from_ct)):
        gray = cv2.imread(str(check_phantom.check_dir / "endoscope" / f"{side}.png"), cv2.IMREAD_GRAYSCALE)
        assert gray.shape == (576, 720)
        found = _corners(gray, truth.object.board)
        assert found is not None, side
        assert _match(found, _project(np.asarray(K), cam_from_ct, corners_ct, D)) < 0.25, side
    # Rectified with calib.json, the left image's corners are where P1 and cam_from_ct put them.
    cal = json.loads((check_phantom.check_dir / "calib.json").read_text())
    m = {k: np.array(cal[k]["data"], float).reshape(cal[k]["rows"], cal[k]["cols"]) for k in ("K1", "D1", "R1", "P1")}
    maps = cv2.initUndistortRectifyMap(m["K1"], m["D1"], m["R1"], m["P1"], (720, 576), cv2.CV_32FC1)
    left = cv2.imread(str(check_phantom.check_dir / "endoscope" / "left.png"), cv2.IMREAD_GRAYSCALE)
    rect = cv2.remap(left, maps[0], maps[1], cv2.INTER_LINEAR)
    found = _corners(rect, truth.object.board)
    assert found is not None
    x = _apply(e.cam_from_ct, corners_ct)
    uv = (x @ m["P1"][:, :3].T)[:, :2] / x[:, 2:3]
    assert _match(found, uv) < 0.3
    depth = x[:, 2]
    assert 50.0 <= depth.min() and depth.max() <= 85.0


def _ct(check_phantom):
    image = sitk.ReadImage(str(check_phantom.check_dir / "ct.nii.gz"))
    array = sitk.GetArrayFromImage(image).astype(np.float64)  # (k, j, i)

    def sample(points):
        idx = np.array([image.TransformPhysicalPointToContinuousIndex(tuple(map(float, p))) for p in points])
        return map_coordinates(array, idx[:, ::-1].T, order=1)

    return image, array, sample


def test_ct_beads_peak_at_the_truth_centres(check_phantom):
    truth = check_phantom.truth
    image, array, sample = _ct(check_phantom)
    assert image.GetPixelID() == sitk.sitkInt16
    assert not np.allclose(np.reshape(image.GetDirection(), (3, 3)), np.eye(3))  # oblique
    for name, centre in truth.beads_ct.items():
        # HU-weighted centroid of the ceramic (above 1000 HU) within 3.5 mm of the true centre
        idx = np.array(image.TransformPhysicalPointToIndex(tuple(map(float, centre))))
        k0, j0, i0 = idx[::-1]
        sub = array[k0 - 5:k0 + 6, j0 - 5:j0 + 6, i0 - 5:i0 + 6]
        kk, jj, ii = np.meshgrid(*(np.arange(c - 5, c + 6) for c in (k0, j0, i0)), indexing="ij")
        pts = np.array([image.TransformContinuousIndexToPhysicalPoint((float(i), float(j), float(k)))
                        for i, j, k in zip(ii.ravel(), jj.ravel(), kk.ravel())])
        w = np.clip(sub.ravel() - 1000.0, 0, None) * (np.linalg.norm(pts - centre, axis=1) < 3.5)
        found = (w[:, None] * pts).sum(axis=0) / w.sum()
        assert np.linalg.norm(found - centre) < 0.15, name
        assert sample([centre])[0] > 2000, name  # ceramic, bright
        # 4 mm out from the centre (2 mm outside the bead, away from its post): air
        assert sample([centre + 4.0 * truth.board_normal_ct])[0] < -600, name


def test_ct_board_plane_and_plastic(check_phantom):
    truth = check_phantom.truth
    _, _, sample = _ct(check_phantom)
    n = truth.board_normal_ct
    s = truth.object.square_mm
    # Along the normal through points of the print: the air-plastic half level (-420 HU) sits on the face.
    offsets = np.linspace(-3.0, 3.0, 121)
    errors = []
    for xy in ([0, 0], [4 * s, 2 * s], [8 * s, 5 * s], [-s, 5 * s], [8 * s, -s]):
        p0 = _apply(truth.ct_from_board, [xy[0], xy[1], 0.0])[0]
        profile = sample(p0 + offsets[:, None] * n)  # +: out of the face, into air
        inside = profile[offsets < -1.5].mean()
        assert 100 < inside < 250  # plastic, not metal or ceramic; the print is invisible
        level = 0.5 * (inside + profile[offsets > 1.5].mean())
        k = np.flatnonzero((profile[:-1] >= level) & (profile[1:] < level))[0]
        errors.append(offsets[k] + (profile[k] - level) / (profile[k] - profile[k + 1]) * (offsets[1] - offsets[0]))
    assert np.max(np.abs(errors)) < 0.2
    # The endoscope: metal inside the shaft behind the tip face, air in front of it.
    e = truth.endoscope
    assert sample([e.tip_face_centre - 3.0 * e.shaft_direction])[0] >= 3000
    assert sample([e.tip_face_centre + 4.0 * e.face_normal])[0] < -300


def test_same_seed_same_bytes(check_phantom, tmp_path):
    again = generate_check_phantom(tmp_path / "again", CheckPhantomOptions(experiment=1, seed=0, preset="small"))
    files = sorted(p.relative_to(check_phantom.root) for p in check_phantom.root.rglob("*") if p.is_file())
    assert len(files) == 17
    for rel in files:
        assert (again.root / rel).read_bytes() == (check_phantom.root / rel).read_bytes(), rel
    assert sorted(p.relative_to(again.root) for p in again.root.rglob("*") if p.is_file()) == files


def test_figures(check_phantom, tmp_path):
    from calibration_check.phantom.figures import phantom_figures

    paths = phantom_figures(check_phantom.root, tmp_path)
    assert [p.name for p in paths] == ["check_phantom_photos.png", "check_phantom_endoscope.png",
                                       "check_phantom_ct.png"]
    photos = cv2.imread(str(paths[0]))
    assert photos.shape == (2 * 240, 3 * 320, 3)  # six of the ten 800x600 photos, 320 wide
    assert cv2.imread(str(paths[1])).shape == (346, 2 * 432, 3)  # the raw pair at 0.6

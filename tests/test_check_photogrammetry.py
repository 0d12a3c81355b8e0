"""Photogrammetry of the calibration object (paper 2.5): the COLMAP model of the photos,
beads and chessboard corners found in them, triangulated and put in board millimetres.

The unit tests use exact synthetic cameras and drawn images; the rest use one real
pycolmap run on the small-preset photos (shared fixture ``check_sfm``), no mocks.
"""

import functools
import shutil
from dataclasses import replace

import cv2
import numpy as np
import pycolmap
import pytest

from calibration_check import photo_points as pp
from calibration_check.object import Bead
from calibration_check.phantom import default_object
from calibration_check.phantom.photos import look_at, phone_intrinsics
from calibration_check.photo_points import (detect_beads, detect_corners, find_bead_blobs,
                                            measure_object, sphere_image_offset, triangulate)
from calibration_check.photogrammetry import SfMOptions, map_photos, reconstruct, registered_views
from servct_reg.errors import InputError

SIZE = (800, 600)


def _colmap_camera(K, size=SIZE):
    # The OpenCV intrinsics as a COLMAP camera: its principal point is 0.5 further on.
    return pycolmap.Camera(model="PINHOLE", width=size[0], height=size[1],
                           params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])


def _ring(n=8, dist=150.0):
    return [look_at([dist * np.cos(a) * 0.7, dist * np.sin(a) * 0.7, -dist * 0.7], [0, 0, 0], 10.0 * k)
            for k, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False))]


def _project_cv(K, pose, X):
    uv, _ = cv2.projectPoints(np.asarray(X, np.float64).reshape(-1, 3), cv2.Rodrigues(pose[:3, :3])[0],
                              pose[:3, 3], K, None)
    return uv.reshape(-1, 2)


# --------------------------------------------------------------------------- triangulation

def test_colmap_pixel_centre_is_half_a_pixel_on():
    # The convention itself: COLMAP's projection of a point is OpenCV's plus 0.5.
    K = phone_intrinsics(SIZE)
    pose = _ring()[0]
    X = np.array([3.0, -4.0, 2.0])
    cam = _colmap_camera(K)
    colmap_uv = cam.img_from_cam((pose[:3, :3] @ X + pose[:3, 3]).reshape(1, 3)).reshape(2)
    assert np.allclose(colmap_uv - 0.5, _project_cv(K, pose, X)[0], atol=1e-9)


def test_triangulate_through_colmap_cameras_needs_the_half_pixel(monkeypatch):
    K = phone_intrinsics(SIZE)
    poses = _ring()
    views = [(_colmap_camera(K), pose[:3]) for pose in poses]
    rng = np.random.default_rng(1)
    points = rng.uniform(-30, 30, (5, 3)) * [1, 1, 0.3]
    obs = [np.array([_project_cv(K, pose, X)[0] for pose in poses]) for X in points]

    def worst_error():
        return max(np.linalg.norm(triangulate(o, views).xyz - X) for o, X in zip(obs, points))

    assert worst_error() < 1e-6
    t = triangulate(obs[0], views)
    assert t.n_views == len(poses) and t.rms_px < 1e-6
    # Dropping the half pixel puts every observation 0.7 px off: the bound breaks.
    monkeypatch.setattr(pp, "COLMAP_PIXEL_OFFSET", 0.0)
    assert worst_error() > 0.02


def test_triangulate_drops_a_wrong_view():
    K = phone_intrinsics(SIZE)
    poses = _ring(6)
    views = [(_colmap_camera(K), pose) for pose in poses]
    X = np.array([5.0, 8.0, -6.0])
    obs = np.array([_project_cv(K, pose, X)[0] for pose in poses])
    obs[2] += (12.0, -9.0)  # a wrong blob in one photo
    t = triangulate(obs, views, max_residual_px=2.0)
    assert list(np.flatnonzero(~t.inliers)) == [2]
    assert np.linalg.norm(t.xyz - X) < 1e-6
    assert t.residuals_px[2] == pytest.approx(15.0, abs=0.5)
    # Two views that disagree: no point rather than a wrong one.
    assert triangulate(obs[1:3], views[1:3], max_residual_px=2.0) is None
    assert triangulate(obs[:1], views[:1]) is None


def _outline_centre(camera, pose, centre, radius, n=720):
    # The sphere's outline: rays at the cone's half-angle round the centre's direction,
    # imaged by the camera; then the centre of the least-squares conic through them.
    c = pose[:3, :3] @ centre + pose[:3, 3]
    d = np.linalg.norm(c)
    a = c / d
    e1 = np.cross(a, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    alpha = np.arcsin(radius / d)
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rays = np.cos(alpha) * a + np.sin(alpha) * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    uv = camera.img_from_cam(rays)
    x, y = (uv - uv.mean(0)).T
    A = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=1)
    q = np.linalg.svd(A)[2][-1]
    M = np.array([[2 * q[0], q[1]], [q[1], 2 * q[2]]])
    return np.linalg.solve(M, -q[3:5]) + uv.mean(0), camera.img_from_cam(c.reshape(1, 3)).reshape(2)


def test_sphere_image_offset_is_the_outline_centre():
    K = phone_intrinsics(SIZE)
    cam = _colmap_camera(K)
    pose = np.eye(4)
    pose[2, 3] = 120.0  # looking straight at the origin from 120 mm
    for centre, expect_zero in (([0, 0, 0], True), ([45.0, 30.0, 0.0], False)):
        centre = np.array(centre)
        outline, projected = _outline_centre(cam, pose, centre, 2.0)
        offset = sphere_image_offset(cam, pose[:3], centre, 2.0)
        assert np.allclose(offset, outline - projected, atol=1e-4)
        if expect_zero:
            assert np.abs(offset).max() < 1e-9
        else:
            # Off axis the outline's centre is further out than the projected centre.
            assert 0.05 < np.linalg.norm(offset) < 0.5  # 0.08 px here: 24 degrees off axis
            assert offset @ (projected - [cam.principal_point_x, cam.principal_point_y]) > 0


# --------------------------------------------------------------------------- beads in a photo

def _draw_beads(beads, centres, radius_px, size=(320, 240), seed=0):
    # Shaded discs (lit from the upper left, a white highlight) on a low-saturation,
    # speckled background, 4 x 4 supersampled so that the edges are anti-aliased; mixed
    # in linear light and then encoded as sRGB, as a camera does.
    w, h = size
    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.uniform(0.3, 0.6, (h // 8, w // 8)).astype(np.float32), (w, h))
    img = np.dstack([base * 0.9, base, base * 1.1])  # BGR, a faint tint
    s = 4
    yy, xx = (np.mgrid[0:h * s, 0:w * s] + 0.5) / s - 0.5
    for bead, (cx, cy) in zip(beads, centres):
        dx, dy = (xx - cx) / radius_px, (yy - cy) / radius_px
        inside = dx * dx + dy * dy <= 1
        nz = np.sqrt(np.clip(1 - dx * dx - dy * dy, 0, 1))
        light = np.clip(-0.5 * dx - 0.5 * dy + 0.7 * nz, 0, None)
        rgb = (np.array(bead.rgb[::-1], np.float64) / 255.0) ** 2.2
        colour = rgb * (0.3 + 0.7 * light)[..., None] + 0.6 * (light ** 40)[..., None]
        cover = inside.reshape(h, s, w, s).mean(axis=(1, 3))
        col = (colour * inside[..., None]).reshape(h, s, w, s, 3).sum(axis=(1, 3)) / np.maximum(
            inside.reshape(h, s, w, s).sum(axis=(1, 3)), 1)[..., None]
        img = img * (1 - cover[..., None]) + col * cover[..., None]
    return np.clip(np.clip(img, 0, 1) ** (1 / 2.2) * 255 + 0.5, 0, 255).astype(np.uint8)


def test_detect_beads_finds_each_colour_to_a_tenth_of_a_pixel():
    beads = default_object().beads[:4]
    centres = [(60.3, 70.7), (150.55, 60.2), (240.8, 150.45), (90.1, 180.9)]
    img = _draw_beads(beads, centres, 9.5)
    # A red square of twice the bead's area: red, but not round.
    img[150:177, 180:207] = (30, 35, 215)  # BGR
    found = detect_beads(img, default_object().beads)
    assert sorted(found) == sorted(b.name for b in beads)  # the two beads not drawn are not found
    for bead, centre in zip(beads, centres):
        assert np.linalg.norm(found[bead.name] - centre) < 0.1, bead.name
    blob = find_bead_blobs(img, beads)[beads[0].name]
    # The outline runs through the edge pixels' centres, half a pixel inside the edge.
    assert blob.axes == pytest.approx([18.0, 18.0], abs=0.6) and blob.circularity > 0.85


def test_detect_beads_ignores_a_bead_cut_by_the_photo_edge():
    beads = default_object().beads[:2]
    img = _draw_beads(beads, [(4.0, 100.0), (160.0, 120.0)], 9.5)
    assert sorted(detect_beads(img, beads)) == [beads[1].name]


def test_grey_bead_refused():
    with pytest.raises(InputError, match="too grey"):
        detect_beads(np.zeros((60, 80, 3), np.uint8), [Bead("white", (240, 240, 235), (0, 0, -5))])


# --------------------------------------------------------------------------- corners in a photo

@functools.lru_cache(maxsize=2)
def _board_texture(obj, ppm):
    # The phantom's print (square (i, j) dark when i + j is even, squares -1 .. cols-1)
    # as an anti-aliased texture of ppm pixels per mm.
    cols, rows = obj.board
    sq = obj.square_mm
    lo = -2 * sq
    n = (int((cols + 3) * sq * ppm), int((rows + 3) * sq * ppm))
    sub = (np.mgrid[0:n[1] * 4, 0:n[0] * 4] + 0.5) / 4 - 0.5  # texture pixel units, 4 x 4 per pixel
    j, i = (np.floor((lo + sub / ppm) / sq)).astype(int)
    dark = (i >= -1) & (i <= cols - 1) & (j >= -1) & (j <= rows - 1) & ((i + j) % 2 == 0)
    return np.where(dark, 30.0, 220.0).reshape(n[1], 4, n[0], 4).mean(axis=(1, 3)).astype(np.float32)


def _draw_board(obj, K, pose, size=SIZE, ppm=16):
    # The print warped through the pinhole's homography at twice the size and averaged
    # down (OpenCV pixel centres throughout).
    texture = _board_texture(obj, ppm)
    lo = -2 * obj.square_mm
    board_from_texture = np.array([[1 / ppm, 0, lo], [0, 1 / ppm, lo], [0, 0, 1]])
    twice = np.array([[2, 0, 0.5], [0, 2, 0.5], [0, 0, 1.0]])
    H = twice @ K @ pose[:3][:, [0, 1, 3]] @ board_from_texture
    big = cv2.warpPerspective(texture, H, (2 * size[0], 2 * size[1]), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=200.0)
    grey = cv2.resize(big, size, interpolation=cv2.INTER_AREA)
    return np.repeat(np.clip(grey + 0.5, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def test_corners_come_in_the_board_numbering_whichever_way_the_photo_is_turned():
    obj = default_object()
    K = phone_intrinsics(SIZE)
    centre = obj.corner_points().mean(0)
    for k, (azimuth, roll) in enumerate(((0.3, 0.0), (2.2, 20.0), (4.0, -30.0), (5.5, 170.0))):
        pose = look_at(centre + 90 * np.array([np.cos(azimuth) * 0.6, np.sin(azimuth) * 0.6, -0.8]), centre, roll)
        img = _draw_board(obj, K, pose)
        truth = _project_cv(K, pose, obj.corner_points())
        for turned, expect in ((img, truth), (img[::-1, ::-1], np.array(SIZE) - 1 - truth)):
            found = detect_corners(np.ascontiguousarray(turned), obj.board)
            assert found is not None, k
            assert np.abs(found - expect).max() < 0.3, k


def test_a_board_that_a_half_turn_maps_onto_itself_is_refused():
    with pytest.raises(InputError, match="half a turn"):
        detect_corners(np.zeros((60, 80, 3), np.uint8), (8, 6))


# --------------------------------------------------------------------------- options and refusals

@pytest.mark.parametrize("kwargs, name", [({"matching": "vocab"}, "matching"), ({"threads": 0}, "threads"),
                                          ({"min_registered_fraction": 0.0}, "min_registered_fraction"),
                                          ({"first_octave": -2}, "first_octave")])
def test_bad_sfm_options_refused(kwargs, name):
    with pytest.raises(InputError) as err:
        SfMOptions(**kwargs)
    assert str(err.value).startswith(name + ":") and "\n" not in str(err.value)


def test_reconstruct_refuses_folders_it_cannot_model(tmp_path):
    with pytest.raises(InputError, match="photo folder not found"):
        reconstruct(tmp_path / "nowhere", tmp_path / "w")
    few = tmp_path / "few"
    few.mkdir()
    rng = np.random.default_rng(0)
    for k in range(2):
        cv2.imwrite(str(few / f"p{k}.png"), rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
    with pytest.raises(InputError, match="2 photo"):
        reconstruct(few, tmp_path / "w")
    # Unrelated noise: COLMAP extracts and matches, but registers nothing.
    for k in range(2, 4):
        cv2.imwrite(str(few / f"p{k}.png"), rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
    with pytest.raises(InputError, match="outside the photo folder"):
        reconstruct(few, few / "colmap")
    assert not (few / "colmap").exists()
    with pytest.raises(InputError) as err:
        reconstruct(few, tmp_path / "w", SfMOptions(first_octave=0, max_features=500))
    assert str(err.value).startswith(str(few)) and "registered 0 of 4 photos" in str(err.value)
    with pytest.raises(InputError, match="position priors"):
        reconstruct(few, tmp_path / "w", SfMOptions(matching="spatial", first_octave=0, max_features=500))


# --------------------------------------------------------------------------- the real pipeline

def test_colmap_registers_the_photos(check_sfm):
    sfm = check_sfm.sfm
    assert sfm.n_images == len(check_sfm.truth) == 10
    assert sfm.n_registered >= 0.9 * sfm.n_images
    assert sorted(sfm.registered + sfm.unregistered) == sorted(check_sfm.truth)
    assert set(sfm.seconds) == {"extraction", "matching", "mapping"}
    assert sfm.mean_reprojection_px < 1.0


def test_beads_in_board_coordinates_within_0_2_mm_of_the_truth(check_sfm):
    model, obj = check_sfm.model, check_sfm.obj
    assert model.missing_beads == []
    err = np.linalg.norm(model.bead_array(obj.bead_names) - obj.bead_centres(), axis=1)
    assert err.max() < 0.2, dict(zip(obj.bead_names, err.round(3)))
    assert min(model.bead_views.values()) >= 0.8 * model.n_registered
    assert max(model.bead_rms_px.values()) < 0.5
    # The metric frame: corners onto the board, cameras where they were.
    assert model.corner_rms_mm < 0.03
    assert model.n_board_photos >= 0.8 * model.n_registered
    for name, centre in model.camera_centres_board_mm.items():
        K, pose = check_sfm.truth[name]
        assert np.linalg.norm(centre + pose[:3, :3].T @ pose[:3, 3]) < 1.0, name
    assert model.scale > 0 and model.board_from_model.shape == (4, 4)
    assert set(model.seconds) >= {"extraction", "matching", "mapping", "detection", "triangulation"}


def _corner_rms_px(check_sfm):
    views = registered_views(check_sfm.sfm.reconstruction)
    corners = {}
    for name in views:
        found = detect_corners(cv2.imread(str(check_sfm.photo_dir / name)), check_sfm.obj.board)
        if found is not None:
            corners[name] = found
    sq = []
    for k in range(len(check_sfm.obj.corner_points())):
        t = triangulate([corners[p][k] for p in corners], [views[p] for p in corners], max_residual_px=5.0)
        sq.append(t.residuals_px[t.inliers] ** 2)
    return float(np.sqrt(np.mean(np.concatenate(sq))))


def test_corners_meet_the_colmap_cameras_only_with_the_half_pixel(check_sfm, monkeypatch):
    assert _corner_rms_px(check_sfm) < 0.2  # detection noise about 0.1 px
    monkeypatch.setattr(pp, "COLMAP_PIXEL_OFFSET", 0.0)
    assert _corner_rms_px(check_sfm) > 0.35


def test_fewer_than_three_beads_refused(check_sfm, tmp_path):
    obj = check_sfm.obj
    purple = [replace(b, name=f"purple{k}", rgb=(120, 0, 255)) for k, b in enumerate(obj.beads[2:])]
    with pytest.raises(InputError) as err:
        measure_object(check_sfm.photo_dir, replace(obj, beads=tuple(obj.beads[:2]) + tuple(purple)),
                       tmp_path, check_sfm.options, sfm=check_sfm.sfm)
    message = str(err.value)
    assert message.startswith(str(check_sfm.photo_dir)) and "2 of 6 beads" in message and "\n" not in message


def test_single_threaded_mapping_is_reproducible(check_sfm, tmp_path):
    database = tmp_path / "database.db"
    shutil.copy(check_sfm.sfm.database, database)
    (tmp_path / "sparse").mkdir()
    again = map_photos(database, check_sfm.photo_dir, tmp_path / "sparse", check_sfm.options.sfm)
    first = check_sfm.sfm.reconstruction
    assert again.num_reg_images() == first.num_reg_images() and again.num_points3D() == first.num_points3D()
    poses = {first.images[i].name: first.images[i].cam_from_world().matrix() for i in first.reg_image_ids()}
    for i in again.reg_image_ids():
        image = again.images[i]
        assert np.array_equal(image.cam_from_world().matrix(), poses[image.name]), image.name


def test_bead_centres_in_the_photos_to_a_fifth_of_a_pixel(check_sfm):
    # Against the true outline centre (the projected tangent cone's conic centre) in
    # every photo: the coverage centroid gives about 0.13 px RMS on the phantom, an
    # ellipse fitted to the blob's pixel outline 0.25 px with a shading bias.
    obj = check_sfm.obj
    errors = []
    for name, (K, pose) in sorted(check_sfm.truth.items()):
        found = detect_beads(cv2.imread(str(check_sfm.photo_dir / name)), obj.beads, check_sfm.options)
        assert sorted(found) == sorted(obj.bead_names), name
        for bead in obj.beads:
            c = pose[:3, :3] @ np.array(bead.centre_mm) + pose[:3, 3]
            axis = c / np.linalg.norm(c)
            Q = np.outer(axis, axis) - (1 - (0.5 * bead.diameter_mm / np.linalg.norm(c)) ** 2) * np.eye(3)
            outline = (K @ np.r_[np.linalg.solve(Q[:2, :2], -Q[:2, 2]), 1.0])[:2]
            errors.append(found[bead.name] - outline)
    errors = np.array(errors)
    assert np.sqrt(np.mean(np.sum(errors ** 2, axis=1))) < 0.2
    assert np.abs(errors.mean(axis=0)).max() < 0.05  # no bias
    assert np.abs(errors).max() < 0.6

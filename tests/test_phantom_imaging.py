"""The phantom's optics, texture, image formation and chessboard calibration images.

Ground truth is analytic throughout: the lens model is OpenCV's (cv2.projectPoints),
the test scenes are spheres and planes placed at known poses, and the chessboard
poses and the rig are known exactly.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from servct_reg import frames
from servct_reg.errors import InputError
from servct_reg.phantom.chessboard import render_chessboard_pair, render_chessboard_pairs
from servct_reg.phantom.imaging import ImagingOptions, eye_rng, render_raw_pair, sensor_image
from servct_reg.phantom.materials import Material
from servct_reg.phantom.optics import RawStereoRig, da_vinci_rig
from servct_reg.phantom.texture import surface_albedo, surface_specularity
from servct_reg.render import SurfaceScene
from servct_reg.stereo import RectifiedStereo

from analytic import ct_from_cam_example


@pytest.fixture(scope="module")
def rig():
    return da_vinci_rig(1, 0)


def _sphere(centre, radius, subdivisions=5):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return m.vertices * radius + centre, m.faces


def _scene_in_ct(parts):
    """Concatenate camera-frame (vertices, faces, material) parts, move them to CT."""
    ct_from_cam = ct_from_cam_example()
    vertices, faces, materials, offset = [], [], [], 0
    for v, f, material in parts:
        vertices.append(frames.apply(ct_from_cam, v))
        faces.append(np.asarray(f) + offset)
        materials.append(np.full(len(f), int(material)))
        offset += len(v)
    scene = SurfaceScene(np.concatenate(vertices), np.concatenate(faces))
    return scene, np.concatenate(materials), frames.invert(ct_from_cam)


def _plane(z, half, n=60, tilt_deg=0.0):
    x, y = np.meshgrid(np.linspace(-half, half, n), np.linspace(-half, half, n))
    zz = z + np.tan(np.radians(tilt_deg)) * x
    v = np.stack([x.ravel(), y.ravel(), zz.ravel()], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return v, np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])


# -- optics ------------------------------------------------------------------------
@pytest.mark.parametrize("experiment", [1, 2])
def test_raw_directions_round_trip_through_project_points(experiment):
    # Ground truth analytic: cv2.projectPoints of each pixel's ray gives the pixel back.
    rig = da_vinci_rig(experiment, 11)
    v, u = np.mgrid[0 : rig.height, 0 : rig.width].astype(np.float64)
    for side in ("left", "right"):
        dirs = rig.raw_directions(side)
        assert dirs.shape == (576, 720, 3) and np.all(dirs[..., 2] == 1)
        K, D = rig.camera(side)
        uv, _ = cv2.projectPoints(dirs.reshape(-1, 3) * 57.0, np.zeros(3), np.zeros(3), K, D)
        err = np.abs(uv.reshape(576, 720, 2) - np.stack([u, v], -1)).max()
        assert err < 1e-3
        # Distortion is real: the corner ray is not the pinhole ray (barrel: pushed outward).
        pinhole = np.array([(0 - K[0, 2]) / K[0, 0], (0 - K[1, 2]) / K[1, 1]])
        assert np.linalg.norm(dirs[0, 0, :2] - pinhole) * K[0, 0] > 5.0
        assert np.linalg.norm(dirs[0, 0, :2]) > np.linalg.norm(pinhole)
        # Interpolated sub-pixel rays (used for supersampling) stay within 1e-3 px.
        sub = np.random.default_rng(0).uniform([-0.5, -0.5], [719.5, 575.5], (20000, 2))
        back = rig.project(side, rig.subpixel_directions(side, sub))
        assert np.abs(back - sub).max() < 1e-3


def test_da_vinci_rig_is_plausible_and_seeded():
    a, b = da_vinci_rig(1, 5), da_vinci_rig(1, 5)
    assert np.array_equal(a.K1, b.K1) and np.array_equal(a.T, b.T)
    for experiment in (1, 2):
        rig = da_vinci_rig(experiment, 3)
        assert rig.image_size == (720, 576)
        for K, D in (rig.camera("left"), rig.camera("right")):
            assert 800 < K[0, 0] < 1100 and abs(K[1, 1] / K[0, 0] - 1) < 0.01
            assert abs(K[0, 2] - 359.5) < 10 and abs(K[1, 2] - 287.5) < 10
            assert D[0] < 0  # barrel
        assert 0.003 < abs(rig.K2[0, 0] / rig.K1[0, 0] - 1) < 0.03  # eyes differ a little
        assert 5.2 < rig.baseline < 5.8
        centre_right = frames.camera_centre(rig.right_from_left)
        assert centre_right[0] > 5.0  # right eye to the right (+x)
        angle = np.degrees(np.arccos((np.trace(rig.R) - 1) / 2))
        assert 0.3 < angle < 3.0  # toe-in and small rotations
    assert not np.allclose(da_vinci_rig(1, 3).K1, da_vinci_rig(2, 3).K1)
    with pytest.raises(InputError):
        da_vinci_rig(3, 0)


def test_rig_rejects_bad_input(rig):
    with pytest.raises(InputError, match="K1"):
        RawStereoRig(np.eye(2), rig.D1, rig.K2, rig.D2, rig.R, rig.T)
    with pytest.raises(InputError, match="rotation"):
        RawStereoRig(rig.K1, rig.D1, rig.K2, rig.D2, 2 * rig.R, rig.T)
    with pytest.raises(InputError, match="D2"):
        RawStereoRig(rig.K1, rig.D1, rig.K2, [0.1, 0.2, np.nan, 0, 0], rig.R, rig.T)


def test_rectification_maps_and_frames_agree_with_the_raw_model(rig):
    # Ground truth analytic: a 3D point projected by the raw lens model, and by
    # P1/P2 after the rotations R1/R2, must be tied together by the remap maps.
    rect = rig.rectify()
    assert isinstance(rect.stereo, RectifiedStereo)
    assert rect.stereo.doffs == 0 and abs(rect.stereo.baseline - rig.baseline) < 1e-9
    rng = np.random.default_rng(1)
    pts = np.stack([rng.uniform(-15, 15, 200), rng.uniform(-12, 12, 200), rng.uniform(45, 120, 200)], 1)
    rect_left = frames.apply(rect.rect_from_raw_left, pts)
    rect_right = frames.apply(rect.stereo.right_from_left, rect_left)
    np.testing.assert_allclose(rect_right, frames.apply(rect.rect_from_raw_right @ rig.right_from_left, pts), atol=1e-9)
    for side, P, p_raw in (("left", rect.P1, pts), ("right", rect.P2, frames.apply(rig.right_from_left, pts))):
        # P1 and P2 both project points given in the rectified left frame.
        uvw = np.c_[rect_left, np.ones(len(pts))] @ P.T
        uv_rect = uvw[:, :2] / uvw[:, 2:]
        uv_raw = rig.project(side, p_raw)
        map_x, map_y = rect.maps[0 if side == "left" else 1]
        sampled = np.stack([
            cv2.remap(map_x, uv_rect[:, :1].astype(np.float32), uv_rect[:, 1:].astype(np.float32), cv2.INTER_LINEAR),
            cv2.remap(map_y, uv_rect[:, :1].astype(np.float32), uv_rect[:, 1:].astype(np.float32), cv2.INTER_LINEAR),
        ], -1).reshape(-1, 2)
        inside = (uv_rect[:, 0] > 1) & (uv_rect[:, 0] < 718) & (uv_rect[:, 1] > 1) & (uv_rect[:, 1] < 574)
        assert inside.sum() > 150
        assert np.abs(sampled[inside] - uv_raw[inside]).max() < 0.02
    # Rows align and the disparity is f*b/Z in the rectified left frame.
    uvl = np.c_[rect_left, np.ones(len(pts))] @ rect.P1.T
    uvr = np.c_[rect_left, np.ones(len(pts))] @ rect.P2.T
    uvl, uvr = uvl[:, :2] / uvl[:, 2:], uvr[:, :2] / uvr[:, 2:]
    np.testing.assert_allclose(uvl[:, 1], uvr[:, 1], atol=1e-9)
    np.testing.assert_allclose(uvl[:, 0] - uvr[:, 0], rect.stereo.depth_to_disparity(rect_left[:, 2]), atol=1e-9)


# -- imaging ---------------------------------------------------------------------------
def _silhouette_centroid(rig, side, centre, radius, project=None):
    """Area centroid of the exact image of a sphere through the lens model
    (or through ``project``, a function of camera-frame points)."""
    d = np.linalg.norm(centre)
    axis = centre / d
    alpha = np.arcsin(radius / d)
    e1 = np.cross(axis, [0, 1, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    theta = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
    rays = np.cos(alpha) * axis + np.sin(alpha) * (np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2)
    x, y = (project(rays) if project is not None else rig.project(side, rays)).T
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y
    area = cross.sum() / 2
    return np.array([((x + np.roll(x, -1)) * cross).sum(), ((y + np.roll(y, -1)) * cross).sum()]) / (6 * area)


@pytest.fixture(scope="module")
def sphere_case(rig):
    # A 2.5 mm sphere 60 mm away near the top-right corner, where distortion moves it > 3 px.
    direction = rig.directions_at("left", [668.0, 64.0])
    centre = 60.0 * direction / np.linalg.norm(direction)
    v, f = _sphere(centre, 2.5)
    scene, materials, left_raw_from_ct = _scene_in_ct([(v, f, Material.FAT)])
    return scene, materials, left_raw_from_ct, centre


def test_rendered_sphere_lands_where_project_points_says(rig, sphere_case):
    # Ground truth analytic: the sphere's silhouette through cv2.projectPoints.
    scene, materials, left_raw_from_ct, centre = sphere_case
    options = ImagingOptions(light="each_eye")
    pair = render_raw_pair(scene, materials, rig, left_raw_from_ct, seed=0, options=options)
    v, u = np.mgrid[0:576, 0:720]
    for side, centre_cam, hit, image in (
        ("left", centre, pair.left_hit, pair.left_bgr),
        ("right", frames.apply(rig.right_from_left, centre), pair.right_hit, pair.right_bgr),
    ):
        expected = _silhouette_centroid(rig, side, centre_cam, 2.5)
        mask_centroid = np.array([u[hit].mean(), v[hit].mean()])
        assert np.linalg.norm(mask_centroid - expected) < 0.1  # pixel-grid sampling error ~0.05 px
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float64)
        blob = gray > 0.5 * np.median(gray[hit])
        blob_centroid = np.array([u[blob].mean(), v[blob].mean()])
        assert np.linalg.norm(blob_centroid - expected) < 0.25
        # The pinhole (undistorted) projection is far off: distortion is modelled.
        K, _ = rig.camera(side)
        pinhole = K[:2, :2] @ (centre_cam[:2] / centre_cam[2]) + K[:2, 2]
        assert np.linalg.norm(pinhole - expected) > 3.0
    assert np.nanmin(pair.left_depth) == pytest.approx(centre[2] - 2.5, abs=0.02)  # nearest z on the sphere
    # Rectified through the maps, the sphere sits on the same row in both images,
    # where P1 and P2 put its centre (rectified left frame: x_rect = R1 @ x_raw).
    # alpha = 1 keeps the whole raw view, so the corner sphere stays in the image.
    rect = rig.rectify(alpha=1.0)
    centre_rect = rect.R1 @ centre
    centroids = []
    images = rect.rectify_pair(pair.left_bgr, pair.right_bgr)
    b = rect.stereo.baseline
    for side, image, hit, K, c in (("left", images[0], pair.left_hit, rect.stereo.K1, centre_rect),
                                   ("right", images[1], pair.right_hit, rect.stereo.K2, centre_rect - [b, 0, 0])):
        def project(points, K=K):
            uvw = points @ K.T
            return uvw[:, :2] / uvw[:, 2:]

        expected = _silhouette_centroid(rig, None, c, 2.5, project)
        mask = rect.rectify_image(side, hit.astype(np.float32))
        mask_centroid = np.array([(u * mask).sum(), (v * mask).sum()]) / mask.sum()
        assert np.linalg.norm(mask_centroid - expected) < 0.1
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float64)
        blob = gray > 0.25 * gray.max()
        centroid = np.array([u[blob].mean(), v[blob].mean()])
        assert np.linalg.norm(centroid - expected) < 0.3
        centroids.append(centroid)
    assert abs(centroids[0][1] - centroids[1][1]) < 0.2


def test_same_seed_same_bytes_other_seed_differs(rig, sphere_case):
    scene, materials, left_raw_from_ct, _ = sphere_case
    a = render_raw_pair(scene, materials, rig, left_raw_from_ct, seed=3)
    b = render_raw_pair(scene, materials, rig, left_raw_from_ct, seed=3)
    c = render_raw_pair(scene, materials, rig, left_raw_from_ct, seed=4)
    assert a.left_bgr.tobytes() == b.left_bgr.tobytes() and a.right_bgr.tobytes() == b.right_bgr.tobytes()
    assert a.left_bgr.tobytes() != c.left_bgr.tobytes() and a.right_bgr.tobytes() != c.right_bgr.tobytes()
    pose = np.eye(4)
    pose[:3, 3] = [-8, -5, 60]
    p = render_chessboard_pair(rig, pose, seed=9)
    q = render_chessboard_pair(rig, pose, seed=9)
    assert p.left_bgr.tobytes() == q.left_bgr.tobytes() and p.right_bgr.tobytes() == q.right_bgr.tobytes()


@pytest.fixture(scope="module")
def tissue_pair(rig):
    # A muscle wall 75 mm away facing the camera, a kidney and a fat lobule in front.
    wall = _plane(75.0, 60.0, n=80)
    kidney = _sphere([-4.0, 2.0, 55.0], 9.0)
    fat = _sphere([14.0, -10.0, 62.0], 5.0, subdivisions=4)
    scene, materials, left_raw_from_ct = _scene_in_ct(
        [(*wall, Material.CAVITY_WALL), (*kidney, Material.KIDNEY), (*fat, Material.FAT)])
    return render_raw_pair(scene, materials, rig, left_raw_from_ct, seed=5, texture_seed=2)


def test_images_are_plausible(tissue_pair):
    pair = tissue_pair
    assert pair.left_hit.mean() > 0.95
    for image in (pair.left_bgr, pair.right_bgr):
        b, g, r = (image[..., k].astype(np.float64) for k in range(3))
        assert r.std() > 12 and len(np.unique(image[..., 2])) > 100  # non-degenerate histogram
        assert r.mean() > 1.3 * g.mean() and r.mean() > 1.3 * b.mean()  # reddish tissue
        assert (image.max(axis=2) < 250).mean() > 0.95  # not blown out
    # Specular highlights on the kidney: a few near-white pixels, most of it red.
    kidney = pair.left_materials == int(Material.KIDNEY)
    white = pair.left_bgr.min(axis=2) >= 235
    assert 5 < (white & kidney).sum() < 0.1 * kidney.sum()
    assert np.median(pair.left_bgr[kidney].min(axis=1)) < 120
    # Dark periphery: light falloff and vignetting.
    gray = cv2.cvtColor(pair.left_bgr, cv2.COLOR_BGR2GRAY).astype(np.float64)
    wall = pair.left_materials == int(Material.CAVITY_WALL)
    corners = np.zeros_like(wall)
    corners[:80, :100] = corners[:80, -100:] = corners[-80:, :100] = corners[-80:, -100:] = True
    centre_wall = np.zeros_like(wall)
    centre_wall[200:380, 250:470] = True
    assert gray[corners & wall].mean() < 0.75 * gray[centre_wall & wall].mean()


def test_colour_differs_a_little_between_eyes(rig):
    # Paper section 5: the two da Vinci cameras' colour responses differ. Ground
    # truth analytic: the same radiance through both eyes' sensor models.
    options = ImagingOptions(vignetting=0.0, blur_sigma_px=0.0)
    radiance = np.broadcast_to([0.30, 0.06, 0.05], (576, 720, 3))
    means = [sensor_image(radiance, rig, side, 1.0, options, eye_rng(0, side)).reshape(-1, 3).mean(0)[::-1]
             for side in ("left", "right")]
    ratio = means[1] / means[0]
    expected = (np.asarray(options.eye_gains_rgb[1]) / options.eye_gains_rgb[0]) ** (1 / options.gamma)
    np.testing.assert_allclose(ratio, expected, rtol=0.01)
    assert np.abs(ratio - 1).max() > 0.015 and np.abs(ratio - 1).max() < 0.1  # present but small


def test_membranes_are_translucent(rig):
    # A thin membrane in front of a fat lobule: the lobule shows through it.
    membrane = _plane(50.0, 6.0, n=4)
    fat = _sphere([0.0, 0.0, 60.0], 3.0, subdivisions=4)
    scene, materials, pose = _scene_in_ct([(*membrane, Material.MEMBRANE), (*fat, Material.FAT)])
    options = ImagingOptions(exposure=0.5)
    with_membrane = render_raw_pair(scene, materials, rig, pose, seed=0, options=options)
    scene_fat, materials_fat, _ = _scene_in_ct([(*fat, Material.FAT)])
    fat_only = render_raw_pair(scene_fat, materials_fat, rig, pose, seed=0, options=options)
    covered = with_membrane.left_materials == int(Material.MEMBRANE)
    gray = cv2.cvtColor(with_membrane.left_bgr, cv2.COLOR_BGR2GRAY).astype(np.float64)
    over_fat = covered & fat_only.left_hit
    over_nothing = covered & ~fat_only.left_hit
    assert over_fat.sum() > 1000 and over_nothing.sum() > 1000
    assert gray[over_fat].mean() > 1.2 * gray[over_nothing].mean()
    # The reference depth is the membrane's (the first surface), not the fat's.
    assert np.nanmax(with_membrane.left_depth[covered]) < 50.5


def test_material_boundaries_do_not_follow_the_triangle_staircase(rig):
    # A plane of coarse triangles (1.5 mm) split by the line y = 1.5 x: materials per
    # triangle form a staircase; rendered boundaries follow the line more closely.
    v, f = _plane(60.0, 30.0, n=41)
    centroid = v[f].mean(axis=1)
    materials = np.where(centroid[:, 1] > 1.5 * centroid[:, 0], int(Material.LIVER), int(Material.FAT))
    scene, _, pose = _scene_in_ct([(v, f, Material.FAT)])
    pair = render_raw_pair(scene, materials, rig, pose, seed=0, options=ImagingOptions(boundary_jitter=0.0))
    hits = scene.cast(frames.invert(pose)[:3, 3], frames.rotate(frames.invert(pose), rig.raw_directions("left")))
    staircase = materials[hits.triangle_ids]

    def boundary_roughness(labels):
        rows = np.arange(150, 430)
        cols = np.array([np.argmax(labels[r, 200:520] == int(Material.FAT)) + 200 for r in rows], dtype=float)
        fit = np.polyval(np.polyfit(rows, cols, 2), rows)
        return np.sqrt(np.mean((cols - fit) ** 2))

    rendered, triangles = boundary_roughness(pair.left_materials), boundary_roughness(staircase)
    assert triangles > 3.0  # the staircase is real (cells are ~25 px)
    assert rendered < 0.5 * triangles


def test_render_rejects_bad_materials(rig, sphere_case):
    scene, materials, pose, _ = sphere_case
    with pytest.raises(InputError, match="one per triangle"):
        render_raw_pair(scene, materials[:-1], rig, pose, seed=0)
    with pytest.raises(InputError, match="unknown material"):
        render_raw_pair(scene, np.full_like(materials, 99), rig, pose, seed=0)


# -- texture ------------------------------------------------------------------------------
def _patch(n=150, step=0.1, offset=(-140.0, 90.0, 230.0)):
    y, x = np.mgrid[0:n, 0:n] * step
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1) + offset


def test_texture_is_a_seeded_function_of_the_point():
    pts = _patch()
    mats = np.resize([int(m) for m in Material], len(pts))
    a = surface_albedo(pts, mats, seed=4)
    assert a.shape == (len(pts), 3) and a.min() >= 0 and a.max() <= 1
    np.testing.assert_array_equal(a, surface_albedo(pts, mats, seed=4))
    # Independent of which other points are in the batch (both eyes see the same colour).
    sub = np.arange(0, len(pts), 7)
    np.testing.assert_array_equal(surface_albedo(pts[sub][::-1], mats[sub][::-1], seed=4), a[sub][::-1])
    assert np.abs(surface_albedo(pts, mats, seed=5) - a).mean() > 0.01
    with pytest.raises(InputError, match="unknown material"):
        surface_albedo(pts[:3], [1, 2, 42], seed=0)


def test_tissue_appearance():
    pts = _patch(n=200, step=0.15)  # 30 mm square
    lum = {}
    mean = {}
    for m in Material:
        a = surface_albedo(pts, np.full(len(pts), int(m)), seed=1)
        lum[m] = a @ np.array([0.2126, 0.7152, 0.0722])
        mean[m] = a.mean(axis=0)
    for m in (Material.CAVITY_WALL, Material.LIVER, Material.KIDNEY, Material.BOWEL):
        assert mean[m][0] > 2 * mean[m][1]  # red tissue (linear RGB)
    assert mean[Material.FAT][1] > 0.5 * mean[Material.FAT][0] > mean[Material.FAT][2] * 0.5  # yellow-white
    assert lum[Material.FAT].mean() > 3 * lum[Material.LIVER].mean()  # liver is dark
    assert mean[Material.KIDNEY_FASCIA].mean() > mean[Material.KIDNEY].mean()  # fascia paler
    cv = {m: lum[m].std() / lum[m].mean() for m in Material}
    textured = (Material.CAVITY_WALL, Material.LIVER, Material.BOWEL, Material.FAT)
    # The kidney: the least textured tissue, yet with faint mottling and vessels (what the
    # textured scan grips where its smooth geometry gives no hold).
    assert 0.03 < cv[Material.KIDNEY] < 0.9 * min(cv[m] for m in textured)
    # Vessels: a minority of clearly darker points on bowel and cavity wall.
    for m in (Material.BOWEL, Material.CAVITY_WALL):
        dark = lum[m] < 0.6 * np.median(lum[m])
        assert 0.005 < dark.mean() < 0.3
    ks, shininess = surface_specularity([int(m) for m in Material])
    kidney = list(Material).index(Material.KIDNEY)
    assert ks[kidney] == ks.max() and shininess[kidney] == shininess.max()


# -- chessboard --------------------------------------------------------------------------
def test_chessboard_calibration_recovers_the_true_rig():
    # Ground truth analytic: the rig the images were rendered with (paper 2.2: 14 pairs in Expt. 2).
    rig = da_vinci_rig(2, 2)
    pairs = render_chessboard_pairs(rig, n_poses=14, seed=2)
    assert len(pairs) == 14
    depths = [frames.apply(p.left_raw_from_board, p.object_points.mean(axis=0))[2] for p in pairs]
    assert min(depths) < 60 and max(depths) > 85
    obj, left, right, found, errors = [], [], [], 0, []
    for p in pairs:
        corners = []
        for image, truth in ((p.left_bgr, p.corners_left), (p.right_bgr, p.corners_right)):
            ok, c = cv2.findChessboardCornersSB(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), p.board)
            found += ok
            if ok:
                c = c.reshape(-1, 2)
                if np.linalg.norm(c[0] - truth[0]) > np.linalg.norm(c[-1] - truth[0]):
                    c = c[::-1]  # detector started from the other end
                errors.append(np.linalg.norm(c - truth, axis=1))
            corners.append(c if ok else None)
        if all(c is not None for c in corners):
            obj.append(p.object_points.astype(np.float32))
            left.append(corners[0].astype(np.float32))
            right.append(corners[1].astype(np.float32))
    assert found >= 0.9 * 2 * len(pairs)
    assert np.median(np.concatenate(errors)) < 0.15  # sub-pixel corners vs the true projections
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(obj, left, right, None, None, None, None, rig.image_size,
                                                          flags=0)
    assert rms < 0.3
    for K, K_true in ((K1, rig.K1), (K2, rig.K2)):
        assert abs(K[0, 0] / K_true[0, 0] - 1) < 0.005 and abs(K[1, 1] / K_true[1, 1] - 1) < 0.005
        assert np.linalg.norm(K[:2, 2] - K_true[:2, 2]) < 2.0
    assert abs(np.linalg.norm(T) / rig.baseline - 1) < 0.01

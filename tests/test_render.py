"""Ray-cast rendering against analytic scenes and OpenCV's projection
(ground truth analytic; pixel convention checked with cv2.projectPoints)."""

import cv2
import numpy as np
import pytest
import trimesh

import analytic
from servct_reg import frames
from servct_reg.errors import InputError
from servct_reg.render import SurfaceScene, pinhole_directions, pinhole_directions_like

K = np.array([[1000.0, 0, 360.25], [0, 1010.0, 288.75], [0, 0, 1]])


def test_pixel_rays_project_to_their_pixel_centres():
    dirs = pinhole_directions(K, (720, 576))
    pts = (dirs * np.linspace(40, 150, 720)[None, :, None]).reshape(-1, 3)
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, None)
    v, u = np.mgrid[0:576, 0:720]
    assert np.abs(uv.reshape(576, 720, 2) - np.stack([u, v], -1)).max() < 1e-9


def test_plane_depth_and_normals_far_from_ct_origin():
    ct_from_cam = analytic.ct_from_cam_example()
    scene = SurfaceScene(*analytic.to_ct(analytic.plane(80.0), ct_from_cam))
    view = scene.render_view(frames.invert(ct_from_cam), K, (720, 576))
    assert view.hit.all()
    assert np.abs(view.depth - 80.0).max() < 1e-4
    assert np.allclose(view.normals, [0, 0, -1], atol=1e-6)


def _analytic_sphere_depth(centre, radius, size):
    """z of the first ray-sphere intersection, rays from cv2.undistortPoints (independent of ours)."""
    w, h = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    xy = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), K, None).reshape(h, w, 2)
    d = np.concatenate([xy, np.ones((h, w, 1))], -1)
    a = (d * d).sum(-1)
    b = -2 * (d @ centre)
    c = centre @ centre - radius**2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
    z = np.where(disc > 0, t, np.nan)  # d has z = 1, so t is the z-depth
    normal = d * t[..., None] - centre
    cos = np.abs((normal * d).sum(-1)) / (radius * np.sqrt(a))
    return z, cos


def test_sphere_depth_is_analytic():
    centre, radius = np.array([12.0, -7.0, 90.0]), 15.0
    sphere = trimesh.creation.icosphere(subdivisions=7, radius=radius)
    sphere.apply_translation(centre)
    ct_from_cam = analytic.ct_from_cam_example()
    scene = SurfaceScene(*analytic.to_ct(sphere, ct_from_cam))
    view = scene.render_view(frames.invert(ct_from_cam), K, (720, 576))
    z, cos = _analytic_sphere_depth(centre, radius, (720, 576))
    # Silhouettes agree except for pixels grazing the tessellated rim.
    assert np.count_nonzero(view.hit != np.isfinite(z)) < 0.002 * np.count_nonzero(np.isfinite(z))
    # Away from the rim, the 327k-triangle sphere is within its sagitta (1.4e-4 mm) of the
    # analytic one; a half-pixel ray shift would move depth by up to ~0.01 mm here.
    ok = view.hit & np.isfinite(z) & (cos > 0.5)
    assert np.abs(view.depth[ok] - z[ok]).max() < 1e-3
    # Barycentric hit coordinates follow Embree's convention (b1 weights v1, b2 weights v2).
    pts_cam = frames.apply(frames.invert(ct_from_cam), scene.surface_points(view.triangle_ids, view.barycentric))
    assert np.abs(pts_cam[ok] - view.points()[ok]).max() < 5e-5  # float32 barycentrics; a swapped convention is ~0.1 mm


def test_sphere_centre_projects_where_opencv_says():
    # On the optical axis the silhouette is a circle centred on the projection of the centre.
    centre, radius = np.array([0.0, 0.0, 90.0]), 15.0
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=radius)
    sphere.apply_translation(centre)
    scene = SurfaceScene(sphere.vertices, sphere.faces)
    view = scene.render_view(np.eye(4), K, (720, 576))
    uv, _ = cv2.projectPoints(centre[None], np.zeros(3), np.zeros(3), K, None)
    v, u = np.nonzero(view.hit)
    assert abs(u.mean() - uv[0, 0, 0]) < 0.02 and abs(v.mean() - uv[0, 0, 1]) < 0.02


def test_segment_blocked():
    scene = SurfaceScene(analytic.plane(50.0).vertices, analytic.plane(50.0).faces)
    origins = np.zeros((3, 3))
    targets = np.array([[0, 0, 49.0], [0, 0, 50.0], [3, 4, 80.0]])
    assert scene.segment_blocked(origins, targets, 0.01).tolist() == [False, False, True]


def test_bad_meshes_are_refused(tmp_path):
    v, f = analytic.plane(10.0).vertices.copy(), analytic.plane(10.0).faces
    v[3, 1] = np.nan
    with pytest.raises(InputError, match="mesh.ply: vertex 3 is not finite"):
        SurfaceScene(v, f, source="mesh.ply")
    with pytest.raises(InputError, match="index out of range"):
        SurfaceScene(analytic.plane(10.0).vertices, f + 10)
    with pytest.raises(InputError, match="non-empty"):
        SurfaceScene(np.zeros((0, 3)), np.zeros((0, 3), int))
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\nend_header\n\x00\x01")
    with pytest.raises(InputError, match="broken.ply"):
        SurfaceScene.from_file(bad)


def test_render_view_planes_give_the_hit_planes_and_the_same_view():
    # Ground truth: analytic. A plane through (0, 0, 80) tilted by 0.4 rad about the camera's
    # y axis (normal (-sin, 0, -cos), towards the camera): n . (p - c) = -80 cos(0.4) at every
    # hit, and the normal's camera-frame x is -sin(0.4).
    theta = 0.4
    rot = np.array([[np.cos(theta), 0, np.sin(theta)], [0, 1, 0], [-np.sin(theta), 0, np.cos(theta)]])
    plane = analytic.plane(0.0, half=300.0)
    v = plane.vertices @ rot.T + [0, 0, 80.0]
    ct_from_cam = analytic.ct_from_cam_example()
    scene = SurfaceScene(*analytic.to_ct(trimesh.Trimesh(v, plane.faces, process=False), ct_from_cam))
    cam_from_ct = frames.invert(ct_from_cam)
    view, planes = scene.render_view_planes(cam_from_ct, K, (720, 576))
    plain = scene.render_view(cam_from_ct, K, (720, 576))
    assert np.array_equal(view.depth, plain.depth, equal_nan=True)
    assert np.array_equal(view.triangle_ids, plain.triangle_ids)
    assert view.hit.mean() > 0.9 and np.array_equal(planes.index, np.flatnonzero(view.hit))
    assert np.abs(planes.numerator + 80 * np.cos(theta)).max() < 1e-9
    assert np.abs(planes.normal_x + np.sin(theta)).max() < 1e-12
    # the numerator's sign is SurfaceScene.facing of the camera centre, triangle by triangle
    facing = scene.facing(ct_from_cam[:3, 3])[view.triangle_ids.ravel()[planes.index]]
    assert np.array_equal(planes.numerator < 0, facing)


def test_pinhole_directions_like_another_camera_of_the_rectified_pair():
    # Ground truth: pinhole_directions itself (and cv2.projectPoints above). The right camera of a
    # rectified pair shares fy and cy: its rays are the left ones with x recomputed, to the bit.
    K2 = K.copy()
    K2[0, 2] -= 7.75
    left = pinhole_directions(K, (720, 576))
    assert np.array_equal(pinhole_directions_like(left, K2), pinhole_directions(K2, (720, 576)))
    K3 = K2.copy()
    K3[1, 2] += 0.5
    with pytest.raises(ValueError, match="another fy or cy"):
        pinhole_directions_like(left, K3)

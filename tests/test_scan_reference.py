"""Reference_RGB from a partial scan, against closed-form truth (ground truth: analytic scenes)."""

import numpy as np
import pytest
import trimesh

from analytic import ct_from_cam_example, plane, rig, to_ct
from servct_reg import frames
from servct_reg.errors import InputError
from servct_reg.reference import Occlusion, render_reference
from servct_reg.render import SurfaceScene
from servct_reg.scan.reference import render_reference_rgb

Z_FRONT, Z_BACK = 60.0, 80.0
HOLE = (-5.0, 5.0, -4.0, 4.0)  # x0, x1, y0, y1 in the camera frame, mm


def _plane_with_hole(z, hole, half=100.0, n=201):
    """A fronto-parallel 1 mm grid at depth z, facing the camera, with the cells inside ``hole`` removed
    (the hole's edges lie on grid lines, so the hole is exactly ``hole``)."""
    xs = np.linspace(-half, half, n)
    gx, gy = np.meshgrid(xs, xs)
    v = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], 1)
    i = np.arange(n - 1)
    r, c = np.meshgrid(i, i, indexing="ij")
    a = (r * n + c).ravel()
    b, d, e = a + 1, a + n, a + n + 1
    tris = np.concatenate([np.stack([a, d, b], 1), np.stack([b, d, e], 1)])
    centre = v[tris].mean(axis=1)
    x0, x1, y0, y1 = hole
    inside = (centre[:, 0] > x0) & (centre[:, 0] < x1) & (centre[:, 1] > y0) & (centre[:, 1] < y1)
    return trimesh.Trimesh(v, tris[~inside], process=False)


def _scenes():
    stereo = rig()
    ct_from_cam = ct_from_cam_example()
    cam_from_ct = frames.invert(ct_from_cam)
    ct_scene = SurfaceScene(*to_ct(plane(Z_FRONT), ct_from_cam), source="ct")
    # The scan: the same plane with a hole, and more scan surface 20 mm behind it.
    scan = trimesh.util.concatenate([_plane_with_hole(Z_FRONT, HOLE), plane(Z_BACK)])
    scan_scene = SurfaceScene(*to_ct(scan, ct_from_cam), source="scan")
    return stereo, cam_from_ct, ct_scene, scan_scene


def _pixel_xy(stereo, depth, side):
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(float)
    K = stereo.K1 if side == "left" else stereo.K2
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    if side == "right":
        x = x + stereo.baseline  # right camera centre at (b, 0, 0) in the left frame
    return x, y


def test_holes_are_no_reference_and_the_rest_equals_the_ct_reference():
    stereo, cam_from_ct, ct_scene, scan_scene = _scenes()
    ct_ref = render_reference(ct_scene, cam_from_ct, stereo)
    rgb = render_reference_rgb(scan_scene, ct_ref, cam_from_ct, stereo)
    for side, depth, codes in (("left", rgb.depth_left, rgb.occlusion_left),
                               ("right", rgb.depth_right, rgb.occlusion_right)):
        # Closed form: a pixel's ray meets the front plane at (x, y); inside the hole it goes on to Z_BACK.
        x, y = _pixel_xy(stereo, np.full(depth.shape, Z_FRONT), side)
        x0, x1, y0, y1 = HOLE
        margin = 0.3  # mm, one triangle-edge pixel either side of the hole's border
        in_hole = (x > x0 + margin) & (x < x1 - margin) & (y > y0 + margin) & (y < y1 - margin)
        off_hole = (x < x0 - margin) | (x > x1 + margin) | (y < y0 - margin) | (y > y1 + margin)
        assert in_hole.sum() > 1000
        assert np.all(codes[in_hole] == Occlusion.NO_REFERENCE), side
        assert np.all(np.isnan(depth[in_hole]))
        ok = off_hole & (codes != Occlusion.OUTSIDE)
        assert np.max(np.abs(depth[ok] - Z_FRONT)) < 1e-6
    assert np.all(np.isnan(rgb.disparity[rgb.occlusion_left == Occlusion.NO_REFERENCE]))
    valid = rgb.occlusion_left == Occlusion.VALID
    np.testing.assert_allclose(rgb.disparity[valid], ct_ref.disparity[valid], atol=1e-9)


def test_without_the_rule_the_hole_would_be_a_wrong_reference():
    # The same scene through the plain renderer: the back plane shows through the hole
    # 20 mm deeper -- the error the rule removes (this guards the test above).
    stereo, cam_from_ct, ct_scene, scan_scene = _scenes()
    plain = render_reference(scan_scene, cam_from_ct, stereo)
    assert np.nanmax(plain.depth_left) == pytest.approx(Z_BACK, abs=1e-6)


def test_ct_occluders_the_scan_never_saw_hide_scan_points():
    # CT: the plane plus a small box floating in front of it; the scan has only the plane.
    stereo = rig()
    ct_from_cam = ct_from_cam_example()
    cam_from_ct = frames.invert(ct_from_cam)
    box = trimesh.creation.box(bounds=[[-3.0, -3.0, 40.0], [3.0, 3.0, 45.0]])
    ct_mesh = trimesh.util.concatenate([plane(Z_FRONT), trimesh.Trimesh(box.vertices, box.faces, process=False)])
    ct_scene = SurfaceScene(*to_ct(ct_mesh, ct_from_cam), source="ct")
    scan_scene = SurfaceScene(*to_ct(plane(Z_FRONT), ct_from_cam), source="scan")
    ct_ref = render_reference(ct_scene, cam_from_ct, stereo)
    scan_only = render_reference(scan_scene, cam_from_ct, stereo)
    rgb = render_reference_rgb(scan_scene, ct_ref, cam_from_ct, stereo)
    # Plane pixels the box hides from the right camera: red in the CT reference at the plane's depth.
    shadow = (ct_ref.occlusion_left == Occlusion.OCCLUDED) & (np.abs(ct_ref.depth_left - Z_FRONT) < 1e-6)
    assert shadow.sum() > 500
    assert np.all(scan_only.occlusion_left[shadow] == Occlusion.VALID)  # the scan alone cannot know
    assert np.all(rgb.occlusion_left[shadow] == Occlusion.OCCLUDED)
    # Where the box itself is in view the scan sees the plane behind it: 15+ mm beyond the CT -> blue.
    on_box = np.abs(ct_ref.depth_left - 40.0) < 1e-6
    assert on_box.sum() > 500 and np.all(rgb.occlusion_left[on_box] == Occlusion.NO_REFERENCE)


def test_bad_tolerance_and_size_are_refused():
    stereo, cam_from_ct, ct_scene, scan_scene = _scenes()
    ct_ref = render_reference(ct_scene, cam_from_ct, stereo)
    with pytest.raises(InputError, match="beyond_ct_mm"):
        render_reference_rgb(scan_scene, ct_ref, cam_from_ct, stereo, beyond_ct_mm=0.0)


@pytest.mark.parametrize("gap, kept", [(0.97, True), (1.05, False)])
def test_the_hole_rule_holds_at_its_tolerance_on_oblique_rays(gap, kept):
    # The scan 0.97 mm (within the 1 mm tolerance) or 1.05 mm (beyond it) behind the CT plane
    # along z. The corner rays are 24 degrees off axis, where 0.97 mm of z-depth is 1.06 mm of
    # ray length: a rule comparing ray lengths would drop those pixels.
    stereo = rig()
    ct_from_cam = ct_from_cam_example()
    cam_from_ct = frames.invert(ct_from_cam)
    ct_scene = SurfaceScene(*to_ct(plane(Z_FRONT), ct_from_cam), source="ct")
    scan_scene = SurfaceScene(*to_ct(plane(Z_FRONT + gap), ct_from_cam), source="scan")
    ct_ref = render_reference(ct_scene, cam_from_ct, stereo)
    rgb = render_reference_rgb(scan_scene, ct_ref, cam_from_ct, stereo)
    inside = rgb.occlusion_left != Occlusion.OUTSIDE
    if kept:
        assert np.all(rgb.occlusion_left[inside] == Occlusion.VALID)
        assert np.max(np.abs(rgb.depth_left[inside] - (Z_FRONT + gap))) < 1e-6
    else:
        assert np.all(rgb.occlusion_left[inside] == Occlusion.NO_REFERENCE)


def test_an_inward_wound_scan_is_turned_to_face_the_air():
    """Ground truth: the analytic scan scene (a bumpy ellipsoid and a scan of its cap, both
    wound outward): the same scan with its winding reversed is detected and flipped back."""
    from types import SimpleNamespace

    import scan_analytic as A
    from servct_reg.align.texture import TextureOptions
    from servct_reg.pipeline.scan_stage import faces_like, scan_stage
    from servct_reg.scan.register import RegistrationOptions

    ct_v, ct_t = A.ct_surface(nt=60, nphi=120)
    scan, ct_from_scan, _ = A.scan_of(nt=150, nphi=300, seed=1)
    assert faces_like(scan.transformed(ct_from_scan), ct_v, ct_t)
    assert not faces_like(scan.flipped().transformed(ct_from_scan), ct_v, ct_t)
    geometry = SimpleNamespace(surface=SimpleNamespace(vertices=ct_v, triangles=ct_t))
    stage = scan_stage(scan.flipped(), geometry, RegistrationOptions(), TextureOptions())
    np.testing.assert_array_equal(stage.scan_in_ct.triangles, scan.triangles)

"""The default visibility test ("hybrid": segments cast only where the depth comparison is
ambiguous) against the exact test and against closed-form occlusions.

Ground truth: analytic for the box, step, rod and sphere scenes (ray-box slabs, ray-plane and
ray-sphere intersections and segment-box tests in NumPy, computed here and in tests/analytic.py,
not by the code under test); the exact test (``visibility="exact"``, every segment cast) as
the oracle on the small-preset phantom's true surface and on its CT surface at the true pose.
"""

import numpy as np
import pytest
import trimesh

import analytic
from servct_reg import frames
from servct_reg.errors import InputError
from servct_reg.pipeline.geometry import ct_stage
from servct_reg.reference import Occlusion, ReferenceOptions, render_reference
from servct_reg.render import SurfaceScene

EXACT = ReferenceOptions(visibility="exact")
PLANE_Z = 100.0


def _slab(origin, d, lo, hi):
    """Entry and exit parameters of origin + t d through the box [lo, hi], and the entry axis."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (np.asarray(lo) - origin) / d
        t2 = (np.asarray(hi) - origin) / d
    near, far = np.minimum(t1, t2), np.maximum(t1, t2)
    return near.max(-1), far.min(-1), near.argmax(-1)


def boxes_plane_truth(stereo, boxes, plane_z=PLANE_Z):
    """Occlusion codes (0 valid, 1 occluded, 2 outside, 3 no reference) and depth of every pixel
    centre of both views of axis-aligned boxes ((lo, hi) corners, rectified left camera frame) in
    front of the plane z = plane_z, in closed form. A point is hidden from the other camera when
    its face turns its back on it or the open segment to it crosses a box."""
    w, h = stereo.image_size
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    centres = {"left": (np.zeros(3), stereo.cx1), "right": (np.array([stereo.baseline, 0.0, 0.0]), stereo.cx2)}
    out = {}
    for side, (origin, cx) in centres.items():
        d = np.stack([(u - cx) / stereo.f, (v - stereo.cy) / stereo.f, np.ones_like(u)], axis=-1)
        t = np.full(u.shape, plane_z)  # d has z = 1
        normal = np.broadcast_to([0.0, 0.0, -1.0], d.shape).copy()
        for lo, hi in boxes:
            near, far, axis = _slab(origin, d, lo, hi)
            enter = (near <= far) & (near > 0) & (near < t)
            t = np.where(enter, near, t)
            face = np.zeros(d.shape)
            np.put_along_axis(face, axis[..., None], -np.sign(np.take_along_axis(d, axis[..., None], -1)), -1)
            normal = np.where(enter[..., None], face, normal)
        points = origin + t[..., None] * d
        other, other_cx = centres["right" if side == "left" else "left"]
        rel = points - other
        u_other = other_cx + stereo.f * rel[..., 0] / rel[..., 2]
        outside = (u_other < -0.5) | (u_other >= w - 0.5)
        hidden = np.einsum("...i,...i", normal, -rel) <= 0  # the face turns its back on the other camera
        seg = points - other
        for lo, hi in boxes:
            near, far, _ = _slab(other, seg, lo, hi)
            hidden |= (near < far) & (far > 0) & (near < 1 - 1e-9)
        codes = np.where(hidden, 1, 0).astype(np.uint8)
        codes[outside] = 2
        out[f"occlusion_{side}"], out[f"depth_{side}"] = codes, t
    return out


def outline(codes, depth, px: int = 1):
    """Pixels within ``px`` (along the row or column) of a class change or of a depth jump over
    1 mm: where a sub-pixel shift of an edge changes the answer."""
    edge = np.zeros(codes.shape, bool)
    for axis in (0, 1):
        a = [slice(None)] * 2
        b = [slice(None)] * 2
        a[axis], b[axis] = slice(1, None), slice(None, -1)
        jump = (codes[tuple(a)] != codes[tuple(b)]) | (np.abs(depth[tuple(a)] - depth[tuple(b)]) > 1.0)
        edge[tuple(a)] |= jump
        edge[tuple(b)] |= jump
    grown = edge.copy()
    for _ in range(px):
        grown[1:] |= grown[:-1].copy()
        grown[:-1] |= grown[1:].copy()
        grown[:, 1:] |= grown[:, :-1].copy()
        grown[:, :-1] |= grown[:, 1:].copy()
    return grown


def _render(mesh, options=None):
    ct_from_cam = analytic.ct_from_cam_example()
    scene = SurfaceScene(*analytic.to_ct(mesh, ct_from_cam))
    return render_reference(scene, frames.invert(ct_from_cam), analytic.rig(), options)


def _mesh(boxes, plane_z=PLANE_Z):
    parts = [analytic.plane(plane_z)] + [analytic.box(lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]) for lo, hi in boxes]
    return trimesh.util.concatenate(parts)


# Rectified left camera frame, mm. Boxes are tall in y (past the image) so each row sees the same cut.
SCENES = {
    # an occluder in front of the plane: a red band in the left image, a green one in the right
    "box": [((-5.0, -400.0, 60.0), (5.0, 400.0, 70.0))],
    # steps: plateaus at 85 mm for x < 3 and x > 5 sinking into the plane. The first riser faces
    # the right camera only (green in the right image) and its edge shadows the floor from the
    # left camera; the second faces the left camera only (red in the left image).
    "step": [((-3000.0, -400.0, 85.0), (3.0, 400.0, 110.0)), ((5.0, -400.0, 85.0), (3000.0, 400.0, 110.0))],
    # a thin rod (0.25 mm, about 5 px wide at 50 mm) whose shadow bands are as narrow as the rod
    "rod": [((-0.125, -400.0, 50.0), (0.125, 400.0, 53.0))],
}


@pytest.fixture(scope="module", params=sorted(SCENES))
def scene_refs(request):
    boxes = SCENES[request.param]
    mesh = _mesh(boxes)
    return request.param, _render(mesh), _render(mesh, EXACT), boxes_plane_truth(analytic.rig(), boxes)


def test_hybrid_matches_the_analytic_occlusions_but_at_the_outline(scene_refs):
    name, hybrid, exact, truth = scene_refs
    for side in ("left", "right"):
        expected = truth[f"occlusion_{side}"]
        assert np.count_nonzero(expected == Occlusion.OCCLUDED) > 1000, (name, side)  # a real band in each view
        band = outline(expected, truth[f"depth_{side}"])
        assert band.mean() < 0.05
        for ref in (hybrid, exact):
            codes = getattr(ref, f"occlusion_{side}")
            wrong = codes != expected
            assert not np.any(wrong & ~band), (name, side)
            assert np.count_nonzero(wrong) <= 2 * codes.shape[0], (name, side)  # two pixels per row at most
        # and the hybrid test gives the exact test's answer there too, but for a handful of pixels
        differ = getattr(hybrid, f"occlusion_{side}") != getattr(exact, f"occlusion_{side}")
        assert np.count_nonzero(differ) <= 10, (name, side)


def test_hybrid_leaves_depth_and_disparity_byte_identical(scene_refs):
    _, hybrid, exact, _ = scene_refs
    for key in ("depth_left", "depth_right", "disparity"):
        assert np.array_equal(getattr(hybrid, key), getattr(exact, key), equal_nan=True), key


def test_a_rod_narrower_than_a_pixel_costs_at_most_a_pixel_per_row():
    # The documented limit of the hybrid test: a rod 0.3 px wide and 0.02 mm deep that falls between
    # pixel centres of both images is hit by no ray, so the depth comparison cannot see what the exact
    # segments find: the rod's shadows on the plane, which the plane's disparity (55.45 + 8 px) puts
    # on a column of pixel centres in each image.
    stereo = analytic.rig()
    z, plane_z = 50.0, stereo.f * stereo.baseline / 55.45
    u_rod = 392.5  # between right pixel centres 392 and 393 (and left ones 510 and 511)
    x_mid = (u_rod - stereo.cx2) * z / stereo.f + stereo.baseline
    half = 0.15 * z / stereo.f
    boxes = [((x_mid - half, -400.0, z), (x_mid + half, 400.0, z + 0.02))]
    mesh = _mesh(boxes, plane_z)
    hybrid, exact = _render(mesh), _render(mesh, EXACT)
    truth = boxes_plane_truth(stereo, boxes, plane_z)
    for side in ("left", "right"):
        assert np.all(getattr(exact, f"depth_{side}") > z + 1)  # no ray meets the rod
        shadow = truth[f"occlusion_{side}"] == Occlusion.OCCLUDED
        assert np.all(shadow.sum(axis=1) == 1)  # one pixel per row hidden from the other camera by the rod
        assert np.array_equal(getattr(exact, f"occlusion_{side}"), truth[f"occlusion_{side}"]), side
        missed = getattr(hybrid, f"occlusion_{side}") != truth[f"occlusion_{side}"]
        assert np.all(missed <= shadow) and np.all(missed.sum(axis=1) <= 1), side


def test_sphere_in_front_of_a_plane_is_analytic():
    # Ground truth: tests/analytic.py (ray-sphere, ray-plane, segment-sphere in closed form).
    stereo = analytic.rig()
    centre, radius, plane_z = np.array([3.0, -5.0, 55.0]), 10.0, 100.0
    y_max = 0.5 * (575 - stereo.cy) / stereo.f * plane_z
    quad = [[-600, -600, plane_z], [600, -600, plane_z], [600, y_max, plane_z], [-600, y_max, plane_z]]
    sphere = analytic.sphere_mesh(centre, radius)
    mesh = trimesh.util.concatenate([trimesh.Trimesh(quad, [[0, 2, 1], [0, 3, 2]], process=False), sphere])
    hybrid, exact = _render(mesh), _render(mesh, EXACT)
    oracle = analytic.sphere_plane_truth(stereo, centre, radius, plane_z, y_max)
    for side in ("left", "right"):
        ambiguous = oracle[f"ambiguous_{side}"]
        expected = oracle[f"occlusion_{side}"]
        assert set(np.unique(expected[~ambiguous])) == {0, 1, 2, 3}
        codes = getattr(hybrid, f"occlusion_{side}")
        assert np.array_equal(codes[~ambiguous], expected[~ambiguous]), side
        assert np.count_nonzero(codes != getattr(exact, f"occlusion_{side}")) <= 10, side


def _agreement(scene, cam_from_ct, stereo):
    hybrid = render_reference(scene, cam_from_ct, stereo)
    exact = render_reference(scene, cam_from_ct, stereo, EXACT)
    for key in ("depth_left", "depth_right", "disparity"):
        assert np.array_equal(getattr(hybrid, key), getattr(exact, key), equal_nan=True), key
    differ = [np.count_nonzero(getattr(hybrid, f"occlusion_{s}") != getattr(exact, f"occlusion_{s}"))
              for s in ("left", "right")]
    # The bound (99.99 % of the pixels), and the handful of pixels an occluder narrower
    # than a pixel costs (none at these poses; 26 with the paper's 0.5 mm in place of half the
    # ray tolerance).
    assert max(differ) <= 0.0001 * exact.depth_left.size and max(differ) <= 10, differ
    return exact


def test_hybrid_agrees_with_the_exact_test_on_the_phantoms_true_surface(phantom_expt1):
    truth = phantom_expt1.truth
    frame = truth.frames[0]
    exact = _agreement(frame.surface().scene(), frame.cam_from_ct, truth.stereo)
    assert np.mean(exact.occlusion_left == Occlusion.OCCLUDED) > 0.002  # the view has occlusions to get right


def test_hybrid_agrees_with_the_exact_test_on_the_phantoms_ct_surface(phantom_expt1):
    truth, inputs = phantom_expt1.truth, phantom_expt1.case.frames[0]
    stage = ct_stage(inputs.ct, inputs.segmentation_edits, inputs.marks)
    scene = SurfaceScene(stage.surface.vertices, stage.surface.triangles)
    exact = _agreement(scene, truth.frame(inputs.id).cam_from_ct, truth.stereo)
    assert np.mean(exact.occlusion_left == Occlusion.OCCLUDED) > 0.002


def test_hybrid_is_the_default_and_exact_and_depth_remain():
    assert ReferenceOptions().visibility == "hybrid"
    for value in ("hybrid", "exact", "depth"):
        assert ReferenceOptions(visibility=value).visibility == value
    with pytest.raises(InputError, match="visibility: must be one of 'hybrid', 'exact', 'depth'"):
        ReferenceOptions(visibility="fast")

"""Reference depth, disparity and occlusion maps on analytic scenes (ground truth analytic)."""

import numpy as np
import pytest

import analytic
from servct_reg import frames
from servct_reg.errors import InputError
from servct_reg.reference import (
    Occlusion,
    ReferenceOptions,
    occlusion_from_bgr,
    occlusion_to_bgr,
    render_reference,
)
from servct_reg.render import SurfaceScene

F, B, CX1, CX2, W = analytic.F, analytic.BASELINE, analytic.CX1, analytic.CX2, analytic.SIZE[0]


def _render(mesh, options=None, doffs=True):
    ct_from_cam = analytic.ct_from_cam_example()
    scene = SurfaceScene(*analytic.to_ct(mesh, ct_from_cam))
    return render_reference(scene, frames.invert(ct_from_cam), analytic.rig(doffs), options)


@pytest.fixture(scope="module")
def plane_ref():
    return _render(analytic.plane(80.0))


def test_plane_depth_and_disparity(plane_ref):
    ref = plane_ref
    assert np.abs(ref.depth_left - 80).max() < 1e-4
    assert np.abs(ref.depth_right - 80).max() < 1e-4
    assert np.abs(ref.disparity - (F * B / 80 + CX1 - CX2)).max() < 1e-4


def test_plane_has_no_occlusion_and_yellow_exactly_where_the_match_leaves(plane_ref):
    # Ground truth: analytic. Each pixel centre's plane point, projected into the other
    # camera by its own intrinsics (not through the disparity formula the code uses).
    ref = plane_ref
    z, u = 80.0, np.arange(W, dtype=float)
    x = (u - CX1) * z / F  # left pixel centre -> plane point (left frame)
    u_in_right = CX2 + F * (x - B) / z  # the right camera sits at (B, 0, 0)
    left_yellow = (u_in_right < -0.5) | (u_in_right >= W - 0.5)
    x_r = (u - CX2) * z / F + B  # right pixel centre -> plane point (left frame)
    u_in_left = CX1 + F * x_r / z
    right_yellow = (u_in_left < -0.5) | (u_in_left >= W - 0.5)
    # The yellow strips are as wide as the disparity (76.75 px here), at the left edge of the
    # left image and the right edge of the right one.
    assert 76 <= left_yellow.sum() <= 77 and left_yellow[0] and not left_yellow[-1]
    assert 76 <= right_yellow.sum() <= 77 and right_yellow[-1] and not right_yellow[0]
    for side, yellow in (("left", left_yellow), ("right", right_yellow)):
        expected = np.where(yellow, Occlusion.OUTSIDE, Occlusion.VALID)
        codes = getattr(ref, f"occlusion_{side}")
        assert np.array_equal(codes, np.broadcast_to(expected, codes.shape)), side


# A box (x in [-5, 5], z in [60, 70], tall in y) in front of a plane at z = 100.
BOX = dict(x0=-5.0, x1=5.0, y0=-400.0, y1=400.0, z0=60.0, z1=70.0)


def _box_scene_ref(options=None):
    import trimesh

    mesh = trimesh.util.concatenate([analytic.plane(100.0), analytic.box(**BOX)])
    return _render(mesh, options)


@pytest.fixture(scope="module")
def box_refs():
    # The exact test (every segment cast) and the paper's; the default, hybrid test is checked
    # against both and against closed-form occlusions in test_reference_fast.py.
    return _box_scene_ref(ReferenceOptions(visibility="exact")), _box_scene_ref(ReferenceOptions(visibility="depth"))


def _band(mask_row):
    cols = np.flatnonzero(mask_row)
    assert cols.size and np.all(np.diff(cols) == 1), "band must be one contiguous run"
    return cols.min(), cols.max()


def test_box_occlusion_bands_are_analytic(box_refs):
    exact, _ = box_refs
    zf, x0, x1 = BOX["z0"], BOX["x0"], BOX["x1"]
    # Left image: plane points hidden from the right camera (centre (b, 0, 0)) by the
    # box's front-left edge, yet seen by the left camera past that same edge.
    x_lo = (x0 - B * (1 - zf / 100)) / (zf / 100)  # right ray grazes (x0, zf)
    x_hi = x0 / (zf / 100)  # left ray grazes (x0, zf)
    red_lo, red_hi = CX1 + F * x_lo / 100, CX1 + F * x_hi / 100
    # Right image: plane points seen by the right camera but hidden from the left one.
    g_lo = (x1 - B * (1 - zf / 100)) / (zf / 100)
    g_hi = x1 / (zf / 100)
    green_lo, green_hi = CX2 + F * (g_lo - B) / 100, CX2 + F * (g_hi - B) / 100
    for v in (0, 288, 575):
        lo, hi = _band(exact.occlusion_left[v] == Occlusion.OCCLUDED)
        assert abs(lo - red_lo) <= 1 and abs(hi - red_hi) <= 1
        lo, hi = _band(exact.occlusion_right[v] == Occlusion.OCCLUDED)
        assert abs(lo - green_lo) <= 1 and abs(hi - green_hi) <= 1
    # Measured on the map, against the disparity jump across the occluding edge (the band is
    # what the right camera cannot see between the box's front and the plane):
    # f b (1/z_front - 1/z_plane) = 36.7 px. A sign error in the baseline puts it on the other
    # side of the box, a wrong depth in either view changes its width.
    width = F * B * (1 / zf - 1 / 100)
    box_left_column = CX1 + F * x0 / zf  # where the box's front-left edge appears in the left image
    for v in (0, 288, 575):
        red = np.flatnonzero(exact.occlusion_left[v] == Occlusion.OCCLUDED)
        assert abs(red.size - width) <= 1 and abs(red.max() + 0.5 - box_left_column) <= 1


def test_depth_test_agrees_with_exact_test_except_at_edges(box_refs):
    exact, depth = box_refs
    for side in ("left", "right"):
        a = getattr(exact, f"occlusion_{side}")
        b = getattr(depth, f"occlusion_{side}")
        differ = a != b
        # every disagreement lies within 1 px (along the row) of a class edge of the exact map
        edge = np.zeros_like(differ)
        change = a[:, 1:] != a[:, :-1]
        edge[:, 1:] |= change
        edge[:, :-1] |= change
        near = edge | np.roll(edge, 1, axis=1) | np.roll(edge, -1, axis=1)
        assert not np.any(differ & ~near), side
        assert differ.mean() < 0.01


def test_priority_blue_over_yellow_over_red():
    # A plane that ends at x = -20 mm: left pixels beyond its edge see nothing (blue)
    # even where their match would also leave the right image (yellow).
    import trimesh

    v = [[-20, -500, 80], [500, -500, 80], [500, 500, 80], [-20, 500, 80]]
    ref = _render(trimesh.Trimesh(v, [[0, 2, 1], [0, 3, 2]], process=False))
    edge_col = CX1 + F * -20 / 80  # 110.25
    row = ref.occlusion_left[288]
    assert np.all(row[: int(np.floor(edge_col))] == Occlusion.NO_REFERENCE)
    assert np.all(row[int(np.ceil(edge_col)) :] == Occlusion.VALID)
    assert np.all(np.isnan(ref.disparity[:, :110])) and np.all(np.isfinite(ref.disparity[:, 111:]))


def test_occlusion_colours_round_trip():
    codes = np.array([[0, 1], [2, 3]], dtype=np.uint8)
    left = occlusion_to_bgr(codes, "left")
    right = occlusion_to_bgr(codes, "right")
    assert left.tolist() == [[[0, 0, 0], [0, 0, 255]], [[0, 255, 255], [255, 0, 0]]]
    assert right.tolist() == [[[0, 0, 0], [0, 255, 0]], [[0, 255, 255], [255, 0, 0]]]
    assert np.array_equal(occlusion_from_bgr(left, "left"), codes)
    assert np.array_equal(occlusion_from_bgr(right, "right"), codes)
    with pytest.raises(InputError, match=r"OcclusionL/001.png: pixel \(1, 0\) has colour \(0, 255, 0\)"):
        occlusion_from_bgr(right, "left", source="OcclusionL/001.png")


def test_back_faces_are_no_reference_and_inverted_meshes_are_refused():
    import trimesh

    # A plane at 100 mm (facing the camera) with a square window cut out, and behind the
    # window a patch facing away from the camera (the inside of tissue, seen through the
    # opening where a scan ends).
    front = [[-500, -500, 100], [500, -500, 100], [500, 500, 100], [-500, 500, 100],
             [-10, -10, 100], [10, -10, 100], [10, 10, 100], [-10, 10, 100]]
    # frame around the window: four quads (normals -z)
    quads = [(0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    faces = [f for a, b, c, d in quads for f in ((a, c, b), (a, d, c))]
    inner = np.array(front[4:]) + [0, 0, 20]  # behind the window, facing away (+z)
    verts = np.vstack([front, inner])
    faces += [(8, 9, 10), (8, 10, 11)]
    ref = _render(trimesh.Trimesh(verts, faces, process=False))
    centre = ref.occlusion_left[280:300, 350:370]
    assert np.all(centre == Occlusion.NO_REFERENCE) and np.all(np.isnan(ref.depth_left[280:300, 350:370]))
    assert np.all(ref.occlusion_left[:, 700:] != Occlusion.NO_REFERENCE)
    plane = analytic.plane(80.0)
    with pytest.raises(InputError, match="normals point into the tissue"):
        _render(trimesh.Trimesh(plane.vertices, plane.faces[:, ::-1], process=False))

"""Endoscope shaft axis, tip end, tip face and radius (paper 2.4). Ground truth: analytic metal
cylinders (flat and 30-degree bevelled faces, saturated at 3071 HU, blurred) in an anisotropic,
oblique volume."""

import numpy as np
import pytest

import ct_synthetic as S
from servct_reg.ct.endoscope import EndoscopeOptions, locate_endoscope, read_endoscope_json
from servct_reg.ct.segment import segment
from servct_reg.errors import InputError

SHAPE = (70, 90, 110)
SIGMA = 0.5
RADIUS = 4.0


def angle_deg(u, v):
    return float(np.degrees(np.arccos(np.clip(np.dot(u, v) / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))))


def make_scene(bevel, back_outside=True, tissue_ahead=True, seed=0):
    c = S.centre_of(SHAPE)
    axis = S.DIRECTION @ np.array([0.55, -0.35, 0.76])
    axis /= np.linalg.norm(axis)
    length = 55.0 if back_outside else 22.0
    scope = S.Scope(back=c - length * axis, axis=axis, length=length, radius=RADIUS, bevel_deg=bevel)
    objects = [(scope.sdf, S.METAL)]
    if tissue_ahead:
        objects.append((lambda p: S.sphere_sdf(p, c + 26 * axis, 9.0), S.TISSUE))
    else:  # tissue behind the back end only
        objects.append((lambda p: S.sphere_sdf(p, c - (length + 14) * axis, 8.0), S.TISSUE))
    arr = S.volume(SHAPE, objects, sigma=SIGMA, noise_hu=15, seed=seed)
    return S.ct_volume(arr), scope


@pytest.mark.parametrize("bevel", [0.0, 30.0])
def test_axis_tip_face_and_radius_match_the_analytic_scope(bevel):
    ct, scope = make_scene(bevel)
    seg = segment(ct)
    g = locate_endoscope(ct, seg.endoscope, seg.tissue)
    assert g.tip_rule == "border"  # the shaft leaves the scan at its back
    assert angle_deg(g.axis, scope.axis) < 1.0 and g.axis @ scope.axis > 0
    # The target is one voxel; hold a quarter of the smallest so a half-voxel slip fails.
    assert np.linalg.norm(g.tip_face_centre - scope.face_centre) < 0.25 * S.SPACING.min()
    assert angle_deg(g.tip_face_normal, scope.face_normal) < 1.0
    assert g.bevel_deg == pytest.approx(bevel, abs=1.0)
    assert g.radius_mm == pytest.approx(RADIUS, abs=0.1)
    assert g.level_hu == pytest.approx(0.5 * (S.METAL + S.AIR), abs=60)
    # The toe of the face: the rim point farthest along the axis (any rim point when flat).
    rel = g.tip_point - scope.face_centre
    assert rel @ scope.axis == pytest.approx(RADIUS * np.tan(np.radians(bevel)), abs=0.15)
    assert np.linalg.norm(rel - (rel @ scope.axis) * scope.axis) == pytest.approx(RADIUS, abs=0.15)
    if bevel:
        toe = scope.face_centre + RADIUS * np.tan(np.radians(bevel)) * scope.axis - RADIUS * scope.tilt
        assert np.linalg.norm(g.tip_point - toe) < 0.3


def test_explicit_surface_level_on_a_binary_volume():
    # A given iso-level is used as it is, even on a volume that is only metal or air.
    ct, scope = make_scene(30.0)
    seg = segment(ct)
    flat = ct.with_array(np.where(seg.endoscope, 3000, -1000).astype(np.int16))
    g = locate_endoscope(flat, seg.endoscope, seg.tissue, EndoscopeOptions(surface_level_hu=0.0))
    assert np.linalg.norm(g.tip_face_centre - scope.face_centre) < S.SPACING.max()
    assert angle_deg(g.axis, scope.axis) < 1.0


@pytest.mark.parametrize("bevel", [0.0, 30.0])
def test_mask_only_boundary_sits_inside_by_the_threshold_offset(bevel):
    # No metal-air contrast in the CT values: the segment itself is the field, so the face is
    # the mask's, which the 2885 HU threshold puts inside the blurred metal edge by the
    # analytic iso-offset; along the axis that is offset / cos(bevel) (0.84 and 0.97 mm here).
    ct, scope = make_scene(bevel)
    seg = segment(ct)
    low = ct.with_array(np.where(seg.endoscope, 300, 0).astype(np.int16))
    g = locate_endoscope(low, seg.endoscope, seg.tissue)
    assert np.isnan(g.level_hu)  # the mask branch was taken
    inside = -S.iso_offset(2885.0, S.METAL, SIGMA) / np.cos(np.radians(bevel))
    d = g.tip_face_centre - scope.face_centre
    assert d @ scope.axis == pytest.approx(-inside, abs=0.05)
    assert np.linalg.norm(d - (d @ scope.axis) * scope.axis) < 0.1
    assert angle_deg(g.axis, scope.axis) < 1.0
    # The known shaft diameter removes the offset (measured 0.03 mm).
    known = locate_endoscope(low, seg.endoscope, seg.tissue, EndoscopeOptions(shaft_diameter_mm=2 * RADIUS))
    assert np.linalg.norm(known.tip_face_centre - scope.face_centre) < 0.1


def test_tip_end_by_tissue_and_by_hint():
    # The whole scope inside the scan: the border cannot tell, the tissue near the tip does.
    ct, scope = make_scene(30.0, back_outside=False)
    seg = segment(ct)
    g = locate_endoscope(ct, seg.endoscope, seg.tissue)
    assert g.tip_rule == "tissue" and g.axis @ scope.axis > 0.99
    assert np.linalg.norm(g.tip_face_centre - scope.face_centre) < 0.25 * S.SPACING.min()
    with pytest.raises(InputError, match="tip"):
        locate_endoscope(ct, seg.endoscope, None)
    # A hint near the back end makes the back the "tip": the hint wins.
    g_back = locate_endoscope(ct, seg.endoscope, seg.tissue, EndoscopeOptions(tip_near_mm=tuple(scope.back)))
    assert g_back.tip_rule == "hint" and g_back.axis @ scope.axis < -0.99
    # Tissue only behind the back end: the back is taken for the tip (the rule is the tissue).
    ct2, scope2 = make_scene(0.0, back_outside=False, tissue_ahead=False)
    seg2 = segment(ct2)
    assert locate_endoscope(ct2, seg2.endoscope, seg2.tissue).axis @ scope2.axis < -0.99


def test_scope_across_the_whole_scan_has_no_tip():
    c = S.centre_of(SHAPE)
    axis = S.DIRECTION @ np.array([0.0, 0.0, 1.0])
    scope = S.Scope(back=c - 100 * axis, axis=axis, length=200.0, radius=3.0)
    ball = (lambda p: S.sphere_sdf(p, c + 15 * S.DIRECTION[:, 0], 5.0), S.TISSUE)
    ct = S.ct_volume(S.volume(SHAPE, [(scope.sdf, S.METAL), ball], sigma=SIGMA))
    seg = segment(ct)
    with pytest.raises(InputError, match="both ends"):
        locate_endoscope(ct, seg.endoscope, seg.tissue)


def test_a_blob_is_not_a_shaft():
    c = S.centre_of(SHAPE)
    ball = (lambda p: S.sphere_sdf(p, c + 15 * S.DIRECTION[:, 0], 5.0), S.TISSUE)
    ct = S.ct_volume(S.volume(SHAPE, [(lambda p: S.sphere_sdf(p, c, 5.0), S.METAL), ball], sigma=SIGMA))
    seg = segment(ct)
    with pytest.raises(InputError, match="elongated"):
        locate_endoscope(ct, seg.endoscope, seg.tissue)


def test_geometry_json_round_trip(tmp_path):
    ct, scope = make_scene(30.0)
    seg = segment(ct)
    g = locate_endoscope(ct, seg.endoscope, seg.tissue)
    path = g.write_json(tmp_path / "endoscope.json")
    back = read_endoscope_json(path)
    np.testing.assert_array_equal(back.tip_face_centre, g.tip_face_centre)
    np.testing.assert_array_equal(back.axis, g.axis)
    assert back.radius_mm == g.radius_mm and back.tip_rule == g.tip_rule

"""register_scan against analytic ground truth (tests/scan_analytic.py): a closed bumpy
ellipsoid as the CT surface, a partial noisy denser scan of its top cap a known rigid
transform away."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from scan_analytic import ct_surface, pose_error, random_transform, scan_of
from servct_reg import frames
from servct_reg.errors import InputError
from servct_reg.scan.register import RegistrationOptions, kabsch, read_landmark_pairs, register_scan

FAST = RegistrationOptions(subsample=20_000)


@pytest.fixture(scope="module")
def ct():
    return ct_surface(90, 180)  # ~32 k triangles, ~1.4 mm edges


@pytest.fixture(scope="module")
def scan():
    return scan_of(200, 400, seed=0)  # ~17 k vertices, 0.05 mm noise, holes, a loose fragment


def test_recovers_truth_from_random_initial_errors(ct):
    rng = np.random.default_rng(7)
    base, truth0, _ = scan_of(200, 400, seed=3)
    for _ in range(5):
        start = random_transform(rng, 45.0, 50.0)
        s, truth = base.transformed(start @ truth0), frames.invert(start)
        r = register_scan(s, *ct, FAST)
        rot, shift, rms = pose_error(r.ct_from_scan, truth, s.vertices)
        # noise 0.05 mm over ~17 k points: the fit is good to a few microns
        assert rot < 0.05 and shift < 0.03 and rms < 0.03, (rot, shift, rms)
        assert r.method == "fgr+icp"
        assert r.overlap_fraction > 0.9  # all but the loose fragment and the border
        assert 0.9 < r.fitness <= 1.0 and 0.04 < r.inlier_rmse_mm < 0.07  # the 0.05 mm noise


def test_residuals_nan_outside_the_overlap(ct, scan):
    s, truth, v_true = scan
    r = register_scan(s, *ct, FAST)
    assert r.residual_mm.shape == (s.n_vertices,)
    fragment = np.arange(s.n_vertices) >= s.n_vertices - 900  # the loose fragment, 15 mm off the surface
    assert np.all(np.isnan(r.residual_mm[fragment]))
    on = r.residual_mm[~fragment]
    assert np.mean(np.isfinite(on)) > 0.99
    # the residual is the scan's own noise (0.05 mm), not registration error
    assert 0.04 < np.sqrt(np.nanmean(on**2)) < 0.07
    json.dumps(r.summary())
    assert r.summary()["overlap_fraction"] == pytest.approx(r.overlap_fraction, abs=1e-6)


def test_same_bytes_twice(ct, scan):
    s = scan[0]
    a = register_scan(s, *ct, FAST)
    b = register_scan(s, *ct, FAST)
    assert a.ct_from_scan.tobytes() == b.ct_from_scan.tobytes()
    assert a.residual_mm.tobytes() == b.residual_mm.tobytes()
    assert json.dumps(a.summary()) == json.dumps(b.summary())


def test_ransac_route_and_initial_route(ct, scan):
    s, truth, _ = scan
    r = register_scan(s, *ct, replace(FAST, global_method="ransac"))
    assert r.method == "ransac+icp"
    assert pose_error(r.ct_from_scan, truth, s.vertices)[2] < 0.03
    near = frames.rigid(np.eye(3), [1.5, -1.0, 0.5]) @ truth
    r = register_scan(s, *ct, FAST, initial=near)
    assert r.method == "initial+icp"
    assert pose_error(r.ct_from_scan, truth, s.vertices)[2] < 0.03


def test_refuses_no_overlap(ct):
    # a scan of a different surface (a smooth ellipsoid scaled up) overlaps nowhere
    far, _, _ = scan_of(150, 300, seed=2, bumps=False)
    s = far.transformed(frames.rigid(np.eye(3), [0, 0, 0]))
    from servct_reg.scan.mesh import ScanMesh

    big = ScanMesh(s.vertices * 1.6, s.triangles, vertex_colors=s.vertex_colors, source="far-scan.ply")
    with pytest.raises(InputError, match=r"far-scan.ply: too little overlap with the CT surface: "
                                         r"at best \d+\.\d% of the scan"):
        register_scan(big, *ct, FAST)


def test_refuses_overlap_below_the_threshold(ct, scan):
    with pytest.raises(InputError, match="too little overlap.*< 99%"):
        register_scan(scan[0], *ct, replace(FAST, min_overlap=0.99))


def test_refuses_an_ambiguous_fit():
    # a smooth ellipsoid's cap fits as well turned 180 degrees about its axis
    v, f = ct_surface(90, 180, bumps=False)
    s, _, _ = scan_of(200, 400, seed=1, bumps=False, holes=False, fragment=False)
    with pytest.raises(InputError, match="ambiguous fit.*differ by 1[78]\\d\\.\\d deg"):
        register_scan(s, v, f, FAST)


def test_landmark_route(ct, scan):
    s, truth, v_true = scan
    rng = np.random.default_rng(0)
    idx = rng.choice(s.n_vertices - 900, 4, replace=False)
    ct_pts = v_true[idx] + rng.normal(scale=0.5, size=(4, 3))  # picked by hand: ~0.5 mm error
    r = register_scan(s, *ct, FAST, landmarks=(s.vertices[idx], ct_pts))
    assert r.method == "landmarks+icp" and 0 < r.landmark_fre_mm < 1.5
    assert pose_error(r.ct_from_scan, truth, s.vertices)[2] < 0.03


def test_refuses_landmarks_that_disagree(ct, scan):
    s, truth, v_true = scan
    idx = np.array([10, 4000, 9000, 15000])
    good = v_true[idx]
    swapped = good[[1, 0, 2, 3]]  # two labels swapped
    with pytest.raises(InputError, match="landmark pairs disagree with each other"):
        register_scan(s, *ct, FAST, landmarks=(s.vertices[idx], swapped))
    # consistent with each other but 20 mm away from where the surfaces put them
    shifted = good + np.array([0.0, 20.0, 0.0])
    with pytest.raises(InputError, match="landmarks disagree with the surfaces"):
        register_scan(s, *ct, FAST, landmarks=(s.vertices[idx], shifted))
    with pytest.raises(InputError, match="at least 3"):
        register_scan(s, *ct, FAST, landmarks=(s.vertices[idx[:2]], good[:2]))


def test_kabsch_exact():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(6, 3)) * 20
    t = random_transform(rng, 45, 50)
    np.testing.assert_allclose(kabsch(p, frames.apply(t, p)), t, atol=1e-9)


def _markups(path, points):
    doc = {"markups": [{"type": "Fiducial", "coordinateSystem": "LPS",
                        "controlPoints": [{"label": k, "position": list(map(float, p))} for k, p in points.items()]}]}
    path.write_text(json.dumps(doc))


def test_read_landmark_pairs(tmp_path):
    a = {"A": [1, 2, 3], "B": [4, 5, 6], "C": [7, 8, 10]}
    b = {"C": [0, 0, 1], "A": [0, 0, 2], "B": [0, 0, 3]}
    _markups(tmp_path / "scan.mrk.json", a)
    _markups(tmp_path / "ct.mrk.json", b)
    s, c = read_landmark_pairs(tmp_path / "scan.mrk.json", tmp_path / "ct.mrk.json")
    np.testing.assert_array_equal(s, [[1, 2, 3], [4, 5, 6], [7, 8, 10]])
    np.testing.assert_array_equal(c, [[0, 0, 2], [0, 0, 3], [0, 0, 1]])
    _markups(tmp_path / "ct2.mrk.json", {"A": [0, 0, 2], "B": [0, 0, 3], "D": [0, 0, 1]})
    with pytest.raises(InputError, match=r"scan.mrk.json: landmark\(s\) [cC] have no partner"):
        read_landmark_pairs(tmp_path / "scan.mrk.json", tmp_path / "ct2.mrk.json")


@pytest.mark.parametrize("bad", [dict(voxel_mm=0), dict(global_method="icp"), dict(kernel="cauchy"),
                                 dict(min_overlap=1.5), dict(hypotheses=0), dict(subsample=-1),
                                 dict(threads=0), dict(icp_max_distance_mm=float("nan"))])
def test_options_validated(bad):
    with pytest.raises(InputError, match="RegistrationOptions"):
        RegistrationOptions(**bad)


def test_phantom_scan_to_ct_and_true_surface(phantom_expt2):
    """The small Experiment 2 phantom's scan, registered to the frame's CT surface and to
    its true surface; both against the truth ct_from_scan."""
    from servct_reg.pipeline.geometry import ct_stage
    from servct_reg.scan.io import check_scan_scale, read_scan

    case, truth = phantom_expt2.case, phantom_expt2.truth
    scan = read_scan(case.scan)
    # the OBJ's atlas, looked up at each triangle's first corner, gives the PLY's vertex colour
    # (a vertically flipped atlas would be 0.1 off on average)
    ply = read_scan(case.scan.with_suffix(".ply"))
    np.testing.assert_allclose(ply.vertices, scan.vertices, atol=1e-3)
    t = np.arange(scan.n_triangles)
    looked_up = scan.colour_at(t, np.zeros((len(t), 2)))
    assert np.abs(looked_up - ply.vertex_colors[scan.triangles[:, 0]] / 255.0).mean() < 0.005
    frame = case.frames[0]
    expected = truth.frame(frame.id).ct_from_scan
    stage = ct_stage(frame.ct, frame.segmentation_edits, frame.marks)
    check_scan_scale(scan, stage.surface.vertices)
    true_surface = truth.frame(frame.id).surface()
    on_ct = register_scan(scan, stage.surface.vertices, stage.surface.triangles, FAST)
    on_true = register_scan(scan, true_surface.vertices, true_surface.triangles, FAST)
    rot_t, _, rms_t = pose_error(on_true.ct_from_scan, expected, scan.vertices)
    rot_c, _, rms_c = pose_error(on_ct.ct_from_scan, expected, scan.vertices)
    # The floor (the true surface): the scan's 0.07 mm noise over 51 k vertices, a few microns.
    assert rot_t < 0.02 and rms_t < 0.03, (rot_t, rms_t)
    # The CT surface: its -700 HU level sits a quarter voxel outside the true surface
    # (truth: threshold_offset_mm, 0.27 mm on the small preset), carrying the scan with it.
    offset = max(truth.doc["ct"]["threshold_offset_mm"].values())
    assert rot_c < 0.1 and rms_c < 1.6 * offset, (rot_c, rms_c, offset)
    assert on_ct.overlap_fraction > 0.9 and on_true.overlap_fraction > 0.95

"""The bead correspondence and the board-to-CT fit (paper 2.5): the assignment found
under permutation, a rigid transform, noise and extra CT candidates; a near-symmetric
layout refused; the similarity scale; the chessboard mapped onto the CT board plane."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration_check.ct_beads import Plane
from calibration_check.landmarks import RegistrationOptions, board_on_plane, fit_rigid, register_beads
from calibration_check.object import Bead, CalibrationObject
from servct_reg import frames
from servct_reg.errors import InputError

BEADS = np.array([[-15.0, -12.0, -6.0], [95.0, -10.0, -12.0], [100.0, 62.0, -4.0],
                  [-12.0, 60.0, -16.0], [40.0, -18.0, -9.0], [45.0, 70.0, -20.0]])
NAMES = ["red", "green", "blue", "yellow", "magenta", "cyan"]


def _ct_from_board(seed):
    rng = np.random.default_rng(seed)
    return frames.rigid(Rotation.random(random_state=seed), rng.uniform(-200, 200, 3) + [0, 0, 400])


def _rotation_error_deg(a, b):
    r = a[:3, :3].T @ b[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


@pytest.mark.parametrize("seed", range(5))
def test_correspondence_recovered_under_permutation_noise_and_extra_candidates(seed):
    rng = np.random.default_rng(100 + seed)
    truth = _ct_from_board(seed)
    ct = frames.apply(truth, BEADS) + rng.normal(0, 0.15, BEADS.shape)
    extras = frames.apply(truth, rng.uniform([-20, -20, -25], [100, 70, 0], (2, 3)))  # two spurious spheres
    points = np.vstack([ct, extras])
    perm = rng.permutation(len(points))
    reg = register_beads(BEADS, NAMES, points[perm])
    where = {i: int(s) for i, s in enumerate(np.argsort(perm))}  # original row -> shuffled index
    assert reg.pairs == tuple((NAMES[i], where[i]) for i in range(6))
    assert sorted(reg.unmatched_ct) == sorted([where[6], where[7]])
    assert reg.n_assignments == 8 * 7 * 6 * 5 * 4 * 3
    # The fit: FRE near its expectation sqrt(1 - 2/N) * FLE (0.26 mm here), the pose close to the truth.
    assert 0.08 < reg.fre_mm < 0.45
    assert _rotation_error_deg(reg.ct_from_board, truth) < 0.5
    assert np.linalg.norm(reg.map_to_ct(BEADS.mean(0)) - frames.apply(truth, BEADS.mean(0))) < 0.3
    assert np.sqrt(np.mean(reg.residuals_mm**2)) == pytest.approx(reg.fre_mm, rel=1e-9)
    assert reg.margin > 1.0 and reg.similarity_scale == pytest.approx(1.0, abs=0.01)


def test_exact_fit_and_similarity_scale():
    truth = _ct_from_board(7)
    ct = frames.apply(truth, BEADS * 1.02)  # the photogrammetric scale 2 % short
    reg = register_beads(BEADS, NAMES, ct[::-1])
    assert [j for _, j in reg.pairs] == [5, 4, 3, 2, 1, 0]
    assert reg.similarity_scale == pytest.approx(1.02, abs=1e-9)
    assert reg.similarity_fre_mm < 1e-9 < reg.fre_mm  # the rigid fit cannot absorb a scale
    m, s = fit_rigid(BEADS, frames.apply(truth, BEADS))
    np.testing.assert_allclose(m, truth, atol=1e-9)
    assert s == 1.0


def test_a_wrong_scale_is_named_as_such():
    """The board 14 % too large (a square size of 4.0 mm for 3.5): no rigid fit within 2 mm,
    but the scaled fit is exact, and the refusal says the scale is wrong and by how much."""
    ct = frames.apply(_ct_from_board(3), BEADS * 3.5 / 4.0)
    with pytest.raises(InputError, match=r"ct\.nii\.gz: the board's beads fit the CT only scaled by 0\.8750 "
                                         r"\(RMS 0\.00 mm scaled"):
        register_beads(BEADS, NAMES, ct, source="ct.nii.gz")


def test_missing_ct_bead_leaves_that_bead_unmatched():
    truth = _ct_from_board(3)
    ct = frames.apply(truth, BEADS)[[0, 1, 3, 4, 5]]  # "blue" not found in CT
    reg = register_beads(BEADS, NAMES, ct)
    assert [n for n, _ in reg.pairs] == ["red", "green", "yellow", "magenta", "cyan"]
    assert np.isnan(reg.residuals_mm[2]) and np.nanmax(reg.residuals_mm) < 1e-9
    assert reg.summary()["residuals_mm"]["blue"] is None


def test_symmetric_layout_refused():
    angles = np.radians(np.arange(6) * 60.0)
    hexagon = np.stack([30 * np.cos(angles), 30 * np.sin(angles), np.full(6, -8.0)], axis=1)
    truth = _ct_from_board(1)
    with pytest.raises(InputError, match="ambiguous bead correspondence") as exc:
        register_beads(hexagon, NAMES, frames.apply(truth, hexagon))
    assert "\n" not in str(exc.value)
    # Near-symmetric (each bead 0.2 mm off the hexagon) is refused too; well off it is not.
    rng = np.random.default_rng(0)
    with pytest.raises(InputError, match="ambiguous"):
        register_beads(hexagon + rng.normal(0, 0.2, hexagon.shape), NAMES, frames.apply(truth, hexagon))
    heights = hexagon + np.c_[np.zeros((6, 2)), [0, -5, -10, -3, -12, -7]]
    assert register_beads(heights, NAMES, frames.apply(truth, heights)).margin > 1.0
    # The margin is an option: a layout 0.5 mm from symmetry passes a 0.1 mm margin.
    near = hexagon + rng.normal(0, 0.5, hexagon.shape)
    reg = register_beads(near, NAMES, frames.apply(truth, near), RegistrationOptions(ambiguity_margin_mm=0.1))
    assert 0.1 < reg.margin < 1.0


def test_too_few_or_bad_beads_refused():
    truth = _ct_from_board(2)
    with pytest.raises(InputError, match="at least 3 beads"):
        register_beads(BEADS, NAMES, frames.apply(truth, BEADS[:2]))
    with pytest.raises(InputError, match="at least 3 beads"):
        register_beads(BEADS[:2], NAMES[:2], frames.apply(truth, BEADS))
    with pytest.raises(InputError, match="names"):
        register_beads(BEADS, NAMES[:5], frames.apply(truth, BEADS))
    bad = frames.apply(truth, BEADS)
    bad[2, 1] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        register_beads(BEADS, NAMES, bad)
    with pytest.raises(InputError, match="fits within"):  # six points unrelated to the layout
        register_beads(BEADS, NAMES, np.random.default_rng(1).normal(0, 50, (6, 3)))
    with pytest.raises(InputError, match="assignments"):
        register_beads(BEADS, NAMES, np.random.default_rng(0).normal(0, 50, (20, 3)))


def test_chessboard_mapped_to_the_ct_board_plane():
    obj = CalibrationObject(beads=tuple(Bead(n, (0, 0, 0), tuple(c)) for n, c in zip(NAMES, BEADS)))
    truth = _ct_from_board(4)
    rng = np.random.default_rng(4)
    reg = register_beads(obj.bead_centres(), obj.bead_names, frames.apply(truth, BEADS) + rng.normal(0, 0.1, (6, 3)))
    # The printed face z = 0; its normal out of the face (board -z), towards the beads.
    plane = Plane(normal=-truth[:3, 2], point=truth[:3, 3], rms_mm=0.0)
    check = board_on_plane(reg, obj.corner_points(), plane)
    assert check.rms_mm < 0.15 and check.max_abs_mm < 0.3
    assert np.all(plane.signed_distance(reg.map_to_ct(BEADS)) > 3.0)  # beads on the positive side
    # A board 1 mm behind the face is seen as 1 mm off.
    shifted = board_on_plane(reg, obj.corner_points() + [0, 0, 1.0], plane)
    assert shifted.mean_mm == pytest.approx(-1.0, abs=0.15)

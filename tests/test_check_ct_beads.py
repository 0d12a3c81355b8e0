"""Beads and the board plane in CT (paper 2.5), on an analytic CT of a calibration object.

The scene: a plastic plate with six ceramic beads on plastic posts and a saturated
metal rod (the endoscope's stand-in), placed by a known ``ct_from_board`` in an
oblique, anisotropic, off-origin grid. Each voxel is its box average (the voxels
whose corners disagree on the material are supersampled 5^3), then a Gaussian
point spread, a broad bright streak through one bead (off its centre, so it pulls
an intensity centroid), and white noise. Voxel centres are placed by SimpleITK's
geometry written out here (origin + D @ (spacing * ijk)), independently of the code
under test; a half-voxel slip (0.2-0.4 mm) or an ignored direction matrix fails the
bounds below.
"""

import logging
from dataclasses import dataclass

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage
from scipy.spatial.transform import Rotation

from calibration_check.ct_beads import CTBeadOptions, board_plane, find_ct_beads
from servct_reg.ct.io import from_sitk
from servct_reg.errors import InputError

AIR, PLASTIC, CERAMIC, METAL = -1000.0, 150.0, 2600.0, 3071.0

#: Beads in board mm (z < 0: above the printed face), none symmetric to another.
BEADS_BOARD = np.array([
    [-4.0, -3.0, -6.0],
    [25.0, -4.5, -9.0],
    [27.0, 18.0, -5.0],
    [-5.0, 19.0, -11.0],
    [11.0, -5.5, -7.5],
    [8.0, 21.0, -13.5],
])
DIAMETER = 4.0
PLATE = ((-9.0, 30.0), (-10.0, 25.0), (0.0, 3.0))  # x, y, z ranges (board mm)
POST_RADIUS = 0.9
STREAK_SIGMA, STREAK_OFFSET = 0.8, 1.2
ROD = (np.array([4.0, 6.0, -12.0]), np.array([22.0, 12.0, -19.0]), 2.5)  # ends and radius (board mm)


@dataclass
class Scene:
    image: sitk.Image
    ct_from_board: np.ndarray
    beads_ct: np.ndarray
    streaked: int
    normal_ct: np.ndarray  # out of the printed face, towards the beads
    point_ct: np.ndarray


def _hu_at(q, beads, with_rod, ceramic=CERAMIC):
    """HU of points in board mm (N, 3): metal over ceramic over plastic over air."""
    hu = np.full(len(q), AIR)
    (x0, x1), (y0, y1), (z0, z1) = PLATE
    plate = (q[:, 0] >= x0) & (q[:, 0] <= x1) & (q[:, 1] >= y0) & (q[:, 1] <= y1) & (q[:, 2] >= z0) & (q[:, 2] <= z1)
    hu[plate] = PLASTIC
    for c in beads:
        post = (((q[:, 0] - c[0]) ** 2 + (q[:, 1] - c[1]) ** 2) <= POST_RADIUS**2) & (q[:, 2] >= c[2]) & (q[:, 2] <= 0)
        hu[post] = PLASTIC
    for c in beads:
        hu[np.sum((q - c) ** 2, axis=1) <= (DIAMETER / 2) ** 2] = ceramic
    if with_rod:
        a, b, r = ROD
        ab = b - a
        t = np.clip((q - a) @ ab / (ab @ ab), 0, 1)
        hu[np.sum((q - a - t[:, None] * ab) ** 2, axis=1) <= r * r] = METAL
    return hu


def _make_scene(seed=0, spacing=(0.45, 0.55, 0.8), euler_deg=(20.0, -30.0, 40.0), with_rod=True, streak_hu=900.0,
               noise_hu=20.0, psf_voxels=0.3, beads=BEADS_BOARD, sub=5, ceramic_hu=CERAMIC) -> Scene:
    rng = np.random.default_rng(seed)
    spacing = np.asarray(spacing, dtype=np.float64)
    direction = Rotation.from_euler("zyx", euler_deg, degrees=True).as_matrix()
    rot = Rotation.from_rotvec(rng.normal(size=3) * 0.6).as_matrix()
    ct_from_board = np.eye(4)
    ct_from_board[:3, :3] = rot
    ct_from_board[:3, 3] = [-41.3, 27.9, 133.6]
    beads = np.asarray(beads, dtype=np.float64)

    # The grid: axes along the direction's columns, covering the object with a 4 mm margin.
    (x0, x1), (y0, y1), (z0, z1) = PLATE
    corners = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (-17.0 - 2.5, z1)])
    corners_ct = corners @ rot.T + ct_from_board[:3, 3]
    along = corners_ct @ direction  # coordinates along the grid axes
    lo, hi = along.min(0) - 4.0, along.max(0) + 4.0
    size = np.ceil((hi - lo) / spacing).astype(int) + 1
    origin = direction @ lo + np.array([0.013, -0.021, 0.007])

    def points(ijk):  # SimpleITK's geometry, written out
        # einsum, not matmul: BLAS threads crawl on a busy machine
        return origin + np.einsum("...j,ij->...i", ijk * spacing, direction)

    def board(p):
        return np.einsum("...j,ji->...i", p - ct_from_board[:3, 3], rot)

    # Material at the voxel corners decides which voxels are mixed.
    kc, jc, ic = np.meshgrid(*[np.arange(n + 1) - 0.5 for n in size[::-1]], indexing="ij")
    corner_hu = _hu_at(board(points(np.stack([ic, jc, kc], -1).reshape(-1, 3))), beads, with_rod, ceramic_hu)
    corner_hu = corner_hu.reshape(tuple(size[::-1] + 1))
    lo_c = corner_hu[:-1, :-1, :-1]
    mixed = np.zeros(tuple(size[::-1]), dtype=bool)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                mixed |= corner_hu[dz:dz + size[2], dy:dy + size[1], dx:dx + size[0]] != lo_c
    vol = lo_c.copy()
    # Pure voxels take their corner's material; mixed ones are box-averaged.
    kk, jj, ii = np.nonzero(mixed)
    offs = (np.arange(sub) + 0.5) / sub - 0.5
    oz, oy, ox = np.meshgrid(offs, offs, offs, indexing="ij")
    o = np.stack([ox.ravel(), oy.ravel(), oz.ravel()], 1)
    centres = np.stack([ii, jj, kk], 1).astype(np.float64)
    for start in range(0, len(centres), 4000):
        c = centres[start:start + 4000]
        sp = (c[:, None, :] + o[None]).reshape(-1, 3)
        vol[kk[start:start + 4000], jj[start:start + 4000], ii[start:start + 4000]] = (
            _hu_at(board(points(sp)), beads, with_rod, ceramic_hu).reshape(len(c), -1).mean(axis=1))
    vol = ndimage.gaussian_filter(vol, psf_voxels, mode="nearest")

    # A bright streak: a thin line through bead 0, passing 0.8 mm from its centre.
    beads_ct = beads @ rot.T + ct_from_board[:3, 3]
    streaked = 0
    if streak_hu and len(beads):
        kz, jy, ix = np.meshgrid(*[np.arange(n, dtype=np.float64) for n in size[::-1]], indexing="ij")
        p = points(np.stack([ix, jy, kz], -1))
        line_dir = direction[:, 0] * 0.8 + direction[:, 1] * 0.6
        line_dir /= np.linalg.norm(line_dir)
        off = np.cross(line_dir, direction[:, 2])
        off /= np.linalg.norm(off)
        base = beads_ct[streaked] + STREAK_OFFSET * off
        d = p - base
        perp = d - (d @ line_dir)[..., None] * line_dir
        vol += streak_hu * np.exp(-0.5 * np.sum(perp**2, axis=-1) / STREAK_SIGMA**2)
    vol += noise_hu * rng.standard_normal(vol.shape)
    vol = np.clip(np.rint(vol), -1024, 3071).astype(np.int16)

    image = sitk.GetImageFromArray(vol)
    image.SetOrigin(tuple(float(v) for v in origin))
    image.SetSpacing(tuple(float(v) for v in spacing))
    image.SetDirection(tuple(float(v) for v in direction.ravel()))
    normal = -rot[:, 2]
    return Scene(image, ct_from_board, beads_ct, streaked, normal, ct_from_board[:3, 3].copy())


#: The small phantom's voxel size (about 1 mm), a slightly oblique grid, more noise.
COARSE = dict(spacing=(1.1, 1.1, 1.05), euler_deg=(5.0, 4.0, -6.0), noise_hu=25.0)


def _matched(scene, centres):
    """Distance from each true bead to the nearest found centre, and that centre's index."""
    d = np.linalg.norm(scene.beads_ct[:, None] - np.asarray(centres)[None], axis=2)
    return d.min(axis=1), d.argmin(axis=1)


@pytest.fixture(scope="module")
def scene():
    return _make_scene(seed=1)


@pytest.fixture(scope="module")
def beads(scene):
    return find_ct_beads(scene.image, n_expected=6, diameter_mm=DIAMETER, source="object_ct.nii.gz")


def test_bead_centres_sub_voxel_despite_streak_and_metal(scene, beads):
    assert len(beads) == 6
    err, idx = _matched(scene, beads.centres_mm)
    assert len(set(idx.tolist())) == 6
    clean = np.arange(6) != scene.streaked
    # Voxels 0.45 x 0.55 x 0.8 mm: a half-voxel slip is 0.22-0.4 mm.
    assert err[clean].max() < 0.015, err
    assert err[scene.streaked] < 0.06, err
    # The edge fit alone (before the intensity-model refinement) is close, and the streak
    # pulls the intensity centroid several times further than either.
    edge_err, _ = _matched(scene, beads.edge_centres_mm)
    assert edge_err[clean].max() < 0.03 and edge_err[scene.streaked] < 0.06, edge_err
    centroid_err, _ = _matched(scene, beads.centroids_mm)
    assert centroid_err[scene.streaked] > 2.5 * max(err[scene.streaked], edge_err[scene.streaked])
    assert beads.n_streaked[idx[scene.streaked]] > 3 * np.median(beads.n_streaked[idx[clean]])
    np.testing.assert_allclose(beads.radii_mm, DIAMETER / 2, atol=0.02)
    assert np.all(beads.fit_rms_mm < 0.05)
    # The metal rod was seen and rejected by size.
    assert [r["reason"].split(" (")[0] for r in beads.rejected] == ["too large for a bead"]
    assert 1200 < beads.threshold_hu < 1700  # half way between plastic (150) and ceramic (2600)


def test_same_centres_from_a_ctvolume_and_without_the_diameter(scene, beads):
    same = find_ct_beads(from_sitk(scene.image, "object_ct.nii.gz"), n_expected=6, diameter_mm=DIAMETER)
    np.testing.assert_array_equal(same.centres_mm, beads.centres_mm)
    # Without the diameter the neighbourhoods come from each component's size: nearly the same.
    other = find_ct_beads(scene.image)
    np.testing.assert_allclose(other.centres_mm, beads.centres_mm, atol=0.01)
    summary = beads.summary()
    assert summary["source"] == "object_ct.nii.gz" and len(summary["beads"]) == 6


def test_board_plane_sub_voxel(scene, beads):
    plane = board_plane(scene.image, beads)
    angle = np.degrees(np.arccos(np.clip(plane.normal @ scene.normal_ct, -1, 1)))
    assert angle < 0.02  # the normal points out of the printed face, towards the beads
    assert abs(plane.signed_distance(scene.point_ct)) < 0.02
    assert plane.rms_mm < 0.05
    assert plane.thickness_mm == pytest.approx(PLATE[2][1] - PLATE[2][0], abs=0.05)
    assert plane.plastic_hu == pytest.approx(PLASTIC, abs=20) and plane.air_hu == pytest.approx(AIR, abs=5)
    assert np.all(plane.signed_distance(beads.centres_mm) > 3.0)
    # Without beads given, it finds them itself.
    again = board_plane(scene.image)
    np.testing.assert_allclose(again.normal, plane.normal, atol=1e-12)


def test_coarse_isotropic_voxels():
    """The small phantom's 1.1 mm voxels: a 4 mm bead is under four voxels across."""
    coarse = _make_scene(seed=2, **COARSE)
    found = find_ct_beads(coarse.image, diameter_mm=DIAMETER)
    err, _ = _matched(coarse, found.centres_mm)
    clean = np.arange(6) != coarse.streaked
    assert err[clean].max() < 0.04 and err[coarse.streaked] < 0.12, err
    plane = board_plane(coarse.image, found)
    assert np.degrees(np.arccos(min(1.0, plane.normal @ coarse.normal_ct))) < 0.05
    assert abs(plane.signed_distance(coarse.point_ct)) < 0.05


def test_saturated_beads():
    """Ceramic above the scanner's 3071 HU ceiling: the plateau is clipped, the model clips too."""
    hot = _make_scene(seed=2, ceramic_hu=4500.0, **COARSE)
    found = find_ct_beads(hot.image, diameter_mm=DIAMETER)
    assert np.all(found.peak_hu == 3071)
    err, _ = _matched(hot, found.centres_mm)
    clean = np.arange(6) != hot.streaked
    assert err[clean].max() < 0.04 and err[hot.streaked] < 0.12, err
    np.testing.assert_allclose(found.radii_mm, DIAMETER / 2, atol=0.06)


def test_ct_without_beads_refused():
    plate_only = _make_scene(seed=3, with_rod=False, beads=np.zeros((0, 3)), **COARSE)
    with pytest.raises(InputError, match=r"^object_ct\.nii\.gz: no voxel above 1000 HU") as exc:
        find_ct_beads(plate_only.image, source="object_ct.nii.gz")
    assert "\n" not in str(exc.value)
    metal_only = _make_scene(seed=3, beads=np.zeros((0, 3)), **COARSE)
    with pytest.raises(InputError, match=r"found 0 bead\(s\).*too large") as exc:
        find_ct_beads(metal_only.image, diameter_mm=DIAMETER, source="object_ct.nii.gz")
    assert str(exc.value).startswith("object_ct.nii.gz: ") and "\n" not in str(exc.value)


def test_fewer_than_three_beads_refused(caplog):
    two = _make_scene(seed=4, beads=BEADS_BOARD[:2], streak_hu=0.0, **COARSE)
    with pytest.raises(InputError, match=r"found 2 bead\(s\) in the CT, need at least 3"):
        find_ct_beads(two.image, diameter_mm=DIAMETER, source="object_ct.nii.gz")
    three = _make_scene(seed=4, beads=BEADS_BOARD[:3], streak_hu=0.0, with_rod=False, **COARSE)
    with caplog.at_level(logging.WARNING):
        found = find_ct_beads(three.image, n_expected=6, diameter_mm=DIAMETER)
    assert len(found) == 3 and "found 3 beads in the CT, the object has 6" in caplog.text
    # The wrong diameter rejects every bead, saying so.
    with pytest.raises(InputError, match=r"found 0 bead\(s\).*rejected: 3x wrong diameter\)$"):
        find_ct_beads(three.image, diameter_mm=8.0)


def test_options_checked():
    with pytest.raises(InputError):
        CTBeadOptions(min_diameter_mm=5.0, max_diameter_mm=2.0)
    with pytest.raises(InputError):
        CTBeadOptions(threshold_hu=float("nan"))
    with pytest.raises(InputError, match="SimpleITK image"):
        find_ct_beads(np.zeros((4, 4, 4)))
    image = sitk.Image(8, 8, 8, sitk.sitkInt16)
    with pytest.raises(InputError, match="no voxel above"):
        find_ct_beads(image, source="blank.nii.gz")


def test_ct_beads_register_to_the_board_and_its_corners_lie_on_the_ct_plane(scene, beads):
    """The CT half of the check end to end: beads found, matched to the board's, the
    chessboard mapped into CT onto the printed face found in the same CT."""
    from calibration_check.landmarks import board_on_plane, register_beads

    names = ["red", "green", "blue", "yellow", "magenta", "cyan"]
    reg = register_beads(BEADS_BOARD, names, beads.centres_mm[::-1])
    _, idx = _matched(scene, beads.centres_mm)
    assert reg.pairs == tuple((n, 5 - int(j)) for n, j in zip(names, idx))
    assert reg.fre_mm < 0.02 and reg.margin > 1.0
    assert reg.similarity_scale == pytest.approx(1.0, abs=1e-3)
    corners = np.array([[i * 3.5, j * 3.5, 0.0] for j in range(6) for i in range(9)])
    on_plane = board_on_plane(reg, corners, board_plane(scene.image, beads))
    assert on_plane.rms_mm < 0.02 and on_plane.max_abs_mm < 0.03
    truth = corners @ scene.ct_from_board[:3, :3].T + scene.ct_from_board[:3, 3]
    assert np.abs(on_plane.points_ct - truth).max() < 0.03

"""The surface moved to the half-maximum edge (paper 2.3). Ground truth: analytic blurred
signed-distance volumes (tests/ct_synthetic.py) in an anisotropic (0.5, 0.7, 0.9 mm), oblique,
off-origin geometry, whose true surface is the zero of the distance and whose -700 HU
iso-surface lies ``iso_offset`` outside it."""

import numpy as np
import pytest
from scipy.special import ndtr

import ct_synthetic as S
from servct_reg.ct.marching import marching_cubes_mesh
from servct_reg.ct.surface_refine import HalfMaximumOptions, half_maximum_vertices, measure_blur
from servct_reg.errors import InputError

SHAPE = (40, 52, 64)
VOXEL = S.SPACING.min()
SPACING_ZYX = S.SPACING[::-1]
LEVEL = -700.0
CENTRE = S.centre_of(SHAPE)


def plane_normal():
    n = np.array([0.3, -0.5, 0.8])
    return n / np.linalg.norm(n)


def sphere(radius):
    return lambda p: S.sphere_sdf(p, CENTRE, radius)


def plane(p):
    return (p - CENTRE) @ plane_normal()


def iso_vertices(arr):
    """Full-resolution marching-cubes vertices of the -700 HU iso-surface (array coordinates)."""
    v, _ = marching_cubes_mesh(arr.astype(np.float32), LEVEL, 1)
    return v


def away_from_border(v, margin=6):
    return np.all((v > margin) & (v < np.asarray(SHAPE) - 1 - margin), axis=1)


def signed(sdf, v_zyx):
    """Signed distance (voxels, + outside) of array-coordinate points from the true surface."""
    return sdf(S.ct_volume(np.zeros(SHAPE, np.int16)).zyx_to_physical(v_zyx)) / VOXEL


def anisotropic_volume(sdf, normal, sigma_ijk, noise_hu=0.0, seed=0):
    """A blurred edge whose sigma depends on the surface's direction: an anisotropic Gaussian
    point spread with per-axis sigmas (i, j, k), exact for planes (sigma^2 = sum (D_i . n)^2 s_i^2)."""
    p = S.voxel_centres(SHAPE)
    n = normal(p)
    sigma = np.sqrt(((n @ S.DIRECTION) ** 2) @ (np.asarray(sigma_ijk) ** 2))
    v = S.AIR + (S.TISSUE - S.AIR) * ndtr(-sdf(p) / sigma)
    if noise_hu:
        v += np.random.default_rng(seed).normal(0.0, noise_hu, SHAPE)
    return np.rint(v).astype(np.int16)


@pytest.mark.parametrize("kind", ["sphere", "plane"])
def test_half_maximum_lies_on_the_true_surface(kind):
    # The iso-surface is 0.56 voxel outside (0.28 mm: 0.55 sigma of a 0.5 mm blur); the moved
    # vertices are on the true surface to a few hundredths of a voxel.
    sdf = sphere(11.0) if kind == "sphere" else plane
    arr = S.volume(SHAPE, [(sdf, S.TISSUE)], sigma=0.5)
    v = iso_vertices(arr)
    new, moved, stats = half_maximum_vertices(v, arr, LEVEL, SPACING_ZYX)
    inner = away_from_border(v)
    before, after = signed(sdf, v[inner]), signed(sdf, new[inner])
    expected = S.iso_offset(LEVEL, S.TISSUE, 0.5) / VOXEL
    assert np.median(before) == pytest.approx(expected, abs=0.05)
    assert moved[inner].mean() > 0.99
    assert abs(np.median(after)) < 0.03
    assert np.abs(after).mean() < 0.05 and np.percentile(np.abs(after), 95) < 0.1
    # The figures: every move is inward, by the iso-surface's offset.
    assert stats.moved_fraction == pytest.approx(moved.mean())
    assert -stats.move_median_mm == pytest.approx(np.median(before - after) * VOXEL, abs=0.005)
    assert stats.move_p95_mm < 0 and stats.blur_measured
    assert stats.air_hu == pytest.approx(S.AIR, abs=10) and stats.tissue_hu == pytest.approx(S.TISSUE, abs=10)


def test_anisotropic_blur_is_measured_and_honoured():
    # Thick slices: sigma 0.3 mm across the slice plane, 0.9 mm along k (the array's z).
    # Where the surface faces k the iso-surface is 0.5 mm out, sideways 0.17 mm; the moved
    # vertices are on the true sphere whatever the direction.
    radius = 11.0
    sdf = sphere(radius)
    arr = anisotropic_volume(sdf, lambda p: (p - CENTRE) / np.linalg.norm(p - CENTRE, axis=-1)[..., None],
                             (0.3, 0.3, 0.9))  # fmt: skip
    v = iso_vertices(arr)
    inner = away_from_border(v)
    new, moved, stats = half_maximum_vertices(v, arr, LEVEL, SPACING_ZYX)
    before, after = signed(sdf, v[inner]), signed(sdf, new[inner])
    cos_k = np.abs((S.ct_volume(arr).zyx_to_physical(v[inner]) - CENTRE) @ S.DIRECTION[:, 2]) / radius
    facing_k, sideways = cos_k > 0.9, cos_k < 0.3
    assert np.median(before[facing_k]) > 0.9 and np.median(before[sideways]) < 0.5
    assert moved[inner].mean() > 0.99
    assert abs(np.median(after[facing_k])) < 0.03 and abs(np.median(after[sideways])) < 0.04
    assert np.abs(after).mean() < 0.05
    # The measured blur: largest along the array's z (the k axis), about twice the others
    # through the trilinear sampling (three times in the scanner).
    z, y, x = stats.blur_mm
    assert z > 1.6 * max(y, x)
    # A blur given instead of measured gives the same surface.
    given, _, stats_given = half_maximum_vertices(v, arr, LEVEL, SPACING_ZYX,
                                                  options=HalfMaximumOptions(blur_mm=stats.blur_mm))  # fmt: skip
    assert not stats_given.blur_measured
    assert np.abs(signed(sdf, given[inner])).mean() < 0.05


def test_noise_like_the_phantom_scanner():
    # 18 HU noise (the phantom's), 0.5 mm blur: nearly every vertex moves, and the surface is
    # on the truth to a few hundredths of a voxel (the iso-surface: 0.56 voxel out).
    sdf = sphere(11.0)
    arr = S.volume(SHAPE, [(sdf, S.TISSUE)], sigma=0.5, noise_hu=18.0, seed=4)
    v = iso_vertices(arr)
    inner = away_from_border(v)
    new, moved, stats = half_maximum_vertices(v, arr, LEVEL, SPACING_ZYX)
    after = signed(sdf, new[inner])
    assert moved[inner].mean() > 0.97
    assert abs(np.median(after)) < 0.04 and np.abs(after).mean() < 0.06
    assert np.percentile(np.abs(after), 99) < 0.25
    assert stats.noise_hu == pytest.approx(18.0, rel=0.15)


def test_thin_plate_is_left_where_it_was():
    # A 0.8 mm plate under a 0.5 mm blur peaks at 58 % of the contrast: no tissue plateau, so its
    # half-maximum is not its edge. Its vertices stay (the sphere beside it still moves).
    n = plane_normal()
    e1 = np.cross(n, S.DIRECTION[:, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    plate_centre = CENTRE + 6.0 * S.DIRECTION[:, 0]
    ball_centre = CENTRE - 9.0 * S.DIRECTION[:, 0]

    def plate(p):
        rel = p - plate_centre
        return np.maximum.reduce([np.abs(rel @ n) - 0.4, np.abs(rel @ e1) - 6.0, np.abs(rel @ e2) - 6.0])

    arr = S.volume(SHAPE, [(plate, S.TISSUE), (lambda p: S.sphere_sdf(p, ball_centre, 5.0), S.TISSUE)], sigma=0.5)
    v = iso_vertices(arr)
    p = S.ct_volume(arr).zyx_to_physical(v)
    rel = p - plate_centre
    on_plate = (np.abs(rel @ n) < 2.0) & (np.abs(rel @ e1) < 5.0) & (np.abs(rel @ e2) < 5.0)
    on_ball = np.linalg.norm(p - ball_centre, axis=1) < 7.0
    assert on_plate.sum() > 500 and on_ball.sum() > 500
    new, moved, stats = half_maximum_vertices(v, arr, LEVEL, SPACING_ZYX)
    assert moved[on_plate].mean() < 0.01
    before = np.abs(plate(p[on_plate]))
    after = np.abs(plate(S.ct_volume(arr).zyx_to_physical(new[on_plate])))
    assert np.all(after <= before + 1e-9)  # not made worse
    assert moved[on_ball].mean() > 0.98
    assert stats.left["no_plateau"] + stats.left["low_contrast"] + stats.left["not_monotone"] >= on_plate.sum()


def test_narrow_gap_between_two_surfaces_is_left():
    # Two balls 1 mm apart (less than the profile's reach): in the gap the profile rises again
    # on its way out (or has no air plateau); those vertices stay, the far sides move.
    a, b = CENTRE - 6.5 * S.DIRECTION[:, 0], CENTRE + 6.5 * S.DIRECTION[:, 0]
    objects = [(lambda p: S.sphere_sdf(p, a, 6.0), S.TISSUE), (lambda p: S.sphere_sdf(p, b, 6.0), S.TISSUE)]
    arr = S.volume(SHAPE, objects, sigma=0.5)
    v = iso_vertices(arr)
    p = S.ct_volume(arr).zyx_to_physical(v)
    along = (p - CENTRE) @ S.DIRECTION[:, 0]
    across = np.linalg.norm(p - CENTRE - along[:, None] * S.DIRECTION[:, 0], axis=1)
    in_gap = (np.abs(along) < 1.0) & (across < 1.5)
    far = np.abs(along) > 8.0
    assert in_gap.sum() > 20
    _, moved, stats = half_maximum_vertices(v, arr, LEVEL, SPACING_ZYX)
    assert not moved[in_gap].any()
    assert moved[far].mean() > 0.99
    assert stats.left["not_monotone"] + stats.left["no_plateau"] >= in_gap.sum()


def test_vertices_next_to_mask_overruled_voxels_stay():
    sdf = sphere(11.0)
    arr = S.volume(SHAPE, [(sdf, S.TISSUE)], sigma=0.5)
    v = iso_vertices(arr)
    skip = np.zeros(SHAPE, bool)
    skip[:, :, 40:] = True  # as if a mask had replaced these voxels
    new, moved, stats = half_maximum_vertices(v, arr, LEVEL, SPACING_ZYX, skip=skip)
    near = v[:, 2] > 40 - 3  # within the margin (2 voxels) of a profile sample at the vertex
    far = v[:, 2] < 40 - 6
    assert not moved[near].any()
    np.testing.assert_array_equal(new[~moved], v[~moved])
    assert moved[far & away_from_border(v)].mean() > 0.99
    assert stats.left["mask_overruled"] >= near.sum()


def test_blur_measured_on_a_sphere():
    # The width seen through trilinear sampling: a little above the true 0.5 mm.
    arr = S.volume(SHAPE, [(sphere(11.0), S.TISSUE)], sigma=0.5)
    v = iso_vertices(arr)
    blur, air, tissue = measure_blur(v, arr.astype(np.float32), LEVEL, SPACING_ZYX)
    assert np.all((blur > 0.5) & (blur < 0.7))
    assert air == pytest.approx(S.AIR, abs=5) and tissue == pytest.approx(S.TISSUE, abs=5)


def test_a_move_that_would_turn_a_triangle_over_is_not_made():
    # A sliver from two vertices left alone (next to overruled voxels) to a third a little
    # outside the iso-plane: its 0.38 mm move inward would turn the triangle over. Given the
    # triangles, that vertex stays; the vertices of an ordinary triangle still move.
    arr = S.volume(SHAPE, [(plane, S.TISSUE)], sigma=0.5)
    n = plane_normal()
    t1 = S.DIRECTION[:, 0] - (S.DIRECTION[:, 0] @ n) * n
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    p0 = CENTRE + S.iso_offset(LEVEL, S.TISSUE, 0.5) * n
    points = [p0 + 8 * t1, p0 + 10 * t1, p0 - 6 * t1 + 0.05 * t2 + 0.1 * n,
              p0 - 6 * t2, p0 - 6 * t2 - t1, p0 - 6 * t2 - 0.5 * t1 + t2]  # fmt: skip
    v = S.ct_volume(arr).physical_to_zyx(np.array(points))
    tri = np.array([[0, 1, 2], [3, 4, 5]])
    skip = np.zeros(SHAPE, bool)
    skip[:, :, 40:] = True  # the first two vertices lie in it
    options = HalfMaximumOptions(blur_mm=0.6)  # too few vertices to measure the blur on

    def turned_over(before, after):
        def normals(q):
            t = (q * SPACING_ZYX)[tri]
            return np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])

        return np.einsum("ij,ij->i", normals(before), normals(after)) < 0

    free, moved_free, _ = half_maximum_vertices(v, arr, LEVEL, SPACING_ZYX, skip=skip, options=options)
    np.testing.assert_array_equal(moved_free, [False, False, True, True, True, True])
    assert turned_over(v, free).tolist() == [True, False]
    new, moved, stats = half_maximum_vertices(v, arr, LEVEL, SPACING_ZYX, skip=skip, options=options, triangles=tri)
    np.testing.assert_array_equal(moved, [False, False, False, True, True, True])
    assert not turned_over(v, new).any()
    np.testing.assert_array_equal(new[2], v[2])
    assert stats.left["would_fold"] == 1 and stats.left["mask_overruled"] == 2
    assert np.abs(signed(plane, new[3:])).max() < 0.05  # the others on the true plane


@pytest.mark.parametrize("field, value", [("blur_mm", -1.0), ("blur_mm", (0.5, 0.5)), ("plateau_sigmas", 0.5),
                                          ("step_sigmas", 2.0), ("max_move_voxels", 0.0),
                                          ("skip_margin_voxels", -1)])  # fmt: skip
def test_bad_options_are_refused_when_made(field, value):
    with pytest.raises(InputError, match=field):
        HalfMaximumOptions(**{field: value})

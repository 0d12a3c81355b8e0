"""The tissue-surface field with the segmentation's edits placed sub-voxel (paper 2.3).

Ground truth: analytic scenes in the oblique, anisotropic (0.5, 0.7, 0.9 mm), off-origin
geometry of ``ct_synthetic``: a 0.2 mm plate tilted obliquely, blurred like the phantom's CT
(the voxel's extent along the normal as a box plus a 0.3-voxel point spread, as a Gaussian)
so that its peak stays below -700 HU, with 18 HU noise, painted as a user would (a stroke 1.8
voxels thick, 0.35 voxel off the plate's centre); a ball painted in air (a filled cavity) or
cut out of tissue (a removal); an unedited tissue sphere. Surfaces are skimage's marching
cubes at -700 HU mapped through the CT geometry; "voxel" is the geometric-mean voxel size.
"""

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.special import ndtr
from skimage.measure import marching_cubes

import ct_synthetic as S
from servct_reg.ct.edited_field import EditedFieldOptions, closure_half_width, edited_field
from servct_reg.ct.surface import masked_field
from servct_reg.errors import InputError

LEVEL = -700.0
INSIDE, OUTSIDE = LEVEL + 300.0, LEVEL - 740.0  # the typical air / tissue contrast mirrored, as the callers do
SPACING_ZYX = S.SPACING[::-1]
VOXEL = float(np.prod(S.SPACING) ** (1.0 / 3.0))
SHAPE = (48, 56, 64)
THICKNESS = 0.2
PLATE_RADIUS = 9.0
NORMAL_IJK = np.array([0.64, 0.57, -0.52]) / np.linalg.norm([0.64, 0.57, -0.52])


def to_lps(zyx):
    return S.ORIGIN + (np.asarray(zyx)[:, ::-1] * S.SPACING) @ S.DIRECTION.T


def to_zyx(lps):
    ijk = np.linalg.solve(S.DIRECTION * S.SPACING, np.asarray(lps, dtype=np.float64) - S.ORIGIN)
    return ijk[::-1]


def mesh(field):
    v, tri, _, _ = marching_cubes(field, LEVEL)
    return to_lps(v), tri


@pytest.fixture(scope="module")
def plate():
    """The painted plate: CT, mask, centre and (LPS) normal."""
    n = S.DIRECTION @ NORMAL_IJK
    c = S.centre_of(SHAPE) + np.array([0.13, -0.21, 0.07])  # off the voxel lattice
    p = S.voxel_centres(SHAPE)
    s = (p - c) @ n
    radial = np.linalg.norm((p - c) - s[..., None] * n, axis=-1)
    box = float(np.sqrt(np.sum(NORMAL_IJK**2 * S.SPACING**2)))  # the voxel's extent along the normal
    sigma = np.sqrt(box * box / 12.0 + (0.3 * box) ** 2)
    occupancy = (ndtr((THICKNESS / 2 - s) / sigma) - ndtr((-THICKNESS / 2 - s) / sigma)) * ndtr(
        (PLATE_RADIUS - radial) / sigma
    )
    assert S.AIR + occupancy.max() * (S.TISSUE - S.AIR) < LEVEL  # the plate itself is below the threshold
    v = S.AIR + occupancy * (S.TISSUE - S.AIR) + np.random.default_rng(1).normal(0.0, 18.0, SHAPE)
    v = np.clip(np.rint(v), -1024, 3071).astype(np.int16)
    stroke = (np.abs(s - 0.35 * VOXEL) < 0.9 * VOXEL) & (radial < PLATE_RADIUS + 0.5 * VOXEL)
    return v, (v > LEVEL) | stroke, c, n


def face_errors(vertices, triangles, c, n):
    """Distances (voxels) of points spread over the mesh from the true plate faces over the
    painted area (away from the rim): (front = the +n side, back)."""
    pts = S.mesh_sample_points(vertices, triangles)
    s = (pts - c) @ n
    radial = np.linalg.norm((pts - c) - s[:, None] * n, axis=1)
    inner = radial < PLATE_RADIUS - 2 * VOXEL
    return (s[inner & (s > 0)] - THICKNESS / 2) / VOXEL, (-s[inner & (s < 0)] - THICKNESS / 2) / VOXEL


def see_through(vertices, triangles, c, n, tilt_deg=0.0):
    """Fraction of rays (along the normal, or tilted) over the painted area that cross the mesh
    fewer than twice (through a hole)."""
    scene = o3d.t.geometry.RaycastingScene()
    origin = vertices.mean(axis=0)
    scene.add_triangles((vertices - origin).astype(np.float32), triangles.astype(np.uint32))
    a = np.cross(n, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    d = np.cos(np.radians(tilt_deg)) * n + np.sin(np.radians(tilt_deg)) * a
    u = np.arange(-PLATE_RADIUS, PLATE_RADIUS, 0.05)
    uu, vv = (g.ravel() for g in np.meshgrid(u, u))
    keep = np.hypot(uu, vv) < PLATE_RADIUS - 2 * VOXEL
    hits = c + uu[keep, None] * a + vv[keep, None] * b
    rays = np.hstack([hits - 6.0 * d - origin, np.tile(d, (len(hits), 1))]).astype(np.float32)
    return float(np.mean(scene.count_intersections(o3d.core.Tensor(rays)).numpy() < 2))


def test_masked_field_puts_the_painted_plate_at_the_brush(plate):
    v, mask, c, n = plate
    front, back = face_errors(*mesh(masked_field(v, mask, LEVEL, INSIDE, OUTSIDE)), c, n)
    # The brush's faces, half its thickness out and offset with it: ~1.1 voxels on the front.
    assert np.median(front) > 0.8


def test_symmetric_sheet_faces_sit_the_closure_half_width_from_the_ridge(plate):
    v, mask, c, n = plate
    vertices, triangles = mesh(edited_field(v, mask, LEVEL, INSIDE, OUTSIDE, SPACING_ZYX))
    front, back = face_errors(vertices, triangles, c, n)
    n_zyx = NORMAL_IJK[::-1]
    expected = (1.05 * closure_half_width(n_zyx, SPACING_ZYX) - THICKNESS / 2) / VOXEL  # ~0.53 voxel
    for face in (front, back):  # centred on the plate whatever the stroke's offset, at the closure width
        assert abs(np.median(face) - expected) < 0.08
        assert np.percentile(np.abs(face), 95) < expected + 0.15
    assert np.median(front) < 0.65  # masked_field: ~1.1
    assert see_through(vertices, triangles, c, n) == 0.0
    assert see_through(vertices, triangles, c, n, tilt_deg=35.0) == 0.0


def test_front_face_lies_on_the_true_face_and_the_sheet_is_closed(plate):
    v, mask, c, n = plate
    camera = to_zyx(c + 60.0 * n)
    vertices, triangles = mesh(edited_field(v, mask, LEVEL, INSIDE, OUTSIDE, SPACING_ZYX, front_zyx=camera))
    front, back = face_errors(vertices, triangles, c, n)
    assert abs(np.median(front)) < 0.1
    assert np.percentile(np.abs(front), 95) < 0.3
    assert np.median(back) > 0.8  # the band closure needs lies behind
    assert see_through(vertices, triangles, c, n) == 0.0
    assert see_through(vertices, triangles, c, n, tilt_deg=35.0) == 0.0
    # Tunnel-free (the default with a front): the plate is one closed surface of genus 0.
    pieces = trimesh.Trimesh(vertices, triangles, process=True).split(only_watertight=False)
    sheet = max(pieces, key=lambda m: len(m.faces))
    assert sheet.is_watertight and sheet.euler_number == 2


def test_a_stroke_without_a_ridge_stays_the_brush():
    # A stroke painted in air where the CT shows nothing: no ridge above the noise, so the
    # smoothed brush, not a sheet at the closure width.
    n = S.DIRECTION @ NORMAL_IJK
    c = S.centre_of(SHAPE)
    p = S.voxel_centres(SHAPE)
    s = (p - c) @ n
    radial = np.linalg.norm((p - c) - s[..., None] * n, axis=-1)
    v = np.clip(np.rint(S.AIR + np.random.default_rng(2).normal(0.0, 18.0, SHAPE)), -1024, 3071).astype(np.int16)
    mask = (np.abs(s) < 0.9 * VOXEL) & (radial < PLATE_RADIUS)
    vertices, triangles = mesh(edited_field(v, mask, LEVEL, INSIDE, OUTSIDE, SPACING_ZYX))
    pts = S.mesh_sample_points(vertices, triangles)
    ps = (pts - c) @ n
    inner = np.linalg.norm((pts - c) - ps[:, None] * n, axis=1) < PLATE_RADIUS - 2 * VOXEL
    assert np.median(np.abs(ps[inner])) / VOXEL == pytest.approx(0.9, abs=0.2)
    assert see_through(vertices, triangles, c, n) == 0.0


@pytest.fixture(scope="module")
def balls():
    """A ball painted in air (forced in), a ball cut out of a tissue block (forced out) and an
    unedited tissue sphere, in one CT."""
    c = S.centre_of(SHAPE)

    def at(i, j, k):  # mm along the volume's axes from its centre
        return c + S.DIRECTION @ np.array([i, j, k], dtype=np.float64)

    fill, fill_r = at(-9.0, 0.0, 1.0), 4.8
    cut, cut_r = at(7.0, -0.5, 0.5), 4.3
    sphere, sphere_r = at(-8.0, 12.0, -2.0), 3.6
    p = S.voxel_centres(SHAPE)

    def block_sdf(q):  # a cube of 16 mm round the cut
        d = np.abs((q - at(7.0, 0.0, 0.0)) @ S.DIRECTION) - 8.0
        return np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(d.max(axis=-1), 0.0)

    objects = [(lambda q: S.sphere_sdf(q, sphere, sphere_r), S.TISSUE), (block_sdf, S.TISSUE)]
    v = S.volume(SHAPE, objects, sigma=0.35, noise_hu=18.0, seed=3)
    mask = ((v > LEVEL) | (S.sphere_sdf(p, fill, fill_r) < 0)) & (S.sphere_sdf(p, cut, cut_r) >= 0)
    return v, mask, {"fill": (fill, fill_r), "cut": (cut, cut_r), "sphere": (sphere, sphere_r)}


def radial_errors(field, centre, radius):
    vertices, triangles = mesh(field)
    pts = S.mesh_sample_points(vertices, triangles)
    r = np.linalg.norm(pts - centre, axis=1)
    return (r[np.abs(r - radius) < 1.0] - radius) / VOXEL


@pytest.mark.parametrize("kind", ["fill", "cut"])
def test_mask_boundary_is_anti_aliased(balls, kind):
    v, mask, where = balls
    centre, radius = where[kind]
    edited = radial_errors(edited_field(v, mask, LEVEL, INSIDE, OUTSIDE, SPACING_ZYX), centre, radius)
    hard = radial_errors(masked_field(v, mask, LEVEL, INSIDE, OUTSIDE), centre, radius)
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    assert rms(hard) > 0.15  # the staircase of the voxel mask
    assert rms(edited) < 0.7 * rms(hard)  # ~0.5 (fill), ~0.63 (cut)
    assert abs(np.mean(edited)) < 0.05  # smoothing's shrinking of a curved boundary undone


def test_unedited_surface_does_not_move(balls):
    v, mask, where = balls
    edited = edited_field(v, mask, LEVEL, INSIDE, OUTSIDE, SPACING_ZYX)
    hard = masked_field(v, mask, LEVEL, INSIDE, OUTSIDE)
    centre, radius = where["sphere"]
    e, h = mesh(edited), mesh(hard)
    near_e = np.linalg.norm(e[0] - centre, axis=1) < radius + 2.0
    near_h = np.linalg.norm(h[0] - centre, axis=1) < radius + 2.0
    assert near_h.sum() > 500
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles((h[0] - centre).astype(np.float32), h[1].astype(np.uint32))
    d = scene.compute_distance(o3d.core.Tensor((e[0][near_e] - centre).astype(np.float32))).numpy()
    assert d.max() / VOXEL < 0.05
    # Away from the edits the field is the CT itself.
    p = S.voxel_centres(SHAPE)
    far = np.linalg.norm(p - centre, axis=-1) < radius + 2.0
    assert np.array_equal(edited[far], v[far].astype(np.float32))


@pytest.mark.parametrize("normal", [(0.95, 0.25, 0.15), (0.8, 0.5, 0.3), (0.6, 0.6, 0.5)])
def test_closure_half_width_closes_a_tent_sheet_and_half_of_it_does_not(normal):
    # The measured minimum: a tent field of a plane at that half-width has no see-through
    # hole in marching cubes; at half of it, holes open.
    n = np.asarray(normal) / np.linalg.norm(normal)
    spacing = np.array([0.9, 0.7, 0.5])
    grid = np.stack(np.meshgrid(*[np.arange(24) * h for h in spacing], indexing="ij"), axis=-1)
    centre = grid.mean(axis=(0, 1, 2))
    s = (grid - centre) @ n + 0.37
    w = float(closure_half_width(n, spacing))
    for scale, closed in ((1.05, True), (0.5, False)):
        v, tri, _, _ = marching_cubes(scale * w - np.abs(s), 0.0, spacing=tuple(spacing))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles((v - centre).astype(np.float32), tri.astype(np.uint32))
        a = np.cross(n, [0.3, 0.5, 0.8])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        u = np.arange(-4.0, 4.0, 0.05)
        uu, vv = (g.ravel() for g in np.meshgrid(u, u))
        rays = np.hstack([uu[:, None] * a + vv[:, None] * b - 5.0 * n, np.tile(n, (len(uu), 1))])
        missed = scene.count_intersections(o3d.core.Tensor(rays.astype(np.float32))).numpy() < 2
        assert (missed.mean() == 0.0) == closed
    p = np.sort(np.abs(n) * spacing)
    assert closure_half_width(n, spacing, tunnel_free=True) == pytest.approx(0.52 * p.sum())
    assert w == pytest.approx(0.51 * (p[2] + p[1]))


def test_no_mask_and_bad_inputs():
    v = np.full((6, 7, 8), -1000, np.int16)
    out = edited_field(v, None, LEVEL, INSIDE, OUTSIDE, SPACING_ZYX)
    assert out.dtype == np.float32 and np.array_equal(out, v)
    with pytest.raises(InputError, match="mask"):
        edited_field(v, np.zeros((6, 7, 9), bool), LEVEL, INSIDE, OUTSIDE, SPACING_ZYX)
    with pytest.raises(InputError, match="spacing"):
        edited_field(v, np.zeros(v.shape, bool), LEVEL, INSIDE, OUTSIDE, (1.0, 0.0, 1.0))
    with pytest.raises(InputError, match="either side"):
        edited_field(v, np.zeros(v.shape, bool), LEVEL, OUTSIDE, INSIDE, SPACING_ZYX)
    with pytest.raises(InputError, match="ridge_snr"):
        EditedFieldOptions(ridge_snr=0.0)
    with pytest.raises(InputError, match="tunnel_free"):
        EditedFieldOptions(tunnel_free="yes")

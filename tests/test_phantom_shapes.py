"""Unit tests of the phantom's geometry: signed distances, meshing, grids, endoscope.

Ground truth is analytic throughout (spheres, ellipsoids, brute-force distances,
SimpleITK's own index-to-physical mapping).
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation
from scipy.special import ndtr
from skimage.measure import marching_cubes

from servct_reg import frames
from servct_reg.phantom.anatomy import make_anatomy
from servct_reg.phantom.ct import CTModel, to_image
from servct_reg.phantom.endoscope import Endoscope, place_endoscope
from servct_reg.phantom.shapes import Ellipsoid, Sheet, Tube
from servct_reg.phantom.surface import Grid, mesh_distance_field, sheet_mesh


def oblique_grid(size=(70, 60, 50), spacing=(0.9, 1.1, 1.3)):
    direction = Rotation.from_rotvec([0.2, -0.15, 0.3]).as_matrix()
    return Grid(np.array([-31.7, -40.2, -25.9]), direction, np.asarray(spacing, dtype=float), size)


def test_ellipsoid_distance_is_zero_on_the_surface_with_unit_gradient():
    # Analytic: points r * (cos, sin) parametrisation lie on the surface.
    rot = Rotation.from_rotvec([0.3, 0.5, -0.2]).as_matrix()
    ell = Ellipsoid(np.array([5.0, -3.0, 2.0]), np.array([20.0, 8.0, 13.0]), rot)
    u = np.random.default_rng(0).normal(size=(500, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    surface = ell.centre + (u * ell.radii) @ rot.T
    assert np.abs(ell.distance(surface)).max() < 1e-9
    # Unit gradient on the surface: +-eps along the normal changes d by +-eps.
    normal = ((surface - ell.centre) @ rot / ell.radii**2) @ rot.T
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    eps = 1e-4
    grad = (ell.distance(surface + eps * normal) - ell.distance(surface - eps * normal)) / (2 * eps)
    assert np.allclose(grad, 1.0, atol=1e-4)
    assert np.all(ell.distance(ell.centre[None]) < 0) and ell.distance(ell.centre[None] + 100.0)[0] > 0


def test_tube_distance_matches_brute_force_within_its_reach():
    t = np.linspace(0, 1, 120)
    path = np.stack([30 * np.sin(5 * t), 12 * np.cos(3 * t), 70 * t], axis=1)
    tube = Tube(path, 9.0, reach=8.0)
    p = np.random.default_rng(1).uniform(path.min(0) - 25, path.max(0) + 25, (20000, 3))
    a, ab = path[:-1], np.diff(path, axis=0)
    ap = p[:, None] - a[None]
    s = np.clip(np.einsum("nmk,mk->nm", ap, ab) / np.einsum("mk,mk->m", ab, ab), 0, 1)
    exact = np.linalg.norm(ap - s[..., None] * ab, axis=2).min(axis=1) - 9.0
    assert np.abs(tube.distance(p) - np.minimum(exact, 8.0)).max() < 1e-9


def test_blockwise_marching_cubes_meshes_a_sphere_in_an_oblique_grid():
    # Analytic: every vertex of a sphere's mesh lies on the sphere; normals point out.
    grid = oblique_grid(size=(90, 90, 90), spacing=(0.5, 0.5, 0.5))
    centre = grid.points([[45, 44, 46]])[0]

    def distance(p):
        return np.linalg.norm(p - centre, axis=1) - 15.0

    vertices, triangles = mesh_distance_field(distance, grid, block=16)
    assert np.abs(np.linalg.norm(vertices - centre, axis=1) - 15.0).max() < 0.02
    mesh = trimesh.Trimesh(vertices, triangles, process=False)
    assert mesh.is_watertight  # blocks are welded without gaps
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * 15.0**3, rel=0.005)  # positive: outward normals


def test_skipping_far_samples_does_not_change_the_mesh():
    # Reference: plain marching cubes on every sample of the same grid.
    grid = oblique_grid(size=(64, 64, 64), spacing=(0.6, 0.6, 0.6))
    ell = Ellipsoid(grid.points([[30, 33, 31]])[0], np.array([14.0, 9.0, 11.0]),
                    Rotation.from_rotvec([0.4, 0.1, -0.3]).as_matrix())
    vertices, triangles = mesh_distance_field(ell.distance, grid, block=16)
    values = ell.distance(grid.block_points(np.zeros(3, dtype=int), np.asarray(grid.size))).reshape(grid.size)
    v_ref, f_ref, _, _ = marching_cubes(values, 0.0, allow_degenerate=False)
    reference = grid.points(v_ref)
    assert len(triangles) == len(f_ref) and len(vertices) == len(reference)
    # Same vertices up to skimage's float32 output (1e-5 index units).
    from scipy.spatial import cKDTree

    gap, _ = cKDTree(reference).query(vertices)
    assert gap.max() < 1e-4


def test_sheet_mesh_is_a_closed_shell_of_the_true_thickness():
    sheet = Sheet(centre=np.zeros(3), radius=80.0, axis=np.array([0.0, 1.0, 0.0]), e1=np.array([1.0, 0.0, 0.0]),
                  e2=np.array([0.0, 0.0, 1.0]), half_angles=(0.15, 0.1), thickness=(0.1, 0.35))
    vertices, triangles = sheet_mesh(sheet, 20, 80)
    mesh = trimesh.Trimesh(vertices, triangles, process=False)
    assert mesh.is_watertight and mesh.volume > 0
    # Its volume is the integral of the thickness over the patch (analytic, thin-shell limit).
    t1, t2 = np.meshgrid(np.linspace(-1, 1, 401) * 0.15, np.linspace(-1, 1, 401) * 0.1)
    inside = np.hypot(t1 / 0.15, t2 / 0.1) <= 1
    cell = (0.3 / 400) * (0.2 / 400) * 80.0**2
    expected = np.sum(sheet.thickness_at(t1, t2)[inside]) * cell
    assert mesh.volume == pytest.approx(expected, rel=0.03)
    s, t, edge = sheet.mid_distance(sheet.point(np.zeros(1), np.zeros(1), 0.05))
    assert s[0] == pytest.approx(0.05) and edge[0] > 0


def test_grid_points_agree_with_simpleitk_for_an_oblique_volume():
    # Ground truth: SimpleITK's index-to-physical mapping of the same geometry.
    grid = oblique_grid()
    image = to_image(np.zeros(grid.size[::-1], dtype=np.int16), grid)
    index = np.array([[0, 0, 0], [69, 0, 0], [0, 59, 0], [0, 0, 49], [12.25, 33.5, 7.75]])
    expected = np.array([image.TransformContinuousIndexToPhysicalPoint(tuple(map(float, i))) for i in index])
    assert np.abs(grid.points(index) - expected).max() < 1e-9
    block = grid.block_points(np.array([3, 4, 5]), np.array([2, 3, 4])).reshape(2, 3, 4, 3)
    assert np.allclose(block[1, 2, 3], image.TransformIndexToPhysicalPoint((4, 6, 8)))


def test_occupancy_of_a_flat_wall_is_the_gaussian_partial_volume():
    # The cavity wall's anterior surface far from the cavity is (nearly) flat:
    # the occupancy at signed distance d must be Phi(-d / sigma).
    anatomy = make_anatomy(1, 0)
    sigma = CTModel().sigma_mm((1.1, 1.1, 1.05))
    top = anatomy.wall.shape
    x, z = 95.0, 0.0  # beside the cavity, outside the organs' boxes
    y_surface = top.top_y + top.curvature[0] * x**2 + top.curvature[1] * z**2
    d = np.linspace(-2.0, 2.0, 21)
    slope = np.array([2 * top.curvature[0] * x, -1.0, 2 * top.curvature[1] * z])
    normal = slope / np.linalg.norm(slope)  # points out of the tissue (up)
    points = anatomy.to_ct(np.array([x, y_surface, z]) + d[:, None] * normal)
    occ, _ = anatomy.occupancy(points, sigma)
    assert np.allclose(occ, ndtr(-d / sigma), atol=2e-3)


def test_endoscope_pinholes_sit_inside_the_shaft_behind_the_pupils():
    scope = Endoscope(30.0, pinhole_offset_mm=3.2)
    ct_from_cam = frames.rigid(Rotation.from_rotvec([0.4, -1.0, 0.3]), [10.0, -50.0, -240.0])
    right = np.array([5.5, 0.04, -0.06])
    pose = place_endoscope(scope, right, ct_from_cam)
    assert np.allclose(pose.pinholes[0], ct_from_cam[:3, 3])
    assert np.allclose(pose.pinholes[1], frames.apply(ct_from_cam, right))
    assert np.allclose(pose.pupils - pose.pinholes, 3.2 * pose.axis)
    view = ct_from_cam[:3, 2]
    assert np.degrees(np.arccos(pose.axis @ view)) == pytest.approx(30.0)
    assert np.allclose(pose.face_normal, view)
    # Pinholes are inside the metal, the pupils on its face (distance ~ 0).
    assert np.all(pose.distance(pose.pinholes) < -2.0)
    assert np.all(np.abs(pose.distance(pose.pupils)) < 0.05)
    flat = place_endoscope(Endoscope(0.0), right, ct_from_cam)
    assert np.allclose(flat.axis, view)


def test_box_gauss_profile_is_the_voxel_integral_of_the_blurred_edge():
    # Analytic: F(x) = mean over the box of Phi((x - u) / s), by quadrature.
    from servct_reg.phantom.response import box_gauss_fraction, threshold_depth, voxel_response

    box, psf = 0.78, 0.234
    x = np.linspace(-1.5, 1.5, 61)
    u = np.linspace(-box / 2, box / 2, 4001)
    quadrature = ndtr((x[:, None] - u[None]) / psf).mean(axis=1)
    assert np.abs(box_gauss_fraction(x, box, psf) - quadrature).max() < 1e-4
    # Limits: no box -> Gaussian edge; tiny blur -> linear ramp over the voxel.
    assert np.allclose(box_gauss_fraction(x, 0.0, psf), ndtr(x / psf))
    ramp = np.clip(0.5 + x / 1.0, 0, 1)
    assert np.abs(box_gauss_fraction(x, 1.0, 1e-4) - ramp).max() < 1e-3
    # A voxel's extent along an axis normal is that axis' spacing.
    response = voxel_response(np.eye(3), (0.42, 0.42, 0.78), 0.3)
    assert np.allclose(response.box, [0.42, 0.42, 0.78]) and np.allclose(response.psf, [0.126, 0.126, 0.234])
    d = threshold_depth(0.3, box, psf)
    assert box_gauss_fraction(-d, box, psf) == pytest.approx(0.3, abs=1e-9) and d > 0

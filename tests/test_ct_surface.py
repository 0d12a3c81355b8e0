"""Tissue surface meshes in CT millimetres (paper 2.3). Ground truth: analytic spheres and plates
in an anisotropic (0.5, 0.7, 0.9 mm), oblique, off-origin volume. The default surface is the
true one (the blurred edge's half-maximum); ``edge="threshold"`` is the -700 HU iso-surface,
``iso_offset`` outside it."""

import numpy as np
import pytest
import trimesh

import ct_synthetic as S
from servct_reg.ct.segment import SegmentationOptions, segment
from servct_reg.ct.surface import SurfaceOptions, extract_surface, surface_from_segmentation
from servct_reg.errors import InputError
from servct_reg.render import SurfaceScene

SHAPE = (64, 84, 100)
SIGMA = 0.5
R = 13.0
VOXEL = S.SPACING.min()


@pytest.fixture(scope="module")
def sphere_ct():
    c = S.centre_of(SHAPE)
    arr = S.volume(SHAPE, [(lambda p: S.sphere_sdf(p, c, R), S.TISSUE)], sigma=SIGMA, noise_hu=10, seed=5)
    return S.ct_volume(arr), c


def radial_errors(surface, centre, level=-700.0):
    """Signed distance of points spread over the triangles from the analytic sphere: the true one
    for the default (half-maximum) edge, the ``level`` iso-surface for the threshold edge."""
    r = R + (S.iso_offset(level, S.TISSUE, SIGMA) if surface.edge == "threshold" else 0.0)
    pts = S.mesh_sample_points(surface.vertices, surface.triangles)
    return np.linalg.norm(pts - centre, axis=1) - r


@pytest.mark.parametrize("edge", ["half_maximum", "threshold"])
@pytest.mark.parametrize("step", [1, 2])
def test_sphere_surface_lies_on_the_true_or_the_iso_surface(sphere_ct, step, edge):
    ct, c = sphere_ct
    seg = segment(ct, SegmentationOptions(require_endoscope=False))
    surface = surface_from_segmentation(ct, seg, SurfaceOptions(step_size=step, target_triangles=None, edge=edge))
    assert surface.edge == edge
    # Step 2: coarse, with full-resolution patches at most at the poles (a one-voxel summit).
    assert surface.route in (("coarse", "hybrid") if step == 2 else ("full",))
    if step == 2:
        assert surface.fine_fraction < 0.05
    else:
        assert surface.fine_fraction == 1.0
    err = radial_errors(surface, c)
    assert np.abs(err).mean() < 0.1 * VOXEL
    assert np.abs(err).max() < 0.5 * VOXEL
    if edge == "half_maximum":  # moved by the iso-offset (0.28 mm), not left on the iso-surface
        assert surface.edge_moved_fraction > 0.99
        assert -surface.edge_move_median_mm == pytest.approx(S.iso_offset(-700, S.TISSUE, SIGMA), abs=0.05)
    # Outward (into the air) orientation, checked against the analytic normal.
    tri = surface.vertices[surface.triangles]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.mean(np.einsum("ij,ij->i", n, tri.mean(1) - c) > 0) > 0.999
    assert surface.outward_fraction > 0.999
    assert surface.distance_mean_mm < 0.05
    # A closed sphere: watertight and of Euler characteristic 2.
    mesh = trimesh.Trimesh(surface.vertices, surface.triangles, process=True)
    assert mesh.is_watertight and mesh.euler_number == 2 and mesh.volume > 0


def test_threshold_and_half_maximum_edges_share_the_mesh_and_its_meshing_figures(sphere_ct):
    # The edge rule moves the final vertices and nothing else: same triangles, and the distance
    # figures (to the full-resolution iso-surface) are measured before the move.
    ct, c = sphere_ct
    opts = dict(target_triangles=5000)
    half = extract_surface(ct, None, -700.0, SurfaceOptions(**opts))
    iso = extract_surface(ct, None, -700.0, SurfaceOptions(edge="threshold", **opts))
    assert half.edge == "half_maximum" and iso.edge == "threshold"
    np.testing.assert_array_equal(half.triangles, iso.triangles)
    for name in ("distance_mean_mm", "distance_p99_mm", "distance_max_mm"):
        assert getattr(half, name) == getattr(iso, name)
    move = np.linalg.norm(half.vertices - iso.vertices, axis=1)  # all inward
    assert -half.edge_move_median_mm == pytest.approx(np.median(move[move > 0]), abs=1e-9)
    assert -half.edge_move_median_mm == pytest.approx(S.iso_offset(-700, S.TISSUE, SIGMA), abs=0.05)
    assert half.edge_moved_fraction > 0.99 and iso.edge_moved_fraction == 0.0
    summary = half.summary()
    assert len(summary["edge_blur_mm"]) == 3 and np.all(np.array(summary["edge_blur_mm"]) > SIGMA)
    assert sum(summary["edge_left"].values()) == round((1 - half.edge_moved_fraction) * len(half.vertices))
    assert iso.summary()["edge_blur_mm"] == [] and np.isnan(iso.edge_move_median_mm)
    with pytest.raises(InputError, match="edge"):
        SurfaceOptions(edge="midpoint")


def test_decimation_meets_the_target_and_keeps_the_accuracy(sphere_ct):
    ct, c = sphere_ct
    seg = segment(ct, SegmentationOptions(require_endoscope=False))
    full = surface_from_segmentation(ct, seg, SurfaceOptions(target_triangles=None))
    small = surface_from_segmentation(ct, seg, SurfaceOptions(target_triangles=1500))
    assert full.n_triangles > 3000 and 1400 <= small.n_triangles <= 1500
    err = radial_errors(small, c)
    assert np.abs(err).mean() < 0.1 * VOXEL and np.abs(err).max() < VOXEL
    assert small.outward_fraction > 0.999


def test_left_handed_direction_keeps_outward_orientation():
    # A direction matrix with determinant -1 (a mirrored axis) is legal in ITK; the triangle
    # winding must follow so that normals still point into the air.
    direction = S.DIRECTION @ np.diag([1.0, -1.0, 1.0])
    c = S.centre_of(SHAPE, direction=direction)
    arr = S.volume(SHAPE, [(lambda p: S.sphere_sdf(p, c, R), S.TISSUE)], sigma=SIGMA, direction=direction)
    ct = S.ct_volume(arr, direction=direction)
    surface = extract_surface(ct, None, -700.0, SurfaceOptions(target_triangles=None))
    tri = surface.vertices[surface.triangles]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.mean(np.einsum("ij,ij->i", n, tri.mean(1) - c) > 0) > 0.999
    assert np.abs(radial_errors(surface, c)).mean() < 0.1 * VOXEL


def test_thin_plates_take_the_full_resolution_route(sphere_ct):
    # Plates about one voxel thick, lying on grid planes k = 20 and k = 27: whatever the
    # parity of the step-2 grid, one of them falls between its samples. The check must see
    # it and mesh at full resolution, with both plates in the mesh.
    ct0, _ = sphere_ct
    n = S.DIRECTION[:, 2]
    e1, e2 = S.DIRECTION[:, 0], S.DIRECTION[:, 1]
    mid = (np.array(SHAPE[::-1]) - 1) / 2
    centres = [S.ORIGIN + S.DIRECTION @ (S.SPACING * [mid[0], mid[1], k]) for k in (20, 27)]

    def plate(centre):
        def sdf(p):
            rel = p - centre
            return np.maximum.reduce([np.abs(rel @ n) - 0.25, np.abs(rel @ e1) - 12, np.abs(rel @ e2) - 12])

        return sdf

    arr = S.volume(SHAPE, [(plate(c), S.TISSUE) for c in centres], sigma=0.3)
    ct = S.ct_volume(arr)
    assert np.count_nonzero((arr > -700).any(axis=(1, 2))) == 2  # one voxel layer each
    surface = extract_surface(ct, None, -700.0, SurfaceOptions(target_triangles=None, min_piece_diameter_mm=0))
    assert surface.route == "full" and surface.coarse_missed > 20
    for c in centres:
        on_plate = np.abs((surface.vertices - c) @ n) < S.SPACING[2]
        assert on_plate.sum() > 2000  # both faces of a 24 x 24 mm plate
    # A sphere alone stays on the fast route (no false alarm).
    assert extract_surface(ct0, None, -700.0, SurfaceOptions(target_triangles=None)).route in ("coarse", "hybrid")


@pytest.mark.parametrize("quantised", [False, True])
def test_thin_fin_gets_a_watertight_full_resolution_patch(sphere_ct, quantised):
    # A one-voxel oblique fin on the sphere: the step-2 grid would perforate it. The hybrid
    # route meshes it at full resolution and welds the patch into the coarse mesh: closed,
    # consistently oriented, with the topology and (within a voxel) the shape of the
    # full-resolution mesh. With the HU quantised (CT files store whole numbers; here steps
    # of 50, so that many samples land on the level) marching cubes puts several vertices
    # at each sample equal to the level: they are welded and the mesh still closes.
    _, c = sphere_ct
    n = S.DIRECTION @ np.array([0.35, 0.2, 1.0])
    n /= np.linalg.norm(n)
    e1 = np.cross(n, S.DIRECTION[:, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)

    def fin(p):
        rel = p - c
        return np.maximum.reduce([np.abs(rel @ n) - 0.3, np.abs(rel @ e1) - 6.0, np.abs(rel @ e2 - R) - 6.0])

    objects = [(lambda p: np.minimum(S.sphere_sdf(p, c, R), fin(p)), S.TISSUE)]
    arr = S.volume(SHAPE, objects, sigma=0.35, noise_hu=10, seed=2)
    if quantised:
        arr = np.round(arr / 50.0) * 50.0
        assert np.count_nonzero(arr == -700.0) > 100
    ct = S.ct_volume(arr)
    opts = dict(target_triangles=None, min_piece_diameter_mm=0)
    hybrid = extract_surface(ct, None, -700.0, SurfaceOptions(**opts))
    full = extract_surface(ct, None, -700.0, SurfaceOptions(step_size=1, **opts))
    assert hybrid.route == "hybrid" and hybrid.fine_fraction > 0
    assert hybrid.marching_cubes_triangles < 0.7 * full.marching_cubes_triangles  # the saving
    mh = trimesh.Trimesh(hybrid.vertices, hybrid.triangles, process=True)
    mf = trimesh.Trimesh(full.vertices, full.triangles, process=True)
    assert mh.is_watertight and mh.is_winding_consistent
    assert mh.euler_number == mf.euler_number
    assert hybrid.outward_fraction > 0.995
    assert hybrid.distance_max_mm < S.SPACING.max() and hybrid.distance_mean_mm < 0.1 * VOXEL
    assert mh.volume == pytest.approx(mf.volume, rel=0.01)


def test_mask_overrules_the_threshold(sphere_ct):
    # Voxels removed by the mask carry no surface even though the CT is above the level there;
    # voxels added by it do, half-way between voxel centres.
    ct, c = sphere_ct
    p = S.voxel_centres(SHAPE)
    u = S.DIRECTION @ np.array([1.0, 0, 0])
    mask = (ct.array > -700) & ((p - c) @ u < 5.0)  # a planar cut through the sphere
    add = np.zeros(SHAPE, bool)
    add[2:6, 2:12, 2:12] = True
    surface = extract_surface(ct, mask | add, -700.0, SurfaceOptions(target_triangles=None, min_piece_diameter_mm=0))
    s = (surface.vertices - c) @ u
    assert s.max() < 5.0 + VOXEL  # nothing beyond the cut
    cut = np.abs(s - 5.0) < 0.2 * VOXEL
    assert cut.sum() > 50  # the cut is a closed face of the mesh
    # The cut's voxels are the mask's, not the CT's: the edge rule leaves the cut alone and
    # moves the sphere away from it onto the true sphere.
    assert surface.edge_left["mask_overruled"] > cut.sum()
    r = np.linalg.norm(surface.vertices - c, axis=1)
    ball = (s < 5.0 - 3.0) & (np.abs(r - R) < 1.5)
    assert ball.sum() > 1000 and np.abs(r[ball] - R).mean() < 0.1 * VOXEL
    # The added box's face: mid-way between voxels, anti-aliased (within 0.1 voxel: its other faces
    # are 4 voxels away); with the hard mask values, exactly there.
    box_z = surface.vertices @ S.DIRECTION[:, 2] - S.ORIGIN @ S.DIRECTION[:, 2]
    assert np.min(np.abs(box_z - 5.5 * S.SPACING[2])) < 0.1 * S.SPACING[2]
    hard = extract_surface(ct, mask | add, -700.0, SurfaceOptions(target_triangles=None, min_piece_diameter_mm=0,
                                                                  edits="mask"))
    box_z = hard.vertices @ S.DIRECTION[:, 2] - S.ORIGIN @ S.DIRECTION[:, 2]
    assert np.min(np.abs(box_z - 5.5 * S.SPACING[2])) < 1e-6


def test_written_mesh_reads_back_and_renders(sphere_ct, tmp_path):
    ct, c = sphere_ct
    surface = extract_surface(ct, None, -700.0, SurfaceOptions(target_triangles=2000))
    for suffix in (".ply", ".stl", ".obj"):
        path = surface.write(tmp_path / f"surface{suffix}")
        mesh = trimesh.load(path, force="mesh", process=True)
        assert abs(mesh.area - surface.to_trimesh().area) < 1e-3 * mesh.area
    with pytest.raises(InputError, match="exists"):
        surface.write(tmp_path / "surface.ply")
    with pytest.raises(InputError, match="must end"):
        surface.write(tmp_path / "surface.vtk")
    scene = SurfaceScene.from_file(tmp_path / "surface.ply")
    hits = scene.cast(c[None] + [[0, 0, 60.0]], np.array([[0, 0, -1.0]]))
    assert hits.t[0] == pytest.approx(60.0 - R, abs=0.05)  # the true surface (the default edge)


def test_nothing_to_mesh_is_an_input_error():
    ct = S.ct_volume(np.full((10, 12, 14), -1000, np.int16), source="air.nii.gz")
    with pytest.raises(InputError, match="air.nii.gz: nothing above -700"):
        extract_surface(ct, None, -700.0)
    with pytest.raises(InputError, match="step_size"):
        SurfaceOptions(step_size=3).validate()


def test_triangles_next_to_overruled_voxels_are_approximate(sphere_ct):
    """Analytic sphere with a slab of the mask removed by hand (an edit): exactly the triangles
    within a voxel of the voxels the mask overruled are flagged, none elsewhere."""
    ct, c = sphere_ct
    seg = segment(ct, SegmentationOptions(require_endoscope=False))
    mask = seg.tissue.copy()
    zyx = ct.physical_to_zyx(c)
    cut = int(round(zyx[0])) + 8
    mask[cut:] = False  # a cap of the sphere removed
    surface = extract_surface(ct, mask, -700.0, SurfaceOptions(target_triangles=None))
    flagged = surface.approximate_triangles
    assert flagged is not None and flagged.shape == (surface.n_triangles,)
    v = ct.physical_to_zyx(surface.vertices)[surface.triangles]  # (F, 3, 3) zyx
    # Overruled voxels: the removed cap's tissue, planes z >= cut; one voxel of reach.
    near_cut = np.any(v[..., 0] >= cut - 1.5, axis=1)
    far = np.all(v[..., 0] < cut - 2.5, axis=1)
    assert flagged[far].sum() == 0
    assert flagged.sum() > 0 and np.mean(flagged[near_cut]) > 0.95
    plain = extract_surface(ct, None, -700.0, SurfaceOptions(target_triangles=None))
    assert plain.approximate_triangles.mean() < 0.01  # the whole sphere at its half-maximum edge
    iso = extract_surface(ct, None, -700.0, SurfaceOptions(target_triangles=None, edge="threshold"))
    assert iso.approximate_triangles.all()

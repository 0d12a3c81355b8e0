"""The phantom's textured structured-light scan (Experiment 2, paper sections 2.1 and 2.6).

All tests use the shared small-preset Experiment 2 case (tests/conftest.py, frame 009:
the bare kidney), whose scan is written at 0.7 mm. Distances to the true surface are
measured here with Open3D's own closest-point queries on the truth's no-fascia surface
file, not with the ray casting that made the scan.
"""

import numpy as np
import open3d as o3d
import open3d.core as o3c
import pytest
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from servct_reg import frames, pngio
from servct_reg.errors import InputError
from servct_reg.phantom.anatomy import make_anatomy
from servct_reg.phantom.generate import PhantomOptions, _rng
from servct_reg.phantom.materials import Material
from servct_reg.phantom.scan import SCAN_OBJ, SCAN_PLY, SCAN_TEXTURE, ScanOptions, simulate_scan, write_scan
from servct_reg.phantom.surface import TrueSurface
from servct_reg.phantom.texture import surface_albedo
from servct_reg.scan.mesh import ScanMesh

NOISE_MM = ScanOptions().noise_mm


def _load_obj(path) -> ScanMesh:
    """The OBJ through trimesh (with its MTL and PNG), as any user would read it."""
    mesh = trimesh.load(path, process=False, force="mesh")
    uv = np.asarray(mesh.visual.uv, dtype=np.float64)
    image = np.asarray(mesh.visual.material.image.convert("RGB"), dtype=np.uint8)
    faces = np.asarray(mesh.faces)
    return ScanMesh(np.asarray(mesh.vertices), faces, uv[faces], image, source=str(path))


class _Truth:
    """The truth's scan block, the scan read from the case, and the true surface it was made of."""

    def __init__(self, case):
        truth = case.truth
        self.block = truth.scan
        self.frame = truth.frames[0]
        self.scan_dir = case.result.case_path.parent / "scan"
        self.scan = _load_obj(self.scan_dir / SCAN_OBJ)
        self.surface = TrueSurface.read_ply(truth.root / self.block["surface"])
        self.in_ct = frames.apply(self.frame.ct_from_scan, self.scan.vertices)
        scene = o3d.t.geometry.RaycastingScene()
        self.origin = self.surface.vertices.mean(axis=0)
        scene.add_triangles(o3c.Tensor((self.surface.vertices - self.origin).astype(np.float32)),
                            o3c.Tensor(self.surface.triangles.astype(np.uint32)))
        self.o3d_scene = scene
        closest = scene.compute_closest_points(o3c.Tensor((self.in_ct - self.origin).astype(np.float32)))
        self.nearest_triangle = closest["primitive_ids"].numpy().astype(np.int64)
        self.distance = np.linalg.norm(closest["points"].numpy() + self.origin - self.in_ct, axis=1)
        v = self.surface.vertices[self.surface.triangles]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        self.face_normals = n / np.linalg.norm(n, axis=1, keepdims=True)
        anatomy = make_anatomy(2, 0)
        self.anatomy = anatomy
        self.towards_scanner = -anatomy.ct_from_anatomy[:3, 1]


@pytest.fixture(scope="module")
def scan(phantom_expt2):
    return _Truth(phantom_expt2)


def test_experiment_switch_and_case_file(phantom_expt1, phantom_expt2):
    """Truth: the case files and truth.json. Experiment 1 has no scan, Experiment 2 one named by case.toml."""
    assert PhantomOptions(experiment=1).with_scan is False and PhantomOptions(experiment=2).with_scan is True
    assert PhantomOptions(experiment=2, scan=False).with_scan is False
    with pytest.raises(InputError, match="--scan"):
        PhantomOptions(experiment=2, scan="yes")
    assert phantom_expt1.case.scan is None and phantom_expt1.truth.scan is None
    assert not (phantom_expt1.result.case_path.parent / "scan").exists()
    assert all(f.ct_from_scan is None for f in phantom_expt1.truth.frames)
    case_dir = phantom_expt2.result.case_path.parent
    assert phantom_expt2.case.scan == case_dir / "scan" / "scan.obj"
    assert "[scan]\nmesh = \"scan/scan.obj\"" in phantom_expt2.result.case_path.read_text()
    for name in ("scan.obj", "scan.mtl", "scan_texture.png", "scan.ply"):
        assert (case_dir / "scan" / name).is_file()
    # The truth's transform is a rigid one, far from the identity (the scanner's own frame).
    ct_from_scan = phantom_expt2.truth.frames[0].ct_from_scan
    frames.validate_rigid(ct_from_scan)
    assert np.allclose(ct_from_scan, np.asarray(phantom_expt2.truth.scan["ct_from_scan"]))


def test_vertices_lie_on_the_true_surface(scan):
    """Truth: ct_from_scan and the no-fascia true surface; distances by Open3D's closest points."""
    on = scan.distance < 1.0
    # Loose fragments are the only vertices far off the surface: few, but present.
    assert 0.001 < 1.0 - on.mean() < 0.02
    median = np.median(scan.distance[on])
    # |N(0, s)| along the ray has median 0.67 s; the normal component is a little smaller.
    assert 0.3 * NOISE_MM < median < 1.0 * NOISE_MM, median
    assert np.quantile(scan.distance[on], 0.99) < 5 * NOISE_MM
    # Without the transform the vertices are nowhere near the CT surface.
    raw = scan.o3d_scene.compute_distance(o3c.Tensor((scan.scan.vertices - scan.origin).astype(np.float32)))
    assert np.median(raw.numpy()) > 10.0


def test_only_what_the_scanner_sees_from_above(scan):
    """Truth: the true surface's normals and the anatomy's posterior axis (the scanner looks down it)."""
    on = scan.distance < 0.5
    # Thin sheets (0.1-0.35 mm membranes) put their underside within the noise of a vertex on top.
    on &= scan.surface.materials[scan.nearest_triangle] != int(Material.MEMBRANE)
    cos = scan.face_normals[scan.nearest_triangle[on]] @ scan.towards_scanner
    # No undersides, no anterior wall seen from inside: the vertices face the scanner
    # (but for a few on thin edges, whose nearest triangle may be the edge's underside).
    assert np.mean(cos < np.cos(np.radians(80.0))) < 5e-4
    assert np.mean(cos < np.cos(np.radians(75.0))) < 2e-3
    # And nothing lies between it and the scanner: a ray up from each vertex escapes.
    pts = scan.in_ct[on][::7] + 0.3 * scan.towards_scanner
    rays = np.concatenate([pts - scan.origin, np.broadcast_to(scan.towards_scanner, pts.shape)], axis=1)
    hits = scan.o3d_scene.cast_rays(o3c.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    assert np.mean(np.isfinite(hits)) < 0.002


def test_holes_border_and_fragments(scan):
    """Truth: the scan block's figures and the true surface distances."""
    figures = scan.block["figures"]
    assert 0.03 < figures["hole_fraction"] < 0.3
    assert all(figures["holes"][kind] > 0 for kind in ("grazing", "occluded", "specular"))
    assert figures["spacing_mm"] == 0.7
    tri = scan.scan.triangles
    n = scan.scan.n_vertices
    edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    n_comp, labels = connected_components(graph, directed=False)
    off = np.bincount(labels, weights=(scan.distance > 1.0).astype(float), minlength=n_comp)
    size = np.bincount(labels, minlength=n_comp)
    fragments = np.flatnonzero((off > 0.5 * size) & (size < 200))
    # The loose patches, plus perhaps a tiny real island over a thin edge.
    assert figures["n_fragments"] <= len(fragments) <= figures["n_fragments"] + 3
    assert len(fragments) < 0.5 * n_comp  # most components are real surface
    # Holes inside the surface: many boundary loops, not one outline.
    key = np.sort(edges, axis=1)
    _, counts = np.unique(key[:, 0] * n + key[:, 1], return_counts=True)
    boundary_edges = int(np.sum(counts == 1))
    assert boundary_edges > 20 * np.sqrt(n)


def _expected_colour(scan, points_ct, triangles, texture_seed):
    """Albedo of the true surface's material under a diffuse light from the scanner plus ambient."""
    albedo = surface_albedo(points_ct, scan.surface.materials[triangles], texture_seed).astype(np.float64)
    ambient = ScanOptions().ambient
    cos = np.clip(scan.face_normals[triangles] @ scan.towards_scanner, 0, None)
    return np.clip(albedo * (ambient + (1 - ambient) * cos)[:, None], 0, 1) ** (1 / 2.2)


def test_texture_matches_the_albedo_shading(scan, phantom_expt2):
    """Truth: the phantom's texture seed, the material per true triangle and the surface albedo.
    The scan's own shading also has the micro-relief and the endoscope's smooth material
    boundaries, so most points, not all, agree to a few grey levels."""
    on = scan.distance < 0.3
    # Triangle centroids: exercises the UV interpolation and the atlas orientation.
    tri = scan.scan.triangles
    good = np.flatnonzero(on[tri].all(axis=1))[::25]
    bary = np.full((len(good), 2), 1.0 / 3.0)
    got = scan.scan.colour_at(good, bary)
    centroid = scan.in_ct[tri[good]].mean(axis=1)
    closest = scan.o3d_scene.compute_closest_points(o3c.Tensor((centroid - scan.origin).astype(np.float32)))
    near_tri = closest["primitive_ids"].numpy().astype(np.int64)
    expect = _expected_colour(scan, closest["points"].numpy() + scan.origin, near_tri,
                              phantom_expt2.truth.doc["imaging"]["texture_seed"])
    err = np.abs(got - expect).max(axis=1) * 255
    assert np.median(err) < 4.0, np.median(err)
    assert np.quantile(err, 0.8) < 10.0
    # A texture read upside down would not match.
    flipped = ScanMesh(scan.scan.vertices, tri, scan.scan.triangle_uvs, scan.scan.texture[::-1].copy(),
                       source="flipped").colour_at(good, bary)
    assert np.median(np.abs(flipped - expect).max(axis=1) * 255) > 3 * np.median(err)


def test_files_agree(scan):
    """Truth: none; the OBJ + MTL + PNG and the PLY describe the same mesh and colours."""
    ply = trimesh.load(scan.scan_dir / SCAN_PLY, process=False)
    assert np.array_equal(np.asarray(ply.faces), scan.scan.triangles)
    assert np.abs(np.asarray(ply.vertices) - scan.scan.vertices).max() < 1e-3  # float32 vs 4 decimals
    colours = np.asarray(ply.visual.vertex_colors)[:, :3].astype(np.float64) / 255
    # Each vertex sits on a texel centre: its PLY colour is that texel.
    corner = np.zeros((len(scan.scan.triangles), 2))
    first = np.full(scan.scan.n_vertices, -1)
    first[scan.scan.triangles[:, 0][::-1]] = np.arange(len(scan.scan.triangles))[::-1]
    has = first >= 0
    looked = scan.scan.colour_at(first[has], corner[first[has]])
    assert np.abs(looked - colours[has]).max() < 1.0 / 255 + 1e-6
    png = pngio.read_bgr8(scan.scan_dir / SCAN_TEXTURE)[..., ::-1]
    assert np.array_equal(png, scan.scan.texture)
    assert scan.block["figures"]["texture_size"] == [png.shape[1], png.shape[0]]


def _atlas_region(scan, material, erode_mm):
    """Atlas texels of scan vertices on one material, eroded by ``erode_mm`` (its interior)."""
    from scipy.ndimage import binary_dilation, binary_erosion

    on = scan.distance < 0.3
    sel = on & (scan.surface.materials[scan.nearest_triangle] == int(material))
    uv = np.zeros((scan.scan.n_vertices, 2))
    uv[scan.scan.triangles.ravel()] = scan.scan.triangle_uvs.reshape(-1, 2)
    h, w = scan.scan.texture.shape[:2]
    mask = np.zeros((h, w), dtype=bool)
    mask[np.round((1 - uv[sel, 1]) * h - 0.5).astype(int), np.round(uv[sel, 0] * w - 0.5).astype(int)] = True
    mask = binary_dilation(mask, iterations=2)  # texels between vertices
    return binary_erosion(mask, iterations=int(erode_mm / scan.block["figures"]["texel_mm"]))


def _fine_contrast(scan, region, sigma_mm=1.5):
    """Standard deviation of the grey atlas's detail finer than ``sigma_mm``, relative to its mean."""
    from scipy.ndimage import gaussian_filter

    grey = scan.scan.texture.astype(np.float64).mean(axis=2)
    detail = grey - gaussian_filter(grey, sigma_mm / scan.block["figures"]["texel_mm"])
    return float(np.std(detail[region]) / np.mean(grey[region]))


def test_tissue_texture_survives_in_the_atlas(scan):
    """Truth: the true surface's materials. Liver lobules and bowel vessels show in the atlas
    (the texel step and the scanner's light keep them)."""
    for material in (Material.LIVER, Material.BOWEL):
        region = _atlas_region(scan, material, 3.0)
        assert region.sum() > 2000
        assert _fine_contrast(scan, region) > 0.03, material


def test_kidney_texture_has_contrast(scan):
    """Truth: the true surface's materials (the bare kidney's interior, 4 mm in from its outline)."""
    region = _atlas_region(scan, Material.KIDNEY, 4.0)
    assert region.sum() > 1000
    assert _fine_contrast(scan, region) > 0.02


def test_same_inputs_same_bytes(scan, phantom_expt2, tmp_path):
    """Truth: the anatomy, the true surface file and the texture seed: the scan re-made from them
    alone equals the phantom's files byte for byte."""
    truth = phantom_expt2.truth
    seed, exp = truth.doc["generator"]["seed"], truth.doc["generator"]["experiment"]
    again = simulate_scan(make_anatomy(exp, seed), scan.surface, scan.surface.scene(),
                          truth.doc["imaging"]["texture_seed"], _rng(seed, exp, 12),
                          ScanOptions(spacing_mm=scan.block["figures"]["spacing_mm"]))
    write_scan(tmp_path, again)
    for name in ("scan.obj", "scan.mtl", "scan_texture.png", "scan.ply"):
        assert (tmp_path / name).read_bytes() == (scan.scan_dir / name).read_bytes(), name
    assert np.allclose(again.ct_from_scan, scan.frame.ct_from_scan)

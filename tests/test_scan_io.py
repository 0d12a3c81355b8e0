"""read_scan, check_scan_scale and the residual outputs, on files written by hand."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from servct_reg.errors import InputError
from servct_reg.scan.io import check_scan_scale, read_scan
from servct_reg.scan.mesh import ScanMesh
from servct_reg.scan.residuals import residual_colours, residual_figure, write_residual_figure, write_residual_ply

# A 4x8 atlas, pure red at the top-left texel only (row 0 of the file).
TEX = np.zeros((4, 8, 3), np.uint8)
TEX[0, 0] = (255, 0, 0)
# Corner 0's UV (1/16, 7/8) is that texel's centre in OBJ convention (v up).
OBJ = """mtllib s.mtl
v 0 0 0
v 10 0 0
v 0 10 0
v 10 10 0
vt 0.0625 0.875
vt 0.9375 0.125
vt 0.5 0.5
vt 0.9375 0.875
usemtl m
f 1/1 2/2 3/3
f 2/2 4/4 3/3
"""


def _obj(folder, obj=OBJ, mtl="newmtl m\nKd 1 1 1\nmap_Kd tex.png\n", texture=True):
    folder.mkdir(exist_ok=True)
    if texture:
        cv2.imwrite(str(folder / "tex.png"), TEX[..., ::-1])
    (folder / "s.mtl").write_text(mtl)
    (folder / "s.obj").write_text(obj)
    return folder / "s.obj"


def test_textured_obj_orientation(tmp_path):
    s = read_scan(_obj(tmp_path / "a"))
    np.testing.assert_array_equal(s.vertices, [[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0]])
    np.testing.assert_array_equal(s.triangles, [[0, 1, 2], [1, 3, 2]])
    assert s.triangle_uvs.shape == (2, 3, 2)
    np.testing.assert_allclose(s.triangle_uvs[0, 0], [0.0625, 0.875])  # OBJ convention kept, v up
    np.testing.assert_array_equal(s.texture, TEX)  # file orientation: row 0 is the top
    # corner 0 of triangle 0 looks up the red texel; corner 1 (v = 1/8: bottom row) black
    c = s.colour_at([0, 0], [[0.0, 0.0], [1.0, 0.0]])
    np.testing.assert_allclose(c, [[1, 0, 0], [0, 0, 0]], atol=1e-6)
    assert s.source.endswith("s.obj")


def test_coloured_ply(tmp_path):
    m = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]],
                        vertex_colors=[[10, 20, 30, 255], [40, 50, 60, 255], [70, 80, 90, 255]], process=False)
    m.export(tmp_path / "c.ply")
    s = read_scan(tmp_path / "c.ply")
    np.testing.assert_array_equal(s.vertex_colors, [[10, 20, 30], [40, 50, 60], [70, 80, 90]])
    assert s.triangle_uvs is None


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match=r"nope.obj: no such file"):
        read_scan(tmp_path / "nope.obj")


def test_missing_texture(tmp_path):
    path = _obj(tmp_path / "b", texture=False)
    with pytest.raises(InputError, match=r"s.mtl: the texture image 'tex.png' it names does not exist"):
        read_scan(path)


def test_missing_mtl(tmp_path):
    path = _obj(tmp_path / "c")
    (tmp_path / "c" / "s.mtl").unlink()
    with pytest.raises(InputError, match=r"s.obj: the material library 's.mtl' it names does not exist"):
        read_scan(path)


def test_nan_vertices(tmp_path):
    path = _obj(tmp_path / "d", obj=OBJ.replace("v 10 0 0", "v nan 0 0"))
    with pytest.raises(InputError, match=r"s.obj: 1 vertices are not finite \(first: vertex 1\)"):
        read_scan(path)


def test_no_faces(tmp_path):
    path = _obj(tmp_path / "e", obj="\n".join(x for x in OBJ.splitlines() if not x.startswith("f ")) + "\n")
    with pytest.raises(InputError, match=r"s.obj: the scan has no faces"):
        read_scan(path)


def test_no_colour(tmp_path):
    trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], process=False).export(tmp_path / "n.ply")
    with pytest.raises(InputError, match=r"n.ply: the scan has no colour"):
        read_scan(tmp_path / "n.ply")


def test_unreadable(tmp_path):
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n\x00\x01")
    with pytest.raises(InputError, match=r"bad.ply: "):
        read_scan(tmp_path / "bad.ply")
    (tmp_path / "x.stl").write_text("solid")
    with pytest.raises(InputError, match=r"x.stl: a scan must be an .obj"):
        read_scan(tmp_path / "x.stl")


def _scan(scale=1.0):
    g = np.stack(np.meshgrid(np.linspace(0, 150, 10), np.linspace(0, 100, 10)), -1).reshape(-1, 2)
    v = np.c_[g, np.zeros(len(g))] * scale
    i = np.arange(9)
    a = (i[:, None] * 10 + i[None]).ravel()
    f = np.concatenate([np.stack([a, a + 1, a + 10], 1), np.stack([a + 1, a + 11, a + 10], 1)])
    return ScanMesh(v, f, vertex_colors=np.full(v.shape, 100, np.uint8), source="scan.ply")


CT = np.array([[0, 0, 0], [180, 0, 0], [0, 120, 0], [0, 0, 60.0]])


def test_scale_check():
    check_scan_scale(_scan(), CT)  # same order: accepted
    with pytest.raises(InputError, match=r"scan.ply: the scan spans 0.18 units, the CT surface 224 mm: "
                                         r"metres\? scale by 1000"):
        check_scan_scale(_scan(0.001), CT)
    with pytest.raises(InputError, match=r"centimetres\? scale by 10$"):
        check_scan_scale(_scan(0.1), CT)
    with pytest.raises(InputError, match=r"inches\? scale by 25.4"):
        check_scan_scale(_scan(1 / 25.4), CT)
    with pytest.raises(InputError, match=r"wrong units\? scale by about 0.1"):
        check_scan_scale(_scan(10.0), CT)


def test_residual_outputs(tmp_path):
    s = _scan()
    r = np.linspace(-0.5, 0.5, s.n_vertices)
    r[:5] = np.nan
    col = residual_colours(r, 0.5)
    np.testing.assert_array_equal(col[:5], np.full((5, 3), 128))
    np.testing.assert_array_equal(col[-1], [255, 0, 0])  # +limit: red (outside)
    np.testing.assert_array_equal(residual_colours([-0.5, 0.0, 0.25, -2.0], 0.5),
                                  [[0, 0, 255], [255, 255, 255], [255, 128, 128], [0, 0, 255]])
    shift = np.eye(4)
    shift[:3, 3] = [1, 2, 3]
    write_residual_ply(tmp_path / "res.ply", s, shift, r)
    back = trimesh.load(tmp_path / "res.ply", process=False)
    np.testing.assert_allclose(back.vertices, s.vertices + [1, 2, 3])
    np.testing.assert_array_equal(back.visual.vertex_colors[:, :3], col)
    img = residual_figure(s, shift, r)
    assert img.dtype == np.uint8 and img.ndim == 3
    assert (img[..., 2] > 200).any() and (img[..., 0] > 200).any()
    write_residual_figure(tmp_path / "res.png", s, shift, r)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "res.png")), img)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res.ply", "res.png"]  # no temporaries left
    with pytest.raises(ValueError):
        write_residual_ply(tmp_path / "bad.ply", s, shift, r[:-1])


def _two_sheets(facing):
    """Two parallel 40 x 20 mm sheets 5 mm apart (analytic): the top one (z = 0) red, the
    bottom one (z = -5) blue in residual; triangles facing +z or -z."""
    g = np.stack(np.meshgrid(np.linspace(0, 40, 41), np.linspace(0, 20, 21)), -1).reshape(-1, 2)
    n = len(g)
    tri = []
    for j in range(20):
        for i in range(40):
            a = j * 41 + i
            tri += [[a, a + 1, a + 42], [a, a + 42, a + 41]]  # counter-clockwise seen from +z
    tri = np.array(tri)
    if facing < 0:
        tri = tri[:, ::-1]
    v = np.vstack([np.c_[g, np.zeros(n)], np.c_[g, np.full(n, -5.0)]])
    return ScanMesh(v, np.vstack([tri, tri + n]), vertex_colors=np.full((2 * n, 3), 200, np.uint8)), \
        np.r_[np.full(n, 0.5), np.full(n, -0.5)]


@pytest.mark.parametrize("facing", [1, -1])
def test_residual_figure_looks_from_the_side_the_scan_faces(facing):
    """The map shows the sheet nearest the scanner (the side the triangles face), whatever
    sign the principal axes come out with: red (top sheet) facing +z, blue facing -z."""
    scan, r = _two_sheets(facing)
    img = residual_figure(scan, np.eye(4), r)[:, :800].astype(int)
    red = (img[..., 2] > 200) & (img[..., 0] < 60)
    blue = (img[..., 0] > 200) & (img[..., 2] < 60)
    assert (red.sum() > 20 * blue.sum()) if facing > 0 else (blue.sum() > 20 * red.sum())

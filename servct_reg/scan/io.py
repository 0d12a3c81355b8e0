"""Reading a structured-light scan: a textured OBJ or a vertex-coloured PLY (paper section 2.6).

The paper's second sample was scanned with a hand-held structured-light scanner,
which exports a textured mesh (OBJ + MTL + image atlas). Both that and a
vertex-coloured PLY are read into a :class:`~servct_reg.scan.mesh.ScanMesh` with
its documented conventions: per-triangle-corner UVs as the OBJ stores them
(``v`` up), the atlas in file orientation (row 0 at the top), millimetres.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from ..errors import InputError
from .mesh import ScanMesh

SUFFIXES = (".obj", ".ply")


def read_scan(path) -> ScanMesh:
    """Read a scan mesh with its colour.

    Parameters
    ----------
    path : str or os.PathLike
        A textured ``.obj`` (its ``mtllib`` naming a material whose ``map_Kd`` is a
        PNG or JPEG atlas) or a ``.ply`` with per-vertex RGB.

    Returns
    -------
    ScanMesh
        The scan in its own frame, ``source`` set to ``path``. Vertices are kept in
        file order (an OBJ's vertices are split where the texture has seams, as
        trimesh reads them).

    Raises
    ------
    InputError
        One line naming the file: missing or unreadable file, a material naming a
        missing texture image, non-finite vertices, no faces, no colour.
    """
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise InputError(source, "no such file")
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise InputError(source, "a scan must be an .obj (with .mtl and texture) or a coloured .ply, "
                                 f"not {suffix or 'no suffix'}")
    if suffix == ".obj":
        _check_obj_materials(path)
    mesh = _load_trimesh(path)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0:
        raise InputError(source, "the scan has no vertices")
    if len(faces) == 0:
        raise InputError(source, "the scan has no faces")
    finite = np.all(np.isfinite(vertices), axis=1)
    if not finite.all():
        first = int(np.flatnonzero(~finite)[0])
        raise InputError(source, f"{int((~finite).sum())} vertices are not finite (first: vertex {first})")
    visual = mesh.visual
    if visual.kind == "texture" and getattr(visual, "uv", None) is not None and len(visual.uv):
        image = getattr(visual.material, "image", None)
        if image is None:
            image = getattr(visual.material, "baseColorTexture", None)
        if image is None:
            raise InputError(source, "the material has texture coordinates but no texture image")
        # PIL gives the atlas in file orientation (row 0 at the top), as ScanMesh keeps it.
        texture = np.ascontiguousarray(np.asarray(image.convert("RGB"), dtype=np.uint8))
        uv = np.asarray(visual.uv, dtype=np.float64)
        if uv.shape != (len(vertices), 2):
            raise InputError(source, f"{len(uv)} texture coordinates for {len(vertices)} vertices")
        return ScanMesh(vertices, faces, triangle_uvs=uv[faces], texture=texture, source=source)
    if visual.kind == "vertex":
        colours = np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8)
        return ScanMesh(vertices, faces, vertex_colors=np.ascontiguousarray(colours), source=source)
    raise InputError(source, "the scan has no colour (no texture atlas and no vertex colours)")


def _load_trimesh(path: Path):
    """trimesh's reader, unprocessed (no merging or reordering); every failure one line."""
    import trimesh

    source = str(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            loaded = trimesh.load(str(path), process=False)
    except Exception as exc:  # trimesh raises anything from a parser: report, don't crash
        detail = str(exc).splitlines()[0] if str(exc) else ""
        raise InputError(source, f"cannot read the mesh ({type(exc).__name__}: {detail})") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.geometry.values() if isinstance(g, trimesh.Trimesh)]
        if not geoms:
            raise InputError(source, "the scan has no faces")
        if len(geoms) > 1:
            raise InputError(source, f"the scan holds {len(geoms)} meshes (several materials); "
                                     "export it with one texture atlas")
        loaded = geoms[0]
    if not isinstance(loaded, trimesh.Trimesh):
        raise InputError(source, "the scan has no faces")
    return loaded


def scan_files(path) -> list:
    """The files a scan is read from: the mesh, and for an OBJ its material
    libraries and the texture images they name (for provenance and the output checks).

    Raises
    ------
    InputError
        A material library or texture image the files name does not exist.
    """
    path = Path(path)
    return [path, *_check_obj_materials(path)] if path.suffix.lower() == ".obj" else [path]


def _check_obj_materials(path: Path) -> list:
    """Every ``mtllib`` exists and every ``map_Kd`` it names exists (trimesh only warns);
    returns those files."""
    source = str(path)
    libs, files = [], []
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("mtllib"):
                    libs.append(line.split(None, 1)[1].strip() if len(line.split()) > 1 else "")
    except OSError as exc:
        raise InputError(source, f"cannot read ({exc})") from None
    for lib in libs:
        mtl = path.parent / lib
        if not mtl.is_file():
            raise InputError(source, f"the material library {lib!r} it names does not exist")
        files.append(mtl)
        try:
            lines = mtl.read_text(encoding="utf-8", errors="replace").splitlines()
        except OSError as exc:
            raise InputError(str(mtl), f"cannot read ({exc})") from None
        for line in lines:
            parts = line.strip().split()
            if parts and parts[0].lower() == "map_kd" and len(parts) > 1:
                image = parts[-1]  # options such as -s u v come before the file name
                if not (mtl.parent / image).is_file():
                    raise InputError(str(mtl), f"the texture image {image!r} it names does not exist")
                files.append(mtl.parent / image)
    return files


def check_scan_scale(scan: ScanMesh, ct_vertices, source=None, limits=(0.2, 5.0), what="the CT surface") -> None:
    """Refuse a scan whose size is far from the CT surface's (e.g. a scan in metres).

    The scan sees part of the surface the CT segmented, so their bounding-box
    diagonals are of the same order; a ratio outside [0.2, 5] means a unit
    mismatch, not a partial view.

    Parameters
    ----------
    scan : ScanMesh
    ct_vertices : (K, 3) array_like
        The CT surface's vertices, mm.
    source : str, optional
        The name for the message (default: the scan's source).
    limits : (float, float)
        The accepted range of the ratio of the diagonals.
    what : str
        What ``ct_vertices`` are, for the message (the corners of the CT volume
        make an earlier, looser check before any segmentation).

    Raises
    ------
    InputError
        Naming the scale factor that would make them agree, e.g. "metres? scale by 1000".
    """
    source = scan.source if source is None else source
    ct = np.asarray(ct_vertices, dtype=np.float64).reshape(-1, 3)
    scan_span = float(np.linalg.norm(np.ptp(scan.vertices, axis=0)))
    ct_span = float(np.linalg.norm(np.ptp(ct, axis=0))) if len(ct) else 0.0
    if ct_span <= 0 or not math.isfinite(ct_span):
        raise InputError("CT surface", "the CT surface is empty or degenerate")
    if scan_span <= 0:
        raise InputError(source, "the scan's vertices are all at one point")
    ratio = scan_span / ct_span
    if limits[0] <= ratio <= limits[1]:
        return
    factor = ct_span / scan_span
    exponent = round(math.log10(factor))
    if exponent == 3:
        hint = "metres? scale by 1000"
    elif exponent == 1:
        hint = "centimetres? scale by 10"
    elif abs(factor / 25.4 - 1) < 0.3:
        hint = "inches? scale by 25.4"
    else:
        hint = f"wrong units? scale by about {factor:.3g}"
    raise InputError(source, f"the scan spans {scan_span:.3g} units, {what} {ct_span:.3g} mm: {hint}")

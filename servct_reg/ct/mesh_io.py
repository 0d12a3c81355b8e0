"""Writing surface meshes (paper section 2.3): binary PLY, binary STL or OBJ, atomically."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..outputs import atomic_file

MESH_SUFFIXES = (".ply", ".stl", ".obj")


def write_mesh(path, vertices, triangles, force: bool = False) -> Path:
    """Write a triangle mesh as binary PLY, binary STL or OBJ (by extension), atomically."""
    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(path, f"mesh file must end in one of {', '.join(MESH_SUFFIXES)}")
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(triangles, np.int64), process=False)
    with atomic_file(path, force=force) as tmp:
        mesh.export(os.fspath(tmp), file_type=path.suffix.lower()[1:])
    return path

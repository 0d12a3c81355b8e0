"""Figures of a surface mesh's quality: distance to a reference and normal orientation (paper section 2.3)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def mesh_distances(query, vertices, triangles):
    """Unsigned distance (same units) from each query point to the mesh (Open3D BVH)."""
    import open3d as o3d

    if len(triangles) == 0:
        return np.full(len(query), np.inf)
    centre = vertices.mean(axis=0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor((vertices - centre).astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32))
    )
    d = scene.compute_distance(o3d.core.Tensor((query - centre).astype(np.float32)))
    return d.numpy().astype(np.float64)


def outward_fraction(vertices_zyx, triangles, f, ct_from_zyx_det_sign, n_max=20000):
    """Fraction of (sampled) triangles whose array-space normal points down the field gradient."""
    if len(triangles) == 0:
        return float("nan")
    stride = max(1, len(triangles) // n_max)
    tri = vertices_zyx[triangles[::stride]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) * ct_from_zyx_det_sign
    length = np.linalg.norm(n, axis=1)
    ok = length > 1e-12
    n = n[ok] / length[ok, None]
    c = tri[ok].mean(axis=1)
    plus = ndimage.map_coordinates(f, (c + 0.5 * n).T, order=1, mode="nearest")
    minus = ndimage.map_coordinates(f, (c - 0.5 * n).T, order=1, mode="nearest")
    return float(np.mean(plus < minus)) if len(c) else float("nan")

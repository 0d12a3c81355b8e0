"""Cleaning and quadric decimation of a surface mesh with pymeshlab (paper section 2.3)."""

from __future__ import annotations

import time

import numpy as np


def quadric_decimate(vertices, triangles, target):
    """pymeshlab quadric edge collapse of one mesh to ``target`` triangles."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=triangles.astype(np.int32)))
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(target),
        qualitythr=0.3,
        preserveboundary=True,  # the open border where the surface leaves the scan stays put
        preservenormal=True,  # no flipped triangles: the orientation survives
        preservetopology=True,
        optimalplacement=True,
        autoclean=True,
    )
    m = ms.current_mesh()
    return m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)


def clean_and_decimate(vertices, triangles, options, stage_times):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=triangles.astype(np.int32)))
    t0 = time.perf_counter()
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_repair_non_manifold_edges(method="Remove Faces")
    ms.meshing_repair_non_manifold_vertices()
    before = ms.current_mesh().face_number()
    if options.min_piece_diameter_mm > 0:
        ms.meshing_remove_connected_component_by_diameter(
            mincomponentdiag=pymeshlab.PureValue(options.min_piece_diameter_mm), removeunref=True
        )
    removed = before - ms.current_mesh().face_number()
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    vertices, triangles = m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)
    stage_times["clean"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if options.target_triangles is not None and len(triangles) > options.target_triangles:
        vertices, triangles = quadric_decimate(vertices, triangles, options.target_triangles)
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=triangles.astype(np.int32)))
        ms.meshing_remove_null_faces()
        ms.meshing_repair_non_manifold_edges(method="Remove Faces")
        ms.meshing_remove_unreferenced_vertices()
        m = ms.current_mesh()
        vertices, triangles = m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)
    stage_times["decimate"] = time.perf_counter() - t0
    return vertices, triangles, removed

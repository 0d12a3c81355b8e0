"""Analytic test scenes: meshes and rigs whose depth, disparity and occlusion are
known in closed form (ground truth analytic)."""

from __future__ import annotations

import numpy as np
import trimesh

from servct_reg.stereo import RectifiedStereo

# A rig like the paper's da Vinci endoscope: 720x576, baseline 5.5 mm. The principal
# points are off the pixel grid and cx1 != cx2 so that no convention hides behind zeros.
F, CX1, CX2, CY, BASELINE = 1000.0, 360.25, 352.25, 288.75, 5.5
SIZE = (720, 576)


def rig(doffs: bool = True) -> RectifiedStereo:
    cx2 = CX2 if doffs else CX1
    P1 = np.array([[F, 0, CX1, 0], [0, F, CY, 0], [0, 0, 1, 0]])
    P2 = np.array([[F, 0, cx2, -BASELINE * F], [0, F, CY, 0], [0, 0, 1, 0]])
    return RectifiedStereo.from_matrices(P1, P2, SIZE)


def plane(z: float, half: float = 2000.0) -> trimesh.Trimesh:
    """A fronto-parallel square at depth z, facing the camera (normal -z)."""
    v = [[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]]
    return trimesh.Trimesh(v, [[0, 2, 1], [0, 3, 2]], process=False)


def box(x0, x1, y0, y1, z0, z1) -> trimesh.Trimesh:
    b = trimesh.creation.box(bounds=[[x0, y0, z0], [x1, y1, z1]])
    return trimesh.Trimesh(b.vertices, b.faces, process=False)


def ct_from_cam_example() -> np.ndarray:
    """A non-trivial rigid CT pose of the camera, far from the CT origin (as in a real scan)."""
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    out[:3, 3] = [-142.0, 87.5, 230.0]
    return out


def to_ct(mesh: trimesh.Trimesh, ct_from_cam: np.ndarray):
    """Vertices of a camera-frame mesh moved into CT coordinates, and its faces."""
    v = mesh.vertices @ ct_from_cam[:3, :3].T + ct_from_cam[:3, 3]
    return v, mesh.faces

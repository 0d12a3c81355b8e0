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


# -- a sphere in front of a plane, intersected in closed form (NumPy only) --------
def sphere_mesh(centre, radius: float, subdivisions: int = 6) -> trimesh.Trimesh:
    """An icosphere with its vertices on the sphere; faces lie inside it by at most
    :func:`sphere_sagitta` (the mesh is what the renderer sees, the sphere the oracle)."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return trimesh.Trimesh(np.asarray(m.vertices) * radius + centre, m.faces, process=False)


def sphere_sagitta(mesh: trimesh.Trimesh, centre, radius: float) -> float:
    """Largest distance between a face of ``mesh`` and the sphere (at the face centres' depth)."""
    inner = np.linalg.norm(mesh.triangles.mean(axis=1) - centre, axis=1).min()
    return float(radius - inner) * 1.01


def _ray_sphere(origin, d, centre, radius):
    """First hit parameter t >= 0 of origin + t d on the sphere (inf where none), and the
    ray's closest approach to the centre minus the radius (for silhouettes)."""
    oc = np.asarray(centre, float) - origin
    a = np.einsum("...i,...i", d, d)
    b = np.einsum("...i,i", d, oc)
    c = oc @ oc - radius ** 2
    disc = b * b - a * c
    t = np.where(disc >= 0, (b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    closest = np.sqrt(np.maximum(oc @ oc - b * b / a, 0)) - radius
    return np.where(t > 0, t, np.inf), closest


def _segment_sphere_margin(start, points, centre, radius):
    """Signed distance between the sphere and the open segment start -> point
    (negative: the segment passes through the ball before reaching the point)."""
    seg = points - start
    length2 = np.einsum("...i,...i", seg, seg)
    s = np.clip(np.einsum("...i,...i", np.asarray(centre) - start, seg) / length2, 0.0, 1.0)
    nearest = start + s[..., None] * seg
    return np.linalg.norm(nearest - centre, axis=-1) - radius


def sphere_plane_truth(stereo: RectifiedStereo, centre, radius, plane_z, plane_y_max, tol=0.02):
    """Depth, disparity and occlusion classes of a sphere in front of the plane
    z = plane_z (y <= plane_y_max), in the rectified left camera frame, at every
    pixel centre of both views, from the ray-sphere and ray-plane intersections.

    Returns a dict with ``depth_left``, ``depth_right``, ``disparity`` (NaN where no
    surface), ``occlusion_left``, ``occlusion_right`` (codes 0 valid, 1 occluded,
    2 outside, 3 no reference; priority 3 > 2 > 1), ``cos_left``, ``cos_right``
    (cosine of the incidence on the surface hit) and ``ambiguous_left``,
    ``ambiguous_right``: pixels within ``tol`` mm (or 0.01 px) of a class change (a
    silhouette, an occlusion edge, the plane's edge, the image border), where a
    faceted mesh may fall either side.
    """
    centre = np.asarray(centre, float)
    w, h = stereo.image_size
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    out = {}
    views = {"left": (np.zeros(3), stereo.cx1), "right": (np.array([stereo.baseline, 0.0, 0.0]), stereo.cx2)}
    for side, (origin, cx) in views.items():
        d = np.stack([(u - cx) / stereo.f, (v - stereo.cy) / stereo.f, np.ones_like(u)], axis=-1)
        t_sphere, closest = _ray_sphere(origin, d, centre, radius)
        t_plane = np.where(plane_z * d[..., 1] <= plane_y_max, plane_z, np.inf)  # the z = plane_z hit
        on_sphere = t_sphere < t_plane
        t = np.minimum(t_sphere, t_plane)
        hit = np.isfinite(t)
        points = origin + np.where(hit, t, 1.0)[..., None] * d  # z = t: the directions have z = 1
        normal = np.where(on_sphere[..., None], (points - centre) / radius, [0.0, 0.0, -1.0])
        out[f"cos_{side}"] = np.abs(np.einsum("...i,...i", normal, d)) / np.linalg.norm(d, axis=-1)
        # Where the point lands in the other image, by projection (not by the disparity formula).
        other_origin, other_cx = views["right" if side == "left" else "left"]
        rel = points - other_origin
        u_other = other_cx + stereo.f * rel[..., 0] / rel[..., 2]
        outside = (u_other < -0.5) | (u_other >= w - 0.5)
        # Hidden from the other camera: its segment to the point crosses the ball (a sphere
        # point facing away from it is behind the sphere itself).
        cos_other = np.einsum("...i,...i", normal, -rel) / np.linalg.norm(rel, axis=-1)
        margin = _segment_sphere_margin(other_origin, points, centre, radius)
        hidden = np.where(on_sphere, cos_other < 0, margin < 0) & hit
        codes = np.zeros(u.shape, np.uint8)
        codes[hidden] = 1
        codes[outside] = 2
        codes[~hit] = 3
        ambiguous = (np.abs(closest) < tol) | (np.abs(plane_z * d[..., 1] - plane_y_max) < tol)
        ambiguous |= hit & np.where(on_sphere, np.abs(cos_other) < 0.03, np.abs(margin) < tol)
        ambiguous |= (np.abs(u_other + 0.5) < 0.01) | (np.abs(u_other - (w - 0.5)) < 0.01)
        out[f"depth_{side}"] = np.where(hit, t, np.nan)
        out[f"occlusion_{side}"], out[f"ambiguous_{side}"] = codes, ambiguous
    out["disparity"] = stereo.f * stereo.baseline / out["depth_left"] + stereo.doffs
    return out

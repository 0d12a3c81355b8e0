"""Ray casting of a CT surface mesh from pinhole cameras (Open3D RaycastingScene).

Paper section 2.8 uses the OpenGL Z-buffer; here every pixel is an exact ray
cast, so depth has no Z-buffer quantisation and pixel centres follow OpenCV:
integer (u, v) is the centre of column u, row v, and its ray in the camera
frame has direction ((u - cx)/fx, (v - cy)/fy, 1). Because that direction has
z = 1, the hit distance along it *is* the z-depth.

Open3D stores the scene in float32. To keep millimetre coordinates that sit far
from the CT origin precise, the mesh is shifted to its own centroid (in float64)
before the conversion, and rays are shifted the same way.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c

from . import frames
from .errors import InputError


@dataclass(frozen=True, eq=False)
class RayHits:
    """First intersections of a batch of rays.

    Attributes
    ----------
    t : ndarray of float64
        Hit distance in units of each ray's direction length; ``inf`` where none.
    triangle_ids : ndarray of int64
        Index of the hit triangle; -1 where none.
    barycentric : ndarray of float32, shape (..., 2)
        (b1, b2) with hit = (1 - b1 - b2) * v0 + b1 * v1 + b2 * v2, as Embree
        computes them (float32).
    """

    t: np.ndarray
    triangle_ids: np.ndarray
    barycentric: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.triangle_ids >= 0


@dataclass(frozen=True, eq=False)
class HitPlanes:
    """The planes of the hit triangles of a view, as the exact cast used them.

    One entry per hit pixel, in C order of the image (``index`` increases). The
    reference maps decide which side of each plane a camera is on, and how a
    plane's disparity changes along an image row, from these instead of testing
    all the mesh's triangles (docs/rendering.md).

    Attributes
    ----------
    index : (K,) ndarray of int64
        Flat (row-major) pixel index of each hit.
    numerator : (K,) ndarray of float64
        ``offset - n . c`` of the hit triangle's plane ``n . x = offset`` (unit
        normal ``n``, CT mm) and the camera centre ``c``: negative exactly where
        :meth:`SurfaceScene.facing` of ``c`` is True for the triangle.
    normal_x : (K,) ndarray of float64
        The camera-frame x component of ``n``.
    """

    index: np.ndarray
    numerator: np.ndarray
    normal_x: np.ndarray

    def select(self, keep) -> HitPlanes:
        """The entries where the boolean or integer index ``keep`` selects."""
        return HitPlanes(self.index[keep], self.numerator[keep], self.normal_x[keep])


@dataclass(frozen=True, eq=False)
class ViewRender:
    """What one pinhole camera sees of the surface.

    Attributes
    ----------
    depth : (H, W) ndarray of float64
        z-depth in mm in the camera frame; NaN where the ray misses the surface.
    triangle_ids : (H, W) ndarray of int64
        Hit triangle per pixel; -1 where none.
    barycentric : (H, W, 2) ndarray of float32
        Barycentric coordinates of the hit within its triangle.
    directions : (H, W, 3) ndarray of float64
        Camera-frame ray direction of each pixel, with z = 1.
    cam_from_ct : (4, 4) ndarray
        The camera pose the view was rendered from.
    face_normals : (M, 3) ndarray
        The scene's unit face normals in CT coordinates (shared, not copied).
    """

    depth: np.ndarray
    triangle_ids: np.ndarray
    barycentric: np.ndarray
    directions: np.ndarray
    cam_from_ct: np.ndarray
    face_normals: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.triangle_ids >= 0

    @functools.cached_property
    def normals(self) -> np.ndarray:
        """Unit face normal of the hit triangle per pixel, camera frame (mesh
        orientation, right-hand rule); NaN where none."""
        normals = frames.rotate(self.cam_from_ct, self.face_normals[np.maximum(self.triangle_ids, 0)])
        normals[~self.hit] = np.nan
        return normals

    def points(self) -> np.ndarray:
        """Hit points in the camera frame (H, W, 3), mm; NaN where none."""
        return self.depth[..., None] * self.directions


def pinhole_directions_like(directions, K) -> np.ndarray:
    """:func:`pinhole_directions` of ``K`` from those of another camera with the same
    second row (fy, cy): the same bytes, only the x components recomputed (the
    rectified pair's right camera from its left one).

    Raises
    ------
    ValueError
        When the second rows of the two intrinsic matrices differ.
    """
    K = np.asarray(K, dtype=np.float64)
    y = directions[..., 1]
    h, w = y.shape
    if not (np.all(y[:, 0] == (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1])):
        raise ValueError("directions of a camera with another fy or cy")
    out = directions.copy()
    u = np.broadcast_to(np.arange(w, dtype=np.float64), (h, w))
    out[..., 0] = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return out


def pinhole_directions(K, image_size) -> np.ndarray:
    """Camera-frame ray directions (z = 1) through every pixel centre.

    Parameters
    ----------
    K : (3, 3) array_like
        Intrinsic matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]].
    image_size : (int, int)
        (width, height).

    Returns
    -------
    (H, W, 3) ndarray of float64
        Direction of pixel (u, v) at ``[v, u]``; ``cv2.projectPoints`` of
        any point on it returns (u, v).
    """
    K = np.asarray(K, dtype=np.float64)
    width, height = image_size
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def _transform(matrix, vectors) -> np.ndarray:
    """``matrix`` (rows x 3, or rows x 4 with a constant column) applied to float64
    vectors (..., 3): OpenCV's transform, a tenth of einsum's time on an image of rays
    and equal to it within 1e-13 relative."""
    v = np.ascontiguousarray(vectors, dtype=np.float64)
    matrix = np.asarray(matrix, dtype=np.float64)
    if v.size == 0:
        return np.zeros(v.shape[:-1] + (len(matrix),))
    out = cv2.transform(v.reshape(-1, 1, 3), matrix)
    return out.reshape(v.shape[:-1] + (out.shape[-1],))


class SurfaceScene:
    """A triangle mesh in CT millimetres, built once for repeated ray casting.

    Parameters
    ----------
    vertices : (N, 3) array_like
        Vertex positions in CT (LPS) millimetres.
    triangles : (M, 3) array_like of int
        Vertex indices of each triangle.
    source : str, optional
        File name used in error messages.

    Raises
    ------
    InputError
        Empty mesh, wrong shapes, non-finite vertices or out-of-range indices.
    """

    def __init__(self, vertices, triangles, source: str = "mesh"):
        vertices = np.asarray(vertices, dtype=np.float64)
        triangles = np.asarray(triangles)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
            raise InputError(source, f"vertices must be a non-empty (N, 3) array, got shape {vertices.shape}")
        if triangles.ndim != 2 or triangles.shape[1] != 3 or len(triangles) == 0:
            raise InputError(source, f"triangles must be a non-empty (M, 3) array, got shape {triangles.shape}")
        if not np.issubdtype(triangles.dtype, np.integer):
            raise InputError(source, "triangle indices must be integers")
        if not np.all(np.isfinite(vertices)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(vertices), axis=1))[0])
            raise InputError(source, f"vertex {bad} is not finite")
        if triangles.min() < 0 or triangles.max() >= len(vertices):
            raise InputError(source, "triangle index out of range")
        self.source = source
        self.vertices = vertices
        self.triangles = triangles.astype(np.int64)
        # A local origin keeps float32 coordinates precise far from the CT origin.
        self.origin = vertices.mean(axis=0)
        v0, v1, v2 = (vertices[self.triangles[:, k]] for k in range(3))
        normals = np.cross(v1 - v0, v2 - v0)
        norms = np.linalg.norm(normals, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            self.face_normals = np.where(norms > 0, normals / norms, 0.0)
        # n . x of each triangle's plane, for exact float64 hit distances.
        self.plane_offsets = np.einsum("ij,ij->i", self.face_normals, v0)
        self._scene = self._raycasting_scene()

    def _raycasting_scene(self):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3c.Tensor(np.ascontiguousarray(self.vertices - self.origin, dtype=np.float32)),
            o3c.Tensor(np.ascontiguousarray(self.triangles, dtype=np.uint32)),
        )
        return scene

    # Open3D's scene does not pickle; frames built on Dask workers travel without it and rebuild it.
    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "_scene"}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._scene = self._raycasting_scene()

    @classmethod
    def from_file(cls, path) -> SurfaceScene:
        """Load a mesh file (PLY, STL, OBJ, OFF, GLB) through trimesh."""
        import trimesh

        path = Path(path)
        try:
            mesh = trimesh.load(path, force="mesh", process=False)
        except Exception as exc:  # trimesh raises many types for bad files
            raise InputError(path, f"cannot read mesh ({exc})") from None
        return cls(mesh.vertices, mesh.faces, source=str(path))

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    def facing(self, point) -> np.ndarray:
        """(M,) bool: which triangles show their front (normal side) to ``point`` (CT mm)."""
        return np.einsum("ij,j->i", self.face_normals, np.asarray(point, dtype=np.float64)) > self.plane_offsets

    def _rays(self, origins, directions) -> o3c.Tensor:
        origins = np.asarray(origins, dtype=np.float64)
        if origins.ndim == 1:  # one origin: one pass (OpenCV) writes the float32 (origin, direction) rows
            affine = np.zeros((6, 4))
            affine[:3, 3] = origins - self.origin
            affine[3:, :3] = np.eye(3)
            return o3c.Tensor(_transform(affine, directions).astype(np.float32))
        rays = np.empty(np.shape(directions)[:-1] + (6,), dtype=np.float32)
        rays[..., :3] = origins - self.origin
        rays[..., 3:] = directions
        return o3c.Tensor(rays)

    def cast(self, origins, directions, exact: bool = True) -> RayHits:
        """First hits of rays given in CT coordinates.

        Parameters
        ----------
        origins : (..., 3) array_like
            Ray origins in CT mm (broadcast against ``directions``).
        directions : (..., 3) array_like
            Ray directions in CT coordinates, not necessarily unit length.
        exact : bool
            Recompute each hit distance in float64 from the hit triangle's plane
            (the default, for reference maps); False keeps Embree's float32
            distance (about 1e-5 mm here), which is enough inside an optimiser.

        Returns
        -------
        RayHits
        """
        return self._cast(origins, directions, exact)[0]

    def _cast(self, origins, directions, exact: bool, x_axis=None):
        """:meth:`cast`, and with ``exact`` and the camera's x axis (CT frame) the
        :class:`HitPlanes` of the hits (else None)."""
        origins = np.asarray(origins, dtype=np.float64)
        directions = np.asarray(directions, dtype=np.float64)
        result = self._scene.cast_rays(self._rays(origins, directions))
        ids = result["primitive_ids"].numpy().astype(np.int64)
        hit = ids != o3d.t.geometry.RaycastingScene.INVALID_ID
        ids[~hit] = -1
        if not exact:
            t = result["t_hit"].numpy().astype(np.float64)
            t[~hit] = np.inf
            return RayHits(t, ids, result["primitive_uvs"].numpy()), None
        # Embree finds the triangle in float32; the distance to its plane is then
        # recomputed in float64 so that depth does not inherit float32 rounding of
        # large triangles or of coordinates far from the scene origin.
        index = np.flatnonzero(hit)
        tri = ids.ravel()[index]
        normal = self.face_normals[tri]
        offsets = self.plane_offsets[tri]
        if origins.ndim == 1:
            num = offsets - np.einsum("ij,j->i", normal, origins)
        else:
            starts = np.broadcast_to(origins, directions.shape).reshape(-1, 3)[index]
            num = offsets - np.einsum("ij,ij->i", normal, starts)
        den = np.einsum("ij,ij->i", normal, directions.reshape(-1, 3)[index])
        t = np.full(ids.shape, np.inf)
        t.ravel()[index] = num / den
        planes = None
        if x_axis is not None:  # column-wise: einsum is 5x slower
            n_x = normal[:, 0] * x_axis[0] + normal[:, 1] * x_axis[1] + normal[:, 2] * x_axis[2]
            planes = HitPlanes(index, num, n_x)
        return RayHits(t, ids, result["primitive_uvs"].numpy()), planes

    def segment_blocked(self, origins, targets, tolerance_mm: float) -> np.ndarray:
        """Whether the segment from each origin to each target hits the surface
        more than ``tolerance_mm`` before the target.

        Parameters
        ----------
        origins, targets : (..., 3) array_like
            Segment ends in CT mm (broadcast against each other).
        tolerance_mm : float
            Hits within this distance of the target do not count (the target
            itself lies on the surface).

        Returns
        -------
        ndarray of bool
        """
        origins = np.asarray(origins, dtype=np.float64)
        targets = np.asarray(targets, dtype=np.float64)
        delta = targets - origins
        length = np.linalg.norm(delta, axis=-1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            # Scale each direction so that t = 1 falls tolerance_mm before the target.
            directions = delta * np.maximum(length - tolerance_mm, 0.0) / length
        rays = self._rays(np.broadcast_to(origins, delta.shape), directions)
        return self._scene.test_occlusions(rays, tnear=0.0, tfar=1.0).numpy().astype(bool)

    def surface_points(self, triangle_ids, barycentric) -> np.ndarray:
        """Points on the mesh in CT mm from triangle ids and barycentric coordinates.

        Computed in float64 from the original vertices, so the points lie on
        their triangles' planes to double precision; NaN where ``triangle_ids < 0``.
        """
        triangle_ids = np.asarray(triangle_ids)
        hit = triangle_ids >= 0
        tri = self.triangles[np.where(hit, triangle_ids, 0)]
        b1, b2 = barycentric[..., 0:1], barycentric[..., 1:2]
        v = self.vertices
        pts = (1 - b1 - b2) * v[tri[..., 0]] + b1 * v[tri[..., 1]] + b2 * v[tri[..., 2]]
        pts[~hit] = np.nan
        return pts

    def render_view(self, cam_from_ct, K, image_size, directions=None, exact: bool = True) -> ViewRender:
        """Render depth, hit triangles and normals for one camera.

        Parameters
        ----------
        cam_from_ct : (4, 4) array_like
            Rigid transform from CT to this camera's frame (OpenCV axes).
        K : (3, 3) array_like
            Pinhole intrinsics (ignored when ``directions`` is given).
        image_size : (int, int)
            (width, height).
        directions : (H, W, 3) array_like, optional
            Camera-frame ray directions with z = 1, for cameras that are not
            ideal pinholes (for example through lens distortion).
        exact : bool
            Float64 hit distances (see :meth:`cast`).

        Returns
        -------
        ViewRender
        """
        return self._render_view(cam_from_ct, K, image_size, directions, exact, planes=False)[0]

    def render_view_planes(self, cam_from_ct, K, image_size, directions=None) -> tuple[ViewRender, HitPlanes]:
        """:meth:`render_view` (exact), and the :class:`HitPlanes` of its hits.

        The reference maps use the planes to decide which side of each hit triangle
        the other camera is on, and how the triangle's plane runs along an image row
        (paper section 2.8), without a pass over all triangles.
        """
        return self._render_view(cam_from_ct, K, image_size, directions, True, planes=True)

    def _render_view(self, cam_from_ct, K, image_size, directions, exact, planes):
        cam_from_ct = frames.validate_rigid(cam_from_ct, "cam_from_ct")
        if directions is None:
            directions = pinhole_directions(K, image_size)
        ct_from_cam = frames.invert(cam_from_ct)
        directions = np.asarray(directions, dtype=np.float64)
        x_axis = cam_from_ct[0, :3] if planes else None
        hits, planes = self._cast(ct_from_cam[:3, 3], _transform(ct_from_cam[:3, :3], directions), exact, x_axis)
        depth = hits.t * directions[..., 2]
        depth[~hits.hit] = np.nan
        view = ViewRender(depth, hits.triangle_ids, hits.barycentric, directions, cam_from_ct, self.face_normals)
        return view, planes

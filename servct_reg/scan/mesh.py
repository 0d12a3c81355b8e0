"""A textured scan mesh in the scanner's own frame (paper section 2.6).

Colour conventions (docs/scan.md): ``triangle_uvs`` are texture coordinates as
an OBJ file stores them, ``v`` pointing up the image; ``texture`` is the atlas in
file orientation (row 0 is the top of the image), so texel ``(u, v)`` sits at
row ``(1 - v) * H`` and column ``u * W`` (continuous coordinates, pixel centres
at half-integers). A hit inside triangle ``t`` with barycentric ``(b1, b2)``
(Open3D's ``primitive_uvs``: point ``(1 - b1 - b2) V0 + b1 V1 + b2 V2``) takes
the same weights of the triangle's three UVs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError


@dataclass(frozen=True, eq=False)
class ScanMesh:
    """A scan surface with its colour, in the scanner's frame (mm).

    Attributes
    ----------
    vertices : (N, 3) ndarray of float64
        Vertex positions, millimetres, scanner frame.
    triangles : (M, 3) ndarray of int64
        Vertex indices per triangle.
    triangle_uvs : (M, 3, 2) ndarray of float64 or None
        Texture coordinates of each triangle's corners (OBJ convention, v up).
    texture : (H, W, 3) ndarray of uint8 or None
        Texture atlas, RGB, file orientation (row 0 at the top).
    vertex_colors : (N, 3) ndarray of uint8 or None
        Per-vertex RGB, for scans without an atlas (coloured PLY).
    source : str
        The file it came from, for messages.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    triangle_uvs: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    source: str = "scan"

    def __post_init__(self):
        v = np.asarray(self.vertices, dtype=np.float64)
        t = np.asarray(self.triangles)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise InputError(self.source, f"vertices must be a non-empty (N, 3) array, got shape {v.shape}")
        if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0:
            raise InputError(self.source, "the scan has no faces")
        if not np.issubdtype(t.dtype, np.integer) or t.min() < 0 or t.max() >= len(v):
            raise InputError(self.source, "triangle index out of range")
        if not np.all(np.isfinite(v)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(v), axis=1))[0])
            raise InputError(self.source, f"vertex {bad} is not finite")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "triangles", t.astype(np.int64))
        if (self.triangle_uvs is None) != (self.texture is None):
            raise InputError(self.source, "texture coordinates and a texture image go together")
        if self.triangle_uvs is not None:
            uv = np.asarray(self.triangle_uvs, dtype=np.float64)
            if uv.shape != (len(t), 3, 2) or not np.all(np.isfinite(uv)):
                raise InputError(self.source, f"triangle_uvs must be finite, shape ({len(t)}, 3, 2)")
            tex = np.asarray(self.texture)
            if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8 or tex.size == 0:
                raise InputError(self.source, "texture must be an (H, W, 3) uint8 RGB image")
            object.__setattr__(self, "triangle_uvs", uv)
        if self.vertex_colors is not None:
            c = np.asarray(self.vertex_colors)
            if c.shape != v.shape or c.dtype != np.uint8:
                raise InputError(self.source, "vertex_colors must be (N, 3) uint8 RGB")
        if self.triangle_uvs is None and self.vertex_colors is None:
            raise InputError(self.source, "the scan has no colour (no texture and no vertex colours)")

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    def transformed(self, to_from_scan) -> ScanMesh:
        """The same scan with its vertices mapped by a 4x4 rigid transform (e.g. ``ct_from_scan``)."""
        from .. import frames

        return ScanMesh(frames.apply(to_from_scan, self.vertices), self.triangles, self.triangle_uvs,
                        self.texture, self.vertex_colors, self.source)

    def flipped(self) -> ScanMesh:
        """The same scan with every triangle's winding reversed (its normals flipped)."""
        uvs = None if self.triangle_uvs is None else self.triangle_uvs[:, ::-1]
        return ScanMesh(self.vertices, self.triangles[:, ::-1], uvs, self.texture, self.vertex_colors, self.source)

    def colour_at(self, triangle_ids, barycentric) -> np.ndarray:
        """RGB in [0, 1] at surface points given by triangle and barycentric coordinates.

        Parameters
        ----------
        triangle_ids : (...) array_like of int
            Hit triangle per point; negative for none.
        barycentric : (..., 2) array_like
            Open3D's ``primitive_uvs`` of each hit.

        Returns
        -------
        (..., 3) ndarray of float32
            Bilinear texture lookup (or barycentric vertex-colour blend); NaN where
            ``triangle_ids`` is negative.
        """
        ids = np.asarray(triangle_ids)
        bary = np.asarray(barycentric, dtype=np.float64)
        hit = ids >= 0
        t = np.where(hit, ids, 0)
        w = np.stack([1.0 - bary[..., 0] - bary[..., 1], bary[..., 0], bary[..., 1]], axis=-1)
        if self.triangle_uvs is not None:
            uv = np.einsum("...k,...kj->...j", w, self.triangle_uvs[t])
            h, wd = self.texture.shape[:2]
            col = uv[..., 0] * wd - 0.5
            row = (1.0 - uv[..., 1]) * h - 0.5
            out = _bilinear(self.texture, row, col)
        else:
            corners = self.vertex_colors[self.triangles[t]].astype(np.float64) / 255.0  # (..., 3 corners, 3)
            out = np.einsum("...k,...kc->...c", w, corners)
        out = out.astype(np.float32)
        out[~hit] = np.nan
        return out


def _bilinear(image, row, col) -> np.ndarray:
    """Bilinear sample of an (H, W, 3) uint8 image at continuous (row, col), edges clamped; [0, 1]."""
    h, w = image.shape[:2]
    row = np.clip(row, 0.0, h - 1.0)
    col = np.clip(col, 0.0, w - 1.0)
    r0 = np.minimum(np.floor(row).astype(np.int64), h - 2 if h > 1 else 0)
    c0 = np.minimum(np.floor(col).astype(np.int64), w - 2 if w > 1 else 0)
    r1, c1 = np.minimum(r0 + 1, h - 1), np.minimum(c0 + 1, w - 1)
    fr, fc = (row - r0)[..., None], (col - c0)[..., None]
    texel = lambda r, c: image[r, c].astype(np.float64) / 255.0  # noqa: E731 (gather first: atlases are large)
    top = texel(r0, c0) * (1 - fc) + texel(r0, c1) * fc
    bottom = texel(r1, c0) * (1 - fc) + texel(r1, c1) * fc
    return top * (1 - fr) + bottom * fr

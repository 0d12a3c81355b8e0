"""Synthetic CT volumes with analytic ground truth, for the CT tests.

Every object is a signed distance function in LPS millimetres; its voxels get
``air + (hu - air) * Phi(-d / sigma)`` (Phi the normal CDF), which is the profile
of a sharp edge blurred by a Gaussian of ``sigma`` mm. The iso-surface of level
L therefore lies exactly at signed distance ``d_L = -sigma * Phi^-1((L - air) /
(hu - air))`` from the object's surface. Voxel centres are placed by an
independent implementation of SimpleITK's geometry (origin + D @ (spacing * ijk)).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.special import ndtr, ndtri

AIR = -1000.0
TISSUE = 40.0
METAL = 3071.0  # saturated, as in the O-arm scans

#: An oblique, anisotropic, off-origin geometry (i, j, k spacing; direction columns).
SPACING = np.array([0.5, 0.7, 0.9])
DIRECTION = Rotation.from_euler("zyx", [25.0, -35.0, 50.0], degrees=True).as_matrix()
ORIGIN = np.array([-80.5, 42.25, 310.0])


def voxel_centres(shape_zyx, spacing=SPACING, direction=DIRECTION, origin=ORIGIN):
    """LPS position of every voxel centre, shape (nz, ny, nx, 3)."""
    k, j, i = np.meshgrid(*[np.arange(n, dtype=np.float64) for n in shape_zyx], indexing="ij")
    ijk = np.stack([i, j, k], -1)
    return origin + (ijk * spacing) @ np.asarray(direction).T


def centre_of(shape_zyx, spacing=SPACING, direction=DIRECTION, origin=ORIGIN):
    mid = (np.asarray(shape_zyx[::-1], dtype=np.float64) - 1) / 2
    return origin + direction @ (spacing * mid)


def iso_offset(level, hu, sigma, air=AIR):
    """Signed distance (mm, + outside) of the ``level`` iso-surface of a blurred edge."""
    return float(-sigma * ndtri((level - air) / (hu - air)))


def sphere_sdf(p, centre, radius):
    return np.linalg.norm(p - centre, axis=-1) - radius


@dataclass
class Scope:
    """A metal cylinder from ``back`` along ``axis`` to a flat, possibly bevelled, face.

    The face passes through ``face_centre`` = back + length * axis with normal
    ``cos(bevel) axis + sin(bevel) tilt``.
    """

    back: np.ndarray
    axis: np.ndarray
    length: float
    radius: float
    bevel_deg: float = 0.0
    tilt: np.ndarray | None = None

    def __post_init__(self):
        self.axis = np.asarray(self.axis, float) / np.linalg.norm(self.axis)
        self.back = np.asarray(self.back, float)
        if self.tilt is None:
            helper = np.eye(3)[np.argmin(np.abs(self.axis))]
            self.tilt = np.cross(self.axis, helper)
        t = np.asarray(self.tilt, float)
        t = t - (t @ self.axis) * self.axis
        self.tilt = t / np.linalg.norm(t)

    @property
    def face_centre(self):
        return self.back + self.length * self.axis

    @property
    def face_normal(self):
        b = np.radians(self.bevel_deg)
        return np.cos(b) * self.axis + np.sin(b) * self.tilt

    def sdf(self, p):
        rel = p - self.back
        along = rel @ self.axis
        radial = np.linalg.norm(rel - along[..., None] * self.axis, axis=-1) - self.radius
        face = (p - self.face_centre) @ self.face_normal
        return np.maximum(np.maximum(radial, face), -along)


def volume(shape_zyx, objects, sigma=0.5, noise_hu=0.0, seed=0, spacing=SPACING, direction=DIRECTION,
           origin=ORIGIN, air=AIR):  # fmt: skip
    """int16 CT array (z, y, x) of non-overlapping ``objects`` = [(sdf callable, hu), ...]."""
    p = voxel_centres(shape_zyx, spacing, direction, origin)
    v = np.full(shape_zyx, air)
    for sdf, hu in objects:
        v += (hu - air) * ndtr(-sdf(p) / sigma)
    if noise_hu:
        v += np.random.default_rng(seed).normal(0.0, noise_hu, shape_zyx)
    return np.clip(np.rint(v), -1024, METAL).astype(np.int16)


def ct_volume(array, spacing=SPACING, direction=DIRECTION, origin=ORIGIN, source="synthetic"):
    from servct_reg.ct.io import CTVolume

    return CTVolume(array, origin, spacing, direction, source)


def mesh_sample_points(vertices, triangles, per_triangle=3, seed=0):
    """Points spread over the triangles (not just the vertices), for surface distances."""
    rng = np.random.default_rng(seed)
    tri = vertices[triangles]
    u = rng.random((len(triangles), per_triangle, 2))
    flip = u.sum(-1) > 1
    u[flip] = 1 - u[flip]
    return (tri[:, None, 0] + u[..., :1] * (tri[:, None, 1] - tri[:, None, 0])
            + u[..., 1:] * (tri[:, None, 2] - tri[:, None, 0])).reshape(-1, 3)  # fmt: skip


def write_dicom_series(folder, array_zyx, series_uid="1.2.826.0.1.3680043.2.1125.1.424242", spacing=SPACING,
                       direction=DIRECTION, origin=ORIGIN):
    """Write ``array_zyx`` as a DICOM CT series, one ``NNN.dcm`` per slice, in ``folder``.

    Each slice carries the series and instance UIDs, its position (0020,0032) and
    orientation (0020,0037), so that GDCM sorts and places it as a scanner's.
    Returns the SimpleITK image written.
    """
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(np.asarray(array_zyx))
    img.SetSpacing(tuple(float(v) for v in spacing))
    img.SetDirection(tuple(float(v) for v in np.asarray(direction).ravel()))
    img.SetOrigin(tuple(float(v) for v in origin))
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    D = np.asarray(direction)
    for k in range(img.GetDepth()):
        sl = img[:, :, k]
        tags = {
            "0008|0060": "CT",
            "0020|000e": series_uid,
            "0020|000d": series_uid + ".1",
            "0008|0018": f"{series_uid}.2.{k}",
            "0020|0037": "\\".join(f"{v:.10f}" for v in (*D[:, 0], *D[:, 1])),
            "0020|0032": "\\".join(f"{v:.10f}" for v in img.TransformIndexToPhysicalPoint((0, 0, k))),
            "0020|0013": str(k + 1),
            "0018|0050": f"{spacing[2]:.6f}",
        }
        for tag, value in tags.items():
            sl.SetMetaData(tag, value)
        writer.SetFileName(str(Path(folder) / f"{k:03d}.dcm"))
        writer.Execute(sl)
    return img

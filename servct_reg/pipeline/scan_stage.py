"""The scan's part of a frame (paper sections 2.6 and 3): the textured scan
registered to the frame's CT surface, the texture it lends the alignment, and
``Reference_RGB`` (docs/scan.md)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..align.photo import texture_fraction
from ..align.texture import TextureOptions, TextureTarget, use_texture
from ..reference import ReferenceOptions, StereoReference
from ..scan.io import check_scan_scale
from ..scan.mesh import ScanMesh
from ..scan.reference import render_reference_rgb
from ..scan.register import RegistrationOptions, ScanRegistration, register_scan
from .geometry import FrameGeometry

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class ScanStage:
    """The scan registered to one frame's CT surface.

    Attributes
    ----------
    registration : ScanRegistration
        ``ct_from_scan`` with its fitness, inlier RMSE, overlap and per-vertex residual.
    scan_in_ct : ScanMesh
        The scan moved into the frame's CT.
    target : TextureTarget
        Its ray-casting scene and texture, for the alignment and Reference_RGB.
    """

    registration: ScanRegistration
    scan_in_ct: ScanMesh
    target: TextureTarget


@dataclass(frozen=True)
class TextureDecision:
    """Whether the frame's alignment uses the scan's texture, and the figures behind it."""

    mode: str
    used: bool
    view_texture_fraction: float
    scan_coverage: float
    scan_textured_fraction: float

    def summary(self) -> dict:
        return {"mode": self.mode, "used": self.used, "view_texture_fraction": round(self.view_texture_fraction, 6),
                "scan_coverage": round(self.scan_coverage, 6),
                "scan_textured_fraction": round(self.scan_textured_fraction, 6)}


def scan_stage(scan: ScanMesh, geometry: FrameGeometry, registration: RegistrationOptions,
               texture: TextureOptions, landmarks=None) -> ScanStage:
    """Register the scan to the frame's CT surface (per frame: each CT has its own frame).

    Parameters
    ----------
    scan : ScanMesh
        The case's scan, in its own frame.
    geometry : FrameGeometry
        The frame's CT side (its surface is the registration target).
    registration : RegistrationOptions
    texture : TextureOptions
    landmarks : (scan_points, ct_points), optional
        Landmark pairs replacing the feature-based global step.

    Returns
    -------
    ScanStage
    """
    surface = geometry.surface
    check_scan_scale(scan, surface.vertices, source=scan.source)  # a scan in metres is refused, not misfit
    reg = register_scan(scan, surface.vertices, surface.triangles, registration, landmarks=landmarks)
    scan_in_ct = scan.transformed(reg.ct_from_scan)
    if not faces_like(scan_in_ct, surface.vertices, surface.triangles):
        # Exporters differ in winding; the references need the scan's triangles to face the air.
        log.warning("%s: the scan's triangles face into the tissue; their winding is reversed", scan.source)
        scan_in_ct = scan_in_ct.flipped()
    return ScanStage(reg, scan_in_ct, TextureTarget(scan_in_ct, options=texture))


def _face_normals(vertices, triangles):
    v0, v1, v2 = (vertices[triangles[:, k]] for k in range(3))
    n = np.cross(v1 - v0, v2 - v0)
    return (v0 + v1 + v2) / 3.0, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def faces_like(scan_in_ct: ScanMesh, ct_vertices, ct_triangles, n_samples: int = 20_000) -> bool:
    """Whether the registered scan's triangles face the way the CT surface's do (out
    into the air): the median cosine between a scan triangle's normal and the nearest
    CT triangle's is positive. Evenly spaced triangles are sampled (deterministic)."""
    step = max(1, scan_in_ct.n_triangles // n_samples)
    centres, normals = _face_normals(scan_in_ct.vertices, scan_in_ct.triangles[::step])
    ct_centres, ct_normals = _face_normals(np.asarray(ct_vertices, float), np.asarray(ct_triangles))
    _, nearest = cKDTree(ct_centres).query(centres)
    return bool(np.median(np.einsum("ij,ij->i", normals, ct_normals[nearest])) > 0)


def decide_texture(mode: str, stage: ScanStage | None, geometry: FrameGeometry, left, level, stereo,
                   photo_options, consensus_options) -> TextureDecision:
    """``build --texture auto|on|off`` for one frame, judged at the initial pose
    (:func:`~servct_reg.align.texture.use_texture`; docs/alignment.md) with the
    consensus's thresholds, so that the texture is used exactly where it could lift
    the low-texture reason. ``level`` is the pair's half-resolution pyramid level
    (the scale :func:`~servct_reg.align.photo.texture_fraction` judges at)."""
    if mode == "off" or stage is None:
        return TextureDecision(mode, False, float("nan"), float("nan"), float("nan"))
    start = geometry.pose.cam_from_ct([0.0, 0.0, 0.0, 0.0])  # the initial pose (the marks)
    view = geometry.scene.render_view(start, stereo.K1, stereo.image_size, exact=False)
    fraction = texture_fraction(left, view.hit, photo_options)
    coverage, textured = stage.target.support(start, level)
    c = consensus_options
    used = use_texture(mode, True, fraction, coverage, textured, min_texture_fraction=c.min_texture_fraction,
                       min_coverage=c.min_scan_coverage, min_scan_textured=c.min_scan_textured)
    return TextureDecision(mode, used, float(fraction), float(coverage), float(textured))


def reference_rgb(stage: ScanStage, ct_reference: StereoReference, cam_from_ct, stereo,
                  options: ReferenceOptions, beyond_ct_mm: float) -> StereoReference:
    """The frame's Reference_RGB at its final pose (:func:`~servct_reg.scan.reference.render_reference_rgb`)."""
    return render_reference_rgb(stage.target.scene, ct_reference, cam_from_ct, stereo, options, beyond_ct_mm)

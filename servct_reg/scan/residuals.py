"""The per-vertex residual of a registered scan: a coloured PLY and a top-down figure.

After :func:`~servct_reg.scan.register.register_scan`, each scan vertex's signed
distance from the CT surface shows where the two surfaces disagree (paper
section 2.6: the scan is a second, independent reference). The PLY carries the
scan in CT coordinates coloured by residual (grey outside the overlap); the figure
is drawn with OpenCV (no plotting library), looking down the scan's thinnest axis.
"""

from __future__ import annotations

import cv2
import numpy as np

from .. import frames
from ..outputs import atomic_file
from ..pngio import write_bgr8
from .mesh import ScanMesh

NO_OVERLAP_RGB = (128, 128, 128)


def residual_colours(residual_mm, limit_mm: float) -> np.ndarray:
    """RGB uint8 per vertex: blue (inside, -limit) through white (0) to red (outside, +limit); grey for NaN."""
    r = np.asarray(residual_mm, dtype=np.float64)
    x = np.clip(np.nan_to_num(r / float(limit_mm)), -1.0, 1.0)
    out = np.empty((len(r), 3))
    pos, neg = x >= 0, x < 0
    out[pos] = np.c_[np.ones(pos.sum()), 1 - x[pos], 1 - x[pos]]  # white -> red
    out[neg] = np.c_[1 + x[neg], 1 + x[neg], np.ones(neg.sum())]  # white -> blue
    out = np.round(out * 255).astype(np.uint8)
    out[~np.isfinite(r)] = NO_OVERLAP_RGB
    return out


def _check(scan, residual_mm, limit_mm):
    r = np.asarray(residual_mm, dtype=np.float64)
    if r.shape != (scan.n_vertices,):
        raise ValueError(f"{len(r)} residuals for {scan.n_vertices} scan vertices")
    if not (np.isfinite(limit_mm) and limit_mm > 0):
        raise ValueError("limit_mm must be positive")
    return r


def write_residual_ply(path, scan: ScanMesh, ct_from_scan, residual_mm, limit_mm: float = 0.5) -> None:
    """Write the scan in CT mm, coloured by residual, as a binary PLY (atomically).

    Parameters
    ----------
    path : path
        Output ``.ply``.
    scan : ScanMesh
        The scan in its own frame.
    ct_from_scan : (4, 4) array_like
        The registration.
    residual_mm : (N,) array_like
        Signed residual per scan vertex, NaN outside the overlap
        (:attr:`ScanRegistration.residual_mm`).
    limit_mm : float
        Residual shown fully saturated.
    """
    import trimesh

    r = _check(scan, residual_mm, limit_mm)
    mesh = trimesh.Trimesh(frames.apply(ct_from_scan, scan.vertices), scan.triangles,
                           vertex_colors=residual_colours(r, limit_mm), process=False)
    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary")
    with atomic_file(path) as tmp:
        tmp.write_bytes(data)


def residual_figure(scan: ScanMesh, ct_from_scan, residual_mm, limit_mm: float = 0.5, size: int = 800) -> np.ndarray:
    """A top-down map of the residual on the scan's vertices, BGR uint8 with a colour bar.

    The view looks along the scan's thinnest principal axis from the side its
    triangles face (down onto a scan of an opened torso, from the scanner's side),
    not mirrored; each pixel shows the vertex nearest the viewer there.
    """
    r = _check(scan, residual_mm, limit_mm)
    p = frames.apply(ct_from_scan, scan.vertices)
    c = p.mean(0)
    _, vecs = np.linalg.eigh(np.cov((p - c).T))
    # The thinnest axis towards the viewer, on the side the scan's triangles face (the
    # scanner's side: eigenvectors have no sign of their own); the largest across; the
    # basis right-handed, so the map is seen from above and not mirrored.
    t = scan.triangles
    normals = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]]).sum(0)
    w = vecs[:, 0] if normals @ vecs[:, 0] >= 0 else -vecs[:, 0]
    u = vecs[:, 2]
    uvw = (p - c) @ np.stack([u, np.cross(w, u), w], axis=1)
    lo, hi = uvw[:, :2].min(0), uvw[:, :2].max(0)
    scale = (size - 40) / max(float((hi - lo).max()), 1e-9)
    cols = np.round((uvw[:, 0] - lo[0]) * scale).astype(np.int64) + 20
    rows = np.round((hi[1] - uvw[:, 1]) * scale).astype(np.int64) + 20
    h = int(rows.max()) + 21
    bar = 90
    img = np.full((max(h, 240), size + bar, 3), 255, np.uint8)
    order = np.argsort(uvw[:, 2], kind="stable")  # far first, near last: the near one stays
    rgb = residual_colours(r, limit_mm)
    img[rows[order], cols[order]] = rgb[order][:, ::-1]
    # colour bar: +limit at the top, -limit at the bottom
    ys = np.arange(20, 220)
    vals = limit_mm * (1 - 2 * (ys - 20) / 199.0)
    img[ys, size + 20:size + 40] = residual_colours(vals, limit_mm)[:, None, ::-1]
    for y, text in ((24, f"+{limit_mm:g} mm"), (124, "0"), (222, f"-{limit_mm:g} mm")):
        cv2.putText(img, text, (size + 42, y), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "grey: no overlap", (10, img.shape[0] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                cv2.LINE_AA)
    return img


def write_residual_figure(path, scan: ScanMesh, ct_from_scan, residual_mm, limit_mm: float = 0.5,
                          size: int = 800) -> None:
    """Write :func:`residual_figure` as a PNG (atomically)."""
    write_bgr8(path, residual_figure(scan, ct_from_scan, residual_mm, limit_mm, size))

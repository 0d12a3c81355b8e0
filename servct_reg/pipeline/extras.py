"""What a build writes beside the SERV-CT folders: the per-pixel uncertainty,
overlay images and the reports (docs/alignment.md)."""

from __future__ import annotations

import json
from pathlib import Path

from .. import pngio
from ..jsonio import to_jsonable

UNCERTAINTY_DIR = "Uncertainty"
OVERLAY_DIR = "Overlays"
SCAN_DIR = "Scan"


def write_uncertainty(folder: Path, experiment: str, result) -> None:
    """Standard deviations across the inlier alignments, in the dataset's 16-bit
    scaling (x256): ``DisparityStd`` in px, ``DepthStd`` in mm; 0 = undefined."""
    cons = result.consensus
    for kind, values in (("DisparityStd", cons.disparity_std), ("DepthStd", cons.depth_std)):
        encoded, _ = pngio.encode_subpixel(values)
        pngio.write_uint16(folder / UNCERTAINTY_DIR / experiment / kind / f"{result.id:03d}.png", encoded)


def write_overlays(folder: Path, experiment: str, result) -> None:
    """The blended and the edge overlay of a frame (nothing when the build made none)."""
    if result.overlays is None:
        return
    blended, edges = result.overlays
    pngio.write_bgr8(folder / OVERLAY_DIR / experiment / f"{result.id:03d}_blend.png", blended)
    pngio.write_bgr8(folder / OVERLAY_DIR / experiment / f"{result.id:03d}_edges.png", edges)


def write_scan_residuals(folder: Path, experiment: str, result, scan) -> None:
    """The scan's per-vertex residual after registration to the frame's CT surface:
    a residual-coloured PLY (in CT mm) and a top-down figure (docs/scan.md)."""
    if result.scan is None:
        return
    from ..scan.residuals import write_residual_figure, write_residual_ply

    reg = result.scan.registration
    stem = folder / SCAN_DIR / experiment / f"{result.id:03d}"
    write_residual_ply(stem.with_name(stem.name + "_residual.ply"), scan, reg.ct_from_scan, reg.residual_mm)
    write_residual_figure(stem.with_name(stem.name + "_residual.png"), scan, reg.ct_from_scan, reg.residual_mm)


def write_json(path: Path, doc) -> None:
    """Indented JSON with a final newline (same content, same bytes)."""
    path.write_text(json.dumps(to_jsonable(doc), indent=2) + "\n", encoding="utf-8")

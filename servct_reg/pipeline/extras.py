"""What a build writes beside the SERV-CT folders: the per-pixel uncertainty,
overlay images and the reports (docs/alignment.md)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import pngio
from ..dataset import CONFIDENT_DIR, UNCERTAINTY_DIR
from ..jsonio import to_jsonable
from ..reference import Occlusion

OVERLAY_DIR = "Overlays"
SCAN_DIR = "Scan"


def reference_valid(occlusion_left, disparity) -> np.ndarray:
    """Pixels black in the left occlusion map (visible in both views) whose
    disparity the dataset holds (not NaN, and within the 16-bit range, so
    not written as 0).

    Parameters
    ----------
    occlusion_left : (H, W) array_like of Occlusion codes
    disparity : (H, W) array_like of float
        Reference disparity in px, NaN = none.

    Returns
    -------
    (H, W) ndarray of bool
        The valid set of the "occlusions not included" evaluation (paper section 3).
    """
    encoded, _ = pngio.encode_subpixel(disparity)
    return (np.asarray(occlusion_left) == Occlusion.VALID) & (encoded > 0)


def confident_mask(occlusion_left, disparity, disparity_std, max_std_px: float) -> np.ndarray:
    """The pixels whose reference is known to within ``max_std_px`` (paper sections 2.7 and 3).

    Parameters
    ----------
    occlusion_left : (H, W) array_like of Occlusion codes
    disparity : (H, W) array_like of float
        Reference disparity (px), NaN = none.
    disparity_std : (H, W) array_like of float
        The reference's per-pixel disparity standard deviation (px,
        :func:`~servct_reg.uncertainty.reference_uncertainty`), NaN = undefined.
    max_std_px : float
        The largest standard deviation kept (inclusive).

    Returns
    -------
    (H, W) ndarray of bool
        :func:`reference_valid` and a defined standard deviation ``<= max_std_px``.
        The standard deviation is compared before its 16-bit rounding, so a value
        below 1/512 px (stored as the "undefined" 0 in ``DisparityStd``) counts.
    """
    std = np.asarray(disparity_std, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        small = np.isfinite(std) & (std <= max_std_px)
    return reference_valid(occlusion_left, disparity) & small


def confident_figures(occlusion_left, disparity, confident, max_std_px) -> dict:
    """A frame's ``confident`` entry of ``build_report.json``: the threshold and
    the share of the valid pixels (:func:`reference_valid`) the mask keeps.

    Parameters
    ----------
    occlusion_left, disparity : (H, W) array_like
        The frame's CT reference (Occlusion codes; px, NaN = none).
    confident : (H, W) array_like of bool or None
        The mask (None: no mask was made).
    max_std_px : float or None
        The threshold it was made with.
    """
    if confident is None:
        return {"max_std_px": max_std_px}
    n_valid = int(np.count_nonzero(reference_valid(occlusion_left, disparity)))
    n_kept = int(np.count_nonzero(confident))
    return {"max_std_px": max_std_px, "valid_px": n_valid, "kept_px": n_kept,
            "kept_fraction": n_kept / n_valid if n_valid else None}


def uncertainty_maps(result) -> dict:
    """The per-pixel standard deviations a frame's ``Uncertainty`` folder holds:
    ``DisparityStd`` (px) and ``DepthStd`` (mm), NaN = undefined (paper section 2.7).
    The one source of both files and of the confident mask."""
    unc = result.uncertainty
    return {"DisparityStd": unc.disparity_std, "DepthStd": unc.depth_std}


def frame_confident(result, max_std_px: float | None):
    """The confident mask of a built frame's CT reference (:func:`confident_mask` of
    its ``DisparityStd``), recorded in ``result.figures["confident"]``
    (:func:`confident_figures`: the threshold, and the share kept).

    Returns
    -------
    (H, W) ndarray of bool, or None when ``max_std_px`` is None (no mask).
    """
    ct = result.frame.references["CT"]
    mask = None
    if max_std_px is not None:
        mask = confident_mask(ct.occlusion_left, ct.disparity, uncertainty_maps(result)["DisparityStd"], max_std_px)
    result.figures["confident"] = confident_figures(ct.occlusion_left, ct.disparity, mask, max_std_px)
    return mask


def write_uncertainty(folder: Path, experiment: str, result, confident=None) -> None:
    """The frame's :func:`uncertainty_maps` in the dataset's 16-bit scaling (x256):
    ``DisparityStd`` in px, ``DepthStd`` in mm; 0 = undefined. With ``confident``
    (an (H, W) bool mask, :func:`frame_confident`), ``Confident``: 8-bit, 255 =
    confident, 0 elsewhere."""
    base = folder / UNCERTAINTY_DIR / experiment
    for kind, values in uncertainty_maps(result).items():
        encoded, _ = pngio.encode_subpixel(values)
        pngio.write_uint16(base / kind / f"{result.id:03d}.png", encoded)
    if confident is not None:
        pngio.write_gray8(base / CONFIDENT_DIR / f"{result.id:03d}.png",
                          np.where(confident, 255, 0).astype(np.uint8))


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

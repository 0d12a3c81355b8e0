"""Tissue and endoscope masks from one CT by thresholds, components and hand edits (paper 2.3).

The paper segments the endoscope with a very high threshold (2885: the metal is
saturated) and the tissue-air interface with a very low one (-650 to -750 HU),
seeded, in ITK-SNAP, and paints by hand the few regions a single threshold
misses (thin membranes, streaks next to the metal). Here:

1. endoscope = voxels >= ``endoscope_threshold_hu``; keep the seeded (or largest)
   connected component, fill its internal holes;
2. tissue = voxels > ``tissue_threshold_hu``, minus the endoscope grown by
   ``endoscope_margin_mm`` (its partial-volume halo is above the tissue threshold);
3. keep the tissue components containing the seeds (default: the largest);
4. fill enclosed air: air components that touch neither the volume border nor
   the endoscope (gas in bowel, lungs, noise holes) cannot be seen by the camera;
5. apply the hand-edited label map last (1 = add, 2 = remove), so a user's
   edit always has the final word.

Connectivity is face (6-) connectivity for tissue and air alike, the
convention of ITK-SNAP's connected components.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

from ..errors import InputError
from .io import CTVolume, read_like

log = logging.getLogger(__name__)

EDIT_ADD = 1
EDIT_REMOVE = 2


@dataclass(frozen=True)
class SegmentationOptions:
    """Parameters of :func:`segment`.

    Attributes
    ----------
    tissue_threshold_hu : float
        Tissue is above this value (paper: -650 to -750 HU).
    endoscope_threshold_hu : float
        The endoscope is at or above this value (paper: 2885).
    endoscope_margin_mm : float
        The endoscope mask grown by this distance is removed from the tissue.
    tissue_seeds_mm : tuple of (3,) points
        LPS points inside the tissue of interest; the components holding them
        are kept. Empty: keep the largest component.
    endoscope_seed_mm : (3,) point or None
        LPS point inside the endoscope; None: keep the largest metal component.
    fill_cavities : bool
        Fill air pockets enclosed by tissue (step 4).
    require_endoscope : bool
        Raise when no voxel reaches the endoscope threshold.
    """

    tissue_threshold_hu: float = -700.0
    endoscope_threshold_hu: float = 2885.0
    endoscope_margin_mm: float = 2.0
    tissue_seeds_mm: tuple = ()
    endoscope_seed_mm: tuple | None = None
    fill_cavities: bool = True
    require_endoscope: bool = True

    def __post_init__(self):
        self.validate()  # refused when made, before any CT is read

    def validate(self) -> SegmentationOptions:
        for name in ("tissue_threshold_hu", "endoscope_threshold_hu", "endoscope_margin_mm"):
            if not np.isfinite(getattr(self, name)):
                raise InputError(name, "must be finite")
        if self.endoscope_threshold_hu <= self.tissue_threshold_hu:
            raise InputError("endoscope_threshold_hu", "must be above the tissue threshold")
        if self.endoscope_margin_mm < 0:
            raise InputError("endoscope_margin_mm", "must be >= 0")
        return self


@dataclass(frozen=True, eq=False)
class Segmentation:
    """Masks (bool, (z, y, x) like the CT array) and what was measured making them.

    Voxel counts: ``above_tissue_threshold`` before anything; ``endoscope_margin``
    voxels removed around the endoscope; ``tissue_components`` found and
    ``tissue_discarded`` voxels in the components dropped; ``cavities_filled``
    enclosed air pockets holding ``cavity_voxels_filled``; ``edit_added`` /
    ``edit_removed`` voxels the label map actually changed; ``tissue_voxels``
    and ``endoscope_voxels`` at the end. ``tissue_hu`` and ``air_hu`` are the
    median values either side of the threshold (used to place mask-only
    boundaries on the surface).
    """

    tissue: np.ndarray
    endoscope: np.ndarray
    options: SegmentationOptions
    above_tissue_threshold: int = 0
    endoscope_voxels: int = 0
    endoscope_components: int = 0
    endoscope_discarded: int = 0
    endoscope_margin: int = 0
    tissue_components: int = 0
    tissue_kept_components: int = 0
    tissue_discarded: int = 0
    cavities_filled: int = 0
    cavity_voxels_filled: int = 0
    edit_added: int = 0
    edit_removed: int = 0
    tissue_voxels: int = 0
    tissue_hu: float = float("nan")
    air_hu: float = float("nan")
    voxel_volume_mm3: float = float("nan")

    def summary(self) -> dict:
        """The measured figures and the options, JSON-ready."""
        out = {k: v for k, v in self.__dict__.items() if k not in ("tissue", "endoscope", "options")}
        out["options"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self.options).items()}
        return out


def bounding_box(mask: np.ndarray, pad: int, shape) -> tuple[slice, ...] | None:
    """Bounding box of ``mask`` grown by ``pad`` voxels, clipped to ``shape``."""
    slices = []
    for axis in range(mask.ndim):
        other = tuple(a for a in range(mask.ndim) if a != axis)
        hit = np.flatnonzero(mask.any(axis=other))
        if hit.size == 0:
            return None
        slices.append(slice(max(0, hit[0] - pad), min(shape[axis], hit[-1] + pad + 1)))
    return tuple(slices)


def _seed_index(ct: CTVolume, point, name: str) -> tuple[int, int, int]:
    point = np.asarray(point, dtype=np.float64).reshape(3)
    if not ct.contains(point):
        raise InputError(name, f"seed {point.tolist()} mm lies outside the CT volume")
    zyx = np.rint(ct.physical_to_zyx(point)).astype(int)
    return tuple(np.clip(zyx, 0, np.asarray(ct.shape) - 1))


def _keep_components(mask, seeds, name):
    """Label ``mask``; keep the components at ``seeds`` (index tuples) or the largest.

    Returns (kept mask, number of components, number kept, voxels discarded).
    """
    labels, n = ndimage.label(mask)
    if n == 0:
        return mask, 0, 0, 0
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    if seeds:
        keep = sorted({int(labels[s]) for s in seeds})
        if 0 in keep:
            raise InputError(name, "a seed lies outside the thresholded region")
    else:
        keep = [int(np.argmax(sizes))]
    lut = np.zeros(n + 1, bool)
    lut[keep] = True
    kept = lut[labels]
    discarded = int(sizes.sum() - sizes[keep].sum())
    return kept, n, len(keep), discarded


def _endoscope_mask(ct: CTVolume, options: SegmentationOptions):
    metal = ct.array >= options.endoscope_threshold_hu
    box = bounding_box(metal, 1, ct.shape)
    if box is None:
        if options.require_endoscope:
            raise InputError(
                ct.source,
                f"no voxel at or above the endoscope threshold {options.endoscope_threshold_hu:g} HU "
                f"(maximum {float(ct.array.max()):.0f}); is the endoscope in the scan?",
            )
        return np.zeros(ct.shape, bool), 0, 0
    seeds = []
    if options.endoscope_seed_mm is not None:
        s = _seed_index(ct, options.endoscope_seed_mm, "endoscope_seed_mm")
        seeds = [tuple(si - b.start for si, b in zip(s, box))]
        if not all(0 <= si < b.stop - b.start for si, b in zip(seeds[0], box)):
            raise InputError("endoscope_seed_mm", "the seed is not in the endoscope segment")
    kept, n, _, discarded = _keep_components(metal[box], seeds, "endoscope_seed_mm")
    kept = ndimage.binary_fill_holes(kept)
    endoscope = np.zeros(ct.shape, bool)
    endoscope[box] = kept
    return endoscope, n, discarded


def _grown(mask: np.ndarray, ct: CTVolume, margin_mm: float) -> np.ndarray:
    """``mask`` grown by ``margin_mm`` (Euclidean, in mm, honouring anisotropic spacing)."""
    if margin_mm <= 0 or not mask.any():
        return mask.copy()
    spacing_zyx = ct.spacing[::-1]
    pad = int(np.ceil(margin_mm / spacing_zyx.min())) + 1
    box = bounding_box(mask, pad, ct.shape)
    dist = ndimage.distance_transform_edt(~mask[box], sampling=spacing_zyx)
    out = np.zeros(ct.shape, bool)
    out[box] = dist <= margin_mm
    return out


def _touching_border(labels: np.ndarray) -> set[int]:
    found = set()
    for axis in range(3):
        for index in (0, -1):
            found.update(np.unique(np.take(labels, index, axis=axis)).tolist())
    return found


def read_edits(path, ct: CTVolume) -> np.ndarray:
    """Read a hand-edited label map (1 = add to tissue, 2 = remove, 0 = leave).

    The label map must have the CT's size, origin, spacing and direction, as
    ITK-SNAP and 3D Slicer save a segmentation of that CT.

    Returns
    -------
    (z, y, x) ndarray of uint8
    """
    labels = read_like(path, ct)
    if np.issubdtype(labels.dtype, np.floating):
        if not np.all(np.isfinite(labels)) or np.any(labels != np.round(labels)):
            raise InputError(path, "label map values must be whole numbers")
    # Whole numbers from 0 to 2 are the three labels: the range settles it without a
    # sort of the volume, which only a refused map needs (for its message).
    unknown = [] if labels.size == 0 or (labels.min() >= 0 and labels.max() <= max(EDIT_ADD, EDIT_REMOVE)) else \
        sorted(set(np.unique(labels).tolist()) - {0, EDIT_ADD, EDIT_REMOVE})
    if unknown:
        raise InputError(path, f"labels must be 0, 1 (add) or 2 (remove); found {unknown[:6]}")
    return labels.astype(np.uint8)


def segment(ct: CTVolume, options: SegmentationOptions | None = None, edits=None) -> Segmentation:
    """Segment the tissue and the endoscope of one CT (paper section 2.3).

    Parameters
    ----------
    ct : CTVolume
        The scan, in HU.
    options : SegmentationOptions, optional
    edits : (z, y, x) array of int, optional
        Hand-edited label map (see :func:`read_edits`): 1 adds to the tissue,
        2 removes from it; applied last.

    Returns
    -------
    Segmentation
        Masks and figures; the figures are also logged.

    Raises
    ------
    InputError
        No endoscope voxel (unless ``require_endoscope`` is off), a seed outside
        the thresholded region, edits of the wrong shape, or an empty tissue mask.
    """
    options = (options or SegmentationOptions()).validate()
    if edits is not None:
        edits = np.asarray(edits)
        if edits.shape != ct.shape:
            raise InputError("edits", f"label map shape {edits.shape} differs from the CT's {ct.shape}")

    endoscope, endo_components, endo_discarded = _endoscope_mask(ct, options)
    exclusion = _grown(endoscope, ct, options.endoscope_margin_mm)

    above = ct.array > options.tissue_threshold_hu
    n_above = int(np.count_nonzero(above))
    tissue = above & ~exclusion
    margin_removed = n_above - int(np.count_nonzero(tissue))

    seeds = [_seed_index(ct, s, "tissue_seeds_mm") for s in options.tissue_seeds_mm]
    tissue, n_comp, n_kept, discarded = _keep_components(tissue, seeds, "tissue_seeds_mm")
    if n_comp == 0:
        raise InputError(
            ct.source, f"no voxel above the tissue threshold {options.tissue_threshold_hu:g} HU outside the endoscope"
        )

    cavities = cavity_voxels = 0
    if options.fill_cavities:
        air_labels, n_air = ndimage.label(~tissue)
        open_air = _touching_border(air_labels)
        open_air.update(np.unique(air_labels[exclusion]).tolist())
        lut = np.zeros(n_air + 1, bool)
        enclosed = sorted(set(range(1, n_air + 1)) - open_air)
        lut[enclosed] = True
        fill = lut[air_labels]
        del air_labels
        cavities, cavity_voxels = len(enclosed), int(np.count_nonzero(fill))
        tissue |= fill

    added = removed = 0
    if edits is not None:
        add = edits == EDIT_ADD
        remove = edits == EDIT_REMOVE
        added = int(np.count_nonzero(add & ~tissue))
        removed = int(np.count_nonzero(remove & tissue))
        tissue |= add
        tissue &= ~remove

    n_tissue = int(np.count_nonzero(tissue))
    if n_tissue == 0:
        raise InputError(ct.source, "the tissue mask is empty after the edits")

    # Robust tissue and air values either side of the threshold, on a sparse sample.
    sample = ct.array[::2, ::2, ::2]
    lo = sample[sample <= options.tissue_threshold_hu]
    hi = sample[(sample > options.tissue_threshold_hu) & (sample < options.endoscope_threshold_hu)]
    air_hu = float(np.median(lo)) if lo.size else float(options.tissue_threshold_hu - 300)
    tissue_hu = float(np.median(hi)) if hi.size else float(options.tissue_threshold_hu + 300)

    seg = Segmentation(
        tissue=tissue,
        endoscope=endoscope,
        options=options,
        above_tissue_threshold=n_above,
        endoscope_voxels=int(np.count_nonzero(endoscope)),
        endoscope_components=endo_components,
        endoscope_discarded=endo_discarded,
        endoscope_margin=margin_removed,
        tissue_components=n_comp,
        tissue_kept_components=n_kept,
        tissue_discarded=discarded,
        cavities_filled=cavities,
        cavity_voxels_filled=cavity_voxels,
        edit_added=added,
        edit_removed=removed,
        tissue_voxels=n_tissue,
        tissue_hu=tissue_hu,
        air_hu=air_hu,
        voxel_volume_mm3=ct.voxel_volume_mm3,
    )
    log.info(
        "segmentation: tissue %d voxels (%d of %d components kept, %d voxels dropped, %d enclosed cavities "
        "filled = %d voxels, edits +%d -%d); endoscope %d voxels (%d components, %d voxels dropped), "
        "margin removed %d",
        n_tissue, n_kept, n_comp, discarded, cavities, cavity_voxels, added, removed,
        seg.endoscope_voxels, endo_components, endo_discarded, margin_removed,
    )  # fmt: skip
    return seg

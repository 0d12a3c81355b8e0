"""The hand-edited segmentation a user paints in ITK-SNAP for the phantom's CT.

Paper section 2.3: a single threshold (-650 to -750 HU) does not capture all of
the anatomical surface "partly due to the artifacts from the presence of the
endoscope, but also because of thin membranes and air filled pockets", so some
regions are segmented by hand. The phantom paints what a careful user would,
as a label map in the CT's geometry (0 = leave, 1 = add to the tissue mask,
2 = remove from it):

* membranes (lost or broken by the threshold): a brush stroke along the sheet,
  about 1.8 voxels thick (so the edited membrane is thicker than the true one);
* air pockets under thin roofs (the threshold opens them into craters): the
  pocket filled with a margin of 1.5-2.5 voxels, up to about the surface;
* the endoscope and the metal streaks in the air around it: removed within
  8-12 mm of the shaft, staying 2.5 mm clear of tissue.

The strokes are approximate (their sizes vary from edit to edit); they are not
the truth, which is the true surface of :mod:`.surface`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .surface import Grid

ADD, REMOVE = 1, 2


@dataclass(frozen=True, eq=False)
class HandEdits:
    """A label map and what was painted.

    Attributes
    ----------
    labels : (K, J, I) ndarray of uint8
        In SimpleITK's array order.
    regions : list of dict
        One per stroke: kind ("membrane", "pocket", "endoscope"), name, label,
        voxel count and the brush size used.
    """

    labels: np.ndarray
    regions: list


def _index_box(grid: Grid, lo, hi, pad: int):
    """(start, stop) index ranges (i, j, k) of the grid voxels inside a CT box."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    index = ((corners - grid.origin) @ grid.direction) / grid.spacing
    start = np.clip(np.floor(index.min(axis=0)).astype(int) - pad, 0, np.asarray(grid.size))
    stop = np.clip(np.ceil(index.max(axis=0)).astype(int) + pad + 1, 0, np.asarray(grid.size))
    return start, stop


def _paint(labels, start, stop, inside, label) -> int:
    """Set ``label`` where ``inside`` (flat, i slowest, over the box) is true; return the count."""
    shape = tuple(stop - start)
    mask = inside.reshape(shape).transpose(2, 1, 0)
    view = labels[start[2] : stop[2], start[1] : stop[1], start[0] : stop[0]]
    paint = mask & (view == 0) if label == REMOVE else mask
    view[paint] = label
    return int(paint.sum())


def hand_edits(anatomy, fascia: bool, pose, grid: Grid, rng) -> HandEdits:
    """Paint the edits of one frame's CT.

    Parameters
    ----------
    anatomy : Anatomy
    fascia : bool
    pose : EndoscopePose or None
    grid : Grid
        The CT grid.
    rng : numpy.random.Generator

    Returns
    -------
    HandEdits
    """
    labels = np.zeros(tuple(grid.size)[::-1], dtype=np.uint8)
    h = float(np.prod(grid.spacing) ** (1.0 / 3.0))
    regions = []

    for membrane in anatomy.membranes:
        half_width = 0.9 * h * rng.uniform(0.95, 1.15)
        lo, hi = membrane.sheet.bounds()
        lo, hi = _box_to_ct(anatomy, lo, hi)
        start, stop = _index_box(grid, lo, hi, 3)
        if np.any(stop <= start):
            continue
        points = anatomy.to_anatomy(grid.block_points(start, stop - start))
        s, _, edge = membrane.sheet.mid_distance(points)
        inside = (np.abs(s) < half_width) & (edge > -0.5 * h)
        n = _paint(labels, start, stop, inside, ADD)
        regions.append({"kind": "membrane", "name": membrane.name, "label": ADD, "voxels": n,
                        "brush_half_width_mm": round(half_width, 3)})

    for pocket in anatomy.pockets:
        margin = h * rng.uniform(1.5, 2.5)
        surface_slack = h * rng.uniform(-0.2, 0.25)
        lo, hi = pocket.shape.bounds()
        lo, hi = _box_to_ct(anatomy, lo - margin, hi + margin)
        start, stop = _index_box(grid, lo, hi, 2)
        if np.any(stop <= start):
            continue
        points_ct = grid.block_points(start, stop - start)
        near_pocket = pocket.shape.distance(anatomy.to_anatomy(points_ct)) < margin
        under_surface = anatomy.distance(points_ct, fascia=fascia)[0] < surface_slack
        n = _paint(labels, start, stop, near_pocket & under_surface, ADD)
        regions.append({"kind": "pocket", "name": pocket.name, "label": ADD, "voxels": n,
                        "margin_mm": round(margin, 3), "surface_slack_mm": round(surface_slack, 3)})

    if pose is not None:
        radius = pose.scope.radius_mm + rng.uniform(8.0, 12.0)
        clear = 2.5
        tip, handle = pose.shaft_segment()
        lo = np.minimum(tip, handle) - radius
        hi = np.maximum(tip, handle) + radius
        start, stop = _index_box(grid, lo, hi, 1)
        if np.all(stop > start):
            total = 0
            # Slabs along k keep the temporaries small for a long, oblique shaft.
            for k0 in range(start[2], stop[2], 16):
                s0 = np.array([start[0], start[1], k0])
                s1 = np.array([stop[0], stop[1], min(k0 + 16, stop[2])])
                points = grid.block_points(s0, s1 - s0)
                inside = pose.distance_to_axis_segment(points) < radius
                if np.any(inside):
                    idx = np.flatnonzero(inside)
                    away = anatomy.distance(points[idx], fascia=fascia)[0] > clear
                    inside[idx[~away]] = False
                total += _paint(labels, s0, s1, inside, REMOVE)
            regions.append({"kind": "endoscope", "name": "endoscope", "label": REMOVE, "voxels": total,
                            "radius_mm": round(radius, 3), "tissue_clearance_mm": clear})
    return HandEdits(labels, regions)


def _box_to_ct(anatomy, lo, hi):
    """The CT box of an anatomy-frame box."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    c = anatomy.to_ct(corners)
    return c.min(axis=0), c.max(axis=0)

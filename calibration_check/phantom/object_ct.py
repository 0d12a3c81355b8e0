"""The calibration object's CT with the endoscope in view (paper 2.5).

The object lies on the scanner table, printed face up; the endoscope looks down at
it. The scan is made as the anatomy's (:func:`servct_reg.phantom.ct.synthesize_ct`
renders the endoscope's metal, its streaks and the correlated noise in air), and the
object's plastic and ceramic are added to it here:

    HU = HU_scan + (composite - HU_air) + bead streaks

where ``composite`` lays plate, posts and beads over air in that order, each with its
partial-volume occupancy ``Phi(-d / sigma_n)`` (``d`` the exact signed distance to the
solid, ``sigma_n`` the voxel box plus point spread along the surface normal, so thick
slices blur surfaces facing along the slice axis more). The printed chessboard
(ink on paper) is invisible. The ceramic beads streak a little: in every axial slice
that cuts a bead, ``A cos(n theta + phase) exp(-r / decay)`` around it.

Grids: ``small`` about 1 mm voxels (fast tests); ``full`` the O-arm's 0.42 x 0.42 mm
pixels and 0.78 mm slices. Both have an oblique direction (an angulated gantry) and
a non-zero origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import erfc

from servct_reg import frames
from servct_reg.phantom.ct import HU_AIR, HU_MAX, HU_MIN, CTGeometry, CTModel, ct_grid, synthesize_ct
from servct_reg.phantom.endoscope import EndoscopePose
from servct_reg.phantom.surface import Grid

from .layout import Solid

CHECK_GEOMETRY = {
    "small": CTGeometry(size=(150, 150, 136), spacing=(0.9, 0.9, 1.0)),
    "full": CTGeometry(size=(320, 320, 172), spacing=(0.42, 0.42, 0.78)),
}


@dataclass(frozen=True)
class ObjectHU:
    """Materials of the object in CT.

    Attributes
    ----------
    plate_hu : float
        The plastic plate (acrylic-like).
    post_hu : float
        The plastic posts.
    bead_hu : float
        The ceramic beads (alumina-like; below the 3071 ceiling so their peak is measurable).
    streak_hu : float
        Streak amplitude next to a bead cut square-on.
    streak_decay_mm : float
    streak_rays : int
    """

    plate_hu: float = 160.0
    post_hu: float = 220.0
    bead_hu: float = 2400.0
    streak_hu: float = 160.0
    streak_decay_mm: float = 4.0
    streak_rays: int = 9


class _AirOnly:
    """No tissue: :func:`synthesize_ct` then renders the endoscope and the noise in air."""

    def distance(self, points, fascia=False):
        return (np.full(len(np.asarray(points).reshape(-1, 3)), np.inf),)


class _Placed:
    """What :func:`servct_reg.phantom.ct.ct_grid` centres a grid on (a point, here)."""

    def __init__(self, centre_ct):
        self.ct_from_anatomy = frames.rigid(np.eye(3), np.asarray(centre_ct, dtype=np.float64))


def check_grid(centre_ct, geometry: CTGeometry, seed: int, experiment: int, oblique: bool = True) -> Grid:
    """The scanner's grid as for the anatomy (:func:`servct_reg.phantom.ct.ct_grid`): centred
    within 3 mm of ``centre_ct``, its axes turned 5-9 degrees about a random axis (an
    angulated O-arm), the origin rounded as a scanner header stores it."""
    return ct_grid(_Placed(centre_ct), geometry, seed, experiment, oblique=oblique)


def _sigma_along(normals_ct, grid: Grid, model: CTModel) -> np.ndarray:
    """Edge blur (mm) along each unit normal: the voxel box and the point spread per grid axis."""
    h = np.asarray(grid.spacing, dtype=np.float64)
    var_axis = h * h / 12.0 + (model.psf_sigma_voxels * h) ** 2
    n_grid = normals_ct @ np.asarray(grid.direction)  # components along i, j, k
    return np.sqrt(np.maximum((n_grid ** 2) @ var_axis, 1e-12))


def _occupancy(d, normals_board, R, grid, model):
    sigma = _sigma_along(normals_board @ R.T, grid, model)
    return 0.5 * erfc(d / (np.sqrt(2.0) * sigma))


def _box_sdf(p, lo, hi):
    c, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    q = np.abs(p - c) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    axis = q.argmax(axis=1)
    normal = np.zeros_like(p)
    normal[np.arange(len(p)), axis] = np.sign(p[np.arange(len(p)), axis] - c[axis])
    return outside + inside, normal


def _post_sdf(p, xy, radius, z_top):
    radial = p[:, :2] - xy
    r = np.linalg.norm(radial, axis=1)
    d_side = r - radius
    d_caps = np.maximum(z_top - p[:, 2], p[:, 2] - 0.0)  # between z_top (< 0) and the face z = 0
    d = np.where((d_side > 0) & (d_caps > 0), np.hypot(d_side, d_caps), np.maximum(d_side, d_caps))
    normal = np.zeros_like(p)
    normal[:, :2] = radial / np.maximum(r, 1e-9)[:, None]
    return d, normal


def object_ct(geom: Solid, ct_from_board, endoscope: EndoscopePose, grid: Grid, model: CTModel, seed: int,
              hu: ObjectHU = ObjectHU()):
    """The scan of the object and the endoscope.

    Parameters
    ----------
    geom : Solid
        :func:`.layout.solid` of the object.
    ct_from_board : (4, 4) array_like
    endoscope : EndoscopePose
        The endoscope in CT coordinates.
    grid : Grid
    model : CTModel
        Scanner response (noise, point spread, metal streaks) as for the anatomy.
    seed : int
    hu : ObjectHU

    Returns
    -------
    hu : (K, J, I) int16 ndarray
        HU in SimpleITK's array order.
    """
    ct_from_board = frames.validate_rigid(ct_from_board, "ct_from_board")
    R = ct_from_board[:3, :3]
    scan = synthesize_ct(_AirOnly(), False, endoscope, grid, model, seed)
    out = scan.hu.astype(np.float32)
    rng = np.random.default_rng([int(seed), 0xCE2A])

    # The voxels near the object: its board box, grown by the streaks' reach, in index space.
    lo = np.minimum(geom.plate_lo, (geom.bead_centres - geom.bead_radii[:, None]).min(axis=0)) - 3.0
    hi = np.maximum(geom.plate_hi, (geom.bead_centres + geom.bead_radii[:, None]).max(axis=0)) + 3.0
    box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    index = (frames.apply(ct_from_board, box) - grid.origin) @ np.asarray(grid.direction) / grid.spacing
    start = np.clip(np.floor(index.min(axis=0)).astype(int), 0, np.asarray(grid.size))
    stop = np.clip(np.ceil(index.max(axis=0)).astype(int) + 1, 0, np.asarray(grid.size))
    board_from_ct = frames.invert(ct_from_board)
    phases = rng.uniform(0, 2 * np.pi, len(geom.bead_radii))
    ref_area = np.pi * float(np.mean(geom.bead_radii)) ** 2
    for k in range(start[2], stop[2]):
        shape = (stop[0] - start[0], stop[1] - start[1], 1)
        pts_ct = grid.block_points((start[0], start[1], k), shape)
        p = frames.apply(board_from_ct, pts_ct)
        value = np.full(len(p), HU_AIR)
        d, n = _box_sdf(p, geom.plate_lo, geom.plate_hi)
        value += _occupancy(d, n, R, grid, model) * (hu.plate_hu - value)
        for b in range(len(geom.bead_radii)):
            d, n = _post_sdf(p, geom.post_xy[b], geom.post_radius, geom.post_top_z[b])
            value += _occupancy(d, n, R, grid, model) * (hu.post_hu - value)
        streak = np.zeros(len(p))
        for b in range(len(geom.bead_radii)):
            rel = p - geom.bead_centres[b]
            dist = np.linalg.norm(rel, axis=1)
            d = dist - geom.bead_radii[b]
            value += _occupancy(d, rel / np.maximum(dist, 1e-9)[:, None], R, grid, model) * (hu.bead_hu - value)
            # Streaks in this axial slice, around the bead's cross-section.
            rel_ct = pts_ct - frames.apply(ct_from_board, geom.bead_centres[b][None])[0]
            along_k = rel_ct @ np.asarray(grid.direction)[:, 2]
            half_chord2 = geom.bead_radii[b] ** 2 - float(np.median(along_k)) ** 2
            if half_chord2 <= 0:
                continue
            in_plane = rel_ct @ np.asarray(grid.direction)[:, :2]
            r = np.linalg.norm(in_plane, axis=1) - np.sqrt(half_chord2)
            theta = np.arctan2(in_plane[:, 1], in_plane[:, 0])
            amplitude = hu.streak_hu * min(1.0, half_chord2 * np.pi / ref_area)
            wave = amplitude * np.cos(hu.streak_rays * theta + phases[b]) * np.exp(-r / hu.streak_decay_mm)
            streak += np.where(r > 0, wave, 0.0)
        sl = (k, slice(start[1], stop[1]), slice(start[0], stop[0]))
        added = (value - HU_AIR) + streak
        out[sl] += added.reshape(shape[0], shape[1]).T.astype(np.float32)
    return np.clip(np.rint(out), HU_MIN, HU_MAX).astype(np.int16)

"""The stereo endoscope looking at the calibration object (paper 2.5).

The endoscope is the one of ``servct-reg phantom`` for the same experiment and seed
(rig, viewing angle, effective pinhole depth); here it looks down at the board from
50-80 mm, slightly oblique, so that both raw images hold the whole chessboard. The
raw pair is rendered through the raw rig's distortion (one exact ray per pixel centre,
sub-pixel rays on edges, :func:`servct_reg.phantom.imaging.render_radiance`), lit by
the headlight at the tip and passed through the same lens and sensor model as the
anatomy's images, so that the case's calibration and rectification apply.
"""

from __future__ import annotations

import numpy as np

from servct_reg import frames
from servct_reg.errors import InputError
from servct_reg.phantom.endoscope import Endoscope, place_endoscope
from servct_reg.phantom.imaging import (ImagingOptions, auto_exposure, eye_rng, light_position, render_radiance,
                                        sensor_image, shade, vignette)
from servct_reg.phantom.optics import RawStereoRig

from ..object import CalibrationObject
from .layout import solid
from .raycast import MISS, PRINT, cast, materials, print_albedo

DEPTH_RANGE_MM = (55.0, 75.0)
TILT_RANGE_DEG = (6.0, 20.0)
MARGIN_PX = 14.0


def _board_outline(obj: CalibrationObject) -> np.ndarray:
    """The printed squares' outer edge (board mm), sampled densely (distortion bends it)."""
    s = float(obj.square_mm)
    cols, rows = obj.board
    x0, x1, y0, y1 = -s, cols * s, -s, rows * s
    t = np.linspace(0.0, 1.0, 16)
    edges = [np.c_[x0 + t * (x1 - x0), np.full_like(t, y0)], np.c_[x0 + t * (x1 - x0), np.full_like(t, y1)],
             np.c_[np.full_like(t, x0), y0 + t * (y1 - y0)], np.c_[np.full_like(t, x1), y0 + t * (y1 - y0)]]
    xy = np.vstack(edges)
    return np.c_[xy, np.zeros(len(xy))]


def _in_view(rig: RawStereoRig, left_from_board, points) -> bool:
    for side in ("left", "right"):
        p = frames.apply(rig.cam_from_ct(side, left_from_board), points)
        if np.any(p[:, 2] <= 1.0):
            return False
        uv = rig.project(side, p)
        if not np.all((uv[:, 0] > MARGIN_PX) & (uv[:, 0] < rig.width - 1 - MARGIN_PX)
                      & (uv[:, 1] > MARGIN_PX) & (uv[:, 1] < rig.height - 1 - MARGIN_PX)):
            return False
    return True


def endoscope_pose(obj: CalibrationObject, rig: RawStereoRig, scope: Endoscope, rng) -> tuple:
    """A pose of the endoscope that sees the whole board in both eyes.

    The left camera looks at the middle of the corners from 55-75 mm, 6-20 degrees
    off the board normal, with the image x axis near the board's x; the shaft must
    clear the object by 2 mm.

    Parameters
    ----------
    obj : CalibrationObject
    rig : RawStereoRig
    scope : Endoscope
    rng : numpy.random.Generator

    Returns
    -------
    left_raw_from_board : (4, 4) ndarray
    pose_board : EndoscopePose
        The endoscope geometry in board coordinates.

    Raises
    ------
    InputError
        No pose within 500 tries (a board too big for the view).
    """
    geom = solid(obj)
    s = float(obj.square_mm)
    cols, rows = obj.board
    middle = np.array([(cols - 1) * s / 2, (rows - 1) * s / 2, 0.0])
    outline = _board_outline(obj)
    clearance = np.vstack([geom.corners(), geom.bead_centres])
    right_in_left = frames.camera_centre(rig.right_from_left)
    for _ in range(500):
        depth = rng.uniform(*DEPTH_RANGE_MM)
        tilt, azimuth = np.radians(rng.uniform(*TILT_RANGE_DEG)), rng.uniform(0, 2 * np.pi)
        v = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
        target = middle + np.r_[rng.normal(0.0, 1.5, 2), 0.0]
        centre = target - depth * v
        x = np.array([1.0, 0.0, 0.0]) - v[0] * v
        x /= np.linalg.norm(x)
        roll = np.radians(rng.normal(0.0, 8.0))
        y = np.cross(v, x)
        x, y = np.cos(roll) * x + np.sin(roll) * y, -np.sin(roll) * x + np.cos(roll) * y
        rot = np.stack([x, y, v])  # rows: camera axes in board coordinates
        left_from_board = frames.rigid(rot, -rot @ centre)
        if not _in_view(rig, left_from_board, outline):
            continue
        pose = place_endoscope(scope, right_in_left, frames.invert(left_from_board))
        if np.min(pose.distance(clearance)) < 2.0 or np.min(pose.distance(geom.extent_points())) < 2.0:
            continue
        return left_from_board, pose
    raise InputError("calibration object", f"no endoscope pose at {DEPTH_RANGE_MM} mm sees the whole "
                     f"{cols}x{rows} board of {s} mm squares in both eyes")


def _sampler(geom, cam_from_board, light, options):
    R, t = cam_from_board[:3, :3], cam_from_board[:3, 3]
    centre = -R.T @ t

    def sample(dirs):
        length = np.linalg.norm(dirs, axis=1)
        unit_board = np.einsum("nj,jk->nk", dirs / length[:, None], R)  # R.T @ d per row (einsum: no BLAS threads)
        tt, kind, index, normal = cast(geom, centre, unit_board, table=False)
        hit = kind != MISS
        points_board = centre + np.where(hit, tt, 0.0)[:, None] * unit_board
        albedo, spec, shin = materials(geom, points_board, kind, index)
        radiance = np.empty((len(dirs), 3))
        radiance[:] = options.background_rgb
        if hit.any():
            pts_cam = np.einsum("nj,kj->nk", points_board[hit], R) + t
            normals_cam = np.einsum("nj,kj->nk", normal[hit], R)
            radiance[hit] = shade(pts_cam, normals_cam, albedo[hit], spec[hit], shin[hit], light, options)
        labels = kind * 16 + index + 1
        on_print = kind == PRINT
        labels[on_print] += 8 * (print_albedo(geom, points_board[on_print, :2]) < 0.5)
        depth = np.where(hit, tt / length, np.nan)  # z-depth: the directions have z = 1
        return radiance, labels, depth

    return sample


def render_endoscope_pair(obj: CalibrationObject, rig: RawStereoRig, left_raw_from_board, seed: int,
                          options: ImagingOptions = ImagingOptions()):
    """The raw stereo pair (BGR uint8 720x576) of the object seen by the endoscope.

    Parameters
    ----------
    obj : CalibrationObject
    rig : RawStereoRig
        The case's raw rig (:func:`servct_reg.phantom.generate.phantom_rig`).
    left_raw_from_board : (4, 4) array_like
    seed : int
        Sensor noise.
    options : ImagingOptions
        Light, lens and sensor (the anatomy images' defaults).

    Returns
    -------
    left_bgr, right_bgr : ndarray
    exposure : float
    """
    left_raw_from_board = frames.validate_rigid(left_raw_from_board, "left_raw_from_board")
    geom = solid(obj)
    radiance, lit = {}, {}
    for side in ("left", "right"):
        cam_from_board = rig.cam_from_ct(side, left_raw_from_board)
        sample = _sampler(geom, cam_from_board, light_position(rig, side, options), options)
        rad, labels, _, _ = render_radiance(rig, side, sample, options.edge_supersampling)
        radiance[side], lit[side] = rad, labels > 1
    exposure = auto_exposure(radiance["left"], lit["left"], vignette(rig, "left", options.vignetting), options)
    images = {side: sensor_image(radiance[side], rig, side, exposure, options, eye_rng(seed, side))
              for side in radiance}
    return images["left"], images["right"], exposure

"""Chessboard calibration images of the phantom's endoscope (paper section 2.2).

The paper calibrates with OpenCV from chessboard image pairs: 18 in Expt. 1 and
14 in Expt. 2, "covering the endoscope view and a range of depths". Here a
planar board is posed in front of the raw rig and rendered by the same optics
as the anatomy: one ray per raw pixel through the lens distortion, intersected
with the board plane analytically, lit by the endoscope's light, vignetted,
blurred, noised, colour-shifted per eye and gamma-encoded
(:mod:`servct_reg.phantom.imaging`). Pixels on square edges are supersampled
(box filter over an n x n sub-pixel grid), so corner detection is sub-pixel
accurate and an OpenCV calibration recovers the rig's true intrinsics.

Board frame: origin at the first inner corner, x along the ``cols`` inner
corners, y along the ``rows``, z into the board (away from the camera when the
board faces it); inner corner (i, j) is at (i*s, j*s, 0), listed row by row
(i fastest) as OpenCV's calibration object points.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from .. import frames
from ..errors import InputError
from .imaging import (
    ImagingOptions,
    auto_exposure,
    eye_rng,
    light_position,
    render_radiance,
    sensor_image,
    shade,
    vignette,
)
from .optics import RawStereoRig

# Printed board: toner on matte paper.
_WHITE, _BLACK = 0.75, 0.05
_SPECULAR, _SHININESS = 0.03, 8.0
# Labels of what a pixel centre sees (for edge supersampling).
_OFF_BOARD, _LIGHT, _DARK = 0, 1, 2


@dataclass(frozen=True, eq=False)
class ChessboardPair:
    """One rendered calibration pair and its ground truth.

    Attributes
    ----------
    left_bgr, right_bgr : (H, W, 3) uint8
        Raw (distorted, unrectified) images.
    left_raw_from_board, right_raw_from_board : (4, 4) ndarray
        True poses of the board in each raw camera frame.
    object_points : (cols*rows, 3) ndarray
        Inner corners in the board frame (mm), in OpenCV's order.
    corners_left, corners_right : (cols*rows, 2) ndarray
        True raw pixel positions of the inner corners (``cv2.projectPoints``
        through the lens model).
    board : (int, int)
        Inner corners (cols, rows).
    square_mm : float
    """

    left_bgr: np.ndarray
    right_bgr: np.ndarray
    left_raw_from_board: np.ndarray
    right_raw_from_board: np.ndarray
    object_points: np.ndarray
    corners_left: np.ndarray
    corners_right: np.ndarray
    board: tuple
    square_mm: float
    exposure: float = field(default=1.0)


def board_object_points(board, square_mm: float) -> np.ndarray:
    """Inner corners (cols*rows, 3) of a board in its own frame, OpenCV's order."""
    cols, rows = board
    j, i = np.mgrid[0:rows, 0:cols]
    return np.stack([i.ravel() * square_mm, j.ravel() * square_mm, np.zeros(i.size)], axis=1).astype(np.float64)


def _sheet_outline(board, square_mm, margin_mm, n_per_edge=24) -> np.ndarray:
    """Points along the outline of the checkered area plus half the margin."""
    cols, rows = board
    x0, x1 = -square_mm - 0.5 * margin_mm, cols * square_mm + 0.5 * margin_mm
    y0, y1 = -square_mm - 0.5 * margin_mm, rows * square_mm + 0.5 * margin_mm
    t = np.linspace(0, 1, n_per_edge, endpoint=False)
    edges = [
        np.stack([x0 + (x1 - x0) * t, np.full_like(t, y0)], 1),
        np.stack([np.full_like(t, x1), y0 + (y1 - y0) * t], 1),
        np.stack([x1 - (x1 - x0) * t, np.full_like(t, y1)], 1),
        np.stack([np.full_like(t, x0), y1 - (y1 - y0) * t], 1),
    ]
    xy = np.concatenate(edges)
    return np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)


def _fits(rig: RawStereoRig, left_from_board, outline, margin_px: float) -> bool:
    for side in ("left", "right"):
        cam_from_board = rig.cam_from_ct(side, left_from_board)
        pts = frames.apply(cam_from_board, outline)
        if np.any(pts[:, 2] <= 1.0):
            return False
        uv = rig.project(side, pts)
        if np.any(uv < margin_px) or np.any(uv[:, 0] > rig.width - 1 - margin_px) or np.any(
            uv[:, 1] > rig.height - 1 - margin_px
        ):
            return False
    return True


def chessboard_poses(rig: RawStereoRig, board=(9, 6), square_mm: float = 2.5, n_poses: int = 16, rng=None,
                     depth_range_mm=(30.0, 100.0), max_tilt_deg: float = 40.0, margin_mm=None,
                     max_inplane_deg: float = 20.0) -> list:
    """Varied board poses that keep the whole board in both raw views.

    Depths are stratified over ``depth_range_mm``, starting no nearer than
    the depth at which the board fills the view (a pose that does not fit is
    pushed farther until it does), tilts over
    [4, ``max_tilt_deg``] degrees about random in-plane axes, positions spread
    over the image, in-plane rotations within +-``max_inplane_deg``.

    Returns
    -------
    list of (4, 4) ndarray
        ``left_raw_from_board`` per pose.
    """
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    cols, rows = board
    margin_mm = square_mm if margin_mm is None else margin_mm
    outline = _sheet_outline(board, square_mm, margin_mm)
    centre = np.array([(cols - 1) * square_mm / 2, (rows - 1) * square_mm / 2, 0.0])
    # The nearest depth at which the (untilted) board can fit in the view.
    f = rig.K1[0, 0]
    fit = 1.1 * f * max(((cols + 1) * square_mm + margin_mm) / (rig.width - 8),
                        ((rows + 1) * square_mm + margin_mm) / (rig.height - 8))
    z_lo, z_hi = depth_range_mm
    z_lo = min(max(z_lo, fit), z_hi)
    depths = z_lo + (z_hi - z_lo) * (rng.permutation(n_poses) + rng.uniform(size=n_poses)) / n_poses
    tilts = 4.0 + (max_tilt_deg - 4.0) * (rng.permutation(n_poses) + rng.uniform(size=n_poses)) / n_poses
    half_extent = 0.5 * np.hypot((cols + 1) * square_mm + margin_mm, (rows + 1) * square_mm + margin_mm)
    poses = []
    for depth, tilt in zip(depths, tilts):
        for attempt in range(2000):
            z = depth * 1.02 ** (attempt // 10)  # push farther if it keeps failing
            # Aim the board centre where a board of this size can fit.
            reach = f * half_extent / z
            lo = np.array([reach, reach]) * 0.8
            hi = np.array([rig.width - 1, rig.height - 1]) - lo
            uv = rng.uniform(np.minimum(lo, hi), np.maximum(lo, hi))
            phi = rng.uniform(0, 2 * np.pi)
            axis = np.array([np.cos(phi), np.sin(phi), 0.0])
            rot = Rotation.from_rotvec(np.radians(tilt) * axis) * Rotation.from_rotvec(
                [0, 0, np.radians(rng.uniform(-max_inplane_deg, max_inplane_deg))]
            )
            ray = rig.directions_at("left", uv)
            t = z * ray - rot.apply(centre)
            pose = frames.rigid(rot, t)
            if _fits(rig, pose, outline, margin_px=4.0):
                poses.append(pose)
                break
        else:
            raise InputError("chessboard", f"a {cols}x{rows} board of {square_mm} mm squares does not fit the view")
    return poses


def _board_sampler(cam_from_board, board, square_mm, margin_mm, light, options):
    cols, rows = board
    R, t = cam_from_board[:3, :3], cam_from_board[:3, 3]
    normal = R[:, 2]
    x_lo, x_hi = -square_mm - margin_mm, cols * square_mm + margin_mm
    y_lo, y_hi = -square_mm - margin_mm, rows * square_mm + margin_mm

    offset = R.T @ t
    white = np.full(3, _WHITE)
    black = np.full(3, _BLACK)

    def sample(dirs):
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = (normal @ t) / np.einsum("nj,j->n", dirs, normal)  # z-depth: directions have z = 1
        # Board x, y (einsum: BLAS matmul of (N, 3) arrays is slow under thread contention).
        local = depth[:, None] * np.einsum("nj,jk->nk", dirs, R[:, :2]) - offset[:2]
        x, y = local[:, 0], local[:, 1]
        on = (depth > 0) & (x >= x_lo) & (x < x_hi) & (y >= y_lo) & (y < y_hi)
        i = np.floor(x[on] / square_mm).astype(np.int64)
        j = np.floor(y[on] / square_mm).astype(np.int64)
        dark = (i >= -1) & (i <= cols - 1) & (j >= -1) & (j <= rows - 1) & ((i + j) % 2 == 0)
        labels = np.full(len(dirs), _OFF_BOARD, dtype=np.int64)
        labels[on] = np.where(dark, _DARK, _LIGHT)
        radiance = np.empty(dirs.shape)
        radiance[:] = options.background_rgb
        n_on = len(i)
        if n_on:
            albedo = np.where(dark[:, None], black, white)
            pts = depth[on, None] * dirs[on]
            radiance[on] = shade(pts, np.broadcast_to(normal, (n_on, 3)), albedo, np.full(n_on, _SPECULAR),
                                 np.full(n_on, _SHININESS), light, options)
        depth = np.where(on, depth, np.nan)
        return radiance, labels, depth

    return sample


def render_chessboard_pair(rig: RawStereoRig, left_raw_from_board, board=(9, 6), square_mm: float = 2.5,
                           seed: int = 0, options: ImagingOptions = ImagingOptions(), margin_mm=None) -> ChessboardPair:
    """Render one raw calibration pair of a board at a known pose.

    Parameters
    ----------
    rig : RawStereoRig
    left_raw_from_board : (4, 4) array_like
        Board pose in the raw left camera frame.
    board : (int, int)
        Inner corners (cols, rows).
    square_mm : float
        Square size.
    seed : int
        Seed of the sensor noise.
    options : ImagingOptions
    margin_mm : float, optional
        White border around the squares (default one square).

    Returns
    -------
    ChessboardPair
    """
    left_raw_from_board = frames.validate_rigid(left_raw_from_board, "left_raw_from_board")
    margin_mm = square_mm if margin_mm is None else margin_mm
    objp = board_object_points(board, square_mm)
    radiance, lit = {}, {}
    for side in ("left", "right"):
        cam_from_board = rig.cam_from_ct(side, left_raw_from_board)
        light = light_position(rig, side, options)
        sample = _board_sampler(cam_from_board, board, square_mm, margin_mm, light, options)
        rad, labels, _, _ = render_radiance(rig, side, sample, options.edge_supersampling)
        radiance[side], lit[side] = rad, labels != _OFF_BOARD
    exposure = auto_exposure(radiance["left"], lit["left"], vignette(rig, "left", options.vignetting), options)
    images = {side: sensor_image(radiance[side], rig, side, exposure, options, eye_rng(seed, side))
              for side in radiance}
    right_from_board = rig.right_from_left @ left_raw_from_board
    return ChessboardPair(
        images["left"], images["right"], left_raw_from_board, right_from_board, objp,
        rig.project("left", frames.apply(left_raw_from_board, objp)),
        rig.project("right", frames.apply(right_from_board, objp)),
        tuple(board), float(square_mm), exposure,
    )


def render_chessboard_pairs(rig: RawStereoRig, board=(9, 6), square_mm: float = 2.5, n_poses: int = 16, seed: int = 0,
                            options: ImagingOptions = ImagingOptions(), depth_range_mm=(30.0, 100.0),
                            max_tilt_deg: float = 40.0) -> list:
    """Calibration image pairs of a chessboard in varied poses (paper section 2.2).

    Parameters
    ----------
    rig : RawStereoRig
        The true raw rig (see :func:`servct_reg.phantom.optics.da_vinci_rig`).
    board : (int, int)
        Inner corners (cols, rows); one odd and one even count keeps the
        detected corner order unambiguous.
    square_mm : float
        Square size. 2.5 mm squares on a 9x6 board (a 25 x 17.5 mm checkered
        area, about the width of the view at 40 mm) fill the view when near
        and still give squares of about 25 px at 100 mm.
    n_poses : int
        Number of pairs (18 in the paper's Expt. 1, 14 in Expt. 2).
    seed : int
        Seeds the poses and the sensor noise; same seed, same bytes.
    options : ImagingOptions
        Light, lens and sensor model (edge supersampling at least 4 x 4).
    depth_range_mm : (float, float)
        Range of board-centre depths; near depths at which the board cannot fit
        in the view are pushed back until it does.
    max_tilt_deg : float
        Largest tilt of the board from fronto-parallel.

    Returns
    -------
    list of ChessboardPair
    """
    poses = pair_poses(rig, board, square_mm, n_poses, seed, depth_range_mm, max_tilt_deg)
    return [render_numbered_pair(rig, board, square_mm, seed, options, numbered) for numbered in enumerate(poses)]


def pair_poses(rig: RawStereoRig, board=(9, 6), square_mm: float = 2.5, n_poses: int = 16, seed: int = 0,
               depth_range_mm=(30.0, 100.0), max_tilt_deg: float = 40.0) -> list:
    """The board poses of :func:`render_chessboard_pairs` (same arguments), drawn
    before any rendering: with :func:`render_numbered_pair` the pairs can be
    rendered in any order or process and stay the same.

    Returns
    -------
    list of (4, 4) ndarray
        ``left_raw_from_board`` per pair.
    """
    cols, rows = (int(b) for b in board)
    if cols < 3 or rows < 3:
        raise InputError("chessboard", f"board needs at least 3x3 inner corners, got {cols}x{rows}")
    if not square_mm > 0 or n_poses < 1:
        raise InputError("chessboard", "square size and number of poses must be positive")
    rng = np.random.default_rng([int(seed), 0x0C4E55])
    return chessboard_poses(rig, (cols, rows), square_mm, n_poses, rng, depth_range_mm, max_tilt_deg)


def render_numbered_pair(rig: RawStereoRig, board, square_mm: float, seed: int, options: ImagingOptions,
                         numbered_pose) -> ChessboardPair:
    """Pair ``k`` of :func:`render_chessboard_pairs`, ``numbered_pose = (k, pose)``
    (its sensor noise is seeded by ``seed * 1000 + k``)."""
    k, pose = numbered_pose
    board = tuple(int(b) for b in board)
    return render_chessboard_pair(rig, pose, board, square_mm, seed=int(seed) * 1000 + int(k), options=options)

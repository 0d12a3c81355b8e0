"""Chessboard corners: detection, sub-pixel refinement, left/right order (paper 2.2)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError

#: findChessboardCornersSB flags of the first attempt. Not CALIB_CB_NORMALIZE_IMAGE:
#: its histogram equalisation made SB miss 16 of 32 phantom boards on a dark,
#: vignetted background. CALIB_CB_ACCURACY (SB's own sub-pixel model) is an
#: option, not the default: measured on the phantom its calibration has a lower
#: reprojection RMS but larger errors against the truth than cornerSubPix's,
#: at 3.5 times the detection time (docs/calibration.md).
SB_FLAGS = 0
#: findChessboardCorners flags of the fallback detector.
CLASSIC_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-4)


@dataclass(frozen=True)
class ChessboardDetection:
    """Corners found in one image (``corners`` is None when not found).

    Attributes
    ----------
    corners : (N, 2) ndarray of float32 or None
        Corner pixels, row by row, OpenCV convention (integer = pixel centre).
    method : str
        "sb" (findChessboardCornersSB), "classic" (findChessboardCorners) or
        "sb-exhaustive" (SB with CALIB_CB_EXHAUSTIVE); "" when not found.
    """

    corners: np.ndarray | None
    method: str = ""

    @property
    def found(self) -> bool:
        return self.corners is not None

def to_gray(image, source) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
        raise InputError(source, f"expected an 8-bit grey or BGR image, got {image.dtype} of shape {image.shape}")
    if image.ndim == 2:
        return image
    if image.shape[2] == 1:
        return image[:, :, 0]
    code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
    return cv2.cvtColor(image, code)


def refine_corners(gray, corners, board) -> np.ndarray:
    """Refine corners with ``cv2.cornerSubPix``, the window sized to the board.

    The half-window is 0.4 times the smallest spacing between neighbouring
    corners (2 to 15 px): as large as possible, to average noise, while
    staying clear of the neighbouring corners (a window reaching them drags
    the estimate away).
    """
    cols, rows = board
    grid = corners.reshape(rows, cols, 2).astype(np.float64)
    spacing = min(
        np.linalg.norm(np.diff(grid, axis=1), axis=2).min(),
        np.linalg.norm(np.diff(grid, axis=0), axis=2).min(),
    )
    half = int(np.clip(np.floor(spacing * 0.4), 2, 15))
    pts = np.ascontiguousarray(corners.reshape(-1, 1, 2), dtype=np.float32)
    return cv2.cornerSubPix(gray, pts, (half, half), (-1, -1), _SUBPIX_CRITERIA).reshape(-1, 2)


def detect_chessboard(image, board, detector_flags: int = SB_FLAGS, fallback: bool = True,
                      subpixel: bool = True, source: str = "image") -> ChessboardDetection:
    """Find the inner corners of a chessboard (paper section 2.2).

    ``cv2.findChessboardCornersSB`` finds the board (robust to blur, noise and
    uneven light); if it fails, ``cv2.findChessboardCorners`` and then an
    exhaustive SB search are tried. The
    corners are then refined by :func:`refine_corners` (``cv2.cornerSubPix``).

    Parameters
    ----------
    image : (H, W) or (H, W, 3) ndarray of uint8
        Grey or BGR image.
    board : (int, int)
        Inner corners (columns, rows).
    detector_flags : int
        ``cv2.findChessboardCornersSB`` flags of the first attempt (default 0).
    fallback : bool
        When SB fails, try ``cv2.findChessboardCorners``, then SB with
        ``CALIB_CB_EXHAUSTIVE``.
    subpixel : bool
        Refine with ``cv2.cornerSubPix`` (default). Corners found by SB with
        ``CALIB_CB_ACCURACY`` in ``detector_flags`` are kept as SB gives them.
    source : str
        Name for error messages.

    Returns
    -------
    ChessboardDetection
        ``corners`` (N, 2) float32 row by row, or None when not found.
    """
    gray = to_gray(image, source)
    board = tuple(int(n) for n in board)
    n = board[0] * board[1]
    attempts = [("sb", lambda: cv2.findChessboardCornersSB(gray, board, flags=int(detector_flags)))]
    if fallback:
        # Cheap classic detector first, the exhaustive SB search (slow) last.
        attempts.append(("classic", lambda: cv2.findChessboardCorners(gray, board, flags=CLASSIC_FLAGS)))
        if not int(detector_flags) & cv2.CALIB_CB_EXHAUSTIVE:
            attempts.append(("sb-exhaustive", lambda: cv2.findChessboardCornersSB(
                gray, board, flags=int(detector_flags) | cv2.CALIB_CB_EXHAUSTIVE)))
    for method, attempt in attempts:
        found, corners = attempt()
        if found and corners is not None and len(corners) == n:
            corners = corners.reshape(-1, 2).astype(np.float32)
            sb_accurate = method.startswith("sb") and int(detector_flags) & cv2.CALIB_CB_ACCURACY
            if subpixel and not sb_accurate:
                corners = refine_corners(gray, corners, board)
            return ChessboardDetection(corners, method)
    return ChessboardDetection(None, "")


def grid_symmetries(board):
    """Index permutations of the corner grid under its symmetries (rotations, flips)."""
    cols, rows = board
    idx = np.arange(cols * rows).reshape(rows, cols)
    perms = [idx, idx[::-1, ::-1], idx[::-1, :], idx[:, ::-1]]
    if cols == rows:
        perms += [idx.T, idx.T[::-1, ::-1], idx.T[::-1, :], idx.T[:, ::-1]]
    return [p.reshape(-1) for p in perms]


def _grid_axes(corners, board):
    cols, rows = board
    grid = corners.reshape(rows, cols, 2).astype(np.float64)
    along_row = (grid[:, -1] - grid[:, 0]).mean(axis=0)
    along_col = (grid[-1, :] - grid[0, :]).mean(axis=0)
    return along_row / np.linalg.norm(along_row), along_col / np.linalg.norm(along_col)


def match_corner_order(left, right, board):
    """Reorder the right corners to correspond to the left ones.

    Detectors may number a symmetric board from a different corner in each
    image. The two cameras of a stereo rig are nearly parallel, so the grid's
    row and column directions must agree between the images; the grid
    symmetry that best aligns them is chosen.

    Parameters
    ----------
    left, right : (N, 2) ndarray
        Corners found in the left and right images.
    board : (int, int)
        Inner corners (columns, rows).

    Returns
    -------
    right_reordered : (N, 2) ndarray or None
        None when no symmetry brings both axes within 45 degrees.
    changed : bool
        True when the order had to be changed.
    """
    left_axes = _grid_axes(left, board)
    best, best_score = None, -np.inf
    for k, perm in enumerate(grid_symmetries(board)):
        axes = _grid_axes(right[perm], board)
        score = min(float(left_axes[0] @ axes[0]), float(left_axes[1] @ axes[1]))
        if score > best_score:
            best, best_score = k, score
    if best_score < math.cos(math.radians(45)):
        return None, False
    return right[grid_symmetries(board)[best]], best != 0



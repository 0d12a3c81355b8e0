"""The calibration object: a printed chessboard on a plastic board with ceramic beads (paper 2.5).

The board frame is OpenCV's chessboard object-point frame: inner corner ``(i, j)``
(column ``i``, row ``j``) sits at ``(i * square_mm, j * square_mm, 0)``, x along the
columns, y along the rows, and z = x cross y points INTO the board. The printed face
is z = 0 and faces -z, so a bead that stands ``h`` mm above the face has z = -h.
Lengths are millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from servct_reg.errors import InputError


@dataclass(frozen=True)
class Bead:
    """One ceramic bead.

    Attributes
    ----------
    name : str
        Its colour's name ("red", "green", ...): the label the photos know it by.
    rgb : tuple of 3 int
        Its colour, sRGB 0-255 (what the photo detector looks for; CT cannot see it).
    centre_mm : (3,) tuple
        Centre in board coordinates (z < 0: above the printed face).
    diameter_mm : float
    """

    name: str
    rgb: tuple
    centre_mm: tuple
    diameter_mm: float = 4.0


@dataclass(frozen=True)
class CalibrationObject:
    """The board, its print and its beads.

    Attributes
    ----------
    board : (int, int)
        Inner corners per row and per column, as ``cv2.findChessboardCorners``
        takes its pattern size (columns, rows).
    square_mm : float
        Printed square side.
    plate_mm : (float, float, float)
        The plastic plate's width (x), height (y) and thickness (z); the plate spans
        ``[x0, x0 + w] x [y0, y0 + h] x [0, thickness]`` with ``(x0, y0) = plate_origin_mm``.
    plate_origin_mm : (float, float)
    beads : tuple of Bead
    """

    board: tuple = (9, 6)
    square_mm: float = 10.0
    plate_mm: tuple = (140.0, 110.0, 4.0)
    plate_origin_mm: tuple = (-30.0, -30.0)
    beads: tuple = field(default_factory=tuple)

    def __post_init__(self):
        cols, rows = (int(v) for v in self.board)
        if cols < 3 or rows < 3:
            raise InputError("calibration object", f"the board needs at least 3x3 inner corners, got {self.board}")
        if not self.square_mm > 0:
            raise InputError("calibration object", f"square size must be positive, got {self.square_mm}")
        names = [b.name for b in self.beads]
        if len(set(names)) != len(names):
            raise InputError("calibration object", f"bead names must be distinct, got {names}")

    def corner_points(self) -> np.ndarray:
        """(cols * rows, 3) inner corners in board mm, in OpenCV's detection order
        (row by row, columns fastest)."""
        cols, rows = self.board
        j, i = np.mgrid[0:rows, 0:cols]
        return np.stack([i.ravel() * self.square_mm, j.ravel() * self.square_mm, np.zeros(i.size)], axis=1)

    def bead_centres(self) -> np.ndarray:
        """(K, 3) bead centres in board mm, in the order of ``beads``."""
        return np.array([b.centre_mm for b in self.beads], dtype=np.float64).reshape(-1, 3)

    @property
    def bead_names(self) -> list:
        return [b.name for b in self.beads]

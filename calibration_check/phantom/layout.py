"""The phantom's calibration object and its solid geometry (paper 2.5).

A 9x6 printed chessboard of 3.5 mm squares (35 x 24.5 mm: it fills most of the
endoscope's 40 degree view at 50-80 mm) glued on a 4 mm plastic plate, and six
4 mm ceramic beads of distinct colours on plastic posts around the print, at six
different heights (5-18.5 mm above the printed face) and at irregular positions so
that no rotation or reflection maps the layout near onto itself.

Board frame (:mod:`calibration_check.object`): corner ``(i, j)`` at ``(i s, j s, 0)``,
z into the board; the printed face is z = 0, the plate's underside and the table
z = thickness; beads are at z < 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..object import Bead, CalibrationObject

POST_RADIUS_MM = 1.0
# The post ends inside the bead (glued into a drilled hole), so its top cap is never seen.
POST_INSET = 0.5

# name, sRGB, (x, y) mm on the plate, height of the centre above the printed face (mm)
_BEADS = (
    ("red", (215, 35, 30), (-13.0, -12.0), 8.0),
    ("green", (40, 170, 55), (19.0, -17.0), 10.5),
    ("blue", (35, 65, 215), (46.0, 2.0), 15.5),
    ("yellow", (235, 205, 30), (43.0, 34.0), 18.5),
    ("magenta", (205, 40, 180), (6.0, 33.0), 5.0),
    ("cyan", (30, 195, 205), (-17.0, 17.0), 13.0),
)


def default_object() -> CalibrationObject:
    """The phantom's calibration object (see the module notes).

    Returns
    -------
    CalibrationObject
        9x6 inner corners of 3.5 mm, a 74 x 60 x 4 mm plate, six 4 mm beads.
    """
    beads = tuple(Bead(name, rgb, (x, y, -h), 4.0) for name, rgb, (x, y), h in _BEADS)
    return CalibrationObject(board=(9, 6), square_mm=3.5, plate_mm=(74.0, 60.0, 4.0),
                             plate_origin_mm=(-24.0, -21.0), beads=beads)


@dataclass(frozen=True)
class Solid:
    """The object's solids in board mm.

    Attributes
    ----------
    plate_lo, plate_hi : (3,) ndarray
        Corners of the plate box.
    print_lo, print_hi : (2,) ndarray
        The printed sheet on the face z = 0: the squares plus one square of white border.
    square_mm : float
    board : (int, int)
    bead_centres : (K, 3) ndarray
    bead_radii : (K,) ndarray
    bead_rgb : (K, 3) ndarray
        sRGB 0-1.
    post_xy : (K, 2) ndarray
    post_top_z : (K,) ndarray
        The posts run from z = 0 up to ``post_top_z`` (< 0) inside each bead.
    post_radius : float
    """

    plate_lo: np.ndarray
    plate_hi: np.ndarray
    print_lo: np.ndarray
    print_hi: np.ndarray
    square_mm: float
    board: tuple
    bead_centres: np.ndarray
    bead_radii: np.ndarray
    bead_rgb: np.ndarray
    post_xy: np.ndarray
    post_top_z: np.ndarray
    post_radius: float = POST_RADIUS_MM

    @property
    def thickness(self) -> float:
        return float(self.plate_hi[2])

    def corners(self) -> np.ndarray:
        """(8, 3) corners of the plate box, for framing views."""
        lo, hi = self.plate_lo, self.plate_hi
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])

    def extent_points(self) -> np.ndarray:
        """Points that must be in view to see the whole object: plate corners and bead tops."""
        # each bead's top and its four sides
        steps = np.array([[0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=np.float64)
        beads = (self.bead_centres[:, None, :] + self.bead_radii[:, None, None] * steps).reshape(-1, 3)
        return np.vstack([self.corners(), beads])

    def centre(self) -> np.ndarray:
        """Middle of the object (plate centre, a few mm above the face)."""
        c = 0.5 * (self.plate_lo + self.plate_hi)
        return np.array([c[0], c[1], -5.0])


def solid(obj: CalibrationObject) -> Solid:
    """The solid geometry of a :class:`CalibrationObject` (plate, print, posts, beads)."""
    s = float(obj.square_mm)
    cols, rows = (int(v) for v in obj.board)
    x0, y0 = (float(v) for v in obj.plate_origin_mm)
    w, h, t = (float(v) for v in obj.plate_mm)
    centres = obj.bead_centres()
    radii = np.array([0.5 * b.diameter_mm for b in obj.beads], dtype=np.float64)
    return Solid(
        plate_lo=np.array([x0, y0, 0.0]), plate_hi=np.array([x0 + w, y0 + h, t]),
        print_lo=np.array([-2 * s, -2 * s]), print_hi=np.array([(cols + 1) * s, (rows + 1) * s]),
        square_mm=s, board=(cols, rows), bead_centres=centres, bead_radii=radii,
        bead_rgb=np.array([b.rgb for b in obj.beads], dtype=np.float64).reshape(-1, 3) / 255.0,
        post_xy=centres[:, :2].copy(), post_top_z=centres[:, 2] + POST_INSET * radii,
    )

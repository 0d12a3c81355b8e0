"""The phantom's rigid stereo endoscope: metal shaft, tip face, pupils, pinholes.

Paper sections 2.1, 2.4 and 2.5. The da Vinci endoscope is a 12 mm rigid metal
shaft; Experiment 1 used a 30 degree scope (bevelled tip face, view 30 degrees
off the shaft axis), Experiment 2 a 0 degree scope (flat face). The two camera
pupils sit on the tip face, one baseline (about 5.5 mm) apart, and the user
marks them there in the CT; but the *effective* pinholes of the optics lie a
few millimetres inside the shaft, along its axis (section 2.5: "allowing a
small translation into the body of the endoscope improves accuracy").

Geometry of one frame (all in CT millimetres):

* the raw left camera (OpenCV axes) has its centre at the left pinhole, z along
  the viewing direction ``v``;
* the right pinhole is the left one plus the rig's baseline vector
  (``-R.T @ T`` in the left camera frame), so the CT geometry and the stereo
  rig agree exactly;
* the shaft axis ``a`` (unit, from the handle towards the tip) is ``v`` for the
  0 degree scope and ``cos(30) v - sin(30) y_cam`` for the 30 degree scope (the
  view looks 30 degrees "down" the image from the shaft);
* pupils = pinholes + ``offset * a``; the tip face passes through their
  midpoint with normal ``v`` (a bevel for the 30 degree scope).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import frames
from ..errors import InputError


@dataclass(frozen=True)
class Endoscope:
    """A rigid stereo endoscope model.

    Attributes
    ----------
    angle_deg : float
        Viewing angle off the shaft axis (0 or 30).
    diameter_mm : float
        Shaft diameter (12 mm for the da Vinci endoscope).
    pinhole_offset_mm : float
        Depth of the effective pinholes behind the pupils, along the shaft.
    length_mm : float
        Length of the metal shaft behind the tip (it leaves the CT's field of view).
    """

    angle_deg: float
    diameter_mm: float = 12.0
    pinhole_offset_mm: float = 3.0
    length_mm: float = 350.0

    def __post_init__(self):
        if not 0 <= self.angle_deg < 90:
            raise InputError("endoscope", f"viewing angle must be in [0, 90) degrees, got {self.angle_deg}")
        if not self.diameter_mm > 0 or not self.length_mm > 0 or not self.pinhole_offset_mm >= 0:
            raise InputError("endoscope", "diameter and length must be positive and the pinhole offset non-negative")

    @property
    def radius_mm(self) -> float:
        return 0.5 * self.diameter_mm


@dataclass(frozen=True, eq=False)
class EndoscopePose:
    """Where the endoscope and its cameras are in one CT (one frame).

    Attributes
    ----------
    scope : Endoscope
    left_raw_from_ct : (4, 4) ndarray
        Pose of the raw left camera.
    axis : (3,) ndarray
        Unit shaft direction, from the handle towards the tip.
    tip_centre : (3,) ndarray
        Centre of the tip face (on the shaft axis).
    face_normal : (3,) ndarray
        Unit outward normal of the tip face (the viewing direction).
    pupils : (2, 3) ndarray
        Left and right pupils on the tip face.
    pinholes : (2, 3) ndarray
        Left and right effective pinholes (camera centres).
    """

    scope: Endoscope
    left_raw_from_ct: np.ndarray
    axis: np.ndarray
    tip_centre: np.ndarray
    face_normal: np.ndarray
    pupils: np.ndarray
    pinholes: np.ndarray

    @property
    def viewing_direction(self) -> np.ndarray:
        """Optical axis of the raw left camera in CT coordinates."""
        return frames.invert(self.left_raw_from_ct)[:3, 2].copy()

    def distance(self, points) -> np.ndarray:
        """Signed distance (mm) to the metal shaft (negative inside)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.tip_centre
        along = p @ self.axis
        radial = np.linalg.norm(p - along[:, None] * self.axis, axis=1) - self.scope.radius_mm
        face = p @ self.face_normal
        back = -along - self.scope.length_mm
        return np.maximum(np.maximum(radial, face), back)

    def shaft_segment(self) -> tuple:
        """(tip centre, handle end) of the shaft axis in CT mm."""
        return self.tip_centre, self.tip_centre - self.scope.length_mm * self.axis

    def distance_to_axis_segment(self, points) -> np.ndarray:
        """Distance (mm) of points to the shaft's axis segment."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.tip_centre
        along = np.clip(p @ self.axis, -self.scope.length_mm, 0.0)
        return np.linalg.norm(p - along[:, None] * self.axis, axis=1)


def place_endoscope(scope: Endoscope, right_centre_in_left, ct_from_left_raw) -> EndoscopePose:
    """The endoscope geometry that goes with a raw left camera pose.

    Parameters
    ----------
    scope : Endoscope
    right_centre_in_left : (3,) array_like
        Right camera centre in the raw left camera frame (``-R.T @ T`` of the rig).
    ct_from_left_raw : (4, 4) array_like
        Pose of the raw left camera in the CT (its centre is the left pinhole).

    Returns
    -------
    EndoscopePose
    """
    ct_from_left_raw = frames.validate_rigid(ct_from_left_raw, "ct_from_left_raw")
    rot = ct_from_left_raw[:3, :3]
    left = ct_from_left_raw[:3, 3]
    y_cam, v = rot[:, 1], rot[:, 2]
    alpha = np.radians(scope.angle_deg)
    axis = np.cos(alpha) * v - np.sin(alpha) * y_cam
    axis /= np.linalg.norm(axis)
    right = left + rot @ np.asarray(right_centre_in_left, dtype=np.float64)
    pinholes = np.stack([left, right])
    pupils = pinholes + scope.pinhole_offset_mm * axis
    tip_centre = pupils.mean(axis=0)
    return EndoscopePose(
        scope=scope,
        left_raw_from_ct=frames.invert(ct_from_left_raw),
        axis=axis,
        tip_centre=tip_centre,
        face_normal=v.copy(),
        pupils=pupils,
        pinholes=pinholes,
    )

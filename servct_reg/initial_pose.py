"""Initial CT-to-camera pose from the marks, or marks proposed from the tip (paper section 2.4).

The paper marks the left and right camera positions on the end of the
endoscope and a target point roughly along the viewing direction; these
"define an axis system and an initial estimate of the rigid transformation from
CT to stereo endoscopic camera coordinates". With OpenCV camera axes:

- origin: the left camera mark;
- x: from the left to the right camera mark (the rectified rig's baseline);
- z: towards the target, made orthogonal to x;
- y = z cross x (image down), so (x, y, z) is right-handed.

This approximates the RECTIFIED left camera, whose x axis is the baseline.
It is a starting point for the alignment (section 2.6), which rotates about
the left camera and shifts along the shaft.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from . import frames
from .errors import InputError
from .markups import Marks

log = logging.getLogger(__name__)

MIN_TARGET_ANGLE_DEG = 5.0


@dataclass(frozen=True, eq=False)
class InitialPose:
    """``cam_from_ct`` from three marks, and the marks' own figures.

    Attributes
    ----------
    cam_from_ct : (4, 4) ndarray
    baseline_mm : float
        Distance between the camera marks.
    target_distance_mm : float
        Distance from the left camera mark to the target.
    target_angle_deg : float
        Angle between the baseline and the direction to the target (90 is ideal).
    proposed : bool
        The marks were proposed from the endoscope geometry, not marked by hand.
    """

    cam_from_ct: np.ndarray
    baseline_mm: float
    target_distance_mm: float
    target_angle_deg: float
    proposed: bool = False


def cam_from_marks(left_camera, right_camera, target, source="marks") -> np.ndarray:
    """The rigid ``cam_from_ct`` whose origin is the left mark, x the baseline, z towards the target.

    Parameters
    ----------
    left_camera, right_camera, target : (3,) array_like
        LPS mm.

    Returns
    -------
    (4, 4) ndarray of float64

    Raises
    ------
    InputError
        When the camera marks coincide or the target lies on the baseline's line.
    """
    left = np.asarray(left_camera, dtype=np.float64).reshape(3)
    right = np.asarray(right_camera, dtype=np.float64).reshape(3)
    target = np.asarray(target, dtype=np.float64).reshape(3)
    baseline = right - left
    b = np.linalg.norm(baseline)
    if not b > 1e-3:
        raise InputError(source, "the left and right camera marks coincide")
    x = baseline / b
    to_target = target - left
    dist = np.linalg.norm(to_target)
    if not dist > 1e-3:
        raise InputError(source, "the target coincides with the left camera mark")
    angle = np.degrees(np.arccos(np.clip(x @ to_target / dist, -1, 1)))
    if min(angle, 180 - angle) < MIN_TARGET_ANGLE_DEG:
        raise InputError(source, f"the target lies {angle:.1f} deg from the baseline's line; it must be off that line")
    z = to_target - (to_target @ x) * x
    z /= np.linalg.norm(z)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])  # rows: camera axes in CT coordinates
    return frames.rigid(rot, -rot @ left)


def initial_pose(marks: Marks) -> InitialPose:
    """:func:`cam_from_marks` of a frame's marks, with their figures (paper section 2.4)."""
    cam_from_ct = cam_from_marks(marks.left_camera, marks.right_camera, marks.target, marks.source)
    to_target = marks.target - marks.left_camera
    baseline = marks.right_camera - marks.left_camera
    cos_angle = baseline @ to_target / np.linalg.norm(baseline) / np.linalg.norm(to_target)
    angle = float(np.degrees(np.arccos(np.clip(cos_angle, -1, 1))))
    pose = InitialPose(
        cam_from_ct=cam_from_ct,
        baseline_mm=float(np.linalg.norm(baseline)),
        target_distance_mm=float(np.linalg.norm(to_target)),
        target_angle_deg=angle,
        proposed=marks.proposed,
    )
    if abs(angle - 90) > 45:
        log.warning("%s: the target is %.0f deg from the baseline; expected roughly 90", marks.source, angle)
    log.info(
        "initial pose from %s%s: baseline %.2f mm, target %.1f mm away at %.0f deg from the baseline",
        marks.source, " (proposed)" if marks.proposed else "", pose.baseline_mm, pose.target_distance_mm, angle,
    )  # fmt: skip
    return pose


def propose_marks(
    endoscope, baseline_mm: float, target_distance_mm: float = 50.0, roll_deg: float = 0.0, source="proposed"
) -> Marks:
    """Camera and target marks proposed from the tip geometry, for frames without hand marks.

    The cameras sit on the tip face, either side of its centre at
    +-``baseline_mm``/2 along the image x direction; the target lies
    ``target_distance_mm`` along the face normal (the viewing direction). The
    image y (down) direction is taken along the bevel's tilt (a 30 degree scope
    looking "down"); for a flat face (0 degree scope) the roll about the axis is
    not visible in the CT, and y is taken along the CT's posterior (+y LPS)
    direction, i.e. towards the table for a supine specimen. ``roll_deg``
    rotates the pair about the normal (180: a 30 degree scope looking "up").
    This is a PROPOSAL: the roll in particular must be set by the alignment.

    Parameters
    ----------
    endoscope : EndoscopeGeometry
    baseline_mm : float
        Stereo baseline (from the calibration).
    target_distance_mm : float
    roll_deg : float

    Returns
    -------
    Marks
        With ``proposed=True``.
    """
    if not baseline_mm > 0 or not target_distance_mm > 0:
        raise InputError(source, "baseline and target distance must be positive")
    z = np.asarray(endoscope.tip_face_normal, dtype=np.float64)
    z = z / np.linalg.norm(z)
    a = np.asarray(endoscope.axis, dtype=np.float64)
    tilt = z - (z @ a) * a
    if np.linalg.norm(tilt) < np.sin(np.radians(2.0)):
        tilt = np.array([0.0, 1.0, 0.0])  # flat face: fall back on CT posterior
        if abs(tilt @ z) > 0.95:
            tilt = np.array([0.0, 0.0, -1.0])
    y = tilt - (tilt @ z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    if roll_deg:
        r = Rotation.from_rotvec(np.radians(roll_deg) * z)
        x, y = r.apply(x), r.apply(y)
    centre = np.asarray(endoscope.tip_face_centre, dtype=np.float64)
    half = 0.5 * baseline_mm * x
    return Marks(
        left_camera=centre - half,
        right_camera=centre + half,
        target=centre + target_distance_mm * z,
        source=source,
        proposed=True,
    )


def marks_on_tip(marks: Marks, endoscope) -> dict:
    """How far the camera marks are from the measured tip face, and the view from its normal.

    Returns a dict: ``left_face_mm`` / ``right_face_mm`` (distance from the face
    plane), ``left_axis_mm`` / ``right_axis_mm`` (distance from the shaft axis),
    ``view_to_normal_deg`` (angle between the pose's z axis and the face normal).
    """
    centre = np.asarray(endoscope.tip_face_centre)
    n = np.asarray(endoscope.tip_face_normal)
    a = np.asarray(endoscope.axis)
    p0 = np.asarray(endoscope.axis_point)
    out = {}
    for side in ("left", "right"):
        p = getattr(marks, f"{side}_camera")
        out[f"{side}_face_mm"] = float(abs((p - centre) @ n))
        rel = p - p0
        out[f"{side}_axis_mm"] = float(np.linalg.norm(rel - (rel @ a) * a))
    z = cam_from_marks(marks.left_camera, marks.right_camera, marks.target, marks.source)[2, :3]
    out["view_to_normal_deg"] = float(np.degrees(np.arccos(np.clip(z @ n, -1, 1))))
    return out

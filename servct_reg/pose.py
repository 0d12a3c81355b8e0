"""The constrained endoscope pose and the averaging of repeated alignments.

Paper sections 2.6-2.7. During alignment only the three rotations about the left
camera centre and a small shift along the endoscope shaft may change, so the
camera-to-anatomy distance measured by the CT is kept. Repeated alignments are
averaged with Markley's quaternion eigen method for the rotation and the
"C_ct" method for the translation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from . import frames
from .errors import InputError


@dataclass(frozen=True)
class PoseBounds:
    """Search bounds of the constrained parameters (paper 2.6: small corrections)."""

    rotation_deg: float = 10.0
    shift_mm: float = 10.0

    def __post_init__(self):
        if not (self.rotation_deg > 0 and self.shift_mm >= 0):
            raise InputError("bounds", "rotation bound must be positive and shift bound non-negative")


@dataclass(frozen=True, eq=False)
class ConstrainedPose:
    """``cam_from_ct`` as a function of (rotation vector, shift) about an initial pose.

    The parameters are a rotation vector ``r`` (radians, in the camera frame: about
    x tilts the view up/down, about y left/right, about z rolls it) applied about
    the left camera centre, and a shift ``s`` (mm) of the camera centre along the
    shaft: positive ``s`` moves the pinhole back into the endoscope, against
    ``shaft_direction``.

    Attributes
    ----------
    initial_cam_from_ct : (4, 4) ndarray
        Starting pose (for example from the marks, paper 2.4).
    shaft_direction : (3,) ndarray
        Unit vector along the shaft in CT coordinates, pointing out of the tip
        (toward the anatomy).
    bounds : PoseBounds
    """

    initial_cam_from_ct: np.ndarray
    shaft_direction: np.ndarray
    bounds: PoseBounds = PoseBounds()

    def __post_init__(self):
        frames.validate_rigid(self.initial_cam_from_ct, "initial cam_from_ct")
        a = np.asarray(self.shaft_direction, dtype=np.float64)
        n = np.linalg.norm(a)
        if a.shape != (3,) or not np.isfinite(n) or n == 0:
            raise InputError("shaft direction", "must be a non-zero 3-vector")
        object.__setattr__(self, "shaft_direction", a / n)
        object.__setattr__(self, "initial_cam_from_ct", np.asarray(self.initial_cam_from_ct, dtype=np.float64))

    @property
    def initial_centre(self) -> np.ndarray:
        return frames.camera_centre(self.initial_cam_from_ct)

    def cam_from_ct(self, params) -> np.ndarray:
        """The pose for parameters ``(rx, ry, rz, s)`` (radians, radians, radians, mm)."""
        params = np.asarray(params, dtype=np.float64)
        rot = Rotation.from_rotvec(params[:3]).as_matrix() @ self.initial_cam_from_ct[:3, :3]
        centre = self.initial_centre - params[3] * self.shaft_direction
        return frames.rigid(rot, -rot @ centre)

    def params(self, cam_from_ct) -> np.ndarray:
        """Parameters of a pose, projecting its centre onto the shaft line.

        Returns ``(rx, ry, rz, s)``. A pose whose centre is off the shaft line
        through the initial centre is not representable; its off-line distance is
        ignored here and reported by :meth:`off_axis_mm`.
        """
        cam_from_ct = frames.validate_rigid(cam_from_ct, "cam_from_ct")
        delta = Rotation.from_matrix(cam_from_ct[:3, :3] @ self.initial_cam_from_ct[:3, :3].T)
        shift = -np.dot(frames.camera_centre(cam_from_ct) - self.initial_centre, self.shaft_direction)
        return np.r_[delta.as_rotvec(), shift]

    def off_axis_mm(self, cam_from_ct) -> float:
        """Distance of a pose's camera centre from the shaft line through the initial centre."""
        d = frames.camera_centre(cam_from_ct) - self.initial_centre
        return float(np.linalg.norm(d - np.dot(d, self.shaft_direction) * self.shaft_direction))

    def lower_upper(self):
        """Parameter bounds as two arrays (radians, mm)."""
        r = np.deg2rad(self.bounds.rotation_deg)
        s = self.bounds.shift_mm
        return np.array([-r, -r, -r, -s]), np.array([r, r, r, s])


def mean_rotation(rotations, weights=None) -> Rotation:
    """Mean of rotations by Markley's quaternion eigen method (paper 2.7).

    The mean quaternion is the eigenvector of the largest eigenvalue of
    ``M = sum_i w_i q_i q_i^T`` (Markley et al. 2007), which minimises the
    weighted sum of squared Frobenius distances between rotation matrices.
    ``scipy.spatial.transform.Rotation.mean`` computes exactly this (its
    "chordal L2 mean" through the same eigenproblem); the test suite checks the
    equivalence against an explicit eigen-decomposition.

    Parameters
    ----------
    rotations : Rotation or sequence of (3, 3) arrays
    weights : (n,) array_like, optional

    Returns
    -------
    Rotation
    """
    if not isinstance(rotations, Rotation):
        rotations = Rotation.from_matrix(np.asarray(rotations, dtype=np.float64))
    return rotations.mean(weights=weights)


def mean_pose(cams_from_ct, centre_ct, weights=None) -> np.ndarray:
    """Average rigid transforms about a relevant centre (paper 2.7).

    ``R = markley_mean(R_i)``; ``T = mean_i(R_i C + T_i) - R C`` with ``C`` a CT
    point near the middle of the viewed surface. Averaging the ``T_i`` directly
    would average the motion of the CT origin, far from the anatomy.

    Parameters
    ----------
    cams_from_ct : sequence of (4, 4) array_like
        The alignments to average (at least one).
    centre_ct : (3,) array_like
        The centre of rotation C_ct in CT mm.
    weights : (n,) array_like, optional
        Non-negative weights.

    Returns
    -------
    (4, 4) ndarray
    """
    poses = np.asarray([frames.validate_rigid(p, "alignment") for p in cams_from_ct])
    if len(poses) == 0:
        raise InputError("alignments", "nothing to average")
    w = np.ones(len(poses)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(poses),) or np.any(w < 0) or w.sum() <= 0:
        raise InputError("weights", "must be non-negative, one per alignment, not all zero")
    c = np.asarray(centre_ct, dtype=np.float64)
    rot = mean_rotation(poses[:, :3, :3], w).as_matrix()
    y = np.einsum("nij,j->ni", poses[:, :3, :3], c) + poses[:, :3, 3]
    return frames.rigid(rot, (w[:, None] * y).sum(0) / w.sum() - rot @ c)

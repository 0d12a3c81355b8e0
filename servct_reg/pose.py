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
from . import optioncheck as check
from .errors import InputError


@dataclass(frozen=True)
class PoseBounds:
    """Search bounds of the constrained parameters (paper 2.6: small corrections)."""

    rotation_deg: float = 20.0  # the roll from two clicked camera points can be >10 degrees off
    shift_mm: float = 10.0

    def __post_init__(self):
        check.number("rotation_deg", self.rotation_deg, 0, 180, strict=True)
        check.number("shift_mm", self.shift_mm, 0)


@dataclass(frozen=True, eq=False)
class ConstrainedPose:
    """``cam_from_ct`` as a function of (rotation vector, shift) about an initial pose.

    The parameters are a rotation vector ``r`` (radians, in the camera frame: about
    x tilts the view up/down, about y left/right, about z rolls it) and a shift
    ``s`` (mm) of the camera centre along the shaft: positive ``s`` moves the
    pinhole back into the endoscope, against ``shaft_direction``.

    Where the camera centre sits (paper 2.4-2.6) is one of two rules:

    * ``tip_centre`` is None (the paper's rule): the left camera centre is the
      initial pose's (the clicked left-camera mark), fixed while the view
      rotates about it, and moved only by the shift.
    * ``tip_centre`` given (with ``baseline_mm``): the two pinholes sit
      symmetrically about the endoscope's axis on the tip face, so the left
      centre is ``tip_centre - (b/2) x - s a``, with ``x`` the rotated camera's
      baseline axis and ``a`` the shaft direction. The camera position then comes
      from the endoscope measured in the CT (good to a fraction of a voxel) and
      the calibrated baseline instead of a click (about 1 mm off).

    Attributes
    ----------
    initial_cam_from_ct : (4, 4) ndarray
        Starting pose (for example from the marks, paper 2.4); only its rotation
        is used when ``tip_centre`` is given.
    shaft_direction : (3,) ndarray
        Unit vector along the shaft in CT coordinates, pointing out of the tip
        (toward the anatomy).
    bounds : PoseBounds
    tip_centre : (3,) ndarray, optional
        Where the endoscope axis pierces the tip face (CT mm).
    baseline_mm : float, optional
        Stereo baseline b (required with ``tip_centre``).
    """

    initial_cam_from_ct: np.ndarray
    shaft_direction: np.ndarray
    bounds: PoseBounds = PoseBounds()
    tip_centre: np.ndarray | None = None
    baseline_mm: float | None = None

    def __post_init__(self):
        frames.validate_rigid(self.initial_cam_from_ct, "initial cam_from_ct")
        a = np.asarray(self.shaft_direction, dtype=np.float64)
        n = np.linalg.norm(a)
        if a.shape != (3,) or not np.isfinite(n) or n == 0:
            raise InputError("shaft direction", "must be a non-zero 3-vector")
        object.__setattr__(self, "shaft_direction", a / n)
        object.__setattr__(self, "initial_cam_from_ct", np.asarray(self.initial_cam_from_ct, dtype=np.float64))
        if self.tip_centre is not None:
            tip = np.asarray(self.tip_centre, dtype=np.float64)
            if tip.shape != (3,) or not np.all(np.isfinite(tip)):
                raise InputError("tip centre", "must be a finite 3-vector")
            if self.baseline_mm is None or not self.baseline_mm > 0:
                raise InputError("baseline", "a positive baseline is needed to place the cameras on the tip")
            object.__setattr__(self, "tip_centre", tip)

    def _anchor(self, rot) -> np.ndarray:
        """Camera centre at zero shift for camera orientation ``rot`` (rows = axes in CT)."""
        if self.tip_centre is None:
            return frames.camera_centre(self.initial_cam_from_ct)
        return self.tip_centre - 0.5 * self.baseline_mm * rot[0]

    def cam_from_ct(self, params) -> np.ndarray:
        """The pose for parameters ``(rx, ry, rz, s)`` (radians, radians, radians, mm)."""
        params = np.asarray(params, dtype=np.float64)
        rot = Rotation.from_rotvec(params[:3]).as_matrix() @ self.initial_cam_from_ct[:3, :3]
        centre = self._anchor(rot) - params[3] * self.shaft_direction
        return frames.rigid(rot, -rot @ centre)

    def params(self, cam_from_ct) -> np.ndarray:
        """Parameters of a pose, projecting its centre onto the shaft line.

        Returns ``(rx, ry, rz, s)``. A pose whose centre is off the shaft line
        through its anchor is not representable; its off-line distance is
        ignored here and reported by :meth:`off_axis_mm`.
        """
        cam_from_ct = frames.validate_rigid(cam_from_ct, "cam_from_ct")
        delta = Rotation.from_matrix(cam_from_ct[:3, :3] @ self.initial_cam_from_ct[:3, :3].T)
        d = frames.camera_centre(cam_from_ct) - self._anchor(cam_from_ct[:3, :3])
        return np.r_[delta.as_rotvec(), -np.dot(d, self.shaft_direction)]

    def off_axis_mm(self, cam_from_ct) -> float:
        """Distance of a pose's camera centre from the shaft line through its anchor."""
        d = frames.camera_centre(cam_from_ct) - self._anchor(np.asarray(cam_from_ct)[:3, :3])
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

"""Rigid transforms as 4x4 float64 arrays named ``<to>_from_<from>``.

``p_cam = cam_from_ct @ p_ct`` (homogeneous). Rotations go through
:class:`scipy.spatial.transform.Rotation`.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InputError


def rigid(rotation, translation) -> np.ndarray:
    """Build a 4x4 rigid transform.

    Parameters
    ----------
    rotation : (3, 3) array_like or scipy Rotation
        The rotation part.
    translation : (3,) array_like
        The translation part, in millimetres.

    Returns
    -------
    (4, 4) ndarray of float64
    """
    if isinstance(rotation, Rotation):
        rotation = rotation.as_matrix()
    out = np.eye(4)
    out[:3, :3] = np.asarray(rotation, dtype=np.float64)
    out[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return out


def invert(transform) -> np.ndarray:
    """Invert a rigid 4x4 transform exactly (R^T, -R^T t)."""
    transform = np.asarray(transform, dtype=np.float64)
    rot = transform[:3, :3]
    return rigid(rot.T, -rot.T @ transform[:3, 3])


def apply(transform, points) -> np.ndarray:
    """Apply a 4x4 transform to points of shape (..., 3)."""
    transform = np.asarray(transform, dtype=np.float64)
    return rotate(transform, points) + transform[:3, 3]


def rotate(transform, vectors) -> np.ndarray:
    """Apply only the rotation of a 4x4 transform to vectors of shape (..., 3)."""
    # einsum rather than matmul: BLAS threads make (N, 3) @ (3, 3) 10-20x slower
    # when the machine is busy, and einsum gives the same result single-threaded.
    rot = np.asarray(transform, dtype=np.float64)[:3, :3]
    return np.einsum("...j,ij->...i", np.asarray(vectors, dtype=np.float64), rot)


def camera_centre(cam_from_world) -> np.ndarray:
    """The camera centre in world coordinates: -R^T t."""
    return invert(cam_from_world)[:3, 3]


def validate_rigid(transform, source="transform", tol: float = 1e-6) -> np.ndarray:
    """Check that ``transform`` is a finite 4x4 rigid transform; return it as float64.

    Raises
    ------
    InputError
        When the shape is wrong, a value is not finite, the rotation is not
        orthonormal with determinant +1, or the last row is not (0, 0, 0, 1).
    """
    try:
        transform = np.asarray(transform, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(source, "transform is not numeric") from None
    if transform.shape != (4, 4):
        raise InputError(source, f"transform must be 4x4, got shape {transform.shape}")
    if not np.all(np.isfinite(transform)):
        raise InputError(source, "transform has non-finite values")
    rot = transform[:3, :3]
    if not np.allclose(rot @ rot.T, np.eye(3), atol=tol) or np.linalg.det(rot) < 0:
        raise InputError(source, "rotation part is not a proper rotation")
    if not np.allclose(transform[3], [0, 0, 0, 1], atol=tol):
        raise InputError(source, "last row must be 0 0 0 1")
    return transform

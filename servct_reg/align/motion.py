"""How a rendered view changes when the constrained pose moves a little (paper 2.6).

The Gauss-Newton finish of the alignment needs the derivative of the rendered
disparity with respect to the four pose parameters. Rendering the surface at
four slightly moved poses gives it by finite differences; here it comes from
the one render the residual needs anyway. The CT surface is a triangle mesh:
a pixel's ray meets the plane of its hit triangle, and when the camera moves
by a small rigid motion that moves the hit point ``X`` (camera frame) by
``dX``, the depth along the fixed ray changes by ``n . dX / (n . r)`` (``n``
the plane's normal, ``r`` the ray with z = 1). That is exactly the derivative
of the rendered surface, wherever the pixel does not cross a depth edge.
"""

from __future__ import annotations

import numpy as np

from .. import frames
from ..pose import ConstrainedPose


def pose_twists(pose: ConstrainedPose, params, eps=None) -> np.ndarray:
    """The camera-frame motion of fixed CT points per unit change of each parameter.

    Parameters
    ----------
    pose : ConstrainedPose
    params : (4,) array_like
        Where (radians, mm).
    eps : (4,) array_like, optional
        Central-difference steps of the pose matrices (default 1e-6 rad, 1e-5 mm:
        the pose is smooth in its parameters, so these are exact to about 1e-10).

    Returns
    -------
    (4, 3, 4) ndarray
        ``A[k]`` with ``dX/dp_k = A[k][:, :3] @ X + A[k][:, 3]`` for a point at ``X``
        in the camera frame at ``params``.
    """
    params = np.asarray(params, dtype=np.float64)
    eps = np.array([1e-6, 1e-6, 1e-6, 1e-5]) if eps is None else np.asarray(eps, dtype=np.float64)
    back = frames.invert(pose.cam_from_ct(params))
    out = np.empty((4, 3, 4))
    for k in range(4):
        step = np.zeros(4)
        step[k] = eps[k]
        d = (pose.cam_from_ct(params + step) - pose.cam_from_ct(params - step)) / (2 * eps[k])
        out[k] = (d @ back)[:3]
    return out


def _rates(a):
    """The rotation rate (w) and the velocity (v) of a camera-frame motion ``dX = A X + a``
    (A skew-symmetric: ``A X = w x X``)."""
    w = 0.5 * np.array([a[2, 1] - a[1, 2], a[0, 2] - a[2, 0], a[1, 0] - a[0, 1]])
    return w, a[:, 3]


def depth_derivatives(depth, directions, normals, twists) -> np.ndarray:
    """d(z-depth)/d(parameter) of every pixel of a view, along its fixed ray.

    Parameters
    ----------
    depth : (H, W) ndarray
        z-depth, NaN where no hit.
    directions : (H, W, 3) ndarray
        Camera-frame rays with z = 1.
    normals : (H, W, 3) ndarray
        Camera-frame normals of the hit triangles (either orientation).
    twists : (4, 3, 4) ndarray
        From :func:`pose_twists`.

    Returns
    -------
    (H, W, 4) ndarray
        NaN where no hit (and where the ray grazes its triangle).
    """
    # Component-wise: (N, 3) @ (3, 3) through BLAS is slow on a busy machine.
    x, y = directions[..., 0] * depth, directions[..., 1] * depth
    z = depth
    nx, ny, nz = normals[..., 0], normals[..., 1], normals[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        inv_facing = 1.0 / (nx * directions[..., 0] + ny * directions[..., 1] + nz * directions[..., 2])
        # n . (w x X + v) = w . (X x n) + v . n
        cx, cy, cz = y * nz - z * ny, z * nx - x * nz, x * ny - y * nx
        out = np.empty(depth.shape + (len(twists),))
        for k, a in enumerate(twists):
            w, v = _rates(a)
            out[..., k] = (w[0] * cx + w[1] * cy + w[2] * cz + v[0] * nx + v[1] * ny + v[2] * nz) * inv_facing
    return out


def disparity_derivatives(view, rig, twists) -> np.ndarray:
    """d(disparity)/d(parameter) of a rendered left view (:func:`depth_derivatives`
    times ``d(d)/dZ = -(d - doffs) / Z = -f b / Z^2``).

    Parameters
    ----------
    view : ViewRender
        The level's left view at the pose (its depth, rays and hit triangles' normals).
    rig : RectifiedStereo
        The level's rig.
    twists : (4, 3, 4) ndarray
        From :func:`pose_twists`.

    Returns
    -------
    (H, W, 4) ndarray
    """
    dz = depth_derivatives(view.depth, view.directions, view.normals, twists)
    with np.errstate(invalid="ignore", divide="ignore"):
        return dz * (-rig.f * rig.baseline / view.depth**2)[..., None]


def jump_mask(values, threshold: float) -> np.ndarray:
    """Pixels whose value differs from a 4-neighbour's by more than ``threshold``,
    or that border a pixel without a value (both pixels of a jump are marked)."""
    v = np.asarray(values, dtype=np.float64)
    out = ~np.isfinite(v)
    for axis in (0, 1):
        a = np.moveaxis(v, axis, 0)
        with np.errstate(invalid="ignore"):
            jump = ~(np.abs(a[1:] - a[:-1]) <= threshold)
        o = np.moveaxis(out, axis, 0)
        o[1:] |= jump
        o[:-1] |= jump
    return out


def image_motion(depth, directions, K, twists) -> np.ndarray:
    """Image motion of the surface point seen at each pixel, per unit parameter.

    Parameters
    ----------
    depth : (H, W) ndarray
        z-depth of the seen points, NaN where none.
    directions : (H, W, 3) ndarray
        Camera-frame rays with z = 1.
    K : (3, 3) array_like
        The camera's intrinsics (no skew).
    twists : (4, 3, 4) ndarray
        The points' camera-frame motion per parameter (:func:`pose_twists`).

    Returns
    -------
    (H, W, 4, 2) ndarray
        ``(du, dv)`` per parameter, pixels per radian or mm; NaN where no point.
    """
    K = np.asarray(K, dtype=np.float64)
    rx, ry = directions[..., 0], directions[..., 1]
    x, y, z = rx * depth, ry * depth, depth
    out = np.empty(depth.shape + (len(twists), 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        inv_z = 1.0 / depth
        for k, a in enumerate(twists):
            w, v = _rates(a)
            # dX = w x X + v
            dx = w[1] * z - w[2] * y + v[0]
            dy = w[2] * x - w[0] * z + v[1]
            dz = w[0] * y - w[1] * x + v[2]
            out[..., k, 0] = K[0, 0] * (dx - rx * dz) * inv_z
            out[..., k, 1] = K[1, 1] * (dy - ry * dz) * inv_z
    return out

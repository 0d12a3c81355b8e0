"""How much of a CT voxel a surface fills: the partial-volume response.

A voxel integrates the tissue indicator over its footprint (a box) blurred by
the scanner's point spread (a Gaussian). For a locally flat surface at signed
depth ``x`` inside (``x = -d``) along the surface normal, the filled fraction
is the box-Gaussian edge profile

    F(x) = (s / b) [G((x + b/2) / s) - G((x - b/2) / s)],   G(u) = u Phi(u) + phi(u),

with ``b`` the voxel's extent along the normal and ``s`` the point spread along
it; ``F`` tends to ``Phi(x / s)`` as ``b -> 0`` and to a linear ramp over one
voxel as ``s -> 0``. For a voxel of spacings ``h_i`` and a unit normal ``n``
in the grid's axes, ``b^2 = sum n_i^2 h_i^2`` (the same variance as the
voxel's projection) and ``s^2 = sum n_i^2 (p h_i)^2``, so thick slices blur
surfaces that face along the slice axis more, as they do on a scanner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)


def _g(u):
    return u * ndtr(u) + _INV_SQRT_2PI * np.exp(-0.5 * u * u)


def box_gauss_fraction(x, box, psf):
    """F(x) above, vectorised over arrays of ``x``, ``box`` and ``psf`` (mm, psf > 0)."""
    x, box, psf = np.broadcast_arrays(np.asarray(x, dtype=np.float64), box, psf)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (psf / box) * (_g((x + 0.5 * box) / psf) - _g((x - 0.5 * box) / psf))
    thin = ~(box > 1e-9)
    # The limit for a vanishing box, evaluated only where it is needed (voxels always have a box).
    out = np.where(thin, ndtr(x / psf), out) if thin.any() else np.asarray(out)
    return np.clip(out, 0.0, 1.0)


@dataclass(frozen=True, eq=False)
class GaussianResponse:
    """One Gaussian of ``sigma`` mm for the voxel and point spread (isotropic)."""

    sigma: float

    @property
    def reach(self) -> float:
        return 6.0 * float(np.max(self.sigma))

    def fraction(self, x, sel=slice(None)):
        sigma = self.sigma if np.ndim(self.sigma) == 0 else np.asarray(self.sigma)[sel]
        return ndtr(np.asarray(x, dtype=np.float64) / sigma)


@dataclass(frozen=True, eq=False)
class BoxGaussResponse:
    """The box-Gaussian edge profile with per-point widths (see the module notes).

    Attributes
    ----------
    box, psf : float or (N,) ndarray
        Voxel extent and point spread along each point's surface normal, mm.
    """

    box: object
    psf: object

    @property
    def reach(self) -> float:
        return float(np.max(self.box)) + 6.0 * float(np.max(self.psf))

    def fraction(self, x, sel=slice(None)):
        box = self.box if np.ndim(self.box) == 0 else np.asarray(self.box)[sel]
        psf = self.psf if np.ndim(self.psf) == 0 else np.asarray(self.psf)[sel]
        return box_gauss_fraction(x, box, psf)


def voxel_response(normals_grid, spacing, psf_voxels: float) -> BoxGaussResponse:
    """The response of voxels of ``spacing`` (grid axes i, j, k) to surfaces with
    unit ``normals_grid`` (N, 3) expressed in the grid's axes."""
    n2 = np.asarray(normals_grid, dtype=np.float64) ** 2
    h2 = np.asarray(spacing, dtype=np.float64) ** 2
    box = np.sqrt(n2 @ h2)
    return BoxGaussResponse(box, psf_voxels * box)


def threshold_depth(fraction: float, box: float, psf: float) -> float:
    """Signed distance d (mm, positive outside) at which a flat surface's filled
    fraction equals ``fraction``: where a threshold puts the surface."""
    lo, hi = -3.0 * (box + psf), 3.0 * (box + psf)
    for _ in range(80):  # F is monotonic in x = -d: bisection
        mid = 0.5 * (lo + hi)
        if box_gauss_fraction(-mid, box, psf) > fraction:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


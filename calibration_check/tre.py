"""Target registration error predicted from the fiducial localisation error (paper 2.5).

Fitzpatrick, West and Maurer (1998), "Predicting error in rigid-body point-based
registration", IEEE TMI 17(5): for N fiducials localised with independent,
isotropic errors of RMS ``FLE`` (3D), the expected squared error of a rigid
point-based registration at a target ``r`` is, to first order,

    <TRE^2(r)> ~ <FLE^2> / N * (1 + 1/3 * sum_k d_k^2 / f_k^2),

with ``d_k`` the target's distance from principal axis ``k`` of the fiducial
configuration and ``f_k`` the fiducials' RMS distance from that axis. The axes
are the eigenvectors of the fiducials' second moments **about their centroid**;
computing the distances from axes through the coordinate origin, or along the
coordinate axes, gives the wrong answer for a configuration away from the origin
or rotated. The FRE relates to the FLE by ``<FRE^2> ~ (1 - 2/N) <FLE^2>``.
"""

from __future__ import annotations

import numpy as np

from servct_reg.errors import InputError


def _points(values, name):
    try:
        p = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(name, "not numeric") from None
    if p.ndim == 1 and p.size == 3:
        p = p.reshape(1, 3)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise InputError(name, f"must be a finite (N, 3) array, got shape {p.shape}")
    return p


def principal_axes(fiducials):
    """The fiducials' centroid, principal axes (columns) and RMS distance of the fiducials from each axis.

    Returns
    -------
    centroid (3,), axes (3, 3), f (3,)
    """
    x = _points(fiducials, "fiducials")
    c = x.mean(axis=0)
    xc = x - c
    lam, axes = np.linalg.eigh(xc.T @ xc)
    # Squared distance from axis k summed over the fiducials: the total minus the part along k.
    f2 = (lam.sum() - lam) / len(x)
    return c, axes, np.sqrt(np.maximum(f2, 0.0))


def predicted_tre(fiducials, targets, fle_rms_mm) -> np.ndarray:
    """RMS target registration error at each target (Fitzpatrick, West and Maurer 1998).

    Parameters
    ----------
    fiducials : (N, 3) array_like
        Fiducial positions (any frame: the prediction depends on their geometry only), N >= 3.
    targets : (M, 3) array_like
        Target positions, in the fiducials' frame.
    fle_rms_mm : float
        RMS 3D fiducial localisation error, sqrt(<FLE^2>).

    Returns
    -------
    (M,) ndarray
        sqrt(<TRE^2>) at each target, mm.

    Raises
    ------
    InputError
        Fewer than three fiducials, collinear fiducials, or a negative FLE.
    """
    x = _points(fiducials, "fiducials")
    r = _points(targets, "targets")
    if len(x) < 3:
        raise InputError("fiducials", f"need at least 3 fiducials, got {len(x)}")
    if not (np.isfinite(fle_rms_mm) and fle_rms_mm >= 0):
        raise InputError("fle_rms_mm", f"must be finite and >= 0, got {fle_rms_mm}")
    c, axes, f = principal_axes(x)
    if f.min() <= 1e-6 * max(f.max(), 1e-300):
        raise InputError("fiducials", "the fiducials are collinear: a rigid registration is not determined")
    rc = r - c
    along = rc @ axes
    d2 = np.sum(rc * rc, axis=1, keepdims=True) - along * along
    tre2 = fle_rms_mm**2 / len(x) * (1.0 + np.sum(d2 / f**2, axis=1) / 3.0)
    return np.sqrt(tre2)


def fle_from_fre(fre_rms_mm, n_fiducials) -> float:
    """The RMS FLE a registration's RMS FRE implies: sqrt(<FRE^2> / (1 - 2/N)).

    Parameters
    ----------
    fre_rms_mm : float
        The fit's FRE (RMS over the fiducials).
    n_fiducials : int
        N >= 3.
    """
    n = int(n_fiducials)
    if n < 3:
        raise InputError("n_fiducials", f"need at least 3 fiducials, got {n_fiducials}")
    if not (np.isfinite(fre_rms_mm) and fre_rms_mm >= 0):
        raise InputError("fre_rms_mm", f"must be finite and >= 0, got {fre_rms_mm}")
    return float(fre_rms_mm / np.sqrt(1.0 - 2.0 / n))


def expected_fre(fle_rms_mm, n_fiducials) -> float:
    """The RMS FRE expected for an RMS FLE: sqrt((1 - 2/N) <FLE^2>)."""
    n = int(n_fiducials)
    if n < 3:
        raise InputError("n_fiducials", f"need at least 3 fiducials, got {n_fiducials}")
    return float(fle_rms_mm * np.sqrt(1.0 - 2.0 / n))

"""The Fitzpatrick-West-Maurer TRE prediction against a Monte-Carlo simulation (paper 2.5).

Fiducials perturbed by isotropic Gaussian FLE, registered by rigid least squares,
the error measured at targets; the configuration sits far from the origin and is
rotated, where computing the axes about the origin or along the coordinate axes
goes wrong (a naive version of that is shown to fail the same comparison).
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration_check.tre import expected_fre, fle_from_fre, predicted_tre, principal_axes
from servct_reg.errors import InputError

#: Six beads around a 9x6 board of 10 mm squares at different heights (board mm).
BEADS = np.array([[-15.0, -12.0, -6.0], [95.0, -10.0, -12.0], [100.0, 62.0, -4.0],
                  [-12.0, 60.0, -16.0], [40.0, -18.0, -9.0], [45.0, 70.0, -20.0]])
CORNERS = np.array([[i * 10.0, j * 10.0, 0.0] for j in range(6) for i in range(9)])
FAR = np.array([[0.0, 0.0, 0.0], [400.0, -300.0, 200.0]])  # a target far outside the configuration


def _batch_fit(x, y):
    """Rigid least squares of each x[b] onto y[b] (B, n, 3): rotations (B, 3, 3) and translations (B, 3)."""
    xm, ym = x.mean(1, keepdims=True), y.mean(1, keepdims=True)
    h = np.einsum("bni,bnj->bij", x - xm, y - ym)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.einsum("bji,bkj->bik", vt, u)))
    e = np.ones((len(x), 3))
    e[:, 2] = d
    r = np.einsum("bji,bj,bkj->bik", vt, e, u)
    t = ym[:, 0] - np.einsum("bij,bj->bi", r, xm[:, 0])
    return r, t


def _simulate(fiducials, targets, sigma, trials, seed):
    """RMS TRE at each target and RMS FRE over trials; FLE per axis ``sigma`` (3D RMS sigma * sqrt 3)."""
    rng = np.random.default_rng(seed)
    measured = fiducials[None] + sigma * rng.standard_normal((trials,) + fiducials.shape)
    r, t = _batch_fit(np.broadcast_to(fiducials, measured.shape), measured)
    mapped = np.einsum("bij,mj->bmi", r, targets) + t[:, None]
    tre = np.sqrt(np.mean(np.sum((mapped - targets[None]) ** 2, axis=-1), axis=0))
    fitted = np.einsum("bij,nj->bni", r, fiducials) + t[:, None]
    fre = np.sqrt(np.mean(np.sum((fitted - measured) ** 2, axis=-1)))
    return tre, fre


def _naive_tre(fiducials, targets, fle, centred, rotated):
    """The errors to avoid: axes through the origin (not the centroid), or the coordinate axes."""
    c = fiducials.mean(0) if centred else np.zeros(3)
    x, r = fiducials - c, targets - c
    axes = np.linalg.eigh(x.T @ x)[1] if rotated else np.eye(3)
    along_x, along_r = x @ axes, r @ axes
    f2 = np.mean(np.sum(x**2, axis=1, keepdims=True) - along_x**2, axis=0)
    d2 = np.sum(r**2, axis=1, keepdims=True) - along_r**2
    return np.sqrt(fle**2 / len(fiducials) * (1 + np.sum(d2 / f2, axis=1) / 3))


def _line_tre(fiducials, targets, fle):
    """Another error to avoid: "axes" that are lines from the centroid to the points at the
    rows of the eigenvector matrix (right only for a configuration centred on the origin
    and aligned with the coordinate axes)."""
    c = fiducials.mean(0)
    rows = np.linalg.eigh(np.cov(fiducials.T))[1]
    dirs = rows - c
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)

    def dist2(p):
        v = p[:, None, :] - c
        return np.sum(v**2, axis=2) - np.einsum("nki,ki->nk", v, dirs) ** 2

    f2 = dist2(fiducials).mean(0)
    return np.sqrt(fle**2 / len(fiducials) * (1 + np.sum(dist2(targets) / f2, axis=1) / 3))


@pytest.fixture(scope="module")
def placed():
    """The board's beads and corners rotated and moved far from the origin (a CT frame)."""
    rot = Rotation.from_euler("zyx", [35.0, -50.0, 70.0], degrees=True).as_matrix()
    shift = np.array([-180.0, 240.0, 610.0])
    place = lambda p: p @ rot.T + shift  # noqa: E731
    return place(BEADS), np.vstack([place(CORNERS), place(FAR)])


def test_prediction_matches_simulation_off_origin_and_rotated(placed):
    fiducials, targets = placed
    sigma = 0.15
    fle = sigma * np.sqrt(3.0)
    simulated, fre = _simulate(fiducials, targets, sigma, trials=40000, seed=11)
    predicted = predicted_tre(fiducials, targets, fle)
    rel = np.abs(predicted / simulated - 1.0)
    assert rel.max() < 0.02, rel.max()
    # The prediction varies over the targets (it is not a constant that matches by luck).
    assert predicted.max() > 3 * predicted.min()
    # Axes through the origin (the configuration's own or the coordinate axes) miss it by far more.
    for centred, rotated in ((False, True), (False, False)):
        naive = _naive_tre(fiducials, targets, fle, centred, rotated)
        assert np.abs(naive / simulated - 1.0).max() > 0.2, (centred, rotated)
    np.testing.assert_allclose(_naive_tre(fiducials, targets, fle, True, True), predicted, rtol=1e-9)
    assert np.abs(_line_tre(fiducials, targets, fle) / simulated - 1.0).max() > 0.2
    # <FRE^2> = (1 - 2/N) <FLE^2>, both ways.
    assert fre == pytest.approx(expected_fre(fle, len(fiducials)), rel=0.01)
    assert fle_from_fre(fre, len(fiducials)) == pytest.approx(fle, rel=0.01)


def test_prediction_is_frame_invariant_and_scales_with_fle(placed):
    fiducials, targets = placed
    a = predicted_tre(BEADS, np.vstack([CORNERS, FAR]), 0.3)  # the same layout in board mm
    b = predicted_tre(fiducials, targets, 0.3)
    np.testing.assert_allclose(a, b, rtol=1e-9)
    np.testing.assert_allclose(predicted_tre(fiducials, targets, 0.6), 2 * b, rtol=1e-12)
    # At the centroid only the 1/N term is left.
    c, axes, f = principal_axes(fiducials)
    assert predicted_tre(fiducials, c, 0.3)[0] == pytest.approx(0.3 / np.sqrt(len(fiducials)), rel=1e-12)
    assert np.all(f > 0) and np.allclose(axes.T @ axes, np.eye(3))


def test_bad_input_refused():
    with pytest.raises(InputError, match="at least 3"):
        predicted_tre(BEADS[:2], CORNERS, 0.2)
    with pytest.raises(InputError, match="collinear"):
        predicted_tre(np.array([[0.0, 0, 0], [1, 1, 1], [3, 3, 3]]), CORNERS, 0.2)
    with pytest.raises(InputError, match="fle_rms_mm"):
        predicted_tre(BEADS, CORNERS, -1.0)
    with pytest.raises(InputError, match="at least 3"):
        fle_from_fre(0.2, 2)

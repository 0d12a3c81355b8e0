"""Bead landmarks: the board-to-CT registration and its figures (paper 2.5).

The beads' colours name them in the photographs, but CT cannot see colour, so the
correspondence between the beads in board coordinates (from photogrammetry) and
the bright spheres in CT is found here: every injective assignment of CT
candidates to board beads is scored by the RMS of its rigid least-squares fit
(with six beads and six candidates, 720 assignments; extra CT candidates, or
missing ones down to three, enlarge or shrink the search), the best is kept and
the second best must be worse by ``ambiguity_margin_mm``, or the layout is
near-symmetric and refused: then no measurement could tell which bead is which.

The kept assignment gives the rigid ``ct_from_board`` (Kabsch/Umeyama least
squares, proper rotation), its fiducial registration error (FRE, RMS over the
beads) and per-bead residuals, and a similarity fit whose scale is a diagnostic
of the photogrammetric scale. :func:`board_on_plane` maps the chessboard's corners
into CT and measures their signed distances to the CT board plane
(:func:`calibration_check.ct_beads.board_plane`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from servct_reg import frames
from servct_reg.errors import InputError

#: Assignments scored per batch (memory: about 100 bytes each).
BATCH = 100_000


@dataclass(frozen=True)
class RegistrationOptions:
    """Parameters of :func:`register_beads`.

    Attributes
    ----------
    ambiguity_margin_mm : float
        The second-best assignment's RMS must exceed the best one's by this much.
    max_fre_mm : float
        The best assignment's RMS must be below this, or nothing matched.
    max_assignments : int
        Refuse a search over more assignments (too many CT candidates).
    """

    ambiguity_margin_mm: float = 1.0
    max_fre_mm: float = 2.0
    max_assignments: int = 2_000_000

    def __post_init__(self):
        if not (np.isfinite(self.ambiguity_margin_mm) and self.ambiguity_margin_mm >= 0):
            raise InputError("ambiguity_margin_mm", "must be finite and >= 0")
        if not (np.isfinite(self.max_fre_mm) and self.max_fre_mm > 0):
            raise InputError("max_fre_mm", "must be finite and > 0")
        if int(self.max_assignments) < 1:
            raise InputError("max_assignments", "must be >= 1")


@dataclass(frozen=True, eq=False)
class BeadRegistration:
    """The beads' correspondence and the board-to-CT fit.

    Attributes
    ----------
    ct_from_board : (4, 4) ndarray
        Rigid least squares over the matched beads.
    fre_mm : float
        Fiducial registration error: RMS of the rigid fit's residuals.
    residuals_mm : (K,) ndarray
        Each board bead's residual distance (NaN for a bead without a CT match).
    residual_vectors_mm : (K, 3) ndarray
        CT minus mapped board position (NaN rows unmatched).
    pairs : tuple of (str, int)
        (bead name, CT candidate index) of every match.
    unmatched_ct : tuple of int
        CT candidates left out.
    similarity_scale : float
        Scale of the similarity fit (1: the board's scale agrees with CT's).
    similarity_ct_from_board : (4, 4) ndarray
        The similarity (scale times rotation in the upper-left block).
    similarity_fre_mm : float
    margin : float
        Second-best assignment's RMS minus the best's (mm; inf when there is one assignment).
    second_fre_mm : float
    n_assignments : int
        Assignments scored.
    names : tuple of str
        The board beads' names, in the order of ``residuals_mm``.
    """

    ct_from_board: np.ndarray
    fre_mm: float
    residuals_mm: np.ndarray
    residual_vectors_mm: np.ndarray
    pairs: tuple
    unmatched_ct: tuple
    similarity_scale: float
    similarity_ct_from_board: np.ndarray
    similarity_fre_mm: float
    margin: float
    second_fre_mm: float
    n_assignments: int
    names: tuple = ()

    def map_to_ct(self, board_points) -> np.ndarray:
        """Board mm (..., 3) to CT mm through the rigid fit."""
        return frames.apply(self.ct_from_board, board_points)

    def summary(self) -> dict:
        """JSON-ready figures."""
        return {
            "fre_mm": float(self.fre_mm),
            "residuals_mm": {n: (None if np.isnan(r) else float(r)) for n, r in zip(self.names, self.residuals_mm)},
            "pairs": [[name, int(j)] for name, j in self.pairs],
            "unmatched_ct": [int(j) for j in self.unmatched_ct],
            "similarity_scale": float(self.similarity_scale),
            "similarity_fre_mm": float(self.similarity_fre_mm),
            "margin_mm": float(self.margin),
            "second_fre_mm": float(self.second_fre_mm),
            "n_assignments": int(self.n_assignments),
            "ct_from_board": self.ct_from_board.tolist(),
        }


def _points(values, source, name):
    try:
        p = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(source, f"{name} are not numeric") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(source, f"{name} must be an (N, 3) array, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InputError(source, f"{name} have non-finite values")
    return p


def _batch_rms(x, y):
    """RMS of the best rigid (proper rotation) fit of each batch x[b] onto y[b] (B, n, 3)."""
    xc = x - x.mean(axis=1, keepdims=True)
    yc = y - y.mean(axis=1, keepdims=True)
    h = np.einsum("bni,bnj->bij", xc, yc)
    s = np.linalg.svd(h, compute_uv=False)
    d = np.sign(np.linalg.det(h))  # det(V U^T) has the sign of det(H)
    trace = s[:, 0] + s[:, 1] + np.where(d < 0, -s[:, 2], s[:, 2])
    ss = np.einsum("bni,bni->b", xc, xc) + np.einsum("bni,bni->b", yc, yc) - 2.0 * trace
    return np.sqrt(np.maximum(ss, 0.0) / x.shape[1])


def fit_rigid(source_points, target_points, scale: bool = False):
    """Least-squares rigid (or similarity) transform taking matched ``source_points`` onto ``target_points``.

    Umeyama's solution (Kabsch with the reflection excluded; with ``scale``, the
    isotropic scale too).

    Parameters
    ----------
    source_points, target_points : (n, 3) array_like, n >= 3
    scale : bool

    Returns
    -------
    (4, 4) ndarray
        ``target ~ T @ source``; with ``scale`` the upper-left block is ``s * R``.
    float
        The scale (1.0 without ``scale``).
    """
    p = np.asarray(source_points, dtype=np.float64)
    q = np.asarray(target_points, dtype=np.float64)
    pc, qc = p.mean(axis=0), q.mean(axis=0)
    a, b = p - pc, q - qc
    u, s, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    e = np.diag([1.0, 1.0, d])
    r = vt.T @ e @ u.T
    k = float(np.trace(np.diag(s) @ e) / np.sum(a * a)) if scale else 1.0
    out = np.eye(4)
    out[:3, :3] = k * r
    out[:3, 3] = qc - k * r @ pc
    return out, k


def _assignments(k, m):
    """Every injective assignment as (board index, CT index) arrays of shape (P, n), in batches."""
    if k <= m:
        board = np.arange(k)
        for chunk in _batched(itertools.permutations(range(m), k), k):
            yield np.broadcast_to(board, chunk.shape), chunk
    else:
        ct = np.arange(m)
        for chunk in _batched(itertools.permutations(range(k), m), m):
            yield chunk, np.broadcast_to(ct, chunk.shape)


def _batched(iterator, width):
    while True:
        flat = np.fromiter(itertools.chain.from_iterable(itertools.islice(iterator, BATCH)), dtype=np.int64)
        if flat.size == 0:
            return
        yield flat.reshape(-1, width)


def register_beads(board_points, names, ct_points, options: RegistrationOptions = RegistrationOptions(),
                   source="bead registration") -> BeadRegistration:
    """Match the board's beads to the CT's bead candidates and fit ``ct_from_board`` (paper 2.5).

    Parameters
    ----------
    board_points : (K, 3) array_like
        Bead centres in board mm (from photogrammetry), K >= 3.
    names : sequence of K str
        The beads' names (their colours), in the order of ``board_points``.
    ct_points : (M, 3) array_like
        Bead candidates in CT mm (:func:`calibration_check.ct_beads.find_ct_beads`), M >= 3;
        with M > K the extra candidates are left out, with M < K the missing beads
        stay unmatched (at least three pairs).
    options : RegistrationOptions
    source : str
        Named in error messages.

    Returns
    -------
    BeadRegistration

    Raises
    ------
    InputError
        Fewer than three beads on either side, bad arrays, too many candidates,
        no assignment fitting within ``max_fre_mm``, or an ambiguous (near-symmetric)
        layout.
    """
    board = _points(board_points, source, "board bead centres")
    ct = _points(ct_points, source, "CT bead centres")
    names = [str(n) for n in names]
    k, m = len(board), len(ct)
    if len(names) != k:
        raise InputError(source, f"{len(names)} bead names for {k} board beads")
    if len(set(names)) != k:
        raise InputError(source, f"bead names must be distinct, got {names}")
    if k < 3 or m < 3:
        raise InputError(source, f"need at least 3 beads on each side for a rigid fit, got {k} on the board "
                                 f"and {m} in the CT")
    n = min(k, m)
    count = math.perm(max(k, m), n)
    if count > options.max_assignments:
        raise InputError(source, f"{m} CT bead candidates for {k} beads make {count} assignments "
                                 f"(limit {options.max_assignments}); give the bead diameter or a higher threshold")

    best = [(np.inf, None), (np.inf, None)]  # (rms, (board idx, ct idx)) of the two best
    for bi, ci in _assignments(k, m):
        rms = _batch_rms(board[bi], ct[ci])
        order = np.argsort(rms, kind="stable")[:2]
        for j in order:
            cand = (float(rms[j]), (bi[j].copy(), ci[j].copy()))
            if cand[0] < best[0][0]:
                best = [cand, best[0]]
            elif cand[0] < best[1][0]:
                best[1] = cand
    (rms0, (bi, ci)), (rms1, _) = best
    if rms0 > options.max_fre_mm:
        # A layout that fits once scaled is the right beads at the wrong scale (the photos'
        # metric scale comes from the square size): say so rather than "no fit".
        sim, s = fit_rigid(board[bi], ct[ci], scale=True)
        sim_rms = float(np.sqrt(np.mean(np.sum((ct[ci] - (board[bi] @ sim[:3, :3].T + sim[:3, 3])) ** 2, axis=1))))
        if sim_rms <= options.max_fre_mm:
            raise InputError(source, f"the board's beads fit the CT only scaled by {s:.4f} (RMS {sim_rms:.2f} mm "
                                     f"scaled, {rms0:.2f} mm rigid): the board's scale is wrong, e.g. its square "
                                     f"size (times {s:.4f})")
        raise InputError(source, f"no assignment of the {m} CT beads to the {k} board beads fits within "
                                 f"{options.max_fre_mm:g} mm (best RMS {rms0:.2f} mm): wrong bead positions or scale")
    margin = rms1 - rms0
    if margin < options.ambiguity_margin_mm:
        raise InputError(source, f"ambiguous bead correspondence: two assignments fit with RMS {rms0:.2f} and "
                                 f"{rms1:.2f} mm (margin {options.ambiguity_margin_mm:g} mm); the bead layout is "
                                 "near-symmetric, move a bead so that its distances to the others differ")

    ct_from_board, _ = fit_rigid(board[bi], ct[ci])
    sim, s = fit_rigid(board[bi], ct[ci], scale=True)
    vec = np.full((k, 3), np.nan)
    vec[bi] = ct[ci] - frames.apply(ct_from_board, board[bi])
    sim_res = ct[ci] - (board[bi] @ sim[:3, :3].T + sim[:3, 3])
    order = np.argsort(bi)
    return BeadRegistration(
        ct_from_board=ct_from_board,
        fre_mm=float(np.sqrt(np.nanmean(np.sum(vec * vec, axis=1)))),
        residuals_mm=np.linalg.norm(vec, axis=1),
        residual_vectors_mm=vec,
        pairs=tuple((names[int(bi[j])], int(ci[j])) for j in order),
        unmatched_ct=tuple(int(j) for j in range(m) if j not in set(ci.tolist())),
        similarity_scale=float(s),
        similarity_ct_from_board=sim,
        similarity_fre_mm=float(np.sqrt(np.mean(np.sum(sim_res * sim_res, axis=1)))),
        margin=float(margin),
        second_fre_mm=float(rms1),
        n_assignments=int(count),
        names=tuple(names),
    )


@dataclass(frozen=True, eq=False)
class PlaneCheck:
    """Chessboard points mapped to CT against the CT board plane.

    Attributes
    ----------
    points_ct : (N, 3) ndarray
    distances_mm : (N,) ndarray
        Signed: positive on the beads' side of the plane.
    rms_mm, mean_mm, max_abs_mm : float
    """

    points_ct: np.ndarray
    distances_mm: np.ndarray
    rms_mm: float
    mean_mm: float
    max_abs_mm: float

    def summary(self) -> dict:
        return {"rms_mm": self.rms_mm, "mean_mm": self.mean_mm, "max_abs_mm": self.max_abs_mm,
                "n_points": int(len(self.distances_mm))}


def board_on_plane(registration, board_points, plane) -> PlaneCheck:
    """Map chessboard points (board mm) into CT and measure them against the CT board plane.

    Parameters
    ----------
    registration : BeadRegistration or (4, 4) array_like
        ``ct_from_board``.
    board_points : (N, 3) array_like
        e.g. ``CalibrationObject.corner_points()`` (on the printed face, z = 0).
    plane : calibration_check.ct_beads.Plane

    Returns
    -------
    PlaneCheck
    """
    m = registration.ct_from_board if isinstance(registration, BeadRegistration) else np.asarray(registration)
    pts = frames.apply(m, _points(board_points, "chessboard points", "chessboard points"))
    d = plane.signed_distance(pts)
    return PlaneCheck(points_ct=pts, distances_mm=d, rms_mm=float(np.sqrt(np.mean(d * d))),
                      mean_mm=float(np.mean(d)), max_abs_mm=float(np.max(np.abs(d))))

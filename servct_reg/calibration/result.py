"""The calibrated stereo rig, its report and its file (paper 2.2)."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..jsonio import read_json
from ..rectify import rectification_maps
from ..stereo import RectifiedStereo, json_storage, write_storage

_FILE_FORMAT = "servct-reg stereo calibration 1"


@dataclass(frozen=True)
class ViewResult:
    """Quality figures of one view (NaN where the view was not used).

    ``rms_left`` / ``rms_right`` are the reprojection RMS of the per-camera
    calibrations (pixels), ``rms_stereo`` the RMS over both images under the
    final stereo model (pixels), ``row_rms`` / ``row_max`` the RMS and max of
    ``|v_left - v_right|`` of the view's corners after rectification (pixels).
    ``method`` names the detector that found each side, "left/right" (e.g.
    "sb/classic"; "-" not found).
    """

    name: str
    rms_left: float = math.nan
    rms_right: float = math.nan
    rms_stereo: float = math.nan
    row_rms: float = math.nan
    row_max: float = math.nan
    method: str = ""


@dataclass(frozen=True)
class RejectedView:
    """A view (or one image of it) left out of the calibration, and why."""

    source: str
    reason: str

    def __str__(self) -> str:
        return f"{self.source}: {self.reason}"


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """A calibrated and rectified stereo rig with its quality figures (paper 2.2).

    Attributes
    ----------
    K1, K2 : (3, 3) ndarray
        Raw camera matrices (left, right).
    D1, D2 : (1, n) ndarray
        Distortion coefficients (OpenCV order k1, k2, p1, p2, k3, ...).
    R : (3, 3) ndarray
        Rotation from the left to the right raw camera frame (``x_r = R x_l + T``).
    T : (3, 1) ndarray
        Translation of that transform, mm.
    E, F : (3, 3) ndarray
        Essential and fundamental matrices of the raw pair.
    image_size : (int, int)
        (width, height) of the raw (and rectified) images.
    R1, R2 : (3, 3) ndarray
        Rectifying rotations (raw -> rectified camera frame) of each camera.
    P1, P2 : (3, 4) ndarray, Q : (4, 4) ndarray
        The rectified rig, as ``cv2.stereoRectify`` gives it.
    rectified : RectifiedStereo
        P1, P2, Q validated, with f, baseline, cx1, cx2, cy.
    rms_left, rms_right, rms_stereo : float
        Overall reprojection RMS (pixels) of each camera's own calibration and
        of the final stereo fit.
    row_error_rms, row_error_max : float
        RMS and max of ``|v_left - v_right|`` (pixels) of all corners of the
        used pairs after rectification (0 for a perfect calibration).
    views : tuple of ViewResult
        Every view, used or not, in input order.
    rejected : tuple of RejectedView
        Images or pairs left out, with the reason.
    board, square_mm, flags, stereo_flags, alpha, zero_disparity
        How it was computed (``flags``: the per-camera flags finally used).
    distortion_note : str
        Which distortion model was used and why (the k3 decision).
    """

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    E: np.ndarray
    F: np.ndarray
    image_size: tuple
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    rectified: RectifiedStereo
    rms_left: float = math.nan
    rms_right: float = math.nan
    rms_stereo: float = math.nan
    row_error_rms: float = math.nan
    row_error_max: float = math.nan
    views: tuple = ()
    rejected: tuple = ()
    board: tuple = ()
    square_mm: float = math.nan
    flags: int = 0
    stereo_flags: int = 0
    alpha: float = 0.0
    zero_disparity: bool = True
    distortion_note: str = ""

    @property
    def baseline(self) -> float:
        """Distance between the two camera centres, mm."""
        return float(np.linalg.norm(self.T))

    @property
    def right_from_left(self) -> np.ndarray:
        """4x4 transform from the raw left to the raw right camera frame."""
        out = np.eye(4)
        out[:3, :3] = self.R
        out[:3, 3] = self.T.reshape(3)
        return out

    @property
    def used_views(self) -> tuple:
        """Names of the pairs used in the stereo fit."""
        return tuple(v.name for v in self.views if math.isfinite(v.rms_stereo))

    @functools.cached_property
    def maps(self):
        """Rectification maps (:func:`servct_reg.rectify.rectification_maps`), computed once."""
        return rectification_maps(self)

    def report(self) -> str:
        """A plain-text report: overall figures, per-view table, rejected views."""
        w, h = self.image_size
        rect = self.rectified
        used = self.used_views
        lines = [
            f"Stereo calibration: {len(used)} of {len(self.views)} pairs used in the stereo fit; "
            f"board {self.board[0]}x{self.board[1]} inner corners, square {self.square_mm:g} mm; "
            f"images {w}x{h}" if self.board else f"Stereo calibration: images {w}x{h}",
            f"  reprojection RMS: left {self.rms_left:.4f} px, right {self.rms_right:.4f} px, "
            f"stereo {self.rms_stereo:.4f} px",
            f"  left  camera: fx {self.K1[0, 0]:.3f} fy {self.K1[1, 1]:.3f} cx {self.K1[0, 2]:.3f} "
            f"cy {self.K1[1, 2]:.3f} px; D {format_vector(self.D1)}",
            f"  right camera: fx {self.K2[0, 0]:.3f} fy {self.K2[1, 1]:.3f} cx {self.K2[0, 2]:.3f} "
            f"cy {self.K2[1, 2]:.3f} px; D {format_vector(self.D2)}",
            f"  distortion model: {self.distortion_note or 'unknown'}; stereo fit: intrinsics "
            f"{'fixed' if self.stereo_flags & cv2.CALIB_FIX_INTRINSIC else 'refined jointly'}",
            f"  baseline {self.baseline:.4f} mm; T {format_vector(self.T)} mm; "
            f"rotation {math.degrees(np.linalg.norm(cv2.Rodrigues(self.R)[0])):.3f} deg",
            f"  rectified (alpha {self.alpha:g}, zero disparity {'on' if self.zero_disparity else 'off'}): "
            f"f {rect.f:.3f} px, cx1 {rect.cx1:.3f}, cx2 {rect.cx2:.3f}, cy {rect.cy:.3f} px, "
            f"baseline {rect.baseline:.4f} mm",
            f"  row error after rectification: RMS {self.row_error_rms:.4f} px, "
            f"max {self.row_error_max:.4f} px",
        ]
        if self.views:
            width = max(12, *(len(v.name) for v in self.views))
            lines.append("")
            lines.append("  per view (px): RMS of the left and right calibrations and of the stereo fit, "
                         "row error after rectification")
            lines.append(
                f"  {'view':<{width}}  {'left':>8}  {'right':>8}  {'stereo':>9}  "
                f"{'row RMS':>10}  {'row max':>10}  detector"
            )
            for v in self.views:
                lines.append(
                    f"  {v.name:<{width}}  {_fmt(v.rms_left, 8)}  {_fmt(v.rms_right, 8)}  "
                    f"{_fmt(v.rms_stereo, 9)}  {_fmt(v.row_rms, 10)}  {_fmt(v.row_max, 10)}  {v.method}"
                )
        lines.append("")
        if self.rejected:
            lines.append(f"  rejected ({len(self.rejected)}):")
            lines += [f"    {r}" for r in self.rejected]
        else:
            lines.append("  rejected: none")
        return "\n".join(lines)

    # -- file I/O ------------------------------------------------------------
    def write_json(self, path, force: bool = False) -> None:
        """Write the calibration as OpenCV FileStorage JSON (atomically).

        The file holds K1, D1, K2, D2, R, T, E, F, image_size, R1, R2, P1, P2,
        Q, the RMS figures, the settings, the per-view figures and the rejected
        views; ``cv2.FileStorage`` and ``json.load`` both read it, and
        ``json.load(f)["P1"]["data"]`` gives the 12 numbers of P1 as in SERV-CT.
        """
        fs = json_storage()
        fs.write("format", _FILE_FORMAT)
        fs.write("image_size", np.array([list(self.image_size)], dtype=np.int32))
        for name in ("K1", "D1", "K2", "D2", "R", "T", "E", "F", "R1", "R2", "P1", "P2", "Q"):
            fs.write(name, np.ascontiguousarray(getattr(self, name), dtype=np.float64))
        for name in ("rms_left", "rms_right", "rms_stereo", "row_error_rms", "row_error_max"):
            value = getattr(self, name)
            if math.isfinite(value):
                fs.write(name, float(value))
        if self.board:
            fs.write("board", np.array([list(self.board)], dtype=np.int32))
        if math.isfinite(self.square_mm):
            fs.write("square_mm", float(self.square_mm))
        fs.write("flags", int(self.flags))
        fs.write("stereo_flags", int(self.stereo_flags))
        fs.write("alpha", float(self.alpha))
        fs.write("zero_disparity", int(bool(self.zero_disparity)))
        if self.distortion_note:
            fs.write("distortion_note", self.distortion_note)
        fs.startWriteStruct("views", cv2.FileNode_SEQ)
        for v in self.views:
            fs.startWriteStruct("", cv2.FileNode_MAP)
            fs.write("name", v.name)
            for key in ("rms_left", "rms_right", "rms_stereo", "row_rms", "row_max"):
                if math.isfinite(getattr(v, key)):
                    fs.write(key, float(getattr(v, key)))
            if v.method:
                fs.write("method", v.method)
            fs.endWriteStruct()
        fs.endWriteStruct()
        fs.startWriteStruct("rejected", cv2.FileNode_SEQ)
        for r in self.rejected:
            fs.startWriteStruct("", cv2.FileNode_MAP)
            fs.write("source", r.source)
            fs.write("reason", r.reason)
            fs.endWriteStruct()
        fs.endWriteStruct()
        write_storage(fs, path, force=force)

    @classmethod
    def read_json(cls, path) -> StereoCalibration:
        """Read and validate a calibration file written by :meth:`write_json`.

        Raises
        ------
        InputError
            Unreadable file, a NaN or infinity anywhere (OpenCV's ``.Nan``,
            ``.Inf``; named with its key), missing or malformed matrices,
            R/R1/R2 not rotations, or rectification (R1, R2, P1, P2, Q)
            inconsistent with R and T.
        """
        path = Path(path)
        doc = read_json(path, finite=True)
        if not isinstance(doc, dict):
            raise InputError(path, "not a calibration file (expected a JSON object)")
        m = {}
        for name, shape in (("K1", (3, 3)), ("K2", (3, 3)), ("R", (3, 3)), ("T", (3, 1)),
                            ("R1", (3, 3)), ("R2", (3, 3)), ("P1", (3, 4)), ("P2", (3, 4)),
                            ("Q", (4, 4))):
            m[name] = _read_matrix(doc, name, path, shape)
        for name in ("D1", "D2"):
            d = _read_matrix(doc, name, path, None).reshape(1, -1)
            if d.shape[1] not in (4, 5, 8, 12, 14):
                raise InputError(path, f"{name} must hold 4, 5, 8, 12 or 14 coefficients, got {d.shape[1]}")
            m[name] = d
        size = _read_matrix(doc, "image_size", path, None).reshape(-1)
        if size.size != 2 or np.any(size != np.round(size)) or np.any(size <= 0):
            raise InputError(path, f"image_size must be two positive integers (width, height), got {size.tolist()}")
        image_size = (int(size[0]), int(size[1]))
        for name in ("K1", "K2"):
            K = m[name]
            if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0):
                raise InputError(path, f"{name} is not a camera matrix")
        for name in ("R", "R1", "R2"):
            rot = m[name]
            if not (np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) and abs(np.linalg.det(rot) - 1) < 1e-6):
                raise InputError(path, f"{name} is not a rotation matrix")
        rectified = RectifiedStereo.from_matrices(m["P1"], m["P2"], image_size, Q=m["Q"], source=str(path))
        # The rectified frames differ by a pure x shift: R2 R = R1 and R2 T = (Tx, 0, 0).
        tx = m["P2"][0, 3] / m["P2"][0, 0]
        if not np.allclose(m["R2"] @ m["R"], m["R1"], atol=1e-6):
            raise InputError(path, "R1, R2 are inconsistent with R (R2 R must equal R1)")
        if not np.allclose((m["R2"] @ m["T"]).ravel(), [tx, 0, 0], atol=1e-6 * max(1.0, abs(tx))):
            raise InputError(path, "P2 and R2 are inconsistent with T (R2 T must be (Tx, 0, 0))")
        E, F = _essential_fundamental(m["K1"], m["K2"], m["R"], m["T"])
        for name, default in (("E", E), ("F", F)):
            m[name] = _read_matrix(doc, name, path, (3, 3)) if name in doc else default

        def scalar(key, default=math.nan):
            value = doc.get(key, default)
            if not isinstance(value, (int, float)):
                raise InputError(path, f"{key} must be a number")
            return float(value)

        views = []
        for item in doc.get("views", []) or []:
            if not isinstance(item, dict) or not isinstance(item.get("name"), str):
                raise InputError(path, "views must be a list of objects with a name")
            views.append(ViewResult(
                name=item["name"],
                **{k: float(item[k]) for k in ("rms_left", "rms_right", "rms_stereo", "row_rms", "row_max")
                   if isinstance(item.get(k), (int, float))},
                method=str(item.get("method", "")),
            ))
        rejected = tuple(
            RejectedView(str(item.get("source", "")), str(item.get("reason", "")))
            for item in doc.get("rejected", []) or [] if isinstance(item, dict)
        )
        board = tuple(int(n) for n in _read_matrix(doc, "board", path, None).reshape(-1)) if "board" in doc else ()
        return cls(
            K1=m["K1"], D1=m["D1"], K2=m["K2"], D2=m["D2"], R=m["R"], T=m["T"], E=m["E"], F=m["F"],
            image_size=image_size, R1=m["R1"], R2=m["R2"], P1=m["P1"], P2=m["P2"], Q=m["Q"],
            rectified=rectified,
            rms_left=scalar("rms_left"), rms_right=scalar("rms_right"), rms_stereo=scalar("rms_stereo"),
            row_error_rms=scalar("row_error_rms"), row_error_max=scalar("row_error_max"),
            views=tuple(views), rejected=rejected, board=board, square_mm=scalar("square_mm"),
            flags=int(scalar("flags", 0)), stereo_flags=int(scalar("stereo_flags", 0)),
            alpha=scalar("alpha", 0.0), zero_disparity=bool(scalar("zero_disparity", 1)),
            distortion_note=str(doc.get("distortion_note", "")),
        )


def _fmt(value, width) -> str:
    return f"{value:>{width}.4f}" if math.isfinite(value) else f"{'-':>{width}}"


def format_vector(values) -> str:
    """A vector (or matrix, flattened) as ``[a, b, c]`` with 6 significant digits, for reports and messages."""
    return "[" + ", ".join(f"{x:.6g}" for x in np.asarray(values).ravel()) + "]"


def _read_matrix(doc, name, path, shape) -> np.ndarray:
    node = doc.get(name)
    if not isinstance(node, dict) or "data" not in node:
        raise InputError(path, f"missing matrix {name}")
    rows, cols, data = node.get("rows"), node.get("cols"), node.get("data")
    if shape is not None and (rows, cols) != shape:
        raise InputError(path, f"{name} must be {shape[0]}x{shape[1]}, got {rows}x{cols}")
    if not isinstance(data, list) or not isinstance(rows, int) or not isinstance(cols, int) \
            or len(data) != rows * cols or rows * cols == 0:
        raise InputError(path, f"{name} must hold rows x cols numbers")
    try:
        arr = np.asarray(data, dtype=np.float64).reshape(rows, cols)
    except (TypeError, ValueError):
        raise InputError(path, f"{name} is not numeric") from None
    if not np.all(np.isfinite(arr)):
        raise InputError(path, f"{name} has non-finite values")
    return arr


def _essential_fundamental(K1, K2, R, T):
    """E = [T]x R and F = K2^-T E K1^-1 scaled to F[2, 2] = 1, as stereoCalibrate gives them."""
    t = np.asarray(T, dtype=np.float64).ravel()
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    F = np.linalg.inv(K2).T @ E @ np.linalg.inv(K1)
    if abs(F[2, 2]) > 1e-300:
        F = F / F[2, 2]
    return E, F



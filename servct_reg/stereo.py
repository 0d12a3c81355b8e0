"""The rectified stereo rig: P1, P2, Q, and the depth/disparity relations.

Paper section 2.2. After rectification (``cv2.stereoRectify``)::

    P1 = [[f, 0, cx1, 0   ], [0, f, cy, 0], [0, 0, 1, 0]]
    P2 = [[f, 0, cx2, Tx*f], [0, f, cy, 0], [0, 0, 1, 0]],   Tx = -b, b > 0

The right camera centre is (b, 0, 0) in the left (rectified) camera frame and a
point at z-depth Z has disparity ``d = u_left - u_right = f*b/Z + (cx1 - cx2)``.
``Q`` maps (u, v, d, 1) to homogeneous 3D points in the left camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .jsonio import read_json
from .outputs import atomic_file


def json_storage() -> cv2.FileStorage:
    """An OpenCV FileStorage writing JSON into memory, for :func:`write_storage`."""
    return cv2.FileStorage("storage.json", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_JSON
                           | cv2.FILE_STORAGE_MEMORY)


def write_storage(fs: cv2.FileStorage, path, force: bool = True) -> Path:
    """Release a :func:`json_storage` and write its text to ``path`` atomically.

    OpenCV's own file writing ignores a failed ``write()`` (disk full, file size
    limit) and leaves a cut file; Python's raises, so the text is written here
    (the bytes are the same as OpenCV's file output).
    """
    text = fs.releaseAndGetString()
    path = Path(path)
    with atomic_file(path, force=force) as tmp:
        tmp.write_bytes(text.encode("utf-8"))
    return path


def q_from_projections(P1, P2) -> np.ndarray:
    """The reprojection matrix Q that ``cv2.stereoRectify`` returns for P1, P2.

    Parameters
    ----------
    P1, P2 : (3, 4) array_like
        Rectified projection matrices of the left and right cameras.

    Returns
    -------
    (4, 4) ndarray
        ``[[1, 0, 0, -cx1], [0, 1, 0, -cy], [0, 0, 0, f], [0, 0, -1/Tx, (cx1 - cx2)/Tx]]``
    """
    P1 = np.asarray(P1, dtype=np.float64)
    P2 = np.asarray(P2, dtype=np.float64)
    f, cx1, cy, cx2 = P1[0, 0], P1[0, 2], P1[1, 2], P2[0, 2]
    tx = P2[0, 3] / P2[0, 0]
    return np.array(
        [
            [1.0, 0.0, 0.0, -cx1],
            [0.0, 1.0, 0.0, -cy],
            [0.0, 0.0, 0.0, f],
            [0.0, 0.0, -1.0 / tx, (cx1 - cx2) / tx],
        ]
    )


def _matrix(value, shape, source, name) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(source, f"{name} is not numeric") from None
    if arr.shape != shape:
        raise InputError(source, f"{name} must be {shape[0]}x{shape[1]}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(source, f"{name} has non-finite values")
    return arr


@dataclass(frozen=True, eq=False)
class RectifiedStereo:
    """A horizontally rectified stereo pair (paper section 2.2, docs/conventions.md).

    Build it with :meth:`from_matrices` (which validates) or :meth:`read_json`.

    Attributes
    ----------
    P1, P2 : (3, 4) ndarray
        Rectified projection matrices (left, right).
    Q : (4, 4) ndarray
        Disparity-to-depth reprojection matrix, consistent with P1 and P2.
    image_size : tuple of int
        (width, height) of the rectified images, in pixels.
    """

    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    image_size: tuple

    @classmethod
    def from_matrices(cls, P1, P2, image_size, Q=None, source=None) -> RectifiedStereo:
        """Validate P1, P2 (and Q when given) and build the rig.

        Parameters
        ----------
        P1, P2 : (3, 4) array_like
            Rectified projections in OpenCV's form.
        image_size : (int, int)
            (width, height) in pixels.
        Q : (4, 4) array_like, optional
            Checked against P1 and P2 (up to a non-zero scale, as Q is
            homogeneous); computed from them when omitted.
        source : str, optional
            File or argument name used in error messages.

        Raises
        ------
        InputError
            Wrong shapes, non-finite values, a matrix not in rectified form, a
            non-positive baseline, or a Q inconsistent with P1 and P2.
        """
        source = source or "stereo calibration"
        P1 = _matrix(P1, (3, 4), source, "P1")
        P2 = _matrix(P2, (3, 4), source, "P2")
        try:
            width, height = (int(s) for s in image_size)
        except (TypeError, ValueError):
            raise InputError(source, f"image size must be (width, height), got {image_size!r}") from None
        if width <= 0 or height <= 0:
            raise InputError(source, f"image size must be positive, got {width}x{height}")

        f = P1[0, 0]
        if not f > 0:
            raise InputError(source, f"focal length must be positive, got {f}")
        tol = 1e-9 * max(1.0, f)
        rel = 1e-7 * f
        form = [
            ("P1", P1[[0, 1, 2, 0, 1, 2, 2], [1, 0, 0, 3, 3, 1, 3]], "P1 is not in rectified form"),
            ("P2", P2[[0, 1, 2, 1, 2, 2], [1, 0, 0, 3, 1, 3]], "P2 is not in rectified form"),
        ]
        for _, zeros, message in form:
            if np.any(np.abs(zeros) > tol):
                raise InputError(source, message)
        if abs(P1[2, 2] - 1) > 1e-12 or abs(P2[2, 2] - 1) > 1e-12:
            raise InputError(source, "P1 and P2 must have 1 at [2, 2]")
        if abs(P1[1, 1] - f) > rel or abs(P2[0, 0] - f) > rel or abs(P2[1, 1] - f) > rel:
            raise InputError(source, "P1 and P2 must share one focal length f (fx = fy)")
        if abs(P1[1, 2] - P2[1, 2]) > rel:
            raise InputError(source, "P1 and P2 have different cy: images are not row-aligned")
        if not P2[0, 3] < 0:
            raise InputError(source, f"baseline must be positive (P2[0, 3] = Tx*f < 0), got P2[0, 3] = {P2[0, 3]}")

        expected = q_from_projections(P1, P2)
        if Q is None:
            Q = expected
        else:
            Q = _matrix(Q, (4, 4), source, "Q")
            scale = Q[2, 3] / expected[2, 3]
            if not np.isfinite(scale) or scale == 0 or not np.allclose(
                Q / scale, expected, rtol=1e-6, atol=1e-9 * max(1.0, f)
            ):
                raise InputError(source, "Q is inconsistent with P1 and P2")
        return cls(P1, P2, Q, (width, height))

    # -- intrinsic quantities ---------------------------------------------
    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    @property
    def f(self) -> float:
        """Focal length in pixels (shared by both rectified cameras)."""
        return float(self.P1[0, 0])

    @property
    def cx1(self) -> float:
        return float(self.P1[0, 2])

    @property
    def cx2(self) -> float:
        return float(self.P2[0, 2])

    @property
    def cy(self) -> float:
        return float(self.P1[1, 2])

    @property
    def baseline(self) -> float:
        """Baseline b in millimetres (> 0)."""
        return float(-self.P2[0, 3] / self.P2[0, 0])

    @property
    def doffs(self) -> float:
        """The disparity offset cx1 - cx2 (0 with CALIB_ZERO_DISPARITY)."""
        return self.cx1 - self.cx2

    @property
    def right_centre(self) -> np.ndarray:
        """Centre of the right camera in the left camera frame: (b, 0, 0)."""
        return np.array([self.baseline, 0.0, 0.0])

    @property
    def K1(self) -> np.ndarray:
        return self.P1[:, :3].copy()

    @property
    def K2(self) -> np.ndarray:
        return self.P2[:, :3].copy()

    @property
    def right_from_left(self) -> np.ndarray:
        """4x4 transform from the left to the right rectified camera frame."""
        out = np.eye(4)
        out[0, 3] = -self.baseline
        return out

    # -- depth and disparity ------------------------------------------------
    def depth_to_disparity(self, depth):
        """Disparity ``f*b/Z + (cx1 - cx2)`` of z-depth ``Z`` (mm); NaN stays NaN."""
        depth = np.asarray(depth, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.f * self.baseline / depth + self.doffs

    def disparity_to_depth(self, disparity):
        """z-depth ``f*b/(d - (cx1 - cx2))`` (mm); non-positive denominators give NaN."""
        disparity = np.asarray(disparity, dtype=np.float64)
        denom = disparity - self.doffs
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = self.f * self.baseline / denom
        return np.where(denom > 0, depth, np.nan)

    def disparity_to_points(self, disparity) -> np.ndarray:
        """3D points in the left camera frame through Q (paper eq. 1).

        Parameters
        ----------
        disparity : (H, W) array_like
            Left-to-right disparity in pixels; NaN or ``d <= cx1 - cx2`` give NaN.

        Returns
        -------
        (H, W, 3) ndarray of float64, millimetres.
        """
        disparity = np.asarray(disparity, dtype=np.float64)
        h, w = disparity.shape
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        uvd1 = np.stack([u, v, disparity, np.ones_like(u)], axis=-1)
        xyzw = uvd1 @ self.Q.T
        with np.errstate(divide="ignore", invalid="ignore"):
            pts = xyzw[..., :3] / xyzw[..., 3:4]
        bad = ~(disparity - self.doffs > 0)
        pts[bad] = np.nan
        return pts

    def check_image_size(self, shape, source) -> None:
        """Raise :class:`InputError` if an image's (H, W) is not the rig's size."""
        h, w = shape[:2]
        if (w, h) != tuple(self.image_size):
            raise InputError(
                source,
                f"image is {w}x{h} but the calibration is for {self.width}x{self.height}",
            )

    # -- SERV-CT calibration JSON -------------------------------------------
    def write_json(self, path, force: bool = True) -> None:
        """Write P1, P2, Q as OpenCV FileStorage JSON (the SERV-CT layout)."""
        fs = json_storage()
        for name in ("P1", "P2", "Q"):
            fs.write(name, np.ascontiguousarray(getattr(self, name)))
        write_storage(fs, path, force=force)

    @classmethod
    def read_json(cls, path, image_size) -> RectifiedStereo:
        """Read a SERV-CT ``Rectified_calibration/NNN.json``.

        The file holds only P1, P2 and Q; the image size comes from the images.

        Raises
        ------
        InputError
            Unreadable file, a NaN or infinity (OpenCV's ``.Nan``, ``.Inf``;
            named with its key), missing or malformed matrices, or an
            inconsistent rig.
        """
        path = Path(path)
        doc = read_json(path, finite=True)
        mats = {}
        for name, shape in (("P1", (3, 4)), ("P2", (3, 4)), ("Q", (4, 4))):
            node = doc.get(name) if isinstance(doc, dict) else None
            if not isinstance(node, dict) or "data" not in node:
                raise InputError(path, f"missing matrix {name}")
            rows, cols = node.get("rows"), node.get("cols")
            if (rows, cols) != shape:
                raise InputError(path, f"{name} must be {shape[0]}x{shape[1]}, got {rows}x{cols}")
            data = node["data"]
            if not isinstance(data, list) or len(data) != shape[0] * shape[1]:
                raise InputError(path, f"{name} must hold {shape[0] * shape[1]} numbers")
            try:
                mats[name] = np.asarray(data, dtype=np.float64).reshape(shape)
            except (TypeError, ValueError):
                raise InputError(path, f"{name} is not numeric") from None
        return cls.from_matrices(mats["P1"], mats["P2"], image_size, Q=mats["Q"], source=str(path))

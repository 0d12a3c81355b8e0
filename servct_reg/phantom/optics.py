"""The phantom's raw stereo endoscope: lens distortion, relative pose, rectification.

Paper section 2.2: the first-generation da Vinci endoscope delivers two 720x576
images through lenses with some distortion; a chessboard calibration gives the
OpenCV intrinsics and distortion (k1, k2, p1, p2, k3) of each camera and the
right-from-left pose, and ``cv2.stereoRectify`` turns that into the rectified
rig (P1, P2, Q) of the SERV-CT files.

Here the raw rig is the *truth*: images are rendered by casting one ray through
every raw pixel centre *through* the lens distortion (:meth:`RawStereoRig.raw_directions`),
so a calibration run on those images must recover these numbers.

Frames: ``x_right = R @ x_left + T`` (mm), as ``cv2.stereoCalibrate`` returns
them. The rectified left camera is the raw left camera turned by R1
(``x_rect = R1 @ x_raw``), so ``rect_cam_from_ct = rigid(R1, 0) @ raw_cam_from_ct``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from .. import frames
from ..errors import InputError
from ..stereo import RectifiedStereo

_SIDES = ("left", "right")
# Independent of servct_reg.rectify on purpose: the phantom's truth must not share code with what it checks.
# Tight criteria for the iterative inverse of the distortion model: OpenCV's
# default runs 5 fixed iterations, which leaves visible errors in the corners.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
# Largest round-trip error (pixels) accepted for the per-pixel rays.
_ROUND_TRIP_TOL_PX = 1e-4


def side_index(side: str) -> int:
    """0 for the left camera, 1 for the right; anything else is refused."""
    if side not in _SIDES:
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    return _SIDES.index(side)


@dataclass(frozen=True, eq=False)
class Rectification:
    """The rectified rig of a :class:`RawStereoRig` and the maps that produce it.

    Attributes
    ----------
    R1, R2 : (3, 3) ndarray
        Rotations from each raw camera frame to its rectified frame
        (``x_rect = R1 @ x_raw_left``).
    P1, P2 : (3, 4) ndarray
        Rectified projections, as ``cv2.stereoRectify`` returns them.
    Q : (4, 4) ndarray
        Disparity-to-depth matrix.
    stereo : RectifiedStereo
        The validated rectified rig (what SERV-CT's calibration JSON holds).
    maps : tuple of (map_x, map_y) pairs
        ``cv2.initUndistortRectifyMap`` float maps (left, right): rectified pixel
        -> raw pixel, for ``cv2.remap``.
    roi1, roi2 : tuple of int
        Valid pixel rectangles (x, y, w, h) that ``cv2.stereoRectify`` reports.
    """

    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    stereo: RectifiedStereo
    maps: tuple
    roi1: tuple
    roi2: tuple

    @property
    def rect_from_raw_left(self) -> np.ndarray:
        """4x4 rotation-only transform from the raw to the rectified left camera."""
        return frames.rigid(self.R1, np.zeros(3))

    @property
    def rect_from_raw_right(self) -> np.ndarray:
        """4x4 rotation-only transform from the raw to the rectified right camera."""
        return frames.rigid(self.R2, np.zeros(3))

    def rectify_image(self, side: str, image, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """Resample one raw image (any channels) into its rectified image."""
        map_x, map_y = self.maps[side_index(side)]
        image = np.asarray(image)
        self.stereo.check_image_size(image.shape, f"{side} raw image")
        return cv2.remap(image, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def rectify_pair(self, left, right, interpolation: int = cv2.INTER_LINEAR):
        """Rectify a raw (left, right) image pair; returns (left_rect, right_rect)."""
        return (self.rectify_image("left", left, interpolation), self.rectify_image("right", right, interpolation))


@dataclass(frozen=True, eq=False)
class RawStereoRig:
    """A raw (distorted, unrectified) stereo camera pair in OpenCV's model.

    Parameters
    ----------
    K1, K2 : (3, 3) array_like
        Intrinsic matrices of the left and right raw cameras.
    D1, D2 : array_like
        Distortion coefficients (k1, k2, p1, p2[, k3, ...]) as OpenCV takes them.
    R : (3, 3) array_like
        Rotation of the right-from-left pose: ``x_right = R @ x_left + T``.
    T : (3,) array_like
        Translation of that pose in mm (the right camera centre is ``-R.T @ T``).
    image_size : (int, int)
        (width, height) in pixels.

    Raises
    ------
    InputError
        Wrong shapes, non-finite values, non-positive focal lengths, R not a
        rotation, or a non-positive image size.
    """

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    image_size: tuple = (720, 576)
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        source = "stereo rig"
        values = {}
        for name, shape in (("K1", (3, 3)), ("K2", (3, 3)), ("R", (3, 3)), ("T", (3,))):
            arr = np.array(getattr(self, name), dtype=np.float64)
            if name == "T":
                arr = arr.reshape(-1)
            if arr.shape != shape or not np.all(np.isfinite(arr)):
                raise InputError(source, f"{name} must be a finite array of shape {shape}, got {arr.shape}")
            values[name] = arr
        for name in ("D1", "D2"):
            arr = np.array(getattr(self, name), dtype=np.float64).reshape(-1)
            if arr.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(arr)):
                raise InputError(source, f"{name} must hold 4, 5, 8, 12 or 14 finite coefficients")
            values[name] = arr
        for name in ("K1", "K2"):
            K = values[name]
            if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
                raise InputError(source, f"{name} is not an intrinsic matrix with positive focal lengths")
        frames.validate_rigid(frames.rigid(values["R"], values["T"]), source)
        try:
            width, height = (int(s) for s in self.image_size)
        except (TypeError, ValueError):
            raise InputError(source, f"image size must be (width, height), got {self.image_size!r}") from None
        if width <= 1 or height <= 1:
            raise InputError(source, f"image size must be positive, got {width}x{height}")
        for name, arr in values.items():
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "image_size", (width, height))

    # -- basic quantities ----------------------------------------------------
    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    def camera(self, side: str):
        """(K, D) of the ``'left'`` or ``'right'`` raw camera."""
        return (self.K1, self.D1) if side_index(side) == 0 else (self.K2, self.D2)

    @property
    def right_from_left(self) -> np.ndarray:
        """4x4 transform from the raw left to the raw right camera frame."""
        return frames.rigid(self.R, self.T)

    @property
    def baseline(self) -> float:
        """Distance between the two camera centres, mm."""
        return float(np.linalg.norm(self.T))

    def cam_from_ct(self, side: str, left_raw_from_ct) -> np.ndarray:
        """The raw ``side`` camera's pose given the raw left camera's pose."""
        left_raw_from_ct = frames.validate_rigid(left_raw_from_ct, "left_raw_from_ct")
        return left_raw_from_ct if side_index(side) == 0 else self.right_from_left @ left_raw_from_ct

    def project(self, side: str, points_cam) -> np.ndarray:
        """Pixel positions (N, 2) of camera-frame points (N, 3) through the lens model."""
        K, D = self.camera(side)
        points_cam = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        uv, _ = cv2.projectPoints(points_cam, np.zeros(3), np.zeros(3), K, D)
        return uv.reshape(-1, 2)

    # -- rays ------------------------------------------------------------------
    def directions_at(self, side: str, uv) -> np.ndarray:
        """Camera-frame ray directions (z = 1) of raw pixel positions, through the lens.

        Parameters
        ----------
        side : {'left', 'right'}
        uv : (..., 2) array_like
            Raw pixel coordinates (integer = pixel centre, as in OpenCV).

        Returns
        -------
        (..., 3) ndarray of float64
            Exact inverse of ``cv2.projectPoints`` (iterated to convergence).
        """
        K, D = self.camera(side)
        uv = np.asarray(uv, dtype=np.float64)
        flat = np.ascontiguousarray(uv.reshape(-1, 1, 2))
        xy = cv2.undistortPoints(flat, K, D, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)
        out = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        return out.reshape(uv.shape[:-1] + (3,))

    def raw_directions(self, side: str) -> np.ndarray:
        """The ray of every raw pixel centre, through lens distortion.

        Returns
        -------
        (H, W, 3) ndarray of float64, read-only
            Direction (z = 1) in that raw camera's frame of pixel (u, v) at
            ``[v, u]``; ``cv2.projectPoints`` of it returns (u, v) to better than
            1e-4 px (checked on creation).

        Raises
        ------
        InputError
            When the distortion model cannot be inverted over the image (a
            distortion so strong that projection is not one-to-one).
        """
        key = ("grid", side_index(side))
        if key not in self._cache:
            v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
            uv = np.stack([u, v], axis=-1)
            dirs = self.directions_at(side, uv)
            back = self.project(side, dirs.reshape(-1, 3)).reshape(uv.shape)
            err = np.abs(back - uv).max()
            if not err < _ROUND_TRIP_TOL_PX:
                raise InputError("stereo rig", f"{side} lens distortion cannot be inverted over the image "
                                 f"(round-trip error {err:.3g} px)")
            dirs.setflags(write=False)
            self._cache[key] = dirs
        return self._cache[key]

    def subpixel_directions(self, side: str, uv) -> np.ndarray:
        """Ray directions of sub-pixel positions, interpolated from :meth:`raw_directions`.

        The direction field is smooth, so bilinear interpolation between pixel
        centres is accurate to well under 1e-3 px for mild distortion (see the
        tests) and far faster than iterating the inverse for millions of
        supersamples. Positions up to half a pixel outside the grid extrapolate
        linearly.
        """
        grid = self.raw_directions(side)
        uv = np.asarray(uv, dtype=np.float64)
        u, v = uv[..., 0], uv[..., 1]
        u0 = np.clip(np.floor(u), 0, self.width - 2).astype(np.intp)
        v0 = np.clip(np.floor(v), 0, self.height - 2).astype(np.intp)
        fu = (u - u0)[..., None]
        fv = (v - v0)[..., None]
        g00, g01 = grid[v0, u0], grid[v0, u0 + 1]
        g10, g11 = grid[v0 + 1, u0], grid[v0 + 1, u0 + 1]
        return (g00 * (1 - fu) + g01 * fu) * (1 - fv) + (g10 * (1 - fu) + g11 * fu) * fv

    # -- rectification -------------------------------------------------------
    def rectify(self, alpha: float = 0.0, flags: int = cv2.CALIB_ZERO_DISPARITY) -> Rectification:
        """Rectify the rig with ``cv2.stereoRectify`` (paper section 2.2).

        Parameters
        ----------
        alpha : float
            Free scaling: 0 keeps only valid pixels, 1 keeps all raw pixels.
        flags : int
            ``cv2.CALIB_ZERO_DISPARITY`` (default, cx1 == cx2) or 0.

        Returns
        -------
        Rectification
            R1, R2, P1, P2, Q, the validated :class:`RectifiedStereo`, and float
            remap maps for both cameras.
        """
        size = self.image_size
        R1, R2, P1, P2, Q, roi1, roi2 = cv2.stereoRectify(
            self.K1.copy(), self.D1.copy(), self.K2.copy(), self.D2.copy(), size, self.R.copy(),
            self.T.reshape(3, 1).copy(), flags=flags, alpha=alpha,
        )
        stereo = RectifiedStereo.from_matrices(P1, P2, size, Q=Q, source="rectified phantom rig")
        maps = tuple(
            cv2.initUndistortRectifyMap(K, D, Ri, Pi, size, cv2.CV_32FC1)
            for K, D, Ri, Pi in ((self.K1, self.D1, R1, P1), (self.K2, self.D2, R2, P2))
        )
        return Rectification(R1, R2, P1, P2, Q, stereo, maps, tuple(roi1), tuple(roi2))


# Nominal optics of the two experiments. The phantom gives Expt. 1 the 30-degree
# endoscope and Expt. 2 the straight one (paper section 2.1: both were used), so
# their lenses differ a little.
# 720x576 PAL frames; focal lengths of about 1000 px give a ~40 degree horizontal
# field of view; the eyes are 5.5 mm apart and toe in slightly.
_NOMINAL = {
    1: dict(f=1040.0, k1=-0.20, k2=0.12, vergence_deg=1.2, baseline=5.50),
    2: dict(f=1000.0, k1=-0.23, k2=0.15, vergence_deg=1.0, baseline=5.45),
}


def da_vinci_rig(experiment: int, rng) -> RawStereoRig:
    """A realistic first-generation da Vinci stereo endoscope (raw, 720x576).

    Parameters
    ----------
    experiment : {1, 2}
        Which experiment's endoscope (paper section 2.1: straight or 30 degree).
    rng : numpy.random.Generator or int
        Source of the small per-instrument variation; an int is a seed (the
        same seed gives the same rig).

    Returns
    -------
    RawStereoRig
        f about 1000-1040 px (the eyes differ by about 1 %), principal points a
        few pixels off centre, mild barrel distortion (corner displacement
        about 15-20 px) with a little tangential term, baseline about 5.5 mm,
        about 1 degree of toe-in and small residual rotations between the eyes.
    """
    if experiment not in _NOMINAL:
        raise InputError("experiment", f"must be 1 or 2, got {experiment!r}")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    nominal = _NOMINAL[experiment]
    width, height = 720, 576

    def camera(f):
        fx = f * (1 + rng.normal(0, 0.004))
        fy = fx * (1 + rng.normal(0, 0.002))
        cx = (width - 1) / 2 + rng.uniform(-8, 8)
        cy = (height - 1) / 2 + rng.uniform(-6, 6)
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        D = np.array([
            nominal["k1"] + rng.normal(0, 0.015),
            nominal["k2"] + rng.normal(0, 0.02),
            rng.normal(0, 4e-4),
            rng.normal(0, 4e-4),
            0.0,
        ])
        return K, D

    f_left = nominal["f"]
    f_right = f_left * (1 + rng.choice([-1, 1]) * rng.uniform(0.005, 0.012))
    K1, D1 = camera(f_left)
    K2, D2 = camera(f_right)
    # Toe-in: the right eye's optical axis turns towards the left eye's
    # (positive rotation about y); small pitch and roll errors besides.
    rotvec_deg = [rng.normal(0, 0.25), nominal["vergence_deg"] + rng.normal(0, 0.2), rng.normal(0, 0.3)]
    R = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    centre_right = np.array([nominal["baseline"] + rng.normal(0, 0.05), rng.normal(0, 0.05), rng.normal(0, 0.08)])
    T = -R @ centre_right
    return RawStereoRig(K1, D1, K2, D2, R, T, (width, height))

"""Beads and chessboard corners in the photographs, triangulated into board millimetres (paper 2.5).

The COLMAP model (:mod:`calibration_check.photogrammetry`) has its own frame and scale.
Each bead is found in each photo by its colour and its image's centre fitted; each
chessboard corner is detected (``servct_reg.calibration.corners``) and labelled with its
board index; every point is triangulated from all the registered photos that see it,
through COLMAP's cameras. The known square size then sets the metric scale: the
similarity ``board_from_model`` that takes the triangulated corners onto the board's
corner points (Umeyama) gives the beads in board coordinates (mm).

Pixel conventions: the detectors give OpenCV pixels (integer = pixel centre,
docs/conventions.md); COLMAP puts the top-left pixel's centre at (0.5, 0.5), so 0.5 is
added before a point meets a COLMAP camera (:data:`COLMAP_PIXEL_OFFSET`).

A sphere's image is an ellipse whose centre is not the projection of the sphere's
centre off the optical axis (it lies further out, along the radial direction).
:func:`sphere_image_offset` gives the difference from the current estimate, and
:func:`measure_object` removes it from every view before the final triangulation.
"""

from __future__ import annotations

import colorsys
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from servct_reg import frames
from servct_reg import optioncheck as check
from servct_reg.calibration.corners import detect_chessboard, grid_symmetries
from servct_reg.errors import InputError, listed

from .landmarks import fit_rigid
from .object import CalibrationObject
from .photogrammetry import SfMOptions, SfMResult, list_photos, reconstruct, registered_views

#: A bead blob filling less of its convex hull than this has a notch (the highlight at its
#: rim), and its hull is taken for it.
NOTCHED = 0.98
#: Added to OpenCV pixel coordinates to give COLMAP's (top-left pixel centre at (0.5, 0.5)).
COLMAP_PIXEL_OFFSET = 0.5


# --------------------------------------------------------------------------- options

@dataclass(frozen=True)
class PhotoOptions:
    """How beads and corners are found in the photos and triangulated.

    Attributes
    ----------
    sfm : SfMOptions
        The COLMAP model's options.
    hue_tolerance_deg : float
        A pixel is the bead's colour when its hue is within this of the bead's.
    min_saturation : float
        ... and its saturation at least this fraction of the bead's (0-1).
    min_value : float
        ... and its value (HSV, 0-1) at least this: the bead's shaded side stays in.
    min_bead_area_px : int
        Smallest blob taken for a bead.
    min_circularity : float
        4 pi area / perimeter^2 of a bead blob (1 for a disc; a bead cut by the photo
        edge or hidden in part falls below).
    max_outline_rms : float
        Largest RMS distance of a bead blob's outline from its fitted ellipse, as a
        fraction of the ellipse's minor radius, over the half pixel that the outline's
        pixel steps give any blob: a square or a smear of the bead's colour is not a bead.
    max_residual_px : float
        A view whose reprojection residual exceeds this is dropped from a point's
        triangulation (a wrong blob, a mislabelled corner), worst first.
    min_views : int
        Views a point needs (at least 2).
    bead_centre : str
        "coverage" (default): the centroid of the blob's sub-pixel coverage, unmixed from
        the colours inside and outside its outline; "ellipse": the centre of an ellipse
        fitted to the blob's pixel outline.
    sphere_correction : bool
        Remove the sphere-image offset (ellipse centre vs projected centre) per view.
    """

    sfm: SfMOptions = field(default_factory=SfMOptions)
    hue_tolerance_deg: float = 18.0
    min_saturation: float = 0.45
    min_value: float = 0.06
    min_bead_area_px: int = 12
    min_circularity: float = 0.85
    max_outline_rms: float = 0.04
    max_residual_px: float = 2.0
    min_views: int = 2
    bead_centre: str = "coverage"
    sphere_correction: bool = True

    def __post_init__(self):
        check.instance("sfm", self.sfm, SfMOptions)
        check.number("hue_tolerance_deg", self.hue_tolerance_deg, 0, 90, strict=True)
        check.number("min_saturation", self.min_saturation, 0, 1)
        check.number("min_value", self.min_value, 0, 1)
        check.integer("min_bead_area_px", self.min_bead_area_px, 1)
        check.number("min_circularity", self.min_circularity, 0, 1)
        check.number("max_outline_rms", self.max_outline_rms, 0, strict=True)
        check.number("max_residual_px", self.max_residual_px, 0, strict=True)
        check.integer("min_views", self.min_views, 2)
        check.choice("bead_centre", self.bead_centre, ("coverage", "ellipse"))
        if not isinstance(self.sphere_correction, bool):
            raise InputError("sphere_correction", f"must be True or False, got {self.sphere_correction!r}")


# --------------------------------------------------------------------------- beads in a photo

@dataclass(frozen=True)
class BeadBlob:
    """One bead's image.

    Attributes
    ----------
    centre : (2,) ndarray
        The blob's centre, OpenCV pixels (``PhotoOptions.bead_centre``: the centroid of
        its sub-pixel coverage, or the fitted ellipse's centre).
    axes : (2,) ndarray
        Full ellipse axes (major, minor), pixels.
    angle_deg : float
        cv2.fitEllipse's angle.
    area_px : int
    circularity : float
        4 pi area / perimeter^2 of the pixel outline.
    ellipse_centre : (2,) ndarray
        Centre of the ellipse fitted to the outline of the blob's convex hull.
    solidity : float
        The blob with its holes filled over its convex hull (a notch lowers it).
    outline_rms_px : float
        RMS distance of the outline from the fitted ellipse (a round blob's is its
        pixels' quantisation, a few tenths of a pixel).
    """

    centre: np.ndarray
    axes: np.ndarray
    angle_deg: float
    area_px: int
    circularity: float
    outline_rms_px: float
    ellipse_centre: np.ndarray | None = None
    solidity: float = 1.0


def _bead_hsv(rgb):
    r, g, b = (float(c) / 255.0 for c in rgb)
    h, s, v = colorsys.rgb_to_hsv(r, g, b)
    return 360.0 * h, s, v


def _hsv(bgr):
    return cv2.cvtColor(bgr.astype(np.float32) / 255.0, cv2.COLOR_BGR2HSV)  # H 0-360, S, V 0-1


def colour_mask(hsv, rgb, options: PhotoOptions = PhotoOptions()) -> np.ndarray:
    """Pixels of a bead's colour (bool (H, W)): hue near the bead's, saturated, not black.

    Hue alone, not brightness, so the bead's shaded side belongs to it (a threshold on
    brightness would pull the centre towards the light).
    """
    hue, sat, _ = _bead_hsv(rgb)
    if sat < 0.2:
        raise InputError("beads", f"bead colour {tuple(rgb)} is too grey to find by its hue (saturation {sat:.2f})")
    dist = np.abs((hsv[..., 0] - hue + 180.0) % 360.0 - 180.0)
    return ((dist <= options.hue_tolerance_deg) & (hsv[..., 1] >= options.min_saturation * sat)
            & (hsv[..., 2] >= options.min_value))


def _blob(label_mask):
    contours, _ = cv2.findContours(label_mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None, None
    contour = max(contours, key=cv2.contourArea)
    if len(contour) < 6:
        return None, None
    # The specular highlight is too white for the colour mask: inside the blob its hole
    # is filled; where it reaches the rim it leaves a notch, and a sphere's image being
    # convex, the blob's convex hull puts it back.
    filled = np.zeros_like(label_mask)
    cv2.drawContours(filled, [contour], -1, 1, thickness=cv2.FILLED)
    hull = np.zeros_like(label_mask)
    cv2.drawContours(hull, [cv2.convexHull(contour)], -1, 1, thickness=cv2.FILLED)
    solidity = int(filled.sum()) / max(int(hull.sum()), 1)
    if solidity < NOTCHED:
        filled = hull
        contours, _ = cv2.findContours(filled, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        contour = max(contours, key=cv2.contourArea)
    area = int(label_mask.sum())
    perimeter = cv2.arcLength(contour, True)
    circularity = float(4 * math.pi * int(filled.sum()) / perimeter ** 2) if perimeter > 0 else 0.0
    (cx, cy), (a1, a2), angle = cv2.fitEllipse(contour)
    if not (a1 > 0 and a2 > 0):
        return None, None
    # Distance of each outline pixel from the ellipse, along its radius.
    t = np.radians(angle)
    p = contour.reshape(-1, 2).astype(np.float64) - (cx, cy)
    x = p[:, 0] * np.cos(t) + p[:, 1] * np.sin(t)
    y = -p[:, 0] * np.sin(t) + p[:, 1] * np.cos(t)
    rho = np.hypot(x / (0.5 * a1), y / (0.5 * a2))
    outline_rms = float(np.sqrt(np.mean(((rho - 1.0) * np.hypot(x, y) / np.maximum(rho, 1e-9)) ** 2)))
    return BeadBlob(np.array([cx, cy]), np.array(sorted((a1, a2), reverse=True)), float(angle), area,
                    min(circularity, 1.0), outline_rms, solidity=solidity), filled


def _linear(bgr):
    c = bgr.astype(np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _coverage_centre(linear, filled, centre, band=1):
    """Sub-pixel centre of a blob: the centroid of its coverage.

    Each pixel near the outline is unmixed (in linear RGB, where the lens's blur and the
    pixel's area mix colours linearly) between the bead's colour just inside it and the
    background's just outside it, along the ray from the centre; the pixels well inside
    count 1. The centroid of an ellipse's coverage is its centre, whatever the blur, the
    shading and the highlight (which the filled outline covers).
    """
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * band + 1, 2 * band + 1))
    inner = cv2.erode(filled, kernel)
    outer = cv2.dilate(filled, kernel)
    weight = inner.astype(np.float64)
    ys, xs = np.nonzero((outer > 0) & (inner == 0))
    if len(xs) == 0 or inner.sum() == 0:
        return None
    out = np.stack([xs - centre[0], ys - centre[1]], axis=1).astype(np.float64)
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-9)
    image = linear.astype(np.float32)

    def sample(step):  # bilinear, ``step`` px along the outward ray from each band pixel
        pts = (np.stack([xs, ys], 1) + step * out).astype(np.float32).reshape(-1, 1, 2)
        return cv2.remap(image, pts[..., 0], pts[..., 1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3).astype(np.float64)

    # Unmix: here = f * inside + (1 - f) * outside, least squares over the 3 channels.
    inside, outside = sample(-(band + 1.0)), sample(band + 1.0)
    span = inside - outside
    f = np.einsum("ij,ij->i", linear[ys, xs] - outside, span) / np.maximum(np.einsum("ij,ij->i", span, span), 1e-12)
    weight[ys, xs] = np.clip(f, 0.0, 1.0)
    yy, xx = np.mgrid[0:weight.shape[0], 0:weight.shape[1]]
    total = weight.sum()
    return np.array([(weight * xx).sum() / total, (weight * yy).sum() / total])


def find_bead_blobs(bgr, beads, options: PhotoOptions = PhotoOptions()) -> dict:
    """Each bead's blob in one photo (the roundest large blob of its colour).

    Parameters
    ----------
    bgr : (H, W, 3) ndarray of uint8
    beads : sequence of Bead
    options : PhotoOptions

    Returns
    -------
    dict
        {bead name: BeadBlob} for the beads found.
    """
    bgr = np.asarray(bgr)
    if bgr.dtype != np.uint8 or bgr.ndim != 3 or bgr.shape[2] != 3:
        raise InputError("image", f"expected an 8-bit BGR image, got {bgr.dtype} of shape {bgr.shape}")
    hsv = _hsv(bgr)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    found = {}
    for bead in beads:
        mask = colour_mask(hsv, bead.rgb, options).astype(np.uint8)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)  # isolated noisy pixels
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        best, best_score = None, 0.0
        for k in range(1, n):
            if stats[k, cv2.CC_STAT_AREA] < options.min_bead_area_px:
                continue
            x, y, w, h = stats[k, :4]
            pad = 6  # room for the coverage band round the outline
            x0, y0 = max(0, x - pad), max(0, y - pad)
            sub = (labels[y0:y + h + pad, x0:x + w + pad] == k).astype(np.uint8)
            blob, filled = _blob(sub)
            if (blob is None or blob.circularity < options.min_circularity or blob.solidity < 0.75
                    or blob.outline_rms_px > 0.5 + options.max_outline_rms * 0.5 * blob.axes[1]):
                continue
            if x <= 0 or y <= 0 or x + w >= bgr.shape[1] or y + h >= bgr.shape[0]:
                continue  # cut by the photo's edge: its centre is not the bead's
            score = blob.area_px * blob.circularity
            if score > best_score:
                best, best_score = (blob, filled, x0, y0), score
        if best is None:
            continue
        blob, filled, x0, y0 = best
        centre = blob.centre
        if options.bead_centre == "coverage":
            window = bgr[y0:y0 + filled.shape[0], x0:x0 + filled.shape[1]]
            centre = _coverage_centre(_linear(window), filled, blob.centre)
            if centre is None:
                centre = blob.centre
        found[bead.name] = replace(blob, centre=centre + (x0, y0), ellipse_centre=blob.centre + (x0, y0))
    return found


def detect_beads(bgr, beads, options: PhotoOptions = PhotoOptions()) -> dict:
    """Bead centres in one photo: {name: (u, v)} in OpenCV pixels (see :func:`find_bead_blobs`)."""
    return {name: blob.centre.copy() for name, blob in find_bead_blobs(bgr, beads, options).items()}


# --------------------------------------------------------------------------- corners in a photo

def _sample(gray, points):
    pts = np.asarray(points, np.float32).reshape(-1, 1, 2)
    return cv2.remap(gray, pts[..., 0], pts[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()


def board_orientation_ambiguous(board) -> bool:
    """Whether a board's printed pattern maps onto itself by a half turn.

    Square ``(i, j)`` (between inner corners ``(i, j)`` and ``(i + 1, j + 1)``) goes to
    ``(cols - 2 - i, rows - 2 - j)``: its colour is kept when cols + rows is even, and
    then no photo can tell the board's origin corner from the opposite one.
    """
    cols, rows = board
    return cols == rows or (cols + rows) % 2 == 0


def label_corners(gray, corners, board):
    """Reorder detected corners into the board's numbering (``CalibrationObject.corner_points``).

    A detector may start the grid at any of its corners. The board's own numbering is the
    one in which (1) the board's x and y axes turn the same way as the image's (the
    printed face seen from the front: z into the board, away from the camera) and (2) the
    square between corners (0, 0) and (1, 1) is dark, as on the phantom's print.

    Returns
    -------
    (N, 2) ndarray or None
        None when no numbering satisfies both (a photo of the board from behind or a
        pattern the detector misread).
    """
    cols, rows = board
    chosen = None
    for perm in grid_symmetries(board):
        grid = corners[perm].reshape(rows, cols, 2).astype(np.float64)
        ax = (grid[:, -1] - grid[:, 0]).mean(axis=0)
        ay = (grid[-1, :] - grid[0, :]).mean(axis=0)
        if ax[0] * ay[1] - ax[1] * ay[0] <= 0:
            continue
        centres = 0.25 * (grid[:-1, :-1] + grid[1:, :-1] + grid[:-1, 1:] + grid[1:, 1:])
        parity = (np.add.outer(np.arange(rows - 1), np.arange(cols - 1)) % 2 == 0)
        level = _sample(gray, centres.reshape(-1, 2)).reshape(rows - 1, cols - 1)
        if level[parity].mean() >= level[~parity].mean():
            continue  # the "even" squares must be the dark ones
        if chosen is not None:
            return None  # two numberings fit: a symmetric board (refused before this)
        chosen = grid.reshape(-1, 2)
    return chosen


def detect_corners(bgr, board, source: str = "image"):
    """The chessboard's inner corners in one photo, in the board's numbering.

    Parameters
    ----------
    bgr : (H, W, 3) or (H, W) ndarray of uint8
    board : (int, int)
        Inner corners (columns, rows); cols + rows must be odd (see
        :func:`board_orientation_ambiguous`).

    Returns
    -------
    (N, 2) ndarray of float64 or None
        OpenCV pixels, in the order of ``CalibrationObject.corner_points``; None when the
        board is not found.
    """
    board = tuple(int(v) for v in board)
    if board_orientation_ambiguous(board):
        raise InputError("board", f"a {board[0]}x{board[1]} board looks the same turned by half a turn: "
                         "use one with an odd and an even number of inner corners")
    found = detect_chessboard(bgr, board, source=source)
    if not found.found:
        return None
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) if np.asarray(bgr).ndim == 3 else np.asarray(bgr)
    return label_corners(gray.astype(np.float32), found.corners.astype(np.float64), board)


# --------------------------------------------------------------------------- triangulation

@dataclass(frozen=True)
class Triangulated:
    """One point triangulated from several views.

    Attributes
    ----------
    xyz : (3,) ndarray
        In the views' world frame (the COLMAP model's).
    residuals_px : (M,) ndarray
        Reprojection residual of every view given (the dropped ones too).
    inliers : (M,) ndarray of bool
        The views used.
    rms_px : float
        RMS residual over the inliers.
    """

    xyz: np.ndarray
    residuals_px: np.ndarray
    inliers: np.ndarray
    rms_px: float

    @property
    def n_views(self) -> int:
        return int(self.inliers.sum())


def _matrix34(cam_from_world):
    m = cam_from_world.matrix() if hasattr(cam_from_world, "matrix") else cam_from_world
    m = np.asarray(m, dtype=np.float64)
    return m[:3, :4]


def _project(camera, pose, xyz):
    p = pose[:, :3] @ xyz + pose[:, 3]
    uv = camera.img_from_cam(p.reshape(1, 3), check_cheirality=False).reshape(2)
    return uv, p[2]


def _solve(rays, poses, focals, start=None):
    # Linear (DLT in normalised image coordinates), then Gauss-Newton on the
    # normalised reprojection error weighted by each camera's focal length (~pixels).
    if start is None:
        rows = []
        for (x, y), P in zip(rays, poses):
            rows.append(x * P[2] - P[0])
            rows.append(y * P[2] - P[1])
        _, _, vt = np.linalg.svd(np.asarray(rows))
        h = vt[-1]
        if abs(h[3]) < 1e-15:
            return None
        X = h[:3] / h[3]
    else:
        X = np.asarray(start, dtype=np.float64).copy()
    for _ in range(20):
        J, r = [], []
        for (x, y), P, f in zip(rays, poses, focals):
            p = P[:, :3] @ X + P[:, 3]
            if p[2] <= 0:
                return None
            r += [f * (p[0] / p[2] - x), f * (p[1] / p[2] - y)]
            J.append(f * (P[0, :3] * p[2] - P[2, :3] * p[0]) / p[2] ** 2)
            J.append(f * (P[1, :3] * p[2] - P[2, :3] * p[1]) / p[2] ** 2)
        J, r = np.asarray(J), np.asarray(r)
        step = np.linalg.lstsq(J, -r, rcond=None)[0]
        X = X + step
        if np.linalg.norm(step) <= 1e-12 * max(1.0, np.linalg.norm(X)):
            break
    return X


def triangulate(points_px, views, max_residual_px: float = 2.0, min_views: int = 2):
    """Triangulate one point seen in several photos through COLMAP cameras.

    Parameters
    ----------
    points_px : (M, 2) array_like
        The point in each view, **OpenCV pixels** (0.5 is added here for COLMAP).
    views : sequence of (pycolmap.Camera, cam_from_world)
        ``cam_from_world`` a pycolmap.Rigid3d or a (3, 4) / (4, 4) array.
    max_residual_px : float
        Views with a larger reprojection residual are dropped, worst first, while at
        least ``min_views`` remain.
    min_views : int

    Returns
    -------
    Triangulated or None
        None with fewer than ``min_views`` views, or no point in front of them.
    """
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if len(pts) != len(views):
        raise ValueError(f"{len(pts)} points for {len(views)} views")
    if len(pts) < min_views:
        return None
    colmap_px = pts + COLMAP_PIXEL_OFFSET
    cameras = [v[0] for v in views]
    poses = [_matrix34(v[1]) for v in views]
    rays = np.array([cam.cam_from_img(p.reshape(1, 2)).reshape(2) for cam, p in zip(cameras, colmap_px)])
    focals = [float(cam.mean_focal_length()) for cam in cameras]
    inliers = np.ones(len(pts), dtype=bool)
    while True:
        idx = np.flatnonzero(inliers)
        X = _solve(rays[idx], [poses[i] for i in idx], [focals[i] for i in idx])
        if X is None:
            return None
        residuals = np.empty(len(pts))
        for i, (cam, P) in enumerate(zip(cameras, poses)):
            uv, depth = _project(cam, P, X)
            residuals[i] = np.linalg.norm(uv - colmap_px[i]) if depth > 0 else np.inf
        worst = idx[np.argmax(residuals[idx])]
        if residuals[worst] <= max_residual_px:
            break
        if len(idx) <= min_views:
            return None
        inliers[worst] = False
    return Triangulated(X, residuals, inliers, float(np.sqrt(np.mean(residuals[inliers] ** 2))))


def sphere_image_offset(camera, cam_from_world, centre, radius) -> np.ndarray:
    """Image of a sphere's outline centre minus the image of its centre (pixels, (2,)).

    The cone of rays touching a sphere of radius ``r`` at distance ``d`` has half-angle
    ``asin(r / d)``; its section by the image plane is an ellipse whose centre lies
    further from the principal point than the centre's projection (zero on the axis,
    growing with the off-axis angle and with ``(r / d)^2``).

    Parameters
    ----------
    camera : pycolmap.Camera
    cam_from_world : pycolmap.Rigid3d or (3, 4) array
    centre : (3,) array_like
        Sphere centre, world frame.
    radius : float
        In world units.
    """
    P = _matrix34(cam_from_world)
    c = P[:, :3] @ np.asarray(centre, dtype=np.float64) + P[:, 3]
    d = np.linalg.norm(c)
    if not (c[2] > 0 and radius < d):
        return np.zeros(2)
    axis = c / d
    cos2 = 1.0 - (radius / d) ** 2
    Q = np.outer(axis, axis) - cos2 * np.eye(3)
    x0 = np.linalg.solve(Q[:2, :2], -Q[:2, 2])  # the conic's centre on the plane z = 1
    outline = camera.img_from_cam(np.array([[x0[0], x0[1], 1.0]]), check_cheirality=False).reshape(2)
    projected = camera.img_from_cam(c.reshape(1, 3), check_cheirality=False).reshape(2)
    return outline - projected


# --------------------------------------------------------------------------- the whole object

@dataclass
class PhotoModel:
    """The photogrammetric model of the calibration object in board coordinates.

    Attributes
    ----------
    beads_board_mm : dict
        {bead name: (3,) centre in board mm} for the beads found.
    bead_views : dict
        {name: number of photos used}.
    bead_rms_px : dict
        {name: RMS reprojection residual (pixels)}.
    bead_photos : dict
        {name: list of the photo names used}.
    missing_beads : list of str
        Beads of the object not triangulated.
    board_from_model : (4, 4) ndarray
        Similarity from COLMAP's frame to board mm.
    scale : float
        Board mm per model unit.
    corner_rms_mm : float
        RMS distance of the triangulated corners from the board's corner points after
        the similarity.
    corners_board_mm : (N, 3) ndarray
        The triangulated corners in board mm (NaN where not triangulated).
    corner_views : (N,) ndarray of int
    corner_rms_px : float
        RMS reprojection residual over all corner observations used.
    n_board_photos : int
        Registered photos in which the chessboard was found.
    n_registered, n_photos : int
    camera_centres_board_mm : dict
        {photo name: (3,)} of the registered photos.
    sphere_offset_px : float
        Largest per-view sphere-image offset removed (0 without the correction).
    seconds : dict
        Wall time of "extraction", "matching", "mapping", "detection", "triangulation".
    cpu_seconds : dict
        The process's CPU time of the same stages.
    sfm : SfMResult
    """

    beads_board_mm: dict
    bead_views: dict
    bead_rms_px: dict
    bead_photos: dict
    missing_beads: list
    board_from_model: np.ndarray
    scale: float
    corner_rms_mm: float
    corners_board_mm: np.ndarray
    corner_views: np.ndarray
    corner_rms_px: float
    n_board_photos: int
    n_registered: int
    n_photos: int
    camera_centres_board_mm: dict
    sphere_offset_px: float
    seconds: dict
    cpu_seconds: dict = field(default_factory=dict)
    sfm: SfMResult = None

    def bead_array(self, names) -> np.ndarray:
        """(K, 3) centres of ``names`` in that order (NaN for a missing bead)."""
        return np.array([self.beads_board_mm.get(n, (np.nan,) * 3) for n in names], dtype=np.float64).reshape(-1, 3)


def _read_photo(path):
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(path, "not a readable image")
    return image


def measure_object(photo_dir, obj: CalibrationObject, work_dir, options: PhotoOptions = PhotoOptions(),
                   sfm: SfMResult | None = None) -> PhotoModel:
    """The beads of the calibration object in board coordinates, from its photos (paper 2.5).

    Parameters
    ----------
    photo_dir : path
        The photos (never modified).
    obj : CalibrationObject
        Board geometry (corner count, square size) and the beads' colours and diameters;
        the beads' design positions are not used.
    work_dir : path
        COLMAP's scratch folder (see :func:`~calibration_check.photogrammetry.reconstruct`).
    options : PhotoOptions or SfMOptions
        An SfMOptions is taken as ``PhotoOptions(sfm=options)``.
    sfm : SfMResult, optional
        A model of these photos already built (it is not rebuilt).

    Returns
    -------
    PhotoModel

    Raises
    ------
    InputError
        Naming the photo folder: too few photos registered, the chessboard found in
        fewer than two registered photos, or fewer than three beads triangulated.
    """
    if isinstance(options, SfMOptions):
        options = PhotoOptions(sfm=options)
    check.instance("options", options, PhotoOptions)
    check.instance("obj", obj, CalibrationObject)
    photo_dir = Path(photo_dir)
    board = tuple(int(v) for v in obj.board)
    if board_orientation_ambiguous(board):
        raise InputError("board", f"a {board[0]}x{board[1]} board looks the same turned by half a turn: "
                         "use one with an odd and an even number of inner corners")
    n_photos = len(list_photos(photo_dir))
    if sfm is None:
        sfm = reconstruct(photo_dir, work_dir, options.sfm)
    seconds, cpu = dict(sfm.seconds), dict(sfm.cpu_seconds)
    views = registered_views(sfm.reconstruction)

    start, cpu_start = time.perf_counter(), time.process_time()
    corners, blobs = {}, {}
    for name in views:
        image = _read_photo(photo_dir / name)
        found = detect_corners(image, board, source=str(photo_dir / name))
        if found is not None:
            corners[name] = found
        blobs[name] = find_bead_blobs(image, obj.beads, options)
    seconds["detection"] = time.perf_counter() - start
    cpu["detection"] = time.process_time() - cpu_start

    start, cpu_start = time.perf_counter(), time.process_time()
    if len(corners) < 2:
        raise InputError(photo_dir, f"chessboard {board[0]}x{board[1]} found in {len(corners)} of "
                         f"{len(views)} registered photos: the metric scale needs at least 2")
    model_corners = obj.corner_points()
    tri_corners = np.full((len(model_corners), 3), np.nan)
    corner_views = np.zeros(len(model_corners), dtype=np.int64)
    sq = []
    photos = sorted(corners)
    for k in range(len(model_corners)):
        t = triangulate([corners[p][k] for p in photos], [views[p] for p in photos],
                        options.max_residual_px, options.min_views)
        if t is not None:
            tri_corners[k], corner_views[k] = t.xyz, t.n_views
            sq.append(t.residuals_px[t.inliers] ** 2)
    ok = corner_views > 0
    if ok.sum() < 3:
        raise InputError(photo_dir, f"{int(ok.sum())} chessboard corners triangulated: "
                         "the metric scale needs at least 3")
    board_from_model, scale = fit_rigid(tri_corners[ok], model_corners[ok], scale=True)
    corners_board = np.full_like(tri_corners, np.nan)
    corners_board[ok] = frames.apply(board_from_model, tri_corners[ok])
    corner_rms_mm = float(np.sqrt(np.mean(np.sum((corners_board[ok] - model_corners[ok]) ** 2, axis=1))))
    corner_rms_px = float(np.sqrt(np.mean(np.concatenate(sq))))

    beads_board, bead_views, bead_rms, bead_photos = {}, {}, {}, {}
    largest_offset = 0.0
    for bead in obj.beads:
        seen = [p for p in views if bead.name in blobs[p]]
        pts = np.array([blobs[p][bead.name].centre for p in seen]).reshape(-1, 2)
        vs = [views[p] for p in seen]
        t = triangulate(pts, vs, options.max_residual_px, options.min_views)
        if t is None:
            continue
        if options.sphere_correction:
            radius = 0.5 * bead.diameter_mm / scale
            offsets = np.array([sphere_image_offset(cam, pose, t.xyz, radius) for cam, pose in vs])
            corrected = triangulate(pts - offsets, vs, options.max_residual_px, options.min_views)
            if corrected is not None:
                largest_offset = max(largest_offset, float(np.abs(offsets[corrected.inliers]).max()))
                t = corrected
        beads_board[bead.name] = frames.apply(board_from_model, t.xyz)
        bead_views[bead.name] = t.n_views
        bead_rms[bead.name] = t.rms_px
        bead_photos[bead.name] = [p for p, used in zip(seen, t.inliers) if used]
    seconds["triangulation"] = time.perf_counter() - start
    cpu["triangulation"] = time.process_time() - cpu_start
    missing = [b.name for b in obj.beads if b.name not in beads_board]
    if len(beads_board) < 3:
        raise InputError(photo_dir, f"{len(beads_board)} of {len(obj.beads)} beads found in the photos "
                         f"(at least 3 needed; missing: {listed(missing)})")

    centres = {}
    for name, (_, pose) in views.items():
        P = _matrix34(pose)
        centres[name] = frames.apply(board_from_model, -P[:, :3].T @ P[:, 3])
    return PhotoModel(
        beads_board_mm=beads_board, bead_views=bead_views, bead_rms_px=bead_rms, bead_photos=bead_photos,
        missing_beads=missing, board_from_model=board_from_model, scale=scale, corner_rms_mm=corner_rms_mm,
        corners_board_mm=corners_board, corner_views=corner_views, corner_rms_px=corner_rms_px,
        n_board_photos=len(corners), n_registered=sfm.n_registered, n_photos=n_photos,
        camera_centres_board_mm=centres, sphere_offset_px=largest_offset, seconds=seconds, cpu_seconds=cpu,
        sfm=sfm,
    )

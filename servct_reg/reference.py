"""Reference depth, disparity and occlusion maps for a rectified stereo pair.

Paper section 2.8. Given the CT surface, ``cam_from_ct`` of the rectified left
camera and the rig, render z-depth for both cameras, derive the left-to-right
disparity ``d = f*b/Z_left + (cx1 - cx2)``, and classify every pixel of each view:

* no reference (blue): the pixel's ray misses the surface, or meets the back of
  a triangle (it entered the tissue where the scan, and so the mesh, ends);
* outside (yellow): the corresponding pixel falls outside the other image,
  i.e. its column leaves [-0.5, W - 0.5), the extent of the image's pixels;
* occluded (red in OcclusionL, green in OcclusionR): the surface point is not
  visible from the other camera;
* valid (black): visible in both.

Visibility is decided exactly by default: a segment is cast from the other
camera's centre to the surface point, and any hit before the point (beyond a
small tolerance) hides it; a point whose triangle faces one camera and turns
its back on the other is hidden too. The paper's test, comparing the left depth
with the right depth at the corresponding pixel, is available as
``visibility="depth"`` for comparison.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import cv2
import numpy as np

from . import frames
from .errors import InputError
from .render import SurfaceScene, ViewRender
from .stereo import RectifiedStereo


class Occlusion(enum.IntEnum):
    """Per-pixel class of a reference map, in priority order (highest last)."""

    VALID = 0
    OCCLUDED = 1
    OUTSIDE = 2
    NO_REFERENCE = 3


# BGR as stored in the SERV-CT occlusion PNGs (docs/conventions.md).
_COLOURS = {
    "left": {Occlusion.VALID: (0, 0, 0), Occlusion.OCCLUDED: (0, 0, 255),
             Occlusion.OUTSIDE: (0, 255, 255), Occlusion.NO_REFERENCE: (255, 0, 0)},
    "right": {Occlusion.VALID: (0, 0, 0), Occlusion.OCCLUDED: (0, 255, 0),
              Occlusion.OUTSIDE: (0, 255, 255), Occlusion.NO_REFERENCE: (255, 0, 0)},
}


def depth_edges(depth, relative_jump: float = 0.02) -> np.ndarray:
    """Pixels next to a depth jump of more than ``relative_jump`` of the nearer
    depth, or to the edge of the surface (reference / no reference).

    The project's one depth-edge rule: the "disc" band of the consensus and of
    the phantom's scoring, and the lines of the alignment overlays. Both pixels
    of a jump are marked (4-neighbours), so an edge is two pixels wide.

    Parameters
    ----------
    depth : (H, W) array_like
        z-depth, NaN (or inf) where there is no surface.
    relative_jump : float
        Depth change between 4-neighbours, as a fraction of the nearer one.

    Returns
    -------
    (H, W) ndarray of bool
    """
    z = np.asarray(depth, dtype=np.float64)
    hit = np.isfinite(z)
    out = np.zeros(z.shape, bool)
    for axis in (0, 1):
        a, b = np.moveaxis(z, axis, 0)[1:], np.moveaxis(z, axis, 0)[:-1]
        ha, hb = np.moveaxis(hit, axis, 0)[1:], np.moveaxis(hit, axis, 0)[:-1]
        with np.errstate(invalid="ignore"):
            jump = (ha != hb) | (ha & hb & (np.abs(a - b) > relative_jump * np.fmin(a, b)))
        o = np.moveaxis(out, axis, 0)
        o[1:] |= jump
        o[:-1] |= jump
    return out


def near_depth_edges(depth, band_px: int = 3) -> np.ndarray:
    """Pixels within ``band_px`` of a depth discontinuity (Middlebury's "disc"
    region): there a sub-pixel shift of an edge swaps surfaces and the error of a
    pixel is the size of the depth jump, whatever the quality of the reference."""
    k = 2 * band_px + 1
    return cv2.dilate(depth_edges(depth).astype(np.uint8), np.ones((k, k), np.uint8)) > 0


def _side(side: str) -> str:
    if side not in _COLOURS:
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    return side


def occlusion_to_bgr(codes, side: str) -> np.ndarray:
    """Colour an (H, W) array of :class:`Occlusion` codes as a BGR uint8 image."""
    codes = np.asarray(codes)
    out = np.zeros(codes.shape + (3,), dtype=np.uint8)
    for code, colour in _COLOURS[_side(side)].items():
        out[codes == code] = colour
    return out


def occlusion_from_bgr(image, side: str, source="occlusion image") -> np.ndarray:
    """Decode a SERV-CT occlusion image (BGR) into :class:`Occlusion` codes.

    Raises
    ------
    InputError
        When a pixel has a colour that is not one of the side's codes.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise InputError(source, f"occlusion image must be 3-channel, got shape {image.shape}")
    # One integer per colour, then a lookup: a single pass over the image.
    packed = (image[..., 0].astype(np.uint32) << 16) | (image[..., 1].astype(np.uint32) << 8) | image[..., 2]
    codes = np.full(image.shape[:2], 255, dtype=np.uint8)
    for code, (b, g, r) in _COLOURS[_side(side)].items():
        codes[packed == ((b << 16) | (g << 8) | r)] = code
    if np.any(codes == 255):
        v, u = np.argwhere(codes == 255)[0]
        raise InputError(source, f"pixel ({u}, {v}) has colour {tuple(int(c) for c in image[v, u])}, "
                                 f"not an occlusion code for the {side} image")
    return codes


@dataclass(frozen=True)
class ReferenceOptions:
    """How visibility between the two views is decided.

    Attributes
    ----------
    visibility : {"exact", "depth"}
        "exact": cast from the other camera's centre to each surface point.
        "depth": the paper's test, ``|Z_left - Z_right(u - d, v)| > depth_tolerance_mm``
        with the other view's depth interpolated linearly along the row.
    ray_tolerance_mm : float
        In "exact" mode, hits closer than this to the surface point are the
        point itself (float32 ray casting is good to about 1e-5 mm).
    depth_tolerance_mm : float
        In "depth" mode, the largest depth difference still counted as visible.
    """

    visibility: str = "exact"
    ray_tolerance_mm: float = 0.01
    depth_tolerance_mm: float = 0.5

    def __post_init__(self):
        if self.visibility not in ("exact", "depth"):
            raise InputError("visibility", f"must be 'exact' or 'depth', got {self.visibility!r}")
        for name in ("ray_tolerance_mm", "depth_tolerance_mm"):
            if not 0 < getattr(self, name) < float("inf"):
                raise InputError(name, f"must be a positive number, got {getattr(self, name)!r}")


@dataclass(frozen=True, eq=False)
class StereoReference:
    """Reference maps of one rectified stereo frame (paper section 2.8).

    Attributes
    ----------
    depth_left, depth_right : (H, W) ndarray of float64
        z-depth in mm; NaN where no reference.
    disparity : (H, W) ndarray of float64
        Left-to-right disparity of the left image, pixels; NaN where no reference.
    occlusion_left, occlusion_right : (H, W) ndarray of uint8
        :class:`Occlusion` codes.
    left, right : ViewRender
        The raw renders (hit triangles, normals), for texture and diagnostics.
    """

    depth_left: np.ndarray
    depth_right: np.ndarray
    disparity: np.ndarray
    occlusion_left: np.ndarray
    occlusion_right: np.ndarray
    left: ViewRender
    right: ViewRender

    def occlusion_bgr(self, side: str) -> np.ndarray:
        """The occlusion map of ``side`` as the BGR image SERV-CT stores."""
        codes = self.occlusion_left if _side(side) == "left" else self.occlusion_right
        return occlusion_to_bgr(codes, side)


def _outside(columns, width) -> np.ndarray:
    return (columns < -0.5) | (columns >= width - 0.5)


def _interpolate_row(depth, columns) -> np.ndarray:
    """Depth of each row at fractional ``columns`` (linear where both neighbours
    have a value, else the nearest column's value); NaN outside the image."""
    h, w = depth.shape
    rows = np.broadcast_to(np.arange(h)[:, None], columns.shape)
    c = np.clip(columns, 0, w - 1)
    c0 = np.clip(np.floor(c).astype(np.int64), 0, w - 1)
    c1 = np.minimum(c0 + 1, w - 1)
    a = c - c0
    z0, z1 = depth[rows, c0], depth[rows, c1]
    linear = (1 - a) * z0 + a * z1
    nearest = np.where(a < 0.5, z0, z1)
    out = np.where(np.isfinite(linear), linear, nearest)
    return np.where(np.isfinite(columns), out, np.nan)


def _classify(view: ViewRender, other_columns, width, hidden) -> np.ndarray:
    codes = np.full(view.depth.shape, Occlusion.VALID, dtype=np.uint8)
    codes[hidden] = Occlusion.OCCLUDED
    codes[_outside(other_columns, width)] = Occlusion.OUTSIDE
    codes[~view.hit] = Occlusion.NO_REFERENCE
    return codes


def _hidden_exact(scene, view, ct_from_view, other_centre_ct, other_facing, candidates, tol):
    hidden = np.zeros(view.depth.shape, dtype=bool)
    if not np.any(candidates):
        return hidden
    # Points on the ray and on the hit triangle's plane, in float64.
    points = frames.apply(ct_from_view, view.points()[candidates])
    # A triangle seen from the front by this camera (all hits are, see
    # _front_faces_only) and from the back by the other hides the point behind
    # tissue even on an open surface.
    back = ~other_facing[view.triangle_ids[candidates]]
    hidden[candidates] = back | scene.segment_blocked(other_centre_ct, points, tol)
    return hidden


def _front_faces_only(view: ViewRender, facing, source) -> ViewRender:
    """The view with back-face hits removed: a ray that reaches the inside of the
    tissue (through the opening where the scan ends) sees no tissue surface.
    ``facing`` is :meth:`SurfaceScene.facing` of this camera's centre."""
    hit = view.hit
    front = facing[np.maximum(view.triangle_ids, 0)]
    back = hit & ~front
    if not back.any():
        return view
    if np.count_nonzero(back) > np.count_nonzero(hit & front):
        raise InputError(source, "most visible triangles face away from the camera: the mesh normals point "
                                 "into the tissue (flip the triangles' orientation)")
    depth = np.where(back, np.nan, view.depth)
    ids = np.where(back, -1, view.triangle_ids)
    return ViewRender(depth, ids, view.barycentric, view.directions, view.cam_from_ct, view.face_normals)


def render_reference(scene: SurfaceScene, cam_from_ct, stereo: RectifiedStereo,
                     options: ReferenceOptions | None = None) -> StereoReference:
    """Render the reference maps of one frame (paper section 2.8).

    Parameters
    ----------
    scene : SurfaceScene
        The CT surface in CT millimetres.
    cam_from_ct : (4, 4) array_like
        Transform from CT to the rectified left camera.
    stereo : RectifiedStereo
        The rectified rig; the right camera sits at (b, 0, 0) in the left frame.
    options : ReferenceOptions, optional
        Visibility test and tolerances.

    Returns
    -------
    StereoReference
    """
    options = options or ReferenceOptions()
    cam_from_ct = frames.validate_rigid(cam_from_ct, "cam_from_ct")
    right_from_ct = stereo.right_from_left @ cam_from_ct
    size = stereo.image_size
    ct_from_left = frames.invert(cam_from_ct)
    ct_from_right = frames.invert(right_from_ct)
    facing_l = scene.facing(ct_from_left[:3, 3])
    facing_r = scene.facing(ct_from_right[:3, 3])
    left = _front_faces_only(scene.render_view(cam_from_ct, stereo.K1, size), facing_l, scene.source)
    right = _front_faces_only(scene.render_view(right_from_ct, stereo.K2, size), facing_r, scene.source)

    disparity = stereo.depth_to_disparity(left.depth)
    disparity_right = stereo.depth_to_disparity(right.depth)
    w = stereo.width
    u = np.arange(w, dtype=np.float64)[None, :]
    right_columns = u - disparity  # where each left pixel lands in the right image
    left_columns = u + disparity_right  # where each right pixel lands in the left image

    if options.visibility == "exact":
        cand_l = left.hit & ~_outside(right_columns, w)
        cand_r = right.hit & ~_outside(left_columns, w)
        tol = options.ray_tolerance_mm
        hidden_l = _hidden_exact(scene, left, ct_from_left, ct_from_right[:3, 3], facing_r, cand_l, tol)
        hidden_r = _hidden_exact(scene, right, ct_from_right, ct_from_left[:3, 3], facing_l, cand_r, tol)
    else:
        tol = options.depth_tolerance_mm
        with np.errstate(invalid="ignore"):
            hidden_l = ~(np.abs(left.depth - _interpolate_row(right.depth, right_columns)) <= tol)
            hidden_r = ~(np.abs(right.depth - _interpolate_row(left.depth, left_columns)) <= tol)

    return StereoReference(
        depth_left=left.depth,
        depth_right=right.depth,
        disparity=disparity,
        occlusion_left=_classify(left, right_columns, w, hidden_l),
        occlusion_right=_classify(right, left_columns, w, hidden_r),
        left=left,
        right=right,
    )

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

Visibility follows the exact test: a segment is cast from the other camera's
centre to the surface point, and any hit before the point (beyond a small
tolerance) hides it; a point whose triangle faces one camera and turns its back
on the other is hidden too. By default (``visibility="hybrid"``) the segment is
cast only where the paper's depth comparison cannot settle the pixel: where the
other camera's two rays bracketing the point's projection agree with the point
and its triangle's plane, the point is seen; where both stop well in front of
it, it is hidden; everywhere else (depth edges, grazing planes, the image
border, no depth in the other view) the segment decides. ``visibility="exact"``
casts every segment (the oracle of the tests), and the paper's test, comparing
the left depth with the right depth at the corresponding pixel, is available as
``visibility="depth"`` for comparison.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import cv2
import numpy as np

from . import frames
from .errors import InputError
from .render import HitPlanes, SurfaceScene, ViewRender, pinhole_directions, pinhole_directions_like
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


VISIBILITY = ("hybrid", "exact", "depth")


@dataclass(frozen=True)
class ReferenceOptions:
    """How visibility between the two views is decided.

    Attributes
    ----------
    visibility : {"hybrid", "exact", "depth"}
        "exact": cast from the other camera's centre to each surface point.
        "hybrid" (default): the same test, with the segment cast only where the
        other view's depth does not settle the pixel (docs/rendering.md,
        "Visibility"). A point is seen where the other view's two rays that
        bracket its projection agree with it: the chord between their depths
        passes within ``ray_tolerance_mm / 2`` of the point, neither lies more
        than ``2 * ray_tolerance_mm`` behind the point's triangle plane, and each
        lies at most ``ray_tolerance_mm / 2`` in front of it or has a triangle
        whose plane the point's segment does not cross; hidden where both stop
        more than ``depth_tolerance_mm`` in front of the point and of its plane.
        "depth": the paper's test, ``|Z_left - Z_right(u - d, v)| > depth_tolerance_mm``
        with the other view's depth interpolated linearly along the row.
    ray_tolerance_mm : float
        In "exact" and "hybrid" mode, hits closer than this to the surface point
        are the point itself (float32 ray casting is good to about 1e-5 mm).
    depth_tolerance_mm : float
        In "depth" mode, the largest depth difference still counted as visible;
        in "hybrid" mode, how far in front of a point the other view must see
        to hide it without a cast.
    """

    visibility: str = "hybrid"
    ray_tolerance_mm: float = 0.01
    depth_tolerance_mm: float = 0.5

    def __post_init__(self):
        if self.visibility not in VISIBILITY:
            raise InputError("visibility", f"must be one of {', '.join(map(repr, VISIBILITY))}, "
                                           f"got {self.visibility!r}")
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


# Rows per block of the visibility pass: the temporaries of a block stay in cache and
# in memory the allocator keeps, where image-sized ones each cost hundreds of page faults.
_BLOCK_ROWS = 64


def _settled(todo, index, slope_of, depth, disparity, other_disparity, columns, first_pixel, other_planes,
             stereo, options):
    """The paper's depth comparison made strict, on a block of rows: masks of the
    points of ``todo`` certainly seen and certainly hidden by the other camera;
    elsewhere only a cast can tell.

    The rectified rig keeps a point's segment to the other camera in the epipolar
    plane that the point's image row and the other image's same row look along.
    The other view's rays through the columns ``c0 = floor(col)`` and ``c0 + 1``
    that bracket the point's projection ``col`` are compared, in disparity, with the
    point, with its own triangle's plane where they would meet it, and with their
    own triangles' planes where the point's segment meets them (a plane's disparity
    is affine along a row, so each is a value and a slope):

    * seen: the chord between the two samples passes within half the ray tolerance
      of the point; neither sample lies more than twice the tolerance behind the
      point's plane (a step between the samples, or the point at its own outline);
      and each sample either lies at most half the tolerance in front of that plane
      or has a triangle whose plane the segment does not cross more than half the
      tolerance before the point (that triangle cannot hide it: a concave surface,
      a crease). No obstacle can then cross the segment unless it is narrower than
      a pixel of the other view.
    * hidden: both samples are more than ``depth_tolerance_mm`` in front of the
      point and of its plane; the segment could only pass through a gap narrower
      than a pixel.

    ``depth`` and ``disparity`` are the block's own maps, ``index`` its hits (flat,
    within the block, whose first pixel is ``first_pixel`` of the image), ``slope_of``
    the disparity change of their planes per column of the other image;
    ``other_planes`` are the other view's hits.
    """
    h, w = disparity.shape
    slope = np.full(h * w, np.nan)
    slope[index] = slope_of
    slope = slope.reshape(h, w)
    # The other view's disparity at the bracketing columns (NaN beyond its edges),
    # gathered from a copy padded with a NaN column on either side.
    padded = np.full((h, w + 2), np.nan)
    padded[:, 1:-1] = other_disparity
    shifted = columns + 1.0
    with np.errstate(invalid="ignore"):
        at = shifted.astype(np.intp)  # floor(col) + 1 for col >= -1; garbage where NaN: clipped
    np.clip(at, 0, w, out=at)
    frac = shifted - at  # col - c0
    at += np.arange(0, h * (w + 2), w + 2)[:, None]  # row * (w + 2) + c0 + 1
    flat = padded.ravel()
    gap0 = flat.take(at)  # the other view's disparity at c0
    step = flat[1:].take(at)
    step -= gap0  # ... its change to c0 + 1
    gap0 -= disparity  # ... minus the point's (positive: in front of it)
    chord = step * frac
    chord += gap0  # ... interpolated at col
    plane0 = slope * frac
    plane0 += gap0  # ... minus the point's plane's (disparity affine along the row), at c0
    plane1 = plane0 + step
    plane1 -= slope  # ... and at c0 + 1
    # Depth tolerances as disparity at the point's depth: f b tol / z^2.
    near = depth * depth
    np.divide(0.5 * options.ray_tolerance_mm * stereo.f * stereo.baseline, near, out=near)
    with np.errstate(invalid="ignore"):
        agree = np.abs(chord) <= near
        agree &= np.fmin(plane0, plane1) >= -4.0 * near
        front0, front1 = plane0 <= near, plane1 <= near
        seen = agree & front0 & front1
        # A sample in front of the point's plane (a concave surface, a crease): the
        # point is not behind the sample's own plane where its segment meets it.
        maybe = np.flatnonzero(agree & todo & ~seen)
        ok = np.ones(len(maybe), dtype=bool)
        if len(maybe):
            # Where the other view's hits of these rows sit in other_planes: the first one,
            # then the count of hits (finite disparity) before each pixel.
            rank = np.cumsum(np.isfinite(other_disparity).ravel()) - 1
            rank += np.searchsorted(other_planes.index, first_pixel)
            for k, front in ((0, front0), (1, front1)):
                check = ~front.ravel()[maybe]
                m = maybe[check]
                pos = rank[at.ravel()[m] - 2 * (m // w) - 1 + k]  # row * w + c0 + k: a hit, its disparity finite
                # b n_x / n.(p - c): the sample's plane seen from its own camera
                other_slope = stereo.baseline * other_planes.normal_x[pos] / other_planes.numerator[pos]
                gap = gap0.ravel()[m] + k * step.ravel()[m]
                ok[check] &= gap + other_slope * (frac.ravel()[m] - k) <= near.ravel()[m]
        seen.ravel()[maybe[ok]] = True
        rest = np.flatnonzero(todo & ~seen)
        far = (2.0 * options.depth_tolerance_mm / options.ray_tolerance_mm) * near.ravel()[rest]
        gap = gap0.ravel()[rest]
        behind = ((plane0.ravel()[rest] > far) & (plane1.ravel()[rest] > far)
                  & (gap > far) & (gap + step.ravel()[rest] > far))
    hidden = np.zeros(todo.shape, dtype=bool)
    hidden.ravel()[rest[behind]] = True
    return seen, hidden


def _occlusion_codes(scene: SurfaceScene, view: ViewRender, planes: HitPlanes, disparity, other_planes: HitPlanes,
                     other_disparity, columns_of, ct_from_view, other_centre_ct, other_x, stereo: RectifiedStereo,
                     options: ReferenceOptions) -> np.ndarray:
    """The view's :class:`Occlusion` codes with the exact or the hybrid visibility test.

    ``columns_of(rows)`` gives where those rows' pixels land in the other image;
    the other camera sits at ``(other_x, 0, 0)`` in this camera's frame.
    """
    h, w = view.depth.shape
    codes = np.full((h, w), Occlusion.VALID, dtype=np.uint8)
    hybrid = options.visibility == "hybrid"
    starts = np.arange(0, h + _BLOCK_ROWS, _BLOCK_ROWS).clip(max=h) * w
    bounds = np.searchsorted(planes.index, starts)
    to_cast = []
    for block, r0 in enumerate(range(0, h, _BLOCK_ROWS)):
        rows = slice(r0, min(h, r0 + _BLOCK_ROWS))
        lo, hi = bounds[block], bounds[block + 1]
        index = planes.index[lo:hi] - r0 * w
        columns = columns_of(rows)
        outside = _outside(columns, w)
        no_surface = view.triangle_ids[rows] < 0
        # q = n . (p - o) for the other camera's centre o, from this camera's plane
        # numerator n . (p - c) (c this camera's centre, o = c + other_x * x axis).
        n_x = planes.normal_x[lo:hi]
        q = planes.numerator[lo:hi] - other_x * n_x
        # A triangle seen from the front by this camera (every hit left, see
        # _front_faces_only) and from the back by the other hides the point behind
        # tissue even on an open surface: q >= 0, decided where q is near zero with
        # the arithmetic of SurfaceScene.facing (q's rounding is ~1e-13 mm).
        back = q >= 0
        unsure = np.flatnonzero(np.abs(q) <= 1e-6)
        if len(unsure):
            tri = view.triangle_ids.ravel()[planes.index[lo:hi][unsure]]
            back[unsure] = ~(np.einsum("ij,j->i", scene.face_normals[tri], other_centre_ct) > scene.plane_offsets[tri])
        todo = ~(no_surface | outside)
        hidden = np.zeros(columns.shape, dtype=bool)
        if back.any():
            hidden.ravel()[index[back]] = True
            todo.ravel()[index[back]] = False
        if hybrid:
            # Disparity slope along the other row of each hit's plane, b n_x / n.(p - o):
            # the plane seen through the other camera's rays.
            with np.errstate(divide="ignore", invalid="ignore"):
                slope = stereo.baseline * n_x / q
            seen, settled = _settled(todo, index, slope, view.depth[rows], disparity[rows], other_disparity[rows],
                                     columns, r0 * w, other_planes, stereo, options)
            hidden |= settled
            todo &= ~(seen | settled)
        to_cast.append(np.flatnonzero(todo) + r0 * w)
        block_codes = codes[rows]
        block_codes[hidden] = Occlusion.OCCLUDED
        block_codes[outside] = Occlusion.OUTSIDE
        block_codes[no_surface] = Occlusion.NO_REFERENCE
    index = np.concatenate(to_cast)
    if len(index):
        # Points on the ray and on the hit triangle's plane, in float64.
        directions = view.directions.reshape(-1, 3)[index]
        points = frames.apply(ct_from_view, view.depth.ravel()[index][:, None] * directions)
        blocked = scene.segment_blocked(other_centre_ct, points, options.ray_tolerance_mm)
        codes.ravel()[index[blocked]] = Occlusion.OCCLUDED
    return codes


def _front_faces_only(view: ViewRender, planes: HitPlanes, source) -> tuple[ViewRender, HitPlanes]:
    """The view with back-face hits removed: a ray that reaches the inside of the
    tissue (through the opening where the scan ends) sees no tissue surface.
    A hit triangle faces its camera where the plane numerator is negative."""
    front = planes.numerator < 0
    n_back = len(front) - np.count_nonzero(front)
    if not n_back:
        return view, planes
    if n_back > len(front) - n_back:
        raise InputError(source, "most visible triangles face away from the camera: the mesh normals point "
                                 "into the tissue (flip the triangles' orientation)")
    back = planes.index[~front]
    depth = view.depth.copy()
    depth.ravel()[back] = np.nan
    ids = view.triangle_ids.copy()
    ids.ravel()[back] = -1
    view = ViewRender(depth, ids, view.barycentric, view.directions, view.cam_from_ct, view.face_normals)
    return view, planes.select(front)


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
    directions = pinhole_directions(stereo.K1, size)
    left, planes_l = _front_faces_only(*scene.render_view_planes(cam_from_ct, stereo.K1, size, directions),
                                       scene.source)
    # The rectified cameras share fy and cy: the right rays differ in x only.
    directions = pinhole_directions_like(directions, stereo.K2)
    right, planes_r = _front_faces_only(*scene.render_view_planes(right_from_ct, stereo.K2, size, directions),
                                        scene.source)

    disparity = stereo.depth_to_disparity(left.depth)
    disparity_right = stereo.depth_to_disparity(right.depth)
    w = stereo.width
    u = np.arange(w, dtype=np.float64)[None, :]

    if options.visibility == "depth":
        right_columns = u - disparity  # where each left pixel lands in the right image
        left_columns = u + disparity_right  # where each right pixel lands in the left image
        tol = options.depth_tolerance_mm
        with np.errstate(invalid="ignore"):
            hidden_l = ~(np.abs(left.depth - _interpolate_row(right.depth, right_columns)) <= tol)
            hidden_r = ~(np.abs(right.depth - _interpolate_row(left.depth, left_columns)) <= tol)
        occlusion_left = _classify(left, right_columns, w, hidden_l)
        occlusion_right = _classify(right, left_columns, w, hidden_r)
    else:
        b = stereo.baseline
        occlusion_left = _occlusion_codes(scene, left, planes_l, disparity, planes_r, disparity_right,
                                          lambda rows: u - disparity[rows], ct_from_left, ct_from_right[:3, 3], b,
                                          stereo, options)
        occlusion_right = _occlusion_codes(scene, right, planes_r, disparity_right, planes_l, disparity,
                                           lambda rows: u + disparity_right[rows], ct_from_right,
                                           ct_from_left[:3, 3], -b, stereo, options)

    return StereoReference(
        depth_left=left.depth,
        depth_right=right.depth,
        disparity=disparity,
        occlusion_left=occlusion_left,
        occlusion_right=occlusion_right,
        left=left,
        right=right,
    )

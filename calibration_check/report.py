"""The calibration check's report: ``report.json``, ``report.md`` and the Fig. 5 panels (paper 2.5).

``report.json`` holds every figure the check measured (photos registered, FRE, TRE,
chessboard-to-plane distances, the endoscope residuals before and after the fit, the
pinhole offset with its uncertainty) and is byte-identical for the same inputs;
``report.md`` says the same in words with the seconds per stage (which differ between
runs, as ``timings.json`` does). The panels are drawn with OpenCV:

- ``figures/fig5a_model.png``: the photogrammetric model in board coordinates, an
  oblique projection with the sparse points, the chessboard corners, the beads in their
  colours and the cameras;
- ``figures/fig5b_ct.png``: a maximum-intensity projection of the CT over the slab that
  holds the board and its beads, with the chessboard corners mapped by the bead
  registration and the beads found in the CT;
- ``figures/fig5c_endoscope.png``: the endoscope's reconstruction of the chessboard
  against the CT's chessboard points, before and after the constrained fit: each
  corner's residual drawn magnified in board coordinates (arrows: in the board's plane;
  colour: across it).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from servct_reg import frames
from servct_reg.jsonio import to_jsonable
from servct_reg.pngio import write_bgr8

#: File names of the panels, under ``figures/``.
FIGURES = {"a": "fig5a_model.png", "b": "fig5b_ct.png", "c": "fig5c_endoscope.png"}

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_BLACK, _GREY, _WHITE = (0, 0, 0), (150, 150, 150), (255, 255, 255)
_BLUE, _GREEN, _RED = (200, 90, 20), (40, 160, 40), (40, 40, 220)  # BGR


def _rms(values) -> float:
    v = np.asarray(values, dtype=np.float64)
    return float(np.sqrt(np.mean(v ** 2))) if v.size else math.nan


def _round(value, digits=4):
    """Numbers rounded for the report (the last bits of a float are no finding)."""
    if isinstance(value, dict):
        return {k: _round(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_round(v, digits) for v in value]
    if isinstance(value, np.ndarray):
        return _round(value.tolist(), digits)
    if isinstance(value, (float, np.floating)):
        return None if not math.isfinite(float(value)) else round(float(value), digits)
    if isinstance(value, np.integer):
        return int(value)
    return value


def residuals_board(cam_from_ct, corners_cam, corners_ct, ct_from_board) -> np.ndarray:
    """(N, 3) endoscope-minus-CT residual of each corner in board axes (mm).

    The endoscope's points are taken into the CT by ``cam_from_ct``; the difference is
    expressed along the board's x, y (in its plane) and z (across it, into the board).
    """
    recon_ct = frames.apply(frames.invert(cam_from_ct), corners_cam)
    return frames.rotate(frames.invert(ct_from_board), recon_ct - np.asarray(corners_ct, dtype=np.float64))


def summary(result, options) -> dict:
    """``report.json``'s content: what every stage measured (no times, same bytes every run)."""
    spec, model, beads, reg, chk = result.spec, result.photo_model, result.ct_beads, result.registration, result.check
    order = [n for n in spec.object.bead_names if n in model.beads_board_mm]
    photo = {
        "n_photos": int(model.n_photos), "n_registered": int(model.n_registered),
        "registered_fraction": model.n_registered / max(model.n_photos, 1),
        "matching": options.matching, "threads": options.threads, "seed": options.seed,
        "first_octave": options.first_octave, "max_features": options.max_features,
        "n_board_photos": int(model.n_board_photos),
        "corner_rms_mm": float(model.corner_rms_mm), "corner_rms_px": float(model.corner_rms_px),
        "scale_mm_per_unit": float(model.scale),
        "beads_board_mm": {n: model.beads_board_mm[n] for n in order},
        "bead_views": {n: int(model.bead_views[n]) for n in order},
        "bead_rms_px": {n: float(model.bead_rms_px[n]) for n in order},
        "missing_beads": list(model.missing_beads),
    }
    if model.sfm is not None:
        photo["mean_reprojection_px"] = float(model.sfm.mean_reprojection_px)
        photo["n_sparse_points"] = int(model.sfm.n_points)
    before = residuals_board(chk.cam_from_ct_before, result.corners_cam, result.corners_ct, reg.ct_from_board)
    after = residuals_board(chk.cam_from_ct_after, result.corners_cam, result.corners_ct, reg.ct_from_board)
    dist = np.asarray(result.plane_distance_mm, dtype=np.float64)
    endoscope = {k: v for k, v in chk.summary().items() if k not in ("distances_before_mm", "distances_after_mm")}
    endoscope.update({
        "residual_board_before_mm": {"in_plane_rms": _rms(np.linalg.norm(before[:, :2], axis=1)),
                                     "across_rms": _rms(before[:, 2])},
        "residual_board_after_mm": {"in_plane_rms": _rms(np.linalg.norm(after[:, :2], axis=1)),
                                    "across_rms": _rms(after[:, 2])},
        "distances_before_mm": chk.distances_before_mm, "distances_after_mm": chk.distances_after_mm,
        "cam_from_ct_before": chk.cam_from_ct_before, "cam_from_ct_after": chk.cam_from_ct_after,
        "tip_face_centre_mm": result.endoscope.tip_face_centre, "shaft_direction": result.pose.shaft_direction,
    })
    doc = {
        "check": {"name": spec.name, "experiment": spec.experiment, "file": spec.path.name,
                  "board": f"{spec.object.board[0]}x{spec.object.board[1]}", "square_mm": spec.object.square_mm,
                  "beads": spec.object.bead_names},
        "photogrammetry": photo,
        "ct_beads": {"n_found": int(len(beads.centres_mm)), "centres_mm": beads.centres_mm,
                     "radii_mm": beads.radii_mm, "fit_rms_mm": beads.fit_rms_mm},
        "board_plane": result.plane.summary(),
        "registration": {**reg.summary(), "fle_mm": result.fle_mm},
        "tre_mm": {"rms_over_corners": _rms(result.tre_mm), "max": float(np.max(result.tre_mm)),
                   "per_corner": result.tre_mm},
        "chessboard_to_ct_plane_mm": {"rms": _rms(dist), "mean": float(np.mean(dist)),
                                      "max_abs": float(np.max(np.abs(dist))), "per_corner": dist},
        "endoscope": endoscope,
        "pinhole_offset_file": "pinhole_offset.json",
        "figures": {k: f"figures/{v}" for k, v in FIGURES.items()} if options.figures else {},
    }
    return _round(to_jsonable(doc), 5)


# -- drawing helpers ---------------------------------------------------------------------------

def _text(img, text, org, scale=0.5, colour=_BLACK, thick=1):
    cv2.putText(img, text, (int(org[0]), int(org[1])), _FONT, scale, colour, thick, cv2.LINE_AA)


def _fit(points2d, width, height, margin, top=0):
    """Scale and offset mapping ``points2d`` into a canvas, same scale on both axes, y down."""
    lo, hi = points2d.min(axis=0), points2d.max(axis=0)
    span = np.maximum(hi - lo, 1e-9)
    s = min((width - 2 * margin) / span[0], (height - top - 2 * margin) / span[1])
    centre = (lo + hi) / 2
    return lambda p: np.c_[width / 2 + (p[:, 0] - centre[0]) * s, top + (height - top) / 2 + (p[:, 1] - centre[1]) * s]


def _oblique(azimuth_deg=-35.0, elevation_deg=50.0) -> np.ndarray:
    """(3, 3) rows: the view's right, down and depth axes in board coordinates.

    Seen from the printed side (board -z, where the beads and cameras are), tilted so
    heights show: the azimuth turns about the board's normal, the elevation is the angle
    of the view above the board.
    """
    a, e = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    towards = -np.array([np.cos(e) * np.sin(a), np.cos(e) * np.cos(a), -np.sin(e)])  # view direction
    towards /= np.linalg.norm(towards)
    up_world = np.array([0.0, 0.0, -1.0])  # out of the printed face
    right = np.cross(towards, up_world)
    right /= np.linalg.norm(right)
    down = np.cross(towards, right)
    return np.stack([right, down, towards])


def _lut_colour(t) -> tuple:
    """Blue (-1) - white (0) - red (+1), BGR."""
    t = float(np.clip(t, -1, 1))
    if t < 0:
        return (255, int(255 * (1 + t)), int(255 * (1 + t)))
    return (int(255 * (1 - t)), int(255 * (1 - t)), 255)


def draw_model(obj, beads_board, camera_centres, sparse_points=None, corners_board=None, title="", size=(960, 720)):
    """Fig. 5(a): the photogrammetric model in board coordinates, an oblique projection.

    Parameters
    ----------
    obj : CalibrationObject
    beads_board : dict name -> (3,)
        The beads as measured (board mm).
    camera_centres : (M, 3)
        The registered photos' camera centres (board mm).
    sparse_points : (P, 3), optional
        COLMAP's sparse points in board mm (the nearest 98 % shown: outliers would shrink the view).
    corners_board : (N, 3), optional
        The triangulated corners; default the board's own.
    """
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    R = _oblique()
    x0, y0 = obj.plate_origin_mm
    pw, ph, _ = obj.plate_mm
    plate = np.array([[x0, y0, 0], [x0 + pw, y0, 0], [x0 + pw, y0 + ph, 0], [x0, y0 + ph, 0]], float)
    design = obj.corner_points()
    corners = design if corners_board is None else np.asarray(corners_board, float)
    corners = corners[np.all(np.isfinite(corners), axis=1)]  # a corner not triangulated is NaN
    cams = np.asarray(camera_centres, float).reshape(-1, 3)
    bead_xyz = np.array([beads_board[n] for n in obj.bead_names if n in beads_board], float).reshape(-1, 3)
    extent = np.vstack([plate, cams, bead_xyz])
    project = _fit((extent @ R.T)[:, :2], w, h, 40, top=40)

    def pts(p):
        return project((np.asarray(p, float).reshape(-1, 3) @ R.T)[:, :2])

    if sparse_points is not None and len(sparse_points):
        sp = np.asarray(sparse_points, float)
        centre = np.median(sp, axis=0)
        d = np.linalg.norm(sp - centre, axis=1)
        sp = sp[d <= np.percentile(d, 98)]
        for u, v in pts(sp).astype(int):
            if 0 <= u < w and 0 <= v < h:
                img[v, u] = (200, 200, 200)
    target = pts(np.mean(design, axis=0))[0]
    for c2 in pts(cams):  # sight lines first: the object is drawn over them
        cv2.line(img, tuple(int(x) for x in c2), tuple(int(x) for x in target), (240, 222, 200), 1, cv2.LINE_AA)
    cv2.fillPoly(img, [pts(plate).astype(np.int32)], (235, 225, 215), cv2.LINE_AA)
    cv2.polylines(img, [pts(plate).astype(np.int32)], True, _GREY, 1, cv2.LINE_AA)
    cols, rows = obj.board
    grid = pts(design).reshape(rows, cols, 2)
    for r in range(rows):
        cv2.polylines(img, [grid[r].astype(np.int32)], False, (120, 120, 120), 1, cv2.LINE_AA)
    for c in range(cols):
        cv2.polylines(img, [grid[:, c].astype(np.int32)], False, (120, 120, 120), 1, cv2.LINE_AA)
    for u, v in pts(corners):
        cv2.circle(img, (int(round(u)), int(round(v))), 2, _BLACK, -1, cv2.LINE_AA)
    for c2 in pts(cams):
        u, v = int(round(c2[0])), int(round(c2[1]))
        tri = np.array([[u, v - 7], [u - 6, v + 5], [u + 6, v + 5]], np.int32)
        cv2.fillPoly(img, [tri], _BLUE, cv2.LINE_AA)
    by_name = {b.name: b for b in obj.beads}
    for name in obj.bead_names:
        if name not in beads_board:
            continue
        p = np.asarray(beads_board[name], float)
        foot, top = pts([p[0], p[1], 0.0])[0], pts(p)[0]
        cv2.line(img, tuple(int(x) for x in foot), tuple(int(x) for x in top), (90, 90, 90), 2, cv2.LINE_AA)
        r, g, b = by_name[name].rgb
        cv2.circle(img, (int(round(top[0])), int(round(top[1]))), 8, (int(b), int(g), int(r)), -1, cv2.LINE_AA)
        cv2.circle(img, (int(round(top[0])), int(round(top[1]))), 8, _BLACK, 1, cv2.LINE_AA)
        _text(img, f"{name} ({-p[2]:.1f} mm up)", top + np.array([11, -6]), 0.45)
    _text(img, title or "(a) photogrammetric model, board mm", (12, 26), 0.6, thick=1)
    _text(img, f"{len(cams)} cameras (blue), {len(corners)} corners, {len(bead_xyz)} beads",
          (12, h - 12), 0.5, _GREY)
    return img


def _window(values, lo_pct=1.0, hi_pct=99.8):
    lo, hi = np.percentile(values, [lo_pct, hi_pct])
    return np.clip((values - lo) / max(hi - lo, 1e-9) * 255, 0, 255).astype(np.uint8)


def draw_ct(ct, plane, corners_ct, beads_ct, mapped_beads_ct=None, slab_mm=None, bead_radius_mm=2.0, title="",
            width=900):
    """Fig. 5(b): a slab MIP of the object's CT with the mapped chessboard and the beads.

    The projection runs along the CT axis closest to the board's normal, over the slab
    from the printed face to beyond the highest bead, so the board's print (invisible to
    CT), its plate, the beads and the mapped corners share one picture.

    Parameters
    ----------
    ct : servct_reg.ct.io.CTVolume
    plane : object with ``normal`` and ``point``
    corners_ct : (N, 3) LPS mm
    beads_ct : (K, 3) LPS mm, the beads found in the CT (red rings)
    mapped_beads_ct : (K, 3), optional
        The photos' beads mapped by the registration (green crosses).
    slab_mm : (float, float), optional
        Signed distances from the plane bounding the slab; default from the beads.
    bead_radius_mm : float
        Sets the rings' size (drawn just outside the bead).
    """
    normal, point = np.asarray(plane.normal, float), np.asarray(plane.point, float)
    axes_lps = ct.ct_from_index[:3, :3] / np.asarray(ct.spacing)[None, :]  # unit index axes in LPS (columns)
    axis = int(np.argmax(np.abs(normal @ axes_lps)))  # index axis i=0, j=1, k=2
    heights = (np.asarray(beads_ct, float) - point) @ normal
    if slab_mm is None:
        slab_mm = (min(-3.0, float(heights.min()) - 6.0), max(3.0, float(heights.max()) + 6.0))
    # Voxels whose centre lies within the slab (measured along the true normal, not the axis).
    nz, ny, nx = ct.shape
    kk, jj, ii = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij", sparse=True)
    ijk_to_lps = ct.ct_from_index[:3, :3]
    g = ijk_to_lps.T @ normal  # d(distance)/d(index)
    dist = (ct.origin - point) @ normal + g[0] * ii + g[1] * jj + g[2] * kk
    inside = (dist >= slab_mm[0]) & (dist <= slab_mm[1])
    floor = float(np.min(ct.array))
    mip = np.where(inside, ct.array, floor).max(axis=2 - axis)  # array axes are (k, j, i)
    # The two remaining index axes, in (i, j, k) order: the picture's columns (the smaller) and rows.
    keep = [a for a in range(3) if a != axis]
    cols_axis, rows_axis = keep
    pixel = np.asarray(ct.spacing, float)
    # Cropped to the drawn points with a margin (the CT holds much air around the object).
    drawn = np.vstack([np.asarray(corners_ct, float).reshape(-1, 3), np.asarray(beads_ct, float).reshape(-1, 3)])
    ijk = ct.physical_to_index(drawn)
    margin_mm = 15.0
    lo = np.floor(ijk.min(axis=0) - margin_mm / pixel).astype(int)
    hi = np.ceil(ijk.max(axis=0) + margin_mm / pixel).astype(int) + 1
    r0, r1 = max(lo[rows_axis], 0), min(hi[rows_axis], mip.shape[0])
    c0, c1 = max(lo[cols_axis], 0), min(hi[cols_axis], mip.shape[1])
    mip_img = _window(mip[r0:r1, c0:c1].astype(np.float64))
    scale = width / (mip_img.shape[1] * pixel[cols_axis])  # picture pixels per mm
    height = int(round(mip_img.shape[0] * pixel[rows_axis] * scale))
    big = cv2.resize(mip_img, (width, height), interpolation=cv2.INTER_LINEAR)
    img = np.full((height + 40, width, 3), 255, np.uint8)
    img[40:] = cv2.cvtColor(big, cv2.COLOR_GRAY2BGR)

    def to_px(points):
        ijk = ct.physical_to_index(np.asarray(points, float).reshape(-1, 3))
        u = (ijk[:, cols_axis] - c0 + 0.5) * pixel[cols_axis] * scale
        v = (ijk[:, rows_axis] - r0 + 0.5) * pixel[rows_axis] * scale + 40
        return np.c_[u, v]

    for u, v in to_px(corners_ct):
        cv2.drawMarker(img, (int(round(u)), int(round(v))), (0, 170, 255), cv2.MARKER_CROSS, 11, 2, cv2.LINE_AA)
    ring = max(6, int(round(bead_radius_mm * scale)) + 3)
    for u, v in to_px(beads_ct):
        cv2.circle(img, (int(round(u)), int(round(v))), ring, _RED, 2, cv2.LINE_AA)
    if mapped_beads_ct is not None:
        for u, v in to_px(mapped_beads_ct):
            cv2.drawMarker(img, (int(round(u)), int(round(v))), (60, 220, 60), cv2.MARKER_TILTED_CROSS, 12, 2,
                           cv2.LINE_AA)
    bar = 10.0 * scale  # a 10 mm scale bar
    y = img.shape[0] - 18
    cv2.line(img, (20, y), (20 + int(round(bar)), y), _WHITE, 3, cv2.LINE_AA)
    _text(img, "10 mm", (20, y - 8), 0.5, _WHITE)
    names = "ijk"
    _text(img, title or f"(b) CT slab MIP along {names[axis]} ({slab_mm[0]:.0f} to {slab_mm[1]:.0f} mm from the "
                        "board plane): mapped corners (orange), CT beads (red), photo beads mapped (green)",
          (10, 26), 0.45)
    return img


def _residual_panel(res_board, corners_board, cols_rows, title, size):
    """One panel of Fig. 5(c), with its own scales (the residual before the fit is often
    ten times that after: one scale would hide the latter)."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    xy = np.asarray(corners_board, float)[:, :2]
    project = _fit(xy, w, h - 70, 80, top=60)
    p = project(xy)
    s = (project(np.array([[1.0, 0.0]])) - project(np.array([[0.0, 0.0]])))[0, 0]  # px per board mm
    spacing = float(np.linalg.norm(xy[1] - xy[0]))
    largest = max(float(np.percentile(np.linalg.norm(res_board[:, :2], axis=1), 95)), 1e-4)
    magnify = _nice(0.6 * spacing / largest)  # the long arrows about half a square
    across = _nice_up(max(float(np.max(np.abs(res_board[:, 2]))), 1e-4))
    cols, rows = cols_rows
    grid = p.reshape(rows, cols, 2)
    for r in range(rows):
        cv2.polylines(img, [grid[r].astype(np.int32)], False, (210, 210, 210), 1, cv2.LINE_AA)
    for c in range(cols):
        cv2.polylines(img, [grid[:, c].astype(np.int32)], False, (210, 210, 210), 1, cv2.LINE_AA)
    for (u, v), r in zip(p, res_board):
        centre = (int(round(u)), int(round(v)))
        cv2.circle(img, centre, 8, _lut_colour(r[2] / across), -1, cv2.LINE_AA)
        cv2.circle(img, centre, 8, _GREY, 1, cv2.LINE_AA)
        tip = np.array([u, v]) + r[:2] * s * magnify
        cv2.arrowedLine(img, centre, (int(round(tip[0])), int(round(tip[1]))), _BLACK, 1, cv2.LINE_AA,
                        tipLength=0.25)
    rms3 = _rms(np.linalg.norm(res_board, axis=1))
    _text(img, title, (12, 24), 0.55)
    _text(img, f"RMS {rms3:.3f} mm (in plane {_rms(np.linalg.norm(res_board[:, :2], axis=1)):.3f}, "
               f"across {_rms(res_board[:, 2]):.3f}); arrows x{magnify:g}", (12, 48), 0.5)
    x0, y0 = 12, h - 52
    for k in (-1, -0.5, 0, 0.5, 1):
        cv2.rectangle(img, (x0, y0), (x0 + 44, y0 + 16), _lut_colour(k), -1)
        cv2.rectangle(img, (x0, y0), (x0 + 44, y0 + 16), _GREY, 1)
        _text(img, f"{k * across:+.3g}", (x0 + 2, y0 + 32), 0.4)
        x0 += 48
    _text(img, "mm across the board", (x0 + 8, y0 + 13), 0.45)
    return img


def _nice(x: float) -> float:
    """The largest of 1, 2, 5 x 10^k not above ``x`` (at least 1)."""
    if x <= 1:
        return 1.0
    k = 10.0 ** math.floor(math.log10(x))
    return max(m * k for m in (1, 2, 5) if m * k <= x)


def _nice_up(x: float) -> float:
    """The smallest of 1, 2, 5 x 10^k not below ``x``."""
    k = 10.0 ** math.floor(math.log10(x))
    return min(m * k for m in (1, 2, 5, 10) if m * k >= x)


def draw_endoscope(res_before, res_after, corners_board, cols_rows, offset_mm, offset_std_mm, size=(620, 600)):
    """Fig. 5(c): the endoscope's chessboard against the CT's, before and after the fit.

    Two panels in board coordinates: each corner's residual (endoscope minus CT) as an
    arrow (its component in the board plane, magnified) and a colour (across the plane:
    blue towards the printed side, red into the board), each panel with its own scales.
    """
    left = _residual_panel(res_before, corners_board, cols_rows, "before the fit: pose from the CT tip and the marks",
                           size)
    right = _residual_panel(res_after, corners_board, cols_rows,
                            f"after: pinholes {offset_mm:.3f} +/- {offset_std_mm:.3f} mm behind the tip face", size)
    img = np.hstack([left, np.full((size[1], 6, 3), 225, np.uint8), right])
    foot = np.full((34, img.shape[1], 3), 255, np.uint8)
    _text(foot, "(c) the endoscope's reconstruction of the chessboard minus the CT chessboard points (mapped by the "
                "beads), in board axes", (12, 22), 0.5)
    return np.vstack([img, foot])


def figures(result) -> dict:
    """The three Fig. 5 panels as BGR arrays, keyed ``"a"``, ``"b"``, ``"c"``."""
    spec, model, reg, chk = result.spec, result.photo_model, result.registration, result.check
    obj = spec.object
    sparse = None
    if model.sfm is not None and model.sfm.reconstruction is not None:
        xyz = np.array([p.xyz for _, p in sorted(model.sfm.reconstruction.points3D.items())], float).reshape(-1, 3)
        sparse = frames.apply(model.board_from_model, xyz)  # a similarity: apply() takes any affine 4x4
    cams = np.array([model.camera_centres_board_mm[k] for k in sorted(model.camera_centres_board_mm)],
                    float).reshape(-1, 3)
    corners = model.corners_board_mm
    a = draw_model(obj, model.beads_board_mm, cams, sparse_points=sparse, corners_board=corners,
                   title=f"(a) photogrammetric model, board mm: {model.n_registered} of {model.n_photos} photos "
                         f"registered, FRE {reg.fre_mm:.3f} mm")
    names = [n for n, _ in reg.pairs]
    mapped = frames.apply(reg.ct_from_board, np.array([model.beads_board_mm[n] for n in names], float))
    radius = 0.5 * float(np.median([bead.diameter_mm for bead in obj.beads]))
    b = draw_ct(result.ct, result.plane, result.corners_ct, result.ct_beads.centres_mm, mapped, bead_radius_mm=radius)
    corners_board = obj.corner_points()
    before = residuals_board(chk.cam_from_ct_before, result.corners_cam, result.corners_ct, reg.ct_from_board)
    after = residuals_board(chk.cam_from_ct_after, result.corners_cam, result.corners_ct, reg.ct_from_board)
    c = draw_endoscope(before, after, corners_board, obj.board, chk.pinhole_offset_mm, chk.pinhole_offset_std_mm)
    return {"a": a, "b": b, "c": c}


def _markdown(doc, seconds) -> str:
    p, r, e = doc["photogrammetry"], doc["registration"], doc["endoscope"]
    t, d = doc["tre_mm"], doc["chessboard_to_ct_plane_mm"]
    lines = [f"# Calibration check: {doc['check']['name']}", "",
             f"Experiment {doc['check']['experiment']}; board {doc['check']['board']} inner corners, "
             f"{doc['check']['square_mm']:g} mm squares; beads {', '.join(doc['check']['beads'])}. "
             "Paper section 2.5 and Fig. 5.", "",
             "| quantity | value |", "|---|---|",
             f"| photos registered by COLMAP ({p['matching']} matching) | {p['n_registered']} of {p['n_photos']} "
             f"({p['registered_fraction']:.0%}) |",
             f"| chessboard corners, photogrammetric RMS | {p['corner_rms_mm']:.3f} mm |",
             f"| beads found in CT | {doc['ct_beads']['n_found']} |",
             f"| FRE (rigid, RMS over {len(r['pairs'])} beads) | {r['fre_mm']:.3f} mm |",
             f"| similarity scale (diagnostic) | {r['similarity_scale']:.4f} |",
             f"| FLE from the FRE | {r['fle_mm']:.3f} mm |",
             f"| predicted TRE at the corners, RMS / max | {t['rms_over_corners']:.3f} / {t['max']:.3f} mm |",
             f"| corners to the CT board plane, RMS / max | {d['rms']:.3f} / {d['max_abs']:.3f} mm |",
             f"| endoscope chessboard residual before / after the fit | {e['rms_before_mm']:.3f} / "
             f"{e['rms_after_mm']:.3f} mm |",
             f"| scale error before / after | {e['scale_error_before']:+.4f} / {e['scale_error_after']:+.4f} |",
             f"| pinhole offset (behind the tip face, along the shaft) | {e['pinhole_offset_mm']:.3f} "
             f"+/- {e['pinhole_offset_std_mm']:.3f} mm |",
             "", "Bead residuals after the registration (mm): "
             + ", ".join(f"{n} {v:.3f}" if v is not None else f"{n} unmatched" for n, v in r["residuals_mm"].items())
             + ".", "",
             f"`{doc['pinhole_offset_file']}` holds the offset for `pinhole_offset = ` in a case.toml "
             "(docs/case-format.md).", ""]
    for key, caption in (("a", "(a) the photogrammetric model with beads, corners and cameras"),
                         ("b", "(b) the CT with the mapped chessboard"),
                         ("c", "(c) the endoscope reconstruction before and after the fit")):
        if key in doc["figures"]:
            lines += [f"![{caption}]({doc['figures'][key]})", ""]
    lines += ["## Seconds per stage", "", "| stage | s |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in seconds.items()]
    return "\n".join(lines) + "\n"


def write_report(folder, result, options, seconds=None) -> dict:
    """Write ``report.json``, ``report.md``, the figures and ``pinhole_offset.json`` into ``folder``.

    Parameters
    ----------
    folder : pathlib.Path
        The (temporary) output folder.
    result : calibration_check.run.CheckResult
    options : calibration_check.run.CheckOptions
    seconds : dict, optional
        Seconds per stage so far (for ``report.md``).

    Returns
    -------
    dict
        ``report.json``'s content.
    """
    import json

    from .endoscope_check import write_pinhole_offset

    doc = summary(result, options)
    (folder / "report.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    if options.figures:
        (folder / "figures").mkdir()
        for key, img in figures(result).items():
            write_bgr8(folder / "figures" / FIGURES[key], img)
    write_pinhole_offset(folder / "pinhole_offset.json", result.check, check_name=result.spec.name,
                         experiment=result.spec.experiment, check_file=result.spec.path.name)
    (folder / "report.md").write_text(_markdown(doc, seconds or {}), encoding="utf-8")
    return doc

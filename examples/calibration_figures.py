"""Figures and measured figures for docs/calibration.md (paper section 2.2).

Renders the phantom's chessboard pairs through a known raw rig, calibrates them
with :func:`servct_reg.calibration.calibrate_stereo` and with the textbook
OpenCV pipeline, and prints the errors against the truth; draws the detected
corners and a rectified pair with epipolar lines. Compares the corner detectors
against the true corner pixels.

    python examples/calibration_figures.py [--out docs/figures] [--docs docs]        # rig (1, 0)
    python examples/calibration_figures.py --preset full [--docs docs]               # + six rigs

Tables (docs/calibration.md): ``calibration_rig`` (rig (1, 0), every pipeline),
``calibration_targets`` (against the project's targets), ``calibration_detectors``
(corner detectors) and, on the full preset or with ``--rigs N``, ``calibration_rigs``
(means over N rigs). No phantom case is generated: the chessboards are rendered
through the phantom's rig directly.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from servct_reg.calibration import (CalibrationOptions, StereoView, calibrate_stereo, detect_chessboard,
                                   match_corner_order)
from servct_reg.phantom.chessboard import render_chessboard_pairs
from servct_reg.phantom.optics import da_vinci_rig
from servct_reg.rectify import rectify_pair

import _common

BOARD, SQUARE_MM = (9, 6), 2.5
_UNDISTORT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)


def plain_opencv(pairs, alpha):
    """findChessboardCorners + cornerSubPix(11x11), calibrateCamera and
    stereoCalibrate with default flags, stereoRectify (the OpenCV tutorial)."""
    obj = CalibrationOptions(board=BOARD, square_mm=SQUARE_MM).object_points
    left, right = [], []
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
    for p in pairs:
        gl, gr = (cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in (p.left_bgr, p.right_bgr))
        (fl, cl), (fr, cr) = cv2.findChessboardCorners(gl, BOARD), cv2.findChessboardCorners(gr, BOARD)
        if fl and fr:
            left.append(cv2.cornerSubPix(gl, cl, (11, 11), (-1, -1), crit))
            right.append(cv2.cornerSubPix(gr, cr, (11, 11), (-1, -1), crit))
    size = (gl.shape[1], gl.shape[0])
    _, K1, D1, _, _ = cv2.calibrateCamera([obj] * len(left), left, size, None, None)
    _, K2, D2, _, _ = cv2.calibrateCamera([obj] * len(right), right, size, None, None)
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate([obj] * len(left), left, right, K1, D1, K2, D2, size)
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(K1, D1, K2, D2, size, R, T, flags=cv2.CALIB_ZERO_DISPARITY,
                                                alpha=alpha)
    return dict(K1=K1, D1=D1, K2=K2, D2=D2, R=R, T=T, R1=R1, R2=R2, P1=P1, P2=P2, rms=rms)


def true_row_error(rig, m, hull=None, n=6000):
    """RMS row error of exact correspondences (true rig) rectified by model ``m``;
    over the whole image, or inside ``hull`` (the area the board's corners covered)."""
    rng = np.random.default_rng(7)
    uv = rng.uniform([0, 0], [rig.width - 1, rig.height - 1], (n, 2))
    if hull is not None:
        uv = uv[[cv2.pointPolygonTest(hull, (float(a), float(b)), False) >= 0 for a, b in uv]]
    pts = rig.directions_at("left", uv) * rng.uniform(30, 120, len(uv))[:, None]
    ur = rig.project("right", pts @ rig.R.T + rig.T)
    ok = (ur >= 0).all(axis=1) & (ur[:, 0] <= rig.width - 1) & (ur[:, 1] <= rig.height - 1)
    a = cv2.undistortPoints(uv[ok].reshape(-1, 1, 2), m["K1"], m["D1"], R=m["R1"], P=m["P1"], criteria=_UNDISTORT)
    b = cv2.undistortPoints(ur[ok].reshape(-1, 1, 2), m["K2"], m["D2"], R=m["R2"], P=m["P2"], criteria=_UNDISTORT)
    return float(np.sqrt(np.mean((a.reshape(-1, 2)[:, 1] - b.reshape(-1, 2)[:, 1]) ** 2)))


def errors(rig, m, hull, alpha):
    f = max(abs(K[i, i] / Kt[i, i] - 1) for K, Kt in ((m["K1"], rig.K1), (m["K2"], rig.K2)) for i in (0, 1))
    pp = max(np.abs(m["K1"][:2, 2] - rig.K1[:2, 2]).max(), np.abs(m["K2"][:2, 2] - rig.K2[:2, 2]).max())
    truth = rig.rectify(alpha=alpha)
    return dict(
        rms=m["rms"], f_pct=100 * f, pp_px=pp, baseline_pct=100 * abs(np.linalg.norm(m["T"]) / rig.baseline - 1),
        R_deg=np.degrees(np.linalg.norm(cv2.Rodrigues(m["R"] @ rig.R.T)[0])),
        P1_f_pct=100 * abs(m["P1"][0, 0] / truth.P1[0, 0] - 1),
        P1_c_px=float(np.abs(m["P1"][:2, 2] - truth.P1[:2, 2]).max()),
        row_all=true_row_error(rig, m), row_hull=true_row_error(rig, m, hull),
    )


def as_model(c):
    return dict(K1=c.K1, D1=c.D1, K2=c.K2, D2=c.D2, R=c.R, T=c.T, R1=c.R1, R2=c.R2, P1=c.P1, P2=c.P2,
                rms=c.rms_stereo)


def measure(experiment, seed, variants=True):
    rig = da_vinci_rig(experiment, seed)
    pairs = render_chessboard_pairs(rig, board=BOARD, square_mm=SQUARE_MM, n_poses=16, seed=seed)
    views = [StereoView(f"{k:02d}", p.left_bgr, p.right_bgr, f"left_{k:02d}.png", f"right_{k:02d}.png")
             for k, p in enumerate(pairs)]
    hull = cv2.convexHull(np.concatenate([p.corners_left for p in pairs]).astype(np.float32))
    options = CalibrationOptions(board=BOARD, square_mm=SQUARE_MM)
    t0 = time.perf_counter()
    calib = calibrate_stereo(views, options)
    seconds = time.perf_counter() - t0
    rows = {"servct-reg (default)": errors(rig, as_model(calib), hull, options.alpha),
            "plain OpenCV": errors(rig, plain_opencv(pairs, options.alpha), hull, options.alpha)}
    if variants:
        for label, kw in (("servct-reg, intrinsics fixed", dict(refine_intrinsics=False)),
                          ("servct-reg, k3 free", dict(k3="free"))):
            c = calibrate_stereo(views, CalibrationOptions(board=BOARD, square_mm=SQUARE_MM, **kw))
            rows[label] = errors(rig, as_model(c), hull, options.alpha)
    return rig, pairs, calib, rows, seconds


COLUMNS = [("rms", "RMS px", 3), ("f_pct", "f err %", 3), ("pp_px", "pp err px", 2),
           ("baseline_pct", "baseline err %", 3), ("R_deg", "R err deg", 3), ("P1_f_pct", "P1 f err %", 3),
           ("P1_c_px", "P1 c err px", 2), ("row_hull", "row err (covered) px", 3),
           ("row_all", "row err (whole image) px", 3)]


def markdown(rows, first="pipeline", columns=COLUMNS):
    lines = ["| " + " | ".join([first] + [c[1] for c in columns]) + " |",
             "|" + "---|" * (len(columns) + 1)]
    for label, r in rows.items():
        lines.append("| " + " | ".join([label] + [f"{r[k]:.{d}f}" for k, _, d in columns]) + " |")
    return "\n".join(lines)


def figure(calib, pairs, k=5, scale=0.42):
    """Top: a raw pair with its detected corners. Bottom: the rectified pair, with
    the image rows (epipolar lines) through six corners of the left image; the
    same corners, detected in the rectified right image, lie on them."""
    p = pairs[k]
    top = []
    for image in (p.left_bgr, p.right_bgr):
        det = detect_chessboard(image, BOARD)
        canvas = image.copy()
        cv2.drawChessboardCorners(canvas, BOARD, det.corners.reshape(-1, 1, 2), True)
        top.append(canvas)
    bottom = [im.copy() for im in rectify_pair(calib, p.left_bgr, p.right_bgr)]
    det_l, det_r = (detect_chessboard(im, BOARD) for im in bottom)
    right, _ = match_corner_order(det_l.corners, det_r.corners, BOARD)
    cols, rows = BOARD
    colours = [(255, 80, 80), (80, 255, 255), (80, 255, 80), (0, 200, 255), (255, 80, 255), (80, 80, 255)]
    for r in range(rows):  # one corner per grid row, in the middle column
        i = r * cols + cols // 2
        colour = colours[r % len(colours)]
        v = float(det_l.corners[i, 1])
        for canvas, corners in ((bottom[0], det_l.corners), (bottom[1], right)):
            cv2.line(canvas, (0, round(v)), (canvas.shape[1] - 1, round(v)), colour, 1, cv2.LINE_AA)
            cv2.circle(canvas, (round(float(corners[i, 0])), round(float(corners[i, 1]))), 7, colour, 2, cv2.LINE_AA)
    view = calib.views[k]
    text = [f"raw left, view {view.name}: detected corners",
            f"raw right: stereo RMS {view.rms_stereo:.3f} px",
            "rectified left: a row through one corner per grid row",
            f"rectified right: row error RMS {view.row_rms:.3f} px"]
    tiles = top + bottom
    for tile, label in zip(tiles, text):
        cv2.putText(tile, label, (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    grid = np.vstack([np.hstack(tiles[:2]), np.hstack(tiles[2:])])
    grid = cv2.resize(grid, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return (grid // 4) * 4 + 2  # 64 levels a channel: a small PNG despite the sensor noise


DETECTORS = {
    "SB + `cornerSubPix` (default)": lambda im: detect_chessboard(im, BOARD).corners,
    "`findChessboardCorners` + `cornerSubPix` 11x11": lambda im: classic_corners(im),
    "SB with `CALIB_CB_ACCURACY`": lambda im: detect_chessboard(im, BOARD,
                                                                detector_flags=cv2.CALIB_CB_ACCURACY).corners,
    "SB alone": lambda im: detect_chessboard(im, BOARD, subpixel=False).corners,
}


def classic_corners(image):
    """The OpenCV tutorial's detector (as in :func:`plain_opencv`)."""
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    found, corners = cv2.findChessboardCorners(gray, BOARD)
    if not found:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
    return cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), crit).reshape(-1, 2)


def compare_detectors(pairs) -> str:
    """Each detector on every image of ``pairs`` against the true corner pixels (Markdown)."""
    lines = ["| detector | RMS px | max px | found | time / image |", "|---|---|---|---|---|"]
    images = [(p.left_bgr, p.corners_left) for p in pairs] + [(p.right_bgr, p.corners_right) for p in pairs]
    for label, detect in DETECTORS.items():
        errors, found, t0 = [], 0, time.perf_counter()
        for image, true in images:
            corners = detect(image)
            if corners is None:
                continue
            found += 1
            # Detectors may number the symmetric board from another corner: order as the truth.
            corners, _ = match_corner_order(np.asarray(true, np.float64), np.asarray(corners, np.float64), BOARD)
            errors.append(np.linalg.norm(corners - true, axis=1))
        seconds = (time.perf_counter() - t0) / len(images)
        e = np.concatenate(errors)
        lines.append(f"| {label} | {np.sqrt(np.mean(e ** 2)):.3f} | {e.max():.2f} | {found}/{len(images)} | "
                     f"{seconds:.3f} s |")
    return "\n".join(lines)


def targets(calib, row) -> str:
    """The default pipeline against the project's accuracy targets (Markdown)."""
    lines = ["| requirement | bound | measured |", "|---|---|---|",
             f"| reprojection RMS | 0.3 px | {row['rms']:.3f} px |",
             f"| f | 0.5 % | {row['f_pct']:.3f} % |",
             f"| baseline | 1 % | {row['baseline_pct']:.3f} % |",
             f"| principal point | 2 px | {row['pp_px']:.2f} px |",
             f"| rectified row error (detected corners, RMS) | 0.2 px | {calib.row_error_rms:.3f} px, "
             f"max {calib.row_error_max:.2f} px |"]
    return "\n".join(lines)


def main(argv=None):
    parser = _common.parser(__doc__, preset_help="small: rig (1, 0); full: also the means over six rigs")
    parser.add_argument("--rigs", type=int, help="tabulate the means over this many phantom rigs "
                                                  "(default 0 on the small preset, 6 on the full one)")
    args = parser.parse_args(argv)
    rigs = args.rigs if args.rigs is not None else (6 if args.preset == "full" else 0)
    args.out.mkdir(parents=True, exist_ok=True)
    regenerate = _common.command("calibration_figures.py", args)

    rig, pairs, calib, rows, seconds = measure(1, 0)
    print(calib.report())
    print(f"\ncalibration of 16 pairs took {seconds:.1f} s\n")
    print("Rig da_vinci_rig(1, 0), 16 pairs, seed 0:\n")
    print(markdown(rows))
    _common.publish_table(args, "calibration.md", "calibration_rig", markdown(rows), regenerate)
    _common.publish_table(args, "calibration.md", "calibration_targets", targets(calib, rows["servct-reg (default)"]),
                          regenerate)
    detectors = compare_detectors(pairs)
    print(f"\nCorner detectors on the {2 * len(pairs)} images of rig (1, 0):\n\n{detectors}")
    _common.publish_table(args, "calibration.md", "calibration_detectors", detectors, regenerate)
    path = args.out / "calibration_pair.png"
    cv2.imwrite(str(path), figure(calib, pairs), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"\nwrote {path} ({path.stat().st_size // 1024} KB)")

    if rigs:
        table = {}
        for i in range(rigs):
            experiment, seed = 1 + i % 2, i // 2
            _, _, _, r, _ = measure(experiment, seed, variants=False)
            for label, values in r.items():
                table[f"rig ({experiment}, {seed}), {label}"] = values
        print(f"\nOver {rigs} rigs:\n")
        print(markdown(table, "rig, pipeline"))
        means = {label: {key: float(np.mean([v[key] for k, v in table.items() if k.endswith(label)]))
                         for key, _, _ in COLUMNS}
                 for label in ("servct-reg (default)", "plain OpenCV")}
        columns = [c for c in COLUMNS if c[0] != "P1_f_pct"]
        _common.publish_table(args, "calibration.md", "calibration_rigs", markdown(means, "pipeline", columns),
                              _common.command("calibration_figures.py", args, "--rigs", str(rigs)))


if __name__ == "__main__":
    main()

"""``servct-reg calibrate``: stereo calibration from chessboard image pairs (paper 2.2)."""

from __future__ import annotations

import argparse
from types import SimpleNamespace

from .. import case  # light: the TOML reader and the board parser, no OpenCV
from ..errors import InputError

NAME = "calibrate"
HELP = "calibrate and rectify a stereo rig from chessboard image pairs (left*/right* files or left/ right/ folders)"

#: Literal copies of CalibrationOptions' defaults, so that --help does not import OpenCV;
#: tests/test_cli.py checks that they agree.
DEFAULTS = SimpleNamespace(alpha=0.0, min_views=6, outlier_factor=3.0, outlier_floor_px=0.3, k3="auto")


def parse_board(text: str):
    """``"9x6"`` -> (9, 6): inner corners (columns, rows), by the case file's parser."""
    try:
        return case.parse_board(text, "--board")
    except InputError as exc:
        raise argparse.ArgumentTypeError(exc.problem) from None


def add_arguments(parser) -> None:
    parser.add_argument("images", metavar="IMAGES_DIR",
                        help="folder of chessboard pairs: left*/right* files with matching suffixes "
                             "(left_01.png, right_01.png) or left/ and right/ folders with the same file names")
    parser.add_argument("--board", required=True, type=parse_board, metavar="COLSxROWS",
                        help="inner corners of the chessboard, columns x rows (e.g. 9x6)")
    parser.add_argument("--square", required=True, type=float, metavar="MM", help="square size in mm")
    parser.add_argument("--out", required=True, help="calibration file to write (OpenCV FileStorage JSON)")
    parser.add_argument("--alpha", type=float, default=DEFAULTS.alpha,
                        help="rectification free scaling: 0 only valid pixels (default), 1 all raw pixels, "
                             "-1 OpenCV's default")
    parser.add_argument("--no-zero-disparity", action="store_true",
                        help="do not force cx1 == cx2 in the rectified rig (CALIB_ZERO_DISPARITY is the default)")
    parser.add_argument("--min-views", type=int, default=DEFAULTS.min_views,
                        help="fewest usable views per camera and pairs for the stereo fit (default %(default)s)")
    parser.add_argument("--outlier-factor", type=float, default=DEFAULTS.outlier_factor,
                        help="reject a view whose RMS exceeds this times the median ... (default %(default)s)")
    parser.add_argument("--outlier-floor", type=float, default=DEFAULTS.outlier_floor_px, metavar="PX",
                        help="... and this many pixels (default %(default)s)")
    parser.add_argument("--fix-intrinsic", action="store_true",
                        help="keep the per-camera intrinsics in the stereo fit (default: refine them jointly)")
    parser.add_argument("--k3", choices=("auto", "free", "fixed"), default=DEFAULTS.k3,
                        help="radial k3 term: auto (default) frees it only when the data need it (BIC)")
    parser.add_argument("--rational", action="store_true",
                        help="8-coefficient rational distortion model (wide-angle lenses)")
    parser.add_argument("--force", action="store_true", help="replace an existing --out file")


def run(args) -> int:
    from ..calibration import RATIONAL_MODEL, CalibrationOptions, calibrate_stereo, find_image_pairs, iter_views
    from ..outputs import prepare_output

    flags = RATIONAL_MODEL if args.rational else 0
    options = CalibrationOptions(
        board=args.board, square_mm=args.square, flags=flags, k3=args.k3, refine_intrinsics=not args.fix_intrinsic,
        alpha=args.alpha, zero_disparity=not args.no_zero_disparity, min_views=args.min_views,
        outlier_factor=args.outlier_factor, outlier_floor_px=args.outlier_floor,
    )
    pairs = find_image_pairs(args.images)
    # Before the (long) detection, not after; never over, inside or around the images.
    prepare_output(args.out, inputs=(args.images, *(p for pair in pairs for p in (pair.left, pair.right))),
                         force=args.force)
    calibration = calibrate_stereo(iter_views(pairs), options, source=args.images)
    calibration.write_json(args.out, force=args.force)
    print(calibration.report())
    print(f"\nwritten {args.out}")
    return 0

"""``servct-reg rectify``: rectify raw stereo pairs with a calibration file (paper 2.2)."""

from __future__ import annotations

NAME = "rectify"
HELP = "rectify every stereo pair of a folder (left*/right* files or left/ right/ folders), keeping the names"

#: The rectified rig written beside the images (calibration.pairs.RECTIFIED_CALIBRATION; a literal
#: here so that --help imports no OpenCV).
RECTIFIED_CALIBRATION = "rectified_calibration.json"


def add_arguments(parser) -> None:
    parser.add_argument("calibration", metavar="CALIB", help="calibration file from `servct-reg calibrate`")
    parser.add_argument("images", metavar="IMAGES_DIR",
                        help="folder of raw pairs: left*/right* files or left/ and right/ folders")
    parser.add_argument("--out", required=True,
                        help=f"output folder: the same file names and layout, plus {RECTIFIED_CALIBRATION} "
                             "(P1, P2, Q)")
    parser.add_argument("--force", action="store_true", help="replace an existing --out folder")


def run(args) -> int:
    from ..calibration import StereoCalibration, find_image_pairs, rectify_folder
    from ..outputs import prepare_output

    pairs = find_image_pairs(args.images)
    # Checked before any work: never over, inside or around the images (links resolved) or the calibration.
    inputs = (args.images, args.calibration, *(p for pair in pairs for p in (pair.left, pair.right)))
    prepare_output(args.out, inputs=inputs, force=args.force)
    calibration = StereoCalibration.read_json(args.calibration)
    rectify_folder(calibration, pairs, args.out, force=args.force)
    print(f"rectified {len(pairs)} pair(s) into {args.out}: f {calibration.rectified.f:.3f} px, "
          f"baseline {calibration.rectified.baseline:.4f} mm")
    return 0

"""``servct-reg rectify``: rectify raw stereo pairs with a calibration file (paper 2.2)."""

from __future__ import annotations

import logging
from pathlib import Path

NAME = "rectify"
HELP = "rectify every stereo pair of a folder (left*/right* files or left/ right/ folders), keeping the names"

#: Written beside the images: the rectified rig (P1, P2, Q) in SERV-CT's layout.
RECTIFIED_CALIBRATION = "rectified_calibration.json"

log = logging.getLogger(__name__)


def add_arguments(parser) -> None:
    parser.add_argument("calibration", metavar="CALIB", help="calibration file from `servct-reg calibrate`")
    parser.add_argument("images", metavar="IMAGES_DIR",
                        help="folder of raw pairs: left*/right* files or left/ and right/ folders")
    parser.add_argument("--out", required=True,
                        help=f"output folder: the same file names and layout, plus {RECTIFIED_CALIBRATION} "
                             "(P1, P2, Q)")
    parser.add_argument("--force", action="store_true", help="replace an existing --out folder")


def run(args) -> int:
    import cv2

    from ..calibration import StereoCalibration, find_image_pairs, read_image
    from ..errors import InputError
    from ..outputs import atomic_dir, prepare_output
    from ..rectify import rectify_pair

    pairs = find_image_pairs(args.images)
    # Checked before any work: never over, inside or around the images (links resolved) or the calibration.
    inputs = (args.images, args.calibration, *(p for pair in pairs for p in (pair.left, pair.right)))
    prepare_output(args.out, inputs=inputs, force=args.force)
    calibration = StereoCalibration.read_json(args.calibration)
    flags = cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH  # keep grey/colour and 16-bit as they are
    with atomic_dir(args.out, force=args.force) as tmp:
        for k, pair in enumerate(pairs):
            left = read_image(pair.left, flags)
            right = read_image(pair.right, flags)
            rectified = rectify_pair(calibration, left, right, sources=(str(pair.left), str(pair.right)))
            for rel, image in zip((pair.relative_left, pair.relative_right), rectified):
                target = tmp / rel
                target.parent.mkdir(parents=True, exist_ok=True)
                if not cv2.imwrite(str(target), image):
                    raise InputError(Path(args.out) / rel, "cannot write image")
            log.info("rectified %s (%d of %d)", pair.name, k + 1, len(pairs))
        calibration.rectified.write_json(tmp / RECTIFIED_CALIBRATION)
    print(f"rectified {len(pairs)} pair(s) into {args.out}: f {calibration.rectified.f:.3f} px, "
          f"baseline {calibration.rectified.baseline:.4f} mm")
    return 0

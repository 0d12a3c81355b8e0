"""Chessboard stereo calibration and rectification (paper section 2.2).

The paper calibrates the stereo endoscope with OpenCV's chessboard protocol:
corners are detected in image pairs of a chessboard seen from many viewpoints,
each camera is calibrated (intrinsics K, distortion D), the left-to-right
transform (R, T) comes from the views seen by both cameras, and
``cv2.stereoRectify`` gives the rectified rig P1, P2, Q in which the dataset
is published. This package does that with the checks a user needs to trust it:

- :mod:`.corners`: corners by ``cv2.findChessboardCornersSB`` (falling back to
  ``cv2.findChessboardCorners``, then an exhaustive SB search), refined by
  ``cv2.cornerSubPix``; the right image's corner order is matched to the left
  one (detectors may start a symmetric board from a different corner);
- :mod:`.calibrate`: each camera calibrated on every view it sees, outlier
  views dropped (worst first, recalibrating after each drop), k3 kept only
  when the data need it, then R, T with the intrinsics refined jointly, and
  ``cv2.stereoRectify``;
- :mod:`.result`: :class:`StereoCalibration` with per-view RMS (left, right,
  stereo), the rejected views and why, the row error of the detected corners
  after rectification, a text report, and OpenCV FileStorage JSON I/O;
- :mod:`.pairs`: image pairs found by name in a folder;
- :func:`parse_board` (from :mod:`servct_reg.case`, which needs no OpenCV): ``"9x6"`` to
  (9, 6), the one parser of a board size for the case file and the command line.

Rectifying images and points with a calibration is :mod:`servct_reg.rectify`.
"""

from ..case import parse_board
from .calibrate import RATIONAL_MODEL, CalibrationOptions, StereoView, calibrate_stereo
from .corners import ChessboardDetection, detect_chessboard, match_corner_order, refine_corners
from .pairs import (
    IMAGE_SUFFIXES, RECTIFIED_CALIBRATION, ImagePair, calibrate_stereo_folder, find_image_pairs, iter_views, read_image,
    rectify_folder,
)
from .result import RejectedView, StereoCalibration, ViewResult

__all__ = [
    "RATIONAL_MODEL", "CalibrationOptions", "StereoView", "calibrate_stereo", "parse_board",
    "ChessboardDetection", "detect_chessboard", "match_corner_order", "refine_corners",
    "IMAGE_SUFFIXES", "RECTIFIED_CALIBRATION", "ImagePair", "calibrate_stereo_folder", "find_image_pairs",
    "iter_views", "read_image", "rectify_folder",
    "RejectedView", "StereoCalibration", "ViewResult",
]

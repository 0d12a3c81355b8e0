"""A build's inputs, checked before any work, and read once the work starts.

:func:`check_inputs` runs first, on every frame of every case: the marks,
image pairs (readable 8-bit colour PNGs of one size), hand edits and CTs
(complete, with a readable header; a DICOM folder's series complete; edits of
the CT's size) and manual alignments, so that a bad file
in the last frame is reported in seconds, not after the first frames' CT work.
:func:`check_image_sizes` repeats the size check against each case's
calibration as soon as it is known, still before any CT is read.
"""

from __future__ import annotations

import logging

from .. import pngio
from ..cache import StageCache, file_digest
from ..calibration import CalibrationOptions, StereoCalibration, calibrate_stereo_folder
from ..case import Case, FrameInputs
from ..ct.io import volume_corners, volume_size
from ..errors import InputError
from ..manual_alignment import parse_manual_alignments
from ..markups import read_marks
from ..rectify import rectify_pair
from .options import BuildOptions

log = logging.getLogger(__name__)


def _pair_size(inputs: FrameInputs) -> tuple:
    """(width, height) of a frame's image pair; both decoded, of one size."""
    left, right = pngio.read_bgr8(inputs.left), pngio.read_bgr8(inputs.right)
    if left.shape != right.shape:
        raise InputError(inputs.right, f"image is {right.shape[1]}x{right.shape[0]} but the left image "
                                       f"{inputs.left.name} is {left.shape[1]}x{left.shape[0]}")
    return left.shape[1], left.shape[0]


def check_frame_inputs(inputs: FrameInputs, options: BuildOptions, case_path=None) -> tuple:
    """Check one frame's files without any CT work; return its images' (width, height).

    ``case_path`` (the case file) names the frame in errors about what it lists.

    Raises
    ------
    InputError
        Unreadable marks; unreadable, non-colour or differently sized images; an
        incomplete or unreadable CT or edits file, or edits of another size than
        the CT; unparsable manual alignments, or none when they are asked for.
    """
    if inputs.marks is not None:
        read_marks(inputs.marks)
    size = _pair_size(inputs)
    ct_size = volume_size(inputs.ct)
    if inputs.segmentation_edits is not None:
        edits_size = volume_size(inputs.segmentation_edits)
        if edits_size != ct_size:
            raise InputError(inputs.segmentation_edits, f"label map is {edits_size} voxels but the CT "
                                                        f"{inputs.ct.name} is {ct_size}")
    check_manual_alignments(inputs, options, case_path)
    return size


def check_manual_alignments(inputs: FrameInputs, options: BuildOptions, case_path=None) -> None:
    """A frame's manual alignments file, when the case lists one, must parse (whatever
    ``options.alignment``: a bad file named by the case is an error, not ignored); when
    ``options`` use manual alignments the frame must list one.

    The error for a frame listing none names ``case_path`` (the case file) and the
    frame's id, ``<case.toml> [[frames]] id N``, or just the frame when no path is given.
    """
    if inputs.manual_alignments is not None:
        parse_manual_alignments(inputs.manual_alignments)
    elif options.alignment in ("manual", "both"):
        where = f"frame {inputs.id}" if case_path is None else f"{case_path} [[frames]] id {inputs.id}"
        raise InputError(where, "manual alignment asked for but the case lists no manual_alignments")


def check_inputs(cases, options: BuildOptions) -> dict:
    """Check every frame of every case (:func:`check_frame_inputs`) before any work.

    Returns
    -------
    dict
        Per case name, per image kind (``"raw"``, ``"rectified"``), the images'
        (width, height): one per kind, as one calibration serves the case.
    """
    sizes = {}
    for case in cases:
        seen = {}  # image kind -> (size, the first frame of that size)
        for inputs in case.frames:
            size = check_frame_inputs(inputs, options, case.path)
            if inputs.scan_landmarks is not None:
                scan_landmark_pairs(case, inputs)  # both files read, labels matched
            first_size, first = seen.setdefault(inputs.images, (size, inputs))
            if size != first_size:
                raise InputError(inputs.left, f"image is {size[0]}x{size[1]} but frame {first.id}'s "
                                              f"{first.left.name} is {first_size[0]}x{first_size[1]} "
                                              "(one calibration serves the case)")
        sizes[case.name] = {kind: size for kind, (size, _) in seen.items()}
    return sizes


def check_scan_units(case: Case, scan) -> None:
    """Before any CT work: the case's scan against the first frame's CT volume (its
    header's corners), refusing a scan in the wrong units (metres: a factor 1000).

    The range is looser than the per-frame check against the CT surface
    (:func:`~servct_reg.scan.io.check_scan_scale`, [0.2, 5]): the volume holds air
    around the tissue and the scan may see a small part of it. A ``[scan]
    landmarks`` file that no frame pairs (no ``scan_landmarks``) is warned about:
    it is not used.
    """
    from ..scan.io import check_scan_scale

    corners = volume_corners(case.frames[0].ct)
    if corners is not None:
        check_scan_scale(scan, corners, limits=(0.02, 5.0), what=f"the CT volume {case.frames[0].ct.name}")
    if case.scan_landmarks is not None and all(f.scan_landmarks is None for f in case.frames):
        log.warning("%s: [scan] landmarks %s are not used: no frame lists scan_landmarks (the same labels in "
                    "its CT)", case.path, case.scan_landmarks.name)


def scan_landmark_pairs(case: Case, inputs: FrameInputs):
    """The frame's scan landmark pairs ``(scan_points, ct_points)``, or None without them
    (:func:`~servct_reg.scan.register.read_landmark_pairs`)."""
    if inputs.scan_landmarks is None:
        return None
    from ..scan.register import read_landmark_pairs

    return read_landmark_pairs(case.scan_landmarks, inputs.scan_landmarks)


def check_image_sizes(case: Case, sizes: dict, calibration: StereoCalibration) -> None:
    """Raise :class:`InputError` when a case's images are not of its calibration's size.

    ``sizes`` is this case's entry of :func:`check_inputs`. Raw and rectified
    images share the calibration's one size, checked by
    :meth:`~servct_reg.stereo.RectifiedStereo.check_image_size`.
    """
    for inputs in case.frames:
        w, h = sizes[inputs.images]
        calibration.rectified.check_image_size((h, w), inputs.left)


def load_calibration(case: Case, cache: StageCache | None = None) -> StereoCalibration:
    """The case's stereo calibration: read from its file, or computed from its chessboards (paper 2.2).

    Parameters
    ----------
    case : Case
    cache : StageCache, optional
        Reuse the calibration computed before from the same chessboard images
        (their bytes and names), board and square size, and source (stage
        ``"calibration"``). A calibration file is read as it is.

    Returns
    -------
    StereoCalibration
    """
    src = case.calibration
    if src.file is not None:
        return StereoCalibration.read_json(src.file)
    options = CalibrationOptions(board=src.board, square_mm=src.square_mm)
    if cache is None:
        calibration = calibrate_stereo_folder(src.chessboard_dir, options)
    else:
        key = cache.key("calibration", chessboards=file_digest(src.chessboard_dir), options=options)
        calibration = cache.get_or_compute("calibration", key,
                                           lambda: calibrate_stereo_folder(src.chessboard_dir, options))
    log.info("calibration from %s:\n%s", src.chessboard_dir, calibration.report())
    return calibration


def load_scan(case: Case, cache: StageCache | None = None):
    """The case's textured scan (:func:`~servct_reg.scan.io.read_scan`), or None without a ``[scan]``.

    With ``cache``, the mesh read before from the same files' bytes (mesh,
    material library, texture) is reused (stage ``"scan"``); its ``source`` is
    this case's path, wherever the bytes were first read from.
    """
    if case.scan is None:
        return None
    from dataclasses import replace

    from ..scan.io import read_scan, scan_files

    if cache is None:
        return read_scan(case.scan)
    files = scan_files(case.scan)  # a missing material or texture is refused here, as by read_scan
    key = cache.key("scan", kind=case.scan.suffix.lower(), files=[file_digest(p) for p in files])
    scan = cache.get_or_compute("scan", key, lambda: read_scan(case.scan))
    return scan if scan.source == str(case.scan) else replace(scan, source=str(case.scan))


def read_rectified_pair(inputs: FrameInputs, calibration: StereoCalibration):
    """A frame's image pair, rectified with ``calibration`` (or checked, if already rectified)."""
    left = pngio.read_bgr8(inputs.left)
    right = pngio.read_bgr8(inputs.right)
    if inputs.images == "raw":
        return rectify_pair(calibration, left, right, sources=(str(inputs.left), str(inputs.right)))
    calibration.rectified.check_image_size(left.shape, inputs.left)
    calibration.rectified.check_image_size(right.shape, inputs.right)
    return left, right

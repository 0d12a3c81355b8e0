"""Case folder -> SERV-CT dataset: every stage of the paper, frame by frame.

For each frame of a case (docs/case-format.md): read the CT (2.3), segment the
tissue and the endoscope (with the hand edits), extract the tissue surface,
measure the endoscope shaft and tip (2.4), read the marks and form the initial
pose, rectify the stereo pair with the calibration (2.2), align the CT surface
to the stereo view with only the rotations about the left camera and the shift
along the shaft free (2.6, automated and repeated from several starts, or the
user's manual alignments), reject outliers and average the rest (2.7), render
the reference maps (2.8) and write the dataset (2.10), with the per-pixel
uncertainty, overlay images and a report beside the SERV-CT folders. With a
textured scan (docs/scan.md) each frame also registers the scan to its CT
surface, may align with the scan's texture, and gets ``Reference_RGB``.

Modules: :mod:`.options` (:class:`BuildOptions`), :mod:`.inputs` (checks
before any work, calibration, image pairs), :mod:`.geometry` (the CT stage,
shared with ``servct-reg segment``, which writes it with :mod:`.ct_outputs`),
:mod:`.frame` (one frame), :mod:`.scan_stage` (the scan's part of a frame),
:mod:`.extras` (what is written beside the SERV-CT folders), :mod:`.parallel`
(the frames as tasks: in-process or on Dask workers) and :mod:`.run`
(:func:`build_dataset`); manual alignments are read by
:mod:`servct_reg.manual_alignment` and the manifest made by
:mod:`servct_reg.provenance`. The public names are all importable from here.
"""

from ..manual_alignment import parse_manual_alignments, read_manual_alignments
from ..provenance import manifest
from .ct_outputs import write_ct_stage
from .extras import OVERLAY_DIR, SCAN_DIR, UNCERTAINTY_DIR
from .frame import FrameResult, build_frame
from .geometry import CTStage, FrameGeometry, ct_stage, frame_geometry
from .inputs import (
    check_frame_inputs,
    check_image_sizes,
    check_inputs,
    check_manual_alignments,
    load_calibration,
    read_rectified_pair,
    scan_landmark_pairs,
)
from .options import BuildOptions, case_options
from .parallel import ExecutionOptions, FrameFailed, FrameTask, pinned_threads, run_frames
from .run import BuildResult, CaseResult, build_dataset
from .scan_stage import ScanStage, TextureDecision, decide_texture, scan_stage

__all__ = [
    "BuildOptions", "BuildResult", "CTStage", "CaseResult", "FrameGeometry", "FrameResult", "OVERLAY_DIR",
    "UNCERTAINTY_DIR", "build_dataset", "build_frame", "case_options", "check_frame_inputs", "check_image_sizes",
    "check_inputs", "check_manual_alignments", "ct_stage", "frame_geometry", "load_calibration", "manifest",
    "parse_manual_alignments", "read_manual_alignments", "read_rectified_pair", "write_ct_stage",
    "SCAN_DIR", "ScanStage", "ExecutionOptions", "FrameFailed", "FrameTask", "pinned_threads", "run_frames",
    "TextureDecision", "decide_texture", "scan_landmark_pairs", "scan_stage",
]

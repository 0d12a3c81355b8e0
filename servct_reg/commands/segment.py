"""``servct-reg segment CT --out DIR``: masks, surface mesh and endoscope geometry of one CT.

The CT stage of ``servct-reg build`` (:func:`servct_reg.pipeline.ct_stage`) on one
scan. Only argparse at import time: the library is imported when the command runs,
and unset arguments keep the library options' defaults (the help text quotes them).
"""

from __future__ import annotations

NAME = "segment"
HELP = "segment a CT (tissue, endoscope), mesh the tissue surface and measure the endoscope tip"


def add_arguments(p):
    p.add_argument("ct", help="CT volume (NIfTI, NRRD, MHA) or DICOM series folder")
    p.add_argument("--out", required=True, help="output folder (refused if it exists, unless --force)")
    p.add_argument("--edits", help="hand-edited label map in the CT's geometry (1 add, 2 remove)")
    p.add_argument("--tissue-threshold", type=float, help="tissue above this HU (default -700)")
    p.add_argument("--endoscope-threshold", type=float, help="endoscope at/above this HU (default 2885)")
    p.add_argument("--endoscope-margin", type=float, help="mm around the endoscope removed from tissue (default 2)")
    p.add_argument("--target-triangles", type=int, help="decimate to this many (0: no decimation; default 200000)")
    p.add_argument("--step", type=int, choices=(1, 2), help="marching-cubes grid step (default 2)")
    p.add_argument("--mesh-format", choices=("ply", "stl", "obj"), default="ply")
    p.add_argument("--marks",
                   help="marks file: its left camera tells the tip end; marks are checked against the tip")
    p.add_argument("--scope-angle", type=float,
                   help="expected tip bevel, 0 to 89 degrees (0 or 30 for the usual scopes; 0 forces a flat face)")
    p.add_argument("--shaft-diameter", type=float,
                   help="the endoscope's known diameter in mm: corrects the tip face for the CT's metal blur")
    p.add_argument("--propose-marks", type=float, metavar="BASELINE_MM",
                   help="also write proposed_marks.mrk.json for this baseline")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")


def _given(**values) -> dict:
    """The arguments the user set (None: keep the options' default)."""
    return {k: v for k, v in values.items() if v is not None}


def options_from_args(args) -> dict:
    """The segmentation, surface and endoscope options the arguments ask for
    (keyword arguments of :func:`~servct_reg.pipeline.ct_stage`)."""
    from ..ct.endoscope import EndoscopeOptions
    from ..ct.segment import SegmentationOptions
    from ..ct.surface import SurfaceOptions
    from ..errors import InputError

    if args.target_triangles is not None and args.target_triangles < 0:
        raise InputError("--target-triangles", "must be >= 0")
    triangles = {} if args.target_triangles is None else {"target_triangles": args.target_triangles or None}
    return {
        "segmentation": SegmentationOptions(**_given(
            tissue_threshold_hu=args.tissue_threshold, endoscope_threshold_hu=args.endoscope_threshold,
            endoscope_margin_mm=args.endoscope_margin)),
        "surface": SurfaceOptions(**_given(step_size=args.step), **triangles),
        "endoscope": EndoscopeOptions(**_given(scope_angle_deg=args.scope_angle,
                                               shaft_diameter_mm=args.shaft_diameter)),
    }


def run(args) -> int:
    import logging

    from ..outputs import prepare_output
    from ..pipeline import ct_stage, write_ct_stage

    inputs = [p for p in (args.ct, args.edits, args.marks) if p is not None]
    prepare_output(args.out, inputs=inputs, force=args.force)
    stage = ct_stage(args.ct, args.edits, args.marks, **options_from_args(args))
    # The path as given, like every command: the written place is the one checked.
    write_ct_stage(stage, args.out, args.mesh_format, args.propose_marks, force=args.force, inputs=inputs)
    logging.getLogger(__name__).info("wrote %s", args.out)
    return 0

"""``servct-reg segment CT --out DIR``: masks, surface mesh and endoscope geometry of one CT."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from ..ct import endoscope as endo
from ..ct.io import read_ct, write_volume
from ..ct.segment import SegmentationOptions, read_edits, segment
from ..ct.surface import SurfaceOptions, surface_from_segmentation
from ..errors import InputError
from ..jsonio import to_jsonable
from ..outputs import atomic_dir, refuse_existing

NAME = "segment"
HELP = "segment a CT (tissue, endoscope), mesh the tissue surface and measure the endoscope tip"

log = logging.getLogger(__name__)


def add_arguments(p):
    p.add_argument("ct", help="CT volume (NIfTI, NRRD, MHA) or DICOM series folder")
    p.add_argument("--out", required=True, help="output folder (refused if it exists, unless --force)")
    p.add_argument("--edits", help="hand-edited label map in the CT's geometry (1 add, 2 remove)")
    p.add_argument("--tissue-threshold", type=float, default=-700.0, help="tissue above this HU (default -700)")
    p.add_argument("--endoscope-threshold", type=float, default=2885.0, help="endoscope at/above this (default 2885)")
    p.add_argument("--endoscope-margin", type=float, default=2.0, help="mm around the endoscope removed from tissue (default 2)")
    p.add_argument("--target-triangles", type=int, default=200_000, help="decimate to this many (0: no decimation)")
    p.add_argument("--step", type=int, choices=(1, 2), default=2, help="marching-cubes grid step (default 2)")
    p.add_argument("--mesh-format", choices=("ply", "stl", "obj"), default="ply")
    p.add_argument("--marks", help="marks file: its left camera tells the tip end; marks are checked against the tip")
    p.add_argument("--scope-angle", type=float, help="0 or 30: expected tip bevel (0 forces a flat face)")
    p.add_argument(
        "--propose-marks", type=float, metavar="BASELINE_MM", help="also write proposed_marks.mrk.json for this baseline"
    )
    p.add_argument("--force", action="store_true", help="replace an existing output folder")


def run(args) -> int:
    from .. import initial_pose, markups

    out = refuse_existing(args.out, args.force)
    if args.target_triangles < 0:
        raise InputError("--target-triangles", "must be >= 0")
    ct = read_ct(args.ct)
    edits = read_edits(args.edits, ct) if args.edits else None
    marks = markups.read_marks(args.marks).check_inside(ct) if args.marks else None

    seg_options = SegmentationOptions(
        tissue_threshold_hu=args.tissue_threshold,
        endoscope_threshold_hu=args.endoscope_threshold,
        endoscope_margin_mm=args.endoscope_margin,
    )
    seg = segment(ct, seg_options, edits)
    surface = surface_from_segmentation(
        ct, seg, SurfaceOptions(step_size=args.step, target_triangles=args.target_triangles or None)
    )
    geometry = endo.locate_endoscope(
        ct,
        seg.endoscope,
        seg.tissue,
        endo.EndoscopeOptions(
            tip_near_mm=None if marks is None else tuple(marks.left_camera), scope_angle_deg=args.scope_angle
        ),
    )
    report = {
        "ct": str(args.ct),
        "ct_size": list(ct.size),
        "ct_spacing_mm": ct.spacing.tolist(),
        "edits": args.edits,
        "segmentation": seg.summary(),
        # Timings go to the log, not the file: same inputs, same bytes.
        "surface": {k: v for k, v in surface.summary().items() if k != "seconds"},
        "endoscope": geometry.to_dict(),
    }
    if marks is not None:
        report["marks"] = {"file": str(args.marks), **initial_pose.marks_on_tip(marks, geometry)}

    with atomic_dir(out, force=args.force) as tmp:
        write_volume(seg.tissue, ct, tmp / "tissue.nii.gz")
        write_volume(seg.endoscope, ct, tmp / "endoscope.nii.gz")
        surface.write(tmp / f"surface.{args.mesh_format}")
        geometry.write_json(tmp / "endoscope.json")
        if args.propose_marks is not None:
            proposal = initial_pose.propose_marks(geometry, args.propose_marks, source=str(out / "proposed_marks"))
            markups.write_marks(tmp / "proposed_marks.mrk.json", proposal)
        (tmp / "segmentation.json").write_text(json.dumps(to_jsonable(report), indent=2) + "\n", encoding="utf-8")
    log.info("wrote %s", Path(out))
    return 0



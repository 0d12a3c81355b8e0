"""What ``servct-reg segment`` writes for one CT stage (docs/ct.md)."""

from __future__ import annotations

import json
from pathlib import Path

from ..ct.io import write_volume
from ..initial_pose import propose_marks
from ..jsonio import to_jsonable
from ..markups import write_marks
from ..outputs import atomic_dir
from .geometry import CTStage


def write_ct_stage(stage: CTStage, out, mesh_format: str = "ply", propose_baseline_mm: float | None = None,
                   force: bool = False, inputs=()) -> Path:
    """Write a CT stage's masks, surface, endoscope geometry and figures into a new folder.

    Parameters
    ----------
    stage : CTStage
    out : path
        Folder to create (whole or not at all; refused if it exists, unless ``force``).
    mesh_format : {"ply", "stl", "obj"}
    propose_baseline_mm : float, optional
        Also write ``proposed_marks.mrk.json``: camera marks on the tip face this far apart.
    force : bool
    inputs : iterable of path, optional
        The CT, edits and marks the stage was made from: ``out`` equal to, inside
        or containing one of them is refused, ``force`` or not.

    Returns
    -------
    Path
        ``out``, holding ``tissue.nii.gz``, ``endoscope.nii.gz`` (uint8 masks in the CT's
        geometry), ``surface.<mesh_format>``, ``endoscope.json``, ``segmentation.json``
        (:meth:`CTStage.summary`) and the proposed marks if asked for.
    """
    out = Path(out)
    with atomic_dir(out, force=force, inputs=inputs) as tmp:
        write_volume(stage.segmentation.tissue, stage.ct, tmp / "tissue.nii.gz")
        write_volume(stage.segmentation.endoscope, stage.ct, tmp / "endoscope.nii.gz")
        stage.surface.write(tmp / f"surface.{mesh_format}")
        stage.endoscope.write_json(tmp / "endoscope.json")
        if propose_baseline_mm is not None:
            proposal = propose_marks(stage.endoscope, propose_baseline_mm, source=str(out / "proposed_marks"))
            write_marks(tmp / "proposed_marks.mrk.json", proposal)
        text = json.dumps(to_jsonable(stage.summary()), indent=2) + "\n"
        (tmp / "segmentation.json").write_text(text, encoding="utf-8")
    return out

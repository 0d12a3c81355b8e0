"""Manual alignments of a frame from JSON (paper section 2.7; docs/case-format.md).

The paper aligned each frame by hand six times and averaged the alignments.
A case may list such alignments per frame: a JSON object
``{"alignments": [...]}`` whose entries are either ``{"cam_from_ct": 4x4}``
(rectified-left camera from CT) or ``{"rotation_deg": [rx, ry, rz],
"shift_mm": s}`` relative to the initial pose from the marks (the
parameters of :class:`~servct_reg.pose.ConstrainedPose`).

Reading is split in two so that a bad file is reported before any CT work:
:func:`parse_manual_alignments` checks the file alone, and
:func:`read_manual_alignments` turns its entries into poses once the frame's
constrained pose is known.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import frames
from .errors import InputError
from .jsonio import read_json
from .pose import ConstrainedPose


def _entry(item, where):
    """One entry as a checked 4x4 pose, or as (rotation in radians, shift in mm)."""
    if isinstance(item, dict) and "cam_from_ct" in item:
        return frames.validate_rigid(item["cam_from_ct"], where)
    if isinstance(item, dict) and "rotation_deg" in item:
        try:
            rot = np.deg2rad(np.asarray(item["rotation_deg"], dtype=np.float64).reshape(3))
            shift = float(item.get("shift_mm", 0.0))
        except (TypeError, ValueError):
            raise InputError(where, "rotation_deg must be three numbers and shift_mm a number") from None
        if not np.all(np.isfinite(rot)) or not np.isfinite(shift):
            raise InputError(where, "non-finite parameters")
        return rot, shift
    raise InputError(where, "needs cam_from_ct, or rotation_deg and shift_mm")


def parse_manual_alignments(path) -> list:
    """Check a manual alignment file without the frame's CT.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    list
        Per entry, a (4, 4) ``cam_from_ct`` array or a ``(rotation_rad (3,), shift_mm)`` pair.

    Raises
    ------
    InputError
        Unreadable JSON, no ``alignments`` list, or an entry that is neither form
        (naming the entry: ``FILE alignment #N``).
    """
    path = Path(path)
    doc = read_json(path)
    items = doc.get("alignments") if isinstance(doc, dict) else None
    if not isinstance(items, list) or not items:
        raise InputError(path, 'expected {"alignments": [...]} with at least one entry')
    return [_entry(item, f"{path} alignment #{i + 1}") for i, item in enumerate(items)]


def read_manual_alignments(path, pose: ConstrainedPose) -> list:
    """Manual alignments as rectified-left ``cam_from_ct`` (paper 2.7).

    Parameters
    ----------
    path : str or os.PathLike
        The JSON file (see the module docstring).
    pose : ConstrainedPose
        The frame's constrained pose: relative entries are its parameters.

    Returns
    -------
    list of (4, 4) ndarray
    """
    return [entry if isinstance(entry, np.ndarray) else pose.cam_from_ct(np.r_[entry[0], entry[1]])
            for entry in parse_manual_alignments(path)]

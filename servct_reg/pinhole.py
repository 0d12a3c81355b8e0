"""The effective pinhole offset of the endoscope: the file a case can name (paper 2.5).

The effective pinholes of the endoscope's optics lie a few millimetres inside the
shaft, behind the tip face the CT shows. The calibration check (``calibration-check``)
measures that depth on a chessboard scanned with the endoscope and writes it to a
small JSON file::

    {"pinhole_offset_mm": 3.05, "pinhole_offset_std_mm": 0.04, "rule": "tip", ...}

``pinhole_offset_mm`` is the constrained pose's axial shift ``s`` in the "tip"
camera-centre rule (:class:`~servct_reg.pose.ConstrainedPose`: left centre
``tip - (b/2) x - s a``, the distance of the pinholes behind the measured tip face
along the shaft). A case names the file with ``pinhole_offset = "file.json"``
(docs/case-format.md) and ``servct-reg build`` starts the shift there or holds it
(docs/alignment.md). This module defines the format; servct_reg never imports the
calibration check that writes it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from .errors import InputError
from .jsonio import read_json

#: The camera-centre rule the offset is defined against.
RULE = "tip"
#: Offsets beyond this (mm, either way) cannot be the pinholes of an endoscope's optics.
MAX_OFFSET_MM = 20.0


@dataclass(frozen=True)
class PinholeOffset:
    """A measured pinhole offset.

    Attributes
    ----------
    offset_mm : float
        Depth of the effective pinholes behind the measured tip face, along the
        shaft (the "tip" rule's axial shift).
    std_mm : float or None
        Its standard uncertainty, when the file gives one.
    rule : str
        Always ``"tip"``.
    source : str
        The file it was read from.
    """

    offset_mm: float
    std_mm: float | None
    rule: str
    source: str


def pinhole_offset_document(offset_mm: float, std_mm: float | None = None, **provenance) -> dict:
    """The JSON content of a pinhole offset file (what :func:`read_pinhole_offset` reads).

    Parameters
    ----------
    offset_mm : float
    std_mm : float, optional
    **provenance
        Further keys (how it was measured, from which files); written as given.

    Returns
    -------
    dict
    """
    _check_offset(offset_mm, "pinhole_offset_mm")
    doc = {"pinhole_offset_mm": float(offset_mm)}
    if std_mm is not None:
        _check_std(std_mm, "pinhole_offset_std_mm")
        doc["pinhole_offset_std_mm"] = float(std_mm)
    doc["rule"] = RULE
    doc["meaning"] = ("depth (mm) of the effective pinholes behind the tip face measured in the CT, along the "
                      "shaft: the constrained pose's axial shift in the 'tip' camera-centre rule")
    for key in provenance:
        if key in doc:
            raise InputError("pinhole offset", f"provenance key {key!r} clashes with the file's own")
    doc.update(provenance)
    return doc


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_offset(value, source):
    if not _finite(value) or abs(value) > MAX_OFFSET_MM:
        raise InputError(source, f"pinhole_offset_mm must be a number within +-{MAX_OFFSET_MM:g} mm, got {value!r}")


def _check_std(value, source):
    if not _finite(value) or value < 0:
        raise InputError(source, f"pinhole_offset_std_mm must be a non-negative number, got {value!r}")


def read_pinhole_offset(path) -> PinholeOffset:
    """Read a pinhole offset file (paper 2.5; the format of :func:`pinhole_offset_document`).

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    PinholeOffset

    Raises
    ------
    InputError
        Unreadable or malformed JSON; ``pinhole_offset_mm`` missing, not a finite
        number or beyond +-20 mm; a negative or non-numeric uncertainty; a ``rule``
        other than ``"tip"`` (the offset is defined against the measured tip face).
    """
    path = Path(path)
    doc = read_json(path)
    if not isinstance(doc, dict) or "pinhole_offset_mm" not in doc:
        raise InputError(path, "needs pinhole_offset_mm (a JSON object, as calibration-check writes it)")
    rule = doc.get("rule", RULE)
    if rule != RULE:
        raise InputError(path, f"rule must be {RULE!r} (the offset is counted from the measured tip face), "
                               f"got {rule!r}")
    _check_offset(doc["pinhole_offset_mm"], str(path))
    std = doc.get("pinhole_offset_std_mm")
    if std is not None:
        _check_std(std, str(path))
        std = float(std)
    return PinholeOffset(float(doc["pinhole_offset_mm"]), std, RULE, str(path))

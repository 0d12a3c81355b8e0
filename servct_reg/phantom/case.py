"""Writing the phantom's ``case.toml`` (docs/case-format.md).

The phantom's case folder is laid out exactly as a user's would be, and
:func:`servct_reg.case.read_case` reads it like any other.
"""

from __future__ import annotations

import json

from ..outputs import atomic_file


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    # JSON string escaping is valid TOML basic-string escaping.
    return json.dumps(str(value))


def case_toml(name: str, experiment: int, scope_angle_deg: float, calibration: dict, frames: list,
              scan: str | None = None, endoscope_diameter_mm: float | None = None) -> str:
    """The text of a ``case.toml``.

    Parameters
    ----------
    name : str
        Experiment folder name ("Experiment_1").
    experiment : int
    scope_angle_deg : float
    calibration : dict
        ``{"chessboard_dir": ..., "board": "9x6", "square_mm": 2.5}`` or ``{"file": ...}``.
    frames : list of dict
        Each with id, ct, left, right, images and optional marks,
        segmentation_edits, manual_alignments (paths relative to the case file).
    scan : str, optional
        Path of a textured scan mesh.
    endoscope_diameter_mm : float, optional
        The shaft diameter, as a user knows it from the endoscope's specification.
    """
    lines = [
        "# Written by servct-reg phantom: a digital-twin case (docs/case-format.md).",
        f"name = {_toml_value(name)}",
        f"experiment = {int(experiment)}",
        f"scope_angle_deg = {_toml_value(float(scope_angle_deg))}",
    ]
    if endoscope_diameter_mm is not None:
        lines.append(f"endoscope_diameter_mm = {_toml_value(float(endoscope_diameter_mm))}")
    lines += [
        "",
        "[calibration]",
    ]
    lines += [f"{key} = {_toml_value(value)}" for key, value in calibration.items()]
    if scan is not None:
        lines += ["", "[scan]", f"mesh = {_toml_value(scan)}"]
    order = ("id", "ct", "left", "right", "images", "marks", "segmentation_edits", "manual_alignments")
    for frame in frames:
        lines += ["", "[[frames]]"]
        lines += [f"{key} = {_toml_value(frame[key])}" for key in order if key in frame]
    return "\n".join(lines) + "\n"


def write_case_toml(path, text: str) -> None:
    with atomic_file(path, force=True) as tmp:
        tmp.write_text(text, encoding="utf-8")

"""Reading a calibration check's ``CHECK.toml`` (docs/calibration_check.md, "Running the check").

One file names everything the check of paper 2.5 reads: the calibration object's CT
(with the endoscope in view), the folder of photographs, the endoscope's stereo pair of
the board, the stereo calibration (the same ``[calibration]`` table as a case's
``case.toml``), the marks clicked in the CT, the board's geometry and the beads.
Paths are relative to the file. Everything is checked here, before any work: a missing
file, an unknown (misspelled) key, a value outside the documented set. The unknown-key
check, the ``[calibration]`` table and the board parser are ``servct_reg.case``'s.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

from servct_reg.case import (CalibrationSource, input_path, parse_board,
                             read_calibration_table, read_endoscope_keys, read_toml, refuse_unknown_keys)
from servct_reg.errors import InputError

from .object import Bead, CalibrationObject

#: The keys each table of ``CHECK.toml`` may hold.
TOP_KEYS = ("name", "experiment", "scope_angle_deg", "endoscope_diameter_mm", "ct", "photos", "marks",
            "calibration", "endoscope", "board", "beads")
ENDOSCOPE_KEYS = ("left", "right")
BOARD_KEYS = ("corners", "square_mm", "plate_mm", "plate_origin_mm")
BEAD_KEYS = ("name", "rgb", "diameter_mm", "centre_mm")
CALIBRATION_KEYS = ("file", "chessboard_dir", "board", "square_mm")

#: Image suffixes taken from the photo folder (case-insensitive).
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")

#: Landmark registration needs at least three non-collinear beads.
MIN_BEADS = 3


@dataclass(frozen=True)
class CheckSpec:
    """A calibration check's inputs, checked and resolved.

    Attributes
    ----------
    path : pathlib.Path
        The CHECK.toml itself.
    name : str
    experiment : int
        The experiment whose endoscope and rig this is (a label in the report).
    ct : pathlib.Path
        The object's CT with the endoscope in view.
    photos : pathlib.Path
        The folder of photographs; ``photo_files`` lists them (sorted by name).
    marks : pathlib.Path
        ``left_camera``, ``right_camera`` and ``target`` marks in that CT (as a case's).
    calibration : servct_reg.case.CalibrationSource
    left, right : pathlib.Path
        The endoscope's raw pair of the board (rectified here with the calibration).
    object : CalibrationObject
        Board, square, plate and beads; a bead's ``centre_mm`` is its design position
        when given, else NaN (the photogrammetry measures it).
    scope_angle_deg, endoscope_diameter_mm : float or None
        As in ``case.toml``.
    """

    path: Path
    name: str
    experiment: int
    ct: Path
    photos: Path
    marks: Path
    calibration: CalibrationSource
    left: Path
    right: Path
    object: CalibrationObject
    scope_angle_deg: float | None = None
    endoscope_diameter_mm: float | None = None

    @property
    def folder(self) -> Path:
        return self.path.parent

    @property
    def n_beads(self) -> int:
        return len(self.object.beads)

    @property
    def photo_files(self) -> list:
        return sorted(p for p in self.photos.iterdir()
                      if p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES and not p.name.startswith("."))

    def inputs(self) -> list:
        """Every file or folder the check reads (an output may be none of them, nor inside one)."""
        cal = self.calibration
        return [self.path, self.ct, self.photos, self.marks, self.left, self.right,
                cal.file if cal.file is not None else cal.chessboard_dir]


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _numbers(value, n, where, what, positive=False) -> tuple:
    if not (isinstance(value, list) and len(value) == n and all(_finite(v) for v in value)) \
            or (positive and min(value) <= 0):
        kind = "positive numbers" if positive else "numbers"
        raise InputError(where, f"{what} must be a list of {n} {kind}, got {value!r}")
    return tuple(float(v) for v in value)


def _table(doc, key, src) -> dict:
    value = doc.get(key)
    if not isinstance(value, dict):
        raise InputError(src, f"missing [{key}] table")
    return value


def _refuse_unknown(doc, text, src) -> None:
    checks = [((), "the top level", doc, TOP_KEYS)]
    for name, known in (("calibration", CALIBRATION_KEYS), ("endoscope", ENDOSCOPE_KEYS), ("board", BOARD_KEYS)):
        if isinstance(doc.get(name), dict):
            checks.append(((name,), f"[{name}]", doc[name], known))
    if isinstance(doc.get("beads"), list):
        checks += [(("beads", i), f"[[beads]] #{i + 1}", b, BEAD_KEYS)
                   for i, b in enumerate(doc["beads"]) if isinstance(b, dict)]
    refuse_unknown_keys(text, src, checks)


def _beads(raw, src) -> tuple:
    if not isinstance(raw, list) or not raw:
        raise InputError(src, "no [[beads]] listed (one table per bead: name, rgb, diameter_mm)")
    if len(raw) < MIN_BEADS:
        raise InputError(src, f"{len(raw)} [[beads]] listed; the landmark registration needs at least {MIN_BEADS}")
    beads = []
    for i, b in enumerate(raw):
        where = f"{src} [[beads]] #{i + 1}"
        if not isinstance(b, dict):
            raise InputError(where, "must be a table")
        name = b.get("name")
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_-]*", name):
            raise InputError(where, f"name must be a word such as red, got {name!r}")
        rgb = b.get("rgb")
        if not (isinstance(rgb, list) and len(rgb) == 3
                and all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 255 for v in rgb)):
            raise InputError(where, f"rgb must be three integers 0-255, got {rgb!r}")
        diameter = b.get("diameter_mm")
        if not (_finite(diameter) and diameter > 0):
            raise InputError(where, f"diameter_mm must be a positive number, got {diameter!r}")
        centre = _numbers(b["centre_mm"], 3, where, "centre_mm") if "centre_mm" in b else (math.nan,) * 3
        beads.append(Bead(name=name, rgb=tuple(rgb), centre_mm=centre, diameter_mm=float(diameter)))
    names = [b.name for b in beads]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(src, f"bead names must be distinct; repeated: {', '.join(dup)}")
    return tuple(beads)


def _board(table, beads, src) -> CalibrationObject:
    where = f"{src} [board]"
    for key in ("corners", "square_mm"):
        if key not in table:
            raise InputError(where, f"missing {key}")
    square = table["square_mm"]
    if not (_finite(square) and square > 0):
        raise InputError(where, f"square_mm must be a positive number, got {square!r}")
    extra = {}
    if "plate_mm" in table:
        extra["plate_mm"] = _numbers(table["plate_mm"], 3, where, "plate_mm", positive=True)
    if "plate_origin_mm" in table:
        extra["plate_origin_mm"] = _numbers(table["plate_origin_mm"], 2, where, "plate_origin_mm")
    return CalibrationObject(board=parse_board(table["corners"], where), square_mm=float(square),
                             beads=beads, **extra)


def read_check(path) -> CheckSpec:
    """Read and check ``CHECK.toml``.

    Parameters
    ----------
    path : str or os.PathLike
        The check file (docs/calibration_check.md, "Running the check").

    Returns
    -------
    CheckSpec
        Paths resolved against the file's folder.

    Raises
    ------
    InputError
        Unreadable TOML; an unknown key (named with its table, its line and the closest
        known key); a missing key or table; a value outside the documented set; fewer
        than three beads; a named file or folder that does not exist; a photo folder
        without photos.
    """
    doc, text, src = read_toml(path, "check file")
    path = Path(src)
    base = path.parent
    _refuse_unknown(doc, text, src)

    name = doc.get("name", path.stem)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name):
        raise InputError(src, f"name must be a folder-safe string such as check_1, got {name!r}")
    experiment, angle, diameter = read_endoscope_keys(doc, src)

    for key in ("ct", "photos", "marks"):
        if key not in doc:
            raise InputError(src, f"missing {key}")
    ct = input_path(base, doc["ct"], src, "ct")
    photos = input_path(base, doc["photos"], src, "photo folder")
    if not photos.is_dir():
        raise InputError(src, f"photos must name a folder of photographs, got the file {doc['photos']}")
    marks = input_path(base, doc["marks"], src, "marks")
    calibration = read_calibration_table(doc.get("calibration"), base, src)

    endo = _table(doc, "endoscope", src)
    for key in ("left", "right"):
        if key not in endo:
            raise InputError(f"{src} [endoscope]", f"missing {key}")
    left = input_path(base, endo["left"], f"{src} [endoscope]", "left")
    right = input_path(base, endo["right"], f"{src} [endoscope]", "right")

    obj = _board(_table(doc, "board", src), _beads(doc.get("beads"), src), src)
    spec = CheckSpec(path=path, name=name, experiment=experiment, ct=ct, photos=photos, marks=marks,
                     calibration=calibration, left=left, right=right, object=obj,
                     scope_angle_deg=None if angle is None else float(angle),
                     endoscope_diameter_mm=None if diameter is None else float(diameter))
    if not spec.photo_files:
        raise InputError(photos, f"no photographs ({', '.join(PHOTO_SUFFIXES)}) in the photo folder")
    return spec


def format_check(spec_like: dict) -> str:
    """A CHECK.toml's text from a plain description (what a phantom or a user script writes).

    Parameters
    ----------
    spec_like : dict
        ``name``, ``experiment``, optional ``scope_angle_deg`` / ``endoscope_diameter_mm``,
        ``ct``, ``photos``, ``marks`` (paths relative to the file), ``calibration``
        (``{"file": ...}``), ``endoscope`` (``{"left": ..., "right": ...}``),
        ``board`` (``{"corners": "9x6", "square_mm": ..., ...}``) and ``beads`` (a list
        of ``{"name", "rgb", "diameter_mm"[, "centre_mm"]}``).

    Returns
    -------
    str
        TOML that :func:`read_check` reads back to the same values.
    """
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, float):
            return repr(round(v, 6))
        return str(int(v))

    lines = [f"{k} = {value(spec_like[k])}" for k in TOP_KEYS
             if k in spec_like and k not in ("calibration", "endoscope", "board", "beads")]
    for table in ("calibration", "endoscope", "board"):
        if table in spec_like:
            lines += ["", f"[{table}]"] + [f"{k} = {value(v)}" for k, v in spec_like[table].items()]
    for bead in spec_like.get("beads", ()):
        lines += ["", "[[beads]]"] + [f"{k} = {value(v)}" for k, v in bead.items()]
    return "\n".join(lines) + "\n"

"""Marked points: 3D Slicer markups (``.mrk.json``, ``.fcsv``) and plain JSON (paper section 2.4).

A frame's marks are three labelled points in CT coordinates: ``left_camera``
and ``right_camera``, clicked on the endoscope's tip face, and ``target``,
roughly along the viewing direction. The toolkit works in LPS millimetres (the
CT frame); 3D Slicer may save RAS, which is LPS with x and y negated.

Formats read:

- ``.mrk.json`` (Slicer 4.11+): ``{"@schema": ..., "markups": [{"type": "Fiducial",
  "coordinateSystem": "LPS" | "RAS", "coordinateUnits": "mm", "controlPoints":
  [{"label": ..., "position": [x, y, z], "positionStatus": "defined"}, ...]}]}``;
  points whose position is not ``defined`` are skipped.
- ``.fcsv``: ``# CoordinateSystem = LPS | RAS | 0 (RAS) | 1 (LPS)`` (no such line:
  RAS, as in old files), ``# columns = id,x,y,z,...,label,...``, one point a row.
- plain JSON: ``{"left_camera": [x, y, z], "right_camera": [...], "target": [...]}``
  in LPS mm (an optional ``"coordinate_system": "RAS"`` is honoured).

Labels are compared case-insensitively with spaces and hyphens read as
underscores, so "Left camera" is ``left_camera``.
"""

from __future__ import annotations

import csv
import io
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .outputs import atomic_file

LABELS = ("left_camera", "right_camera", "target")
SLICER_SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/"
    "markups-schema-v1.0.3.json#"
)
FCSV_COLUMNS = ("id", "x", "y", "z", "ow", "ox", "oy", "oz", "vis", "sel", "lock", "label", "desc", "associatedNodeID")
_RAS_TO_LPS = np.array([-1.0, -1.0, 1.0])


def normalise_label(label: str) -> str:
    return re.sub(r"[\s\-]+", "_", str(label).strip().lower())


@dataclass(frozen=True, eq=False)
class Marks:
    """The three marks of a frame, LPS millimetres.

    Attributes
    ----------
    left_camera, right_camera, target : (3,) ndarray of float64
    source : str
        The file they came from (for messages).
    proposed : bool
        True when computed from the endoscope geometry rather than marked by hand.
    """

    left_camera: np.ndarray
    right_camera: np.ndarray
    target: np.ndarray
    source: str = "marks"
    proposed: bool = False

    def __post_init__(self):
        for name in LABELS:
            v = np.asarray(getattr(self, name), dtype=np.float64).reshape(3)
            if not np.all(np.isfinite(v)):
                raise InputError(self.source, f"{name} is not finite")
            object.__setattr__(self, name, v)

    def points(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in LABELS}

    def check_inside(self, ct) -> Marks:
        """Raise :class:`InputError` when a mark lies outside ``ct`` (a :class:`~servct_reg.ct.io.CTVolume`)."""
        for name, p in self.points().items():
            if not ct.contains(p):
                raise InputError(
                    self.source,
                    f"{name} {np.round(p, 2).tolist()} mm (LPS) lies outside the CT volume {ct.source}; "
                    "are the marks for this scan, and in the right coordinate system?",
                )
        return self


def _point(value, where, source) -> np.ndarray:
    try:
        p = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(source, f"{where}: position is not numeric") from None
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise InputError(source, f"{where}: position must be three finite numbers, got {value!r}")
    return p


def _add(points: dict, label, p, source):
    key = normalise_label(label)
    if not key:
        return
    if key in points:
        raise InputError(source, f"label {label!r} appears more than once")
    points[key] = p


def _system_to_lps(system, source) -> np.ndarray:
    s = str(system).strip().upper()
    if s in ("LPS", "1"):
        return np.ones(3)
    if s in ("RAS", "0"):
        return _RAS_TO_LPS
    raise InputError(source, f"unsupported coordinate system {system!r} (LPS or RAS)")


def _read_slicer_json(doc, source) -> dict[str, np.ndarray]:
    markups = doc.get("markups")
    if not isinstance(markups, list):
        raise InputError(source, "'markups' must be a list")
    points: dict[str, np.ndarray] = {}
    for m, markup in enumerate(markups):
        if not isinstance(markup, dict):
            raise InputError(source, f"markups[{m}] is not an object")
        sign = _system_to_lps(markup.get("coordinateSystem", "LPS"), source)
        units = markup.get("coordinateUnits", "mm")
        units = units[0] if isinstance(units, list) and units else units
        scale = {"mm": 1.0, "um": 1e-3}.get(str(units))
        if scale is None:
            raise InputError(source, f"unsupported coordinate units {units!r} (mm or um)")
        for k, cp in enumerate(markup.get("controlPoints") or []):
            if not isinstance(cp, dict) or cp.get("positionStatus", "defined") != "defined":
                continue
            label = cp.get("label", "")
            p = _point(cp.get("position"), f"control point {label or k!r}", source)
            _add(points, label, p * scale * sign, source)
    return points


def _read_plain_json(doc, source) -> dict[str, np.ndarray]:
    sign = _system_to_lps(doc.get("coordinate_system", "LPS"), source)
    points: dict[str, np.ndarray] = {}
    for label, value in doc.items():
        if label == "coordinate_system":
            continue
        _add(points, label, _point(value, label, source) * sign, source)
    return points


def _read_fcsv(text, source) -> dict[str, np.ndarray]:
    sign = _RAS_TO_LPS  # files from before the CoordinateSystem header are RAS
    columns = list(FCSV_COLUMNS)
    rows = []
    for line in text.splitlines():
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            key, _, value = stripped[1:].partition("=")
            key = key.strip().lower()
            if key == "coordinatesystem":
                sign = _system_to_lps(value, source)
            elif key == "columns":
                columns = [c.strip() for c in value.split(",")]
            continue
        rows.append(line)
    try:
        ix, iy, iz = (columns.index(c) for c in ("x", "y", "z"))
    except ValueError:
        raise InputError(source, "the columns line has no x, y, z") from None
    il = columns.index("label") if "label" in columns else None
    points: dict[str, np.ndarray] = {}
    for n, row in enumerate(csv.reader(io.StringIO("\n".join(rows)))):
        if len(row) <= max(ix, iy, iz):
            raise InputError(source, f"point row {n + 1} has {len(row)} fields")
        label = row[il] if il is not None and il < len(row) else ""
        p = _point([row[ix], row[iy], row[iz]], f"point {label or n + 1!r}", source)
        _add(points, label, p * sign, source)
    return points


def read_points(path) -> dict[str, np.ndarray]:
    """Every labelled point of a markups or plain JSON file, in LPS mm, by normalised label."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(source, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(source, f"cannot read ({exc})") from None
    if path.suffix.lower() == ".fcsv":
        return _read_fcsv(text, source)
    if path.suffix.lower() != ".json":
        raise InputError(source, "marks must be a .mrk.json, .json or .fcsv file")
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise InputError(source, f"not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise InputError(source, "expected a JSON object")
    return _read_slicer_json(doc, source) if "markups" in doc else _read_plain_json(doc, source)


def read_marks(path) -> Marks:
    """Read a frame's three marks (``left_camera``, ``right_camera``, ``target``) in LPS mm.

    Raises
    ------
    InputError
        Unreadable file, unknown coordinate system, a mark missing or repeated.
    """
    points = read_points(path)
    missing = [name for name in LABELS if name not in points]
    if missing:
        found = ", ".join(sorted(points)) or "none"
        raise InputError(path, f"missing mark(s) {', '.join(missing)} (labels found: {found})")
    return Marks(*(points[name] for name in LABELS), source=str(path))


def write_mrk_json(path, points: dict, coordinate_system: str = "LPS", force: bool = False, name: str = "marks"):
    """Write labelled LPS points as a 3D Slicer markups fiducial list, atomically.

    Parameters
    ----------
    points : dict of label -> (3,) LPS mm
    coordinate_system : {"LPS", "RAS"}
        The system the file declares (positions are converted to it).
    """
    sign = _system_to_lps(coordinate_system, "coordinate_system")
    control = []
    for k, (label, p) in enumerate(points.items(), 1):
        p = np.asarray(p, dtype=np.float64).reshape(3) * sign
        control.append(
            {
                "id": str(k),
                "label": str(label),
                "description": "",
                "associatedNodeID": "",
                "position": [float(v) for v in p],
                "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
                "selected": True,
                "locked": False,
                "visibility": True,
                "positionStatus": "defined",
            }
        )
    doc = {
        "@schema": SLICER_SCHEMA,
        "markups": [
            {
                "type": "Fiducial",
                "name": name,
                "coordinateSystem": coordinate_system.upper(),
                "coordinateUnits": "mm",
                "locked": False,
                "labelFormat": "%N-%d",
                "controlPoints": control,
            }
        ],
    }
    path = Path(path)
    with atomic_file(path, force=force) as tmp:
        tmp.write_text(json.dumps(doc, indent=4) + "\n", encoding="utf-8")
    return path


def write_marks(path, marks: Marks, coordinate_system: str = "LPS", force: bool = False):
    """Write a frame's marks as a Slicer ``.mrk.json`` with the three labels."""
    name = "proposed" if marks.proposed else "marks"
    return write_mrk_json(path, marks.points(), coordinate_system, force, name=name)

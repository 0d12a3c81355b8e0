"""Reading a case folder's ``case.toml`` (docs/case-format.md).

A case is one experiment: the stereo calibration (a file, or chessboard images
to calibrate from), an optional textured scan, and a list of frames, each with
its own CT volume (the endoscope moves between scans), its image pair, the
marks clicked in the CT, and optional hand-edited segmentation and manual
alignments. Paths are relative to the case file. Everything is checked here, at
the boundary, so that a missing file is reported before any work starts.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

from .errors import InputError


@dataclass(frozen=True)
class CalibrationSource:
    """Either a calibration file or a chessboard folder (left/ and right/)."""

    file: Path | None = None
    chessboard_dir: Path | None = None
    board: tuple | None = None  # (cols, rows) inner corners
    square_mm: float | None = None


@dataclass(frozen=True)
class FrameInputs:
    id: int
    ct: Path
    left: Path
    right: Path
    images: str  # "raw" or "rectified"
    marks: Path | None = None
    segmentation_edits: Path | None = None
    manual_alignments: Path | None = None


@dataclass(frozen=True)
class Case:
    path: Path
    name: str
    experiment: int
    scope_angle_deg: float | None
    endoscope_diameter_mm: float | None
    calibration: CalibrationSource
    scan: Path | None
    frames: tuple

    @property
    def folder(self) -> Path:
        return self.path.parent


def parse_board(text, source) -> tuple:
    """``"9x6"`` -> (9, 6) inner corners (columns, rows)."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not m or min(int(m.group(1)), int(m.group(2))) < 2:
        raise InputError(source, f"board must be COLSxROWS inner corners (e.g. 9x6), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _path(base: Path, value, source, what, must_exist=True) -> Path:
    if not isinstance(value, str) or not value:
        raise InputError(source, f"{what} must be a path string")
    p = (base / value).resolve() if not Path(value).is_absolute() else Path(value)
    if must_exist and not p.exists():
        raise InputError(source, f"{what} not found: {value}")
    return p


def read_case(path) -> Case:
    """Read and check ``case.toml``.

    Raises
    ------
    InputError
        Unreadable TOML, missing keys, duplicate frame ids, or a named file that
        does not exist.
    """
    path = Path(path).resolve()
    src = str(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(src, "case file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(src, f"cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(src, f"not valid TOML ({exc})") from None
    base = path.parent

    name = doc.get("name")
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name):
        raise InputError(src, "name must be a folder-safe string such as Experiment_1")
    experiment = doc.get("experiment", 1)
    if not isinstance(experiment, int) or experiment < 1:
        raise InputError(src, "experiment must be a positive integer")
    angle = doc.get("scope_angle_deg")
    if angle is not None and not isinstance(angle, (int, float)):
        raise InputError(src, "scope_angle_deg must be a number")
    diameter = doc.get("endoscope_diameter_mm")
    if diameter is not None and not (isinstance(diameter, (int, float)) and diameter > 0):
        raise InputError(src, "endoscope_diameter_mm must be a positive number")

    cal = doc.get("calibration")
    if not isinstance(cal, dict):
        raise InputError(src, "missing [calibration] table")
    if "file" in cal:
        calibration = CalibrationSource(file=_path(base, cal["file"], src, "calibration file"))
    elif "chessboard_dir" in cal:
        if "square_mm" not in cal or "board" not in cal:
            raise InputError(src, "[calibration] with chessboard_dir needs board and square_mm")
        square = cal["square_mm"]
        if not isinstance(square, (int, float)) or not square > 0:
            raise InputError(src, "square_mm must be a positive number")
        calibration = CalibrationSource(
            chessboard_dir=_path(base, cal["chessboard_dir"], src, "chessboard_dir"),
            board=parse_board(cal["board"], src), square_mm=float(square))
    else:
        raise InputError(src, "[calibration] needs file or chessboard_dir")

    scan = None
    if isinstance(doc.get("scan"), dict) and "mesh" in doc["scan"]:
        scan = _path(base, doc["scan"]["mesh"], src, "scan mesh")

    raw_frames = doc.get("frames")
    if not isinstance(raw_frames, list) or not raw_frames:
        raise InputError(src, "no [[frames]] listed")
    frames, seen = [], set()
    for i, f in enumerate(raw_frames):
        where = f"{src} [[frames]] #{i + 1}"
        if not isinstance(f, dict):
            raise InputError(where, "must be a table")
        fid = f.get("id")
        if not isinstance(fid, int) or fid < 1:
            raise InputError(where, "id must be a positive integer")
        if fid in seen:
            raise InputError(where, f"duplicate frame id {fid}")
        seen.add(fid)
        for key in ("ct", "left", "right"):
            if key not in f:
                raise InputError(where, f"missing {key}")
        images = f.get("images", "raw")
        if images not in ("raw", "rectified"):
            raise InputError(where, f"images must be 'raw' or 'rectified', got {images!r}")
        optional = {k: _path(base, f[k], where, k) for k in ("marks", "segmentation_edits", "manual_alignments") if k in f}
        frames.append(FrameInputs(
            id=fid, ct=_path(base, f["ct"], where, "ct"), left=_path(base, f["left"], where, "left"),
            right=_path(base, f["right"], where, "right"), images=images, **optional))
    return Case(path, name, experiment, None if angle is None else float(angle),
                None if diameter is None else float(diameter), calibration, scan,
                tuple(sorted(frames, key=lambda fr: fr.id)))

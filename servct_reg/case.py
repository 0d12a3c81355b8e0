"""Reading a case folder's ``case.toml`` (docs/case-format.md).

A case is one experiment: the stereo calibration (a file, or chessboard images
to calibrate from), an optional textured scan, and a list of frames, each with
its own CT volume (the endoscope moves between scans), its image pair, the
marks clicked in the CT, and optional hand-edited segmentation and manual
alignments. Paths are relative to the case file. Everything is checked here, at
the boundary, so that a missing file, an unknown (misspelled) key or a value
outside the documented set is reported before any work starts.

tomllib keeps no line numbers, so an unknown key's line is found in the text:
the file is scanned once, line by line, tracking the current ``[table]`` /
``[[frames]]`` header, and each ``key =`` (or dotted ``key.sub =``) is recorded
under its table; a key written inside an inline table falls back to the first
``key =`` anywhere in the file.
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

from .errors import InputError
from .pinhole import read_pinhole_offset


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
    scan_landmarks: Path | None = None  # the [scan] landmarks' labels picked in this frame's CT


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
    scan_landmarks: Path | None = None  # labelled points picked on the scan (its own frame)
    pinhole_offset: Path | None = None  # the calibration check's pinhole offset JSON (servct_reg.pinhole)

    @property
    def folder(self) -> Path:
        return self.path.parent


#: The keys each table of ``case.toml`` may hold (docs/case-format.md).
TOP_KEYS = ("name", "experiment", "scope_angle_deg", "endoscope_diameter_mm", "calibration", "scan", "frames",
            "pinhole_offset")
CALIBRATION_KEYS = ("file", "chessboard_dir", "board", "square_mm")
SCAN_KEYS = ("mesh", "landmarks")
FRAME_KEYS = ("id", "ct", "left", "right", "images", "marks", "segmentation_edits", "manual_alignments",
              "scan_landmarks")

#: Forward-viewing (0) up to side-viewing scopes; the tip face normal makes this angle with
#: the shaft (ct/endoscope.py: 0 forces the normal onto the axis, others only check the bevel).
SCOPE_ANGLE_RANGE_DEG = (0.0, 89.0)


def parse_board(text, source="board") -> tuple:
    """``"9x6"`` -> (9, 6): a chessboard's inner corners (columns, rows).

    The one parser of a board size, for the case file and the command line.

    Parameters
    ----------
    text : str
        ``COLSxROWS``, each at least 3 (what the calibration can use).
    source : str
        Named in the error.

    Returns
    -------
    (int, int)

    Raises
    ------
    InputError
        When ``text`` is not ``COLSxROWS`` with both counts >= 3.
    """
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text)) if isinstance(text, str) else None
    if not m or min(int(m.group(1)), int(m.group(2))) < 3:
        raise InputError(source, f"board must be COLSxROWS inner corners, each >= 3 (e.g. 9x6), got {text!r}")
    return int(m.group(1)), int(m.group(2))


_HEADER = re.compile(r"^\s*(\[\[?)\s*([^\[\]]+?)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r"""^\s*("[^"]*"|'[^']*'|[A-Za-z0-9_-]+)\s*[.=]""")


def _key_lines(text: str) -> dict:
    """Line (1-based) of each key's first appearance, by table.

    Tables are ``()`` for the top level, ``("calibration",)``, ``("scan",)`` and
    ``("frames", i)`` for the i-th ``[[frames]]`` (0-based). A table header also
    records its first name as a key of the top level.
    """
    lines, table, counts = {(): {}}, (), {}
    for n, line in enumerate(text.splitlines(), 1):
        header = _HEADER.match(line)
        if header:
            name = tuple(part.strip().strip("\"'") for part in header.group(2).split("."))
            lines[()].setdefault(name[0], n)
            if header.group(1) == "[[":
                counts[name] = counts.get(name, -1) + 1
                table = name + (counts[name],)
            else:
                table = name
            lines.setdefault(table, {})
            continue
        key = _KEY.match(line)
        if key:
            lines.setdefault(table, {}).setdefault(key.group(1).strip("\"'"), n)
    return lines


def _line_of(text: str, lines: dict, table: tuple, key: str) -> int | None:
    found = lines.get(table, {}).get(key)
    if found is None:  # inline table or an odd layout: the first "key =" anywhere
        m = re.search(rf"""(^|[\s{{,])["']?{re.escape(key)}["']?\s*=""", text, re.MULTILINE)
        found = text.count("\n", 0, m.start()) + 1 if m else None
    return found


def _refuse_unknown_keys(doc: dict, text: str, src: str) -> None:
    """Raise :class:`InputError` for the first key no table of ``case.toml`` knows."""
    lines = _key_lines(text)
    checks = [((), "the top level", doc, TOP_KEYS)]
    for name, known in (("calibration", CALIBRATION_KEYS), ("scan", SCAN_KEYS)):
        if isinstance(doc.get(name), dict):
            checks.append(((name,), f"[{name}]", doc[name], known))
    if isinstance(doc.get("frames"), list):
        for i, frame in enumerate(doc["frames"]):
            if isinstance(frame, dict):
                checks.append((("frames", i), f"[[frames]] #{i + 1}", frame, FRAME_KEYS))
    refuse_unknown_keys(text, src, checks, lines)


def refuse_unknown_keys(text: str, src: str, checks, lines: dict | None = None) -> None:
    """Raise :class:`InputError` for the first key of a TOML file that its table does not know.

    The one unknown-key check of the project's TOML files (``case.toml``, the
    calibration check's ``CHECK.toml``): the error names the file, the key's line,
    its table and the closest known key.

    Parameters
    ----------
    text : str
        The file's text (tomllib keeps no line numbers; they are found here).
    src : str
        The file, named in the error.
    checks : iterable of (tuple, str, dict, tuple)
        ``(table, where, values, known)``: the table's key path as the line scan
        records it (``()`` the top level, ``("calibration",)``, ``("frames", i)`` the
        i-th ``[[frames]]``), how the error names it, its parsed keys and the known ones.
    lines : dict, optional
        The key lines, when already scanned.
    """
    lines = _key_lines(text) if lines is None else lines
    for table, where, values, known in checks:
        for key in values:
            if key in known:
                continue
            line = _line_of(text, lines, table, key)
            close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
            hint = f"; did you mean {close[0]}?" if close else f"; known keys: {', '.join(known)}"
            raise InputError(f"{src}:{line}" if line else src, f"unknown key {key!r} in {where}{hint}")


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _path(base: Path, value, source, what, must_exist=True) -> Path:
    if not isinstance(value, str) or not value:
        raise InputError(source, f"{what} must be a path string")
    p = (base / value).resolve() if not Path(value).is_absolute() else Path(value)
    if must_exist and not p.exists():
        raise InputError(source, f"{what} not found: {value}")
    return p


def input_path(base: Path, value, source, what, must_exist=True) -> Path:
    """``value`` (a path string from a TOML file) resolved against ``base``; checked to exist.

    Raises :class:`InputError` naming ``source`` when ``value`` is not a non-empty
    string or (with ``must_exist``) the path does not exist.
    """
    return _path(base, value, source, what, must_exist)


def read_calibration_table(cal, base: Path, src) -> CalibrationSource:
    """The ``[calibration]`` table of a case (or CHECK.toml): a file, or chessboards.

    Parameters
    ----------
    cal : dict or None
        The parsed table (``file``, or ``chessboard_dir`` + ``board`` + ``square_mm``).
    base : pathlib.Path
        The folder its paths are relative to.
    src : str
        The file, named in errors.

    Returns
    -------
    CalibrationSource

    Raises
    ------
    InputError
        A missing table, both or neither of file and chessboard_dir, board or
        square_mm with a file, a bad board or square size, a missing path.
    """
    if not isinstance(cal, dict):
        raise InputError(src, "missing [calibration] table")
    if "file" in cal and "chessboard_dir" in cal:
        raise InputError(src, "[calibration] takes file or chessboard_dir, not both")
    if "file" in cal:
        extra = [k for k in ("board", "square_mm") if k in cal]
        if extra:
            raise InputError(src, f"[calibration] {' and '.join(extra)} apply only with chessboard_dir, not file")
        return CalibrationSource(file=_path(base, cal["file"], src, "calibration file"))
    elif "chessboard_dir" in cal:
        if "square_mm" not in cal or "board" not in cal:
            raise InputError(src, "[calibration] with chessboard_dir needs board and square_mm")
        square = cal["square_mm"]
        if not (_number(square) and square > 0):
            raise InputError(src, f"square_mm must be a positive number, got {square!r}")
        return CalibrationSource(
            chessboard_dir=_path(base, cal["chessboard_dir"], src, "chessboard_dir"),
            board=parse_board(cal["board"], src), square_mm=float(square))
    else:
        raise InputError(src, "[calibration] needs file or chessboard_dir")


def read_endoscope_keys(doc: dict, src) -> tuple:
    """The top-level ``experiment`` (default 1), ``scope_angle_deg`` and
    ``endoscope_diameter_mm`` (None when absent) of a case or check file, checked
    against the documented ranges (docs/case-format.md)."""
    experiment = doc.get("experiment", 1)
    if isinstance(experiment, bool) or not isinstance(experiment, int) or experiment < 1:
        raise InputError(src, f"experiment must be a positive integer, got {experiment!r}")
    angle = doc.get("scope_angle_deg")
    lo, hi = SCOPE_ANGLE_RANGE_DEG
    if angle is not None and not (_number(angle) and lo <= angle <= hi):
        raise InputError(src, f"scope_angle_deg must be a number from {lo:g} to {hi:g} degrees, got {angle!r}")
    diameter = doc.get("endoscope_diameter_mm")
    if diameter is not None and not (_number(diameter) and diameter > 0):
        raise InputError(src, f"endoscope_diameter_mm must be a positive number, got {diameter!r}")
    return experiment, angle, diameter


def read_toml(path, what: str) -> tuple:
    """Read a TOML input file: ``(document, text, resolved path as str)``; the text is
    kept for the line numbers of :func:`refuse_unknown_keys`.

    Raises
    ------
    InputError
        Naming the file (``what``: "case file", "check file") when it is missing, a
        folder, unreadable or not valid TOML.
    """
    path = Path(path).resolve()
    src = str(path)
    try:
        text = path.read_text(encoding="utf-8")
        return tomllib.loads(text), text, src
    except FileNotFoundError:
        raise InputError(src, f"{what} not found") from None
    except IsADirectoryError:
        raise InputError(src, f"is a folder; name the {what}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(src, f"cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(src, f"not valid TOML ({exc})") from None


def read_case(path) -> Case:
    """Read and check ``case.toml``.

    Parameters
    ----------
    path : str or os.PathLike
        The case file (docs/case-format.md).

    Returns
    -------
    Case
        Paths resolved against the case file's folder; frames sorted by id.

    Raises
    ------
    InputError
        Unreadable TOML; an unknown key (named with its table, its line and the
        closest known key); a missing key; a value outside the documented set;
        duplicate frame ids; or a named file that does not exist.
    """
    doc, text, src = read_toml(path, "case file")
    path = Path(src)
    base = path.parent
    _refuse_unknown_keys(doc, text, src)

    name = doc.get("name")
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name):
        raise InputError(src, "name must be a folder-safe string such as Experiment_1")
    experiment, angle, diameter = read_endoscope_keys(doc, src)

    calibration = read_calibration_table(doc.get("calibration"), base, src)

    # [scan] is read by the scan module (textured scan registration); checked here with the rest.
    scan = None
    if "scan" in doc:
        if not isinstance(doc["scan"], dict) or "mesh" not in doc["scan"]:
            raise InputError(src, "[scan] must be a table with mesh = \"path\"")
        scan = _path(base, doc["scan"]["mesh"], src, "scan mesh")
    scan_landmarks = _path(base, doc["scan"]["landmarks"], src, "scan landmarks") \
        if scan is not None and "landmarks" in doc["scan"] else None

    # The measured pinhole offset (servct_reg.pinhole): read here so a bad file stops the build before any work.
    pinhole = None
    if "pinhole_offset" in doc:
        pinhole = _path(base, doc["pinhole_offset"], src, "pinhole_offset file")
        read_pinhole_offset(pinhole)

    raw_frames = doc.get("frames")
    if not isinstance(raw_frames, list) or not raw_frames:
        raise InputError(src, "no [[frames]] listed")
    frames, seen = [], set()
    for i, f in enumerate(raw_frames):
        where = f"{src} [[frames]] #{i + 1}"
        if not isinstance(f, dict):
            raise InputError(where, "must be a table")
        fid = f.get("id")
        if isinstance(fid, bool) or not isinstance(fid, int) or fid < 1:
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
        optional = {k: _path(base, f[k], where, k)
                    for k in ("marks", "segmentation_edits", "manual_alignments", "scan_landmarks") if k in f}
        if "scan_landmarks" in f and scan_landmarks is None:
            raise InputError(where, "scan_landmarks needs [scan] landmarks (the same labels picked on the scan)")
        frames.append(FrameInputs(
            id=fid, ct=_path(base, f["ct"], where, "ct"), left=_path(base, f["left"], where, "left"),
            right=_path(base, f["right"], where, "right"), images=images, **optional))
    return Case(path, name, experiment, None if angle is None else float(angle),
                None if diameter is None else float(diameter), calibration, scan,
                tuple(sorted(frames, key=lambda fr: fr.id)), scan_landmarks, pinhole)

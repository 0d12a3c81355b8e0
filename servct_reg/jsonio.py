"""JSON in and out: one reader with one-line errors, one converter to strict JSON."""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, is_dataclass
from pathlib import Path

import numpy as np

from .errors import InputError


# OpenCV's FileStorage writes NaN and infinities in YAML's spelling, which is not JSON:
# a string literal is matched first so that its contents are never rewritten.
_OPENCV_NONFINITE = re.compile(r'"(?:[^"\\]|\\.)*"|(?<![\w.])([-+]?)\.(nan|inf)\b', re.IGNORECASE)


def _opencv_to_python(match) -> str:
    if match.group(2) is None:
        return match.group(0)
    if match.group(2).lower() == "nan":
        return "NaN"
    return "-Infinity" if match.group(1) == "-" else "Infinity"


def first_nonfinite(value, where: str = "") -> tuple[str, float] | None:
    """The key path (``"P1.data[3]"``) and value of the first NaN or infinity in a parsed JSON document."""
    if isinstance(value, float) and not math.isfinite(value):
        return where or "(top level)", value
    if isinstance(value, dict):
        items = ((f"{where}.{k}" if where else str(k), v) for k, v in value.items())
    elif isinstance(value, list):
        items = ((f"{where}[{i}]", v) for i, v in enumerate(value))
    else:
        return None
    for key, item in items:
        found = first_nonfinite(item, key)
        if found is not None:
            return found
    return None


def read_json(path, finite: bool = False):
    """Parse a JSON file; an unreadable or malformed file is an :class:`InputError`.

    OpenCV FileStorage JSON spells NaN and infinities ``.Nan``, ``.Inf`` and
    ``-.Inf``; these are read as the floats they stand for (Python's ``NaN`` and
    ``Infinity`` are accepted as well).

    Parameters
    ----------
    path : str or os.PathLike
    finite : bool
        Refuse a document holding any NaN or infinity, naming the key
        (calibration files, whose every number must be finite).

    Returns
    -------
    The parsed document.
    """
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
        doc = json.loads(_OPENCV_NONFINITE.sub(_opencv_to_python, text))
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror or exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not valid JSON ({exc})") from None
    if finite:
        found = first_nonfinite(doc)
        if found is not None:
            key, value = found
            spelling = "NaN (.Nan)" if math.isnan(value) else ("infinity (.Inf)" if value > 0 else "-infinity (-.Inf)")
            raise InputError(path, f"non-finite value {spelling} at {key}; every number here must be finite")
    return doc


def to_jsonable(value):
    """A strict-JSON copy: dataclasses and dicts to objects, arrays and tuples to
    lists, NumPy scalars to Python numbers, paths to strings, NaN and infinities
    to null (strict JSON has none)."""
    if is_dataclass(value) and not isinstance(value, type):
        return to_jsonable(asdict(value))
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value

"""Where a build came from: its inputs' SHA-256, its options and the library versions
(the dataset's ``manifest.json``)."""

from __future__ import annotations

import hashlib
import platform
from pathlib import Path

import numpy as np

from . import __version__
from .case import Case
from .jsonio import to_jsonable


def sha256(path) -> str:
    """SHA-256 of a file, or of a folder's files' contents in sorted path order."""
    path = Path(path)
    h = hashlib.sha256()
    paths = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for p in paths:
        with open(p, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def case_inputs(case: Case) -> list:
    """Every file and folder a build of ``case`` reads: the case file, its calibration
    (file or chessboard folder), its pinhole offset file, its textured scan (mesh,
    materials, texture) and each frame's files."""
    paths = [case.path, case.calibration.file or case.calibration.chessboard_dir]
    if case.pinhole_offset is not None:
        paths.append(case.pinhole_offset)
    if case.scan is not None:
        from .scan.io import scan_files

        paths += scan_files(case.scan)
        if case.scan_landmarks is not None:
            paths.append(case.scan_landmarks)
    for f in case.frames:
        paths += [p for p in (f.ct, f.left, f.right, f.marks, f.segmentation_edits, f.manual_alignments,
                              f.scan_landmarks) if p is not None]
    return paths


def _key(case: Case, path: Path) -> str:
    return str(path.relative_to(case.folder)) if path.is_relative_to(case.folder) else str(path)


def library_versions() -> dict:
    """Versions of the libraries whose results a build depends on."""
    import cv2
    import open3d
    import scipy
    import SimpleITK
    import skimage

    return {"numpy": np.__version__, "scipy": scipy.__version__, "open3d": open3d.__version__,
            "opencv": cv2.__version__, "SimpleITK": SimpleITK.Version_VersionString(),
            "scikit-image": skimage.__version__}


def manifest(case: Case, options) -> dict:
    """Inputs' hashes, parameters and versions of one case's build (for ``manifest.json``).

    Parameters
    ----------
    case : Case
    options : dataclass
        The build's options (written as JSON).
    """
    inputs = {"case.toml": sha256(case.path)}
    for path in case_inputs(case)[1:]:
        inputs[_key(case, path)] = sha256(path)
    return {
        "servct_reg": __version__,
        "python": platform.python_version(),
        "libraries": library_versions(),
        "case": case.name,
        "inputs_sha256": inputs,
        "options": to_jsonable(options),
    }

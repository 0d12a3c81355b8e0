"""Outputs that appear whole or not at all.

Files and folders are written under a temporary name beside their final place
and renamed when complete, so an interrupted or failed run leaves nothing
half-written. An existing output is refused unless ``force`` is given.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from .errors import InputError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def refuse_existing(path, force: bool) -> Path:
    """Raise :class:`InputError` when ``path`` exists and ``force`` is false."""
    path = Path(path)
    if path.exists() and not force:
        raise InputError(path, "output already exists (use --force to replace it)")
    return path


@contextlib.contextmanager
def atomic_file(path, force: bool = True):
    """Yield a temporary path beside ``path``; rename it to ``path`` on success.

    The temporary name keeps the final suffix so that libraries choosing a format
    by extension (OpenCV, SimpleITK, trimesh) still do the right thing.
    """
    path = refuse_existing(path, force)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = "".join(path.suffixes) or ""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; outputs are shared like any file
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def atomic_dir(path, force: bool = False):
    """Yield a temporary folder beside ``path``; move it to ``path`` on success.

    With ``force`` an existing ``path`` is replaced, but only once the new
    content is complete; without it an existing ``path`` is refused up front.
    """
    path = refuse_existing(path, force)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700
    try:
        yield tmp
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.replace(path, old / path.name)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)

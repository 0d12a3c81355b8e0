"""Outputs that appear whole or not at all, and never over an input.

Files and folders are written under a temporary name beside their final place
and renamed when complete, so an interrupted or failed run leaves nothing
half-written. Before any work, :func:`prepare_output` checks the output's
place: an existing output is refused unless ``force`` is given, an output
that is a symbolic link always; an output
equal to, inside, or containing one of the inputs is refused always (paths
compared with symlinks resolved); the parent folder must exist and be
writable. Temporaries are named ``.<NAME>.<pid>.<random>.tmp`` so that one
left by a killed run (its process is gone) can be told from a live one and is
removed by the next run of the same output, with a warning.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import tempfile
from pathlib import Path

from .errors import InputError

log = logging.getLogger(__name__)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def refuse_existing(path, force: bool) -> Path:
    """Raise :class:`InputError` when ``path`` exists and ``force`` is false, or is a symlink.

    A symbolic link as the output is refused whatever ``force``: replacing the
    link would leave its target as it was while the command seems to have
    replaced it, and replacing the target would write wherever the link points
    (another user's folder, an input reached by a second link). Links in the
    parent folders are fine: only the last component is replaced.
    """
    path = Path(path)
    if os.path.islink(path):
        raise InputError(path, f"output is a symbolic link (to {os.readlink(path)}); name the place itself "
                               "(a link is never replaced or written through, even with --force)")
    if os.path.lexists(path) and not force:
        raise InputError(path, "output already exists (use --force to replace it)")
    return path


def refuse_overlap(path, inputs=()) -> Path:
    """Raise :class:`InputError` when ``path`` is, is inside, or contains an input.

    Paths are compared after resolving symlinks (``os.path.realpath``), so an
    output reached through a link to an input is refused too. Returns the
    resolved ``path``.
    """
    resolved = Path(os.path.realpath(path))
    for source in inputs:
        if source is None:
            continue
        src = Path(os.path.realpath(source))
        kind = "folder" if src.is_dir() else "file"
        if resolved == src:
            problem = f"output would replace the input {kind} {source} (inputs are never written, even with --force)"
        elif src in resolved.parents:
            problem = f"output would go inside the input folder {source} (inputs are never written into)"
        elif resolved in src.parents:
            problem = f"output would replace a folder holding the input {kind} {source} (that would destroy it)"
        else:
            continue
        raise InputError(path, problem)
    return resolved


def check_writable(folder, source=None) -> Path:
    """Raise :class:`InputError` unless ``folder`` is an existing, writable folder."""
    folder = Path(folder)
    source = folder if source is None else source
    if not folder.is_dir():
        where = "is not a folder" if folder.exists() else "does not exist"
        raise InputError(source, f"output folder {folder} {where}")
    # Creating and renaming entries needs write and search permission on the folder.
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(source, f"output folder {folder} is not writable")
    # os.access says yes to root everywhere (a read-only mount, /proc): try for real.
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".servct-reg-probe.", dir=folder))
    except OSError as exc:
        raise InputError(source, f"output folder {folder} is not writable ({exc.strerror or exc})") from None
    return folder


_TEMP_KINDS = ("tmp", "old")


def _temp_pattern(name: str) -> re.Pattern:
    # .NAME.<pid>.<random>.tmp[.suffix] or .NAME.<pid>.<random>.old; the random part has no dot.
    return re.compile(rf"^\.{re.escape(name)}\.(\d+)\.[A-Za-z0-9_]+\.(?:tmp(?:\..*)?|old)$")


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by someone else
        return True
    except OSError:
        return False
    return True


def remove_stale_temporaries(path) -> list:
    """Remove temporaries of ``path`` left by runs whose process is gone.

    Only entries named like this module's temporaries of the same output
    (``.<NAME>.<pid>.<random>.tmp``, ``.old``) whose pid is not a running
    process are removed; each removal logs one warning. Returns the removed paths.
    """
    path = Path(path)
    parent = path.parent
    pattern = _temp_pattern(path.name)
    removed = []
    try:
        entries = list(os.scandir(parent))
    except OSError:
        return removed
    for entry in entries:
        match = pattern.match(entry.name)
        if not match or _pid_alive(int(match.group(1))):
            continue
        stale = Path(entry.path)
        previous = stale / path.name
        if entry.name.endswith(".old") and previous.exists() and not os.path.lexists(path):
            # Killed between moving the previous output aside and moving the new one in.
            os.replace(previous, path)
            log.warning("%s: restored the previous output from %s, left by an interrupted run", path, stale.name)
        log.warning("%s: removing %s, a temporary left by an interrupted run (process %s is gone)",
                    path, stale.name, match.group(1))
        if entry.is_dir(follow_symlinks=False):
            shutil.rmtree(stale, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                stale.unlink()
        removed.append(stale)
    return removed


def refuse_working_folder(path) -> None:
    """Refuse an output that is, or contains, the current working folder: it
    cannot be renamed into place (or aside) while a process works in it."""
    resolved = Path(os.path.realpath(path))
    cwd = Path(os.path.realpath(os.getcwd()))
    if cwd == resolved or resolved in cwd.parents:
        raise InputError(path, "output is the current folder or contains it; name a folder beside it")


def prepare_output(path, inputs=(), force: bool = False) -> Path:
    """Check an output's place before any work is done; return its resolved path.

    Parameters
    ----------
    path : str or os.PathLike
        The file or folder to be written.
    inputs : iterable of str or os.PathLike
        Every file or folder the run reads. ``None`` entries are skipped.
    force : bool
        Allow replacing an existing ``path`` (never an input).

    Returns
    -------
    pathlib.Path
        ``path`` with symlinks resolved.

    Raises
    ------
    InputError
        ``path`` exists and ``force`` is false; ``path`` is a symbolic link
        (whatever ``force``); ``path`` equals, lies inside or
        contains an input (whatever ``force``); the parent folder is missing,
        not a folder, or not writable.

    Notes
    -----
    Temporaries of the same output left by a killed run are removed (with a
    warning line), so they do not accumulate.
    """
    resolved = refuse_overlap(path, inputs)
    refuse_working_folder(path)
    check_writable(resolved.parent, source=path)
    remove_stale_temporaries(resolved)  # first: it may put back a previous output left aside
    refuse_existing(path, force)
    return resolved


@contextlib.contextmanager
def _naming_write_errors(path: Path, tmp: Path | None = None):
    """Re-raise an ``OSError`` that names no file, or a file inside the temporary
    ``tmp``, as :class:`InputError` naming the output (``path``, or the file's place in it).

    ``write()`` failures (disk full, file size limit) carry no filename, and a
    file of the hidden temporary folder is not a name the user knows.
    """
    try:
        yield
    except OSError as exc:
        name = exc.filename
        if name is None:
            raise InputError(path, f"cannot write: {exc.strerror or exc}") from exc
        if tmp is not None:
            try:
                inside = Path(os.fsdecode(name)).relative_to(tmp)
            except ValueError:
                raise exc from None
            raise InputError(path / inside, f"cannot write: {exc.strerror or exc}") from exc
        raise


def _check_place(path, force: bool, inputs, create_parents: bool) -> Path:
    """The checks shared by :func:`atomic_file` and :func:`atomic_dir`."""
    path = Path(path)
    refuse_overlap(path, inputs)
    refuse_working_folder(path)
    if create_parents:
        # Library convenience: missing parents are made, but the nearest existing
        # ancestor must be writable, checked before any content is produced.
        ancestor = path.parent
        while not ancestor.exists() and ancestor != ancestor.parent:
            ancestor = ancestor.parent
        check_writable(ancestor, source=path)
        path.parent.mkdir(parents=True, exist_ok=True)
    else:
        check_writable(path.parent, source=path)
    remove_stale_temporaries(path)
    refuse_existing(path, force)
    return path


@contextlib.contextmanager
def atomic_file(path, force: bool = True, inputs=()):
    """Yield a temporary path beside ``path``; rename it to ``path`` on success.

    The temporary name keeps the final suffix so that libraries choosing a format
    by extension (OpenCV, SimpleITK, trimesh) still do the right thing. The place
    is checked as by :func:`prepare_output` (missing parents are created); on
    any exception, including an interruption, the temporary is removed. An
    ``OSError`` naming no file (a failed ``write()``: disk full, file size
    limit) is re-raised as :class:`InputError` naming ``path``.
    """
    path = _check_place(path, force, inputs, create_parents=True)
    suffix = "".join(path.suffixes) or ""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=f".tmp{suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; outputs are shared like any file
        with _naming_write_errors(path):
            yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def atomic_dir(path, force: bool = False, inputs=()):
    """Yield a temporary folder beside ``path``; move it to ``path`` on success.

    With ``force`` an existing ``path`` is replaced, but only once the new
    content is complete; without it an existing ``path`` is refused up front.
    A ``path`` equal to, inside, or containing one of ``inputs`` is refused
    always. On any exception, including an interruption, the temporary is
    removed; an ``OSError`` naming no file is re-raised as :class:`InputError`
    naming ``path``, as in :func:`atomic_file`.
    """
    path = _check_place(path, force, inputs, create_parents=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent))
    try:
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700
        with _naming_write_errors(path, tmp):
            yield tmp
        if os.path.lexists(path):
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".old", dir=path.parent))
            moved = old / path.name
            try:
                os.replace(path, moved)
                os.replace(tmp, path)
            except BaseException:
                # Interrupted between the two renames: put the previous output back.
                if os.path.lexists(moved) and not os.path.lexists(path):
                    os.replace(moved, path)
                if not os.path.lexists(moved):
                    shutil.rmtree(old, ignore_errors=True)  # nothing was set aside: no debris
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)

"""A build's stages cached by the content of what they depend on (docs/scale.md).

A stage's key is the SHA-256 of its name, this module's format version, the
digest of the package's own source (:func:`source_digest`), the Python and
library versions (:func:`environment`), the bytes of the input files it reads,
the full ``repr`` of its options and its upstream stages' keys; the value is stored once per key in a folder
(:func:`default_cache_dir`), so that a rerun recomputes only the stages whose
inputs, options or code changed.

An entry is one file, ``<root>/v<version>/<stage>/<key>.entry``: a magic line,
a JSON header (format version, stage, the full key, the payload's size and
SHA-256) and the payload, a NumPy ``.npz`` archive read with
``allow_pickle=False``. The value's structure travels as JSON inside the
archive; its arrays as ``.npy`` members. Only the package's own classes are
rebuilt from it (by name, restored like :mod:`pickle` restores them: no
constructor runs, a class's ``__setstate__`` does), so loading an entry runs no
code named by the file. An entry is verified (magic, version, key, size,
checksum) before anything in it is parsed; one that fails is logged, deleted
and recomputed. Entries are written to a temporary file in the same folder and
renamed into place (:func:`os.replace`), so that a reader never sees half an
entry and two processes storing the same key at once both succeed.

:class:`StageCache` holds only its folder, the source digest and counters: it
pickles, for the build's Dask workers.
"""

from __future__ import annotations

import enum
import functools
import hashlib
import importlib
import io
import json
import logging
import os
import platform
import socket
import tempfile
import threading
import time
import zipfile
import zlib
from pathlib import Path, PurePath

import numpy as np

log = logging.getLogger(__name__)

#: Bumped when the entry layout or the value encoding changes (old entries are then never read).
FORMAT_VERSION = 1
MAGIC = b"servct-reg stage cache\n"
_HEADER_MAX = 4096
_TREE = "__tree__"
_PACKAGES = ("servct_reg",)  # the only package whose classes an entry may name
_STALE_TEMP_SECONDS = 3600.0

_source_digest = None
_source_lock = threading.Lock()


def default_cache_dir() -> Path:
    """The cache folder: ``$SERVCT_REG_CACHE`` if set, else ``$XDG_CACHE_HOME/servct-reg``
    (``~/.cache/servct-reg`` when ``XDG_CACHE_HOME`` is unset or not absolute)."""
    env = os.environ.get("SERVCT_REG_CACHE")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME", "")
    if not os.path.isabs(base):  # the XDG rule: a relative value is ignored
        base = os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "servct-reg"


def source_digest() -> str:
    """SHA-256 of the package's source: every ``.py`` file under ``servct_reg/``,
    path-sorted, each as its relative path and its bytes.

    Computed once per process. Part of every key, so that editing any source
    file invalidates every entry (a version string would not change during
    development).
    """
    global _source_digest
    with _source_lock:
        if _source_digest is None:
            root = Path(__file__).resolve().parent
            h = hashlib.sha256()
            for path in sorted(root.rglob("*.py"), key=lambda p: p.relative_to(root).as_posix()):
                data = path.read_bytes()
                h.update(path.relative_to(root).as_posix().encode() + b"\0" + str(len(data)).encode() + b"\0")
                h.update(data)
            _source_digest = h.hexdigest()
        return _source_digest


#: The distributions whose results the stages depend on: an upgrade of one changes every key.
LIBRARIES = ("numpy", "scipy", "opencv-contrib-python-headless", "open3d", "SimpleITK", "scikit-image",
             "pymeshlab", "trimesh")
_environment = None


def environment() -> dict:
    """The Python version, the machine and the versions of :data:`LIBRARIES` (None where not
    installed): part of every key beside the source digest (read once per process)."""
    global _environment
    if _environment is None:
        from importlib import metadata

        versions = {}
        for name in LIBRARIES:
            try:
                versions[name] = metadata.version(name)
            except metadata.PackageNotFoundError:
                versions[name] = None
        _environment = {"python": platform.python_version(), "machine": platform.machine(), **versions}
    return dict(_environment)


def file_digest(path) -> str:
    """SHA-256 of a file's bytes, or of a folder's files (each one's relative path
    and digest, in sorted order: a DICOM series, a chessboard folder)."""
    path = Path(path)
    if path.is_dir():
        h = hashlib.sha256()
        for p in sorted((p for p in path.rglob("*") if p.is_file()), key=lambda p: p.relative_to(path).as_posix()):
            h.update(f"{p.relative_to(path).as_posix()}\0{file_digest(p)}\0".encode())
        return "dir:" + h.hexdigest()
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# -- the value encoding -----------------------------------------------------------------------


class CacheFormatError(ValueError):
    """A value that cannot be stored, or an entry that cannot be read back."""


def _class_name(cls) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _allowed_module(module: str) -> bool:
    return any(module == p or module.startswith(p + ".") for p in _PACKAGES)


def _own_class(cls) -> bool:
    return isinstance(cls, type) and _allowed_module(cls.__module__)


def _custom(cls, name: str) -> bool:
    """Whether ``cls`` defines ``name`` itself rather than inheriting ``object``'s."""
    return getattr(cls, name, None) is not getattr(object, name, None)


class _Encoder:
    """A value -> (JSON tree, arrays). Shared objects and arrays are stored once (as pickle does)."""

    def __init__(self):
        self.arrays = []
        self._array_ids = {}
        self._object_ids = {}
        self._keep = []  # the objects whose id() is memoised stay alive until the end

    def encode(self, v):
        t = type(v)
        if v is None or t in (bool, int, str):
            return v
        if t is float:
            return v  # json writes NaN and Infinity and reads them back
        if t is list:
            return [self.encode(x) for x in v]
        if t is tuple:
            return {"$t": [self.encode(x) for x in v]}
        if t is dict:
            return {"$d": [[self.encode(k), self.encode(x)] for k, x in v.items()]}
        if t is np.ndarray:
            n = self._array_ids.get(id(v))
            if n is None:
                if v.dtype.hasobject:
                    raise CacheFormatError(f"an array of Python objects ({v.dtype}) cannot be stored")
                n = self._array_ids[id(v)] = len(self.arrays)
                # Masks as bits: eight times less to read back (a CT's masks are most of a segmentation).
                self.arrays.append(np.packbits(v, axis=None) if v.dtype == np.bool_ else v)
                self._keep.append(v)
            if v.dtype == np.bool_:
                return {"$a": n, "bits": list(v.shape)}  # packbits flattens in C order
            return {"$a": n}
        if isinstance(v, np.generic):
            if v.dtype.hasobject:
                raise CacheFormatError(f"a NumPy object scalar ({type(v).__name__}) cannot be stored")
            return {"$np": v.dtype.str, "v": v.item()}
        if isinstance(v, enum.Enum) and _own_class(t):
            return {"$e": _class_name(t), "v": self.encode(v.value)}
        if isinstance(v, PurePath):
            return {"$p": str(v)}
        if t in (set, frozenset):
            return {"$set" if t is set else "$fset": [self.encode(x) for x in v]}
        if _own_class(t):
            return self._object(v)
        raise CacheFormatError(f"a {t.__module__}.{t.__qualname__} cannot be stored")

    def _object(self, v):
        n = self._object_ids.get(id(v))
        if n is not None:
            return {"$r": n}
        n = self._object_ids[id(v)] = len(self._object_ids)
        self._keep.append(v)
        t = type(v)
        if _custom(t, "__getstate__"):
            state = v.__getstate__()
        elif hasattr(v, "__dict__"):
            # functools.cached_property values are caches of the object's own content: left out.
            state = {k: x for k, x in v.__dict__.items()
                     if not isinstance(getattr(t, k, None), functools.cached_property)}
        else:
            raise CacheFormatError(f"a {_class_name(t)} has no state to store")
        return {"$o": _class_name(t), "id": n, "s": self.encode(state)}


def _resolve_class(name: str):
    if not isinstance(name, str) or ":" not in name:
        raise CacheFormatError(f"bad class name {name!r}")
    module, qualname = name.split(":", 1)
    if not _allowed_module(module):
        raise CacheFormatError(f"names {name}, not a class of this package")
    obj = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    if not _own_class(obj):
        raise CacheFormatError(f"names {name}, not a class of this package")
    return obj


class _Decoder:
    def __init__(self, arrays):
        self.arrays = arrays  # index -> loaded array (shared members come back as one object)
        self.objects = {}

    def decode(self, v):
        if v is None or isinstance(v, (bool, int, float, str)):
            return v
        if isinstance(v, list):
            return [self.decode(x) for x in v]
        if not isinstance(v, dict) or len(v) == 0:
            raise CacheFormatError(f"unexpected {type(v).__name__} in the value's structure")
        if "$t" in v:
            return tuple(self.decode(x) for x in v["$t"])
        if "$d" in v:
            return {self.decode(k): self.decode(x) for k, x in v["$d"]}
        if "$a" in v:
            if "bits" not in v:
                return self.arrays(v["$a"])
            if ("bits", v["$a"]) not in self.objects:  # a shared mask comes back as one array
                a, shape = self.arrays(v["$a"]), tuple(int(n) for n in v["bits"])
                if a.dtype != np.uint8 or a.ndim != 1:
                    raise CacheFormatError("bad packed mask")
                self.objects["bits", v["$a"]] = np.unpackbits(a, count=int(np.prod(shape))).view(np.bool_).reshape(
                    shape)
            return self.objects["bits", v["$a"]]
        if "$np" in v:
            dtype = np.dtype(v["$np"])
            if dtype.hasobject:
                raise CacheFormatError("object scalar")
            return dtype.type(v["v"])
        if "$e" in v:
            return _resolve_class(v["$e"])(self.decode(v["v"]))
        if "$p" in v:
            return Path(v["$p"])
        if "$set" in v:
            return {self.decode(x) for x in v["$set"]}
        if "$fset" in v:
            return frozenset(self.decode(x) for x in v["$fset"])
        if "$r" in v:
            return self.objects[v["$r"]]
        if "$o" in v:
            cls = _resolve_class(v["$o"])
            obj = cls.__new__(cls)
            self.objects[v["id"]] = obj  # before its state: a reference back to it resolves
            state = self.decode(v["s"])
            if _custom(cls, "__setstate__"):
                obj.__setstate__(state)
            else:
                if not isinstance(state, dict):
                    raise CacheFormatError(f"{v['$o']}: state is not a dict")
                obj.__dict__.update(state)  # as pickle does: no constructor, frozen dataclasses included
            return obj
        raise CacheFormatError(f"unknown tag {sorted(v)[0]!r}")


def _tree_bytes(tree) -> bytes:
    return json.dumps(tree, separators=(",", ":"), allow_nan=True).encode("utf-8")


def encode_value(value) -> bytes:
    """A value as an ``.npz`` archive's bytes (its structure as JSON, its arrays as members).

    Raises
    ------
    CacheFormatError
        The value holds something other than None, bools, numbers, strings, lists,
        tuples, dicts, sets, paths, NumPy arrays (not of Python objects) and
        scalars, and instances and enums of this package's classes.
    """
    enc = _Encoder()
    tree = enc.encode(value)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", allowZip64=True) as zf:
        members = [(_TREE, np.frombuffer(_tree_bytes(tree), dtype=np.uint8))]
        members += [(f"a{n}", a) for n, a in enumerate(enc.arrays)]
        for name, a in members:
            raw = io.BytesIO()
            np.lib.format.write_array(raw, a, allow_pickle=False)
            raw = raw.getvalue()
            # Deflated where it pays (masks, label and index maps: several times smaller); maps of
            # measured floats barely shrink and are stored as they are, so that reading them costs no inflating.
            packed = len(zlib.compress(raw, 1)) < 0.8 * len(raw)
            zf.writestr(zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0)), raw,
                        compress_type=zipfile.ZIP_DEFLATED if packed else zipfile.ZIP_STORED, compresslevel=1)
    return buf.getvalue()


def decode_value(payload: bytes):
    """The value :func:`encode_value` stored (``allow_pickle=False``; only this package's classes)."""
    with np.load(io.BytesIO(payload), allow_pickle=False) as npz:
        tree = json.loads(bytes(npz[_TREE]).decode("utf-8"))
        loaded = {}

        def array(n):
            if not isinstance(n, int) or isinstance(n, bool):
                raise CacheFormatError(f"bad array reference {n!r}")
            if n not in loaded:
                loaded[n] = npz[f"a{n}"]
            return loaded[n]

        return _Decoder(array).decode(tree)


def value_digest(value) -> str:
    """SHA-256 of a value's content (structure, and each array's dtype, shape and bytes):
    the key part of an input given as an object (a calibration, a scan mesh)."""
    enc = _Encoder()
    h = hashlib.sha256(_tree_bytes(enc.encode(value)))
    for a in enc.arrays:
        h.update(f"\0{a.dtype.str}{a.shape}\0".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _key_part(v):
    """Key parts as canonical JSON: options by their full repr (every field, nested)."""
    if v is None or isinstance(v, (bool, int, str)):
        return v
    if isinstance(v, float):
        return repr(v)  # NaN and infinities too, and no JSON float rounding
    if isinstance(v, (list, tuple)):
        return [_key_part(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _key_part(x) for k, x in v.items()}
    if isinstance(v, np.ndarray):  # its repr elides the middle of a large array
        raise TypeError("an array as a key part: give its value_digest")
    return repr(v)


# -- the store ---------------------------------------------------------------------------------


_MISSING = object()


class _Capture(logging.Handler):
    """The warnings a stage logs while it is computed (this thread only), to repeat on a hit."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.thread = threading.get_ident()
        self.records = []

    def emit(self, record):
        if record.thread == self.thread:
            self.records.append([record.name, record.levelno, record.getMessage()])


class StageCache:
    """Stage results stored by key in a folder (see the module docstring).

    Parameters
    ----------
    root : path
        The cache folder (:func:`default_cache_dir` for the user's); made when
        the first entry is stored. Made absolute here, in the process that
        makes the cache, so that workers elsewhere (another folder, another
        home) use the same folder.
    source : str, optional
        The source digest part of every key; default :func:`source_digest`
        (computed in the process that makes the key, so a Dask worker uses its own).

    Attributes
    ----------
    hits, misses, rejected : dict
        Per stage, the lookups this object answered from an entry, computed, and
        the entries it found corrupt or foreign (each also a miss).
    """

    def __init__(self, root, source: str | None = None):
        self.root = Path(root).expanduser().absolute()
        self.source = source
        self.hits, self.misses, self.rejected = {}, {}, {}

    def __repr__(self):
        return f"StageCache({str(self.root)!r})"

    # -- keys
    def key(self, stage: str, **parts) -> str:
        """The key of ``stage`` from its parts: file digests (:func:`file_digest`), the
        options (their full ``repr``), upstream keys, other values."""
        doc = ["servct-reg stage cache", FORMAT_VERSION, stage, self.source or source_digest(), environment(),
               {k: _key_part(v) for k, v in sorted(parts.items())}]
        return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()

    def path(self, stage: str, key: str) -> Path:
        """Where the entry of ``key`` lives."""
        return self.root / f"v{FORMAT_VERSION}" / _folder_name(stage) / f"{key}.entry"

    # -- lookups
    def get_or_compute(self, stage: str, key: str, compute):
        """The stored value of ``key``, or ``compute()`` stored under it.

        A corrupt, truncated or foreign entry is logged, deleted and recomputed;
        a value that cannot be stored, or an entry that cannot be written, is
        logged and the computed value returned (the cache never fails a build).
        Warnings the computation logged are stored with it and logged again on a hit.
        """
        found = self.load(stage, key)
        if found is not _MISSING:
            value, warnings = found
            self._count(self.hits, stage)
            for name, level, message in warnings:
                logging.getLogger(name).log(level, "%s (as when first computed; from the stage cache)", message)
            return value
        self._count(self.misses, stage)
        capture = _Capture()
        package_log = logging.getLogger(_PACKAGES[0])
        package_log.addHandler(capture)
        try:
            value = compute()
        finally:
            package_log.removeHandler(capture)
        self.store(stage, key, value, capture.records)
        return value

    def lookup(self, stage: str, key: str):
        """The stored value of ``key`` (counted as a hit), or None (counted as a miss)."""
        found = self.load(stage, key)
        if found is _MISSING:
            self._count(self.misses, stage)
            return None
        self._count(self.hits, stage)
        return found[0]

    def load(self, stage: str, key: str):
        """``(value, warnings)`` of a verified entry, or the module's missing marker (not counted)."""
        path = self.path(stage, key)
        try:
            with open(path, "rb") as fh:
                ino = os.fstat(fh.fileno()).st_ino
                magic, header, payload = fh.read(len(MAGIC)), fh.readline(_HEADER_MAX), fh.read()
        except FileNotFoundError:
            return _MISSING
        except OSError as exc:
            log.warning("stage cache: cannot read %s (%s); recomputing", path, exc.strerror or exc)
            return _MISSING
        try:
            _verify(magic, header, payload, stage, key)
            value, warnings = decode_value(payload)
            warnings = [tuple(w) for w in warnings]
            if not all(len(w) == 3 and isinstance(w[0], str) and type(w[1]) is int and isinstance(w[2], str)
                       for w in warnings):
                raise CacheFormatError("bad list of warnings")
            return value, warnings
        except Exception as exc:  # noqa: BLE001 - whatever is wrong with an entry, it is not used
            self._count(self.rejected, stage)
            log.warning("stage cache: %s entry %s rejected (%s); deleted, recomputing", stage, path, exc)
            try:
                if os.stat(path).st_ino == ino:  # not an entry another process has just put in its place
                    os.unlink(path)
            except OSError:
                pass
            return _MISSING

    def store(self, stage: str, key: str, value, warnings=()) -> bool:
        """Write ``value`` as the entry of ``key`` (atomically); False, with a warning, when it cannot be."""
        path = self.path(stage, key)
        try:
            payload = encode_value([value, [list(w) for w in warnings]])  # the warnings to repeat on a hit
        except (CacheFormatError, TypeError, ValueError) as exc:  # a value the format cannot hold
            log.warning("stage cache: %s not stored (%s)", stage, exc)
            return False
        header = {"format": FORMAT_VERSION, "stage": stage, "key": key, "payload_bytes": len(payload),
                  "payload_sha256": hashlib.sha256(payload).hexdigest()}
        tmp = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            _remove_stale_temporaries(path.parent)
            fd, tmp = tempfile.mkstemp(prefix=f".{key}.{socket.gethostname()}.{os.getpid()}.", suffix=".tmp",
                                       dir=path.parent)
            with os.fdopen(fd, "wb") as fh:
                fh.write(MAGIC + json.dumps(header, separators=(",", ":")).encode() + b"\n")
                fh.write(payload)
            os.chmod(tmp, 0o666 & ~_UMASK)
            os.replace(tmp, path)  # atomic: readers see the old entry or the new one, never a part
            tmp = None
            return True
        except OSError as exc:
            log.warning("stage cache: cannot write %s (%s); continuing without it", path, exc.strerror or exc)
            return False
        finally:
            if tmp is not None:
                try:
                    os.unlink(tmp)
                except OSError:
                    pass

    # -- counters
    @staticmethod
    def _count(counter: dict, stage: str) -> None:
        counter[stage] = counter.get(stage, 0) + 1

    def fork(self) -> StageCache:
        """A cache on the same folder and source, with its own (zero) counters."""
        return StageCache(self.root, self.source)

    def record(self) -> dict:
        """Per stage: ``{"hits": n, "misses": n}`` (and ``"rejected"`` when entries were), stages in order."""
        stages = list(dict.fromkeys([*self.misses, *self.hits, *self.rejected]))
        out = {}
        for s in stages:
            out[s] = {"hits": self.hits.get(s, 0), "misses": self.misses.get(s, 0)}
            if self.rejected.get(s):
                out[s]["rejected"] = self.rejected[s]
        return out

    def merge(self, record: dict) -> None:
        """Add a :meth:`record` (e.g. a frame's, made in another process) to these counters."""
        for stage, counts in record.items():
            for name, counter in (("hits", self.hits), ("misses", self.misses), ("rejected", self.rejected)):
                if counts.get(name):
                    counter[stage] = counter.get(stage, 0) + int(counts[name])

    def summary(self) -> dict:
        """What ``timings.json`` reports: the folder, the totals and :meth:`record`."""
        return {"dir": str(self.root), "hits": sum(self.hits.values()), "misses": sum(self.misses.values()),
                "rejected": sum(self.rejected.values()), "stages": self.record()}

    def size_bytes(self) -> int:
        """The bytes the folder's entries of this format take."""
        base = self.root / f"v{FORMAT_VERSION}"
        return sum(p.stat().st_size for p in base.rglob("*.entry")) if base.is_dir() else 0


def _folder_name(stage: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in stage)


def _verify(magic: bytes, header: bytes, payload: bytes, stage: str, key: str) -> None:
    """Raise ValueError naming the first check an entry fails (magic, header, version, key, size, checksum)."""
    if magic != MAGIC:
        raise ValueError("not a stage cache entry (no magic line)")
    if not header.endswith(b"\n"):
        raise ValueError("no header")
    header = json.loads(header.decode("utf-8"))
    if not isinstance(header, dict):
        raise ValueError("bad header")
    if header.get("format") != FORMAT_VERSION:
        raise ValueError(f"format {header.get('format')!r}, not {FORMAT_VERSION}")
    if header.get("stage") != stage or header.get("key") != key:
        raise ValueError(f"holds {header.get('stage')!r} {str(header.get('key'))[:12]}..., another key")
    if len(payload) != header.get("payload_bytes"):
        raise ValueError(f"truncated: {len(payload)} of {header.get('payload_bytes')} payload bytes")
    if hashlib.sha256(payload).hexdigest() != header.get("payload_sha256"):
        raise ValueError("payload checksum mismatch")


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# Read once, at import: setting the umask to read it is process-wide, and a file another
# thread made in between would get the wrong mode.
_UMASK = _read_umask()


def _remove_stale_temporaries(folder: Path) -> None:
    """Temporaries left by killed writers: older than an hour (a live write takes seconds),
    whatever host or process made them, so a shared folder is cleaned from any machine."""
    now = time.time()
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return
    for entry in entries:
        if entry.name.startswith(".") and entry.name.endswith(".tmp"):
            try:
                if now - entry.stat().st_mtime > _STALE_TEMP_SECONDS:
                    os.unlink(entry.path)
                    log.warning("stage cache: removed %s, a temporary left by an interrupted write", entry.path)
            except OSError:
                pass

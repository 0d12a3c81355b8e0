"""Refusing truncated volume files before SimpleITK reads them (paper section 2.3).

SimpleITK (ITK's NIfTI reader) fills whatever a cut ``.nii`` or ``.nii.gz`` lacks with
zeros and reports success, and GDCM's series scan silently leaves out a DICOM slice it
cannot parse, so a CT cut short in a copy would read as a plausible volume with a slab
of 0 HU or a missing slice. These checks read the file's own promises instead:

* gzip: the whole stream is decompressed, in chunks (no second copy of the volume in
  memory), so that Python's gzip verifies the end-of-stream marker, the CRC-32 and the
  length trailer. The quick check a build makes of every CT before any work
  (``quick=True``) reads only the NIfTI header and the gzip length trailer: a file cut
  short ends in compressed data, whose last four bytes match the length the header
  implies by chance once in 2**32; anything else falls back to the whole stream. The
  file is checked in full when it is read;
* NIfTI-1 and NIfTI-2 (``.nii``, ``.nii.gz``, ``.hdr``/``.img`` pairs): the data must hold
  at least ``vox_offset + prod(dim) * bitpix / 8`` bytes, from the header's own fields in
  either byte order;
* DICOM: every DICOM file in the folder must belong to a readable series, and the chosen
  series' slice positions must be evenly spaced (no slice missing).
"""

from __future__ import annotations

import gzip
import logging
import math
import os
import struct
import zlib
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from ..errors import InputError, listed

log = logging.getLogger(__name__)

#: Decompression chunk: large enough to be fast, small enough not to matter in memory.
CHUNK_BYTES = 1 << 22

#: Largest tolerated spread of DICOM slice gaps, as a fraction of the median gap.
#: Scanner positions are stored to ~1e-3 mm; one missing slice doubles a gap.
SLICE_GAP_TOLERANCE = 0.1

_GZIP_MAGIC = b"\x1f\x8b"


def _is_gzip(path: Path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(2) == _GZIP_MAGIC


def _gzip_head_and_trailer_length(path: Path, source, n_head: int = 540) -> tuple[bytes, int]:
    """The first ``n_head`` decompressed bytes of a gzip file and its trailer's ISIZE
    (the stream's length modulo 2**32, as the writer stored it)."""
    try:
        with gzip.open(path, "rb") as fh:
            head = fh.read(n_head)
        with open(path, "rb") as fh:
            fh.seek(-4, os.SEEK_END)
            (isize,) = struct.unpack("<I", fh.read(4))
    except (EOFError, OSError, gzip.BadGzipFile, zlib.error, struct.error):
        return b"", -1  # too short or damaged: the full check says what is wrong
    return head, isize


def _head_and_length(path: Path, source, n_head: int = 540) -> tuple[bytes, int]:
    """The first ``n_head`` bytes of the (decompressed) content and its full length.

    A gzip file is decompressed to its end, which makes :mod:`gzip` check the
    end-of-stream marker, the CRC-32 and the stored length; a plain file's length
    is its size on disk.
    """
    if not _is_gzip(path):
        with open(path, "rb") as fh:
            return fh.read(n_head), os.fstat(fh.fileno()).st_size
    try:
        with gzip.open(path, "rb") as fh:
            head = fh.read(n_head)
            length = len(head)
            while chunk := fh.read(CHUNK_BYTES):
                length += len(chunk)
    except EOFError:
        raise InputError(
            source, "truncated: the gzip stream ends before its end marker (the file is incomplete)"
        ) from None
    except (gzip.BadGzipFile, zlib.error) as exc:
        raise InputError(source, f"corrupt gzip stream ({exc}); the file is damaged or incomplete") from None
    return head, length


def nifti_data_extent(header: bytes) -> tuple[int, int, bool] | None:
    """Where a NIfTI header says its voxels are: (vox_offset, data bytes, single file).

    Parameters
    ----------
    header : bytes
        The first 540 bytes (or more) of a NIfTI-1 (348-byte header) or NIfTI-2
        (540-byte header) file, in either byte order.

    Returns
    -------
    (int, int, bool) or None
        Offset of the first voxel, number of voxel bytes, and whether the voxels are
        in the same file (``n+1``/``n+2``) rather than a separate ``.img``; None when
        the bytes are not a NIfTI header with usable dimensions.
    """
    if len(header) < 348:
        return None
    for order in "<>":
        (sizeof_hdr,) = struct.unpack_from(order + "i", header, 0)
        if sizeof_hdr == 348:
            dims = struct.unpack_from(order + "8h", header, 40)
            (bitpix,) = struct.unpack_from(order + "h", header, 72)
            (vox_offset,) = struct.unpack_from(order + "f", header, 108)
            single = header[344:347] == b"n+1"
            break
        if sizeof_hdr == 540 and len(header) >= 540:
            (bitpix,) = struct.unpack_from(order + "h", header, 14)
            dims = struct.unpack_from(order + "8q", header, 16)
            (vox_offset,) = struct.unpack_from(order + "q", header, 168)
            single = header[4:7] == b"n+2"
            break
    else:
        return None
    ndim = dims[0]
    if not 1 <= ndim <= 7 or any(d < 1 for d in dims[1 : ndim + 1]) or bitpix < 1 or not math.isfinite(vox_offset):
        return None  # not a header we can size; SimpleITK will judge it
    n_voxels = math.prod(int(d) for d in dims[1 : ndim + 1])
    return int(vox_offset), (n_voxels * int(bitpix) + 7) // 8, single


def is_nifti_name(path) -> bool:
    """Whether a file name is a NIfTI one (``.nii``, ``.nii.gz``, ``.hdr``, ``.hdr.gz``)."""
    path = Path(path)
    name = path.name.lower()
    return name.endswith((".nii", ".nii.gz", ".hdr", ".hdr.gz"))


#: Files found complete in this process, by :func:`_identity`; a build checks each CT
#: before any work and again when it reads it, and a CT's gzip stream is the slow part.
_VERIFIED: set = set()
_VERIFIED_MAX = 1024


def _identity(path: Path) -> tuple:
    """What changes when a file is replaced or rewritten: resolved path, inode, size, times."""
    st = os.stat(path)
    return os.path.realpath(path), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns


def check_volume_file(path, source=None, cache: bool = True, quick: bool = False) -> None:
    """Raise :class:`InputError` when a volume file is visibly incomplete.

    Any gzip-compressed file is decompressed to its end (stream marker, CRC and
    length checked); a NIfTI file (or a ``.hdr``/``.img`` pair) must hold the
    data size its header implies. Other formats (NRRD, MHA) are left to
    SimpleITK, which already refuses them when short.

    Parameters
    ----------
    path : str or os.PathLike
        The volume file.
    source : str, optional
        Name used in the message (default: the path).
    cache : bool
        Skip a file (and its ``.img`` pair) already found complete in this
        process, unchanged since: same resolved path, inode, size, mtime and ctime.
        A failed check is never remembered.
    quick : bool
        For a single-file ``.nii.gz``: accept the file when its gzip trailer's
        stored length equals the length its NIfTI header implies, without
        decompressing it (see the module's notes); otherwise, or for any other
        file, the full check. A quick pass is not remembered as a full one.
    """
    path = Path(path)
    source = os.fspath(path) if source is None else source
    if not (is_nifti_name(path) or path.name.lower().endswith(".gz")):
        return
    key = _identity(path) if cache else None
    if key is not None and key in _VERIFIED:
        return
    if quick and _quick_complete(path, source):
        return
    data = _check_complete(path, source)
    if key is not None:
        if len(_VERIFIED) >= _VERIFIED_MAX:
            _VERIFIED.clear()
        _VERIFIED.add(key if data is None else key + _identity(data))


def _quick_complete(path: Path, source) -> bool:
    """Whether a single-file ``.nii.gz`` ends in the gzip length its header implies."""
    if not path.name.lower().endswith(".nii.gz") or not _is_gzip(path):
        return False
    head, isize = _gzip_head_and_trailer_length(path, source)
    extent = nifti_data_extent(head)
    if extent is None or not extent[2]:
        return False
    offset, nbytes, _ = extent
    return isize == (offset + nbytes) % 2**32


def _check_complete(path: Path, source) -> Path | None:
    """The checks of :func:`check_volume_file`; returns the separate ``.img`` file, if any."""
    head, length = _head_and_length(path, source)
    if not is_nifti_name(path):
        return None
    extent = nifti_data_extent(head)
    if extent is None:
        return None
    offset, nbytes, single = extent
    pair = None
    if single or not path.name.lower().endswith((".hdr", ".hdr.gz")):
        data, data_source, data_length = path, source, length
    else:  # a .hdr/.img pair (NIfTI "ni1"/"ni2", or Analyze 7.5)
        data = _pair_image(path)
        if data is None:
            raise InputError(source, "the header's voxels belong in a .img file beside it, which is missing")
        data_source, pair = os.fspath(data), data
        _, data_length = _head_and_length(data, data_source, 0)
    need = offset + nbytes
    if data_length < need:
        raise InputError(
            data_source,
            f"truncated: {data_length} bytes of data where the NIfTI header implies {need} "
            f"({nbytes} voxel bytes from offset {offset}); the file is incomplete",
        )
    return pair


def _pair_image(header_path: Path) -> Path | None:
    stem = header_path.name[: -len(".hdr.gz")] if header_path.name.lower().endswith(".gz") else header_path.stem
    for suffix in (".img", ".img.gz", ".IMG"):
        candidate = header_path.with_name(stem + suffix)
        if candidate.is_file():
            return candidate
    return None


def _looks_like_dicom(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            fh.seek(128)
            return fh.read(4) == b"DICM"
    except OSError:
        return False


def check_dicom_series(folder, series_uid, series_files, all_series_files) -> None:
    """Raise :class:`InputError` when a DICOM series folder is visibly incomplete.

    Parameters
    ----------
    folder : path
        The series folder.
    series_uid : str
        The chosen series' instance UID (as GDCM lists it).
    series_files : sequence of str
        The chosen series' files, in GDCM's slice order.
    all_series_files : iterable of str
        Every file GDCM assigned to any series in the folder. A DICOM file (one
        with the ``DICM`` preamble) in none of them could not be parsed; if its
        bytes hold the chosen series' UID it is a cut slice of that series, which
        GDCM would otherwise silently leave out, and is refused. Other such files
        (a DICOMDIR, a non-image object, a slice cut inside its header) are
        named in a warning; a slice among them still shows as a gap in the
        slice positions, which is refused.
    """
    folder = Path(folder)
    known = {os.path.realpath(f) for f in all_series_files}
    orphans = sorted(
        p for p in folder.iterdir()
        if p.is_file() and not p.name.startswith(".") and p.name.upper() != "DICOMDIR"
        and os.path.realpath(p) not in known and _looks_like_dicom(p)
    )
    uid = str(series_uid).encode("ascii", "ignore")
    cut = [p.name for p in orphans if uid and uid in p.read_bytes()]
    if cut:
        raise InputError(
            folder / cut[0],
            f"unreadable DICOM file of the series (truncated or damaged); {len(cut)} such file(s) in the folder: "
            f"{listed(cut)}",
        )
    if orphans:
        log.warning("%s: %d DICOM file(s) in no readable series, not read: %s",
                    folder, len(orphans), listed([p.name for p in orphans]))
    _check_slice_spacing(folder, series_files)


def read_header(path, problem: str = "cannot read the volume's header") -> sitk.ImageFileReader:
    """A reader holding ``path``'s header (size, geometry, metadata), voxels not read.

    Raises
    ------
    InputError
        Naming ``path`` with ``problem`` when SimpleITK cannot read the header.
    """
    reader = sitk.ImageFileReader()
    reader.SetFileName(os.fspath(path))
    try:
        reader.ReadImageInformation()
    except RuntimeError:
        raise InputError(path, problem) from None
    return reader


def _slice_position(path: str) -> tuple[np.ndarray, np.ndarray] | None:
    reader = read_header(path, "unreadable DICOM file (truncated or damaged)")
    keys = set(reader.GetMetaDataKeys())
    if not {"0020|0032", "0020|0037"} <= keys:
        return None
    try:
        position = np.array([float(v) for v in reader.GetMetaData("0020|0032").split("\\")])
        cosines = np.array([float(v) for v in reader.GetMetaData("0020|0037").split("\\")])
    except ValueError:
        return None
    if position.shape != (3,) or cosines.shape != (6,):
        return None
    return position, cosines


def _check_slice_spacing(folder: Path, series_files) -> None:
    found = [_slice_position(f) for f in series_files]
    if len(series_files) < 3 or any(f is None for f in found):
        return  # no positions to compare (SimpleITK then uses the slice order as is)
    normal = np.cross(found[0][1][:3], found[0][1][3:])
    depth = np.array([p @ normal for p, _ in found])
    gaps = np.abs(np.diff(depth))
    typical = float(np.median(gaps))
    if typical <= 0:
        return
    worst = int(np.argmax(np.abs(gaps - typical)))
    if abs(gaps[worst] - typical) > SLICE_GAP_TOLERANCE * typical:
        a, b = Path(series_files[worst]).name, Path(series_files[worst + 1]).name
        raise InputError(
            folder,
            f"uneven DICOM slice spacing: {gaps[worst]:.4g} mm between {a} and {b}, {typical:.4g} mm elsewhere "
            "(a missing or truncated slice?)",
        )

"""CT volumes in, masks out, through SimpleITK (paper section 2.3).

A :class:`CTVolume` holds the voxel array exactly as SimpleITK gives it, in
(z, y, x) order, plus the geometry that places every voxel in the CT frame:
SimpleITK's physical LPS coordinates in millimetres,

    p = origin + direction @ (spacing * (i, j, k)),

where (i, j, k) = (x, y, z) index is the *reverse* of the array order. Every
conversion here is vectorised and honours origin, spacing AND direction, so an
oblique, anisotropic scan lands where the scanner put it.
"""

from __future__ import annotations

import logging
import os
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from ..errors import InputError
from ..outputs import atomic_file
from .completeness import check_dicom_series, check_volume_file, is_nifti_name, read_header

log = logging.getLogger(__name__)

#: Largest tolerated deviation of ``direction.T @ direction`` from the identity.
#: DICOM stores direction cosines to ~6 decimals, NIfTI as float32 quaternions;
#: a sheared (gantry-tilted) or singular matrix is far beyond this.
DIRECTION_TOLERANCE = 1e-4


@dataclass(frozen=True, eq=False)
class CTVolume:
    """A CT volume and the geometry that maps its voxels to LPS millimetres.

    Attributes
    ----------
    array : (nz, ny, nx) ndarray
        Voxel values (HU for a CT), in SimpleITK's array order.
    origin : (3,) ndarray of float64
        LPS position (mm) of the centre of voxel index (0, 0, 0).
    spacing : (3,) ndarray of float64
        Voxel size (mm) along index i, j, k (array axes x, y, z).
    direction : (3, 3) ndarray of float64
        Column c is the LPS direction of index axis c (i, j or k).
    source : str
        Where the volume came from (file name, for messages).
    """

    array: np.ndarray
    origin: np.ndarray
    spacing: np.ndarray
    direction: np.ndarray
    source: str = "CT"
    _ct_from_index: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        origin, spacing, direction = _validated_geometry(self.origin, self.spacing, self.direction, self.source)
        array = np.asarray(self.array)
        if array.ndim != 3:
            raise InputError(self.source, f"expected a 3D volume, got {array.ndim} dimensions")
        object.__setattr__(self, "array", array)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "spacing", spacing)
        object.__setattr__(self, "direction", direction)
        m = np.eye(4)
        m[:3, :3] = direction * spacing[None, :]
        m[:3, 3] = origin
        object.__setattr__(self, "_ct_from_index", m)

    # -- sizes ------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        """Array shape (nz, ny, nx)."""
        return tuple(self.array.shape)

    @property
    def size(self) -> tuple[int, int, int]:
        """SimpleITK size (nx, ny, nz)."""
        return tuple(self.array.shape[::-1])

    @property
    def voxel_volume_mm3(self) -> float:
        return float(np.prod(self.spacing) * abs(np.linalg.det(self.direction)))

    # -- transforms -------------------------------------------------------------------------
    @property
    def ct_from_index(self) -> np.ndarray:
        """4x4 affine taking a continuous index (i, j, k, 1) to LPS mm."""
        return self._ct_from_index.copy()

    @property
    def ct_from_zyx(self) -> np.ndarray:
        """4x4 affine taking an array position (z, y, x, 1) to LPS mm."""
        m = self._ct_from_index.copy()
        m[:3, :3] = m[:3, :3][:, ::-1]
        return m

    def index_to_physical(self, ijk) -> np.ndarray:
        """Continuous index (..., 3) in (i, j, k) = (x, y, z) order -> LPS mm (..., 3)."""
        ijk = np.asarray(ijk, dtype=np.float64)
        return ijk @ self._ct_from_index[:3, :3].T + self.origin

    def physical_to_index(self, points) -> np.ndarray:
        """LPS mm (..., 3) -> continuous index (..., 3) in (i, j, k) order."""
        points = np.asarray(points, dtype=np.float64)
        return np.linalg.solve(self._ct_from_index[:3, :3], (points - self.origin).reshape(-1, 3).T).T.reshape(
            points.shape
        )

    def zyx_to_physical(self, zyx) -> np.ndarray:
        """Array position (..., 3) in (z, y, x) order -> LPS mm (..., 3)."""
        return self.index_to_physical(np.asarray(zyx, dtype=np.float64)[..., ::-1])

    def physical_to_zyx(self, points) -> np.ndarray:
        """LPS mm (..., 3) -> continuous array position (..., 3) in (z, y, x) order."""
        return self.physical_to_index(points)[..., ::-1]

    def contains(self, points, margin_voxels: float = 0.5) -> np.ndarray:
        """Whether LPS points lie inside the volume.

        A point is inside when its continuous index lies within ``margin_voxels``
        of the box of voxel centres, 0 .. n - 1 on every axis; the default 0.5
        is the extent of the voxel cells themselves.
        """
        ijk = self.physical_to_index(points)
        n = np.asarray(self.size, dtype=np.float64)
        return np.all((ijk >= -margin_voxels) & (ijk <= n - 1 + margin_voxels), axis=-1)

    # -- derived volumes ----------------------------------------------------------------------
    def with_array(self, array, source: str | None = None) -> CTVolume:
        """A volume with the same geometry and another array of the same shape."""
        array = np.asarray(array)
        if array.shape != self.array.shape:
            raise InputError(source or self.source, f"array shape {array.shape} differs from {self.array.shape}")
        return CTVolume(array, self.origin, self.spacing, self.direction, source or self.source)

    def to_sitk(self, array=None) -> sitk.Image:
        """A SimpleITK image of ``array`` (default: this volume's) with this geometry."""
        array = self.array if array is None else np.asarray(array)
        if array.shape != self.array.shape:
            raise InputError(self.source, f"array shape {array.shape} differs from {self.array.shape}")
        if array.dtype == bool:
            array = array.astype(np.uint8)
        image = sitk.GetImageFromArray(np.ascontiguousarray(array))
        image.SetOrigin(tuple(float(v) for v in self.origin))
        image.SetSpacing(tuple(float(v) for v in self.spacing))
        image.SetDirection(tuple(float(v) for v in self.direction.ravel()))
        return image

    def describe(self) -> str:
        """One line: size, spacing, memory, value range."""
        a = self.array
        return (
            f"{self.source}: {self.size[0]}x{self.size[1]}x{self.size[2]} voxels of "
            f"{self.spacing[0]:.3g}x{self.spacing[1]:.3g}x{self.spacing[2]:.3g} mm, "
            f"{a.dtype}, {a.nbytes / 2**20:.0f} MiB, values {a.min():.0f}..{a.max():.0f}"
        )


def _validated_geometry(origin, spacing, direction, source):
    try:
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        spacing = np.asarray(spacing, dtype=np.float64).reshape(3)
        direction = np.asarray(direction, dtype=np.float64).reshape(3, 3)
    except (TypeError, ValueError):
        raise InputError(source, "geometry must be a 3-vector origin, 3-vector spacing and 3x3 direction") from None
    if not np.all(np.isfinite(origin)):
        raise InputError(source, f"origin is not finite: {origin.tolist()}")
    if not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
        raise InputError(source, f"degenerate voxel spacing {spacing.tolist()} (must be finite and > 0)")
    if not np.all(np.isfinite(direction)):
        raise InputError(source, "direction matrix is not finite")
    if abs(np.linalg.det(direction)) < 1e-6:
        raise InputError(source, f"direction matrix is singular: {direction.round(6).tolist()}")
    err = np.abs(direction.T @ direction - np.eye(3)).max()
    if err > DIRECTION_TOLERANCE:
        raise InputError(
            source, f"direction matrix is not orthonormal (|D^T D - I| = {err:.2g}); sheared volumes are not supported"
        )
    return origin, spacing, direction


def from_sitk(image: sitk.Image, source: str = "image") -> CTVolume:
    """Wrap a 3D scalar SimpleITK image as a :class:`CTVolume` (the array is copied)."""
    if image.GetDimension() != 3:
        raise InputError(source, f"expected a 3D volume, got a {image.GetDimension()}D image")
    if image.GetNumberOfComponentsPerPixel() != 1:
        raise InputError(source, f"expected one value per voxel, got {image.GetNumberOfComponentsPerPixel()}")
    # Check the geometry before touching the pixels: a bad header is the likelier fault.
    origin, spacing, direction = _validated_geometry(
        image.GetOrigin(), image.GetSpacing(), image.GetDirection(), source
    )
    array = sitk.GetArrayFromImage(image)
    if np.issubdtype(array.dtype, np.complexfloating):
        raise InputError(source, "complex voxel values are not supported")
    if np.issubdtype(array.dtype, np.floating) and not np.all(np.isfinite(array)):
        raise InputError(source, f"{int(np.count_nonzero(~np.isfinite(array)))} voxels are NaN or infinite")
    return CTVolume(array, origin, spacing, direction, source)


def dicom_series_files(folder) -> list:
    """The files of a folder's DICOM series, in slice order, checked complete.

    The largest series is taken when there are several (with a warning).

    Raises
    ------
    InputError
        No series, a single slice, or a visibly incomplete series
        (:func:`~servct_reg.ct.completeness.check_dicom_series`).
    """
    folder = Path(folder)
    reader = sitk.ImageSeriesReader()
    ids = reader.GetGDCMSeriesIDs(str(folder))
    if not ids:
        raise InputError(folder, "no DICOM series found in this folder")
    series = {sid: reader.GetGDCMSeriesFileNames(str(folder), sid) for sid in ids}
    sid = max(ids, key=lambda s: (len(series[s]), s))
    if len(ids) > 1:
        log.warning(
            "%s: %d DICOM series; reading %s (%d files), the largest", folder, len(ids), sid, len(series[sid])
        )
    if len(series[sid]) < 2:
        raise InputError(folder, "the DICOM series has a single slice; a CT volume needs several")
    check_dicom_series(folder, sid, series[sid], [f for files in series.values() for f in files])
    return list(series[sid])


def _read_dicom_series(folder: Path) -> sitk.Image:
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(dicom_series_files(folder))
    return reader.Execute()


def volume_size(path) -> tuple:
    """A CT's (x, y, z) size from its headers, after checking it is complete, without reading voxels.

    For a file, the quick completeness check (a ``.nii.gz``'s header against its
    gzip length trailer; :func:`read_ct` checks the whole stream), then the header;
    for a DICOM folder, the series check of :func:`dicom_series_files`, then the first
    slice's size and the number of slices. Lets a build refuse a bad CT before any work.

    Raises
    ------
    InputError
        Missing, incomplete or unreadable, as in :func:`read_ct`.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if path.is_dir():
        files = dicom_series_files(path)
        first, n = files[0], len(files)
    else:
        check_volume_file(path, quick=True)
        first, n = os.fspath(path), None
    size = tuple(int(v) for v in read_header(first).GetSize())
    if n is not None:
        size = (size[0], size[1], n)  # one slice per file
    return size


def volume_corners(path):
    """The (8, 3) physical corners (LPS mm) of a CT file's voxel grid, from its header
    alone (origin, spacing, direction), or None for a DICOM folder (its slice spacing
    is known only from every slice's position). Lets a build compare a scan's size
    with the CT's before any work."""
    path = Path(path)
    if path.is_dir():
        return None
    header = read_header(os.fspath(path))
    size = np.asarray(header.GetSize(), float)
    spacing = np.asarray(header.GetSpacing(), float)
    direction = np.asarray(header.GetDirection(), float).reshape(3, 3)
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float) * (size - 1)
    return np.asarray(header.GetOrigin(), float) + (corners * spacing) @ direction.T


def read_ct(path) -> CTVolume:
    """Read a CT volume: NIfTI, NRRD, MHA/MHD (any SimpleITK format) or a DICOM series folder.

    Parameters
    ----------
    path : str or os.PathLike
        A volume file, or a folder holding one DICOM series (the largest is
        taken when there are several).

    Returns
    -------
    CTVolume

    Raises
    ------
    InputError
        When the file is missing, unreadable or incomplete (a cut gzip stream, a
        NIfTI file shorter than its header implies, an unparsable or missing
        DICOM slice: :mod:`servct_reg.ct.completeness`), not a 3D scalar volume,
        has NaN voxels, or has degenerate geometry (spacing <= 0 or NaN;
        singular or non-orthonormal direction).
    """
    path = Path(path)
    source = os.fspath(path)
    if not path.exists():
        raise InputError(source, "no such file or folder")
    try:
        image = _read_dicom_series(path) if path.is_dir() else _checked_read(path, source)
    except RuntimeError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        detail = next((ln for ln in lines if "ERROR" in ln), lines[-1] if lines else "")
        detail = re.sub(r"^.*?ERROR:\s*(\w+\(0x[0-9a-fA-F]+\):\s*)?", "", detail).rstrip(" :")
        raise InputError(source, f"cannot read the volume ({detail[:200] or 'unreadable'}); "
                                 "is the file complete and of a supported format?") from None
    ct = from_sitk(image, source)
    log.info("%s", ct.describe())
    if ct.array.min() >= 0:
        log.warning("%s: no negative values; is this CT in Hounsfield units (air is -1000)?", source)
    return ct


def _checked_read(path: Path, source: str) -> sitk.Image:
    """``sitk.ReadImage`` of a volume file checked complete (:func:`check_volume_file`).

    The check decompresses the file to its end, as the read does: SimpleITK and
    zlib release the GIL, so the two run at once. The check's verdict comes first
    (a cut file may read without error, or fail with a message that names no
    cause); SimpleITK's own error (RuntimeError) follows.
    """
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="volume-check")
    checked = pool.submit(check_volume_file, path, source)
    pool.shutdown(wait=False)
    try:
        image = sitk.ReadImage(source)
    except BaseException:
        checked.result()  # the check's verdict first
        raise
    checked.result()
    return image


def check_same_geometry(image: sitk.Image, ct: CTVolume, source) -> None:
    """Raise :class:`InputError` unless ``image`` has ``ct``'s size, origin, spacing and direction.

    Tolerances allow float32 storage (NIfTI) but not a different grid: origin
    within 1e-3 voxel, spacing within 1e-5 relative, direction within 1e-4.
    """
    size = tuple(image.GetSize())
    if image.GetDimension() != 3 or size != ct.size:
        raise InputError(source, f"size {'x'.join(map(str, size))} differs from the CT's {'x'.join(map(str, ct.size))}")
    spacing = np.asarray(image.GetSpacing())
    if np.any(np.abs(spacing - ct.spacing) > 1e-5 * ct.spacing):
        raise InputError(source, f"spacing {spacing.tolist()} differs from the CT's {ct.spacing.tolist()}")
    direction = np.asarray(image.GetDirection()).reshape(3, 3)
    if np.abs(direction - ct.direction).max() > 1e-4:
        raise InputError(source, "direction differs from the CT's")
    shift = np.abs(np.asarray(image.GetOrigin()) - ct.origin).max()
    if shift > 1e-3 * ct.spacing.min():
        raise InputError(source, f"origin differs from the CT's by {shift:.3g} mm")


def read_like(path, ct: CTVolume) -> np.ndarray:
    """Read an image that must share ``ct``'s grid (a label map, a mask); return its array (z, y, x).

    The file is checked complete first, as in :func:`read_ct`.
    """
    path = Path(path)
    source = os.fspath(path)
    if not path.is_file():
        raise InputError(source, "no such file")
    try:
        image = _checked_read(path, source)
    except RuntimeError:
        raise InputError(source, "cannot read the image") from None
    if image.GetNumberOfComponentsPerPixel() != 1:
        raise InputError(source, "expected one value per voxel")
    check_same_geometry(image, ct, source)
    return sitk.GetArrayFromImage(image)


def _check_written(tmp: Path, image: sitk.Image, path: Path) -> None:
    """Refuse a just-written volume that is not whole.

    ITK's NIfTI writer reports a failed ``write()`` (disk full, file size limit)
    only on the console and returns normally, so the temporary is verified before
    it is renamed into place: completeness as for an input
    (:func:`~servct_reg.ct.completeness.check_volume_file`), then the header's
    size; formats without a size promise we can check cheaply are read back.
    """
    try:
        check_volume_file(tmp, os.fspath(path), cache=False)  # a fresh file: always read it
        if is_nifti_name(tmp):
            size = read_header(tmp).GetSize()
        else:
            size = sitk.ReadImage(os.fspath(tmp)).GetSize()  # NRRD/MHA refuse a short file when read
    except (InputError, RuntimeError):
        size = None
    if size is None or tuple(size) != tuple(image.GetSize()):
        raise InputError(path, "cannot write: the written file is incomplete (disk full or file size limit?)")


def write_image(image: sitk.Image, path, force: bool = False) -> Path:
    """Write a SimpleITK image atomically, compressed, refusing an incomplete write.

    The format follows the extension (``.nii.gz``, ``.nrrd``, ``.mha``).

    Raises
    ------
    InputError
        The output's place is refused (:func:`~servct_reg.outputs.atomic_file`) or
        the file could not be written whole; nothing is left behind.
    """
    path = Path(path)
    with atomic_file(path, force=force) as tmp:
        sitk.WriteImage(image, os.fspath(tmp), useCompression=True)
        _check_written(tmp, image, path)
    return path


def write_volume(array, ct: CTVolume, path, force: bool = False) -> Path:
    """Write ``array`` (z, y, x; bool is stored as uint8) with ``ct``'s geometry, atomically.

    The format follows the extension (``.nii.gz``, ``.nrrd``, ``.mha``); an
    incomplete write is refused as in :func:`write_image`.
    """
    return write_image(ct.to_sitk(array), path, force=force)

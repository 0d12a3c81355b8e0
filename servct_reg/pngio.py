"""PNG files of the SERV-CT dataset: 8-bit BGR images and 16-bit fixed-point maps.

Reading checks what a file holds (a PNG at all, bit depth, channel count) and
raises :class:`~servct_reg.errors.InputError` naming the file; OpenCV's own log
chatter about broken files is silenced so that the user sees one line.
Writing goes through :func:`~servct_reg.outputs.atomic_file` with a fixed
compression level, so the same array always gives the same bytes.

Depth (mm) and disparity (px) maps are stored as uint16 holding
``round(value * 256)`` with 0 meaning "no reference" (paper section 2.10,
docs/conventions.md). Rounding is half up, ``floor(value * 256 + 0.5)``, so a value is
stored exactly when it is a multiple of 1/256 and otherwise to its nearest
multiple of 1/256 (ties go up, not to even).
"""

from __future__ import annotations

import contextlib
import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .outputs import atomic_file

#: Fixed zlib level: the same array gives the same bytes, whatever OpenCV's default.
PNG_COMPRESSION = 3
#: Fixed-point scale of the 16-bit maps: uint16 = round(value * SCALE).
SCALE = 256.0
#: Largest storable value (65535 / 256 = 255.99609375 mm or px).
MAX_VALUE = 65535 / SCALE

_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@contextlib.contextmanager
def _quiet_opencv():
    """Silence OpenCV's log while decoding: broken files otherwise print warnings."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(level)


def _read_bytes(path, limit: int = -1) -> bytes:
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = fh.read(limit)
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except IsADirectoryError:
        raise InputError(path, "is a folder, not a PNG file") from None
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror or exc}") from None
    if not data.startswith(_SIGNATURE):
        raise InputError(path, "not a PNG file")
    return data


def read_png(path) -> np.ndarray:
    """Decode a PNG as stored (any depth and channel count, colour in BGR order).

    Raises
    ------
    InputError
        Missing, unreadable, not a PNG, or corrupt.
    """
    data = _read_bytes(path)
    with _quiet_opencv():
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(path, "corrupt PNG (cannot be decoded)")
    return image


def _describe(image: np.ndarray) -> str:
    channels = 1 if image.ndim == 2 else image.shape[2]
    bits = image.dtype.itemsize * 8
    return f"{bits}-bit {channels}-channel"


def read_bgr8(path) -> np.ndarray:
    """Read an 8-bit 3-channel PNG as an (H, W, 3) uint8 BGR array.

    Raises
    ------
    InputError
        Unreadable or corrupt file, or a PNG that is not 8-bit 3-channel.
    """
    image = read_png(path)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise InputError(path, f"expected an 8-bit 3-channel (colour) PNG, got {_describe(image)}")
    return image


def read_uint16(path) -> np.ndarray:
    """Read a 16-bit single-channel PNG as an (H, W) uint16 array.

    Raises
    ------
    InputError
        Unreadable or corrupt file, or a PNG that is not 16-bit single-channel.
    """
    image = read_png(path)
    if image.dtype != np.uint16 or image.ndim != 2:
        raise InputError(path, f"expected a 16-bit single-channel PNG, got {_describe(image)}")
    return image


def read_gray(path) -> np.ndarray:
    """Read a single-channel PNG of 8 or 16 bits as stored (uint8 or uint16)."""
    image = read_png(path)
    if image.ndim != 2 or image.dtype not in (np.uint8, np.uint16):
        raise InputError(path, f"expected a single-channel 8- or 16-bit PNG, got {_describe(image)}")
    return image


def png_size(path) -> tuple:
    """(width, height) of a PNG from its header, without decoding the pixels."""
    data = _read_bytes(path, 24)
    if len(data) < 24 or data[12:16] != b"IHDR":
        raise InputError(path, "corrupt PNG (no IHDR header)")
    width, height = struct.unpack(">II", data[16:24])
    return int(width), int(height)


def _encode(path, image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    if not ok:  # pragma: no cover - OpenCV fails only on unsupported arrays, checked before
        raise InputError(path, "OpenCV could not encode the image as PNG")
    return buf.tobytes()


def _write(path, image: np.ndarray, force: bool) -> None:
    data = _encode(path, np.ascontiguousarray(image))
    with atomic_file(path, force=force) as tmp:
        tmp.write_bytes(data)


def write_bgr8(path, image, force: bool = True) -> None:
    """Write an (H, W, 3) uint8 BGR array as an 8-bit colour PNG (atomic)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise InputError(path, f"image to write must be (H, W, 3) uint8 BGR, got {image.dtype} {image.shape}")
    _write(path, image, force)


def write_gray8(path, image, force: bool = True) -> None:
    """Write an (H, W) uint8 array as an 8-bit single-channel PNG (atomic)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 2:
        raise InputError(path, f"image to write must be (H, W) uint8, got {image.dtype} {image.shape}")
    _write(path, image, force)


def write_uint16(path, array, force: bool = True) -> None:
    """Write an (H, W) uint16 array as a 16-bit single-channel PNG (atomic)."""
    array = np.asarray(array)
    if array.dtype != np.uint16 or array.ndim != 2:
        raise InputError(path, f"map to write must be (H, W) uint16, got {array.dtype} {array.shape}")
    _write(path, array, force)


@dataclass(frozen=True)
class EncodeCounts:
    """Finite values that a 16-bit map cannot hold and that were written as 0.

    Attributes
    ----------
    too_large : int
        Values ``>= 65535.5 / 256`` (they would round past 65535), +inf included.
    negative : int
        Values below 0, -inf included.
    below_resolution : int
        Values in ``[0, 0.5 / 256)``, which round to the "no reference" 0.
    """

    too_large: int = 0
    negative: int = 0
    below_resolution: int = 0

    @property
    def total(self) -> int:
        return self.too_large + self.negative + self.below_resolution

    def __add__(self, other: EncodeCounts) -> EncodeCounts:
        return EncodeCounts(self.too_large + other.too_large, self.negative + other.negative,
                            self.below_resolution + other.below_resolution)

    def describe(self) -> str:
        parts = [(self.too_large, f"above {MAX_VALUE:.3f}"), (self.negative, "negative"),
                 (self.below_resolution, "below 1/512")]
        return ", ".join(f"{n} {what}" for n, what in parts if n)


def encode_subpixel(values) -> tuple:
    """Quantise a float map to the SERV-CT 16-bit fixed point.

    Parameters
    ----------
    values : (H, W) array_like of float
        Depth in mm or disparity in px; NaN means "no reference".

    Returns
    -------
    encoded : (H, W) ndarray of uint16
        ``floor(value * 256 + 0.5)`` (round half up); 0 for NaN and for every
        value that does not fit, which is never wrapped.
    counts : EncodeCounts
        How many finite (or infinite) values did not fit and became 0.
    """
    values = np.asarray(values, dtype=np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        scaled = np.floor(values * SCALE + 0.5)
        fits = (scaled >= 1) & (scaled <= 65535)
        counts = EncodeCounts(
            too_large=int(np.count_nonzero(scaled > 65535)),
            negative=int(np.count_nonzero(values < 0)),
            below_resolution=int(np.count_nonzero((values >= 0) & (scaled < 1))),
        )
    encoded = np.zeros(values.shape, dtype=np.uint16)
    encoded[fits] = scaled[fits].astype(np.uint16)
    return encoded, counts


def decode_subpixel(encoded) -> np.ndarray:
    """Float64 values of a SERV-CT 16-bit map: ``uint16 / 256``, NaN where 0."""
    encoded = np.asarray(encoded)
    out = encoded.astype(np.float64) / SCALE
    out[encoded == 0] = np.nan
    return out

"""Stereo image pairs in a folder, found by name (left*/right* files or left/ right/ folders)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from collections.abc import Iterator

import logging

import cv2
import numpy as np

from ..errors import InputError
from ..sorting import natural_key
from ..outputs import atomic_dir
from .calibrate import CalibrationOptions, StereoView, calibrate_stereo
from .result import StereoCalibration

log = logging.getLogger(__name__)

#: Written beside rectified images: the rectified rig (P1, P2, Q) in SERV-CT's layout.
RECTIFIED_CALIBRATION = "rectified_calibration.json"

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".pnm", ".webp")


@dataclass(frozen=True)
class ImagePair:
    """A left/right image pair found in a folder.

    ``left`` and ``right`` are paths; ``relative_left`` / ``relative_right``
    are their paths relative to the folder (used to keep names on output).
    """

    name: str
    left: Path
    right: Path
    relative_left: Path
    relative_right: Path


def _images_in(folder: Path):
    return sorted(
        (p for p in folder.iterdir()
         if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_SUFFIXES),
        key=lambda p: natural_key(p.name),
    )


def find_image_pairs(folder) -> list:
    """Find stereo pairs in a folder by name.

    Two layouts are recognised:

    - ``left/`` and ``right/`` sub-folders holding images of the same names
      (``left/03.png`` with ``right/03.png``);
    - files named ``left*`` and ``right*`` whose remainders match
      (``left_03.png`` with ``right_03.png``; the prefix is case-insensitive).

    Parameters
    ----------
    folder : path

    Returns
    -------
    list of ImagePair, in natural name order.

    Raises
    ------
    InputError
        Missing folder, no pairs, an image without its partner, or both
        layouts at once.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "not a folder" if folder.exists() else "no such folder")
    subdirs = {p.name.lower(): p for p in folder.iterdir() if p.is_dir()}
    prefixed = {side: [p for p in _images_in(folder) if p.name.lower().startswith(side)]
                for side in ("left", "right")}
    has_dirs = "left" in subdirs and "right" in subdirs
    if has_dirs and (prefixed["left"] or prefixed["right"]):
        raise InputError(folder, "ambiguous: holds both left/ and right/ folders and left*/right* image files")
    pairs = []
    if has_dirs:
        left = {p.name: p for p in _images_in(subdirs["left"])}
        right = {p.name: p for p in _images_in(subdirs["right"])}
        for name, path in left.items():
            if name not in right:
                raise InputError(path, f"no image of the same name in {subdirs['right'].name}/")
        for name, path in right.items():
            if name not in left:
                raise InputError(path, f"no image of the same name in {subdirs['left'].name}/")
        for name in sorted(left, key=natural_key):
            pairs.append(ImagePair(name, left[name], right[name],
                                   left[name].relative_to(folder), right[name].relative_to(folder)))
    else:
        by_suffix = {}
        for side, n in (("left", 4), ("right", 5)):
            found = {}
            for p in prefixed[side]:
                suffix = p.name[n:]
                if suffix in found:
                    raise InputError(p, f"ambiguous: {found[suffix].name} has the same suffix")
                found[suffix] = p
            by_suffix[side] = found
        for side, other in (("left", "right"), ("right", "left")):
            for suffix, path in by_suffix[side].items():
                if suffix not in by_suffix[other]:
                    raise InputError(path, f"no matching {other}* image (expected {other}{suffix})")
        for suffix in sorted(by_suffix["left"], key=natural_key):
            lp, rp = by_suffix["left"][suffix], by_suffix["right"][suffix]
            name = suffix.lstrip("_-. ") or lp.name
            pairs.append(ImagePair(name, lp, rp, lp.relative_to(folder), rp.relative_to(folder)))
    if not pairs:
        raise InputError(folder, "no stereo pairs found (expected left*/right* image files "
                                 "or left/ and right/ folders of images)")
    return pairs


def read_image(path, flags=cv2.IMREAD_COLOR) -> np.ndarray:
    """Read an image with OpenCV, raising :class:`InputError` when it cannot be read."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    image = cv2.imread(str(path), flags)
    if image is None or image.size == 0:
        raise InputError(path, "cannot read image (unsupported or corrupt file)")
    return image


def iter_views(pairs) -> Iterator[StereoView]:
    """Read image pairs lazily as grey :class:`StereoView` s (named by their files)."""
    for pair in pairs:
        yield StereoView(
            pair.name,
            read_image(pair.left, cv2.IMREAD_GRAYSCALE),
            read_image(pair.right, cv2.IMREAD_GRAYSCALE),
            left_source=str(pair.relative_left),
            right_source=str(pair.relative_right),
        )


def calibrate_stereo_folder(folder, options: CalibrationOptions) -> StereoCalibration:
    """:func:`calibrate_stereo` on the image pairs of a folder (:func:`find_image_pairs`)."""
    return calibrate_stereo(iter_views(find_image_pairs(folder)), options, source=folder)



def rectify_folder(calibration: StereoCalibration, pairs, out, force: bool = False) -> Path:
    """Rectify image pairs into ``out``, keeping their names and layout (paper 2.2).

    Grey or colour and 8- or 16-bit images are kept as they are. The rectified
    rig is written beside them as :data:`RECTIFIED_CALIBRATION`. The folder
    appears whole or not at all (:func:`servct_reg.outputs.atomic_dir`).

    Parameters
    ----------
    calibration : StereoCalibration
    pairs : sequence of ImagePair
        From :func:`find_image_pairs`.
    out : path
        Output folder (refused if it exists, unless ``force``).
    force : bool

    Returns
    -------
    pathlib.Path
        ``out``.
    """
    from ..rectify import rectify_pair

    out = Path(out)
    flags = cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH
    inputs = [p for pair in pairs for p in (pair.left, pair.right)]
    with atomic_dir(out, force=force, inputs=inputs) as tmp:
        for k, pair in enumerate(pairs):
            left = read_image(pair.left, flags)
            right = read_image(pair.right, flags)
            rectified = rectify_pair(calibration, left, right, sources=(str(pair.left), str(pair.right)))
            for rel, image in zip((pair.relative_left, pair.relative_right), rectified):
                target = tmp / rel
                target.parent.mkdir(parents=True, exist_ok=True)
                if not cv2.imwrite(str(target), image):
                    raise InputError(out / rel, "cannot write image")
            log.info("rectified %s (%d of %d)", pair.name, k + 1, len(pairs))
        calibration.rectified.write_json(tmp / RECTIFIED_CALIBRATION)
    return out

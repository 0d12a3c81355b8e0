"""The SERV-CT dataset layout: writer and reader (paper section 2.10, docs/conventions.md).

::

    <root>/Experiment_1/Left_rectified/001.png          8-bit BGR
                        Right_rectified/001.png
                        Rectified_calibration/001.json  OpenCV FileStorage JSON: P1, P2, Q
                        Reference_CT/DepthL/001.png     uint16 = round(Z_mm * 256), 0 = none
                                     DepthR/001.png
                                     Disparity/001.png  uint16 = round(d_px * 256), 0 = none
                                     OcclusionL/001.png colour codes (reference.occlusion_to_bgr)
                                     OcclusionR/001.png
    <root>/Experiment_2/... Reference_CT/ and Reference_RGB/

Frame ids are global over the dataset (servcttk reads estimates from one flat
folder by id) and written with at least 3 digits. The reference folders are
named ``Reference_<MODALITY>`` (the public release) or, on request,
``Ground_truth_<MODALITY>`` (what the servcttk evaluation toolkit looks for);
the reader accepts both.

The writer builds the whole dataset in a temporary folder and renames it, so a
failure leaves nothing behind. The reader indexes the files up front (a missing
file is reported before any pixel is read) and loads frames on demand, so
iterating over a full dataset holds one frame in memory at a time.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import pngio
from .errors import InputError
from .outputs import atomic_dir
from .reference import Occlusion, StereoReference, occlusion_from_bgr, occlusion_to_bgr
from .sorting import natural_key
from .stereo import RectifiedStereo

log = logging.getLogger(__name__)

LEFT_DIR = "Left_rectified"
RIGHT_DIR = "Right_rectified"
CALIBRATION_DIR = "Rectified_calibration"
#: Reference folder prefixes: the public release, and the servcttk toolkit's.
NAMINGS = {"reference": "Reference_", "ground_truth": "Ground_truth_"}
#: Map kinds inside a reference folder; the first three are 16-bit fixed point.
VALUE_KINDS = ("DepthL", "DepthR", "Disparity")
OCCLUSION_KINDS = ("OcclusionL", "OcclusionR")
MAP_KINDS = VALUE_KINDS + OCCLUSION_KINDS
#: Beside the experiments, what ``servct-reg build`` adds per frame (paper section 2.7):
#: ``Uncertainty/<Experiment>/DisparityStd``, ``DepthStd`` and the ``Confident`` mask.
UNCERTAINTY_DIR = "Uncertainty"
CONFIDENT_DIR = "Confident"

_EXPERIMENT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_MODALITY_NAME = re.compile(r"^[A-Za-z0-9]+$")  # servcttk splits folder names on "_"
_FRAME_FILE = re.compile(r"^(\d{3,})\.png$")


def frame_name(frame_id: int) -> str:
    """The file stem of a frame id: at least 3 digits (``7`` -> ``"007"``)."""
    return f"{int(frame_id):03d}"


# --------------------------------------------------------------------------
# In-memory types
# --------------------------------------------------------------------------
@dataclass(eq=False)
class ReferenceMaps:
    """Reference maps of one frame for one modality (CT or RGB surface).

    Attributes
    ----------
    depth_left, depth_right : (H, W) ndarray of float64
        z-depth in mm; NaN where there is no reference.
    disparity : (H, W) ndarray of float64
        Left-to-right disparity of the left image in px; NaN where none.
    occlusion_left, occlusion_right : (H, W) ndarray of uint8
        :class:`~servct_reg.reference.Occlusion` codes.
    """

    depth_left: np.ndarray
    depth_right: np.ndarray
    disparity: np.ndarray
    occlusion_left: np.ndarray
    occlusion_right: np.ndarray

    @classmethod
    def from_reference(cls, reference: StereoReference) -> ReferenceMaps:
        """The maps of a rendered :class:`~servct_reg.reference.StereoReference`."""
        return cls(
            depth_left=np.asarray(reference.depth_left, dtype=np.float64),
            depth_right=np.asarray(reference.depth_right, dtype=np.float64),
            disparity=np.asarray(reference.disparity, dtype=np.float64),
            occlusion_left=np.asarray(reference.occlusion_left, dtype=np.uint8),
            occlusion_right=np.asarray(reference.occlusion_right, dtype=np.uint8),
        )

    @property
    def shape(self) -> tuple:
        return self.depth_left.shape

    def values(self, kind: str) -> np.ndarray:
        """The float map of ``kind`` ("DepthL", "DepthR" or "Disparity")."""
        return {"DepthL": self.depth_left, "DepthR": self.depth_right, "Disparity": self.disparity}[kind]

    def occlusion(self, kind: str) -> np.ndarray:
        """The occlusion codes of ``kind`` ("OcclusionL" or "OcclusionR")."""
        return {"OcclusionL": self.occlusion_left, "OcclusionR": self.occlusion_right}[kind]


@dataclass(eq=False)
class Frame:
    """One stereo frame of the dataset.

    Attributes
    ----------
    id : int
        Global frame id (unique over the dataset), written as ``frame_name(id)``.
    left_bgr, right_bgr : (H, W, 3) ndarray of uint8
        Rectified images, BGR.
    stereo : RectifiedStereo
        The rectified rig (P1, P2, Q) of this frame.
    references : dict of str to ReferenceMaps
        Reference maps by modality ("CT", "RGB").
    """

    id: int
    left_bgr: np.ndarray
    right_bgr: np.ndarray
    stereo: RectifiedStereo
    references: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return frame_name(self.id)


@dataclass(eq=False)
class Experiment:
    """An experiment folder: a name such as ``"Experiment_1"`` and its frames.

    When read from disk, ``frames`` is a lazy sequence that loads each frame
    when it is accessed; :attr:`files` then gives the paths without loading.
    """

    name: str
    frames: Sequence

    @property
    def frame_ids(self) -> list:
        if isinstance(self.frames, _LazyFrames):
            return [f.id for f in self.frames.files]
        return [f.id for f in self.frames]

    @property
    def files(self) -> list:
        """The :class:`FrameFiles` of a dataset read from disk (empty for in-memory ones)."""
        return list(self.frames.files) if isinstance(self.frames, _LazyFrames) else []


# --------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class WriteReport:
    """What :func:`write_dataset` wrote.

    Attributes
    ----------
    root : Path
        The dataset folder.
    n_frames : int
        Frames written.
    dropped : dict of str to pngio.EncodeCounts
        Per map kind ("DepthL", "DepthR", "Disparity"), the values that did not
        fit the 16-bit range and were written as 0 ("no reference").
    """

    root: Path
    n_frames: int
    dropped: dict

    @property
    def n_dropped(self) -> int:
        return sum(c.total for c in self.dropped.values())


def _check_map(array, shape, dtype_kind, source) -> np.ndarray:
    array = np.asarray(array)
    if array.shape != shape:
        raise InputError(source, f"map has shape {array.shape} but the calibration is for "
                                 f"{shape[1]}x{shape[0]} (shape {shape})")
    if dtype_kind == "float":
        if not np.issubdtype(array.dtype, np.floating):
            raise InputError(source, f"map must be floating point (NaN = no reference), got {array.dtype}")
    else:
        valid = set(int(c) for c in Occlusion)
        present = set(np.unique(array).tolist())
        if not present <= valid:
            raise InputError(source, f"occlusion codes must be in {sorted(valid)}, got {sorted(present - valid)}")
    return array


def _check_frame(experiment: str, frame: Frame, modalities_dir: dict) -> None:
    """Validate one frame before anything is written; errors name the target file."""
    if not isinstance(frame.stereo, RectifiedStereo):
        raise InputError(f"{experiment}/{CALIBRATION_DIR}/{frame.name}.json", "stereo must be a RectifiedStereo")
    for folder, image in ((LEFT_DIR, frame.left_bgr), (RIGHT_DIR, frame.right_bgr)):
        source = f"{experiment}/{folder}/{frame.name}.png"
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise InputError(source, f"image must be (H, W, 3) uint8 BGR, got {image.dtype} {image.shape}")
        frame.stereo.check_image_size(image.shape, source)
    shape = (frame.stereo.height, frame.stereo.width)
    for modality, maps in frame.references.items():
        if not isinstance(modality, str) or not _MODALITY_NAME.match(modality):
            raise InputError(f"{experiment}/{frame.name}", f"modality must be letters and digits, got {modality!r}")
        if not isinstance(maps, ReferenceMaps):
            raise InputError(f"{experiment}/{frame.name}", f"reference {modality!r} must be ReferenceMaps")
        folder = modalities_dir[modality]
        for kind in VALUE_KINDS:
            _check_map(maps.values(kind), shape, "float", f"{experiment}/{folder}/{kind}/{frame.name}.png")
        for kind in OCCLUSION_KINDS:
            _check_map(maps.occlusion(kind), shape, "code", f"{experiment}/{folder}/{kind}/{frame.name}.png")


def write_dataset(root, experiments, naming: str = "reference", force: bool = False,
                  extras=None, inputs=()) -> WriteReport:
    """Write experiments in the SERV-CT layout (paper section 2.10).

    Parameters
    ----------
    root : str or Path
        The dataset folder to create.
    experiments : sequence of Experiment
        Each with in-memory :class:`Frame` objects; frame ids must be unique
        over the whole dataset.
    naming : {"reference", "ground_truth"}
        Reference folders ``Reference_<MOD>`` (public release) or
        ``Ground_truth_<MOD>`` (servcttk).
    force : bool
        Replace an existing ``root`` (only once the new one is complete).
    extras : callable, optional
        Called with the temporary root once the frames are written, to add files
        outside the experiment folders (reports, uncertainty maps) within the
        same all-or-nothing write.
    inputs : iterable of path, optional
        The files and folders the dataset was made from: ``root`` equal to,
        inside or containing one of them is refused, ``force`` or not
        (:func:`~servct_reg.outputs.atomic_dir`).

    Returns
    -------
    WriteReport
        Includes, per map kind, the values beyond 255.99 (or negative, or below
        1/512) that were written as 0; each kind with any logs one warning.

    Raises
    ------
    InputError
        Existing root without ``force``, bad names, duplicate ids, an image or
        map whose size is not the calibration's. Nothing is left behind.
    """
    if naming not in NAMINGS:
        raise InputError("naming", f"must be one of {sorted(NAMINGS)}, got {naming!r}")
    prefix = NAMINGS[naming]
    root = Path(root)
    experiments = list(experiments)
    seen_names, seen_ids = set(), {}
    for exp in experiments:
        if not isinstance(exp.name, str) or not _EXPERIMENT_NAME.match(exp.name):
            raise InputError(root, f"experiment name {exp.name!r} is not a plain folder name")
        if exp.name in seen_names:
            raise InputError(root, f"experiment {exp.name!r} given twice")
        seen_names.add(exp.name)
        for frame in exp.frames:
            if int(frame.id) < 0:
                raise InputError(f"{exp.name}/{frame.id}", "frame id must be a non-negative integer")
            if frame.name in seen_ids:
                raise InputError(f"{exp.name}/{frame.name}",
                                 f"frame id {frame.name} is also in {seen_ids[frame.name]} (ids are global)")
            seen_ids[frame.name] = exp.name
            _check_frame(exp.name, frame, {m: prefix + m for m in frame.references})

    dropped = {kind: pngio.EncodeCounts() for kind in VALUE_KINDS}
    n_frames = 0
    with atomic_dir(root, force=force, inputs=inputs) as tmp:
        for exp in experiments:
            for frame in exp.frames:
                _write_frame(tmp / exp.name, frame, prefix, dropped)
                n_frames += 1
        if extras is not None:
            extras(tmp)
    for kind, counts in dropped.items():
        if counts.total:
            log.warning("%s: %d %s value(s) do not fit the 16-bit range (%s) and were written as 0 "
                        "(no reference)", root, counts.total, kind, counts.describe())
    return WriteReport(root=root, n_frames=n_frames, dropped=dropped)


def _write_frame(exp_dir: Path, frame: Frame, prefix: str, dropped: dict) -> None:
    name = frame.name
    pngio.write_bgr8(exp_dir / LEFT_DIR / f"{name}.png", frame.left_bgr)
    pngio.write_bgr8(exp_dir / RIGHT_DIR / f"{name}.png", frame.right_bgr)
    calib = exp_dir / CALIBRATION_DIR / f"{name}.json"
    calib.parent.mkdir(parents=True, exist_ok=True)
    frame.stereo.write_json(calib)
    for modality in sorted(frame.references):
        maps = frame.references[modality]
        folder = exp_dir / f"{prefix}{modality}"
        for kind in VALUE_KINDS:
            encoded, counts = pngio.encode_subpixel(maps.values(kind))
            dropped[kind] = dropped[kind] + counts
            pngio.write_uint16(folder / kind / f"{name}.png", encoded)
        for kind, side in zip(OCCLUSION_KINDS, ("left", "right")):
            pngio.write_bgr8(folder / kind / f"{name}.png", occlusion_to_bgr(maps.occlusion(kind), side))


# --------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class FrameFiles:
    """The files of one frame, found by :func:`index_dataset`; nothing is loaded.

    Attributes
    ----------
    id : int
    experiment : str
    left, right, calibration : Path
    references : dict of str to Path
        Reference folder of each modality that has this frame.
    """

    id: int
    experiment: str
    left: Path
    right: Path
    calibration: Path
    references: dict

    @property
    def name(self) -> str:
        return frame_name(self.id)

    def map_path(self, modality: str, kind: str) -> Path:
        """Path of a reference map, e.g. ``map_path("CT", "Disparity")``."""
        return self.references[modality] / kind / f"{self.name}.png"

    def all_pngs(self) -> list:
        """Every PNG of the frame: left, right, then each modality's maps."""
        return [self.left, self.right] + [self.map_path(m, k) for m in sorted(self.references)
                                          for k in MAP_KINDS]

    def image_size(self) -> tuple:
        """(width, height) shared by the frame's PNGs, from their headers.

        The calibration JSON holds no size, so the size is the one most of the
        frame's PNGs agree on (the left image's on a tie); a file that differs
        is an error naming it.
        """
        sizes = [(p, pngio.png_size(p)) for p in self.all_pngs()]
        counts = {}
        for _, size in sizes:
            counts[size] = counts.get(size, 0) + 1
        frame_size = max(counts, key=lambda s: (counts[s], s == sizes[0][1]))
        for path, (w, h) in sizes:
            if (w, h) != frame_size:
                raise InputError(path, f"image is {w}x{h} but the other files of frame {self.name} "
                                       f"are {frame_size[0]}x{frame_size[1]}")
        return frame_size

    def read_stereo(self) -> RectifiedStereo:
        """The rig, with the image size that the frame's PNGs share."""
        return RectifiedStereo.read_json(self.calibration, self.image_size())

    def read_values(self, modality: str, kind: str, stereo: RectifiedStereo) -> np.ndarray:
        """A depth or disparity map as float64 (NaN = no reference), size-checked."""
        path = self.map_path(modality, kind)
        encoded = pngio.read_uint16(path)
        stereo.check_image_size(encoded.shape, path)
        return pngio.decode_subpixel(encoded)

    def read_occlusion(self, modality: str, kind: str, stereo: RectifiedStereo) -> np.ndarray:
        """An occlusion map as :class:`~servct_reg.reference.Occlusion` codes, size-checked."""
        path = self.map_path(modality, kind)
        image = pngio.read_bgr8(path)
        stereo.check_image_size(image.shape, path)
        return occlusion_from_bgr(image, "left" if kind == "OcclusionL" else "right", source=str(path))

    def read_reference(self, modality: str, stereo: RectifiedStereo | None = None) -> ReferenceMaps:
        """All five maps of one modality."""
        stereo = stereo or self.read_stereo()
        return ReferenceMaps(
            depth_left=self.read_values(modality, "DepthL", stereo),
            depth_right=self.read_values(modality, "DepthR", stereo),
            disparity=self.read_values(modality, "Disparity", stereo),
            occlusion_left=self.read_occlusion(modality, "OcclusionL", stereo),
            occlusion_right=self.read_occlusion(modality, "OcclusionR", stereo),
        )

    @property
    def confident_path(self) -> Path:
        """Where the build puts this frame's confident mask:
        ``<root>/Uncertainty/<Experiment>/Confident/<id>.png``."""
        root = self.left.parent.parent.parent  # <root>/<Experiment>/Left_rectified/<id>.png
        return root / UNCERTAINTY_DIR / self.experiment / CONFIDENT_DIR / f"{self.name}.png"

    def read_confident(self, stereo: RectifiedStereo) -> np.ndarray:
        """The frame's confident mask (paper sections 2.7 and 3) as a bool array.

        Parameters
        ----------
        stereo : RectifiedStereo
            The frame's rig (its image size is checked).

        Returns
        -------
        (H, W) ndarray of bool
            True where the mask holds 255.

        Raises
        ------
        InputError
            Missing file, not an 8-bit single-channel PNG, another size than the
            frame's, or a value other than 0 and 255 (naming the first pixel).
        """
        path = self.confident_path
        if not path.is_file():
            raise InputError(path, "confident mask not found")
        image = pngio.read_gray(path)
        if image.dtype != np.uint8:
            raise InputError(path, "expected an 8-bit single-channel PNG (0 or 255), got 16-bit 1-channel")
        stereo.check_image_size(image.shape, path)
        odd = (image != 0) & (image != 255)
        if odd.any():
            row, col = (int(i) for i in np.argwhere(odd)[0])
            raise InputError(path, f"confident mask holds {int(image[row, col])} at row {row}, column {col} "
                                   "(only 0 and 255 are allowed)")
        return image == 255

    def load(self) -> Frame:
        """Read the whole frame: images, calibration and every modality."""
        stereo = self.read_stereo()
        left = pngio.read_bgr8(self.left)
        stereo.check_image_size(left.shape, self.left)
        right = pngio.read_bgr8(self.right)
        stereo.check_image_size(right.shape, self.right)
        refs = {m: self.read_reference(m, stereo) for m in sorted(self.references)}
        return Frame(id=self.id, left_bgr=left, right_bgr=right, stereo=stereo, references=refs)


class _LazyFrames(Sequence):
    """Frames of an experiment on disk, each read when accessed (not cached)."""

    def __init__(self, files):
        self.files = tuple(files)

    def __len__(self):
        return len(self.files)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [f.load() for f in self.files[index]]
        return self.files[index].load()


def _frame_ids(folder: Path) -> dict:
    """Frame ids of the PNGs in a folder (non-frame files are an error)."""
    ids = {}
    for p in sorted(folder.iterdir()):
        if p.name.startswith("."):
            continue
        m = _FRAME_FILE.match(p.name)
        if not m or not p.is_file():
            raise InputError(p, "unexpected entry: frame files are named like 001.png")
        ids[int(m.group(1))] = p
    return ids


def _reference_folders(exp_dir: Path) -> dict:
    folders = {}
    for p in sorted(exp_dir.iterdir()):
        for prefix in NAMINGS.values():
            if p.is_dir() and p.name.startswith(prefix):
                modality = p.name[len(prefix):]
                if not _MODALITY_NAME.match(modality):
                    raise InputError(p, "reference folder must be named Reference_<MODALITY> "
                                        "or Ground_truth_<MODALITY> with a letters-and-digits modality")
                if modality in folders:
                    raise InputError(p, f"modality {modality} also has {folders[modality].name}; keep one")
                folders[modality] = p
    return folders


def _index_experiment(exp_dir: Path) -> list:
    for sub in (LEFT_DIR, RIGHT_DIR, CALIBRATION_DIR):
        if not (exp_dir / sub).is_dir():
            raise InputError(exp_dir / sub, "missing folder")
    left = _frame_ids(exp_dir / LEFT_DIR)
    right = _frame_ids(exp_dir / RIGHT_DIR)
    if not left:
        raise InputError(exp_dir / LEFT_DIR, "no frames (expected files like 001.png)")
    for fid in sorted(set(left) ^ set(right)):
        missing = (exp_dir / (RIGHT_DIR if fid in left else LEFT_DIR) / f"{frame_name(fid)}.png")
        raise InputError(missing, "file not found (the other rectified image exists)")
    refs = _reference_folders(exp_dir)
    has = {m: set() for m in refs}
    for modality, folder in refs.items():
        per_kind = {}
        for kind in MAP_KINDS:
            if not (folder / kind).is_dir():
                raise InputError(folder / kind, "missing folder")
            per_kind[kind] = _frame_ids(folder / kind)
        ids = set().union(*per_kind.values())
        for fid in sorted(ids):
            if fid not in left:
                raise InputError(folder / "OcclusionL" / f"{frame_name(fid)}.png",
                                 f"reference for frame {frame_name(fid)}, which has no {LEFT_DIR} image")
            for kind in MAP_KINDS:
                if fid not in per_kind[kind]:
                    raise InputError(folder / kind / f"{frame_name(fid)}.png", "file not found")
        has[modality] = ids
    frames = []
    for fid, left_path in sorted(left.items()):
        calib = exp_dir / CALIBRATION_DIR / f"{frame_name(fid)}.json"
        if not calib.is_file():
            raise InputError(calib, "file not found")
        frames.append(FrameFiles(
            id=fid, experiment=exp_dir.name, left=left_path, right=right[fid], calibration=calib,
            references={m: refs[m] for m in sorted(refs) if fid in has[m]},
        ))
    return frames


def index_dataset(root) -> list:
    """Find every experiment and frame of a SERV-CT folder without reading pixels.

    An experiment is any sub-folder holding ``Left_rectified``; experiments are
    in natural order (``Experiment_2`` before ``Experiment_10``).

    Returns
    -------
    list of (str, list of FrameFiles)
        Experiment name and its frames in id order.

    Raises
    ------
    InputError
        Not a folder, no experiment, a missing file or folder, a frame id used
        by two experiments, or both namings for one modality.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "dataset folder not found" if not root.exists() else "not a folder")
    exp_dirs = sorted((p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")
                       and (p / LEFT_DIR).is_dir()), key=lambda p: natural_key(p.name))
    if not exp_dirs:
        raise InputError(root, f"no experiment folders (sub-folders with {LEFT_DIR}/) found")
    out, owner = [], {}
    for exp_dir in exp_dirs:
        frames = _index_experiment(exp_dir)
        for f in frames:
            if f.id in owner:
                raise InputError(f.left, f"frame id {f.name} is also in {owner[f.id]} (ids must be global)")
            owner[f.id] = exp_dir.name
        out.append((exp_dir.name, frames))
    return out


def read_dataset(root) -> list:
    """Read a SERV-CT dataset (either reference folder naming).

    The file structure is checked at once; pixels are read lazily, frame by
    frame, when ``experiment.frames[i]`` is accessed or iterated.

    Returns
    -------
    list of Experiment
        With lazy ``frames`` (each access reads and validates that frame:
        sizes against the calibration, 16-bit maps, occlusion colours).
    """
    return [Experiment(name, _LazyFrames(frames)) for name, frames in index_dataset(root)]

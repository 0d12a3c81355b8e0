"""The phantom's ground truth: ``truth/truth.json`` and a reader.

The truth folder sits beside the case folder (never inside it), so that the
pipeline cannot read it; tests of every stage read it to measure errors:

``truth/truth.json``
    ``rig``: the raw stereo rig (K1, D1, K2, D2, R, T with ``x_right = R x_left + T``,
    image size) that calibration should recover; ``rectification``: R1, R2, P1,
    P2, Q from ``cv2.stereoRectify`` with the recorded alpha and flags;
    ``endoscope``: viewing angle, diameter, the pinhole offset along the shaft;
    ``ct``: the scanner model and the grid (origin, spacing, direction, size);
    ``surface``: what the true surface means; per frame (``frames``): the raw
    left and right and the rectified left ``cam_from_ct`` (the dataset's
    camera), the shaft axis (point, unit direction from handle to tip), the tip
    face (centre, normal), pupils, pinholes, the true and the clicked marks, the
    painted edits, the simulated manual alignments, the surface file and what
    the view shows; with a textured scan (Experiment 2), ``ct_from_scan`` per
    frame (the same for every frame: the CT grid stays put) and a top-level
    ``scan`` block (files, the fascia state scanned, the scan's options and
    figures, :mod:`.scan`).
``truth/surface_NNN.ply``
    True anatomy surface (CT LPS mm, material per face; the endoscope excluded),
    one per anatomy state (fascia present or not), named after the first frame
    that has it.
``truth/reference/<Experiment>/``
    The SERV-CT layout: rectified images (the raw ones through the true
    rectification) and reference maps rendered from the true surface with the
    true rectified pose and rig (:func:`servct_reg.reference.render_reference`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..jsonio import read_json, to_jsonable
from ..markups import Marks
from ..outputs import atomic_file
from ..stereo import RectifiedStereo
from .optics import RawStereoRig
from .surface import TrueSurface

TRUTH_FILE = "truth.json"
FORMAT_VERSION = 1


def write_truth(path, doc: dict) -> None:
    """Write ``truth.json`` atomically (sorted keys: same truth, same bytes)."""
    with atomic_file(path, force=True) as tmp:
        tmp.write_text(json.dumps(to_jsonable(doc), indent=1, sort_keys=True) + "\n", encoding="utf-8")


def _array(node, shape=None):
    arr = np.asarray(node, dtype=np.float64)
    return arr if shape is None else arr.reshape(shape)


@dataclass(frozen=True, eq=False)
class FrameTruth:
    """The truth of one frame (all positions in CT LPS mm)."""

    id: int
    view: str
    fascia: bool
    left_raw_from_ct: np.ndarray
    right_raw_from_ct: np.ndarray
    cam_from_ct: np.ndarray  # the rectified left camera (the dataset's camera)
    shaft_point: np.ndarray
    shaft_direction: np.ndarray
    tip_centre: np.ndarray
    tip_normal: np.ndarray
    pupils: np.ndarray
    pinholes: np.ndarray
    pinhole_offset_mm: float
    marks_true: Marks
    marks_clicked: Marks
    surface_path: Path
    doc: dict
    ct_from_scan: np.ndarray | None = None  # the textured scan's frame to CT (Experiment 2), or None

    def surface(self) -> TrueSurface:
        """Load this frame's true surface."""
        return TrueSurface.read_ply(self.surface_path)


@dataclass(frozen=True, eq=False)
class Truth:
    """Everything ``truth.json`` holds, with the rig and rectification as objects.

    Attributes
    ----------
    root : Path
        The truth folder.
    rig : RawStereoRig
    R1, R2, P1, P2, Q : ndarray
        The true rectification.
    stereo : RectifiedStereo
        The true rectified rig (P1, P2, Q).
    frames : list of FrameTruth
    doc : dict
        The whole JSON document.
    """

    root: Path
    rig: RawStereoRig
    R1: np.ndarray
    R2: np.ndarray
    stereo: RectifiedStereo
    frames: list
    doc: dict

    @property
    def P1(self) -> np.ndarray:
        return self.stereo.P1

    @property
    def P2(self) -> np.ndarray:
        return self.stereo.P2

    @property
    def Q(self) -> np.ndarray:
        return self.stereo.Q

    def frame(self, frame_id: int) -> FrameTruth:
        for f in self.frames:
            if f.id == int(frame_id):
                return f
        raise KeyError(f"no frame {frame_id} in the truth")

    @property
    def scan(self) -> dict | None:
        """The ``scan`` block of the truth (files, ``ct_from_scan``, figures), or None without a scan."""
        return self.doc.get("scan")

    @property
    def reference_dir(self) -> Path:
        """The SERV-CT dataset of the true reference maps (holds one experiment folder)."""
        return self.root / self.doc["reference"]["root"]


def load_truth(path) -> Truth:
    """Read a phantom's truth folder (or its ``truth.json``).

    Raises
    ------
    InputError
        Missing or unreadable file, or a document of another format version.
    """
    path = Path(path)
    file = path / TRUTH_FILE if path.is_dir() else path
    doc = read_json(file)
    if doc.get("format_version") != FORMAT_VERSION:
        raise InputError(file, f"unknown truth format version {doc.get('format_version')!r}")
    root = file.parent
    r = doc["rig"]
    rig = RawStereoRig(_array(r["K1"], (3, 3)), _array(r["D1"]), _array(r["K2"], (3, 3)), _array(r["D2"]),
                       _array(r["R"], (3, 3)), _array(r["T"]), tuple(r["image_size"]))
    rect = doc["rectification"]
    mats = {k: _array(rect[k]) for k in ("R1", "R2", "P1", "P2", "Q")}
    stereo = RectifiedStereo.from_matrices(mats["P1"], mats["P2"], rig.image_size, Q=mats["Q"], source=str(file))
    frames = []
    for f in doc["frames"]:
        def marks(node, source):
            return Marks(_array(node["left_camera"]), _array(node["right_camera"]), _array(node["target"]),
                         source=source)

        frames.append(FrameTruth(
            id=int(f["id"]), view=f["view"]["name"], fascia=bool(f["fascia"]),
            left_raw_from_ct=_array(f["left_raw_from_ct"], (4, 4)),
            right_raw_from_ct=_array(f["right_raw_from_ct"], (4, 4)),
            cam_from_ct=_array(f["cam_from_ct"], (4, 4)),
            shaft_point=_array(f["shaft_axis"]["point"]), shaft_direction=_array(f["shaft_axis"]["direction"]),
            tip_centre=_array(f["tip_face"]["centre"]), tip_normal=_array(f["tip_face"]["normal"]),
            pupils=_array(f["pupils"], (2, 3)), pinholes=_array(f["pinholes"], (2, 3)),
            pinhole_offset_mm=float(f["pinhole_offset_mm"]),
            marks_true=marks(f["marks_true"], f"{file} marks_true"),
            marks_clicked=marks(f["marks_clicked"], f"{file} marks_clicked"),
            surface_path=root / f["surface"], doc=f,
            ct_from_scan=_array(f["ct_from_scan"], (4, 4)) if "ct_from_scan" in f else None,
        ))
    return Truth(root, rig, mats["R1"], mats["R2"], stereo, frames, doc)

"""The calibration-check phantom's truth: ``truth/truth.json`` and its reader.

``truth.json`` (sorted keys, mm, LPS CT coordinates):

``object``
    board (inner corners), square, plate, the beads (name, sRGB, centre in board mm,
    diameter) and the posts;
``ct_from_board``, ``beads_ct`` (name -> centre), ``corners_ct`` (the inner corners in
    OpenCV order), ``board_plane_ct`` (a point and the unit normal pointing out of the
    printed face);
``ct``
    the grid (origin, spacing, direction, size), the object's HU and the scanner model;
``photos``
    per photo: file, K, cam_from_board (OpenCV axes, pixel centres at integers), size,
    and its exposure, focus blur and hand shake;
``endoscope``
    ``cam_from_ct`` (the rectified left camera of ``check/calib.json``),
    ``left_raw_from_ct``, ``right_raw_from_ct``, ``left_raw_from_board``,
    ``tip_face_centre``, ``shaft_direction`` (unit, handle to tip), ``face_normal``,
    ``pupils``, ``pinholes``, ``pinhole_offset_mm`` (pinholes = pupils - offset * shaft
    direction), ``baseline_mm``, ``angle_deg``, ``diameter_mm``;
``marks_true``, ``marks_written``; ``rig`` (the true raw rig) and ``rectification``
    (that of ``check/calib.json``); ``experiment``, ``seed``, ``generator``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from servct_reg.errors import InputError
from servct_reg.jsonio import read_json, to_jsonable
from servct_reg.outputs import atomic_file

from ..object import Bead, CalibrationObject

TRUTH_FILE = "truth.json"
FORMAT_VERSION = 1


def write_check_truth(path, doc: dict) -> None:
    """Write ``truth.json`` atomically (sorted keys: same truth, same bytes)."""
    with atomic_file(path, force=True) as tmp:
        tmp.write_text(json.dumps(to_jsonable(doc), indent=1, sort_keys=True) + "\n", encoding="utf-8")


@dataclass(frozen=True, eq=False)
class PhotoTruth:
    """One photo: ``file`` (name in ``check/photos``), ``K`` (3, 3), ``cam_from_board`` (4, 4),
    ``size`` (width, height)."""

    file: str
    K: np.ndarray
    cam_from_board: np.ndarray
    size: tuple


@dataclass(frozen=True, eq=False)
class EndoscopeTruth:
    """The endoscope in the object's CT (see the module notes for each field)."""

    cam_from_ct: np.ndarray
    left_raw_from_ct: np.ndarray
    right_raw_from_ct: np.ndarray
    left_raw_from_board: np.ndarray
    tip_face_centre: np.ndarray
    shaft_direction: np.ndarray
    face_normal: np.ndarray
    pupils: np.ndarray
    pinholes: np.ndarray
    pinhole_offset_mm: float
    baseline_mm: float
    angle_deg: float
    diameter_mm: float


@dataclass(frozen=True, eq=False)
class CheckTruth:
    """What :func:`load_check_truth` returns.

    Attributes
    ----------
    path : pathlib.Path
    experiment, seed : int
    preset : str
    object : CalibrationObject
        With the true bead centres (board mm).
    ct_from_board : (4, 4) ndarray
    beads_ct : dict of name -> (3,) ndarray
    corners_ct : (N, 3) ndarray
    board_normal_ct, board_point_ct : (3,) ndarray
        The printed face in CT (normal pointing out of it, towards the beads).
    photos : list of PhotoTruth
    endoscope : EndoscopeTruth
    doc : dict
        The whole file.
    """

    path: Path
    experiment: int
    seed: int
    preset: str
    object: CalibrationObject
    ct_from_board: np.ndarray
    beads_ct: dict
    corners_ct: np.ndarray
    board_normal_ct: np.ndarray
    board_point_ct: np.ndarray
    photos: list
    endoscope: EndoscopeTruth
    doc: dict = field(repr=False)

    @property
    def pinhole_offset_mm(self) -> float:
        return self.endoscope.pinhole_offset_mm

    @property
    def bead_centres_ct(self) -> np.ndarray:
        """(K, 3) bead centres in CT, in the object's bead order."""
        return np.array([self.beads_ct[name] for name in self.object.bead_names])


def _arr(node, shape, where):
    try:
        return np.asarray(node, dtype=np.float64).reshape(shape)
    except (TypeError, ValueError):
        raise InputError(where, f"expected numbers of shape {shape}") from None


def load_check_truth(path) -> CheckTruth:
    """Read the phantom's truth.

    Parameters
    ----------
    path : str or Path
        ``truth.json`` or the ``truth`` folder holding it.

    Returns
    -------
    CheckTruth

    Raises
    ------
    InputError
        Missing or malformed file.
    """
    path = Path(path)
    if path.is_dir():
        path = path / TRUTH_FILE
    doc = read_json(path)
    src = str(path)
    try:
        o = doc["object"]
        beads = tuple(Bead(b["name"], tuple(int(v) for v in b["rgb"]), tuple(float(v) for v in b["centre_mm"]),
                           float(b["diameter_mm"])) for b in o["beads"])
        obj = CalibrationObject(board=tuple(int(v) for v in o["board"]), square_mm=float(o["square_mm"]),
                                plate_mm=tuple(float(v) for v in o["plate_mm"]),
                                plate_origin_mm=tuple(float(v) for v in o["plate_origin_mm"]), beads=beads)
        e = doc["endoscope"]
        endoscope = EndoscopeTruth(
            cam_from_ct=_arr(e["cam_from_ct"], (4, 4), src), left_raw_from_ct=_arr(e["left_raw_from_ct"], (4, 4), src),
            right_raw_from_ct=_arr(e["right_raw_from_ct"], (4, 4), src),
            left_raw_from_board=_arr(e["left_raw_from_board"], (4, 4), src),
            tip_face_centre=_arr(e["tip_face_centre"], (3,), src),
            shaft_direction=_arr(e["shaft_direction"], (3,), src),
            face_normal=_arr(e["face_normal"], (3,), src), pupils=_arr(e["pupils"], (2, 3), src),
            pinholes=_arr(e["pinholes"], (2, 3), src), pinhole_offset_mm=float(e["pinhole_offset_mm"]),
            baseline_mm=float(e["baseline_mm"]), angle_deg=float(e["angle_deg"]), diameter_mm=float(e["diameter_mm"]))
        photos = [PhotoTruth(p["file"], _arr(p["K"], (3, 3), src), _arr(p["cam_from_board"], (4, 4), src),
                             tuple(int(v) for v in p["size"])) for p in doc["photos"]]
        return CheckTruth(
            path=path, experiment=int(doc["experiment"]), seed=int(doc["seed"]), preset=str(doc["generator"]["preset"]),
            object=obj, ct_from_board=_arr(doc["ct_from_board"], (4, 4), src),
            beads_ct={k: _arr(v, (3,), src) for k, v in doc["beads_ct"].items()},
            corners_ct=_arr(doc["corners_ct"], (-1, 3), src),
            board_normal_ct=_arr(doc["board_plane_ct"]["normal"], (3,), src),
            board_point_ct=_arr(doc["board_plane_ct"]["point"], (3,), src),
            photos=photos, endoscope=endoscope, doc=doc)
    except (KeyError, TypeError) as exc:
        raise InputError(src, f"not a calibration-check truth file (missing or malformed {exc})") from None

"""Generate the calibration-check phantom (paper 2.5): the files a user would have, and the truth.

::

    OUT/check/check.toml                 the CHECK.toml of this phantom (docs/calibration_check.md)
              ct.nii.gz                  the object's CT with the endoscope in view (int16 HU, LPS)
              photos/IMG_0001.jpg ...    phone-like photographs around the object
              endoscope/left.png, right.png   the endoscope's raw stereo pair of the board
              calib.json                 the stereo calibration (servct_reg.calibration format)
              marks.mrk.json             left_camera, right_camera, target in the CT (as a case's)
    OUT/truth/truth.json                 (:mod:`.truth`)

The endoscope, its raw rig and the effective pinhole depth are those of
``servct-reg phantom --experiment E --seed S`` (:func:`servct_reg.phantom.generate.phantom_rig`,
:func:`~servct_reg.phantom.generate.pinhole_offset`, the same viewing angle and shaft).
``calib.json`` is, by default for the full preset, the calibration that ``servct-reg build``
computes from that case's chessboard folder (the same pairs, calibrated the same way), and
for the small preset the true rig (rectified as the case's calibration rectifies: alpha 0,
zero disparity), which is faster. Every random draw comes from a generator seeded by
(seed, experiment, purpose): same options, same bytes.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from servct_reg import frames, pngio
from servct_reg.calibration import CalibrationOptions, StereoCalibration
from servct_reg.calibration.calibrate import StereoView, calibrate_stereo
from servct_reg.errors import InputError
from servct_reg.markups import Marks, write_marks
from servct_reg.outputs import atomic_dir, refuse_existing
from servct_reg.phantom.ct import CTModel, to_image, write_nifti
from servct_reg.phantom.endoscope import Endoscope, place_endoscope
from servct_reg.phantom.generate import (BOARD, SCOPE_ANGLE_DEG, SQUARE_MM, calibration_chessboards, phantom_rig,
                                         pinhole_offset)
from servct_reg.phantom.imaging import ImagingOptions

from ..check_file import format_check
from .endoscope_view import endoscope_pose, render_endoscope_pair
from .layout import default_object, solid
from .object_ct import CHECK_GEOMETRY, ObjectHU, check_grid, object_ct
from .photos import plan_photos, render_shot, table_texture
from .truth import FORMAT_VERSION, TRUTH_FILE, write_check_truth

log = logging.getLogger(__name__)

_TAG = 0xC4EC  # keeps these random streams apart from servct-reg phantom's
JPEG_QUALITY = 92


@dataclass(frozen=True)
class CheckPreset:
    """Photos and CT grid of a preset."""

    name: str
    n_photos: int
    photo_size: tuple
    calibration: str


PRESETS = {
    "full": CheckPreset("full", 24, (1600, 1200), "chessboards"),
    "small": CheckPreset("small", 10, (800, 600), "rig"),
}


@dataclass(frozen=True)
class CheckPhantomOptions:
    """What to generate.

    Attributes
    ----------
    experiment : {1, 2}
        Whose endoscope, rig and pinhole offset (``servct-reg phantom --experiment``).
    seed : int
    preset : {"full", "small"}
        full: 24 photos at 1600x1200, the O-arm grid (0.42 x 0.42 x 0.78 mm); small:
        10 photos at 800x600, about 1 mm voxels (tests).
    n_photos : int or None
        Override the preset's number of photos.
    photo_size : (int, int) or None
        Override the preset's photo size (width, height).
    calibration : {"chessboards", "rig"} or None
        ``calib.json`` from the case's chessboard pairs (as ``servct-reg build`` computes
        it) or the true rig; None: the preset's choice.
    mark_sigma_mm : float
        Error per axis of the clicked camera marks within the tip face (0: the true pupils).
    oblique : bool
        Give the CT an oblique direction.
    ct_model : CTModel
    object_hu : ObjectHU
    imaging : ImagingOptions
        The endoscope's light, lens and sensor.
    """

    experiment: int = 1
    seed: int = 0
    preset: str = "full"
    n_photos: int | None = None
    photo_size: tuple | None = None
    calibration: str | None = None
    mark_sigma_mm: float = 0.0
    oblique: bool = True
    ct_model: CTModel = field(default_factory=CTModel)
    object_hu: ObjectHU = field(default_factory=ObjectHU)
    imaging: ImagingOptions = field(default_factory=ImagingOptions)

    def __post_init__(self):
        if self.experiment not in (1, 2):
            raise InputError("--experiment", f"must be 1 or 2, got {self.experiment!r}")
        if self.preset not in PRESETS:
            raise InputError("--preset", f"must be one of {sorted(PRESETS)}, got {self.preset!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise InputError("--seed", f"must be a non-negative integer, got {self.seed!r}")
        if self.n_photos is not None and not (isinstance(self.n_photos, int) and 3 <= self.n_photos <= 200):
            raise InputError("photos", f"number of photos must be an integer from 3 to 200, got {self.n_photos!r}")
        if self.calibration not in (None, "chessboards", "rig"):
            raise InputError("calibration", f"must be 'chessboards' or 'rig', got {self.calibration!r}")
        if not (math.isfinite(self.mark_sigma_mm) and self.mark_sigma_mm >= 0):
            raise InputError("mark_sigma_mm", f"must be a non-negative number, got {self.mark_sigma_mm!r}")

    @property
    def photos(self) -> tuple:
        """(number, (width, height)) of the photos."""
        p = PRESETS[self.preset]
        return int(self.n_photos or p.n_photos), tuple(int(v) for v in (self.photo_size or p.photo_size))

    @property
    def calibration_source(self) -> str:
        return self.calibration or PRESETS[self.preset].calibration


@dataclass(frozen=True)
class CheckPhantomResult:
    """Where the phantom went and how long each stage took (seconds)."""

    root: Path
    check_toml: Path
    truth_dir: Path
    timings: dict


def _rng(*key) -> np.random.Generator:
    return np.random.default_rng([_TAG, *(int(k) for k in key)])


def _seed(*key) -> int:
    return int(np.random.SeedSequence([_TAG, *(int(k) for k in key)]).generate_state(1, dtype=np.uint32)[0] >> 1)


def _on_the_table(rng) -> np.ndarray:
    """ct_from_board's rotation: the printed face up on a supine-style table (board z, into
    the board, along LPS +y, posterior), turned about the vertical and tilted a little."""
    base = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # columns: board x, y, z in CT
    yaw = Rotation.from_rotvec(np.radians(rng.uniform(0.0, 360.0)) * np.array([0.0, 1.0, 0.0]))
    axis = rng.normal(size=3)
    tilt = Rotation.from_rotvec(np.radians(rng.uniform(0.5, 3.0)) * axis / np.linalg.norm(axis))
    return (tilt * yaw).as_matrix() @ base


def rig_calibration(rig, board=BOARD, square_mm=SQUARE_MM) -> StereoCalibration:
    """The true raw rig as a :class:`StereoCalibration`, rectified as the case's calibration is
    (alpha 0, zero disparity)."""
    rect = rig.rectify(alpha=0.0, flags=cv2.CALIB_ZERO_DISPARITY)
    T = np.asarray(rig.T, dtype=np.float64).reshape(3, 1)
    t = T.ravel()
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ rig.R
    F = np.linalg.inv(rig.K2).T @ E @ np.linalg.inv(rig.K1)
    return StereoCalibration(
        K1=np.asarray(rig.K1, float), D1=np.asarray(rig.D1, float).reshape(1, -1), K2=np.asarray(rig.K2, float),
        D2=np.asarray(rig.D2, float).reshape(1, -1), R=np.asarray(rig.R, float), T=T, E=E, F=F / F[2, 2],
        image_size=tuple(int(v) for v in rig.image_size), R1=rect.R1, R2=rect.R2, P1=rect.P1, P2=rect.P2, Q=rect.Q,
        rectified=rect.stereo, rms_left=0.0, rms_right=0.0, rms_stereo=0.0, row_error_rms=0.0, row_error_max=0.0,
        board=tuple(board), square_mm=float(square_mm), alpha=0.0, zero_disparity=True,
        distortion_note="the phantom's true rig (no calibration run)")


def chessboard_calibration(experiment: int, seed: int, imaging: ImagingOptions) -> StereoCalibration:
    """The calibration ``servct-reg build`` computes from the case's chessboard folder of
    ``servct-reg phantom --experiment experiment --seed seed``."""
    views = [StereoView(f"{k:02d}", pair.left_bgr, pair.right_bgr, f"left/{k:02d}.png", f"right/{k:02d}.png")
             for k, pair in enumerate(calibration_chessboards(experiment, seed, imaging=imaging), start=1)]
    return calibrate_stereo(views, CalibrationOptions(board=BOARD, square_mm=SQUARE_MM), source="calibration")


def generate_check_phantom(out, options: CheckPhantomOptions = CheckPhantomOptions(), force: bool = False):
    """Write the calibration-check phantom and its truth (see the module notes).

    Parameters
    ----------
    out : str or Path
        Output folder; it gets ``check/`` and ``truth/``.
    options : CheckPhantomOptions
    force : bool
        Replace an existing ``out`` (once the new one is complete).

    Returns
    -------
    CheckPhantomResult

    Raises
    ------
    InputError
        Bad options, or ``out`` exists and ``force`` is false.
    """
    out = Path(out)
    refuse_existing(out, force)
    exp, seed = options.experiment, options.seed
    timings = {}
    clock = time.perf_counter()

    def lap(name):
        nonlocal clock
        now = time.perf_counter()
        timings[name] = timings.get(name, 0.0) + now - clock
        clock = now

    obj = default_object()
    geom = solid(obj)
    rig = phantom_rig(exp, seed)
    scope = Endoscope(SCOPE_ANGLE_DEG[exp], diameter_mm=12.0, pinhole_offset_mm=pinhole_offset(exp, seed))
    left_from_board, _ = endoscope_pose(obj, rig, scope, _rng(seed, exp, 1))
    board_rng = _rng(seed, exp, 2)
    rot = _on_the_table(board_rng)
    scanner_point = np.array([board_rng.uniform(-25, 25), board_rng.uniform(-60, -20), board_rng.uniform(-380, -260)])
    ct_from_board = frames.rigid(rot, scanner_point - rot @ geom.centre())
    ct_from_left = ct_from_board @ frames.invert(left_from_board)
    endoscope = place_endoscope(scope, frames.camera_centre(rig.right_from_left), ct_from_left)
    # The grid holds the whole object and the endoscope's tip.
    perp = np.linalg.svd(endoscope.axis[None])[2][1:]  # two unit vectors across the shaft
    tip_disc = endoscope.tip_centre + scope.radius_mm * np.vstack([perp, -perp])
    inside = np.vstack([frames.apply(ct_from_board, geom.extent_points()), tip_disc, endoscope.tip_centre[None]])
    centre = 0.5 * (inside.min(axis=0) + inside.max(axis=0))
    grid = check_grid(centre, CHECK_GEOMETRY[options.preset], _seed(seed, exp, 3), exp, oblique=options.oblique)
    index = (inside - grid.origin) @ np.asarray(grid.direction) / grid.spacing
    if np.any(index < 2) or np.any(index > np.asarray(grid.size) - 3):
        raise InputError("calibration object", "the object and the endoscope tip do not fit the CT grid")
    n_photos, photo_size = options.photos
    lap("setup")

    with atomic_dir(out, force=force) as tmp:
        check, truth_dir = tmp / "check", tmp / "truth"
        hu = object_ct(geom, ct_from_board, endoscope, grid, options.ct_model, _seed(seed, exp, 4), options.object_hu)
        write_nifti(to_image(hu, grid), check / "ct.nii.gz")
        lap("ct")

        photo_seed = _seed(seed, exp, 5)
        shots = plan_photos(obj, n_photos, photo_size, photo_seed)
        texture = table_texture(photo_seed)
        (check / "photos").mkdir(parents=True)
        for shot in shots:
            ok, data = cv2.imencode(".jpg", render_shot(obj, shot, texture), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            (check / "photos" / shot.name).write_bytes(data.tobytes())
        lap("photos")

        left, right, exposure = render_endoscope_pair(obj, rig, left_from_board, _seed(seed, exp, 6), options.imaging)
        pngio.write_bgr8(check / "endoscope" / "left.png", left)
        pngio.write_bgr8(check / "endoscope" / "right.png", right)
        lap("endoscope")

        if options.calibration_source == "chessboards":
            calibration = chessboard_calibration(exp, seed, options.imaging)
        else:
            calibration = rig_calibration(rig)
        calibration.write_json(check / "calib.json", force=True)
        lap("calibration")

        true_marks = Marks(endoscope.pupils[0], endoscope.pupils[1], _target(endoscope, ct_from_board), source="truth")
        written = _clicked(true_marks, endoscope, options.mark_sigma_mm, _rng(seed, exp, 7))
        write_marks(check / "marks.mrk.json", written, force=True)

        (check / "check.toml").write_text(format_check({
            "name": f"check_{exp}", "experiment": exp, "scope_angle_deg": scope.angle_deg,
            "endoscope_diameter_mm": scope.diameter_mm, "ct": "ct.nii.gz", "photos": "photos",
            "marks": "marks.mrk.json", "calibration": {"file": "calib.json"},
            "endoscope": {"left": "endoscope/left.png", "right": "endoscope/right.png"},
            "board": {"corners": f"{obj.board[0]}x{obj.board[1]}", "square_mm": float(obj.square_mm),
                      "plate_mm": list(obj.plate_mm), "plate_origin_mm": list(obj.plate_origin_mm)},
            "beads": [{"name": b.name, "rgb": list(b.rgb), "diameter_mm": float(b.diameter_mm)} for b in obj.beads],
        }), encoding="utf-8")

        cam_from_ct = frames.rigid(calibration.R1, np.zeros(3)) @ endoscope.left_raw_from_ct
        normal_ct = -rot[:, 2]
        write_check_truth(truth_dir / TRUTH_FILE, {
            "format_version": FORMAT_VERSION,
            "experiment": exp, "seed": seed,
            "generator": {"experiment": exp, "seed": seed, "preset": options.preset, "n_photos": n_photos,
                          "photo_size": list(photo_size), "calibration": options.calibration_source,
                          "mark_sigma_mm": options.mark_sigma_mm},
            "object": {"board": list(obj.board), "square_mm": obj.square_mm, "plate_mm": list(obj.plate_mm),
                       "plate_origin_mm": list(obj.plate_origin_mm),
                       "beads": [{"name": b.name, "rgb": list(b.rgb), "centre_mm": list(b.centre_mm),
                                  "diameter_mm": b.diameter_mm} for b in obj.beads],
                       "posts": {"radius_mm": geom.post_radius, "xy_mm": geom.post_xy, "top_z_mm": geom.post_top_z,
                                 "meaning": "plastic posts from the printed face (z = 0) up into each bead"},
                       "print_mm": {"lo": geom.print_lo, "hi": geom.print_hi}},
            "ct_from_board": ct_from_board,
            "beads_ct": {b.name: frames.apply(ct_from_board, np.asarray(b.centre_mm)[None])[0] for b in obj.beads},
            "corners_ct": frames.apply(ct_from_board, obj.corner_points()),
            "board_plane_ct": {"point": ct_from_board[:3, 3], "normal": normal_ct,
                               "meaning": "the printed face; the normal points out of it, towards the beads"},
            "ct": {"origin": grid.origin, "spacing": grid.spacing, "direction": grid.direction, "size": grid.size,
                   "object_hu": {k: getattr(options.object_hu, k) for k in options.object_hu.__dataclass_fields__},
                   "model": {k: getattr(options.ct_model, k) for k in options.ct_model.__dataclass_fields__}},
            "photos": [s.truth() for s in shots],
            "endoscope": {
                "cam_from_ct": cam_from_ct, "left_raw_from_ct": endoscope.left_raw_from_ct,
                "right_raw_from_ct": rig.cam_from_ct("right", endoscope.left_raw_from_ct),
                "left_raw_from_board": left_from_board, "tip_face_centre": endoscope.tip_centre,
                "shaft_direction": endoscope.axis, "face_normal": endoscope.face_normal,
                "pupils": endoscope.pupils, "pinholes": endoscope.pinholes,
                "pinhole_offset_mm": scope.pinhole_offset_mm,
                "pinhole_offset_meaning": "effective pinholes = pupils - offset * shaft direction",
                "baseline_mm": rig.baseline, "angle_deg": scope.angle_deg, "diameter_mm": scope.diameter_mm,
                "exposure": exposure,
                "distance_to_board_mm": float(np.linalg.norm(true_marks.target - endoscope.pinholes[0])),
            },
            "marks_true": true_marks.points(), "marks_written": written.points(),
            "rig": {"K1": rig.K1, "D1": rig.D1, "K2": rig.K2, "D2": rig.D2, "R": rig.R, "T": rig.T,
                    "image_size": rig.image_size, "convention": "x_right = R @ x_left + T (mm)"},
            "rectification": {"R1": calibration.R1, "R2": calibration.R2, "P1": calibration.P1,
                              "P2": calibration.P2, "Q": calibration.Q, "source": "check/calib.json"},
        })
        lap("write")
    log.info("check phantom written to %s (%s)", out, ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()))
    return CheckPhantomResult(out, out / "check" / "check.toml", out / "truth", timings)


def _target(endoscope, ct_from_board) -> np.ndarray:
    """Where the left optical axis meets the printed face (the target a user clicks)."""
    origin = endoscope.pinholes[0]
    v = endoscope.viewing_direction
    normal, point = ct_from_board[:3, 2], ct_from_board[:3, 3]
    return origin + ((point - origin) @ normal) / (v @ normal) * v


def _clicked(true: Marks, endoscope, sigma_mm: float, rng) -> Marks:
    """The camera marks with a click error within the tip face (none for sigma 0)."""
    if sigma_mm == 0:
        return Marks(true.left_camera, true.right_camera, true.target, source="marks")
    n = endoscope.face_normal
    e1 = np.cross(n, endoscope.axis if abs(endoscope.axis @ n) < 0.99 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    a = rng.normal(0.0, sigma_mm, (2, 2))
    return Marks(true.left_camera + a[0, 0] * e1 + a[0, 1] * e2, true.right_camera + a[1, 0] * e1 + a[1, 1] * e2,
                 true.target, source="marks")

"""Generate a phantom case: the case folder a user would have, and its truth.

Paper sections 2.1-2.5, simulated::

    OUT/case/case.toml
             calibration/left/NN.png, calibration/right/NN.png   chessboard pairs (raw)
             frames/NNN/ct.nii.gz          the scan with the endoscope (int16 HU, LPS)
                        left.png, right.png    the raw stereo pair (720x576 BGR)
                        marks.mrk.json     left_camera, right_camera, target (3D Slicer, LPS)
                        edits.nii.gz       hand edits (uint8: 1 add, 2 remove; CT geometry)
                        alignments.json    repeated manual alignments (cam_from_ct)
             scan/scan.obj, scan.mtl, scan_texture.png, scan.ply
                                   the textured structured-light scan (Experiment 2; scanner frame)
    OUT/truth/truth.json, surface_NNN.ply, reference/Experiment_N/...

Everything is drawn from numpy generators seeded by (seed, experiment, frame,
purpose), so the same arguments give the same bytes, and the number of frames
does not change the anatomy, the rig or the earlier frames.
"""

from __future__ import annotations

import json
import logging
import pickle
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from .. import frames as tf
from .. import pngio
from ..dataset import Experiment, Frame, ReferenceMaps, write_dataset
from ..errors import InputError
from ..markups import write_marks
from ..outputs import atomic_dir, atomic_file, refuse_existing
from ..reference import ReferenceOptions, render_reference
from .anatomy import make_anatomy
from .case import case_toml, write_case_toml
from .chessboard import pair_poses, render_chessboard_pairs, render_numbered_pair
from .ct import (PRESET_GEOMETRY, TISSUE_HU, CTGeometry, CTModel, TissueOccupancy, ct_grid, fill_tissue_blocks,
                 synthesize_ct, threshold_offsets, tissue_layout, tissue_occupancy, to_image, write_nifti)
from .edits import hand_edits
from .endoscope import Endoscope
from .imaging import ImagingOptions, render_raw_pair
from .marks import clicked_marks, true_marks
from .optics import da_vinci_rig
from .scan import ScanOptions, simulate_scan, write_scan
from .surface import TrueSurface, true_surface
from .truth import FORMAT_VERSION, TRUTH_FILE, write_truth
from .views import VIEWS, sample_view_or_fallback
from .workers import PhantomPool, context, default_workers, resource

log = logging.getLogger(__name__)

SCOPE_ANGLE_DEG = {1: 30.0, 2: 0.0}  # the paper used both; Expt. 1: 30 degrees, Expt. 2: straight
CALIBRATION_PAIRS = {1: 18, 2: 14}  # paper section 2.2
BOARD, SQUARE_MM = (9, 6), 2.5
RECTIFY_ALPHA, RECTIFY_FLAGS = 0.0, cv2.CALIB_ZERO_DISPARITY
CT_BLOCK = 32  # voxels per block edge of the CT synthesis


@dataclass(frozen=True)
class Preset:
    """Resolution of a phantom.

    Attributes
    ----------
    name : str
    ct : CTGeometry
        CT voxel grid.
    surface_spacing_mm : float
        Marching-cubes step of the true surface.
    default_frames : int
    scan_spacing_mm : float
        Grid step of the textured scan (full: 0.2 mm, over 500 k vertices as a
        Go SCAN 20 gives; small: 0.7 mm, for fast tests).
    """

    name: str
    ct: CTGeometry
    surface_spacing_mm: float
    default_frames: int
    scan_spacing_mm: float


PRESETS = {
    "small": Preset("small", PRESET_GEOMETRY["small"], 0.7, 1, 0.7),
    "full": Preset("full", PRESET_GEOMETRY["full"], 0.35, 8, 0.2),
}


@dataclass(frozen=True)
class PhantomOptions:
    """What to generate.

    Attributes
    ----------
    experiment : {1, 2}
        Experiment 1: first animal, 30 degree scope; Experiment 2: second animal, 0 degree scope.
    frames : int or None
        Number of frames (None: the preset's default, 8 for "full").
    seed : int
    preset : {"small", "full"}
    calibration_pairs : int or None
        Chessboard pairs (None: 18 for Expt. 1, 14 for Expt. 2 as in the paper).
    oblique : bool
        Give the CT an oblique direction (an angulated O-arm).
    n_alignments : int
        Simulated repeated manual alignments per frame.
    ct_geometry : CTGeometry or None
        Override the preset's CT grid (size and spacing).
    surface_spacing_mm : float or None
        Override the preset's true-surface step.
    ct_model : CTModel
    imaging : ImagingOptions
    scan : bool or None
        Write the textured structured-light scan (:mod:`.scan`) under ``case/scan/``;
        None: yes for Experiment 2 (the paper scanned the second sample), no for 1.
    workers : int or None
        Worker processes (:mod:`.workers`; None: one per core, at most 4; 1: everything
        in the calling process). Any number gives the same bytes.
    """

    experiment: int = 1
    frames: int | None = None
    seed: int = 0
    preset: str = "full"
    calibration_pairs: int | None = None
    oblique: bool = True
    n_alignments: int = 5
    ct_geometry: CTGeometry | None = None
    surface_spacing_mm: float | None = None
    ct_model: CTModel = field(default_factory=CTModel)
    imaging: ImagingOptions = field(default_factory=ImagingOptions)
    scan: bool | None = None
    workers: int | None = None

    def __post_init__(self):
        if self.experiment not in (1, 2):
            raise InputError("--experiment", f"must be 1 or 2, got {self.experiment!r}")
        if self.preset not in PRESETS:
            raise InputError("--preset", f"must be one of {sorted(PRESETS)}, got {self.preset!r}")
        if self.frames is not None and not (isinstance(self.frames, int) and 1 <= self.frames <= 99):
            raise InputError("--frames", f"must be an integer from 1 to 99, got {self.frames!r}")
        if self.calibration_pairs is not None and not 1 <= int(self.calibration_pairs) <= 60:
            raise InputError("--calibration-pairs", "must be from 1 to 60")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise InputError("--seed", f"must be a non-negative integer, got {self.seed!r}")
        if self.scan not in (None, True, False):
            raise InputError("--scan", f"must be true, false or unset, got {self.scan!r}")
        if self.workers is not None and not (isinstance(self.workers, int) and 1 <= self.workers <= 64):
            raise InputError("workers", f"must be an integer from 1 to 64, got {self.workers!r}")

    @property
    def with_scan(self) -> bool:
        """Whether the phantom gets a textured scan (default: Experiment 2 only)."""
        return self.experiment == 2 if self.scan is None else bool(self.scan)

    @property
    def n_workers(self) -> int:
        return self.workers if self.workers is not None else default_workers()

    @property
    def n_frames(self) -> int:
        return self.frames if self.frames is not None else PRESETS[self.preset].default_frames

    @property
    def n_calibration_pairs(self) -> int:
        return int(self.calibration_pairs or CALIBRATION_PAIRS[self.experiment])

    def frame_ids(self) -> list:
        """Global ids: Expt. 1 is 1..N, Expt. 2 continues at N + 1 (SERV-CT: 001-008, 009-016)."""
        first = 1 + (self.experiment - 1) * self.n_frames
        return list(range(first, first + self.n_frames))


@dataclass(frozen=True)
class PhantomResult:
    """Where the phantom went and how long each stage took (seconds)."""

    root: Path
    case_path: Path
    truth_dir: Path
    frame_ids: list
    timings: dict


def _rng(*key) -> np.random.Generator:
    return np.random.default_rng([int(k) for k in key])


def _seed(*key) -> int:
    """A 31-bit integer seed derived from a key (for APIs that take an int)."""
    return int(np.random.SeedSequence([int(k) for k in key]).generate_state(1, dtype=np.uint32)[0] >> 1)


def phantom_rig(experiment: int, seed: int):
    """The raw stereo rig of the phantom of ``experiment`` and ``seed`` (what
    :func:`generate_phantom` images with; the calibration check reuses it)."""
    return da_vinci_rig(experiment, _rng(seed, experiment, 1))


def pinhole_offset(experiment: int, seed: int) -> float:
    """The phantom's effective pinhole depth behind the pupils along the shaft (mm, 2-4.5)."""
    return float(_rng(seed, experiment, 2).uniform(2.0, 4.5))


def calibration_chessboards(experiment: int, seed: int, n_pairs: int | None = None,
                            imaging: ImagingOptions = ImagingOptions()) -> list:
    """The chessboard pairs of the phantom's ``case/calibration`` folder (paper 2.2):
    the same images :func:`generate_phantom` writes for these arguments."""
    n = int(n_pairs or CALIBRATION_PAIRS[experiment])
    return render_chessboard_pairs(phantom_rig(experiment, seed), BOARD, SQUARE_MM, n,
                                   seed=_seed(seed, experiment, 11), options=imaging)


def simulated_alignments(cam_from_ct, axis_ct, rng, n: int, bias_deg=0.3, spread_deg=0.4,
                         bias_mm=0.3, spread_mm=0.3):
    """Repeated manual alignments (paper section 2.6.1): the true rectified pose
    turned about the left camera centre and shifted along the shaft, by a common
    bias (the user's habit) plus a spread per repetition.

    Returns
    -------
    alignments : list of (4, 4) ndarray
    bias : dict
        The common rotation vector (deg, camera frame) and shift (mm).
    """
    bias_rot = rng.normal(0.0, bias_deg, 3)
    bias_shift = rng.normal(0.0, bias_mm)
    out = []
    ct_from_cam = tf.invert(cam_from_ct)
    for _ in range(n):
        rotvec = np.radians(bias_rot + rng.normal(0.0, spread_deg, 3))
        shift = bias_shift + rng.normal(0.0, spread_mm)
        turned = tf.rigid(Rotation.from_rotvec(rotvec), np.zeros(3)) @ cam_from_ct
        centre = ct_from_cam[:3, 3] + shift * np.asarray(axis_ct)
        rot = turned[:3, :3]
        out.append(tf.rigid(rot, -rot @ centre))
    return out, {"rotation_deg": bias_rot, "shift_mm": bias_shift, "spread_deg": spread_deg, "spread_mm": spread_mm}


def generate_phantom(out, options: PhantomOptions = PhantomOptions(), force: bool = False) -> PhantomResult:
    """Write a phantom case folder and its truth (see the module notes).

    Parameters
    ----------
    out : str or Path
        Output folder; it gets ``case/`` and ``truth/``.
    options : PhantomOptions
    force : bool
        Replace an existing ``out`` (once the new one is complete).

    Returns
    -------
    PhantomResult

    Raises
    ------
    InputError
        Bad options, or ``out`` exists and ``force`` is false.
    """
    out = Path(out)
    refuse_existing(out, force)
    exp, seed = options.experiment, options.seed
    preset = PRESETS[options.preset]
    ct_geometry = options.ct_geometry or preset.ct
    surface_spacing = float(options.surface_spacing_mm or preset.surface_spacing_mm)
    timings = {}
    clock = time.perf_counter()

    def lap(name):
        nonlocal clock
        now = time.perf_counter()
        timings[name] = timings.get(name, 0.0) + now - clock
        clock = now

    rig = phantom_rig(exp, seed)
    name = f"Experiment_{exp}"
    frame_ids = options.frame_ids()
    specs = [VIEWS[exp][index % len(VIEWS[exp])] for index in range(len(frame_ids))]
    workers = options.n_workers
    log.info("phantom %s (%s preset, seed %d): %d frames, %d worker process%s", name, preset.name, seed,
             options.n_frames, workers, "" if workers == 1 else "es")

    with atomic_dir(out, force=force) as tmp, tempfile.TemporaryDirectory(prefix="servct-phantom-") as scratch, \
            PhantomPool(workers, {"options": options, "rig": rig}) as pool:
        case_dir, truth_dir = tmp / "case", tmp / "truth"
        scratch = Path(scratch)
        # The chessboard pairs need only the rig: the workers start on a few while this process builds
        # the anatomy, and on the rest while it finishes the true surface (the stages it runs alone).
        poses = pair_poses(rig, BOARD, SQUARE_MM, options.n_calibration_pairs, seed=_seed(seed, exp, 11))
        pairs = [(k, pose, case_dir) for k, pose in enumerate(poses)]
        early = min(len(pairs), 2 * pool.workers) if pool.parallel else 0  # one process: after the frames
        pair_futures = [pool.submit(_calibration_task, job) for job in pairs[:early]]

        rect = rig.rectify(alpha=RECTIFY_ALPHA, flags=RECTIFY_FLAGS)
        anatomy = make_anatomy(exp, seed)
        grid = ct_grid(anatomy, ct_geometry, seed, exp, oblique=options.oblique)
        offset = pinhole_offset(exp, seed)
        scope = Endoscope(SCOPE_ANGLE_DEG[exp], diameter_mm=12.0, pinhole_offset_mm=offset)
        model = options.ct_model
        texture_seed = _seed(seed, exp, 5)
        world_key = pool.share("world", {"rect": rect, "anatomy": anatomy, "grid": grid, "scope": scope,
                                         "texture_seed": texture_seed}, scratch)
        lap("setup")

        # The anatomy states in the order the frames first show them (the bare one last for the scan):
        # one true surface and one tissue occupancy of the CT each, shared by the frames.
        states = {}
        for frame_id, spec in zip(frame_ids, specs):
            states.setdefault(spec.fascia, f"surface_{frame_id:03d}.ply")
        if options.with_scan and False not in states:
            states[False] = "surface_scan.ply"
        surfaces, keys = {}, {}  # fascia state -> TrueSurface; -> (surface key, tissue key)
        for fascia, surface_name in states.items():
            rest = pairs[early:] if pool.parallel and not surfaces else []
            mapper = pool.mapper(chunksize=8, then=lambda rest=rest: pair_futures.extend(
                pool.submit(_calibration_task, job) for job in rest))
            surface = true_surface(anatomy, grid, surface_spacing, fascia, mapper=mapper)
            surface.write_ply(truth_dir / surface_name)
            surfaces[fascia] = surface
            keys[fascia] = (_share_surface(pool, scratch, fascia, surface), None)
            log.info("true surface (fascia %s): %d triangles", fascia, surface.n_triangles)
        lap("surface")
        for fascia in states:
            if fascia in [spec.fascia for spec in specs]:
                keys[fascia] = (keys[fascia][0], _share_tissue(pool, scratch, world_key, anatomy, fascia, grid, model))
        lap("tissue")

        jobs = [_FrameJob(index, frame_id, spec, world_key, *keys[spec.fascia], states[spec.fascia], case_dir)
                for index, (frame_id, spec) in enumerate(zip(frame_ids, specs))]
        frame_futures = [pool.submit(_frame_task, job) for job in jobs]

        scan_truth = None
        if options.with_scan:
            # The scan is of the state without the fascia, as most Experiment 2 frames are.
            bare, bare_name = surfaces[False], states[False]
            clock_scan = time.perf_counter()
            scan = simulate_scan(anatomy, bare, bare.scene(), texture_seed, _rng(seed, exp, 12),
                                 ScanOptions(spacing_mm=preset.scan_spacing_mm))
            files = write_scan(case_dir / "scan", scan)
            stats = {k: v for k, v in scan.stats.items() if k != "seconds"}  # truth bytes stay deterministic
            scan_truth = {
                "mesh": f"scan/{files['obj']}", "ply": f"scan/{files['ply']}", "texture": f"scan/{files['texture']}",
                "ct_from_scan": scan.ct_from_scan, "fascia": False, "surface": bare_name,
                "meaning": ("what a structured-light scanner sees from above the opened torso, without the "
                            "kidney fascia: noisy vertices in the scanner's frame; ct_from_scan maps them to CT"),
                "figures": stats,
            }
            log.info("scan: %d vertices at %.2f mm, %.0f%% holes, %.1f s", stats["n_vertices"],
                     stats["spacing_mm"], 100 * stats["hole_fraction"], scan.stats["seconds"])
            timings["scan"] = time.perf_counter() - clock_scan

        case_frames, truth_frames, dataset_frames = [], [], []
        for future in frame_futures:
            done = future.result()
            for level, message in done.messages:
                log.log(level, message)
            for stage, seconds in done.seconds.items():
                timings[stage] = timings.get(stage, 0.0) + seconds
            case_frames.append(done.case_frame)
            truth_frames.append(done.truth_frame)
            dataset_frames.append(done.dataset_frame)
            if scan_truth is not None:
                done.truth_frame["ct_from_scan"] = scan_truth["ct_from_scan"]
        if not pool.parallel:
            pair_futures = [pool.submit(_calibration_task, job) for job in pairs]
        board_poses = []
        for future in pair_futures:
            board_pose, seconds = future.result()
            board_poses.append(board_pose)
            timings["calibration"] = timings.get("calibration", 0.0) + seconds
        clock = time.perf_counter()  # the stages above ran side by side: each counts its own seconds

        write_dataset(truth_dir / "reference", [Experiment(name, dataset_frames)])
        calibration = {"chessboard_dir": "calibration", "board": f"{BOARD[0]}x{BOARD[1]}", "square_mm": SQUARE_MM}
        write_case_toml(case_dir / "case.toml",
                        case_toml(name, exp, scope.angle_deg, calibration, case_frames,
                                  scan=None if scan_truth is None else scan_truth["mesh"],
                                  endoscope_diameter_mm=scope.diameter_mm))
        scan_block = {} if scan_truth is None else {"scan": scan_truth}
        write_truth(truth_dir / TRUTH_FILE, {
            **scan_block,
            "format_version": FORMAT_VERSION,
            "generator": {"seed": seed, "experiment": exp, "preset": preset.name, "frames": options.n_frames},
            "rig": {"K1": rig.K1, "D1": rig.D1, "K2": rig.K2, "D2": rig.D2, "R": rig.R, "T": rig.T,
                    "image_size": rig.image_size, "convention": "x_right = R @ x_left + T (mm)"},
            "rectification": {"R1": rect.R1, "R2": rect.R2, "P1": rect.P1, "P2": rect.P2, "Q": rect.Q,
                              "alpha": RECTIFY_ALPHA, "flags": int(RECTIFY_FLAGS),
                              "flags_names": ["CALIB_ZERO_DISPARITY"]},
            "endoscope": {"angle_deg": scope.angle_deg, "diameter_mm": scope.diameter_mm,
                          "pinhole_offset_mm": scope.pinhole_offset_mm,
                          "pinhole_offset_meaning": "effective pinholes = pupils - offset * shaft direction"},
            "ct": {"origin": grid.origin, "spacing": grid.spacing, "direction": grid.direction,
                   "size": grid.size,
                   "model": {k: getattr(model, k) for k in model.__dataclass_fields__},
                   "tissue_hu": {m.name: v for m, v in TISSUE_HU.items()},
                   "threshold_offset_mm": threshold_offsets(model, grid.spacing, -700.0),
                   "threshold_offset_meaning": ("how far outside the true surface the -700 HU level of a flat "
                                                "45 HU surface sits, for surfaces facing along grid axis i, j or k"),
                   "edits_labels": {"1": "add to the tissue mask", "2": "remove from the tissue mask"}},
            "surface": {
                "meaning": ("the tissue-air boundary seen from the cavity: zero level of the anatomy's signed "
                            "distance with enclosed air pockets filled, plus the thin membranes at their true "
                            "thickness; the endoscope is not part of it"),
                "spacing_mm": surface_spacing,
                "files": {("fascia" if k else "no_fascia"): v for k, v in states.items()},
            },
            "anatomy": {
                "ct_from_anatomy": anatomy.ct_from_anatomy,
                "landmarks": {k: anatomy.landmark_ct(k) for k in sorted(anatomy.landmarks)},
                "pockets": [{"name": p.name, "host": p.host, "roof_mm": p.roof_mm,
                             "top": anatomy.landmark_ct(p.name)} for p in anatomy.pockets],
                "membranes": [{"name": m.name, "thickness_mm": m.sheet.thickness,
                               "centre": anatomy.landmark_ct(m.name)} for m in anatomy.membranes],
            },
            "imaging": {"texture_seed": texture_seed,
                        "options": {k: getattr(options.imaging, k) for k in options.imaging.__dataclass_fields__}},
            "calibration": {"board": f"{BOARD[0]}x{BOARD[1]}", "square_mm": SQUARE_MM, "n_pairs": len(board_poses),
                            "left_raw_from_board": board_poses},
            "reference": {"root": "reference", "experiment": name, "modality": "CT"},
            "frames": truth_frames,
        })
        lap("write")
    log.info("phantom written to %s (%s)", out, ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()))
    return PhantomResult(out, out / "case" / "case.toml", out / "truth", frame_ids, timings)


# -- the pieces of work (run in the pool's workers, or in this process with one worker) ----------
def _share_surface(pool: PhantomPool, scratch: Path, fascia: bool, surface) -> str:
    """Hand a true surface to the workers (as ``.npy`` files); returns its resource key."""
    key = str(scratch / f"surface_{int(fascia)}")
    if pool.parallel:
        Path(key).mkdir()
        for part in ("vertices", "triangles", "materials"):
            np.save(Path(key) / f"{part}.npy", getattr(surface, part))
    else:
        pool.put(key, (surface, surface.scene()))
    return key


def _load_surface(key: str):
    surface = TrueSurface(*(np.load(Path(key) / f"{part}.npy") for part in ("vertices", "triangles", "materials")))
    return surface, surface.scene()


def _share_tissue(pool: PhantomPool, scratch: Path, world_key: str, anatomy, fascia: bool, grid, model) -> str:
    """Compute the tissue occupancy of one anatomy state (:class:`~.ct.TissueOccupancy`),
    in the workers when there are several; returns its resource key."""
    key = str(scratch / f"tissue_{int(fascia)}")
    if not pool.parallel:
        pool.put(key, tissue_occupancy(anatomy, fascia, grid, model, CT_BLOCK))
        return key
    near, offsets = tissue_layout(anatomy, fascia, grid, model, CT_BLOCK)
    Path(key).mkdir()
    np.savez(Path(key) / "layout.npz", near=near, offsets=offsets, fascia=bool(fascia))
    n = max(int(offsets[-1]), 1)
    for part, dtype in (("occupancy", np.float64), ("material", np.uint8)):
        np.lib.format.open_memmap(Path(key) / f"{part}.npy", mode="w+", dtype=dtype, shape=(n,)).flush()
    blocks = np.flatnonzero(near)
    chunks = [(world_key, key, bool(fascia), blocks[i : i + 8]) for i in range(0, len(blocks), 8)]
    pool.map(_tissue_task, chunks)
    return key


def _load_pickle(key: str):
    with open(key, "rb") as fh:
        return pickle.load(fh)


def _tissue_task(chunk) -> None:
    world_key, key, fascia, blocks = chunk
    world = resource(world_key, _load_pickle)
    offsets = np.load(Path(key) / "layout.npz")["offsets"]
    fill_tissue_blocks(world["anatomy"], fascia, world["grid"], context()["options"].ct_model, CT_BLOCK, blocks,
                       offsets, Path(key) / "occupancy.npy", Path(key) / "material.npy")


def _load_tissue(key: str) -> TissueOccupancy:
    layout = np.load(Path(key) / "layout.npz")
    near, offsets, fascia = layout["near"], layout["offsets"], bool(layout["fascia"])
    occupancy, material = (np.load(Path(key) / f"{part}.npy", mmap_mode="r") for part in ("occupancy", "material"))
    return TissueOccupancy(fascia, CT_BLOCK, float(context()["options"].ct_model.psf_sigma_voxels), near, offsets,
                           occupancy, material)


@dataclass(frozen=True)
class _FrameJob:
    index: int
    frame_id: int
    spec: object
    world_key: str
    surface_key: str
    tissue_key: str
    surface_name: str
    case_dir: Path


@dataclass(frozen=True)
class _FrameDone:
    case_frame: dict
    truth_frame: dict
    dataset_frame: Frame
    messages: list
    seconds: dict


def _frame_task(job: _FrameJob) -> _FrameDone:
    """Everything of one frame: its view, CT, edits, marks, raw pair, reference maps and
    manual alignments (files under ``case/frames/NNN``), and its truth."""
    ctx = context()
    world = resource(job.world_key, _load_pickle)
    options, rig = ctx["options"], ctx["rig"]
    rect, anatomy, grid, scope = (world[k] for k in ("rect", "anatomy", "grid", "scope"))
    exp, seed, model = options.experiment, options.seed, options.ct_model
    frame_id, spec, fid = job.frame_id, job.spec, f"{job.frame_id:03d}"
    surface, scene = resource(job.surface_key, _load_surface)
    tissue = resource(job.tissue_key, _load_tissue)
    seconds, messages = {}, []
    clock = time.perf_counter()

    def lap(name):
        nonlocal clock
        now = time.perf_counter()
        seconds[name] = seconds.get(name, 0.0) + now - clock
        clock = now

    view = sample_view_or_fallback(anatomy, scene, rig, scope, spec, _rng(seed, exp, frame_id, 4))
    if view.requested is not None:
        used = f"{view.spec.name} ({view.spec.landmark}, must see {list(view.spec.must_see)})"
        messages.append((logging.WARNING,
                         f"frame {fid}: no pose for {spec.name!r} in this layout; using {used!r} instead"))
    pose = view.pose
    lap("views")

    frame_dir = job.case_dir / "frames" / fid
    volume = synthesize_ct(anatomy, spec.fascia, pose, grid, model, _seed(seed, exp, frame_id, 6), CT_BLOCK, tissue)
    write_nifti(volume.image(), frame_dir / "ct.nii.gz")
    del volume
    edits = hand_edits(anatomy, spec.fascia, pose, grid, _rng(seed, exp, frame_id, 7))
    write_nifti(to_image(edits.labels, grid), frame_dir / "edits.nii.gz")
    lap("ct")

    marks = true_marks(pose, scene)
    clicked = clicked_marks(marks, pose, scene, _rng(seed, exp, frame_id, 8))
    write_marks(frame_dir / "marks.mrk.json", clicked, force=True)

    image_seed = _seed(seed, exp, frame_id, 9)
    pair = render_raw_pair(scene, surface.materials, rig, pose.left_raw_from_ct,
                           image_seed, options.imaging, texture_seed=world["texture_seed"])
    pngio.write_bgr8(frame_dir / "left.png", pair.left_bgr)
    pngio.write_bgr8(frame_dir / "right.png", pair.right_bgr)
    lap("images")

    cam_from_ct = rect.rect_from_raw_left @ pose.left_raw_from_ct
    # the exact visibility test, not the build's default hybrid shortcut: the truth is its oracle
    reference = render_reference(scene, cam_from_ct, rect.stereo, ReferenceOptions(visibility="exact"))
    left_rect, right_rect = rect.rectify_pair(pair.left_bgr, pair.right_bgr)
    dataset_frame = Frame(frame_id, left_rect, right_rect, rect.stereo,
                          {"CT": ReferenceMaps.from_reference(reference)})
    alignments, bias = simulated_alignments(cam_from_ct, pose.axis, _rng(seed, exp, frame_id, 10),
                                            options.n_alignments)
    with atomic_file(frame_dir / "alignments.json") as path:
        path.write_text(json.dumps({"alignments": [{"cam_from_ct": a.tolist()} for a in alignments]},
                                   indent=1) + "\n", encoding="utf-8")
    lap("reference")

    valid = reference.disparity[np.isfinite(reference.disparity)]
    case_frame = {
        "id": frame_id, "ct": f"frames/{fid}/ct.nii.gz", "left": f"frames/{fid}/left.png",
        "right": f"frames/{fid}/right.png", "images": "raw", "marks": f"frames/{fid}/marks.mrk.json",
        "segmentation_edits": f"frames/{fid}/edits.nii.gz",
        "manual_alignments": f"frames/{fid}/alignments.json",
    }
    truth_frame = {
        "id": frame_id,
        "view": {"name": view.spec.name, "landmark": view.spec.landmark,
                 "must_see": list(view.spec.must_see), "aim_point": view.aim_point,
                 "coverage": view.coverage, "depth_p2_p98_mm": view.depth_range_mm,
                 "attempts": view.attempts,
                 "requested": None if view.requested is None else view.requested.name},
        "fascia": spec.fascia,
        "surface": job.surface_name,
        "left_raw_from_ct": pose.left_raw_from_ct,
        "right_raw_from_ct": rig.cam_from_ct("right", pose.left_raw_from_ct),
        "cam_from_ct": cam_from_ct,
        "shaft_axis": {"point": pose.tip_centre, "direction": pose.axis},
        "tip_face": {"centre": pose.tip_centre, "normal": pose.face_normal},
        "pupils": pose.pupils,
        "pinholes": pose.pinholes,
        "pinhole_offset_mm": scope.pinhole_offset_mm,
        "marks_true": marks.points(),
        "marks_clicked": clicked.points(),
        "edits": edits.regions,
        "manual_alignments": {"bias": bias, "n": len(alignments)},
        "image_seed": image_seed,
        "exposure": pair.exposure,
        "reference": {
            "coverage": float(np.mean(np.isfinite(reference.depth_left))),
            "depth_left_mm": [float(np.nanmin(reference.depth_left)), float(np.nanmax(reference.depth_left))],
            "disparity_px": [float(valid.min()), float(valid.max())] if len(valid) else None,
        },
    }
    messages.append((logging.INFO, f"frame {fid}: {view.spec.name}, {view.attempts} pose attempts, depth "
                     f"{view.depth_range_mm[0]:.0f}-{view.depth_range_mm[1]:.0f} mm"))
    return _FrameDone(case_frame, truth_frame, dataset_frame, messages, seconds)


def _calibration_task(job):
    """Render and write chessboard pair ``k`` (``case/calibration/{left,right}/NN.png``)."""
    k, pose, case_dir = job
    clock = time.perf_counter()
    ctx = context()
    options = ctx["options"]
    pair = render_numbered_pair(ctx["rig"], BOARD, SQUARE_MM, _seed(options.seed, options.experiment, 11),
                                options.imaging, (k, pose))
    pngio.write_bgr8(case_dir / "calibration" / "left" / f"{k + 1:02d}.png", pair.left_bgr)
    pngio.write_bgr8(case_dir / "calibration" / "right" / f"{k + 1:02d}.png", pair.right_bgr)
    return pair.left_raw_from_board, time.perf_counter() - clock

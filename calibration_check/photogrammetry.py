"""Structure from motion of the photographs of the calibration object (paper 2.5).

The paper built its photogrammetric model with Meshroom from iPhone photos; here COLMAP
(through pycolmap, on the CPU) runs the same three stages: SIFT feature extraction,
matching (exhaustive, sequential or spatial) and incremental mapping. The model is in
COLMAP's arbitrary frame and scale; :mod:`calibration_check.photo_points` finds the beads
and the chessboard in the photos and gives it the board's metric frame.

COLMAP with several threads is only nearly reproducible (two mapping runs of the full
phantom with two threads put the camera centres 1e-9 model units apart), so every stage
runs with ``SfMOptions.threads`` threads, one by default, and every random seed is set:
the same photos and options then give the same model, bit for bit.
"""

from __future__ import annotations

import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from servct_reg import optioncheck as check
from servct_reg.errors import InputError

#: Photo file suffixes read from a photo folder (compared in lower case).
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
MATCHINGS = ("exhaustive", "sequential", "spatial")
CAMERA_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "SIMPLE_PINHOLE", "PINHOLE")


@dataclass(frozen=True)
class SfMOptions:
    """How COLMAP reconstructs the photographs.

    Attributes
    ----------
    matching : str
        "exhaustive" (every pair: robust, quadratic in the photo count), "sequential"
        (each photo with those 1, 2, 4, ... 2^(overlap - 1) after it by name, COLMAP's
        quadratic overlap: photos taken walking round the object) or "spatial"
        (neighbours by the position priors in the photos' EXIF GPS; refused without).
    overlap : int
        Sequential matching's reach (see ``matching``).
    threads : int
        Threads of every stage. 1 (default) makes COLMAP reproducible; more is faster on
        extraction and matching but the model then varies slightly between runs.
    seed : int
        Seed of COLMAP's random number generators (RANSAC, mapping).
    camera_model : str
        COLMAP camera model shared by all photos (one phone): "SIMPLE_RADIAL" default.
    single_camera : bool
        All photos share one camera (its focal length and distortion are refined from
        every photo); False gives each photo its own.
    max_image_size : int
        Photos larger than this (pixels, longer side) are downscaled for feature
        extraction only; -1 keeps the full size.
    max_features : int
        SIFT features per photo.
    first_octave : int
        SIFT's first octave: 0 (default) starts at the photo's full size; -1 (COLMAP's
        default) doubles it first to find the smallest features, at three times the
        extraction time and, on the phantom, no gain in accuracy (docs/calibration_check.md).
    refine_principal_point : bool
        Let bundle adjustment move the principal point (COLMAP keeps it at the image
        centre by default). A phone's is a few pixels off centre; held at the centre, the
        model bends to absorb it.
    min_registered_fraction : float
        :func:`reconstruct` refuses a model that registers fewer photos than this
        fraction of the folder (and fewer than 3 in any case).
    """

    matching: str = "exhaustive"
    overlap: int = 10
    threads: int = 1
    seed: int = 0
    camera_model: str = "SIMPLE_RADIAL"
    single_camera: bool = True
    max_image_size: int = -1
    max_features: int = 8192
    first_octave: int = 0
    refine_principal_point: bool = True
    min_registered_fraction: float = 0.5

    def __post_init__(self):
        check.choice("matching", self.matching, MATCHINGS)
        check.integer("overlap", self.overlap, 1)
        check.integer("threads", self.threads, 1)
        check.integer("seed", self.seed, 0)
        check.choice("camera_model", self.camera_model, CAMERA_MODELS)
        if not isinstance(self.single_camera, bool):
            raise InputError("single_camera", f"must be True or False, got {self.single_camera!r}")
        check.integer("max_image_size", self.max_image_size, -1)
        if self.max_image_size == 0:
            raise InputError("max_image_size", "must be -1 (full size) or positive, got 0")
        check.integer("max_features", self.max_features, 100)
        check.choice("first_octave", self.first_octave, (-1, 0, 1))
        if not isinstance(self.refine_principal_point, bool):
            raise InputError("refine_principal_point", f"must be True or False, got {self.refine_principal_point!r}")
        check.number("min_registered_fraction", self.min_registered_fraction, 0, 1, strict=True)


@dataclass
class SfMResult:
    """The COLMAP model of a photo folder.

    Attributes
    ----------
    reconstruction : pycolmap.Reconstruction
        The largest model (COLMAP's frame and scale).
    n_images : int
        Photos in the folder.
    n_registered : int
        Photos registered in ``reconstruction``.
    registered : list of str
        Their file names, sorted.
    unregistered : list of str
        The folder's other photos.
    mean_reprojection_px : float
        Mean reprojection error of the model's points.
    n_points : int
        3D points in the model.
    seconds : dict
        Wall time of "extraction", "matching" and "mapping".
    cpu_seconds : dict
        The process's CPU time of each stage (all threads): on a shared machine, what the
        stage costs whatever else runs.
    n_pairs : int
        Photo pairs matched.
    n_verified_pairs : int
        Pairs with a verified two-view geometry.
    options : SfMOptions
    database : Path
        COLMAP's database of features and matches (in the work folder).
    """

    reconstruction: object
    n_images: int
    n_registered: int
    registered: list
    unregistered: list
    mean_reprojection_px: float
    n_points: int
    seconds: dict = field(default_factory=dict)
    cpu_seconds: dict = field(default_factory=dict)
    n_pairs: int = 0
    n_verified_pairs: int = 0
    options: SfMOptions = field(default_factory=SfMOptions)
    database: Path | None = None


def list_photos(photo_dir) -> list:
    """The photo file names of a folder (:data:`PHOTO_SUFFIXES`), sorted by name.

    Raises
    ------
    InputError
        The folder does not exist or holds no photo.
    """
    photo_dir = Path(photo_dir)
    if not photo_dir.is_dir():
        raise InputError(photo_dir, "photo folder not found")
    names = sorted(p.name for p in photo_dir.iterdir()
                   if p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES and not p.name.startswith("."))
    if not names:
        raise InputError(photo_dir, f"no photos ({' '.join(PHOTO_SUFFIXES)}) in the folder")
    return names


def _pycolmap():
    import pycolmap  # heavy; imported only when a model is built

    pycolmap.logging.minloglevel = 2  # warnings and errors only: COLMAP's progress is very chatty
    return pycolmap


def _ransac_seeded(options, seed):
    options.ransac.random_seed = seed
    options.ransac.num_threads = 1
    return options


def reconstruct(photo_dir, work_dir, options: SfMOptions = SfMOptions()) -> SfMResult:
    """COLMAP's model of a folder of photographs (paper 2.5: the photogrammetric model).

    Parameters
    ----------
    photo_dir : path
        Photos of the calibration object (:data:`PHOTO_SUFFIXES`), never modified.
    work_dir : path
        Scratch folder (created): COLMAP's ``database.db`` and ``sparse/`` models.
        A previous database there is replaced.
    options : SfMOptions

    Returns
    -------
    SfMResult

    Raises
    ------
    InputError
        Naming the photo folder: no photos, fewer than 3, or COLMAP registered fewer than
        3 or fewer than ``options.min_registered_fraction`` of them; naming the work
        folder when it is (or is inside) the photo folder, which is never written to.
    """
    check.instance("options", options, SfMOptions)
    photo_dir = Path(photo_dir)
    names = list_photos(photo_dir)
    if len(names) < 3:
        raise InputError(photo_dir, f"{len(names)} photo(s): a model needs at least 3")
    work_dir = Path(work_dir)
    if work_dir.resolve() == photo_dir.resolve() or photo_dir.resolve() in work_dir.resolve().parents:
        raise InputError(work_dir, f"COLMAP's work folder must be outside the photo folder {photo_dir}")
    pycolmap = _pycolmap()
    work_dir.mkdir(parents=True, exist_ok=True)
    database = work_dir / "database.db"
    sparse = work_dir / "sparse"
    for stale in (database, Path(f"{database}-shm"), Path(f"{database}-wal")):
        if stale.exists():
            stale.unlink()
    if sparse.exists():
        shutil.rmtree(sparse)
    sparse.mkdir()
    pycolmap.set_random_seed(options.seed)
    device = pycolmap.Device.cpu
    seconds, cpu = {}, {}

    start, cpu_start = time.perf_counter(), time.process_time()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = options.threads
    extraction.max_image_size = options.max_image_size
    extraction.sift.max_num_features = options.max_features
    extraction.sift.first_octave = options.first_octave
    mode = pycolmap.CameraMode.SINGLE if options.single_camera else pycolmap.CameraMode.PER_IMAGE
    pycolmap.extract_features(database, photo_dir, image_names=names, camera_mode=mode,
                              reader_options=reader, extraction_options=extraction, device=device)
    seconds["extraction"] = time.perf_counter() - start
    cpu["extraction"] = time.process_time() - cpu_start

    start, cpu_start = time.perf_counter(), time.process_time()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.threads
    verification = _ransac_seeded(pycolmap.TwoViewGeometryOptions(), options.seed)
    if options.matching == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=matching,
                                  verification_options=verification, device=device)
    elif options.matching == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = options.overlap
        pairing.num_threads = options.threads
        pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing,
                                  verification_options=verification, device=device)
    else:
        with pycolmap.Database.open(str(database)) as db:
            priors = db.num_pose_priors()
        if priors == 0:
            raise InputError(photo_dir, "spatial matching needs position priors (EXIF GPS) in the photos "
                             "and none has one: use exhaustive or sequential matching")
        pairing = pycolmap.SpatialPairingOptions()
        pairing.num_threads = options.threads
        pycolmap.match_spatial(database, matching_options=matching, pairing_options=pairing,
                               verification_options=verification, device=device)
    seconds["matching"] = time.perf_counter() - start
    cpu["matching"] = time.process_time() - cpu_start
    with pycolmap.Database.open(str(database)) as db:
        n_pairs, n_verified = db.num_matched_image_pairs(), db.num_verified_image_pairs()

    start, cpu_start = time.perf_counter(), time.process_time()
    reconstruction = map_photos(database, photo_dir, sparse, options)
    seconds["mapping"] = time.perf_counter() - start
    cpu["mapping"] = time.process_time() - cpu_start

    n_registered = 0 if reconstruction is None else reconstruction.num_reg_images()
    needed = max(3, math.ceil(options.min_registered_fraction * len(names)))
    if n_registered < needed:
        raise InputError(photo_dir, f"COLMAP registered {n_registered} of {len(names)} photos "
                         f"(at least {needed} needed; {options.matching} matching)")
    registered = sorted(reconstruction.images[i].name for i in reconstruction.reg_image_ids())
    return SfMResult(
        reconstruction=reconstruction,
        n_images=len(names),
        n_registered=n_registered,
        registered=registered,
        unregistered=sorted(set(names) - set(registered)),
        mean_reprojection_px=float(reconstruction.compute_mean_reprojection_error()),
        n_points=int(reconstruction.num_points3D()),
        seconds=seconds,
        cpu_seconds=cpu,
        n_pairs=int(n_pairs),
        n_verified_pairs=int(n_verified),
        options=options,
        database=database,
    )


def map_photos(database, photo_dir, sparse_dir, options: SfMOptions = SfMOptions()):
    """COLMAP's incremental mapping of a matched database: the largest model, or None.

    Single-threaded and seeded by default (``options.threads``, ``options.seed``), so
    the same database gives the same model bit for bit.
    """
    pycolmap = _pycolmap()
    pycolmap.set_random_seed(options.seed)
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = options.threads
    mapping.random_seed = options.seed
    mapping.mapper.num_threads = options.threads
    mapping.mapper.random_seed = options.seed
    mapping.triangulation.random_seed = options.seed
    mapping.ba_refine_principal_point = options.refine_principal_point
    mapping.extract_colors = False
    mapping.min_model_size = 3
    models = pycolmap.incremental_mapping(database, photo_dir, sparse_dir, options=mapping)
    # The largest model; ties go to the lowest index (deterministic).
    best = max(sorted(models), key=lambda k: models[k].num_reg_images(), default=None)
    return models[best] if best is not None else None


def registered_views(reconstruction) -> dict:
    """{photo name: (pycolmap.Camera, (3, 4) cam_from_world)} of the registered photos."""
    views = {}
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.images[image_id]
        views[image.name] = (reconstruction.cameras[image.camera_id], np.asarray(image.cam_from_world().matrix()))
    return dict(sorted(views.items()))


__all__ = ["SfMOptions", "SfMResult", "reconstruct", "map_photos", "list_photos", "registered_views", "PHOTO_SUFFIXES"]

"""Registration of a structured-light scan to a CT surface (paper sections 2.1 and 2.6).

The scan is partial (the surface the scanner saw from above) and the CT surface is
closed (it includes walls and undersides the scanner never saw), so the scan is
the *source* and the CT surface the *target*: every scan point has a counterpart
on the CT surface, not the other way round, and a robust kernel discounts the
scan's loose fragments and ragged borders.

Steps: a global initialisation (FPFH features on voxel-downsampled copies with
Fast Global Registration or RANSAC, or three or more landmark pairs, or a given
initial transform), a coarse point-to-plane ICP at the voxel size, then a robust
(Tukey) point-to-plane ICP of a seeded random subsample of the scan against the
full-resolution CT vertices with the CT mesh's normals. Residuals are measured on
every scan vertex (to the CT vertices' tangent planes). Open3D's RANSAC, FGR and ICP run
single-threaded here by default (RANSAC is not reproducible across threads even when
seeded); the FPFH features, the same with any thread count, take the caller's threads.
"""

from __future__ import annotations

import contextlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from .. import frames
from ..errors import InputError
from .mesh import ScanMesh

GLOBAL_METHODS = ("fgr", "ransac")
KERNELS = ("tukey", "huber", "none")


@dataclass(frozen=True)
class RegistrationOptions:
    """Settings of :func:`register_scan` (lengths in mm).

    Attributes
    ----------
    voxel_mm : float
        Voxel size of the downsampled copies used for features and coarse ICP.
    normal_radius_mm, feature_radius_mm : float or None
        Neighbourhood radii for normals and FPFH (default 2 and 5 voxels).
    global_method : {"fgr", "ransac"}
        Fast Global Registration (default: faster and as accurate, docs/scan.md) or
        RANSAC on FPFH correspondences.
    hypotheses : int
        Global runs with seeds ``seed, seed + 1, ...`` (the first with
        ``global_method``, the others RANSAC, since FGR does not depend on the
        seed), plus the chosen pose turned 180 degrees about each of the scan's
        principal axes; after coarse ICP, two that
        fit about equally well (``ambiguity_fitness``) but disagree by more than
        ``ambiguity_deg`` or ``ambiguity_mm`` make the fit ambiguous.
    ransac_iterations : int
        RANSAC's iteration cap (confidence 0.999) when it is ``global_method``.
    rival_ransac_iterations : int
        The cap for the rival RANSAC runs (``hypotheses`` beyond the first): a
        rival only has to find another pose where one fits as well; 30 k keeps
        it at a third of the cost.
    seed : int
        Seeds Open3D's random generator and the ICP subsample.
    icp_max_distance_mm : float
        Correspondence distance of the fine ICP; also the overlap threshold.
    icp_iterations : int
        Iterations of the fine ICP (the coarse one runs 30).
    kernel : {"tukey", "huber", "none"}
        Robust loss of the fine ICP, with scale ``kernel_scale_mm``.
    subsample : int
        Scan points in the fine ICP's correspondence search (0: every vertex).
    min_overlap : float
        Refuse when fewer than this fraction of scan vertices lie within
        ``icp_max_distance_mm`` of the CT surface after ICP.
    ambiguity_deg, ambiguity_mm, ambiguity_fitness : float
        See ``hypotheses``; ``ambiguity_fitness`` is the ratio of a rival's
        coarse fitness to the best above which it counts as "about equal".
    landmark_fre_mm : float
        Refuse landmark pairs whose rigid fit leaves a larger RMS residual.
    landmark_shift_mm : float
        Refuse when ICP moves any landmark further than this from where the
        landmark fit put it (the landmarks and the surfaces disagree).
    threads : int
        Open3D threads during registration (1: reproducible bytes).
    """

    voxel_mm: float = 2.0
    normal_radius_mm: float | None = None
    feature_radius_mm: float | None = None
    global_method: str = "fgr"
    hypotheses: int = 2
    ransac_iterations: int = 100_000
    rival_ransac_iterations: int = 30_000
    seed: int = 0
    icp_max_distance_mm: float = 1.0
    icp_iterations: int = 30
    kernel: str = "tukey"
    kernel_scale_mm: float = 0.5
    subsample: int = 100_000
    min_overlap: float = 0.3
    ambiguity_deg: float = 2.0
    ambiguity_mm: float = 2.0
    ambiguity_fitness: float = 0.9
    landmark_fre_mm: float = 3.0
    landmark_shift_mm: float = 5.0
    threads: int = 1

    def __post_init__(self):
        src = "RegistrationOptions"
        positive = ("voxel_mm", "icp_max_distance_mm", "kernel_scale_mm", "ambiguity_deg", "ambiguity_mm",
                    "landmark_fre_mm", "landmark_shift_mm")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise InputError(src, f"{name} must be a positive number, got {value!r}")
        for name in ("normal_radius_mm", "feature_radius_mm"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value > 0):
                raise InputError(src, f"{name} must be positive or None, got {value!r}")
        if self.global_method not in GLOBAL_METHODS:
            raise InputError(src, f"global_method must be one of {', '.join(GLOBAL_METHODS)}, "
                                  f"got {self.global_method!r}")
        if self.kernel not in KERNELS:
            raise InputError(src, f"kernel must be one of {', '.join(KERNELS)}, got {self.kernel!r}")
        for name, low in (("hypotheses", 1), ("ransac_iterations", 1), ("rival_ransac_iterations", 1),
                          ("icp_iterations", 1), ("threads", 1),
                          ("subsample", 0), ("seed", 0)):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low:
                raise InputError(src, f"{name} must be an integer >= {low}, got {value!r}")
        for name in ("min_overlap", "ambiguity_fitness"):
            value = getattr(self, name)
            if not (0 <= value <= 1):
                raise InputError(src, f"{name} must be in [0, 1], got {value!r}")

    @property
    def normal_radius(self) -> float:
        return self.normal_radius_mm if self.normal_radius_mm is not None else 2.0 * self.voxel_mm

    @property
    def feature_radius(self) -> float:
        return self.feature_radius_mm if self.feature_radius_mm is not None else 5.0 * self.voxel_mm


@dataclass(frozen=True, eq=False)
class ScanRegistration:
    """The scan registered to a CT surface.

    Attributes
    ----------
    ct_from_scan : (4, 4) ndarray
        Rigid transform taking scan coordinates to CT mm.
    fitness : float
        Fraction of the fine ICP's scan points with a correspondence.
    inlier_rmse_mm : float
        RMS distance from the CT surface over the scan vertices in the overlap
        (not Open3D's point-to-point figure, which measures the CT's vertex spacing).
    overlap_fraction : float
        Fraction of all scan vertices within ``icp_max_distance_mm`` of the CT surface.
    residual_mm : (N,) ndarray of float64
        Signed distance of each scan vertex from the CT surface (positive outside,
        along the CT triangle's normal); NaN outside the overlap.
    method : str
        ``"fgr+icp"``, ``"ransac+icp"``, ``"landmarks+icp"`` or ``"initial+icp"``.
    hypotheses : tuple of dict
        Each start after coarse ICP (a global run's seed, or ``flipJ``: the chosen
        pose turned 180 degrees about the scan's principal axis J): fitness,
        rotation and translation from the chosen one.
    landmark_fre_mm : float or None
        RMS residual of the landmark fit, when landmarks were given.
    """

    ct_from_scan: np.ndarray
    fitness: float
    inlier_rmse_mm: float
    overlap_fraction: float
    residual_mm: np.ndarray
    method: str
    hypotheses: tuple = field(default=())
    landmark_fre_mm: float | None = None

    def summary(self) -> dict:
        """JSON-ready figures: the transform, fit measures and residual statistics (mm)."""
        r = self.residual_mm[np.isfinite(self.residual_mm)]
        return {
            "method": self.method,
            "ct_from_scan": np.round(self.ct_from_scan, 9).tolist(),
            "fitness": round(float(self.fitness), 6),
            "inlier_rmse_mm": round(float(self.inlier_rmse_mm), 6),
            "overlap_fraction": round(float(self.overlap_fraction), 6),
            "n_vertices": int(len(self.residual_mm)),
            "residual_rms_mm": round(float(np.sqrt(np.mean(r**2))), 6) if len(r) else None,
            "residual_median_abs_mm": round(float(np.median(np.abs(r))), 6) if len(r) else None,
            "residual_p95_abs_mm": round(float(np.percentile(np.abs(r), 95)), 6) if len(r) else None,
            "landmark_fre_mm": None if self.landmark_fre_mm is None else round(float(self.landmark_fre_mm), 6),
            "hypotheses": list(self.hypotheses),
        }


@contextlib.contextmanager
def _open3d_threads(n: int):
    import open3d as o3d

    before = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(int(n))
    try:
        yield
    finally:
        o3d.utility.set_max_threads(before)


def rotation_angle_deg(a, b) -> float:
    """Angle (degrees) of the rotation between two 4x4 rigid transforms."""
    r = np.asarray(a)[:3, :3].T @ np.asarray(b)[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))))


def kabsch(source_points, target_points) -> np.ndarray:
    """Least-squares rigid transform (no scale) taking ``source_points`` onto ``target_points``.

    Parameters
    ----------
    source_points, target_points : (K, 3) array_like, K >= 3, matched rows

    Returns
    -------
    (4, 4) ndarray
    """
    p = np.asarray(source_points, dtype=np.float64)
    q = np.asarray(target_points, dtype=np.float64)
    pc, qc = p.mean(0), q.mean(0)
    u, _, vt = np.linalg.svd((p - pc).T @ (q - qc))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return frames.rigid(r, qc - r @ pc)


def read_landmark_pairs(scan_markups, ct_markups) -> tuple[np.ndarray, np.ndarray]:
    """Matched landmark pairs from two Slicer markup files with the same labels.

    Parameters
    ----------
    scan_markups : path
        Points picked on the scan (its own frame, mm).
    ct_markups : path
        The same landmarks picked on the CT (CT mm).

    Returns
    -------
    scan_points, ct_points : (K, 3) ndarrays, rows matched by label (sorted)

    Raises
    ------
    InputError
        Fewer than three labels in common, or a label in one file only.
    """
    from ..markups import read_points

    scan = read_points(scan_markups)
    ct = read_points(ct_markups)
    only_scan = sorted(set(scan) - set(ct))
    only_ct = sorted(set(ct) - set(scan))
    if only_scan:
        raise InputError(str(scan_markups), f"landmark(s) {', '.join(only_scan)} have no partner in {ct_markups}")
    if only_ct:
        raise InputError(str(ct_markups), f"landmark(s) {', '.join(only_ct)} have no partner in {scan_markups}")
    labels = sorted(scan)
    if len(labels) < 3:
        raise InputError(str(scan_markups), f"{len(labels)} landmark pair(s); registration needs at least 3")
    return np.array([scan[k] for k in labels]), np.array([ct[k] for k in labels])


def _check_landmarks(landmarks, source):
    try:
        s, c = (np.asarray(x, dtype=np.float64) for x in landmarks)
    except (TypeError, ValueError):
        raise InputError(source, "landmarks must be a pair (scan_points, ct_points) of (K, 3) arrays") from None
    if s.ndim != 2 or s.shape[1] != 3 or s.shape != c.shape:
        raise InputError(source, f"landmarks must be two matched (K, 3) arrays, got {s.shape} and {c.shape}")
    if len(s) < 3:
        raise InputError(source, f"{len(s)} landmark pair(s); registration needs at least 3")
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(c))):
        raise InputError(source, "a landmark is not finite")
    if np.linalg.matrix_rank(s - s.mean(0), tol=1e-6) < 2:
        raise InputError(source, "the scan landmarks are collinear; a rigid fit needs three not on a line")
    return s, c


def _pcd(points, normals=None):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    return pc


def _mesh_normals(vertices, triangles) -> np.ndarray:
    """Area-weighted vertex normals of a triangle mesh (unit; zero where undefined)."""
    v, t = vertices, triangles
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    idx = t.ravel()
    w = np.repeat(fn, 3, axis=0)  # each face normal to its three corners (bincount: far faster than add.at)
    n = np.stack([np.bincount(idx, weights=w[:, k], minlength=len(v)) for k in range(3)], axis=1)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def _edge_length(vertices, triangles) -> float:
    """Longest edge of a sample of triangles (how far a surface point can be from every vertex)."""
    t = triangles[:: max(1, len(triangles) // 20000)]
    e = np.linalg.norm(vertices[t] - vertices[np.roll(t, 1, axis=1)], axis=2)
    return float(e.max())


def _scan_downsampled(scan, options):
    """The scan on the voxel grid, with normals from its triangles.

    Every k-th triangle's centroid and normal (k keeps ~200 k of them: still
    hundreds per 2 mm voxel on a dense scan) are averaged per voxel; cheaper than
    vertex normals of a million-vertex mesh, and oriented as the mesh is.
    """
    t = scan.triangles[:: max(1, len(scan.triangles) // 200_000)]
    v = scan.vertices
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    n = np.cross(b - a, c - a)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    good = length[:, 0] > 0
    return _downsampled(((a + b + c) / 3.0)[good], (n / np.where(length > 0, length, 1.0))[good], options)


def _features(pcd, options):
    import open3d as o3d

    return o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=options.feature_radius, max_nn=100))


def _downsampled(points, normals, options):
    """Voxel-downsampled copy with unit normals (mesh normals averaged per voxel)."""
    pc = _pcd(points, normals).voxel_down_sample(options.voxel_mm)
    pc.normalize_normals()
    return pc


def _global(src, tgt, fs, ft, options, seed, method, iterations):
    import open3d as o3d

    reg = o3d.pipelines.registration
    dist = 1.5 * options.voxel_mm
    o3d.utility.random.seed(int(seed))
    if method == "fgr":
        # decrease_mu=True is the C++ default (graduated non-convexity); Python's is False.
        opt = reg.FastGlobalRegistrationOption(use_absolute_scale=True, decrease_mu=True,
                                               maximum_correspondence_distance=dist, iteration_number=64)
        return np.asarray(reg.registration_fgr_based_on_feature_matching(src, tgt, fs, ft, opt).transformation)
    checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)]
    res = reg.registration_ransac_based_on_feature_matching(
        src, tgt, fs, ft, True, dist, reg.TransformationEstimationPointToPoint(False), 3, checkers,
        reg.RANSACConvergenceCriteria(int(iterations), 0.999))
    return np.asarray(res.transformation)


def _icp(src, tgt, init, distance, iterations, kernel=None):
    import open3d as o3d

    reg = o3d.pipelines.registration
    plane = reg.TransformationEstimationPointToPlane
    est = plane() if kernel is None else plane(kernel)
    res = reg.registration_icp(src, tgt, distance, np.asarray(init, dtype=np.float64), est,
                               reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7,
                                                          max_iteration=int(iterations)))
    return np.array(res.transformation), float(res.fitness), float(res.inlier_rmse)


def _kernel(options):
    import open3d as o3d

    reg = o3d.pipelines.registration
    if options.kernel == "tukey":
        return reg.TukeyLoss(k=options.kernel_scale_mm)
    if options.kernel == "huber":
        return reg.HuberLoss(k=options.kernel_scale_mm)
    return None


class _SurfaceDistance:
    """Signed distance (mm) from the CT surface, positive outside.

    The distance to the nearest CT vertex's tangent plane (its area-weighted
    normal), as the point-to-plane ICP measures it; beyond ``near_mm`` of every
    vertex the distance to the nearest vertex (an upper bound) instead, so that a
    point far off the surface never reads as on it. On a mesh of ~1 mm edges over
    tissue-like curvature the tangent plane is within a few microns of the surface.
    """

    def __init__(self, vertices, normals, near_mm):
        from scipy.spatial import cKDTree

        self.vertices, self.normals, self.near = vertices, normals, float(near_mm)
        self.tree = cKDTree(vertices)

    def __call__(self, points) -> np.ndarray:
        d, i = self.tree.query(points, workers=1)
        plane = np.einsum("ij,ij->i", points - self.vertices[i], self.normals[i])
        return np.where(d <= self.near, plane, np.copysign(d, plane))


def register_scan(scan: ScanMesh, ct_vertices, ct_triangles, options: RegistrationOptions = RegistrationOptions(),
                  landmarks=None, initial=None) -> ScanRegistration:
    """Register a scan to a CT surface: global initialisation, then robust point-to-plane ICP.

    Parameters
    ----------
    scan : ScanMesh
        The scan in its own frame (mm).
    ct_vertices : (K, 3) array_like
        The CT surface's vertices, CT mm (one frame's surface, paper section 2.4).
    ct_triangles : (L, 3) array_like of int
        Its triangles, consistently oriented (normals outward).
    options : RegistrationOptions
    landmarks : pair of (P, 3) arrays, optional
        ``(scan_points, ct_points)``, P >= 3 matched pairs (:func:`read_landmark_pairs`);
        replaces the feature-based global step.
    initial : (4, 4) array_like, optional
        A ``ct_from_scan`` to start ICP from; replaces the global step.

    Returns
    -------
    ScanRegistration

    Raises
    ------
    InputError
        Naming the scan: too little overlap after ICP, an ambiguous fit (global
        hypotheses that fit equally well but disagree), landmarks that disagree
        with each other or with the surfaces.
    """
    if not isinstance(scan, ScanMesh):
        raise InputError("scan", f"expected a ScanMesh, got {type(scan).__name__}")
    if not isinstance(options, RegistrationOptions):
        raise InputError("options", "expected RegistrationOptions")
    source = scan.source
    ct_v = np.asarray(ct_vertices, dtype=np.float64)
    ct_t = np.asarray(ct_triangles)
    if ct_v.ndim != 2 or ct_v.shape[1] != 3 or len(ct_v) < 3 or not np.all(np.isfinite(ct_v)):
        raise InputError("CT surface", "vertices must be a finite (K, 3) array")
    if ct_t.ndim != 2 or ct_t.shape[1] != 3 or len(ct_t) == 0 or ct_t.min() < 0 or ct_t.max() >= len(ct_v):
        raise InputError("CT surface", "triangles must index its vertices, shape (L, 3)")
    if landmarks is not None and initial is not None:
        raise InputError(source, "give landmarks or an initial transform, not both")
    if initial is not None:
        initial = frames.validate_rigid(np.asarray(initial, dtype=np.float64), "initial ct_from_scan")
    lm = _check_landmarks(landmarks, source) if landmarks is not None else None

    import open3d as o3d

    feature_threads = o3d.utility.get_max_threads()  # the caller's (the task's) thread count
    with _open3d_threads(options.threads):
        return _register(scan, ct_v, ct_t.astype(np.int64), options, lm, initial, feature_threads)


def _register(scan, ct_v, ct_t, options, lm, initial, feature_threads):
    source = scan.source
    ct_n = _mesh_normals(ct_v, ct_t)
    tgt_full = _pcd(ct_v, ct_n)
    distance = _SurfaceDistance(ct_v, ct_n, near_mm=2.0 * options.icp_max_distance_mm + _edge_length(ct_v, ct_t))
    tgt_small = _downsampled(ct_v, ct_n, options)
    src_small = _scan_downsampled(scan, options)
    coarse_d = 2.0 * options.voxel_mm
    hypotheses = []
    fre = None
    if lm is not None:
        start = kabsch(*lm)
        fre = float(np.sqrt(np.mean(np.sum((frames.apply(start, lm[0]) - lm[1]) ** 2, axis=1))))
        if fre > options.landmark_fre_mm:
            raise InputError(source, f"the landmark pairs disagree with each other: rigid fit RMS {fre:.2f} mm "
                                     f"> {options.landmark_fre_mm:g} mm (mislabelled or misplaced points?)")
        coarse, _, _ = _icp(src_small, tgt_small, start, coarse_d, 30)
        coarse, _, _ = _icp(src_small, tgt_full, coarse, options.voxel_mm, 30)
        method = "landmarks+icp"
    elif initial is not None:
        start = initial
        coarse, _, _ = _icp(src_small, tgt_small, start, coarse_d, 30)
        coarse, _, _ = _icp(src_small, tgt_full, coarse, options.voxel_mm, 30)
        method = "initial+icp"
    else:
        # FPFH describes each point on its own: the same features with any thread
        # count, so they take the task's threads (ICP and RANSAC keep options.threads).
        with _open3d_threads(feature_threads):
            fs, ft = _features(src_small, options), _features(tgt_small, options)
        runs = []
        small = np.asarray(src_small.points)

        def refine(t0, full=True):
            # coarse ICP on the voxel grids, then (full) the voxel copy against the full-resolution
            # CT, scored by the fraction of it within icp_max_distance of the CT surface (the
            # voxel grids' own fitness is too lax to tell a turned near-symmetric fit).
            t2, _, _ = _icp(src_small, tgt_small, t0, coarse_d, 30)
            if full:
                t2, _, _ = _icp(src_small, tgt_full, t2, options.voxel_mm, 30)
            d = distance(frames.apply(t2, small))
            return t2, float(np.mean(np.abs(d) <= options.icp_max_distance_mm))

        # Each global step's refinement (ICP and distances, no random numbers) runs on a
        # thread beside the next global step (Open3D releases the GIL), which alone
        # draws from Open3D's seeded generator: the same poses as one after another.
        with ThreadPoolExecutor(max_workers=2, thread_name_prefix="registration") as pool:
            refined = []
            for k in range(options.hypotheses):
                seed = options.seed + k
                # FGR is deterministic whatever the seed: its rivals are seeded RANSAC runs.
                how = options.global_method if k == 0 else "ransac"
                iterations = options.ransac_iterations if k == 0 else options.rival_ransac_iterations
                refined.append((seed, pool.submit(refine, _global(src_small, tgt_small, fs, ft, options, seed, how,
                                                                  iterations))))
            runs = [(seed, *future.result()) for seed, future in refined]
        best = max(range(len(runs)), key=lambda i: (runs[i][2], -i))
        coarse, best_fit = runs[best][1], runs[best][2]
        # Rival starts: the best pose turned 180 degrees about each principal axis of
        # the scan (a near-symmetric surface fits as well turned; feature matching on
        # it may find only one of the poses).
        pts = np.asarray(src_small.points)
        centre = pts.mean(0)
        axes = np.linalg.eigh(np.cov((pts - centre).T))[1]
        def rival(j):
            flip = frames.rigid(axes @ np.diag([-1.0 if i != j else 1.0 for i in range(3)]) @ axes.T, np.zeros(3))
            turned = coarse @ frames.rigid(np.eye(3), centre) @ flip @ frames.rigid(np.eye(3), -centre)
            # voxel grids only: a turned start far from any fit wanders through all its
            # iterations, and the full-resolution step would triple its cost
            t1, fit = refine(turned, full=False)
            if fit >= options.ambiguity_fitness * best_fit:  # a real rival: refine it as the others
                t1, fit = refine(t1)
            return f"flip{j}", t1, fit

        with ThreadPoolExecutor(max_workers=2, thread_name_prefix="registration") as pool:  # ICP only: any order
            runs += list(pool.map(rival, range(3)))
        best = max(range(len(runs)), key=lambda i: (runs[i][2], -i))  # a turned start may fit better
        coarse, best_fit = runs[best][1], runs[best][2]
        if best_fit < options.min_overlap:  # nothing fits: an overlap problem, not an ambiguity
            raise InputError(source, f"too little overlap with the CT surface: at best {best_fit:.1%} of the scan "
                                     f"within "
                                     f"{options.icp_max_distance_mm:g} mm of it (< {options.min_overlap:.0%})")
        for seed, t1, fit in runs:
            angle = rotation_angle_deg(coarse, t1)
            shift = float(np.linalg.norm(frames.apply(t1, centre[None]) - frames.apply(coarse, centre[None])))
            hypotheses.append({"start": str(seed), "fitness": round(fit, 6), "rotation_deg": round(angle, 4),
                               "translation_mm": round(shift, 4)})
            differ = angle > options.ambiguity_deg or shift > options.ambiguity_mm
            if fit >= options.ambiguity_fitness * best_fit and differ:
                raise InputError(source, f"ambiguous fit to the CT surface: starts {runs[best][0]} and {seed} fit "
                                         f"about "
                                         f"equally well (fitness {best_fit:.2f}, {fit:.2f}) but differ by "
                                         f"{angle:.1f} deg / {shift:.1f} mm; give landmarks or an initial transform")
        method = f"{options.global_method}+icp"

    # Fine ICP: a seeded random subsample of the scan vertices (the search cost grows
    # with the source size; docs/scan.md measures what it costs in accuracy).
    n = scan.n_vertices
    if options.subsample and options.subsample < n:
        rng = np.random.default_rng(options.seed)
        pick = np.sort(rng.choice(n, size=options.subsample, replace=False))
        src_fine = _pcd(scan.vertices[pick])
    else:
        src_fine = _pcd(scan.vertices)
    final, fitness, _ = _icp(src_fine, tgt_full, coarse, options.icp_max_distance_mm, options.icp_iterations,
                                _kernel(options))

    if lm is not None:
        moved = np.linalg.norm(frames.apply(final, lm[0]) - frames.apply(start, lm[0]), axis=1).max()
        if moved > options.landmark_shift_mm:
            raise InputError(source, f"the landmarks disagree with the surfaces: ICP moved a landmark {moved:.1f} mm "
                                     f"from the landmark fit (> {options.landmark_shift_mm:g} mm)")

    residual = distance(frames.apply(final, scan.vertices))
    inside = np.abs(residual) <= options.icp_max_distance_mm
    overlap = float(np.mean(inside))
    if overlap < options.min_overlap:
        raise InputError(source, f"too little overlap with the CT surface: {overlap:.1%} of the scan within "
                                 f"{options.icp_max_distance_mm:g} mm after registration (< {options.min_overlap:.0%})")
    rmse = float(np.sqrt(np.mean(residual[inside] ** 2)))
    residual = np.where(inside, residual, np.nan)
    return ScanRegistration(final, fitness, rmse, overlap, residual, method, tuple(hypotheses), fre)

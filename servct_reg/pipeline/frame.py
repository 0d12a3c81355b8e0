"""One frame through every stage (paper 2.3-2.8): :func:`build_frame` -> :class:`FrameResult`.

With a :class:`~servct_reg.cache.StageCache` every stage is looked up by its
key first (:func:`frame_keys`, docs/scale.md): a rerun after no change reads
every stage back, and one after editing a frame's marks recomputes that frame
from its alignment on (the CT steps, the independent estimates and the scan's
registration do not depend on the marks).
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields, replace

import numpy as np
import open3d as o3d

from ..align.consensus import Consensus, consensus, frame_confidence
from ..align.optimise import align_multistart, pixel_scales
from ..align.overlay import overlay_pair
from ..align.photo import build_pyramid, photo_score, texture_fraction
from ..baselines import compute_disparity
from ..cache import StageCache, file_digest, value_digest
from ..calibration import StereoCalibration
from ..case import FrameInputs
from ..ct.endoscope import EndoscopeGeometry
from ..dataset import Frame, ReferenceMaps
from ..initial_pose import InitialPose
from ..manual_alignment import read_manual_alignments
from ..pose import ConstrainedPose
from ..reference import StereoReference, render_reference
from ..render import SurfaceScene
from ..stopwatch import Stopwatch
from ..uncertainty import Uncertainty, curvature_sigma, reference_uncertainty
from .extras import reference_valid
from .geometry import FrameGeometry, frame_geometry
from .inputs import check_manual_alignments, read_rectified_pair
from .options import BuildOptions
from .scan_stage import ScanStage, TextureDecision, decide_texture, reference_rgb, scan_stage

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class FrameResult:
    """What :func:`build_frame` made and measured on one frame.

    Attributes
    ----------
    frame : dataset.Frame
        The rectified pair and its CT reference maps, as written to the dataset.
    consensus : Consensus
        The averaged pose, inliers, spread, per-pixel uncertainty, confidence.
    scene : SurfaceScene
        The CT surface the reference was rendered from.
    endoscope : EndoscopeGeometry
    initial_pose : InitialPose
        The pose from the marks (or from the proposed marks).
    alignments : list of Alignment or None
        The automatic alignments (None with ``alignment="manual"``).
    overlays : (blended, edges) pair of images or None
    reference : StereoReference
        The reference maps rendered at the consensus pose.
    calibration : StereoCalibration
        The calibration the frame was built with.
    ct_spacing_mm : tuple
        The CT's voxel size (x, y, z).
    figures : dict
        What every stage measured (the frame's entry of ``build_report.json``, without its id).
    seconds : dict
        Time per stage (the frame's entry of ``timings.json``).
    scan : ScanStage or None
        The case's scan registered to this frame's CT surface (None without a scan).
    texture : TextureDecision or None
        Whether the alignment used the scan's texture, and why (None without a scan).
    reference_rgb : StereoReference or None
        The reference rendered from the registered scan (``Reference_RGB``).
    uncertainty : Uncertainty or None
        The reference's per-pixel standard deviations (pose spread, pose, CT
        surface, outline; :mod:`servct_reg.uncertainty`).
    pose : ConstrainedPose or None
        The frame's constrained pose (initial pose, shaft, bounds).
    cache_record : dict
        Per stage, the stage-cache lookups of this frame, ``{"hits": n, "misses": n}``
        (:meth:`~servct_reg.cache.StageCache.record`; empty without a cache).
    """

    frame: Frame
    consensus: Consensus
    scene: SurfaceScene
    endoscope: EndoscopeGeometry
    initial_pose: InitialPose
    alignments: list | None
    overlays: tuple | None
    reference: StereoReference
    calibration: StereoCalibration
    ct_spacing_mm: tuple
    figures: dict
    seconds: dict
    scan: ScanStage | None = None
    texture: TextureDecision | None = None
    reference_rgb: StereoReference | None = None
    uncertainty: Uncertainty | None = None
    pose: ConstrainedPose | None = None
    cache_record: dict = field(default_factory=dict)

    @property
    def id(self) -> int:
        return self.frame.id


def _start_events(progress):
    """``align_multistart``'s per-start callback as the build's progress events (one per start)."""
    if progress is None:
        return None
    from ..progress import START_EVENT

    return lambda number, n_starts, alignment: progress(START_EVENT, start=number, cost=float(alignment.cost))


def _alignments(inputs, geometry: FrameGeometry, left, right, stereo, options: BuildOptions, texture=None,
                progress=None):
    """The frame's alignments (manual, automatic or both pooled): poses, costs, the
    automatic ones, and each pose's scan-texture ZNCC (None without texture).

    With the scan's texture every pose is costed by the combined objective at full
    resolution (what the automatic alignments minimised), manual ones included, so
    that pooled costs compare like with like."""
    poses, costs, zncc, automatic = [], [], [], None
    if options.alignment in ("manual", "both"):
        manual = read_manual_alignments(inputs.manual_alignments, geometry.pose)
        level = build_pyramid(left, right, stereo, (0,), options.align.photo)[0]
        for p in manual:
            cost = photo_score(geometry.scene, p, level, options.align.photo).cost
            if texture is not None:
                tex = texture.score(p, level)
                cost += options.align.texture_weight * tex.cost
                zncc.append(tex.zncc)
            poses.append(p)
            costs.append(cost)
    if options.alignment in ("auto", "both"):
        # as many starts at once as the task has ray-casting threads (pinned_threads)
        automatic = align_multistart(geometry.scene, left, right, stereo, geometry.pose, options.align,
                                     texture=texture, progress=_start_events(progress),
                                     workers=o3d.utility.get_max_threads())
        poses += [a.cam_from_ct for a in automatic]
        costs += [a.cost if a.objective is None else a.objective for a in automatic]
        zncc += [a.texture_zncc for a in automatic]
    return poses, costs, automatic, (zncc if texture is not None else None)


def _params(pose: ConstrainedPose, cam_from_ct) -> dict:
    p = pose.params(cam_from_ct)
    # + 0.0: a held shift reads 0.0, not -0.0
    return {"rotation_deg": (np.rad2deg(p[:3]).round(4) + 0.0).tolist(), "shift_mm": round(float(p[3]), 4) + 0.0}


def _figures(geometry: FrameGeometry, poses, costs, cons: Consensus, ref, texture, options) -> dict:
    """The frame's entry of ``build_report.json``: what every stage measured."""
    init, pose = geometry.initial_pose, geometry.pose
    return dict(
        alignment_source=options.alignment,
        segmentation=geometry.segmentation.summary(),
        surface={k: v for k, v in geometry.surface.summary().items() if k != "seconds"},  # times: timings.json
        endoscope={k: v for k, v in geometry.endoscope.to_dict().items() if k in (
            "axis", "tip_face_centre", "tip_face_normal", "radius_mm", "bevel_deg", "axis_rms_mm", "tip_rule")},
        initial_pose={"baseline_mm": init.baseline_mm, "target_distance_mm": init.target_distance_mm,
                      "target_angle_deg": init.target_angle_deg, "proposed_marks": init.proposed},
        alignments=[{**_params(pose, p), "cost": round(float(c), 6)} for p, c in zip(poses, costs)],
        consensus=cons.summary(),
        final_params=_params(pose, cons.cam_from_ct),
        # the shifts above count from this depth behind the tip face (None: from the face)
        pinhole_offset={"mm": options.pinhole_offset_mm, "mode": options.pinhole_offset_mode},
        cam_from_ct=cons.cam_from_ct.tolist(),
        coverage=float(np.mean(np.isfinite(ref.disparity))),
        texture_fraction=texture,
    )


def _pose_sigma(geometry: FrameGeometry, left, right, stereo, cam_from_ct, texture, options: BuildOptions):
    """The pose's standard deviations from the curvature of the objective the alignment
    minimised (photo-consistency at full resolution, plus the scan's texture when it
    took part), probed ``probe_px`` of image motion either side of the pose."""
    level = build_pyramid(left, right, stereo, (0,), options.align.photo)[0]

    def objective(cam_from_ct):
        cost = photo_score(geometry.scene, cam_from_ct, level, options.align.photo).cost
        if texture is not None:
            cost += options.align.texture_weight * texture.score(cam_from_ct, level).cost
        return cost

    probe = options.uncertainty.probe_px / pixel_scales(geometry.scene, geometry.pose, stereo)
    return curvature_sigma(objective, geometry.pose, cam_from_ct, probe, options.uncertainty)


#: The :class:`BuildOptions` fields the stages' keys hold (:func:`frame_keys`) and those
#: that change nothing a stage computes (the dataset's naming, the confident mask's
#: threshold, whether the overlays stage runs at all). Every field is one or the other.
KEYED_OPTIONS = ("segmentation", "surface", "endoscope", "surface_level_hu", "bounds", "camera_centre",
                 "pinhole_offset_mm", "pinhole_offset_mode", "align", "alignment", "texture", "texture_options",
                 "registration", "consensus", "estimates", "reference", "uncertainty", "rgb_beyond_ct_mm")
UNKEYED_OPTIONS = ("naming", "confident_max_std_px", "overlays")


def _view_keys(cache: StageCache, inputs: FrameInputs, options: BuildOptions, calibration_digest: str) -> dict:
    """The keys of the view and of the independent estimates (they need no CT step)."""
    view = cache.key("view", left=file_digest(inputs.left), right=file_digest(inputs.right),
                     images=inputs.images, calibration=calibration_digest)
    return {"view": view, "estimates": cache.key("estimates", view=view, methods=options.estimates)}


def _estimates_in_background(inputs, calibration, options: BuildOptions, cache: StageCache | None):
    """The rectified pair, and the independent estimates started on a thread.

    They need no CT step, and the CT steps mostly hold one core: OpenCV's
    matchers release the GIL and run beside them. With a cache the thread looks
    its stage up first, on a fork of the frame's cache (the counters are merged
    by :func:`build_frame` once the CT steps are done, so the record keeps the
    stages' order).

    Returns
    -------
    left, right : (H, W, 3) ndarray
    future : concurrent.futures.Future
        Of the estimates (dict of method -> disparity).
    fork : StageCache or None
    """
    left, right = read_rectified_pair(inputs, calibration)
    stereo = calibration.rectified

    def compute():
        return {name: compute_disparity(name, left, right, stereo) for name in options.estimates}

    fork = None
    run = compute
    if cache is not None:
        fork = cache.fork()
        key = _view_keys(fork, inputs, options, value_digest(calibration))["estimates"]
        run = lambda: fork.get_or_compute("estimates", key, compute)  # noqa: E731
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="estimates")
    future = pool.submit(run)
    pool.shutdown(wait=False)  # the thread ends with its one task
    return left, right, future, fork


def frame_keys(cache: StageCache, inputs: FrameInputs, calibration: StereoCalibration, options: BuildOptions,
               geometry: FrameGeometry, scan=None, scan_landmarks=None) -> dict:
    """The stage-cache keys of a frame's stages after its CT steps (docs/scale.md).

    Each key holds what the stage's result depends on, and nothing else, so
    that an edit recomputes the stages it changes and only those:

    - ``view``: the image files' bytes, their kind and the calibration's content;
    - ``pose``: the endoscope's key (the CT steps' own keys are in
      ``geometry.cache_keys``), the marks' bytes, the calibration (its baseline)
      and the camera-centre options: the constrained pose the alignment searches;
    - ``estimates``: the view and the methods;
    - ``scan_registration``: the surface's key, the scan's and the landmark
      pairs' content and the registration and texture options;
    - ``texture_decision``: the registration, the surface, the pose, the view,
      the texture mode, the photo-consistency and consensus options;
    - ``alignment``: the surface, the pose, the view, the manual alignments'
      bytes, the texture decision and the alignment options;
    - ``consensus`` (alignment, estimates), ``reference``, ``pose_sigma``,
      ``uncertainty``, ``reference_rgb`` and ``overlays``: their upstream keys
      and their own options.

    Every option of :class:`BuildOptions` is in a key or in :data:`UNKEYED_OPTIONS`.
    """
    k = dict(geometry.cache_keys)
    calibration_digest = value_digest(calibration)
    k.update(_view_keys(cache, inputs, options, calibration_digest))
    k["pose"] = cache.key("pose", endoscope=k["endoscope"], calibration=calibration_digest,
                          marks=None if inputs.marks is None else file_digest(inputs.marks),
                          camera_centre=options.camera_centre, pinhole_offset_mm=options.pinhole_offset_mm,
                          pinhole_offset_mode=options.pinhole_offset_mode, bounds=options.bounds)
    decision = None
    if scan is not None:
        k["scan_registration"] = cache.key(
            # the scan's content, not the path it was read from (a moved case folder still hits)
            "scan_registration", surface=k["surface"], scan=value_digest(replace(scan, source="")),
            landmarks=None if scan_landmarks is None else value_digest(tuple(scan_landmarks)),
            registration=options.registration, texture_options=options.texture_options)
        decision = k["texture_decision"] = cache.key(
            "texture_decision", scan=k["scan_registration"], surface=k["surface"], pose=k["pose"], view=k["view"],
            texture=options.texture, photo=options.align.photo, consensus=options.consensus)
    manual = None if inputs.manual_alignments is None else file_digest(inputs.manual_alignments)
    k["alignment"] = cache.key("alignment", surface=k["surface"], pose=k["pose"], view=k["view"], manual=manual,
                               texture=decision, alignment=options.alignment, align=options.align)
    k["consensus"] = cache.key("consensus", alignment=k["alignment"], estimates=k["estimates"],
                               options=options.consensus)
    k["reference"] = cache.key("reference", consensus=k["consensus"], options=options.reference)
    k["pose_sigma"] = cache.key("pose_sigma", consensus=k["consensus"], options=options.uncertainty)
    k["uncertainty"] = cache.key("uncertainty", pose_sigma=k["pose_sigma"], options=options.uncertainty)
    if scan is not None:
        k["reference_rgb"] = cache.key("reference_rgb", reference=k["reference"], scan=k["scan_registration"],
                                       options=options.reference, beyond_ct_mm=options.rgb_beyond_ct_mm)
    k["overlays"] = cache.key("overlays", consensus=k["consensus"])
    return k


def _check_option_coverage():
    names = {f.name for f in fields(BuildOptions)}
    listed = set(KEYED_OPTIONS) | set(UNKEYED_OPTIONS)
    if names != listed:  # a new option must be put in a key (or said to change no stage)
        raise RuntimeError(f"BuildOptions fields not classified for the stage cache: {sorted(names ^ listed)}")


class _Once:
    """A value computed the first time it is asked for (only a stage that is not cached asks)."""

    def __init__(self, compute):
        self._compute, self._value, self._done = compute, None, False

    def __call__(self):
        if not self._done:
            self._value, self._done = self._compute(), True
        return self._value


class _Stages:
    """Runs a frame's stage through the cache (when there is one) under its key."""

    def __init__(self, cache: StageCache | None, keys: dict | None):
        self.cache, self.keys = cache, keys
        if cache is not None:
            _check_option_coverage()

    def __call__(self, stage: str, compute):
        if self.cache is None:
            return compute()
        return self.cache.get_or_compute(stage, self.keys[stage], compute)


def build_frame(inputs: FrameInputs, calibration: StereoCalibration, options: BuildOptions,
                scan=None, scan_landmarks=None, cache: StageCache | None = None, progress=None) -> FrameResult:
    """Run every stage on one frame (paper 2.3-2.8, and 2.6/3 with a scan).

    Parameters
    ----------
    inputs : FrameInputs
        The frame's files.
    calibration : StereoCalibration
        The case's calibration (rectifies raw images; gives the rig).
    options : BuildOptions
        Usually :func:`~servct_reg.pipeline.case_options` of the frame's case.
    scan : ScanMesh, optional
        The case's textured scan (:func:`~servct_reg.scan.read_scan`): registered
        to the frame's CT surface, it lends its texture to the alignment
        (``options.texture``) and gives ``Reference_RGB``.
    scan_landmarks : (scan_points, ct_points), optional
        Landmark pairs for this frame's registration, replacing its feature-based
        global step (:func:`~servct_reg.pipeline.scan_landmark_pairs`).
    cache : StageCache, optional
        Look every stage up first (:func:`frame_keys`): the CT steps, the
        independent estimates, the scan's registration, the texture decision,
        the alignments and what follows them. The result is the same, to the
        byte, with or without it. The frame's lookups are in the result's
        ``cache_record`` (``cache``'s own counters are left alone: the frame
        may run in another process, on a copy of it; merge with
        :meth:`StageCache.merge`).
    progress : callable, optional
        ``progress(stage, **info)`` at the end of each stage (the build's
        :class:`~servct_reg.progress.BuildProgress`, here or through Dask).

    Returns
    -------
    FrameResult
    """
    check_manual_alignments(inputs, options)  # before the CT work, also when called alone
    stereo = calibration.rectified
    lap = Stopwatch(on_lap=progress)
    frame_cache = None if cache is None else cache.fork()
    left, right, estimates, estimates_cache = _estimates_in_background(inputs, calibration, options, frame_cache)
    try:
        geometry = frame_geometry(inputs, calibration, options, lap, cache=frame_cache)
    except BaseException:
        estimates.cancel()
        raise
    keys = None
    if frame_cache is not None and geometry.cache_keys is not None:
        keys = frame_keys(frame_cache, inputs, calibration, options, geometry, scan, scan_landmarks)
    stages = _Stages(frame_cache if keys is not None else None, keys)
    half = _Once(lambda: build_pyramid(left, right, stereo, (1,), options.align.photo)[1])  # texture's scale
    estimates = estimates.result()
    if estimates_cache is not None:
        frame_cache.merge(estimates_cache.record())
    lap("independent estimates")
    stage = decision = None
    if scan is not None:
        stage = stages("scan_registration", lambda: scan_stage(scan, geometry, options.registration,
                                                                options.texture_options, scan_landmarks))
        decision = stages("texture_decision", lambda: decide_texture(
            options.texture, stage, geometry, left, half() if options.texture != "off" else None, stereo,
            options.align.photo, options.consensus))
        log.info("frame %03d: scan registered (%s, inlier RMSE %.3f mm, overlap %.0f %%); texture %s",
                 inputs.id, stage.registration.method, stage.registration.inlier_rmse_mm,
                 100 * stage.registration.overlap_fraction, "on" if decision.used else "off")
        lap("scan registration")
    target = stage.target if decision is not None and decision.used else None
    aligned = stages("alignment", lambda: dict(zip(("poses", "costs", "automatic", "zncc"), _alignments(
        inputs, geometry, left, right, stereo, options, texture=target, progress=progress))))
    poses, costs, automatic, texture_zncc = (aligned[k] for k in ("poses", "costs", "automatic", "zncc"))
    lap("alignment")

    scene = geometry.scene

    def averaged():
        best = poses[int(np.argmin(costs))]
        texture = texture_fraction(left, scene.render_view(best, stereo.K1, stereo.image_size).hit,
                                   options.align.photo)
        texture_terms = {}
        if target is not None:
            texture_terms = {"texture_zncc": texture_zncc, "scan_support": target.support(best, half())}
        cons = consensus(scene, stereo, poses, costs, texture, estimates, options=options.consensus,
                         texture_decides=False, **texture_terms)
        return {"texture": texture, "consensus": cons}

    averaged = stages("consensus", averaged)
    texture, cons = averaged["texture"], averaged["consensus"]
    ref = stages("reference", lambda: render_reference(scene, cons.cam_from_ct, stereo, options.reference))
    pose_sigma, curvature = stages("pose_sigma", lambda: _pose_sigma(geometry, left, right, stereo, cons.cam_from_ct,
                                                                     target, options))
    uncertainty = stages("uncertainty", lambda: reference_uncertainty(
        scene, stereo, geometry.pose, cons.cam_from_ct, max(geometry.ct_spacing_mm), cons.disparity_std,
        cons.depth_std, geometry.surface.approximate_triangles, pose_sigma, options.uncertainty))
    cons = frame_confidence(cons, uncertainty.disparity_std, reference_valid(ref.occlusion_left, ref.disparity),
                            options.consensus)
    ref_rgb = None
    if stage is not None:
        ref_rgb = stages("reference_rgb", lambda: reference_rgb(stage, ref, cons.cam_from_ct, stereo,
                                                                options.reference, options.rgb_beyond_ct_mm))
    lap("averaging and reference")

    overlays = None
    if options.overlays:
        overlays = stages("overlays", lambda: overlay_pair(scene, cons.cam_from_ct, stereo, left, right))
    figures = _figures(geometry, poses, costs, cons, ref, texture, options)
    figures["uncertainty"] = {**uncertainty.summary(), "curvature": curvature.tolist()}
    if stage is not None:
        figures["scan"] = stage.registration.summary()
        figures["texture"] = decision.summary()
        figures["coverage_rgb"] = float(np.mean(np.isfinite(ref_rgb.disparity)))
    offset = "" if options.pinhole_offset_mm is None else \
        f" from the pinhole offset {options.pinhole_offset_mm:.3f} mm ({options.pinhole_offset_mode})"
    log.info("frame %03d: %d/%d inlier alignments, spread %.3f px, confidence %s, shift %.2f mm%s",
             inputs.id, cons.inliers.sum(), len(poses), float(np.max(cons.spread_px[cons.inliers])),
             cons.confidence, figures["final_params"]["shift_mm"], offset)
    references = {"CT": ReferenceMaps.from_reference(ref)}
    if ref_rgb is not None:
        references["RGB"] = ReferenceMaps.from_reference(ref_rgb)
    frame = Frame(inputs.id, left, right, stereo, references)
    return FrameResult(frame, cons, scene, geometry.endoscope, geometry.initial_pose, automatic, overlays, ref,
                       calibration, geometry.ct_spacing_mm, figures, lap.seconds, stage, decision, ref_rgb,
                       uncertainty, geometry.pose, {} if frame_cache is None else frame_cache.record())

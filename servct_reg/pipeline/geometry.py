"""The CT side of a frame (paper 2.3-2.4): one stage for ``servct-reg build`` and
``servct-reg segment``.

:func:`ct_stage` reads the CT, segments the tissue and the endoscope with the
hand edits, extracts the tissue surface and measures the endoscope; with marks,
the left-camera mark tells which end of the endoscope is the tip (docs/ct.md
measures this rule against the tip rules that use the scan alone).
With a :class:`~servct_reg.cache.StageCache` the segmentation, the endoscope
and the surface are each looked up by their inputs' content first; the
endoscope's key holds the end the marks choose, not the marks themselves
(:func:`_cached_ct`), so that moving a mark on the tip face recomputes no CT step.
:func:`frame_geometry` adds what the alignment starts from: the initial pose
from the marks (or marks proposed from the tip) and the constrained pose.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, replace

import numpy as np

from ..cache import StageCache, file_digest
from ..calibration import StereoCalibration
from ..case import FrameInputs
from ..ct.endoscope import EndoscopeGeometry, EndoscopeOptions, locate_endoscope
from ..ct.io import CTVolume, read_ct
from ..ct.segment import Segmentation, SegmentationOptions, read_edits, segment
from ..ct.surface import Surface, SurfaceOptions, extract_surface, surface_from_segmentation
from ..initial_pose import InitialPose, initial_pose, marks_on_tip, propose_marks
from ..markups import Marks, read_marks
from ..pose import ConstrainedPose
from ..render import SurfaceScene
from .options import BuildOptions

log = logging.getLogger(__name__)


def _no_lap(name):
    return None


@dataclass(frozen=True, eq=False)
class CTStage:
    """One CT read, segmented, meshed and its endoscope measured (paper 2.3-2.4).

    Attributes
    ----------
    ct : CTVolume
    segmentation : Segmentation
        Tissue and endoscope masks (with the hand edits applied).
    surface : Surface
        The tissue surface in LPS mm.
    endoscope : EndoscopeGeometry
        Shaft axis, tip face, radius.
    marks : Marks or None
        The frame's marks (checked to lie inside the CT), if given.
    edits : str or None
        The hand-edit label map applied, if any.
    """

    ct: CTVolume
    segmentation: Segmentation
    surface: Surface
    endoscope: EndoscopeGeometry
    marks: Marks | None
    edits: str | None = None

    @property
    def ct_spacing_mm(self) -> tuple:
        """The CT's voxel size (x, y, z): the scale of the surface's own error."""
        return tuple(float(s) for s in self.ct.spacing)

    def summary(self) -> dict:
        """What every step measured, JSON-ready (``servct-reg segment``'s ``segmentation.json``).

        Timings are left out (they go to the log): same inputs, same bytes.
        """
        report = {
            "ct": self.ct.source,
            "ct_size": list(self.ct.size),
            "ct_spacing_mm": self.ct.spacing.tolist(),
            "edits": self.edits,
            "segmentation": self.segmentation.summary(),
            "surface": {k: v for k, v in self.surface.summary().items() if k != "seconds"},
            "endoscope": self.endoscope.to_dict(),
        }
        if self.marks is not None:
            report["marks"] = {"file": self.marks.source, **marks_on_tip(self.marks, self.endoscope)}
        return report


def ct_stage(ct_path, edits=None, marks=None, *, segmentation: SegmentationOptions | None = None,
             surface: SurfaceOptions | None = None, endoscope: EndoscopeOptions | None = None,
             surface_level_hu: float | None = None, lap=_no_lap, cache: StageCache | None = None) -> CTStage:
    """Read a CT and run the CT half of the method on it (paper 2.3-2.4).

    Parameters
    ----------
    ct_path : path
        CT volume (NIfTI, NRRD, MHA) or DICOM series folder.
    edits : path, optional
        Hand-edited label map in the CT's geometry (1 add, 2 remove).
    marks : path or Marks, optional
        The frame's marks. Their left camera tells which end of the endoscope
        is the tip (``tip_near_mm``) unless ``endoscope`` already gives a point.
    segmentation, surface, endoscope : options of the three steps, optional
        Defaults: the paper's (``SegmentationOptions()`` and so on).
    surface_level_hu : float, optional
        Iso-level of the surface; None: the segmentation's tissue threshold.
    lap : callable, optional
        Called with a step name after each step (the build's timings).
    cache : StageCache, optional
        Reuse the segmentation, endoscope and surface computed before from the
        same CT and edits bytes, options and source (the CT is still read: the
        stage holds it).

    Returns
    -------
    CTStage

    Raises
    ------
    InputError
        Unreadable CT, edits or marks, marks outside the CT, no endoscope, ...
    """
    segmentation = segmentation or SegmentationOptions()
    surface = surface or SurfaceOptions()
    endoscope = endoscope or EndoscopeOptions()
    if cache is not None:
        parts = _cached_ct(ct_path, edits, marks, segmentation, surface, endoscope, surface_level_hu, lap, cache)
        return CTStage(parts.ct(), parts.segmentation, parts.surface, parts.endoscope, parts.marks,
                       None if edits is None else os.fspath(edits))
    ct = read_ct(ct_path)
    if marks is not None:
        marks = (marks if isinstance(marks, Marks) else read_marks(marks)).check_inside(ct)
    label_map = read_edits(edits, ct) if edits is not None else None
    seg = segment(ct, segmentation, label_map)
    lap("segmentation")
    if marks is not None and endoscope.tip_near_mm is None:
        endoscope = replace(endoscope, tip_near_mm=tuple(float(x) for x in marks.left_camera))
    geometry = locate_endoscope(ct, seg.endoscope, seg.tissue, endoscope)
    lap("endoscope")
    # The tip is the side the surface is seen from: painted membranes put that face on the true one.
    front = geometry.tip_face_centre
    if surface_level_hu is None:
        mesh = surface_from_segmentation(ct, seg, surface, front_mm=front)
    else:
        mesh = extract_surface(ct, seg.tissue, surface_level_hu, surface, front_mm=front)
    lap("surface")
    return CTStage(ct, seg, mesh, geometry, marks, None if edits is None else os.fspath(edits))


class _LazyCT:
    """The CT, read the first time a step that is not cached needs its voxels."""

    def __init__(self, path):
        self.path, self._ct = path, None

    def __call__(self) -> CTVolume:
        if self._ct is None:
            self._ct = read_ct(self.path)
        return self._ct


def _ct_geometry(ct: CTVolume) -> dict:
    return {"shape": tuple(int(n) for n in ct.shape), "origin": ct.origin, "spacing": ct.spacing,
            "direction": ct.direction}


def _header_volume(geometry: dict, source) -> CTVolume:
    """A volume with the CT's geometry and no voxels (one zero, broadcast to its
    shape): what checking the marks against the CT needs, without reading it."""
    array = np.broadcast_to(np.zeros((), dtype=np.int16), geometry["shape"])
    return CTVolume(array, geometry["origin"], geometry["spacing"], geometry["direction"], os.fspath(source))


def shaft_ends(ct: CTVolume, endoscope_mask, geometry: EndoscopeGeometry) -> np.ndarray:
    """The two ends of the endoscope segment along its measured shaft axis, (2, 3) LPS mm,
    in lexicographic (x, y, z) order: the candidates the tip rule chooses between.

    :func:`~servct_reg.ct.endoscope.locate_endoscope` takes the segment's extent
    along its axis line (``axis_point``, ``axis``: the line is the same whichever
    end is the tip, only its direction flips), and a hint point picks the end
    nearer to it; these are the same two points.
    """
    points = ct.zyx_to_physical(np.argwhere(np.asarray(endoscope_mask, bool)).astype(np.float64))
    c, a = np.asarray(geometry.axis_point, np.float64), np.asarray(geometry.axis, np.float64)
    s = (points - c) @ a
    ends = np.stack([c + s.min() * a, c + s.max() * a])
    return ends[np.lexsort(ends.T[::-1])]


@dataclass(frozen=True, eq=False)
class _CTParts:
    ct: _LazyCT
    segmentation: Segmentation
    surface: Surface
    endoscope: EndoscopeGeometry
    marks: Marks | None
    ct_spacing_mm: tuple
    keys: dict | None  # None: the steps after these cannot be keyed (and are not cached)


def _cached_ct(ct_path, edits, marks, seg_options: SegmentationOptions, surf_options: SurfaceOptions,
               endo_options: EndoscopeOptions, surface_level_hu, lap, cache: StageCache) -> _CTParts:
    """:func:`ct_stage`'s steps, each looked up in ``cache`` first (the CT read only if one is not there).

    Keys: the segmentation's is the CT's and the edits' bytes and its options;
    the endoscope's and the surface's add the upstream keys and their own options.
    The marks change the endoscope only through the end they choose as the tip
    (the end nearer to the left camera mark: ``tip_near_mm``), so the endoscope
    is keyed by that end, found from the two candidate ends stored under the
    segmentation's key (:func:`shaft_ends`), and located with the end itself as
    the hint. A mark moved on the tip face then changes no CT key; a mark moved
    to the other end of the shaft does.
    """
    ct = _LazyCT(ct_path)
    edits_digest = None if edits is None else file_digest(edits)
    seg_key = cache.key("segmentation", ct=file_digest(ct_path), edits=edits_digest, options=seg_options)

    def segmentation():
        volume = ct()
        label_map = read_edits(edits, volume) if edits is not None else None
        return {"segmentation": segment(volume, seg_options, label_map), "ct": _ct_geometry(volume)}

    entry = cache.get_or_compute("segmentation", seg_key, segmentation)
    seg, geometry = entry["segmentation"], entry["ct"]
    if marks is not None:
        marks = (marks if isinstance(marks, Marks) else read_marks(marks)).check_inside(_header_volume(geometry,
                                                                                                      ct_path))
    lap("segmentation")

    hint = endo_options.tip_near_mm
    if hint is None and marks is not None:
        hint = tuple(float(x) for x in marks.left_camera)
    base = replace(endo_options, tip_near_mm=None)
    endo = None
    if hint is None:
        endo_key = cache.key("endoscope", segmentation=seg_key, options=base, tip_end="rule")
        endo = cache.get_or_compute("endoscope", endo_key,
                                    lambda: locate_endoscope(ct(), seg.endoscope, seg.tissue, base))
    else:
        ends_key = cache.key("endoscope_ends", segmentation=seg_key, options=base)
        ends = cache.lookup("endoscope_ends", ends_key)
        located = None
        if ends is None:
            # First time for this segmentation: locate with the hint as given, then store the candidates.
            located = locate_endoscope(ct(), seg.endoscope, seg.tissue, replace(base, tip_near_mm=hint))
            ends = shaft_ends(ct(), seg.endoscope, located)
            if int(np.argmax(ends @ located.axis)) == _nearest(ends, hint):  # the tip is the end the hint chose
                cache.store("endoscope_ends", ends_key, ends)
            else:  # not the two candidates this rule assumes: nothing is stored under an end
                log.warning("%s: the endoscope's tip is not the segment end nearest the marks; its CT steps "
                            "are not cached", ct_path)
                endo_key = None
                endo = located
        if endo is None:
            end = _nearest(ends, hint)
            endo_key = cache.key("endoscope", segmentation=seg_key, options=base, tip_end=end)
            near = replace(base, tip_near_mm=tuple(float(x) for x in ends[end]))
            endo = cache.get_or_compute(
                "endoscope", endo_key,
                (lambda: located) if located is not None else
                (lambda: locate_endoscope(ct(), seg.endoscope, seg.tissue, near)))
    lap("endoscope")

    front = endo.tip_face_centre
    surf_key = cache.key("surface", segmentation=seg_key, endoscope=endo_key, level_hu=surface_level_hu,
                         options=surf_options)

    def surface():
        if surface_level_hu is None:
            return surface_from_segmentation(ct(), seg, surf_options, front_mm=front)
        return extract_surface(ct(), seg.tissue, surface_level_hu, surf_options, front_mm=front)

    mesh = surface() if endo_key is None else cache.get_or_compute("surface", surf_key, surface)
    lap("surface")
    spacing = tuple(float(x) for x in geometry["spacing"])
    keys = None if endo_key is None else {"segmentation": seg_key, "endoscope": endo_key, "surface": surf_key}
    return _CTParts(ct, seg, mesh, endo, marks, spacing, keys)


def _nearest(ends, point) -> int:
    return int(np.argmin(np.linalg.norm(np.asarray(ends) - np.asarray(point, np.float64), axis=1)))


def tip_pose(initial_cam_from_ct, endoscope: EndoscopeGeometry, baseline_mm: float,
             options: BuildOptions) -> ConstrainedPose:
    """The constrained pose of the "tip" camera-centre rule, its shift counted from the pinhole offset.

    With ``options.pinhole_offset_mm`` (the calibration check's measurement, paper
    2.5) the shift's origin moves from the tip face to that depth behind it along
    the shaft: the alignment starts there and its bounds are about it
    (``pinhole_offset_mode`` "start"), or the shift is held there ("hold": zero
    shift bounds). The pose's ``shift`` parameter is then the correction to the
    measured offset.

    Parameters
    ----------
    initial_cam_from_ct : (4, 4) array_like
        The initial pose (its rotation is used).
    endoscope : EndoscopeGeometry
        The measured shaft axis and tip face centre.
    baseline_mm : float
        The calibrated baseline.
    options : BuildOptions

    Returns
    -------
    ConstrainedPose
    """
    offset = options.pinhole_offset_mm or 0.0
    bounds = options.bounds
    if options.pinhole_offset_mm is not None and options.pinhole_offset_mode == "hold":
        bounds = replace(bounds, shift_mm=0.0)
    tip = np.asarray(endoscope.tip_face_centre, dtype=np.float64) - offset * np.asarray(endoscope.axis)
    return ConstrainedPose(initial_cam_from_ct, endoscope.axis, bounds, tip_centre=tip, baseline_mm=baseline_mm)


@dataclass(frozen=True, eq=False)
class FrameGeometry:
    """The CT side of one frame: what the alignment starts from (paper 2.3-2.4)."""

    segmentation: Segmentation
    surface: Surface
    scene: SurfaceScene
    endoscope: EndoscopeGeometry
    initial_pose: InitialPose
    pose: ConstrainedPose  # the initial pose with the shaft axis and the bounds
    ct_spacing_mm: tuple  # the CT's voxel size (x, y, z), the scale of the surface's own error
    cache_keys: dict | None = None  # the CT steps' stage-cache keys (None: built without a cache)


def frame_geometry(inputs: FrameInputs, calibration: StereoCalibration, options: BuildOptions,
                   lap=_no_lap, cache: StageCache | None = None) -> FrameGeometry:
    """The CT stage of a frame, its surface as a scene, and its initial and constrained pose.

    Parameters
    ----------
    inputs : FrameInputs
        The frame's files (CT, hand edits, marks).
    calibration : StereoCalibration
        Gives the baseline that places the pinholes about the tip centre.
    options : BuildOptions
    lap : callable, optional
        Called with a stage name after each stage (the build's timings).
    cache : StageCache, optional
        Look the segmentation, endoscope and surface up first (:func:`_cached_ct`;
        the CT is then read only when one of them is computed).

    Returns
    -------
    FrameGeometry
    """
    stereo = calibration.rectified
    if cache is None:
        stage = ct_stage(inputs.ct, inputs.segmentation_edits, inputs.marks, segmentation=options.segmentation,
                         surface=options.surface, endoscope=options.endoscope,
                         surface_level_hu=options.surface_level_hu, lap=lap)
        keys = None
    else:
        stage = _cached_ct(inputs.ct, inputs.segmentation_edits, inputs.marks, options.segmentation,
                           options.surface, options.endoscope, options.surface_level_hu, lap, cache)
        keys = stage.keys
    scene = SurfaceScene(stage.surface.vertices, stage.surface.triangles, source=f"{inputs.ct} surface")
    endoscope, marks = stage.endoscope, stage.marks
    if marks is None:
        marks = propose_marks(endoscope, baseline_mm=stereo.baseline, source=f"{inputs.ct} (proposed marks)")
        log.warning("frame %03d: no marks; camera points proposed from the tip geometry", inputs.id)
    init = initial_pose(marks)
    if options.camera_centre == "tip":
        pose = tip_pose(init.cam_from_ct, endoscope, stereo.baseline, options)
    else:  # "marks"
        pose = ConstrainedPose(init.cam_from_ct, endoscope.axis, options.bounds)
    lap("marks and pose")
    return FrameGeometry(stage.segmentation, stage.surface, scene, endoscope, init, pose, stage.ct_spacing_mm,
                         keys)

"""Where the phantom's endoscope looks in each frame.

Paper section 2.1 and Fig. 1: the SERV-CT frames view different organs from
different positions, with depths of about 40-150 mm, a kidney with and without
its fascia (the smooth, featureless hard case), liver lobes with overhanging
edges, bowel loops and fat. Each experiment here has a list of eight view
specifications (cycled for more frames); each frame draws a pose from its
specification and keeps the first one that is physically possible and shows a
full, well-spread depth range:

* the shaft does not touch tissue anywhere in the field of view (rays cast
  from around the shaft, backwards, hit nothing) and leaves the body through
  the opened cavity;
* at least 97 % of the left raw image sees tissue, nothing closer than
  ``min_depth_mm`` and at most 2 % beyond ``max_depth_mm``;
* the landmarks the view must show are in the image and not hidden.

If poses keep failing, the tilt and distance ranges widen in four stages.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from .. import frames
from ..render import SurfaceScene
from .endoscope import Endoscope, EndoscopePose, place_endoscope


@dataclass(frozen=True)
class ViewSpec:
    """How one frame looks at the anatomy.

    Attributes
    ----------
    name : str
        What the frame shows (recorded in the truth).
    landmark : str
        Anatomy landmark the optical axis aims at.
    fascia : bool
        Whether the kidney fascia is present in this frame.
    distance_mm : (float, float)
        Range of the distance from the left pinhole to the aimed surface point.
    tilt_deg : (float, float)
        Range of the angle between the optical axis and straight down
        (posterior), or the landmark's inward normal when it has one.
    must_see : tuple of str
        Landmarks that must be in the left image (40 px inside) and not hidden.
    """

    name: str
    landmark: str
    fascia: bool = True
    distance_mm: tuple = (55.0, 90.0)
    tilt_deg: tuple = (5.0, 30.0)
    must_see: tuple = ()


# Eight views per experiment (SERV-CT has eight frames in each). Experiment 1's
# first view holds a membrane and an air pocket, so a one-frame phantom has both.
VIEWS = {
    1: (
        ViewSpec("bowel loops, a membrane and fat with an air pocket", "membrane_pocket",
                 distance_mm=(60.0, 90.0), must_see=("membrane_1", "pocket_fat")),
        ViewSpec("liver lobes with overhanging edges", "liver_edge", distance_mm=(60.0, 90.0)),
        ViewSpec("kidney under its fascia", "kidney", fascia=True, distance_mm=(50.0, 75.0), must_see=("kidney",)),
        ViewSpec("fat lobules beside the kidney", "pocket_fat", distance_mm=(50.0, 70.0), must_see=("pocket_fat",)),
        ViewSpec("bowel under the peritoneal fold", "fold", distance_mm=(60.0, 90.0), tilt_deg=(15.0, 35.0)),
        ViewSpec("liver lobe with an air pocket", "pocket_liver", distance_mm=(55.0, 80.0), must_see=("pocket_liver",)),
        ViewSpec("overview of the bowel", "bowel", distance_mm=(85.0, 110.0)),
        ViewSpec("a membrane between loops", "membrane_2", distance_mm=(55.0, 75.0), must_see=("membrane_2",)),
    ),
    2: (
        ViewSpec("bare kidney (no fascia)", "kidney", fascia=False, distance_mm=(50.0, 75.0), must_see=("kidney",)),
        ViewSpec("kidney with its fascia", "kidney", fascia=True, distance_mm=(50.0, 75.0), must_see=("kidney",)),
        ViewSpec("bare kidney, lateral", "kidney_lateral", fascia=False, distance_mm=(55.0, 80.0)),
        ViewSpec("bowel loops and a membrane", "membrane_1", fascia=False, distance_mm=(55.0, 75.0),
                 must_see=("membrane_1",)),
        ViewSpec("liver lobes with an air pocket", "pocket_liver", fascia=False, distance_mm=(60.0, 90.0),
                 must_see=("pocket_liver",)),
        ViewSpec("fat with an air pocket", "pocket_fat", fascia=False, distance_mm=(50.0, 70.0),
                 must_see=("pocket_fat",)),
        ViewSpec("bowel under the peritoneal fold", "fold", fascia=False, distance_mm=(60.0, 90.0),
                 tilt_deg=(15.0, 35.0)),
        ViewSpec("overview", "bowel", fascia=False, distance_mm=(85.0, 110.0)),
    ),
}


@dataclass(frozen=True, eq=False)
class SampledView:
    """A frame's accepted endoscope pose and what its left camera sees.

    Attributes
    ----------
    spec : ViewSpec
    pose : EndoscopePose
    aim_point : (3,) ndarray
        Surface point on the left camera's optical axis (CT mm).
    coverage : float
        Fraction of (sub-sampled) left raw pixels that see tissue.
    depth_range_mm : (float, float)
        2nd and 98th percentile of the left raw depth.
    attempts : int
        Poses drawn before this one was accepted.
    requested : ViewSpec or None
        The specification asked for, when ``spec`` is a fallback from it.
    """

    spec: ViewSpec
    pose: EndoscopePose
    aim_point: np.ndarray
    coverage: float
    depth_range_mm: tuple
    attempts: int
    requested: ViewSpec | None = None


def _camera_rotation(v, x_hint, roll_rad) -> np.ndarray:
    """Columns (x, y, z) of a camera looking along ``v`` with x near ``x_hint``, rolled."""
    v = v / np.linalg.norm(v)
    x = x_hint - (x_hint @ v) * v
    x /= np.linalg.norm(x)
    x = Rotation.from_rotvec(roll_rad * v).apply(x)
    y = np.cross(v, x)
    return np.stack([x, y, v], axis=1)


def _shaft_clear(scene: SurfaceScene, pose: EndoscopePose, margin_mm: float, reach_mm: float) -> bool:
    """True when rays from the tip face around the shaft, cast backwards, hit nothing."""
    a = pose.axis
    e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    beta = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    r = pose.scope.radius_mm + margin_mm
    # Start a little ahead of the face so the rim of a bevelled tip is covered too.
    start = pose.tip_centre + (pose.scope.radius_mm + margin_mm) * a
    origins = np.concatenate([start[None], start + r * (np.cos(beta)[:, None] * e1 + np.sin(beta)[:, None] * e2)])
    hits = scene.cast(origins, np.broadcast_to(-a, origins.shape))
    return bool(np.all(hits.t > reach_mm))


def _in_view(anatomy, scene: SurfaceScene, rig, pose: EndoscopePose, landmark: str, margin_px: float = 40.0) -> bool:
    """Whether a landmark projects into the left raw image and nothing hides it."""
    point = anatomy.landmark_ct(landmark)
    in_cam = frames.apply(pose.left_raw_from_ct, point)
    if in_cam[2] <= 0:
        return False
    u, v = rig.project("left", in_cam[None])[0]
    if not (margin_px <= u <= rig.width - 1 - margin_px and margin_px <= v <= rig.height - 1 - margin_px):
        return False
    return not bool(scene.segment_blocked(pose.pinholes[0][None], point[None], 2.0)[0])


def sample_view(anatomy, scene: SurfaceScene, rig, scope: Endoscope, spec: ViewSpec, rng,
                min_depth_mm: float = 40.0, max_depth_mm: float = 150.0, max_attempts: int = 400,
                stride: int = 8) -> SampledView:
    """Draw an endoscope pose for ``spec`` that passes the checks above.

    Parameters
    ----------
    anatomy : Anatomy
    scene : SurfaceScene
        The true surface of this frame's anatomy state.
    rig : RawStereoRig
        The true raw stereo rig (its right camera centre places the right pinhole).
    scope : Endoscope
    spec : ViewSpec
    rng : numpy.random.Generator
    min_depth_mm, max_depth_mm : float
        Depth range the left view must stay in.
    max_attempts : int
    stride : int
        Pixel stride of the coverage check.

    Returns
    -------
    SampledView

    Raises
    ------
    RuntimeError
        When no pose passes within ``max_attempts`` (a layout bug, not bad input).
    """
    rot_anat = anatomy.ct_from_anatomy[:3, :3]
    lateral = rot_anat[:, 0]
    normal = anatomy.landmark_normal_ct(spec.landmark)
    # Look along the landmark's inward normal when it has one, else straight down.
    down = rot_anat[:, 1] if normal is None else -normal
    aim = anatomy.landmark_ct(spec.landmark)
    right_centre = frames.camera_centre(rig.right_from_left)
    directions = rig.raw_directions("left")[::stride, ::stride]
    stages = 4  # widen the tilt and distance ranges stage by stage if poses keep failing
    for attempt in range(1, max_attempts + 1):
        stage = min((attempt - 1) * stages // max_attempts, stages - 1)
        tilt = np.radians(rng.uniform(spec.tilt_deg[0], spec.tilt_deg[1] + 8.0 * stage))
        azimuth = rng.uniform(0, 2 * np.pi)
        roll = np.radians(rng.uniform(-35.0, 35.0))
        distance = rng.uniform(spec.distance_mm[0] - 4.0 * stage, spec.distance_mm[1] + 8.0 * stage)
        side = np.cross(down, lateral if abs(down @ lateral) < 0.9 else rot_anat[:, 2])
        side = Rotation.from_rotvec(azimuth * down).apply(side / np.linalg.norm(side))
        v = Rotation.from_rotvec(tilt * side).apply(down)
        hit = scene.cast((aim - 250.0 * v)[None], v[None])
        if not hit.hit[0]:
            continue
        surface_point = aim - 250.0 * v + float(hit.t[0]) * v
        # Aim at the landmark's own surface, not at something far in front of it.
        if np.linalg.norm(surface_point - aim) > 35.0:
            continue
        rot = _camera_rotation(v, lateral, roll)
        ct_from_left = frames.rigid(rot, surface_point - distance * v)
        pose = place_endoscope(scope, right_centre, ct_from_left)
        if anatomy.distance(pose.pinholes, fascia=spec.fascia)[0].min() < 15.0:
            continue
        if not _shaft_clear(scene, pose, 2.0, 300.0):
            continue
        handle = anatomy.to_anatomy(pose.tip_centre - 300.0 * pose.axis)
        if anatomy.wall.shape.top_distance(handle)[0] < 20.0:
            continue  # the shaft must leave the body through the opening, into the room
        view = scene.render_view(pose.left_raw_from_ct, None, None, directions=directions)
        coverage = float(np.mean(view.hit))
        if coverage < 0.97:
            continue
        depth = view.depth[view.hit]
        lo, hi = np.percentile(depth, [2.0, 98.0])
        if depth.min() < min_depth_mm or hi > max_depth_mm:
            continue
        if not all(_in_view(anatomy, scene, rig, pose, name) for name in spec.must_see):
            continue
        return SampledView(spec, pose, surface_point, coverage, (float(lo), float(hi)), attempt)
    raise RuntimeError(f"no endoscope pose for view {spec.name!r} in {max_attempts} attempts")


def sample_view_or_fallback(anatomy, scene: SurfaceScene, rig, scope: Endoscope, spec: ViewSpec, rng,
                            **kwargs) -> SampledView:
    """:func:`sample_view`, relaxing ``spec`` when an animal's layout does not allow it.

    In order: the spec; aimed at its first required landmark only; without
    required landmarks; an overview of the bowel. The returned view's
    ``requested`` holds the original spec when a fallback was used.
    """
    fallbacks = [spec]
    if len(spec.must_see) > 1:
        fallbacks.append(replace(spec, landmark=spec.must_see[0], must_see=spec.must_see[:1]))
    if spec.must_see:
        fallbacks.append(replace(spec, must_see=()))
    fallbacks.append(replace(spec, name=f"overview (instead of {spec.name})", landmark="bowel",
                             distance_mm=(85.0, 110.0), tilt_deg=(5.0, 30.0), must_see=()))
    for candidate in fallbacks:
        try:
            view = sample_view(anatomy, scene, rig, scope, candidate, rng, **kwargs)
        except RuntimeError:
            continue
        return view if candidate is spec else replace(view, requested=spec)
    raise RuntimeError(f"no endoscope pose for view {spec.name!r} or its fallbacks")

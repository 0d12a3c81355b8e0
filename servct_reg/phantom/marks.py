"""What a user clicks in the phantom's CT: the camera marks and the target.

Paper section 2.4: the left and right camera positions are marked on the end of
the endoscope in a surface rendering of the CT, and a target point roughly in
the direction of the viewed anatomy. The true marks are the pupils on the tip
face and the anatomy point on the left camera's optical axis; the clicked marks
add the user's error: about 0.6 mm per axis within the tip face (plus a little
off it, where the rendering's surface sits), and a target direction a couple of
degrees off, clicked on the anatomy surface. With a 5.5 mm baseline, 0.6 mm
errors turn the initial x axis by several degrees, which the alignment
(section 2.6) corrects.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..markups import Marks
from ..render import SurfaceScene
from .endoscope import EndoscopePose


def _first_hit(scene: SurfaceScene, origin, direction):
    hit = scene.cast(np.asarray(origin, dtype=np.float64)[None], np.asarray(direction, dtype=np.float64)[None])
    return None if not hit.hit[0] else origin + float(hit.t[0]) * np.asarray(direction)


def true_marks(pose: EndoscopePose, scene: SurfaceScene) -> Marks:
    """Noise-free marks: the pupils and the surface point on the left optical axis."""
    v = pose.viewing_direction
    target = _first_hit(scene, pose.pinholes[0], v)
    if target is None:
        raise RuntimeError("the left optical axis misses the anatomy")  # views guarantee a hit
    return Marks(pose.pupils[0], pose.pupils[1], target, source="truth")


def clicked_marks(true: Marks, pose: EndoscopePose, scene: SurfaceScene, rng, position_sigma_mm: float = 0.6,
                  normal_sigma_mm: float = 0.15, target_sigma_deg: float = 2.0) -> Marks:
    """The marks as a user clicks them, with realistic errors.

    Parameters
    ----------
    true : Marks
        From :func:`true_marks`.
    pose : EndoscopePose
    scene : SurfaceScene
        The true anatomy surface (the target is clicked on it).
    rng : numpy.random.Generator
    position_sigma_mm : float
        Error per axis within the tip face.
    normal_sigma_mm : float
        Error along the face normal.
    target_sigma_deg : float
        Error per axis of the direction from the left mark to the target.

    Returns
    -------
    Marks
    """
    n = pose.face_normal
    e1 = np.cross(n, pose.axis if abs(pose.axis @ n) < 0.99 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)

    def click(p):
        a, b = rng.normal(0.0, position_sigma_mm, 2)
        return p + a * e1 + b * e2 + rng.normal(0.0, normal_sigma_mm) * n

    left, right = click(true.left_camera), click(true.right_camera)
    direction = true.target - true.left_camera
    distance = np.linalg.norm(direction)
    direction /= distance
    p1 = np.cross(direction, e1)
    p1 /= np.linalg.norm(p1)
    p2 = np.cross(direction, p1)
    tilt = np.radians(rng.normal(0.0, target_sigma_deg, 2))
    turned = Rotation.from_rotvec(tilt[0] * p1 + tilt[1] * p2).apply(direction)
    target = _first_hit(scene, left, turned)
    if target is None:
        target = left + distance * turned
    return Marks(left, right, target, source="clicked")

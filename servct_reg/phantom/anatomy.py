"""The phantom's anatomy: an opened ex vivo porcine abdomen as implicit shapes.

Paper section 2.1: the outer tissue layers of a porcine torso were removed to
reveal the organs, which the endoscope views from 40 to 150 mm. The phantom
builds the same kind of scene from signed distances (:mod:`.shapes`) in an
*anatomy frame* (x patient left, y posterior = into the body, z cranial; mm),
placed in the CT's LPS frame by ``ct_from_anatomy``:

* the cavity wall: the body below a curved anterior surface with an
  ellipsoidal, bumpy peritoneal cavity removed from it (it fills the scanner's
  field of view, as a torso does);
* a kidney on the posterior wall (smooth, featureless, specular), optionally
  covered by a 1.6 mm fascia layer that leaves a medial strip bare;
* three flat liver lobes stacked at the cranial end, whose edges overhang;
* two bowel loops, the upper one draped over the lower one;
* fat lobules around the kidney and between the loops;
* a peritoneal fold that overhangs the bowel from the lateral wall;
* thin membranes (0.1-0.35 mm) spanning gaps between loops, which a CT
  threshold loses or breaks;
* air pockets just under a fat lobule and a liver lobe (roofs of 0.1 mm), which
  a threshold opens into craters.

The same geometry gives the CT (an occupancy from the signed distances, see
:meth:`Anatomy.occupancy`) and the true surface (:mod:`.surface`), so the two
agree by construction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.spatial.transform import Rotation

from .. import frames
from .materials import Material
from .shapes import CavityWall, Ellipsoid, HalfSpace, Intersect, Sheet, SmoothSubtract, Tube, smooth_min

# Depth of the subcutaneous fat layer under the anterior body surface (CT only).
_FAT_LAYER_MM = 10.0


@dataclass(frozen=True, eq=False)
class Organ:
    """One solid of the anatomy: a shape, its material and its blend radius."""

    name: str
    material: Material
    shape: object
    blend_mm: float = 0.0


@dataclass(frozen=True, eq=False)
class Pocket:
    """Enclosed air inside ``host`` (an organ name), just under its surface."""

    name: str
    host: str
    shape: Ellipsoid
    roof_mm: float


@dataclass(frozen=True, eq=False)
class Membrane:
    """A thin sheet of tissue (material MEMBRANE)."""

    name: str
    sheet: Sheet


@dataclass(frozen=True, eq=False)
class Anatomy:
    """The anatomy of one experiment (one animal) in the CT frame.

    Attributes
    ----------
    ct_from_anatomy : (4, 4) ndarray
        Pose of the anatomy frame in CT (LPS) millimetres.
    wall : Organ
        The cavity wall (a :class:`~.shapes.CavityWall`).
    organs : tuple of Organ
        Organs inside the cavity, smooth-unioned with the wall in order.
    fascia : Organ
        The kidney fascia, present only in frames whose state has ``fascia``.
    pockets : tuple of Pocket
    membranes : tuple of Membrane
    landmarks : dict
        Named points in the anatomy frame that views aim at.
    landmark_normals : dict
        For some landmarks, the unit outward direction from which they are best
        seen (anatomy frame); views tilt about it instead of straight down.
    """

    ct_from_anatomy: np.ndarray
    wall: Organ
    organs: tuple
    fascia: Organ
    pockets: tuple
    membranes: tuple
    landmarks: dict
    landmark_normals: dict

    # -- frames -------------------------------------------------------------
    @property
    def anatomy_from_ct(self) -> np.ndarray:
        return frames.invert(self.ct_from_anatomy)

    def to_anatomy(self, points_ct) -> np.ndarray:
        return frames.apply(self.anatomy_from_ct, np.asarray(points_ct, dtype=np.float64).reshape(-1, 3))

    def to_ct(self, points_anatomy) -> np.ndarray:
        return frames.apply(self.ct_from_anatomy, np.asarray(points_anatomy, dtype=np.float64).reshape(-1, 3))

    def landmark_ct(self, name: str) -> np.ndarray:
        return self.to_ct(self.landmarks[name])[0]

    def landmark_normal_ct(self, name: str):
        """The outward direction a landmark is seen from, in CT coordinates (None: straight down)."""
        n = self.landmark_normals.get(name)
        return None if n is None else self.ct_from_anatomy[:3, :3] @ n

    def solids(self, fascia: bool) -> tuple:
        """The organs in union order (the wall first), with the fascia if present."""
        return (self.wall,) + tuple(self.organs) + ((self.fascia,) if fascia else ())

    # -- evaluation -----------------------------------------------------------
    @staticmethod
    def _select(p, lo, hi, margin, box):
        """Indices of points within ``margin`` of a solid's box (None = all)."""
        lo, hi = lo - margin, hi + margin
        if np.all(box[0] >= lo) and np.all(box[1] <= hi):
            return None
        if np.any(box[1] < lo) or np.any(box[0] > hi):
            return np.zeros(0, dtype=np.intp)
        inside = (p[:, 0] >= lo[0]) & (p[:, 0] <= hi[0])
        for k in (1, 2):
            inside &= (p[:, k] >= lo[k]) & (p[:, k] <= hi[k])
        return np.flatnonzero(inside)

    def _evaluate(self, p, fascia: bool, margin: float, keep: bool = False):
        """Union distance and nearest solid of anatomy-frame points; with ``keep``,
        also each solid's (selection, distance) for the union occupancy."""
        solids = self.solids(fascia)
        box = (p.min(axis=0), p.max(axis=0)) if len(p) else (np.zeros(3), np.zeros(3))
        d = solids[0].shape.distance(p)
        best = d.copy()
        nearest = np.zeros(len(p), dtype=np.intp)
        parts = [(slice(None), d.copy())] if keep else None
        for index, organ in enumerate(solids[1:], start=1):
            lo, hi = organ.shape.bounds()
            sel = self._select(p, lo, hi, margin, box)
            if sel is None:
                sel = slice(None)
            elif len(sel) == 0:
                continue
            di = organ.shape.distance(p[sel])
            # The fascia lies on the kidney with a sharp edge; organs blend into each other.
            d[sel] = smooth_min(d[sel], di, organ.blend_mm)
            closer = di < best[sel]
            best[sel] = np.where(closer, di, best[sel])
            nearest[sel] = np.where(closer, index, nearest[sel])
            if keep:
                parts.append((sel, di))
        return d, nearest, parts

    def distance(self, points_ct, fascia: bool = True, margin: float = 10.0):
        """Signed distance (mm) to the true tissue surface, and the nearest solid.

        The true surface bounds the tissue as seen from the cavity air: the
        enclosed air pockets are filled (they cannot be seen) and membranes are
        not included (they are thin sheets, meshed explicitly by :mod:`.surface`).

        Parameters
        ----------
        points_ct : (N, 3) array_like
            Points in CT millimetres.
        fascia : bool
            Whether the kidney fascia is present.
        margin : float
            Solids whose bounding box is farther than this are skipped (their
            distance reads as far); keep it above the blend radii.

        Returns
        -------
        d : (N,) ndarray
            Negative inside tissue.
        nearest : (N,) ndarray of int
            Index into :meth:`solids` of the solid with the smallest distance.
        """
        d, nearest, _ = self._evaluate(self.to_anatomy(points_ct), fascia, margin)
        return d, nearest

    def materials_of(self, nearest, fascia: bool) -> np.ndarray:
        """Materials of solid indices from :meth:`distance`."""
        table = np.array([int(o.material) for o in self.solids(fascia)], dtype=np.uint8)
        return table[nearest]

    def occupancy(self, points_ct, response, fascia: bool = True):
        """Partial-volume tissue fraction seen by a CT voxel at each point.

        Paper section 2.3. For a locally flat surface at signed distance ``d`` the
        fraction is ``F(-d)``, the voxel's edge profile (:mod:`.response`). Thin
        structures use the exact slab forms so that they fade as they would: a
        sheet of thickness ``t`` gives ``F(t/2 - s) - F(-t/2 - s)``, an air pocket
        is subtracted from its host (``F(-d_host) - F(-d_pocket)``), and narrow
        gaps between organs use the union ``1 - prod(1 - F(-d_i))``.

        Parameters
        ----------
        points_ct : (N, 3) array_like
        response : float, response object or callable
            A Gaussian sigma (mm); an object with ``fraction(x, sel)`` and
            ``reach``; or a callable that gets the union's signed distance of the
            points (N,) and returns such an object (so that the caller can set
            each point's profile from the surface normal); if it also has
            ``for_normals(normals_ct)``, membranes use their own normals.
        fascia : bool

        Returns
        -------
        occupancy : (N,) ndarray in [0, 1]
        material : (N,) ndarray of uint8
            :class:`Material` of the tissue at each point (for its HU); the
            wall's subcutaneous layer reads as FAT.
        """
        from .response import GaussianResponse

        p = self.to_anatomy(points_ct)
        solids = self.solids(fascia)
        blend = max(o.blend_mm for o in solids)
        if np.isscalar(response):
            response = GaussianResponse(float(response))
        # Culling margin: the widest profile (a bound, before the per-point one is known).
        margin = (response.reach if hasattr(response, "reach") else 6.0) + blend + 1.0
        box = (p.min(axis=0), p.max(axis=0)) if len(p) else (np.zeros(3), np.zeros(3))
        d, nearest, parts = self._evaluate(p, fascia, margin, keep=True)
        # A response that depends on the surface's direction gets it for the membranes' own normals.
        along_normals = getattr(response, "for_normals", None)
        if callable(response) and not hasattr(response, "fraction"):
            response = response(d)
        free = np.ones(len(p))
        for sel, di in parts:
            free[sel] *= 1.0 - response.fraction(-di, sel)
        occ = np.maximum(response.fraction(-d), 1.0 - free)
        for pocket in self.pockets:
            sel = self._select(p, *pocket.shape.bounds(), margin, box)
            sel = np.arange(len(p)) if sel is None else sel
            if len(sel):
                occ[sel] -= response.fraction(-pocket.shape.distance(p[sel]), sel)
        occ = np.clip(occ, 0.0, 1.0)

        material = self.materials_of(nearest, fascia)
        wall = np.flatnonzero(material == int(Material.CAVITY_WALL))
        if len(wall):
            under_top = self.wall.shape.top_distance(p[wall]) > -_FAT_LAYER_MM
            material[wall[under_top]] = int(Material.FAT)
        for membrane in self.membranes:
            sel = self._select(p, *membrane.sheet.bounds(), margin, box)
            sel = np.arange(len(p)) if sel is None else sel
            if len(sel) == 0:
                continue
            s, t, edge = membrane.sheet.mid_distance(p[sel])
            if along_normals is not None:
                radial = p[sel] - membrane.sheet.centre
                radial /= np.linalg.norm(radial, axis=1, keepdims=True)
                sheet_response = along_normals(radial @ self.ct_from_anatomy[:3, :3].T)

                def fraction(x, sheet_response=sheet_response):
                    return sheet_response.fraction(x)
            else:
                def fraction(x, sel=sel):
                    return response.fraction(x, sel)
            occ_m = (fraction(0.5 * t - s) - fraction(-0.5 * t - s)) * fraction(edge)
            more = occ_m > occ[sel]
            material[sel[more]] = int(Material.MEMBRANE)
            occ[sel] = np.maximum(occ[sel], occ_m)
        return occ, material


# -- layout ----------------------------------------------------------------------
def _rot(rotvec_deg) -> np.ndarray:
    return Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()


def _jitter(rng, value, scale):
    return np.asarray(value, dtype=np.float64) + rng.uniform(-1, 1, np.shape(value)) * np.asarray(scale)


def _resample(points, step):
    """Points along a polyline at about ``step`` mm spacing (linear)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(s[-1] / step)) + 1, 2)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, points[:, k]) for k in range(3)], axis=1)


def _bowel_loop(wall: CavityWall, x, z, radius: float, supports=()) -> np.ndarray:
    """Centre line of a bowel loop along (x(t), z(t)) resting on the cavity floor
    or on the loops in ``supports`` ((path, radius) pairs), whose ends dive into
    the floor (the bowel continues out of view)."""
    x, z = np.asarray(x, dtype=np.float64), np.asarray(z, dtype=np.float64)
    # Keep the loop over the floor, away from the steep cavity sides.
    c, r = wall.cavity.centre, wall.cavity.radii
    u, w = (x - c[0]) / r[0], (z - c[2]) / r[2]
    shrink = np.minimum(1.0, 0.85 / np.maximum(np.hypot(u, w), 1e-9))
    x, z = c[0] + u * shrink * r[0], c[2] + w * shrink * r[2]
    t = np.linspace(0.0, 1.0, len(x))
    y = wall.floor_y(x, z) - radius + 2.5
    for path, r in supports:
        reach = r + radius - 1.0
        for i in range(len(t)):
            dh = np.hypot(path[:, 0] - x[i], path[:, 2] - z[i])
            near = dh < reach
            if np.any(near):
                y[i] = min(y[i], (path[near, 1] - np.sqrt(reach**2 - dh[near] ** 2)).min())
    y = uniform_filter1d(y, 9, mode="nearest")
    # Blend the ends down to below the floor, whatever the loop rests on.
    w = np.clip(np.maximum(0.1 - t, t - 0.9) / 0.1, 0.0, 1.0) ** 1.5
    y = (1 - w) * y + w * (wall.floor_y(x, z) + 0.6 * radius)
    return _resample(np.stack([x, y, z], axis=1), 2.5)


def _membrane_between(rng, a, b, name, normal_hint=(0.0, 1.0, 0.0)) -> Membrane:
    """A gently curved sheet from point ``a`` to point ``b`` whose ends sink
    into the tissue there; it sags towards ``normal_hint`` (down)."""
    e1 = b - a
    half = 0.5 * np.linalg.norm(e1)
    e1 /= np.linalg.norm(e1)
    axis = np.asarray(normal_hint, dtype=np.float64)
    axis = axis - (axis @ e1) * e1
    axis /= np.linalg.norm(axis)
    e2 = np.cross(axis, e1)
    radius = rng.uniform(90.0, 130.0)
    mid = 0.5 * (a + b)
    sheet = Sheet(
        centre=mid - radius * axis,
        radius=radius,
        axis=axis,
        e1=e1,
        e2=e2,
        half_angles=(float(np.arctan((half + 1.0) / radius)), float(np.arctan(rng.uniform(8.0, 11.0) / radius))),
        thickness=(0.10, 0.35),
        thickness_waves=(rng.uniform(1.2, 2.0), rng.uniform(1.5, 2.5), rng.uniform(0, 2 * np.pi)),
    )
    return Membrane(name, sheet)


def _membrane_visible(distance, membrane: Membrane, column_mm: float = 45.0) -> bool:
    """Whether the middle of a membrane spans open air and is open to the camera
    above it (``distance``: the anatomy's signed distance in anatomy coordinates)."""
    sheet = membrane.sheet
    t1 = np.linspace(-0.35, 0.35, 9) * sheet.half_angles[0]
    t2 = np.linspace(-0.6, 0.6, 7) * sheet.half_angles[1]
    g1, g2 = np.meshgrid(t1, t2)
    on_sheet = sheet.point(g1.ravel(), g2.ravel())
    up = -sheet.axis
    column = sheet.point(np.zeros(1), np.zeros(1)) + np.linspace(2.0, column_mm, 20)[:, None] * up
    return bool(distance(on_sheet).min() > 1.0 and distance(column).min() > 1.0)


def _place_membrane(rng, distance, anchors, name, avoid=()) -> Membrane:
    """A peritoneal membrane across an air gap next to an organ, where nothing
    covers it from above (an adhesion across a gutter or between loops).

    ``anchors`` are (point inside an organ near its surface, outward horizontal
    direction) pairs. From each, in a seeded random order and with a few
    downward slopes, the line is marched outwards through the air gap to the
    next tissue; the sheet spans that gap with its ends sunk 2 mm into the
    tissue on both sides. The first sheet whose middle lies in open air under
    an open column wins. ``avoid`` holds membranes already placed (30 mm away).
    """
    down = np.array([0.0, 1.0, 0.0])
    steps = np.arange(0.0, 60.0, 0.5)
    order = rng.permutation(len(anchors) * 3)
    # A clear view from high above first; accept a shorter open column if none has it.
    for column_mm in (45.0, 30.0, 20.0):
        for c in order:
            start, out = anchors[c // 3]
            slope = (0.0, 0.25, 0.5)[c % 3]
            direction = out + slope * down
            direction /= np.linalg.norm(direction)
            d = distance(start + steps[:, None] * direction)
            air = np.flatnonzero(d > 0)
            if len(air) == 0:
                continue
            first_air = air[0]
            back = np.flatnonzero(d[first_air:] < 0)
            if len(back) == 0:
                continue
            gap = steps[first_air + back[0]] - steps[first_air]
            if not 10.0 <= gap <= 40.0:
                continue
            a = start + (steps[first_air] - 2.0) * direction
            b = start + (steps[first_air + back[0]] + 2.0) * direction
            centre = 0.5 * (a + b)
            if any(np.linalg.norm(centre - m.sheet.point(np.zeros(1), np.zeros(1))[0]) < 30.0 for m in avoid):
                continue
            membrane = _membrane_between(np.random.default_rng([int(c), int(column_mm)]), a, b, name)
            if _membrane_visible(distance, membrane, column_mm):
                return membrane
    raise RuntimeError(f"no visible place for {name}")  # a layout bug, not user input


def _loop_anchors(path, radius):
    """Points on the upper sides of a loop with their outward horizontal directions."""
    down = np.array([0.0, 1.0, 0.0])
    anchors = []
    n = len(path)
    for i in range(n // 6, n - n // 6, 2):
        tangent = path[min(i + 1, n - 1)] - path[max(i - 1, 0)]
        out = np.cross(tangent, down)
        if np.linalg.norm(out) < 1e-6:
            continue
        out /= np.linalg.norm(out)
        for side in (-1.0, 1.0):
            anchors.append((path[i] - down * 0.4 * radius + side * out * 0.5 * radius, side * out))
    return anchors


def _support_point(ell: Ellipsoid, u) -> np.ndarray:
    """The point of an ellipsoid's surface farthest along the unit vector ``u``."""
    rot, r = np.asarray(ell.rotation), np.asarray(ell.radii)
    w = rot.T @ np.asarray(u, dtype=np.float64)
    return ell.centre + rot @ (r * r * w / np.linalg.norm(r * w))


def _frame_with_y(n) -> np.ndarray:
    """A rotation whose second column is the unit vector ``n``."""
    n = n / np.linalg.norm(n)
    ex = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    ex /= np.linalg.norm(ex)
    return np.stack([ex, n, np.cross(ex, n)], axis=1)


def _place_pocket(union_distance, hosts, radii, roof_mm, name) -> Pocket:
    """An air pocket just under an exposed point of one of ``hosts`` (ellipsoids).

    The exposed point is the host's extreme point along a direction near
    "up" that no other solid covers (1.5 mm clear) and that the camera can see
    (an open column above it); the pocket is an ellipsoid (``radii``, at most
    0.45 of the host's) with its short axis along the surface normal there,
    ``roof_mm`` below the surface, entirely inside the host.
    """
    up = np.array([0.0, -1.0, 0.0])
    directions = [up] + [
        Rotation.from_rotvec(np.radians(tilt) * np.array([np.cos(a), 0.0, np.sin(a)])).apply(up)
        for tilt in (20.0, 40.0)
        for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ]
    golden = np.pi * (3.0 - np.sqrt(5.0))
    k = np.arange(200)
    zk = 1 - 2 * (k + 0.5) / len(k)
    sphere = np.stack([np.sqrt(1 - zk**2) * np.cos(golden * k), zk, np.sqrt(1 - zk**2) * np.sin(golden * k)], axis=1)
    # Prefer a point the endoscope can see from far away; accept a shorter clear column if none is.
    for column_mm in (60.0, 45.0, 30.0):
        for host in hosts:
            ell = host.shape
            rot, r = np.asarray(ell.rotation), np.asarray(ell.radii)
            size = np.minimum(radii, 0.45 * np.sort(r)[[2, 0, 1]])
            for u in directions:
                apex = _support_point(ell, u)
                normal = rot @ ((rot.T @ (apex - ell.centre)) / (r * r))
                normal /= np.linalg.norm(normal)
                if union_distance(apex[None], skip=host.name)[0] < 1.0:
                    continue
                column = apex + np.arange(2.0, column_mm, 0.25)[:, None] * normal  # fine: membranes are thin
                if union_distance(column).min() < 1.0:
                    continue
                pocket = Ellipsoid(apex - normal * (roof_mm + size[1]), size, _frame_with_y(normal))
                surface = pocket.centre + (sphere * size) @ pocket.rotation.T
                if ell.distance(surface).max() > -0.5 * roof_mm:
                    continue
                return Pocket(name, host.name, pocket, roof_mm)
    raise RuntimeError(f"no exposed host for {name}")  # a layout bug, not user input


def make_anatomy(experiment: int, seed: int) -> Anatomy:
    """Build the anatomy of one experiment (one animal) from a seed.

    Parameters
    ----------
    experiment : {1, 2}
        Experiment 2 is a second animal: mirrored layout and other jitter.
    seed : int
        Seed of the phantom.

    Returns
    -------
    Anatomy
        Deterministic for (experiment, seed).
    """
    rng = np.random.default_rng([int(seed), int(experiment), 101])
    mirror = 1.0 if experiment == 1 else -1.0

    cavity = Ellipsoid(
        centre=_jitter(rng, [0.0, -5.0, 0.0], [3.0, 2.0, 3.0]),
        radii=_jitter(rng, [72.0, 68.0, 60.0], [3.0, 3.0, 3.0]),
        rotation=_rot(_jitter(rng, [0.0, 0.0, 0.0], [2.0, 4.0, 2.0])),
    )
    n_bumps = 4
    directions = rng.normal(size=(n_bumps, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    wall_shape = CavityWall(
        top_y=rng.uniform(-47.0, -43.0),
        curvature=(rng.uniform(0.0020, 0.0028), rng.uniform(0.0012, 0.0018)),
        cavity=cavity,
        bump_amplitudes=rng.uniform(1.0, 1.8, n_bumps),
        bump_wavevectors=directions * (2 * np.pi / rng.uniform(55.0, 90.0, (n_bumps, 1))),
        bump_phases=rng.uniform(0, 2 * np.pi, n_bumps),
        rim_k=8.0,
    )
    wall = Organ("cavity_wall", Material.CAVITY_WALL, wall_shape)

    def on_floor(x, z, height_above, sink):
        """Centre y for a solid of half-height ``height_above`` sunk ``sink`` mm into the floor."""
        return float(wall_shape.floor_y(x, z)) - height_above + sink

    organs = []
    landmarks, normals = {}, {}

    # Kidney: retroperitoneal, half sunk into the posterior wall.
    kx, kz = mirror * rng.uniform(-44.0, -38.0), rng.uniform(-8.0, 0.0)
    k_radii = _jitter(rng, [20.0, 14.0, 33.0], [1.5, 1.0, 2.0])
    k_rot = _rot([0.0, mirror * rng.uniform(10.0, 20.0), 0.0]) @ _rot([rng.uniform(-8, 8), 0.0, 0.0])
    k_centre = np.array([kx, on_floor(kx, kz, k_radii[1], 7.0), kz])
    medial = k_rot[:, 0] * mirror  # towards the body's midline
    kidney_body = Ellipsoid(k_centre, k_radii, k_rot)
    hilum = Ellipsoid(k_centre + medial * (k_radii[0] + 5.0), np.array([9.0, 9.0, 11.0]), k_rot)
    kidney = SmoothSubtract(kidney_body, hilum, 4.0)
    organs.append(Organ("kidney", Material.KIDNEY, kidney, blend_mm=5.0))
    up = np.array([0.0, -1.0, 0.0])
    landmarks["kidney"] = _support_point(kidney_body, up)
    lateral_up = up - 0.6 * medial
    landmarks["kidney_lateral"] = _support_point(kidney_body, lateral_up / np.linalg.norm(lateral_up))
    fascia_shape = Intersect(
        Ellipsoid(k_centre, k_radii + 1.6, k_rot),
        HalfSpace(k_centre + medial * 0.35 * k_radii[0], medial),
    )
    fascia = Organ("kidney_fascia", Material.KIDNEY_FASCIA, fascia_shape, blend_mm=0.0)

    # Liver: three flat lobes at the cranial end, the upper ones overhanging.
    lobe_specs = [
        ([-12.0, 36.0], [50.0, 11.0, 30.0], [-18.0, 0.0, 4.0], 2.0),
        ([18.0, 28.0], [44.0, 10.0, 27.0], [-24.0, 6.0, -6.0], 12.0),
        ([-30.0, 30.0], [36.0, 9.0, 24.0], [-14.0, -8.0, 8.0], 16.0),
    ]
    for i, (xz, radii, rv, lift) in enumerate(lobe_specs):
        x, z = _jitter(rng, xz, [3.0, 3.0])
        x *= mirror
        radii = _jitter(rng, radii, [2.0, 1.0, 2.0])
        rot = _rot(_jitter(rng, [rv[0], mirror * rv[1], mirror * rv[2]], [3.0, 3.0, 3.0]))
        centre = np.array([x, on_floor(x, z, radii[1], 0.0) - lift, z])
        organs.append(Organ(f"liver_lobe_{i + 1}", Material.LIVER, Ellipsoid(centre, radii, rot), blend_mm=1.0))
        landmarks[f"liver_lobe_{i + 1}"] = centre
    lobe2 = organs[-2].shape
    landmarks["liver_edge"] = lobe2.centre - lobe2.rotation[:, 2] * lobe2.radii[2] * 0.8

    # Bowel: a lower S-shaped loop on the floor, a second draped across it and a
    # third along the lateral wall.
    t = np.linspace(0.0, 1.0, 400)
    r1, r2, r3 = rng.uniform(11.0, 13.0), rng.uniform(10.0, 12.0), rng.uniform(10.0, 12.0)
    x0, z0 = _jitter(rng, [16.0, -20.0], [3.0, 3.0])
    x1 = x0 + rng.uniform(24.0, 28.0) * np.sin(2 * np.pi * (1.25 * t + rng.uniform(-0.1, 0.1)))
    z1 = z0 + 64.0 * (t - 0.5)
    loop1 = _bowel_loop(wall_shape, mirror * x1, z1, r1)
    x2 = rng.uniform(14.0, 20.0) + 48.0 * (t - 0.5) + rng.uniform(5, 9) * np.sin(2 * np.pi * t)
    z2 = rng.uniform(-16.0, -10.0) + rng.uniform(14, 18) * np.cos(2 * np.pi * (0.8 * t + 0.1))
    loop2 = _bowel_loop(wall_shape, mirror * x2, z2, r2, [(loop1, r1)])
    x3 = rng.uniform(50.0, 54.0) + 5.0 * np.sin(3 * np.pi * t)
    z3 = -48.0 + 62.0 * t
    loop3 = _bowel_loop(wall_shape, mirror * x3, z3, r3, [(loop1, r1), (loop2, r2)])
    organs.append(Organ("bowel_1", Material.BOWEL, Tube(loop1, r1), blend_mm=2.0))
    organs.append(Organ("bowel_2", Material.BOWEL, Tube(loop2, r2), blend_mm=1.5))
    organs.append(Organ("bowel_3", Material.BOWEL, Tube(loop3, r3), blend_mm=1.5))
    landmarks["bowel"] = loop2[len(loop2) // 2]

    # Fat lobules: along the kidney's medial edge and between the loops.
    lobules = []
    for _ in range(5):
        z = kz + rng.uniform(-26.0, 26.0)
        x = kx + mirror * (k_radii[0] + rng.uniform(2.0, 9.0))
        radii = _jitter(rng, [8.0, 5.5, 9.0], [2.0, 1.0, 2.0])
        lobules.append((x, z, radii))
    for _ in range(3):
        x = mirror * rng.uniform(5.0, 45.0)
        z = rng.uniform(-50.0, -40.0)
        radii = _jitter(rng, [9.0, 6.0, 8.0], [2.0, 1.0, 2.0])
        lobules.append((x, z, radii))
    # The pocket's host: a big lobule beside the kidney, axis-aligned so its apex is known.
    host_x, host_z = kx + mirror * (k_radii[0] + 12.0), kz + rng.uniform(-6.0, 6.0)
    host_radii = np.array([11.0, 6.5, 12.0]) + rng.uniform(-0.5, 0.5, 3)
    for i, (x, z, radii) in enumerate(lobules):
        rot = _rot([0.0, rng.uniform(-40, 40), 0.0])
        centre = np.array([x, on_floor(x, z, radii[1], 2.0), z])
        organs.append(Organ(f"fat_{i + 1}", Material.FAT, Ellipsoid(centre, radii, rot), blend_mm=3.0))
    host_centre = np.array([host_x, on_floor(host_x, host_z, host_radii[1], 1.5), host_z])
    organs.append(Organ("fat_9", Material.FAT, Ellipsoid(host_centre, host_radii), blend_mm=3.0))
    landmarks["fat"] = host_centre

    # A peritoneal fold overhanging the bowel from the lateral wall.
    fz = rng.uniform(-30.0, -15.0)
    fy = rng.uniform(8.0, 16.0)
    across = (fy - cavity.centre[1]) / cavity.radii[1]
    wall_x = cavity.centre[0] + mirror * cavity.radii[0] * np.sqrt(max(1 - across**2, 0.1))
    fold_centre = np.array([wall_x - mirror * 14.0, fy, fz])
    fold = Ellipsoid(fold_centre, _jitter(rng, [24.0, 4.0, 26.0], [2.0, 0.5, 2.0]),
                     _rot([0.0, 0.0, mirror * rng.uniform(10.0, 20.0)]))
    organs.append(Organ("fold", Material.CAVITY_WALL, fold, blend_mm=4.0))
    landmarks["fold"] = fold_centre - np.array([mirror * 18.0, 0.0, 0.0])

    # Membranes from bowel loops across air gaps (adhesions), where nothing
    # covers them.
    def union_distance(points, skip=None):
        d = wall_shape.distance(points)
        for organ in organs:
            if organ.name != skip:
                d = smooth_min(d, organ.shape.distance(points), organ.blend_mm)
        return d

    anchors = _loop_anchors(loop1, r1) + _loop_anchors(loop2, r2) + _loop_anchors(loop3, r3)
    first = _place_membrane(rng, union_distance, anchors, "membrane_1")
    membranes = [first, _place_membrane(rng, union_distance, anchors, "membrane_2", avoid=[first])]
    for membrane in membranes:
        landmarks[membrane.name] = membrane.sheet.point(np.zeros(1), np.zeros(1))[0]
        normals[membrane.name] = -membrane.sheet.axis

    # Air pockets with 0.1 mm roofs, under an exposed point of a fat lobule and
    # of a liver lobe.
    # The fat pocket goes near the first membrane, so that one view shows both.
    fat_hosts = sorted((o for o in organs if o.material == Material.FAT),
                       key=lambda o: np.linalg.norm(o.shape.centre - landmarks["membrane_1"]))
    liver_hosts = [o for o in organs if o.material == Material.LIVER]
    def clear_distance(points, skip=None):
        """Distance to tissue including the membranes (which could hide a pocket)."""
        d = union_distance(points, skip)
        for membrane in membranes:
            s, t, edge = membrane.sheet.mid_distance(points)
            d = np.minimum(d, np.where(edge > 0, np.abs(s) - 0.5 * t, np.inf))
        return d

    pockets = [
        _place_pocket(clear_distance, fat_hosts, np.array([4.5, 2.5, 5.0]), 0.1, "pocket_fat"),
        _place_pocket(clear_distance, liver_hosts, np.array([5.0, 2.5, 4.0]), 0.1, "pocket_liver"),
    ]
    for pocket in pockets:
        landmarks[pocket.name] = pocket.shape.centre + pocket.shape.rotation[:, 1] * pocket.shape.radii[1]
        normals[pocket.name] = pocket.shape.rotation[:, 1].copy()

    landmarks["membrane_pocket"] = 0.5 * (landmarks["membrane_1"] + landmarks["pocket_fat"])
    both = normals["membrane_1"] + normals["pocket_fat"]
    normals["membrane_pocket"] = both / np.linalg.norm(both)

    # Where the animal lies in the scanner: a few degrees off the scanner axes.
    ct_from_anatomy = frames.rigid(
        _rot(_jitter(rng, [0.0, 0.0, 0.0], [3.0, 3.0, 3.0])),
        _jitter(rng, [14.0, -22.0, -236.0], [4.0, 4.0, 4.0]),
    )
    return Anatomy(ct_from_anatomy, wall, tuple(organs), fascia, tuple(pockets), tuple(membranes),
                   {k: np.asarray(v, dtype=np.float64) for k, v in landmarks.items()},
                   {k: np.asarray(v, dtype=np.float64) / np.linalg.norm(v) for k, v in normals.items()})

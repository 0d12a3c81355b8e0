"""Signed-distance primitives of the phantom's anatomy.

Every shape maps points ``(N, 3)`` (mm) to a signed distance ``(N,)``: negative
inside tissue, positive in air, close to the Euclidean distance near the
surface (gradient norm about 1 there), which is what the CT model needs to turn
a distance into a partial-volume occupancy (:mod:`servct_reg.phantom.ct`).

Shapes also report an axis-aligned box that contains the solid, so that a scene
can skip them far away.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Far-field value for shapes skipped by their bounding box: anything beyond it is
# "well outside" for every consumer (CT occupancy, mesh extraction).
FAR = 1.0e3


def smooth_min(a, b, k: float):
    """Polynomial smooth minimum (union) with blend radius ``k`` mm (k = 0: min)."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k * 0.25


def smooth_max(a, b, k: float):
    """Polynomial smooth maximum (intersection / subtraction) with blend radius ``k``."""
    return -smooth_min(-np.asarray(a), -np.asarray(b), k)


def _as_points(points) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    return points.reshape(-1, 3)


@dataclass(frozen=True, eq=False)
class Ellipsoid:
    """An ellipsoid with semi-axes ``radii`` along the columns of ``rotation``.

    Distance: Quilez's bound ``k0 (k0 - 1) / k1`` (k0 = |q / r|, k1 = |q / r^2|),
    exact on the surface with a unit gradient there.
    """

    centre: np.ndarray
    radii: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def distance(self, points) -> np.ndarray:
        p = _as_points(points)
        rot = np.asarray(self.rotation, dtype=np.float64)
        r = np.asarray(self.radii, dtype=np.float64)
        dx, dy, dz = (p[:, k] - self.centre[k] for k in range(3))
        k0 = np.zeros(len(p))
        k1 = np.zeros(len(p))
        for k in range(3):
            qk = dx * rot[0, k] + dy * rot[1, k] + dz * rot[2, k]
            qk /= r[k]
            k0 += qk * qk
            qk /= r[k]
            k1 += qk * qk
        k0 = np.sqrt(k0)
        k1 = np.sqrt(k1)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = k0 * (k0 - 1.0) / k1
        return np.where(k1 > 0, d, -np.min(r))

    def bounds(self):
        half = np.abs(np.asarray(self.rotation)) @ np.asarray(self.radii, dtype=np.float64)
        return self.centre - half, self.centre + half


@dataclass(frozen=True, eq=False)
class Tube:
    """A tube (bowel loop) of radius ``radius`` around a polyline ``path`` (M, 3).

    Exact distance to the polyline minus the radius, clamped at ``reach`` mm
    (farther points read ``reach``: a clamped distance is still 1-Lipschitz and
    exact wherever a consumer needs it). The ends are round caps.
    """

    path: np.ndarray
    radius: float
    reach: float = 8.0

    def __post_init__(self):
        path = np.array(self.path, dtype=np.float64)
        path.setflags(write=False)
        object.__setattr__(self, "path", path)
        # Chunks of segments with their own boxes, so each point meets few segments;
        # groups of chunks with the union of their boxes, so a point tests few chunk boxes.
        chunks = []
        pad = self.radius + self.reach
        for s in range(0, len(path) - 1, 4):
            seg = path[s : min(s + 5, len(path))]
            ab = seg[1:] - seg[:-1]
            chunks.append((seg[:-1], ab, np.einsum("mk,mk->m", ab, ab), seg.min(axis=0) - pad, seg.max(axis=0) + pad))
        groups = []
        for g in range(0, len(chunks), 8):
            members = chunks[g : g + 8]
            groups.append((np.min([c[3] for c in members], axis=0), np.max([c[4] for c in members], axis=0), members))
        object.__setattr__(self, "_groups", tuple(groups))

    @staticmethod
    def _inside(p, lo, hi) -> np.ndarray:
        inside = (p[:, 0] >= lo[0]) & (p[:, 0] <= hi[0])
        for k in (1, 2):
            inside &= (p[:, k] >= lo[k]) & (p[:, k] <= hi[k])
        return np.flatnonzero(inside)

    def distance(self, points) -> np.ndarray:
        p = _as_points(points)
        best = np.full(len(p), (self.radius + self.reach) ** 2)
        # A point meets exactly the chunks whose box holds it, whatever the grouping;
        # chunks beyond the box could not lower ``best`` (their distance exceeds its start).
        for g_lo, g_hi, members in self._groups:
            in_group = self._inside(p, g_lo, g_hi)
            if len(in_group) == 0:
                continue
            pg = p[in_group]
            for a, ab, ab2, lo, hi in members:
                sub = self._inside(pg, lo, hi)
                if len(sub) == 0:
                    continue
                sel = in_group[sub]
                q = pg[sub]
                ax, ay, az = (q[:, k, None] - a[None, :, k] for k in range(3))
                t = (ax * ab[:, 0] + ay * ab[:, 1] + az * ab[:, 2]) / ab2
                np.clip(t, 0.0, 1.0, out=t)
                ax -= t * ab[:, 0]
                ay -= t * ab[:, 1]
                az -= t * ab[:, 2]
                d2 = ax * ax + ay * ay + az * az
                nearest = d2[:, 0].copy()
                for j in range(1, d2.shape[1]):  # column by column: faster than min over a short axis, same values
                    np.minimum(nearest, d2[:, j], out=nearest)
                best[sel] = np.minimum(best[sel], nearest)
        return np.sqrt(best) - self.radius

    def bounds(self):
        return self.path.min(axis=0) - self.radius, self.path.max(axis=0) + self.radius


@dataclass(frozen=True, eq=False)
class SmoothSubtract:
    """``base`` with ``cut`` removed, blended over ``k`` mm."""

    base: object
    cut: object
    k: float = 0.0

    def distance(self, points) -> np.ndarray:
        return smooth_max(self.base.distance(points), -self.cut.distance(points), self.k)

    def bounds(self):
        return self.base.bounds()


@dataclass(frozen=True, eq=False)
class Intersect:
    """The part of ``a`` inside ``b``, blended over ``k`` mm."""

    a: object
    b: object
    k: float = 0.0

    def distance(self, points) -> np.ndarray:
        return smooth_max(self.a.distance(points), self.b.distance(points), self.k)

    def bounds(self):
        return self.a.bounds()


@dataclass(frozen=True, eq=False)
class HalfSpace:
    """Points with ``(p - point) . normal <= 0`` (unit ``normal`` points outside)."""

    point: np.ndarray
    normal: np.ndarray

    def distance(self, points) -> np.ndarray:
        return (_as_points(points) - self.point) @ self.normal

    def bounds(self):
        return np.full(3, -np.inf), np.full(3, np.inf)


@dataclass(frozen=True, eq=False)
class CavityWall:
    """The opened abdomen: body tissue below an anterior surface, minus the cavity.

    In anatomy coordinates (x left, y posterior = down into the body, z cranial)
    the anterior body surface is the height field
    ``y = top_y + curvature[0] x^2 + curvature[1] z^2``; tissue lies below it
    (larger y). The peritoneal cavity is an ellipsoid with gentle bumps (sums of
    low-frequency sinusoids) removed from the body; the rim is rounded over
    ``rim_k`` mm. The body fills the scanner's field of view (it is truncated by
    it, as a torso is by an O-arm).
    """

    top_y: float
    curvature: tuple
    cavity: Ellipsoid
    bump_amplitudes: np.ndarray  # (B,)
    bump_wavevectors: np.ndarray  # (B, 3), rad/mm
    bump_phases: np.ndarray  # (B,)
    rim_k: float = 8.0

    def top_distance(self, points) -> np.ndarray:
        p = _as_points(points)
        cx, cz = self.curvature
        h = self.top_y + cx * p[:, 0] ** 2 + cz * p[:, 2] ** 2
        grad = np.sqrt(1.0 + (2 * cx * p[:, 0]) ** 2 + (2 * cz * p[:, 2]) ** 2)
        return (h - p[:, 1]) / grad

    def cavity_distance(self, points) -> np.ndarray:
        p = _as_points(points)
        bumps = np.sin(np.einsum("nk,bk->nb", p, self.bump_wavevectors) + self.bump_phases) @ self.bump_amplitudes
        return self.cavity.distance(p) + bumps

    def distance(self, points) -> np.ndarray:
        return smooth_max(self.top_distance(points), -self.cavity_distance(points), self.rim_k)

    def floor_y(self, x, z) -> np.ndarray:
        """y of the (unbumped) cavity floor below (x, z), the posterior wall."""
        c, r = self.cavity.centre, self.cavity.radii
        s = 1.0 - ((np.asarray(x) - c[0]) / r[0]) ** 2 - ((np.asarray(z) - c[2]) / r[2]) ** 2
        return c[1] + r[1] * np.sqrt(np.clip(s, 0.0, None))

    def bounds(self):
        return np.full(3, -np.inf), np.full(3, np.inf)


@dataclass(frozen=True, eq=False)
class Sheet:
    """A thin membrane: part of a sphere of radius ``radius`` about ``centre``.

    The patch covers the directions ``d`` from the centre with angles
    ``theta1 = atan2(d.e1, d.axis)``, ``theta2 = atan2(d.e2, d.axis)`` inside the
    ellipse ``(theta1/half_angles[0])^2 + (theta2/half_angles[1])^2 <= 1``.
    Its thickness varies smoothly between ``thickness[0]`` and ``thickness[1]``
    mm across the patch, so a CT threshold loses it in places.
    """

    centre: np.ndarray
    radius: float
    axis: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    half_angles: tuple
    thickness: tuple
    thickness_waves: tuple = (1.7, 2.3, 0.4)  # cycles along theta1, theta2; phase

    def angles(self, points):
        q = _as_points(points) - self.centre
        a0, a1, a2 = q @ self.axis, q @ self.e1, q @ self.e2
        return np.linalg.norm(q, axis=1), np.arctan2(a1, a0), np.arctan2(a2, a0), a0

    def thickness_at(self, theta1, theta2) -> np.ndarray:
        f1, f2, phase = self.thickness_waves
        w = 0.5 + 0.5 * np.sin(np.pi * (f1 * theta1 / self.half_angles[0] + f2 * theta2 / self.half_angles[1]) + phase)
        return self.thickness[0] + (self.thickness[1] - self.thickness[0]) * w

    def ellipse_radius(self, theta1, theta2) -> np.ndarray:
        return np.hypot(theta1 / self.half_angles[0], theta2 / self.half_angles[1])

    def mid_distance(self, points):
        """(signed distance to the mid-surface, thickness, distance inside the
        patch edge in mm (negative beyond it)) of each point."""
        rho, t1, t2, a0 = self.angles(points)
        edge = (1.0 - self.ellipse_radius(t1, t2)) * self.radius * min(self.half_angles)
        edge = np.where(a0 > 0, edge, -FAR)
        return rho - self.radius, self.thickness_at(t1, t2), edge

    def point(self, theta1, theta2, offset=0.0) -> np.ndarray:
        """Points of the patch at angles (theta1, theta2), ``offset`` mm off the mid-surface."""
        d = (self.axis[None] + np.tan(theta1)[:, None] * self.e1 + np.tan(theta2)[:, None] * self.e2)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return self.centre + (self.radius + np.asarray(offset, dtype=np.float64).reshape(-1, 1)) * d

    def bounds(self):
        phi = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        ring = np.linspace(0.0, 1.0, 9)[:, None]
        t1 = (ring * self.half_angles[0] * np.cos(phi)).ravel()
        t2 = (ring * self.half_angles[1] * np.sin(phi)).ravel()
        pts = self.point(t1, t2)
        pad = max(self.thickness) + 1.0
        return pts.min(axis=0) - pad, pts.max(axis=0) + pad

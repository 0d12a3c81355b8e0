"""Procedural appearance of the phantom's tissues: a solid (3D) texture.

The ex vivo porcine scenes of the paper (sections 2.1 and 3, Fig. 2) show red
muscle of the opened cavity, dark lobulated liver, smooth specular kidney with
or without its paler fascia, pink bowel with vessels and yellow-white fat. The
colour here is a function of the 3D CT point only (no texture coordinates), so
both eyes, and any later textured surface scan, see the same colour at the same
surface point, which is what stereo matching and texture-based alignment rely on.

Patterns are sums of band-limited lattice noise (value noise and Perlin
gradient noise, vectorised in numpy) at several scales, each field with its own
random rotation and offset from the seed. Vessels are the thin zero sets of
band-passed gradient noise (ridges of ``1 - |n|``), kept only where a coarser
noise field allows, which gives dark curvilinear, branching segments.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError
from .materials import Material


def _linear(srgb) -> np.ndarray:
    """8-bit display colour to linear reflectance (gamma 2.2)."""
    return (np.asarray(srgb, dtype=np.float32) / 255.0) ** 2.2


# Specular strength and Blinn-Phong exponent of the wet surface film. Water on
# tissue reflects a few per cent, concentrated in a narrow lobe: small,
# saturated highlights where the surface faces the light. The kidney capsule
# is the smoothest and wettest (tight, bright highlights); muscle the least.
_SPECULAR = {
    Material.CAVITY_WALL: (0.01, 150.0),
    Material.LIVER: (0.04, 200.0),
    Material.KIDNEY: (0.07, 450.0),
    Material.KIDNEY_FASCIA: (0.04, 200.0),
    Material.BOWEL: (0.05, 250.0),
    Material.FAT: (0.04, 150.0),
    Material.MEMBRANE: (0.05, 250.0),
}


# -- lattice noise ---------------------------------------------------------------
_GRADIENTS = np.array(
    [[1, 1, 0], [-1, 1, 0], [1, -1, 0], [-1, -1, 0], [1, 0, 1], [-1, 0, 1], [1, 0, -1], [-1, 0, -1],
     [0, 1, 1], [0, -1, 1], [0, 1, -1], [0, -1, -1], [1, 1, 0], [-1, 1, 0], [0, -1, 1], [0, -1, -1]],
    dtype=np.float32,
)


class _Lattice:
    """Hash tables of one seed: a doubled permutation and, through it, the
    lattice values and gradient components of every hash (one gather each)."""

    def __init__(self, seed: int):
        rng = np.random.default_rng([int(seed), 0x7E27])
        perm = rng.permutation(256).astype(np.intp)
        self.perm = np.concatenate([perm, perm])
        self.values = rng.uniform(-1, 1, 512).astype(np.float32)[self.perm]
        self.gradients = _GRADIENTS[self.perm & 15].T.copy()  # (3, 512)
        self.seed = int(seed)
        self._frames = {}

    def frame(self, field: int):
        """A fixed random rotation and offset per field id (decorrelates fields)."""
        if field not in self._frames:
            rng = np.random.default_rng([self.seed, 0x7E27, int(field)])
            rot = Rotation.random(random_state=rng).as_matrix()
            self._frames[field] = (rot, rng.uniform(0, 256, 3))
        return self._frames[field]

    def corners(self, p):
        """Lattice hashes of the 8 cell corners, cell fractions and quintic fades."""
        fl = np.floor(p)
        f = p - fl
        i = fl.astype(np.intp)
        i &= 255
        fade = f * f * f * (f * (f * 6 - 15) + 10)
        perm = self.perm
        x, y, z = i[:, 0], i[:, 1], i[:, 2]
        a = perm[x] + y
        b = perm[x + 1] + y
        aa, ab, ba, bb = perm[a] + z, perm[a + 1] + z, perm[b] + z, perm[b + 1] + z
        # corner order: (dx, dy, dz) = 000, 100, 010, 110, 001, 101, 011, 111
        hashes = (aa, ba, ab, bb, aa + 1, ba + 1, ab + 1, bb + 1)
        return hashes, f, fade


def _trilinear(c, fade):
    """Blend 8 corner arrays (modified in place) with fade weights."""
    u, v, w = fade[:, 0], fade[:, 1], fade[:, 2]
    c0, c1, c2, c3, c4, c5, c6, c7 = c
    c0 += u * (c1 - c0)
    c2 += u * (c3 - c2)
    c4 += u * (c5 - c4)
    c6 += u * (c7 - c6)
    c0 += v * (c2 - c0)
    c4 += v * (c6 - c4)
    c0 += w * (c4 - c0)
    return c0


def value_noise(lattice: _Lattice, p) -> np.ndarray:
    """Smooth value noise in [-1, 1] at lattice coordinates p (N, 3)."""
    hashes, _, fade = lattice.corners(p)
    return _trilinear([lattice.values[h] for h in hashes], fade)


def gradient_noise(lattice: _Lattice, p) -> np.ndarray:
    """Perlin gradient noise (about [-1, 1], zero on the lattice) at p (N, 3)."""
    hashes, f, fade = lattice.corners(p)
    gx, gy, gz = lattice.gradients
    x, y, z = f[:, 0], f[:, 1], f[:, 2]
    x1, y1, z1 = x - 1, y - 1, z - 1
    offsets = ((x, y, z), (x1, y, z), (x, y1, z), (x1, y1, z), (x, y, z1), (x1, y, z1), (x, y1, z1), (x1, y1, z1))
    c = [gx[h] * dx + gy[h] * dy + gz[h] * dz for h, (dx, dy, dz) in zip(hashes, offsets)]
    return _trilinear(c, fade)


def _rotated(lattice, points, field, stretch=None):
    """Points in a field's own rotated frame (float32, mm)."""
    rot, _ = lattice.frame(field)
    if stretch is not None:
        rot = rot * np.asarray(stretch, dtype=np.float64)[:, None]
    return np.einsum("nj,kj->nk", points, rot.astype(np.float32))  # einsum: no BLAS threads


def _coords(lattice, points, field, freq, stretch=None):
    return _rotated(lattice, points, field, stretch) * np.float32(freq) + lattice.frame(field)[1].astype(np.float32)


def fbm(lattice, points, field, freq, octaves=1, kind="value", stretch=None, gain=0.5) -> np.ndarray:
    """Fractal sum of noise octaves, scaled to about unit standard deviation.

    Octaves share the field's rotation and differ in frequency (x2) and offset.
    """
    noise = value_noise if kind == "value" else gradient_noise
    unit = 0.39 if kind == "value" else 0.27  # std of one octave
    q = _rotated(lattice, points, field, stretch)
    offsets = np.random.default_rng([lattice.seed, 0xFB, int(field)]).uniform(0, 256, (octaves, 3)).astype(np.float32)
    total = np.zeros(len(points), dtype=np.float32)
    amp, norm = 1.0, 0.0
    for k in range(octaves):
        total += amp * noise(lattice, q * np.float32(freq * 2.0**k) + offsets[k])
        norm += amp * amp
        amp *= gain
    return total / np.float32(unit * np.sqrt(norm))


def vessels(lattice, points, field, freq, width_mm, coverage=0.5) -> np.ndarray:
    """Vessel strength in [0, 1]: thin ridges of band-passed gradient noise.

    The zero set of noise of frequency ``freq`` (1/mm) forms a curvilinear
    network; ``1 - |n| / w`` keeps a band about ``width_mm`` wide around it,
    and a coarser field keeps about ``coverage`` of it, so the network breaks
    into branching segments.
    """
    n = gradient_noise(lattice, _coords(lattice, points, field, freq))
    # |grad n| of Perlin noise is about 2.5 per lattice unit.
    half = 0.5 * width_mm * freq * 2.5
    ridge = np.clip(1.0 - np.abs(n) / half, 0.0, 1.0)
    mask = value_noise(lattice, _coords(lattice, points, field + 1, freq * 0.35))
    keep = np.clip((mask - (0.5 - coverage) * 0.8) / 0.25 + 0.5, 0.0, 1.0)
    return ridge * ridge * keep


def _mix(base, other, t):
    t = t[:, None]
    return base * (1 - t) + other * t


# -- tissues ------------------------------------------------------------------------
def _cavity_wall(lat, p):
    base = np.broadcast_to(_linear((150, 48, 42)), (len(p), 3)).copy()
    low = fbm(lat, p, 10, 0.06, 2)
    # Muscle fibres: noise stretched along one direction.
    fibres = fbm(lat, p, 11, 0.9, 1, stretch=(0.12, 1.0, 1.0))
    base *= (1 + 0.15 * low[:, None] * np.array([1.0, 1.2, 1.2], np.float32)) * (1 + 0.07 * fibres[:, None])
    base = _mix(base, _linear((170, 80, 70)), np.clip(0.25 * fbm(lat, p, 12, 0.2, 1) - 0.2, 0, 0.25))
    base = _mix(base, _linear((95, 14, 24)), 0.7 * vessels(lat, p, 13, 0.06, 0.6, 0.6))
    base = _mix(base, _linear((115, 22, 30)), 0.5 * vessels(lat, p, 15, 0.22, 0.18, 0.5))
    return base


def _liver(lat, p):
    low = fbm(lat, p, 20, 0.05, 2)
    # Lobules about 1-1.5 mm across: cells bounded by ridges of gradient noise.
    lob = gradient_noise(lat, _coords(lat, p, 21, 0.7))
    cell = np.clip(np.abs(lob) / 0.3, 0, 1)
    base = _mix(np.broadcast_to(_linear((114, 44, 37)), (len(p), 3)), _linear((96, 34, 30)), cell)
    base = base * (1 + 0.15 * low[:, None])
    base = _mix(base, _linear((70, 18, 20)), 0.5 * vessels(lat, p, 23, 0.1, 0.3, 0.35))
    return base


def _kidney(lat, p):
    # Smooth and specular, so its geometry gives the alignment no hold, but its capsule
    # shows faint mottling and fine vessels: what the scan's texture can grip (paper 2.6).
    low = fbm(lat, p, 30, 0.04, 2)
    mottle = fbm(lat, p, 31, 0.3, 2)
    base = np.broadcast_to(_linear((128, 48, 46)), (len(p), 3)) * (1 + 0.04 * low[:, None] + 0.07 * mottle[:, None])
    return _mix(base, _linear((92, 22, 30)), 0.5 * vessels(lat, p, 33, 0.1, 0.45, 0.5))


def _fascia(lat, p):
    low = fbm(lat, p, 40, 0.06, 1)
    streak = fbm(lat, p, 41, 0.6, 1, stretch=(0.2, 1.0, 1.0))
    base = np.broadcast_to(_linear((176, 112, 102)), (len(p), 3)) * (1 + 0.06 * low[:, None] + 0.05 * streak[:, None])
    fat = np.clip(0.6 * fbm(lat, p, 42, 0.15, 1) - 0.4, 0, 0.6)
    base = _mix(base, _linear((215, 185, 140)), fat)
    return _mix(base, _linear((120, 35, 35)), 0.5 * vessels(lat, p, 43, 0.12, 0.2, 0.35))


def _bowel(lat, p):
    low = fbm(lat, p, 50, 0.08, 2)
    base = np.broadcast_to(_linear((205, 112, 102)), (len(p), 3)) * (1 + 0.1 * low[:, None])
    base = _mix(base, _linear((110, 18, 30)), 0.8 * vessels(lat, p, 51, 0.08, 0.45, 0.7))
    base = _mix(base, _linear((140, 40, 45)), 0.6 * vessels(lat, p, 53, 0.3, 0.15, 0.6))
    return base


def _fat(lat, p):
    low = fbm(lat, p, 60, 0.07, 1)
    lob = gradient_noise(lat, _coords(lat, p, 61, 0.55))
    septa = np.clip(1.0 - np.abs(lob) / 0.08, 0, 1)
    base = np.broadcast_to(_linear((236, 206, 162)), (len(p), 3)) * (1 + 0.06 * low[:, None])
    base = _mix(base, _linear((205, 150, 120)), 0.6 * septa)
    return _mix(base, _linear((150, 45, 40)), 0.7 * vessels(lat, p, 63, 0.1, 0.25, 0.45))


def _membrane(lat, p):
    low = fbm(lat, p, 70, 0.1, 1)
    base = np.broadcast_to(_linear((205, 168, 158)), (len(p), 3)) * (1 + 0.05 * low[:, None])
    return _mix(base, _linear((160, 60, 60)), 0.5 * vessels(lat, p, 71, 0.15, 0.15, 0.4))


_TISSUES = {
    Material.CAVITY_WALL: _cavity_wall,
    Material.LIVER: _liver,
    Material.KIDNEY: _kidney,
    Material.KIDNEY_FASCIA: _fascia,
    Material.BOWEL: _bowel,
    Material.FAT: _fat,
    Material.MEMBRANE: _membrane,
}


def _materials(materials, n=None) -> np.ndarray:
    materials = np.asarray(materials)
    if materials.ndim != 1 or (n is not None and len(materials) != n):
        raise InputError("materials", f"must be one material per point, got shape {materials.shape}")
    if materials.size and not np.isin(materials, [int(m) for m in Material]).all():
        bad = materials[~np.isin(materials, [int(m) for m in Material])][0]
        raise InputError("materials", f"unknown material {bad!r}")
    return materials.astype(np.int64)


def surface_albedo(points_ct, materials, seed: int) -> np.ndarray:
    """Diffuse colour of tissue surface points (paper sections 2.1, 3).

    Parameters
    ----------
    points_ct : (N, 3) array_like
        Surface points in CT millimetres.
    materials : (N,) array_like of int
        :class:`~servct_reg.phantom.materials.Material` of each point.
    seed : int
        Texture seed; the same seed gives the same colours bit for bit.

    Returns
    -------
    (N, 3) ndarray of float32
        Linear RGB reflectance in [0, 1].
    """
    points = np.asarray(points_ct)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError("points", f"must be (N, 3), got shape {points.shape}")
    materials = _materials(materials, len(points))
    if not np.all(np.isfinite(points)):
        raise InputError("points", "non-finite surface point")
    # float32 keeps lattice coordinates exact to ~1e-4 of a cell for CT
    # coordinates of hundreds of mm, and halves the memory traffic.
    points = points.astype(np.float32)
    lattice = _Lattice(seed)
    out = np.zeros((len(points), 3), dtype=np.float32)
    for material, tissue in _TISSUES.items():
        sel = np.flatnonzero(materials == int(material))
        if sel.size:
            out[sel] = tissue(lattice, points[sel])
    return np.clip(out, 0.0, 1.0)


# Amplitude of the micro-relief of each surface (tangential tilt of the normal).
_RELIEF = {
    Material.CAVITY_WALL: 0.04,
    Material.LIVER: 0.03,
    Material.KIDNEY: 0.012,
    Material.KIDNEY_FASCIA: 0.03,
    Material.BOWEL: 0.025,
    Material.FAT: 0.04,
    Material.MEMBRANE: 0.02,
}


def surface_relief(points_ct, materials, seed: int, freq: float = 1.0) -> np.ndarray:
    """Small normal perturbations of the tissue surface (micro-relief).

    A smooth random vector field of the 3D point (features about 1/``freq`` mm),
    scaled per material: it breaks specular highlights into the irregular
    shapes wet tissue shows and adds faint shading texture, the same for both
    eyes at the same point.

    Returns
    -------
    (N, 3) ndarray of float32
        Add its component tangential to the normal, then renormalise.
    """
    points = np.asarray(points_ct, dtype=np.float32)
    materials = _materials(materials, len(points))
    lattice = _Lattice(seed)
    table = np.zeros(max(int(m) for m in Material) + 1, dtype=np.float32)
    for material, amp in _RELIEF.items():
        table[int(material)] = amp
    amp = table[materials]
    return np.stack([fbm(lattice, points, 90 + k, freq, 1) for k in range(3)], axis=1) * amp[:, None]


def material_boundary_jitter(points_ct, seed: int) -> np.ndarray:
    """A smooth solid noise (about [-1, 1], features ~1.5 mm) that wiggles the
    boundaries between materials so they do not follow the mesh's triangles."""
    points = np.asarray(points_ct, dtype=np.float32).reshape(-1, 3)
    return np.clip(0.5 * fbm(_Lattice(seed), points, 80, 0.6, 2), -1.0, 1.0)


def surface_specularity(materials):
    """Specular strength and Blinn-Phong shininess of each point's material.

    Parameters
    ----------
    materials : (N,) array_like of int

    Returns
    -------
    strength, shininess : (N,) ndarrays of float32
    """
    materials = _materials(materials)
    table = np.zeros((max(int(m) for m in Material) + 1, 2), dtype=np.float32)
    for material, values in _SPECULAR.items():
        table[int(material)] = values
    return table[materials, 0], table[materials, 1]

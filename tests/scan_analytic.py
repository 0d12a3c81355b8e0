"""An analytic scan-registration scene (ground truth in closed form).

The "CT surface" is a closed, bumpy ellipsoid meshed on a latitude-longitude grid
(poles on the x axis, away from the scanned cap); the "scan" samples the same
analytic function more densely, only over its top (+z) cap, with holes, a loose
fragment and normal noise, and is expressed in its own frame, a known rigid
transform away.
"""

from __future__ import annotations

import numpy as np

from servct_reg import frames
from servct_reg.scan.mesh import ScanMesh

AXES = np.array([60.0, 45.0, 30.0])
# Gaussian bumps on the unit sphere of directions: (centre direction, amplitude mm, width rad)
_BUMPS = [((0.3, 0.2, 0.93), 6.0, 0.25), ((-0.4, 0.3, 0.87), -4.0, 0.2), ((0.1, -0.5, 0.86), 5.0, 0.15),
          ((-0.2, -0.2, 0.96), 3.0, 0.12), ((0.6, -0.1, 0.79), -3.0, 0.3), ((-0.6, -0.4, 0.69), 4.0, 0.2)]


def _directions(theta, phi):
    """Unit directions, poles on x: theta from +x, phi around x."""
    return np.stack([np.cos(theta), np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi)], -1)


def surface(theta, phi, bumps=True):
    d = _directions(theta, phi)
    r = 1.0 / np.sqrt(np.sum((d / AXES) ** 2, axis=-1))
    if bumps:
        for c, a, w in _BUMPS:
            c = np.asarray(c) / np.linalg.norm(c)
            ang = np.arccos(np.clip(d @ c, -1, 1))
            r = r + a * np.exp(-0.5 * (ang / w) ** 2)
    return d * r[..., None]


def _grid_triangles(nt, nphi):
    """Triangles of an (nt, nphi) grid, wrapping in phi (outward for theta from +x)."""
    i, j = np.meshgrid(np.arange(nt - 1), np.arange(nphi), indexing="ij")
    a = i * nphi + j
    b = i * nphi + (j + 1) % nphi
    c = (i + 1) * nphi + j
    d = (i + 1) * nphi + (j + 1) % nphi
    return np.concatenate([np.stack([a.ravel(), b.ravel(), c.ravel()], 1),
                           np.stack([b.ravel(), d.ravel(), c.ravel()], 1)])


def ct_surface(nt=120, nphi=240, bumps=True):
    """The closed CT surface: a lat-long mesh with pole caps (about 2 nt nphi triangles)."""
    theta = np.linspace(0, np.pi, nt + 2)[1:-1]
    phi = np.linspace(0, 2 * np.pi, nphi, endpoint=False)
    T, P = np.meshgrid(theta, phi, indexing="ij")
    v = surface(T, P, bumps).reshape(-1, 3)
    f = _grid_triangles(nt, nphi)
    poles = np.array([surface(np.array(0.0), np.array(0.0), bumps), surface(np.array(np.pi), np.array(0.0), bumps)])
    n0, n1 = len(v), len(v) + 1
    j = np.arange(nphi)
    cap0 = np.stack([np.full(nphi, n0), (j + 1) % nphi, j], 1)
    last = (nt - 1) * nphi
    cap1 = np.stack([np.full(nphi, n1), last + j, last + (j + 1) % nphi], 1)
    v = np.concatenate([v, poles])
    f = np.concatenate([f, cap0, cap1])
    _orient_outward(v, f)
    return v, f


def _orient_outward(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    if np.sum(np.einsum("ij,ij->i", n, v[f].mean(1))) < 0:
        f[:, [1, 2]] = f[:, [2, 1]]


def random_transform(rng, max_deg=45.0, max_mm=50.0):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(0, max_deg))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    r = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    t = rng.normal(size=3)
    t *= rng.uniform(0, max_mm) / np.linalg.norm(t)
    return frames.rigid(r, t)


def scan_of(nt=500, nphi=1000, noise_mm=0.05, seed=0, scan_from_ct=None, bumps=True, cap_z=0.45, holes=True,
            fragment=True):
    """A partial, noisy, textured-by-vertex-colour scan of the top cap, in its own frame.

    Returns
    -------
    scan : ScanMesh
        Vertex-coloured scan in the scanner frame.
    ct_from_scan : (4, 4) ndarray
        The truth.
    truth_ct : (N, 3) ndarray
        The noise-free positions of the scan's vertices in CT mm.
    """
    rng = np.random.default_rng(seed)
    theta = np.linspace(0, np.pi, nt + 2)[1:-1]
    phi = np.linspace(0, 2 * np.pi, nphi, endpoint=False)
    T, P = np.meshgrid(theta, phi, indexing="ij")
    d = _directions(T, P).reshape(-1, 3)
    keep = d[:, 2] > cap_z
    if holes:  # a crevice hole and a specular spot
        for c, rad in (((0.2, -0.3, 0.93), 0.08), ((-0.35, 0.1, 0.93), 0.05)):
            c = np.asarray(c) / np.linalg.norm(c)
            keep &= np.arccos(np.clip(d @ c, -1, 1)) > rad
    pts = surface(T, P, bumps).reshape(-1, 3)
    f = _grid_triangles(nt, nphi)
    f = f[np.all(keep[f], axis=1)]
    used = np.unique(f)
    remap = -np.ones(len(pts), np.int64)
    remap[used] = np.arange(len(used))
    v_true = pts[used]
    f = remap[f]
    if fragment:  # a loose fragment 15 mm above the surface (a strand, a glove tip)
        centre = v_true[np.argmax(v_true[:, 2])] + np.array([5.0, 5.0, 15.0])
        g = np.stack(np.meshgrid(np.linspace(-3, 3, 30), np.linspace(-3, 3, 30), indexing="ij"), -1).reshape(-1, 2)
        fv = centre + np.c_[g, np.zeros(len(g))]
        ff = _grid_triangles(30, 30)
        ff = ff[np.all(ff < len(fv), 1) & (ff.max(1) - ff.min(1) < 40)]
        f = np.concatenate([f, ff + len(v_true)])
        v_true = np.concatenate([v_true, fv])
    f[:, [1, 2]] = f[:, [2, 1]]  # facing out, towards the scanner, as a scanner writes its mesh
    normals = v_true / np.linalg.norm(v_true, axis=1, keepdims=True)
    v_noisy = v_true + rng.normal(scale=noise_mm, size=(len(v_true), 1)) * normals
    if scan_from_ct is None:
        scan_from_ct = random_transform(rng)
    colours = (np.clip(0.5 + 0.5 * np.sin(v_true / 7.0), 0, 1) * 255).astype(np.uint8)
    scan = ScanMesh(frames.apply(scan_from_ct, v_noisy), f, vertex_colors=colours, source="analytic-scan")
    return scan, frames.invert(scan_from_ct), v_true


def pose_error(estimate, truth, points_scan):
    """(rotation deg, translation mm at the scan's centroid, RMS mm over points) of ct_from_scan."""
    from servct_reg.scan.register import rotation_angle_deg

    a = frames.apply(estimate, points_scan)
    b = frames.apply(truth, points_scan)
    c = points_scan.mean(0, keepdims=True)
    shift = float(np.linalg.norm(frames.apply(estimate, c) - frames.apply(truth, c)))
    return rotation_angle_deg(estimate, truth), shift, float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))

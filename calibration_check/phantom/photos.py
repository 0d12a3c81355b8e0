"""Phone-like photographs of the calibration object on a textured table (paper 2.5).

The paper photographed the object with an iPhone from many viewpoints for Meshroom;
here a pinhole phone camera (no lens distortion, one focal length for all photos)
circles the object at 35-75 degrees above the table, and every photo varies a
little in exposure, focus and hand shake. Each pixel is the mean of 2 x 2 exact
rays (:mod:`.raycast`) through the pixel; OpenCV's pixel convention: integer
``(u, v)`` is a pixel's centre, so a board point ``X`` images at
``K @ cam_from_board @ X``. The table carries a multi-scale, low-saturation
texture: SIFT finds thousands of features on it, and no bead colour is on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import functools

import cv2
import numpy as np
import scipy.fft
from scipy.ndimage import gaussian_filter

from servct_reg import frames
from servct_reg.errors import InputError

from ..object import CalibrationObject
from .layout import Solid, solid
from .raycast import MISS, PRINT, TABLE, bounds, cast, materials, print_albedo, shadowed

TEXTURE_MM_PER_PX = 0.25
TEXTURE_PX = 2048  # 512 mm of table, repeated beyond
_LIGHT = np.array([0.35, -0.45, -0.82])  # towards the room light (board frame: -z is up)
_AMBIENT, _DIFFUSE = 0.35, 0.75


@dataclass(frozen=True)
class PhotoShot:
    """One planned photograph.

    Attributes
    ----------
    name : str
        File name (IMG_0001.jpg, ...).
    K : (3, 3) ndarray
    cam_from_board : (4, 4) ndarray
        OpenCV camera axes (x right, y down, z forward).
    size : (int, int)
        (width, height).
    exposure : float
        Multiplier on the auto exposure.
    defocus_px : float
        Gaussian sigma of the focus blur.
    motion_px : float
        Length of the hand-shake streak (0: none).
    motion_angle_deg : float
    seed : int
        Seed of the sensor noise.
    """

    name: str
    K: np.ndarray
    cam_from_board: np.ndarray
    size: tuple
    exposure: float
    defocus_px: float
    motion_px: float
    motion_angle_deg: float
    seed: int

    def truth(self) -> dict:
        return {"file": self.name, "K": self.K, "cam_from_board": self.cam_from_board, "size": list(self.size),
                "exposure": self.exposure, "defocus_px": self.defocus_px, "motion_px": self.motion_px,
                "motion_angle_deg": self.motion_angle_deg}


def _check(n, size):
    if not (isinstance(n, (int, np.integer)) and 1 <= n <= 200):
        raise InputError("photos", f"number of photos must be an integer from 1 to 200, got {n!r}")
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise InputError("photos", f"size must be (width, height), got {size!r}") from None
    if not (160 <= w <= 8000 and 120 <= h <= 8000):
        raise InputError("photos", f"size must be from 160x120 to 8000x8000, got {w}x{h}")
    return int(n), (w, h)


def phone_intrinsics(size) -> np.ndarray:
    """A phone's main camera: a 65 degree horizontal field of view, principal point
    a little off centre."""
    w, h = size
    f = 0.78 * w
    return np.array([[f, 0.0, (w - 1) / 2 + 0.004 * w], [0.0, f, (h - 1) / 2 - 0.003 * h], [0.0, 0.0, 1.0]])


def look_at(centre, target, roll_deg: float = 0.0) -> np.ndarray:
    """cam_from_board of a camera at ``centre`` looking at ``target`` with the image
    "down" towards the table (+z), turned by ``roll_deg`` about the view axis."""
    centre, target = np.asarray(centre, float), np.asarray(target, float)
    f = target - centre
    f /= np.linalg.norm(f)
    down = np.array([0.0, 0.0, 1.0])
    y = down - (down @ f) * f
    y /= np.linalg.norm(y)
    x = np.cross(y, f)
    rot = np.stack([x, y, f])
    c, s = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ rot
    return frames.rigid(rot, -rot @ centre)


def _fits(K, cam_from_board, size, points, margin):
    p = frames.apply(cam_from_board, points)
    if np.any(p[:, 2] <= 1.0):
        return False
    uv = (p @ K.T)[:, :2] / p[:, 2:3]
    w, h = size
    return bool(np.all((uv[:, 0] > margin * w) & (uv[:, 0] < (1 - margin) * w)
                       & (uv[:, 1] > margin * h) & (uv[:, 1] < (1 - margin) * h)))


def plan_photos(obj: CalibrationObject, n: int, size, seed: int) -> list:
    """Viewpoints and camera settings of ``n`` photos (see the module notes).

    Photos go round the object in order (so neighbours overlap, as a person walking
    round takes them), on three rings of elevation; each is pushed back until the
    whole object is in view with a margin, then a little further by chance.

    Returns
    -------
    list of PhotoShot
    """
    n, size = _check(n, size)
    geom = solid(obj)
    rng = np.random.default_rng([int(seed), 0xF070])
    K = phone_intrinsics(size)
    scale = size[0] / 1600.0
    centre = geom.centre()
    extent = geom.extent_points()
    step = 2 * np.pi / n
    start = rng.uniform(0, 2 * np.pi)
    rings = (42.0, 56.0, 70.0)
    shots = []
    for k in range(n):
        azimuth = start + k * step + rng.uniform(-0.25, 0.25) * step
        elevation = np.radians(rings[k % 3] + rng.uniform(-5, 5))
        target = centre + np.r_[rng.normal(0, 4.0, 2), 0.0]
        roll = rng.normal(0, 6.0)
        direction = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                              -np.sin(elevation)])
        dist = 80.0
        while not _fits(K, look_at(target + dist * direction, target, roll), size, extent, 0.05):
            dist *= 1.04
        dist *= rng.uniform(1.0, 1.12)
        pose = look_at(target + dist * direction, target, roll)
        shaken = rng.uniform() < 0.25
        shots.append(PhotoShot(
            name=f"IMG_{k + 1:04d}.jpg", K=K.copy(), cam_from_board=pose, size=size,
            exposure=float(2.0 ** rng.uniform(-0.45, 0.45)),
            defocus_px=float(scale * rng.uniform(0.2, 1.1)),
            motion_px=float(scale * rng.uniform(3.0, 7.0)) if shaken else 0.0,
            motion_angle_deg=float(rng.uniform(0, 180)),
            seed=int(rng.integers(0, 2**31 - 1)),
        ))
    return shots


def _periodic_noise(rng, n, beta, low_cut=2.0):
    """Periodic (tileable) Gaussian noise with a 1/f**beta amplitude spectrum, unit variance."""
    fy = np.fft.fftfreq(n) * n
    fx = np.fft.rfftfreq(n) * n
    f = np.hypot(fy[:, None], fx[None, :]).astype(np.float32)
    amp = np.where(f >= low_cut, np.maximum(f, 1.0) ** np.float32(-beta), np.float32(0.0))
    white = rng.standard_normal((n, n), dtype=np.float32)
    field = scipy.fft.irfft2(scipy.fft.rfft2(white, workers=1) * amp, s=(n, n), workers=1)
    return (field / field.std()).astype(np.float32)


@functools.lru_cache(maxsize=2)
def table_texture(seed: int) -> np.ndarray:
    """(TEXTURE_PX, TEXTURE_PX, 3) float32 linear BGR reflectance of the table: a
    speckled, granite-effect laminate with detail from 0.5 mm to 100 mm. It repeats
    every 512 mm without a seam."""
    rng = np.random.default_rng([int(seed), 0x7AB1E])
    n = TEXTURE_PX
    lum = _periodic_noise(rng, n, 0.85)
    # Speckles: small dark and light flecks.
    flecks = np.zeros((n, n), np.float32)
    for sign in (-1.0, 1.0):
        idx = rng.integers(0, n, (n * n // 150, 2))
        flecks[idx[:, 0], idx[:, 1]] = sign * rng.uniform(0.8, 2.0, len(idx)).astype(np.float32)
    lum += gaussian_filter(flecks, 1.2, mode="wrap") * 2.5
    lum = 1.0 / (1.0 + np.exp(-1.4 * lum))  # 0..1
    warm = np.array([0.30, 0.36, 0.44], np.float32)  # BGR of a beige-brown, low saturation
    tex = (0.25 + 0.85 * lum)[..., None] * warm
    tex[..., 2] *= 1.0 + 0.05 * _periodic_noise(rng, n, 2.0)
    tex = np.clip(tex, 0.0, 1.0)
    tex.setflags(write=False)  # cached: shared by every photo of this seed
    return tex


def sample_texture(texture, uv) -> np.ndarray:
    """Bilinear samples (N, 3) of a repeating texture at pixel coordinates ``uv`` (N, 2)."""
    n = len(uv)
    width = 1024  # cv2.remap wants maps under 32767 on a side
    rows = -(-n // width)
    maps = np.zeros((rows * width, 2), np.float32)
    maps[:n] = np.mod(uv, TEXTURE_PX)
    maps = maps.reshape(rows, width, 2)
    out = cv2.remap(texture, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1, 3)[:n].astype(np.float64)


def _linear_to_srgb(c):
    c = np.clip(c, np.float32(0.0), np.float32(1.0))
    return np.where(c <= 0.0031308, np.float32(12.92) * c,
                    np.float32(1.055) * np.power(c, np.float32(1 / 2.4)) - np.float32(0.055))


def shade_hits(geom: Solid, origins, dirs, t, kind, index, normal, light_dir, texture=None, shadows=True):
    """Linear BGR radiance of ray hits under one distant light plus ambient light.

    Parameters
    ----------
    light_dir : (3,) or (N, 3) array_like
        Unit direction towards the light at each hit (board frame).
    texture : ndarray or None
        The table texture (None: the table is not in the scene).

    Returns
    -------
    (N, 3) ndarray, BGR.
    """
    n = len(t)
    d = np.asarray(dirs, dtype=np.float64)
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape)
    hit = kind != MISS
    p = o + np.where(hit, t, 0.0)[:, None] * d
    albedo, spec, shin = materials(geom, p, kind, index)
    albedo = albedo[:, ::-1].copy()  # BGR
    m = kind == TABLE
    if m.any() and texture is not None:
        albedo[m] = sample_texture(texture, p[m, :2] / TEXTURE_MM_PER_PX)
        spec[m] = 0.03

    light = np.broadcast_to(np.asarray(light_dir, dtype=np.float64), (n, 3))
    lambert = np.clip(np.einsum("ij,ij->i", normal, light), 0.0, None)
    if shadows:
        cast_on = hit & (lambert > 0)
        sel = np.flatnonzero(cast_on)
        lambert[sel[shadowed(geom, p[sel], light[sel[0]] if len(sel) else light[0])]] *= 0.0
    half = light - d
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    highlight = spec * np.clip(np.einsum("ij,ij->i", normal, half), 0.0, None) ** shin * (lambert > 0)
    radiance = albedo * (_AMBIENT + _DIFFUSE * lambert)[:, None] + highlight[:, None]
    radiance[~hit] = 0.2
    return radiance


def _motion_kernel(length, angle_deg):
    size = int(np.ceil(length)) | 1
    size = max(size, 3)
    k = np.zeros((size * 4 + 1, size * 4 + 1), np.float32)
    c = size * 2
    a = np.radians(angle_deg)
    for s in np.linspace(-length / 2, length / 2, 4 * size + 1):
        k[int(round(c + 2 * s * np.sin(a))), int(round(c + 2 * s * np.cos(a)))] += 1.0
    k = cv2.resize(k, (2 * size + 1, 2 * size + 1), interpolation=cv2.INTER_AREA)
    return k / k.sum()


def _object_rectangle(geom: Solid, shot: PhotoShot, light):
    """Pixel rectangle ((u0, v0), (u1, v1)) holding the object's box and the shadow it can
    cast on the table (2 px margin): rays elsewhere cannot meet the object or its shadow."""
    lo, hi = bounds(geom)
    box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    # Each box corner's shadow on the table plane z = thickness, along -light (light[2] < 0: up).
    shadow = box + ((geom.thickness - box[:, 2]) / -light[2])[:, None] * -light
    p = frames.apply(shot.cam_from_board, np.vstack([box, shadow]))
    if np.any(p[:, 2] <= 1e-6):
        return (-np.inf, -np.inf), (np.inf, np.inf)
    uv = (p @ shot.K.T)[:, :2] / p[:, 2:3]
    return tuple(uv.min(axis=0) - 2.0), tuple(uv.max(axis=0) + 2.0)


def render_shot(obj: CalibrationObject, shot: PhotoShot, texture) -> np.ndarray:
    """The BGR uint8 image of one planned photo."""
    geom = solid(obj)
    w, h = shot.size
    R, t = shot.cam_from_board[:3, :3], shot.cam_from_board[:3, 3]
    centre = -R.T @ t
    Kinv = np.linalg.inv(shot.K)
    light = _LIGHT / np.linalg.norm(_LIGHT)
    # One ray through each pixel centre, then 2 x 2 rays wherever a pixel's neighbours
    # see another surface or another square (edges), averaged: anti-aliased where it matters.
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    uv = np.stack([u.ravel(), v.ravel()], axis=1)

    # Rays outside the image rectangle of the object and its shadow see the bare table.
    (u0, v0), (u1, v1) = _object_rectangle(geom, shot, light)

    def trace(pix):
        out = np.empty((len(pix), 3))
        labels = np.empty(len(pix), dtype=np.int64)
        for a in range(0, len(pix), 400_000):
            q = pix[a:a + 400_000]
            dirs = np.einsum("nj,kj->nk", np.c_[q, np.ones(len(q))], R.T @ Kinv)  # einsum: no BLAS threads
            dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
            near = (q[:, 0] >= u0) & (q[:, 0] <= u1) & (q[:, 1] >= v0) & (q[:, 1] <= v1)
            tt, kind, index, normal = (np.empty(len(q)), np.empty(len(q), np.int64), np.empty(len(q), np.int64),
                                       np.empty((len(q), 3)))
            rad = np.empty((len(q), 3))
            for sel, objects in ((near, True), (~near, False)):
                if sel.any():
                    hits = cast(geom, centre, dirs[sel], table=True, objects=objects)
                    tt[sel], kind[sel], index[sel], normal[sel] = hits
                    rad[sel] = shade_hits(geom, centre, dirs[sel], *hits, light, texture, shadows=objects)
            out[a:a + len(q)] = rad
            lab = kind * 16 + index + 1
            on_print = kind == PRINT
            if on_print.any():
                xy = centre[:2] + tt[on_print, None] * dirs[on_print, :2]
                lab[on_print] += 8 * (print_albedo(geom, xy) < 0.5)
            labels[a:a + len(q)] = lab
        return out, labels

    radiance, labels = trace(uv)
    labels = labels.reshape(h, w)
    edge = np.zeros((h, w), dtype=bool)
    edge[:, 1:] |= labels[:, 1:] != labels[:, :-1]
    edge[1:, :] |= labels[1:, :] != labels[:-1, :]
    edge = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool).ravel()
    sel = np.flatnonzero(edge)
    if len(sel):
        acc = np.zeros((len(sel), 3))
        for du, dv in ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)):
            acc += trace(uv[sel] + (du, dv))[0]
        radiance[sel] = acc / 4.0
    radiance = radiance.reshape(h, w, 3)
    # Auto exposure puts the paper's white near 0.8, then the photo's own variation.
    white = 0.85 * (_AMBIENT + _DIFFUSE * max(0.0, -light[2]))
    gain = 0.8 / white * shot.exposure
    img = radiance * gain
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / (0.25 * (w * w + h * h))
    img *= (1.0 - 0.25 * r2)[..., None]
    img = img.astype(np.float32)
    if shot.defocus_px > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), shot.defocus_px)
    if shot.motion_px > 0:
        kernel = _motion_kernel(shot.motion_px, shot.motion_angle_deg)
        img = cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT)
    rng = np.random.default_rng([shot.seed, 0x5E45])
    img = np.clip(img, 0.0, 1.0)
    noise = rng.standard_normal(img.shape, dtype=np.float32)
    img = img + noise * np.sqrt(np.float32(0.00002) + np.float32(0.0004) * img)  # read + shot noise
    out = _linear_to_srgb(img) * np.float32(255.0) + rng.uniform(-0.5, 0.5, img.shape).astype(np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def render_photos(obj: CalibrationObject, n: int, size=(1600, 1200), seed: int = 0) -> list:
    """Phone-like photos of the calibration object (see the module notes).

    Parameters
    ----------
    obj : CalibrationObject
    n : int
        Number of photos (the paper's workflow: 20-40).
    size : (int, int)
        (width, height) in pixels.
    seed : int
        Viewpoints, camera settings, noise and the table texture; same seed, same bytes.

    Returns
    -------
    list of (name, bgr uint8 (H, W, 3), K (3, 3), cam_from_board (4, 4))
        ``name`` is the file name the phantom writes (IMG_0001.jpg, ...).
    """
    shots = plan_photos(obj, n, size, seed)
    texture = table_texture(seed)
    return [(s.name, render_shot(obj, s, texture), s.K.copy(), s.cam_from_board.copy()) for s in shots]

"""Image formation of the phantom's endoscope: light, shading, lens and sensor.

Paper sections 2.1-2.2 and 5: the da Vinci endoscope lights the scene from its
tip, so brightness falls with the square of the distance (a dark periphery on
deep anatomy); wet tissue shows specular highlights that differ between the
eyes; the lenses vignette and blur a little; the two cameras have a visibly
different colour response; the sensor adds shot and read noise; frames are
gamma-encoded 8-bit.

Every raw pixel is rendered by casting its ray *through the lens distortion*
(:meth:`RawStereoRig.raw_directions`), so geometry in the image is exactly
what OpenCV's camera model predicts. Pixels on geometric edges (silhouettes,
material boundaries, depth jumps) are supersampled with an n x n grid of
sub-pixel rays and box-filtered, the way a sensor pixel integrates light.

The model, per sample::

    E      = (d_ref / r)^2                                  inverse-square light
    L      = E * (albedo * max(n.l, 0) + ks * norm * max(n.h, 0)^p * [n.l > 0])
             + ambient * albedo
    pixel  = gamma(gain_eye * noise(blur(exposure * vignette * L)))
"""

from __future__ import annotations

import hashlib
import weakref
from dataclasses import dataclass

import cv2
import numpy as np

from .. import frames
from ..errors import InputError
from ..render import SurfaceScene
from .materials import Material
from .optics import RawStereoRig, side_index
from .texture import material_boundary_jitter, surface_albedo, surface_relief, surface_specularity


@dataclass(frozen=True)
class ImagingOptions:
    """Light, optics and sensor of the phantom's endoscope.

    Attributes
    ----------
    light : {'tip', 'each_eye'}
        'tip': one light at ``light_offset_mm`` in the raw left camera frame
        (default: midway between the eyes, where the da Vinci's light guides
        surround the two lenses), so both eyes see the same illumination and
        highlights still differ with the viewing direction; 'each_eye': a light
        at each camera centre (highlights move with the eye).
    light_offset_mm : (3,) tuple or None
        Light position for 'tip'; None = midpoint of the camera centres.
    falloff_reference_mm : float
        Distance at which the irradiance is 1 (inverse-square law).
    ambient : float
        Uniform inter-reflection term, as a fraction of that irradiance.
    exposure : float or None
        Linear gain from radiance to sensor signal; None = auto exposure: the
        mean (over R, G, B) signal of the left image's lit pixels becomes
        ``auto_exposure_target``
        (the same exposure is used for both eyes, as by one camera control unit).
    auto_exposure_target : float
        Linear mean signal aimed at by auto exposure.
    vignetting : float
        Fraction of brightness lost in the image corners (cos^4-like falloff).
    blur_sigma_px : float
        Gaussian optical blur in pixels (0 = none).
    full_well : float
        Electrons at signal 1.0; shot noise has sigma sqrt(signal / full_well).
    read_noise : float
        Read noise sigma in signal units.
    eye_gains_rgb : tuple of two (r, g, b) tuples
        Colour response of the left and right cameras (paper section 5: the
        two da Vinci cameras differ in colour).
    gamma : float
        Display gamma of the 8-bit encoding.
    edge_supersampling : int
        n for the n x n sub-pixel rays of edge pixels (1 = none).
    background_rgb : (3,) tuple
        Linear radiance where a ray hits nothing.
    membrane_opacity : float
        Fraction of light a translucent membrane scatters back when crossed
        square on (more when oblique: 1 - (1 - a)^(1 / cos)); the rest shows
        the tissue behind it.
    boundary_jitter : float
        How much a solid noise wiggles the boundaries between materials, in
        units of the interpolated vertex material fraction (0 = smooth curves
        through the mesh's material staircase).
    """

    light: str = "tip"
    light_offset_mm: tuple | None = None
    falloff_reference_mm: float = 50.0
    ambient: float = 0.04
    exposure: float | None = None
    auto_exposure_target: float = 0.16
    vignetting: float = 0.45
    blur_sigma_px: float = 0.9
    full_well: float = 2500.0
    read_noise: float = 0.004
    eye_gains_rgb: tuple = ((1.0, 1.0, 1.0), (1.05, 0.96, 0.92))
    gamma: float = 2.2
    edge_supersampling: int = 3
    background_rgb: tuple = (0.002, 0.0015, 0.0015)
    membrane_opacity: float = 0.2
    boundary_jitter: float = 0.15

    def __post_init__(self):
        src = "imaging options"
        if self.light not in ("tip", "each_eye"):
            raise InputError(src, f"light must be 'tip' or 'each_eye', got {self.light!r}")
        if self.light_offset_mm is not None and np.shape(self.light_offset_mm) != (3,):
            raise InputError(src, "light_offset_mm must be 3 numbers")
        positive = ("falloff_reference_mm", "auto_exposure_target", "full_well", "gamma")
        for name in positive:
            if not getattr(self, name) > 0:
                raise InputError(src, f"{name} must be positive")
        if self.exposure is not None and not self.exposure > 0:
            raise InputError(src, "exposure must be positive (or None for auto exposure)")
        for name in ("ambient", "blur_sigma_px", "read_noise"):
            if not getattr(self, name) >= 0:
                raise InputError(src, f"{name} must be non-negative")
        if not 0 <= self.vignetting < 1:
            raise InputError(src, "vignetting must be in [0, 1)")
        if not 0 <= self.boundary_jitter <= 1:
            raise InputError(src, "boundary_jitter must be in [0, 1]")
        if not 0 <= self.membrane_opacity <= 1:
            raise InputError(src, "membrane_opacity must be in [0, 1]")
        if np.shape(self.eye_gains_rgb) != (2, 3) or not np.all(np.asarray(self.eye_gains_rgb) > 0):
            raise InputError(src, "eye_gains_rgb must be two positive (r, g, b) triples")
        if int(self.edge_supersampling) != self.edge_supersampling or self.edge_supersampling < 1:
            raise InputError(src, "edge_supersampling must be a positive integer")


# -- light -------------------------------------------------------------------
def light_position(rig: RawStereoRig, side: str, options: ImagingOptions) -> np.ndarray:
    """The light's position (3,) in the ``side`` raw camera frame, mm."""
    if options.light == "each_eye":
        return np.zeros(3)
    if options.light_offset_mm is None:
        in_left = 0.5 * frames.camera_centre(rig.right_from_left)
    else:
        in_left = np.asarray(options.light_offset_mm, dtype=np.float64)
    if side_index(side) == 0:
        return in_left
    return frames.apply(rig.right_from_left, in_left)


def shade(points, normals, albedo, specular, shininess, light, options: ImagingOptions) -> np.ndarray:
    """Blinn-Phong radiance of surface samples lit by a point light at the camera.

    Parameters
    ----------
    points : (N, 3) ndarray
        Sample positions in the viewing camera's frame (mm); the eye is at 0.
    normals : (N, 3) ndarray
        Unit shading normals in that frame; flipped here to face the viewer.
    albedo : (N, 3) ndarray
        Linear RGB diffuse reflectance in [0, 1].
    specular, shininess : (N,) ndarray
        Specular strength and Blinn-Phong exponent (white highlight).
    light : (3,) ndarray
        Light position in the same frame.

    Returns
    -------
    (N, 3) ndarray of float64
        Linear radiance (1 = a white Lambertian surface facing the light at the
        reference distance).
    """
    def dot(a, b):
        return np.einsum("ij,ij->i", a, b)

    view = -points / np.sqrt(dot(points, points))[:, None]
    normals = np.where((dot(normals, view) < 0)[:, None], -normals, normals)
    to_light = light - points
    r2 = dot(to_light, to_light)
    ldir = to_light / np.sqrt(r2)[:, None]
    irradiance = (options.falloff_reference_mm**2 / r2)[:, None]
    n_dot_l = dot(normals, ldir)
    half = ldir + view
    half /= np.sqrt(dot(half, half))[:, None]
    n_dot_h = np.clip(dot(normals, half), 0.0, 1.0)
    # Energy-normalised Blinn-Phong lobe, so sharper highlights are brighter.
    lit = np.clip(n_dot_l, 0.0, None)
    spec = (specular * (shininess + 8) / 8 * n_dot_h**shininess * lit)[:, None]
    return irradiance * (albedo * lit[:, None] + spec) + options.ambient * albedo


# -- adaptive supersampling -----------------------------------------------------
# Independent of servct_reg.reference on purpose: the phantom's images must not share code with what reads them.
def edge_pixels(labels, depth, rel_jump: float = 0.03) -> np.ndarray:
    """Pixels whose label differs from an 8-neighbour's or whose depth jumps.

    Parameters
    ----------
    labels : (H, W) ndarray of int
        What each pixel centre sees (material, square colour, 0 = nothing).
    depth : (H, W) ndarray
        z-depth (NaN where nothing is hit).
    rel_jump : float
        Relative depth change to a 4-neighbour that marks an occluding edge.
    """
    labels = np.asarray(labels)
    padded = np.pad(labels, 1, mode="edge")
    h, w = labels.shape
    edge = np.zeros((h, w), dtype=bool)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv or du:
                edge |= padded[1 + dv : 1 + dv + h, 1 + du : 1 + du + w] != labels
    z = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0)
    zp = np.pad(z, 1, mode="edge")
    for dv, du in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        nb = zp[1 + dv : 1 + dv + h, 1 + du : 1 + du + w]
        with np.errstate(invalid="ignore", divide="ignore"):
            edge |= np.abs(nb - z) > rel_jump * np.maximum(z, nb)
    return edge


def subpixel_offsets(n: int) -> np.ndarray:
    """(n*n, 2) offsets (du, dv) of an n x n grid centred on a pixel centre."""
    o = (np.arange(n) + 0.5) / n - 0.5
    du, dv = np.meshgrid(o, o)
    return np.stack([du.ravel(), dv.ravel()], axis=1)


def render_radiance(rig: RawStereoRig, side: str, sample, supersampling: int):
    """Linear radiance image of one raw camera, supersampled on edges.

    Parameters
    ----------
    rig, side
        The camera.
    sample : callable
        ``sample(directions (N, 3)) -> (radiance (N, 3), labels (N,), depth (N,))``
        for camera-frame rays with z = 1.
    supersampling : int
        n for the n x n sub-pixel grid of edge pixels.

    Returns
    -------
    radiance : (H, W, 3) ndarray
    labels, depth : (H, W) ndarrays of the pixel-centre rays
    edges : (H, W) bool ndarray, the supersampled pixels
    """
    h, w = rig.height, rig.width
    dirs = rig.raw_directions(side).reshape(-1, 3)
    radiance, labels, depth = sample(dirs)
    radiance = radiance.reshape(h, w, 3)
    labels = labels.reshape(h, w)
    depth = depth.reshape(h, w)
    edges = edge_pixels(labels, depth) if supersampling > 1 else np.zeros((h, w), dtype=bool)
    if edges.any():
        v, u = np.nonzero(edges)
        offsets = subpixel_offsets(supersampling)
        uv = np.stack([u, v], axis=1).astype(np.float64)[:, None, :] + offsets[None, :, :]
        sub_dirs = rig.subpixel_directions(side, uv.reshape(-1, 2))
        sub_radiance, _, _ = sample(sub_dirs)
        radiance = radiance.copy()
        radiance[v, u] = sub_radiance.reshape(len(v), len(offsets), 3).mean(axis=1)
    return radiance, labels, depth, edges


# -- lens and sensor ------------------------------------------------------------
def vignette(rig: RawStereoRig, side: str, strength: float) -> np.ndarray:
    """(H, W) relative illumination, 1 at the principal point, 1 - strength at the
    farthest image corner, with the cos^4-like shape 1 / (1 + a r^2)^2 (cached, read-only)."""
    key = ("vignette", side_index(side), float(strength))
    if key not in rig._cache:
        K, _ = rig.camera(side)
        v, u = np.mgrid[0 : rig.height, 0 : rig.width].astype(np.float64)
        r2 = (u - K[0, 2]) ** 2 + (v - K[1, 2]) ** 2
        corners = [(0, 0), (rig.width - 1, 0), (0, rig.height - 1), (rig.width - 1, rig.height - 1)]
        r2_max = max((cu - K[0, 2]) ** 2 + (cv - K[1, 2]) ** 2 for cu, cv in corners)
        a = ((1 - strength) ** -0.5 - 1) / r2_max
        out = 1.0 / (1.0 + a * r2) ** 2
        out.setflags(write=False)
        rig._cache[key] = out
    return rig._cache[key]


def auto_exposure(radiance, lit, vignetting, options: ImagingOptions) -> float:
    """Exposure that maps the mean signal of the lit pixels to the target.

    The meter averages R, G and B (not luminance): red tissue metered on
    luminance would saturate the red channel.
    """
    if options.exposure is not None:
        return float(options.exposure)
    level = (radiance * vignetting[..., None]).mean(axis=-1)
    values = level[lit] if np.any(lit) else level.ravel()
    mean = float(values.mean())
    return options.auto_exposure_target / mean if mean > 0 else 1.0


def sensor_image(radiance, rig: RawStereoRig, side: str, exposure: float, options: ImagingOptions,
                 rng: np.random.Generator) -> np.ndarray:
    """Turn a linear radiance image into the camera's 8-bit BGR frame.

    Order: exposure and vignetting (lens), Gaussian blur (lens), shot and read
    noise (sensor), the eye's colour gains (camera control unit), gamma,
    rounding to 8 bits.
    """
    signal = radiance * (exposure * vignette(rig, side, options.vignetting))[..., None]
    if options.blur_sigma_px > 0:
        signal = cv2.GaussianBlur(signal, (0, 0), options.blur_sigma_px, borderType=cv2.BORDER_REFLECT)
    signal = np.clip(signal, 0.0, None)
    noise = rng.standard_normal(signal.shape)
    signal = signal + noise * np.sqrt(signal / options.full_well + options.read_noise**2)
    signal = signal * np.asarray(options.eye_gains_rgb[side_index(side)], dtype=np.float64)
    encoded = np.clip(signal, 0.0, 1.0) ** (1.0 / options.gamma)
    rgb = np.rint(encoded * 255.0).astype(np.uint8)
    return np.ascontiguousarray(rgb[..., ::-1])


def eye_rng(seed: int, side: str, stream: int = 0) -> np.random.Generator:
    """The noise generator of one eye of one rendering (independent streams)."""
    return np.random.default_rng([int(seed), side_index(side), int(stream)])


# -- the anatomy ------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class RawPair:
    """A rendered raw stereo pair and what its pixel-centre rays hit.

    Attributes
    ----------
    left_bgr, right_bgr : (H, W, 3) uint8
        Raw (distorted, unrectified) 8-bit BGR frames.
    left_depth, right_depth : (H, W) float64
        z-depth (mm) of the first surface on each raw pixel-centre ray; NaN none.
    left_hit, right_hit : (H, W) bool
        Whether that ray hits the surface.
    left_materials, right_materials : (H, W) int64
        Material of the first hit (0 = none).
    left_raw_from_ct, right_raw_from_ct : (4, 4) ndarray
        The raw camera poses used.
    exposure : float
        Exposure used for both eyes.
    """

    left_bgr: np.ndarray
    right_bgr: np.ndarray
    left_depth: np.ndarray
    right_depth: np.ndarray
    left_hit: np.ndarray
    right_hit: np.ndarray
    left_materials: np.ndarray
    right_materials: np.ndarray
    left_raw_from_ct: np.ndarray
    right_raw_from_ct: np.ndarray
    exposure: float


_VERTEX_NORMALS = weakref.WeakKeyDictionary()


def vertex_normals(scene: SurfaceScene) -> np.ndarray:
    """Area-weighted unit vertex normals of a scene's mesh (CT frame), cached."""
    if scene not in _VERTEX_NORMALS:
        v, tri = scene.vertices, scene.triangles
        weighted = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])  # 2 x area x normal
        acc = np.stack([np.bincount(tri.ravel(), np.repeat(weighted[:, k], 3), minlength=len(v)) for k in range(3)], 1)
        norm = np.linalg.norm(acc, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            _VERTEX_NORMALS[scene] = np.where(norm > 0, acc / norm, 0.0)
    return _VERTEX_NORMALS[scene]


_MATERIAL_FRACTIONS = weakref.WeakKeyDictionary()


def vertex_material_fractions(scene: SurfaceScene, triangle_materials):
    """Per-vertex fractions of the surrounding triangles of each material (cached).

    Returns
    -------
    fractions : (V, K) ndarray of float32
        K = largest material code + 1.
    mixed : (M,) ndarray of bool
        Triangles with a vertex on a material boundary.
    """
    triangle_materials = np.asarray(triangle_materials, dtype=np.int64)
    key = hashlib.blake2b(np.ascontiguousarray(triangle_materials).tobytes(), digest_size=16).digest()
    cached = _MATERIAL_FRACTIONS.get(scene)
    if cached is None or cached[0] != key:
        k = int(max(int(m) for m in Material)) + 1
        tri = scene.triangles
        counts = np.zeros((len(scene.vertices), k), dtype=np.float32)
        for m in np.unique(triangle_materials):
            sel = tri[triangle_materials == m].ravel()
            counts[:, m] = np.bincount(sel, minlength=len(scene.vertices))
        total = counts.sum(axis=1, keepdims=True)
        fractions = np.divide(counts, total, out=np.zeros_like(counts), where=total > 0)
        mixed = (fractions[tri].max(axis=2) < 1.0).any(axis=1)
        cached = (key, fractions, mixed)
        _MATERIAL_FRACTIONS[scene] = cached
    return cached[1], cached[2]


def blend_materials(scene, triangle_materials, fractions, mixed, ids, bary, points_ct, texture_seed, jitter):
    """Material of each hit with boundaries that follow the 0.5 iso-line of the
    interpolated vertex fractions (smooth curves, not the triangles' staircase),
    wiggled by a small solid noise so they look organic. ``fractions`` and
    ``mixed`` are :func:`vertex_material_fractions` of the scene."""
    mats = triangle_materials[ids].copy()
    sel = np.flatnonzero(mixed[ids])
    if sel.size:
        tri = scene.triangles[ids[sel]]
        b = bary[sel].astype(np.float32)
        w = ((1 - b[:, 0] - b[:, 1])[:, None] * fractions[tri[:, 0]] + b[:, 0:1] * fractions[tri[:, 1]]
             + b[:, 1:2] * fractions[tri[:, 2]])
        order = np.argsort(-w, axis=1, kind="stable")[:, :2]
        lo, hi = np.sort(order, axis=1).T
        rows = np.arange(len(sel))
        score = w[rows, lo] - w[rows, hi]
        if jitter > 0:
            score += jitter * material_boundary_jitter(points_ct[sel], texture_seed)
        mats[sel] = np.where(score > 0, lo, hi)
    return mats


def _scene_sampler(scene, triangle_materials, cam_from_ct, light, texture_seed, options, max_layers=3):
    ct_from_cam = frames.invert(cam_from_ct)
    centre = ct_from_cam[:3, 3]
    rot_ct = ct_from_cam[:3, :3]
    rot_cam = cam_from_ct[:3, :3]
    normals_v = vertex_normals(scene)
    fractions, mixed = vertex_material_fractions(scene, triangle_materials)
    background = np.asarray(options.background_rgb, dtype=np.float64)

    def trace(dirs_cam, start=None, layer=0):
        n = len(dirs_cam)
        dirs_ct = frames.rotate(rot_ct, dirs_cam)
        if start is None:
            hits = scene.cast(centre, dirs_ct)
            t = hits.t
        else:
            # Continue behind a translucent membrane, just past its surface.
            t0 = start + 1e-3
            hits = scene.cast(centre + t0[:, None] * dirs_ct, dirs_ct)
            t = hits.t + t0
        hit = hits.hit
        ids = hits.triangle_ids[hit]
        mats = np.zeros(n, dtype=np.int64)
        radiance = np.broadcast_to(background, (n, 3)).copy()
        depth = np.full(n, np.nan)
        depth[hit] = t[hit]  # directions have z = 1, so t is z-depth
        if ids.size:
            pts_cam = t[hit, None] * dirs_cam[hit]
            pts_ct = centre + t[hit, None] * dirs_ct[hit]
            face_n = frames.rotate(rot_cam, scene.face_normals[ids])
            facing = np.einsum("ij,ij->i", face_n, pts_cam) < 0
            face_n[~facing] *= -1
            bary = hits.barycentric[hit].astype(np.float64)
            tri = scene.triangles[ids]
            smooth = ((1 - bary[:, 0] - bary[:, 1])[:, None] * normals_v[tri[:, 0]]
                      + bary[:, 0:1] * normals_v[tri[:, 1]] + bary[:, 1:2] * normals_v[tri[:, 2]])
            smooth = frames.rotate(rot_cam, smooth)
            # Orient the smooth normal with the viewer-facing face normal; fall
            # back to the face normal where vertex normals are degenerate.
            agree = np.einsum("ij,ij->i", smooth, face_n)
            smooth *= np.where(agree < 0, -1.0, 1.0)[:, None]
            length = np.linalg.norm(smooth, axis=1)
            good = length > 1e-6
            smooth[good] /= length[good, None]
            smooth[~good] = face_n[~good]
            hit_mats = blend_materials(scene, triangle_materials, fractions, mixed, ids, bary, pts_ct, texture_seed,
                                        options.boundary_jitter)
            mats[hit] = hit_mats
            # Micro-relief: tilt the normal by the tangential part of a 3D field.
            relief = frames.rotate(rot_cam, surface_relief(pts_ct, hit_mats, texture_seed).astype(np.float64))
            relief -= np.einsum("ij,ij->i", relief, smooth)[:, None] * smooth
            smooth += relief
            smooth /= np.linalg.norm(smooth, axis=1, keepdims=True)
            albedo = surface_albedo(pts_ct, hit_mats, texture_seed).astype(np.float64)
            ks, shininess = surface_specularity(hit_mats)
            radiance[hit] = shade(pts_cam, smooth, albedo, ks.astype(np.float64), shininess.astype(np.float64),
                                  light, options)
            membrane = np.flatnonzero(mats == int(Material.MEMBRANE))
            if membrane.size and layer + 1 < max_layers and options.membrane_opacity < 1:
                behind, _, _ = trace(dirs_cam[membrane], t[membrane], layer + 1)
                # A thin film scatters more the more obliquely it is crossed.
                in_hit = np.flatnonzero(mats[hit] == int(Material.MEMBRANE))
                view = pts_cam[in_hit] / np.linalg.norm(pts_cam[in_hit], axis=1, keepdims=True)
                cos = np.clip(np.abs(np.einsum("ij,ij->i", smooth[in_hit], view)), 0.05, 1.0)
                a = (1.0 - (1.0 - options.membrane_opacity) ** (1.0 / cos))[:, None]
                radiance[membrane] = a * radiance[membrane] + (1 - a) * behind
        return radiance, mats, depth

    return trace


def render_raw_pair(scene: SurfaceScene, triangle_materials, rig: RawStereoRig, left_raw_from_ct, seed: int,
                    options: ImagingOptions = ImagingOptions(), texture_seed: int = 0) -> RawPair:
    """Render the raw stereo pair the endoscope records of the anatomy.

    Paper sections 2.1-2.2: the images are those of the raw (distorted,
    unrectified) da Vinci cameras. Each raw pixel-centre ray, through the lens
    distortion, is cast against the mesh; edge pixels are supersampled; hits
    take the solid texture of their material and are shaded by the
    endoscope's light (see the module notes); then lens and sensor effects.

    Parameters
    ----------
    scene : SurfaceScene
        The anatomy mesh in CT mm.
    triangle_materials : (M,) array_like of int
        :class:`~servct_reg.phantom.materials.Material` of each triangle.
    rig : RawStereoRig
    left_raw_from_ct : (4, 4) array_like
        Pose of the raw left camera; the right one is ``rigid(R, T) @`` it.
    seed : int
        Seed of the sensor noise (differs per frame).
    options : ImagingOptions
    texture_seed : int
        Seed of the tissue texture: keep it fixed for all frames of one anatomy,
        so the tissue looks the same from every endoscope pose.

    Returns
    -------
    RawPair
    """
    triangle_materials = np.asarray(triangle_materials)
    if triangle_materials.shape != (scene.n_triangles,):
        raise InputError("triangle materials", f"need one per triangle ({scene.n_triangles}), "
                         f"got shape {triangle_materials.shape}")
    valid = [int(m) for m in Material]
    if not np.isin(triangle_materials, valid).all():
        unknown = triangle_materials[~np.isin(triangle_materials, valid)][0]
        raise InputError("triangle materials", f"unknown material {unknown!r}")
    triangle_materials = triangle_materials.astype(np.int64)
    left_raw_from_ct = frames.validate_rigid(left_raw_from_ct, "left_raw_from_ct")
    poses = {side: rig.cam_from_ct(side, left_raw_from_ct) for side in ("left", "right")}
    radiance, labels, depth = {}, {}, {}
    for side, cam_from_ct in poses.items():
        sample = _scene_sampler(scene, triangle_materials, cam_from_ct, light_position(rig, side, options),
                                texture_seed, options)
        radiance[side], labels[side], depth[side], _ = render_radiance(rig, side, sample, options.edge_supersampling)
    exposure = auto_exposure(radiance["left"], labels["left"] > 0, vignette(rig, "left", options.vignetting), options)
    images = {side: sensor_image(radiance[side], rig, side, exposure, options, eye_rng(seed, side)) for side in poses}
    return RawPair(
        images["left"], images["right"], depth["left"], depth["right"], labels["left"] > 0, labels["right"] > 0,
        labels["left"], labels["right"], poses["left"], poses["right"], exposure,
    )

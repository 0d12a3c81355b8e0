"""The registered scan's texture in the constrained alignment (paper 2.6).

Ground truth is analytic: a plane carrying a procedural albedo. The endoscope
images are computed here in closed form (ray-plane intersection in NumPy, the
albedo function, a headlight at the endoscope tip, a different gain and offset
per eye); the scan's atlas is the same albedo sampled at its texel centres and
lit by the scanner's own light from elsewhere. The plane has no shape to align
on: stereo photo-consistency fixes its depth and slant, not a slide within it.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import analytic
from servct_reg import frames
from servct_reg.align.consensus import consensus
from servct_reg.align.optimise import AlignOptions, align_once
from servct_reg.align.photo import build_pyramid, scaled_stereo
from servct_reg.align.texture import TextureOptions, TextureTarget, use_texture
from servct_reg.errors import InputError
from servct_reg.pose import ConstrainedPose
from servct_reg.render import SurfaceScene, pinhole_directions
from servct_reg.scan.mesh import ScanMesh
from servct_reg.scan.texture import render_texture, scan_scene

# The plane in the true left camera's frame: through O, slanted 12 degrees about x.
ORIGIN = np.array([0.0, 0.0, 60.0])
_R = Rotation.from_rotvec([np.deg2rad(12.0), 0.0, 0.0]).as_matrix()
E1, E2, NORMAL = _R[:, 0], _R[:, 1], -_R[:, 2]  # NORMAL faces the camera
HALF = 50.0  # plane patch: (a, b) in [-HALF, HALF]^2 mm
SCANNER_LIGHT = np.array([60.0, -80.0, 10.0])  # the scanner's light, far off the endoscope's axis


def albedo(a, b):
    """Procedural tissue albedo (RGB, 0-1) at plane coordinates (a, b) in mm: colour
    patches and thin dark 'vessels', band-limited to periods of 2.5 mm and more."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    t1 = np.sin(a / 1.3 + 0.4) * np.cos(b / 1.7) + 0.6 * np.sin(0.8 * a / 1.1 - b / 0.9)
    t2 = np.cos(a / 2.9 - 1.0) * np.sin(b / 2.3 + 0.5)
    vessel = np.exp(-((np.sin(0.45 * a + 0.3 * np.sin(b / 3.0)) - 0.9) ** 2) / 0.02)
    r = 0.62 + 0.12 * t1 + 0.08 * t2 - 0.25 * vessel
    g = 0.32 + 0.08 * t1 - 0.06 * t2 - 0.15 * vessel
    bl = 0.28 + 0.05 * t1 + 0.04 * t2 - 0.10 * vessel
    return np.clip(np.stack([r, g, bl], -1), 0, 1)


def _shading(points, light):
    """Lambert shading of the plane at camera-frame points by a point light, with 1/r^2."""
    to_light = light - points
    r = np.linalg.norm(to_light, axis=-1)
    return np.clip((to_light @ NORMAL) / r, 0, None) * (60.0 / r) ** 2


def _plane_hits(origin, directions):
    t = ((ORIGIN - origin) @ NORMAL) / (directions @ NORMAL)
    p = origin + t[..., None] * directions
    return p, (p - ORIGIN) @ E1, (p - ORIGIN) @ E2


def endoscope_image(K, size, origin, gain, offset, light):
    """Closed-form image (BGR uint8) of the plane seen from a camera at ``origin``
    (true left-camera frame, axes parallel), lit by a light at ``light``."""
    p, a, b = _plane_hits(np.asarray(origin, float), pinhole_directions(K, size))
    rgb = albedo(a, b) * _shading(p, light)[..., None]
    img = np.clip(gain * 255 * rgb + offset, 0, 255)
    return np.ascontiguousarray(img[..., ::-1]).astype(np.uint8)


def plane_mesh(n=21):
    """Grid mesh of the plane patch (camera frame) with OBJ-convention uvs."""
    s = np.linspace(-HALF, HALF, n)
    A, B = np.meshgrid(s, s)
    V = ORIGIN + A.reshape(-1, 1) * E1 + B.reshape(-1, 1) * E2
    i = np.arange(n - 1)
    rows, cols = np.meshgrid(i, i)
    q = (rows * n + cols).ravel()
    F = np.concatenate([np.stack([q, q + n, q + 1], 1), np.stack([q + 1, q + n, q + n + 1], 1)])
    ab = np.stack([A.ravel(), B.ravel()], 1)
    uv = (ab + HALF) / (2 * HALF)
    return V, F, uv[F]


def atlas(size=1024):
    """The scan's texture: the albedo at texel centres, lit by the scanner's light."""
    j, i = np.meshgrid(np.arange(size), np.arange(size))
    u, v = (j + 0.5) / size, 1.0 - (i + 0.5) / size
    a, b = 2 * HALF * u - HALF, 2 * HALF * v - HALF
    p = ORIGIN + a[..., None] * E1 + b[..., None] * E2
    rgb = albedo(a, b) * (0.35 + 0.9 * _shading(p, SCANNER_LIGHT))[..., None]
    return (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8)


@pytest.fixture(scope="module")
def plane_scene():
    ct_from_cam = analytic.ct_from_cam_example()
    truth = frames.invert(ct_from_cam)
    rig = scaled_stereo(analytic.rig(), 2, (180, 144))  # f = 250 px, 180x144
    V, F, uvs = plane_mesh()
    V_ct = frames.apply(ct_from_cam, V)
    scan = ScanMesh(V_ct, F, uvs, atlas())
    tip_light = np.array([rig.baseline / 2, 0.0, 0.0])
    left = endoscope_image(rig.K1, rig.image_size, [0, 0, 0], 0.95, 0.0, tip_light)
    right = endoscope_image(rig.K2, rig.image_size, [rig.baseline, 0, 0], 0.8, 6.0, tip_light)
    ct_scene = SurfaceScene(V_ct, F)
    return dict(scan=scan, scene=ct_scene, rig=rig, truth=truth, left=left, right=right,
                axis=frames.rotate(ct_from_cam, [0, 0, 1.0]), ct_from_cam=ct_from_cam)


def test_render_texture_matches_the_closed_form_plane(plane_scene):
    s = plane_scene
    scan, rig, truth = s["scan"], s["rig"], s["truth"]
    # A pose away from the truth, seen from the right camera: nothing hides behind the identity.
    cam = frames.rigid(Rotation.from_rotvec([0.02, -0.03, 0.05]), [1.0, -0.5, 2.0]) @ truth
    cam_r = rig.right_from_left @ cam
    rgb = render_texture(scan, scan_scene(scan), cam_r, rig.K2, rig.image_size)
    assert rgb.shape == (144, 180, 3) and rgb.dtype == np.float32
    # oracle: the ray in the true camera frame, intersected with the plane, albedo x scanner light
    cam_from_true = cam_r @ s["ct_from_cam"]
    true_from_cam = frames.invert(cam_from_true)
    d = frames.rotate(true_from_cam, pinhole_directions(rig.K2, rig.image_size))
    p, a, b = _plane_hits(true_from_cam[:3, 3], d)
    inside = (np.abs(a) < HALF - 0.1) & (np.abs(b) < HALF - 0.1)
    expected = albedo(a, b) * (0.35 + 0.9 * _shading(p, SCANNER_LIGHT))[..., None]
    assert inside.mean() > 0.99 and np.isfinite(rgb[inside]).all()
    err = np.abs(rgb[inside] - expected[inside])
    # atlas: 0.1 mm texels, 8-bit rounding (0.002) and bilinear interpolation of the albedo;
    # a half-texel or v-flip slip gives errors of 0.05-0.3
    assert err.max() < 0.01 and err.mean() < 0.002
    # a ray that misses the scan is NaN
    far = frames.rigid(Rotation.from_rotvec([0.0, 1.2, 0.0]), np.zeros(3)) @ truth
    assert np.isnan(render_texture(scan, scan_scene(scan), far, rig.K1, rig.image_size)).all()


def test_render_texture_refuses_a_foreign_scene(plane_scene):
    scan = plane_scene["scan"]
    with pytest.raises(InputError, match="build it from the scan"):
        render_texture(scan, SurfaceScene(scan.vertices, scan.triangles[:10]), plane_scene["truth"],
                       plane_scene["rig"].K1, (180, 144))

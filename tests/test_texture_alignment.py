"""The registered scan's texture in the constrained alignment (paper 2.6).

Ground truth is analytic: a plane carrying a procedural albedo. The endoscope
images are computed here in closed form (ray-plane intersection in NumPy, the
albedo function, a headlight at the endoscope tip, a different gain and offset
per eye); the scan's atlas is the same albedo sampled at its texel centres and
lit by the scanner's own light from elsewhere. The plane has no shape to align
on: stereo photo-consistency fixes its depth and slant, not a slide within it.
"""

import cv2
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


def make_plane_scene():
    """The featureless-geometry, rich-albedo scene: scan, CT surface, rig, truth, images."""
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


@pytest.fixture(scope="module")
def plane_scene():
    return make_plane_scene()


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
    # atlas: 0.1 mm texels, 8-bit rounding and bilinear interpolation of the albedo: measured
    # 0.0023 max, 0.0006 mean; a half-texel slip gives 0.014 / 0.0015, a v-flip 0.2 / 0.03
    assert err.max() < 0.006 and err.mean() < 0.001
    # a ray that misses the scan is NaN
    far = frames.rigid(Rotation.from_rotvec([0.0, 1.2, 0.0]), np.zeros(3)) @ truth
    assert np.isnan(render_texture(scan, scan_scene(scan), far, rig.K1, rig.image_size)).all()


def test_texture_target_renders_the_grey_of_the_scan_colours(plane_scene):
    """The target's grey lookup (one grey channel, turned grey once) against the grey of
    the scan's own colour lookup at the same hits, for an atlas and for vertex colours."""
    from servct_reg.align.texture import _grey

    s = plane_scene
    rig, truth = s["rig"], s["truth"]
    cam = frames.rigid(Rotation.from_rotvec([0.01, -0.02, 0.03]), [0.5, -0.3, 1.0]) @ truth
    level = build_pyramid(s["left"], s["right"], rig, (0,), OPTIONS.photo)[0]
    rng = np.random.default_rng(2)
    coloured = ScanMesh(s["scan"].vertices, s["scan"].triangles,
                        vertex_colors=rng.integers(0, 256, (len(s["scan"].vertices), 3)).astype(np.uint8))
    for scan in (s["scan"], coloured):
        target = TextureTarget(scan)
        left, right = target.render(cam, level)
        for grey, eye, K, dirs in ((left, cam, rig.K1, None), (right, rig.right_from_left @ cam, rig.K2, None)):
            expected = _grey(render_texture(scan, target.scene, eye, K, rig.image_size, dirs))
            assert np.array_equal(np.isfinite(grey), np.isfinite(expected)) and np.isfinite(grey).mean() > 0.9
            # float32 rounding of 0-255 values (measured 1.5e-5); a texel or a channel off is > 1
            assert np.nanmax(np.abs(grey - expected)) < 1e-3


def test_texture_derivative_leaves_out_the_scans_depth_jumps(plane_scene, plane_pyramid):
    """A raised square patch 8 mm in front of the plane gives the scan a depth jump along
    its outline; next to it the rendered texture does not move as one piece, so the
    Gauss-Newton finish's derivative must be left out there (NaN) and kept elsewhere.
    The jump is found here from the scan's own render (neighbouring depths more than
    2 mm apart), not with the target's code."""
    from servct_reg.align.motion import pose_twists

    s = plane_scene
    V, F, uvs = plane_mesh()
    n_plane = len(V)
    a = np.linspace(-12.0, 12.0, 5)
    A, B = np.meshgrid(a, a)
    patch = ORIGIN + A.reshape(-1, 1) * E1 + B.reshape(-1, 1) * E2 + 8.0 * NORMAL
    i = np.arange(4)
    rows, cols = np.meshgrid(i, i)
    q = (rows * 5 + cols).ravel()
    Fp = np.concatenate([np.stack([q, q + 5, q + 1], 1), np.stack([q + 1, q + 5, q + 6], 1)])
    uv_p = (np.stack([A.ravel(), B.ravel()], 1) + HALF) / (2 * HALF)
    scan = ScanMesh(frames.apply(s["ct_from_cam"], np.vstack([V, patch])), np.vstack([F, Fp + n_plane]),
                    np.concatenate([uvs, uv_p[Fp]]), atlas())
    target = TextureTarget(scan)
    pose = ConstrainedPose(s["truth"], s["axis"])
    level = plane_pyramid[0]
    left, _ = target.residuals(s["truth"], level)
    usable, jac = left.usable, left.jacobian(pose_twists(pose, np.zeros(4)))
    depth = target.scene.render_view(s["truth"], level.stereo.K1, level.stereo.image_size).depth
    jump = np.zeros(depth.shape, bool)
    for axis in (0, 1):
        step = np.abs(np.diff(depth, axis=axis)) > 2.0
        lo = [slice(None)] * 2
        hi = [slice(None)] * 2
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        jump[tuple(lo)] |= step
        jump[tuple(hi)] |= step
    assert jump.sum() > 100  # the patch's outline is in view
    near = cv2.dilate(jump.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert not np.isfinite(jac[near]).any()
    inside = cv2.erode(usable.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0) > 0
    far = inside & ~(cv2.dilate(jump.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0)
    assert far.sum() > 1000 and np.isfinite(jac[far]).all()


def test_render_texture_refuses_a_foreign_scene(plane_scene):
    scan = plane_scene["scan"]
    with pytest.raises(InputError, match="build it from the scan"):
        render_texture(scan, SurfaceScene(scan.vertices, scan.triangles[:10]), plane_scene["truth"],
                       plane_scene["rig"].K1, (180, 144))


# Starts 0.8/0.6/2.0 degrees and 0.8 mm off: photo-consistency alone ends 1.3 degrees of
# roll off (measured), the plane's depth and slant being all it sees.
START = np.r_[np.deg2rad([0.8, -0.6, 2.0]), 0.8]
OPTIONS = AlignOptions(levels=(2, 1), steps=(8.0, 3.0), max_evals=(120, 90), refine_levels=(0,))


@pytest.fixture(scope="module")
def plane_pyramid(plane_scene):
    s = plane_scene
    return build_pyramid(s["left"], s["right"], s["rig"], (2, 1, 0), OPTIONS.photo)


@pytest.mark.parametrize("measure", ["gradient", "grey"])
def test_texture_score_is_lowest_at_the_true_pose_despite_the_lighting(plane_scene, plane_pyramid, measure):
    s = plane_scene
    target = TextureTarget(s["scan"], options=TextureOptions(measure=measure))
    pose = ConstrainedPose(s["truth"], s["axis"])
    level = plane_pyramid[0]
    best = target.score(s["truth"], level)
    # the scan is lit from elsewhere and the eyes differ in gain: still near 1 at the truth
    assert best.zncc > 0.98 and best.coverage == 1.0 and best.usable_fraction > 0.3  # measured 0.37-
    for k in range(4):
        p = np.zeros(4)
        p[k] = np.deg2rad(0.2) if k < 3 else 0.3
        assert target.score(pose.cam_from_ct(p), level).cost > best.cost + 0.001
    half = build_pyramid(s["left"], s["right"], s["rig"], (1,), OPTIONS.photo)[1]
    coverage, textured = target.support(s["truth"], half)
    # the share of the view the score can use: grey levels vary in every window (1.0),
    # gradient magnitudes fall flat inside the colour patches (0.85 at half resolution)
    assert coverage == 1.0 and (textured == 1.0 if measure == "grey" else 0.75 < textured < 0.95)
    # a scan of one flat colour gives the score nothing: no window of it has contrast
    flat = ScanMesh(s["scan"].vertices, s["scan"].triangles, s["scan"].triangle_uvs,
                    np.full_like(s["scan"].texture, 120))
    assert TextureTarget(flat, options=target.options).support(s["truth"], half) == (1.0, 0.0)


def _pose_error(a):
    return np.rad2deg(np.abs(a.params[:3])).max(), abs(a.params[3])


def test_texture_fixes_the_slide_that_photo_consistency_leaves(plane_scene, plane_pyramid):
    s = plane_scene
    pose = ConstrainedPose(s["truth"], s["axis"])
    off = align_once(s["scene"], plane_pyramid, pose, START, OPTIONS)
    target = TextureTarget(s["scan"])
    on = align_once(s["scene"], plane_pyramid, pose, START, OPTIONS, texture=target)
    rot_off, _ = _pose_error(off)
    rot_on, shift_on = _pose_error(on)
    assert rot_off > 0.5  # measured 1.3 degrees of roll
    assert rot_on < 0.03 and shift_on < 0.05  # measured 0.004 degrees, 0.014 mm
    assert on.texture_zncc > 0.99 and off.texture_zncc is None
    assert on.objective == pytest.approx(on.cost + OPTIONS.texture_weight * on.texture_cost)
    # deterministic: same inputs, same pose to the last bit
    again = align_once(s["scene"], plane_pyramid, pose, START, OPTIONS, texture=TextureTarget(s["scan"]))
    assert np.array_equal(again.cam_from_ct, on.cam_from_ct)


def test_consensus_lifts_the_low_texture_reason_only_when_the_scan_confirms(plane_scene):
    s = plane_scene
    rig, truth = s["rig"], s["truth"]
    rng = np.random.default_rng(1)
    poses = [frames.rigid(Rotation.from_rotvec(rng.normal(0, 2e-4, 3)), np.zeros(3)) @ truth for _ in range(4)]
    common = dict(costs=[0.01] * 4, texture_fraction=0.1)
    plain = consensus(s["scene"], rig, poses, **common)
    assert plain.confidence == "low" and "texture to align on" in plain.low_confidence_reasons[0]
    held = consensus(s["scene"], rig, poses, texture_zncc=[0.99] * 4, scan_support=(1.0, 0.57), **common)
    assert held.confidence == "high" and any("holds the alignment" in n for n in held.notes)
    # the texture does not confirm one inlier's pose
    weak = consensus(s["scene"], rig, poses, texture_zncc=[0.99, 0.99, 0.3, 0.99], scan_support=(1.0, 0.57),
                     **common)
    assert weak.confidence == "low" and any("does not confirm" in n for n in weak.notes)
    # the scan barely covers the view
    small = consensus(s["scene"], rig, poses, texture_zncc=[0.99] * 4, scan_support=(0.1, 0.9), **common)
    assert small.confidence == "low" and any("too little" in n for n in small.notes)


def test_use_texture_rule():
    assert not use_texture("off", True, 0.1, 1.0, 0.6)
    assert not use_texture("on", False)
    assert use_texture("on", True, 0.9, 0.0, 0.0)
    # auto: where the view's own texture is low and the scan's holds it
    assert use_texture("auto", True, 0.1, 0.8, 0.6)
    assert not use_texture("auto", True, 0.4, 0.8, 0.6)  # the view has texture: photo-consistency alone
    assert not use_texture("auto", True, 0.1, 0.2, 0.6)  # the scan is barely in view
    assert not use_texture("auto", True, 0.1, 0.8, 0.0)  # the scan's texture is flat too
    assert not use_texture("auto", True, 0.1, 0.8, 0.09)  # below the usable share
    # the full preset's lateral bare-kidney view at its initial pose (seed 0): used
    assert use_texture("auto", True, 0.199, 0.268, 0.171)
    assert not use_texture("auto", True, 0.1)  # support unknown
    with pytest.raises(InputError, match="texture"):
        use_texture("maybe", True)


def test_texture_options_refuse_bad_values():
    with pytest.raises(InputError, match="measure"):
        TextureOptions(measure="mi")
    with pytest.raises(InputError, match="window"):
        TextureOptions(window=8)
    with pytest.raises(InputError, match="texture_weight"):
        AlignOptions(texture_weight=-1.0)

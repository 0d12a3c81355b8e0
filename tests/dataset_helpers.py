"""Small synthetic SERV-CT frames and analytic stereo scenes shared by the
dataset, evaluation and baseline tests (ground truth is analytic throughout)."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates

from servct_reg.dataset import Experiment, Frame, ReferenceMaps
from servct_reg.reference import Occlusion
from servct_reg.render import SurfaceScene
from servct_reg.stereo import RectifiedStereo


def make_stereo(w=32, h=24, f=60.0, b=5.0, cx1=16.0, cx2=13.0, cy=11.5) -> RectifiedStereo:
    P1 = np.array([[f, 0, cx1, 0], [0, f, cy, 0], [0, 0, 1, 0]], dtype=float)
    P2 = np.array([[f, 0, cx2, -b * f], [0, f, cy, 0], [0, 0, 1, 0]], dtype=float)
    return RectifiedStereo.from_matrices(P1, P2, (w, h))


def random_maps(shape, rng) -> ReferenceMaps:
    """Depth 20-200 mm, disparity 1-200 px, some NaN, every occlusion code."""
    def values(lo, hi):
        v = rng.uniform(lo, hi, shape)
        v[rng.random(shape) < 0.1] = np.nan
        return v

    occ_l = rng.integers(0, 4, shape).astype(np.uint8)
    occ_r = rng.integers(0, 4, shape).astype(np.uint8)
    return ReferenceMaps(values(20, 200), values(20, 200), values(1, 200), occ_l, occ_r)


def make_frame(fid, stereo, rng, modalities=("CT",)) -> Frame:
    h, w = stereo.height, stereo.width
    return Frame(
        id=fid,
        left_bgr=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        right_bgr=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        stereo=stereo,
        references={m: random_maps((h, w), rng) for m in modalities},
    )


def small_dataset(seed=0, stereo=None):
    """Experiment_1 (frames 1, 2; CT) and Experiment_2 (frame 3; CT and RGB)."""
    rng = np.random.default_rng(seed)
    stereo = stereo or make_stereo()
    return [
        Experiment("Experiment_1", [make_frame(1, stereo, rng), make_frame(2, stereo, rng)]),
        Experiment("Experiment_2", [make_frame(3, stereo, rng, ("CT", "RGB"))]),
    ]


# -- an analytic stereo scene: a textured slanted plane, rendered by the core renderer --
def plane_scene(tilt_deg=20.0, z0=50.0, half_size=40.0):
    """The plane z = z0 + tan(tilt) * x in the left camera frame (= CT frame)."""
    xy = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=float) * half_size
    z = z0 + np.tan(np.deg2rad(tilt_deg)) * xy[:, 0]
    # wound so that the normals face the camera (into the air), as CT surfaces are
    return SurfaceScene(np.column_stack([xy, z]), np.array([[0, 2, 1], [0, 3, 2]]))


def analytic_plane_disparity(stereo, tilt_deg=20.0, z0=50.0):
    """Disparity and depth of every left pixel: Z = z0 / (1 - tan(tilt) (u - cx1) / f)."""
    w, h = stereo.image_size
    u = np.broadcast_to(np.arange(w, dtype=float)[None, :], (h, w))
    depth = z0 / (1 - np.tan(np.deg2rad(tilt_deg)) * (u - stereo.cx1) / stereo.f)
    return stereo.f * stereo.baseline / depth + stereo.doffs, depth


def analytic_plane_depth_right(stereo, tilt_deg=20.0, z0=50.0):
    """Right-camera depth: the right centre is (b, 0, 0), so in its frame the
    plane is z = z0 + tan(tilt) (x + b)."""
    w, h = stereo.image_size
    u = np.broadcast_to(np.arange(w, dtype=float)[None, :], (h, w))
    t = np.tan(np.deg2rad(tilt_deg))
    return (z0 + t * stereo.baseline) / (1 - t * (u - stereo.cx2) / stereo.f)


def render_textured_pair(stereo, scene, seed=0, half_size=40.0, texels=256, blur=1.2):
    """Left and right BGR images of the scene shaded by a band-limited random
    texture fixed to the surface (a function of the hit point's x, y)."""
    rng = np.random.default_rng(seed)
    tex = gaussian_filter(rng.random((texels, texels)), blur)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    images = []
    for cam_from_ct, K in ((np.eye(4), stereo.K1), (stereo.right_from_left, stereo.K2)):
        view = scene.render_view(cam_from_ct, K, stereo.image_size)
        pts = view.points() - cam_from_ct[:3, 3]  # camera -> CT (pure translation)
        c = (pts[..., :2] + half_size) / (2 * half_size) * (texels - 1)
        c = np.nan_to_num(c)
        g = map_coordinates(tex, [c[..., 1].ravel(), c[..., 0].ravel()], order=3, mode="nearest")
        g = np.where(view.hit, g.reshape(view.depth.shape), 0.0)
        grey = np.clip(np.rint(g * 220 + 20), 0, 255).astype(np.uint8)
        images.append(np.repeat(grey[..., None], 3, axis=2))
    return images[0], images[1]


def plane_frame(fid, stereo, tilt_deg=20.0, z0=50.0, seed=0) -> Frame:
    """A frame of the textured plane with analytic reference maps (black, or yellow
    where the corresponding pixel leaves the other image)."""
    left, right = render_textured_pair(stereo, plane_scene(tilt_deg, z0), seed=seed)
    disparity, depth = analytic_plane_disparity(stereo, tilt_deg, z0)
    depth_right = analytic_plane_depth_right(stereo, tilt_deg, z0)
    w = stereo.width
    u = np.arange(w, dtype=float)[None, :]
    occ_l = np.full(depth.shape, Occlusion.VALID, dtype=np.uint8)
    right_col = u - disparity
    occ_l[(right_col < -0.5) | (right_col >= w - 0.5)] = Occlusion.OUTSIDE
    occ_r = np.full(depth.shape, Occlusion.VALID, dtype=np.uint8)
    left_col = u + stereo.depth_to_disparity(depth_right)
    occ_r[(left_col < -0.5) | (left_col >= w - 0.5)] = Occlusion.OUTSIDE
    maps = ReferenceMaps(depth, depth_right, disparity, occ_l, occ_r)
    return Frame(fid, left, right, stereo, {"CT": maps})

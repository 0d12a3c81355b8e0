"""Overlay images of the CT surface on the stereo pair, so a person can judge a pose
(paper section 2.6, Fig. 6: blended or as lines, left and right swapped for
cross-eyed fusion).
"""

from __future__ import annotations

import numpy as np

from ..reference import depth_edges
from ..render import SurfaceScene
from ..stereo import RectifiedStereo


def _surface_shading(view) -> np.ndarray:
    """Grey headlight shading |n . ray| of a render, 0 where no surface."""
    d = view.directions / np.linalg.norm(view.directions, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore"):
        shade = np.abs(np.einsum("hwk,hwk->hw", np.nan_to_num(view.normals), d))
    shade[~view.hit] = 0.0
    return shade


def overlay_pair(scene: SurfaceScene, cam_from_ct, stereo: RectifiedStereo, left_bgr, right_bgr,
                 alpha: float = 0.35):
    """Overlays of the surface on a rectified pair for one pose.

    Parameters
    ----------
    scene : SurfaceScene
    cam_from_ct : (4, 4) array_like
        Rectified-left pose to show.
    stereo : RectifiedStereo
    left_bgr, right_bgr : (H, W, 3) uint8
    alpha : float
        Weight of the rendered surface in the blend.

    Returns
    -------
    blended, edges : (H, 2W, 3) uint8
        Side by side for cross-eyed viewing: the RIGHT image on the left and the
        LEFT image on the right (paper figures); ``blended`` mixes a shaded
        rendering of the surface into each image, ``edges`` draws its
        silhouettes and depth edges in green.
    """
    views = {
        "left": scene.render_view(cam_from_ct, stereo.K1, stereo.image_size),
        "right": scene.render_view(stereo.right_from_left @ np.asarray(cam_from_ct), stereo.K2, stereo.image_size),
    }
    images = {"left": left_bgr, "right": right_bgr}
    blended, edged = {}, {}
    for side, view in views.items():
        img = images[side].astype(np.float32)
        shade = (255 * _surface_shading(view))[..., None] * np.array([0.6, 1.0, 0.8], np.float32)
        mix = np.where(view.hit[..., None], (1 - alpha) * img + alpha * shade, img)
        blended[side] = np.clip(mix, 0, 255).astype(np.uint8)
        e = images[side].copy()
        e[depth_edges(view.depth)] = (0, 255, 0)  # both pixels of a jump: a two-pixel line
        edged[side] = e
    cross = lambda d: np.hstack([d["right"], d["left"]])  # noqa: E731 - cross-eyed order
    return cross(blended), cross(edged)

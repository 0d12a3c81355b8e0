"""Reference_RGB: the reference maps rendered from the registered scan (paper sections 2.6 and 3).

The scan surface under the frame's final pose is a second reference, independent of
the CT surface's segmentation: depth, disparity and occlusion maps rendered from it
exactly as the CT ones are (:func:`servct_reg.reference.render_reference`), with two
rules for what a partial surface cannot know by itself (docs/scan.md):

- **Holes.** Where the scan has no surface (a crevice, a specular spot, its border),
  a ray can pass through and hit scan surface further back, which is not what the
  camera saw. A hit more than ``beyond_ct_mm`` behind the CT surface's depth at that
  pixel is therefore no reference (blue), not a reference; so is scan surface under a
  layer the CT shows and the scan does not (tissue removed between the two scans).
- **Occluders the scan never saw** (the underside of an overhang, the anterior wall).
  Where the scan and the CT agree in depth (within ``beyond_ct_mm``) and the CT
  reference marks the pixel as hidden from the other camera, the RGB reference marks
  it hidden too.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..reference import Occlusion, ReferenceOptions, StereoReference, render_reference
from ..render import SurfaceScene

#: Default tolerance between the scan's and the CT's depth (mm): three or more times the
#: CT surface's own offset from the true surface (0.1-0.3 mm on the phantom) and the
#: registration's RMS (0.15-0.36 mm), and under a thin layer that the scan and the CT
#: disagree on (a 1.6 mm renal fascia present in one and removed in the other).
BEYOND_CT_MM = 1.0


def _agree(depth, ct_depth, tolerance):
    with np.errstate(invalid="ignore"):
        beyond = np.isfinite(depth) & np.isfinite(ct_depth) & (depth > ct_depth + tolerance)
        agree = np.isfinite(depth) & np.isfinite(ct_depth) & (np.abs(depth - ct_depth) <= tolerance)
    return beyond, agree


def render_reference_rgb(scan_scene: SurfaceScene, ct_reference: StereoReference, cam_from_ct, stereo,
                         options: ReferenceOptions | None = None,
                         beyond_ct_mm: float = BEYOND_CT_MM) -> StereoReference:
    """Render the RGB reference of one frame from the registered scan (paper 2.6, 3).

    Parameters
    ----------
    scan_scene : SurfaceScene
        The scan surface in CT millimetres (its vertices mapped by ``ct_from_scan``),
        triangles facing the cameras.
    ct_reference : StereoReference
        The frame's CT reference at the same pose (:func:`render_reference`).
    cam_from_ct : (4, 4) array_like
        The frame's final pose (rectified left camera from CT).
    stereo : RectifiedStereo
    options : ReferenceOptions, optional
        Visibility test, as for the CT reference.
    beyond_ct_mm : float
        A scan hit more than this behind the CT surface is no reference.

    Returns
    -------
    StereoReference
        NaN depth and disparity and :attr:`Occlusion.NO_REFERENCE` where the scan
        gives no reference.
    """
    if not 0 < beyond_ct_mm < float("inf"):
        raise InputError("beyond_ct_mm", f"must be a positive number, got {beyond_ct_mm!r}")
    if ct_reference.depth_left.shape != (stereo.height, stereo.width):
        raise InputError("ct_reference", "is not of this rig's image size")
    ref = render_reference(scan_scene, cam_from_ct, stereo, options)
    maps = {}
    for side, depth, ct_depth, codes, ct_codes in (
            ("left", ref.depth_left, ct_reference.depth_left, ref.occlusion_left, ct_reference.occlusion_left),
            ("right", ref.depth_right, ct_reference.depth_right, ref.occlusion_right, ct_reference.occlusion_right)):
        beyond, agree = _agree(depth, ct_depth, beyond_ct_mm)
        codes = codes.copy()
        hidden_by_ct = agree & (ct_codes == Occlusion.OCCLUDED) & (codes == Occlusion.VALID)
        codes[hidden_by_ct] = Occlusion.OCCLUDED
        codes[beyond] = Occlusion.NO_REFERENCE
        maps[side] = (np.where(beyond, np.nan, depth), codes)
    depth_left, occlusion_left = maps["left"]
    disparity = np.where(np.isnan(depth_left), np.nan, ref.disparity)
    return StereoReference(depth_left, maps["right"][0], disparity, occlusion_left, maps["right"][1],
                           ref.left, ref.right)

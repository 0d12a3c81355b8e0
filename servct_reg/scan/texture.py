"""The registered scan's texture seen from a camera (paper section 2.6).

Each pixel's ray is cast into the scan surface (already moved into CT
coordinates by ``ct_from_scan``); the hit triangle and its barycentric
coordinates select the colour from the scan's texture atlas (or its vertex
colours) through :meth:`~servct_reg.scan.mesh.ScanMesh.colour_at`. This is
what the scanner recorded of the tissue, lit by the scanner's own light, as the
endoscope camera would see it at that pose.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..render import SurfaceScene
from .mesh import ScanMesh


def scan_scene(scan_in_ct: ScanMesh) -> SurfaceScene:
    """The ray-casting scene of a scan already in CT coordinates (build once per frame)."""
    return SurfaceScene(scan_in_ct.vertices, scan_in_ct.triangles, source=scan_in_ct.source)


def render_texture(scan_in_ct: ScanMesh, scene_in_ct: SurfaceScene, cam_from_ct, K, image_size,
                   directions=None) -> np.ndarray:
    """Render the scan's texture into one pinhole camera.

    Parameters
    ----------
    scan_in_ct : ScanMesh
        The scan in CT coordinates (``scan.transformed(ct_from_scan)``).
    scene_in_ct : SurfaceScene
        Built from ``scan_in_ct``'s vertices and triangles (:func:`scan_scene`):
        its triangle ids index the scan's triangles.
    cam_from_ct : (4, 4) array_like
        Pose of the camera (OpenCV axes).
    K : (3, 3) array_like
        Pinhole intrinsics (ignored when ``directions`` is given).
    image_size : (int, int)
        (width, height).
    directions : (H, W, 3) array_like, optional
        Camera-frame ray directions with z = 1 (precomputed, or through distortion).

    Returns
    -------
    (H, W, 3) ndarray of float32
        RGB in [0, 1]; NaN where the ray misses the scan.

    Raises
    ------
    InputError
        When the scene was not built from this scan.
    """
    if scene_in_ct.n_triangles != scan_in_ct.n_triangles:
        raise InputError(scan_in_ct.source, f"the scene has {scene_in_ct.n_triangles} triangles, the scan "
                                            f"{scan_in_ct.n_triangles}: build it from the scan")
    # Embree's float32 hit is ample for a colour lookup (about 1e-5 mm).
    view = scene_in_ct.render_view(cam_from_ct, K, image_size, directions=directions, exact=False)
    return scan_in_ct.colour_at(view.triangle_ids, view.barycentric)

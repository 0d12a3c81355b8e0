"""The textured structured-light scan (paper sections 2.1 and 2.6, Fig. 7).

For the second sample the paper's torso was also scanned with a hand-held
structured-light scanner (Creaform Go SCAN 20), giving a textured surface mesh.
Registered to each frame's CT surface it serves twice: its texture lets the
constrained alignment grip smooth, featureless views, and the scan surface under
the frame's final pose is a second, independent reference (``Reference_RGB``).

- :mod:`.mesh`: :class:`ScanMesh`, the scan in its own frame with its texture;
- :mod:`.io`: :func:`read_scan` (textured OBJ, vertex-coloured PLY), :func:`check_scan_scale`;
- :mod:`.register`: :func:`register_scan` (global step, then robust point-to-plane ICP) and
  its :class:`ScanRegistration`; landmark pairs from Slicer markups;
- :mod:`.residuals`: the per-vertex residual as a coloured PLY and a figure;
- :mod:`.texture`: the scan's texture rendered into a camera (the alignment's texture term
  is :mod:`servct_reg.align.texture`);
- :mod:`.reference`: :func:`render_reference_rgb`, Reference_RGB with its hole rule.

docs/scan.md describes each with its measured figures.
"""

from .io import check_scan_scale, read_scan, scan_files
from .mesh import ScanMesh
from .reference import render_reference_rgb
from .register import RegistrationOptions, ScanRegistration, read_landmark_pairs, register_scan
from .residuals import residual_figure, write_residual_figure, write_residual_ply
from .texture import render_texture, scan_scene

__all__ = ["ScanMesh", "check_scan_scale", "read_scan", "scan_files", "render_reference_rgb", "RegistrationOptions",
           "ScanRegistration", "read_landmark_pairs", "register_scan", "residual_figure", "write_residual_figure",
           "write_residual_ply", "render_texture", "scan_scene"]

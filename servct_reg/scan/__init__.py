"""The textured structured-light scan (paper sections 2.1 and 2.6, Fig. 7).

For the second sample the paper's torso was also scanned with a hand-held
structured-light scanner (Creaform Go SCAN 20), giving a textured surface mesh.
Registered to each frame's CT surface it serves twice: its texture lets the
constrained alignment grip smooth, featureless views, and the scan surface under
the frame's final pose is a second, independent reference (``Reference_RGB``).

- :mod:`.mesh`: :class:`ScanMesh`, the scan in its own frame with its texture.
"""

from .mesh import ScanMesh

__all__ = ["ScanMesh"]

"""servct-reg: stereo-endoscopy validation datasets from CT, the SERV-CT way.

The method is Edwards, Psychogyios et al., "SERV-CT: A disparity dataset from CT
for validation of endoscopic 3D reconstruction" (the paper). Conventions (frames,
units, pixel centres, the rectified rig) are those of docs/conventions.md.
"""

__version__ = "0.1.0"

from .errors import InputError  # noqa: E402,F401
from .stereo import RectifiedStereo  # noqa: E402,F401

"""CT input, segmentation, surfaces and endoscope localisation (paper sections 2.3-2.4)."""

from .io import CTVolume, read_ct, write_volume  # noqa: F401
from .segment import Segmentation, SegmentationOptions, read_edits, segment  # noqa: F401
from .surface import Surface, SurfaceOptions, extract_surface, surface_from_segmentation, write_mesh  # noqa: F401
from .endoscope import EndoscopeGeometry, EndoscopeOptions, locate_endoscope, read_endoscope_json  # noqa: F401

"""The calibration-check phantom: the object, its CT with the endoscope, photos, endoscope pairs, truth."""

from .layout import default_object
from .photos import render_photos

__all__ = ["default_object", "render_photos"]

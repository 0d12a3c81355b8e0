"""The calibration-check phantom (paper 2.5): the object, its CT with the endoscope,
phone-like photos, the endoscope's stereo pair of the board, and the truth."""

from .generate import PRESETS, CheckPhantomOptions, CheckPhantomResult, generate_check_phantom
from .layout import default_object
from .photos import render_photos
from .truth import CheckTruth, load_check_truth

__all__ = ["PRESETS", "CheckPhantomOptions", "CheckPhantomResult", "CheckTruth", "default_object",
           "generate_check_phantom", "load_check_truth", "render_photos"]

"""servct-reg: stereo-endoscopy validation datasets from CT, the SERV-CT way.

The method is Edwards, Psychogyios et al., "SERV-CT: A disparity dataset from CT
for validation of endoscopic 3D reconstruction" (the paper). Conventions (frames,
units, pixel centres, the rectified rig) are those of docs/conventions.md.

The public API is the names in ``__all__`` (see docs/api.md), e.g.::

    import servct_reg as sr
    sr.build_dataset(["case.toml"], "dataset")

They are imported on first use (PEP 562), so ``import servct_reg`` and the
command line's start do not load Open3D, OpenCV or SimpleITK.
"""

import importlib

__version__ = "0.1.0"

# Where each public name lives. When a module is split or renamed, update this
# mapping only (tests/test_cli.py checks every name resolves).
_API = {
    "servct_reg.errors": ("InputError",),
    "servct_reg.outputs": ("prepare_output",),
    "servct_reg.case": ("read_case", "Case", "FrameInputs"),
    "servct_reg.pipeline": ("build_dataset", "BuildOptions", "BuildResult", "CaseResult", "build_frame",
                            "FrameResult", "ExecutionOptions", "FrameFailed"),
    "servct_reg.cache": ("StageCache", "default_cache_dir"),
    "servct_reg.report": ("write_report",),
    "servct_reg.ct.io": ("read_ct", "write_volume", "CTVolume"),
    "servct_reg.ct.segment": ("segment", "read_edits", "Segmentation", "SegmentationOptions"),
    "servct_reg.ct.surface": ("extract_surface", "surface_from_segmentation", "Surface", "SurfaceOptions"),
    "servct_reg.ct.endoscope": ("locate_endoscope", "EndoscopeGeometry", "EndoscopeOptions"),
    "servct_reg.calibration": ("calibrate_stereo", "CalibrationOptions", "StereoCalibration", "find_image_pairs"),
    "servct_reg.rectify": ("rectify_pair", "rectify_image"),
    "servct_reg.stereo": ("RectifiedStereo",),
    "servct_reg.markups": ("Marks", "read_marks", "write_marks"),
    "servct_reg.align.optimise": ("AlignOptions",),
    "servct_reg.align.consensus": ("ConsensusOptions",),
    "servct_reg.uncertainty": ("reference_uncertainty", "UncertaintyOptions", "Uncertainty"),
    "servct_reg.reference": ("render_reference", "ReferenceOptions", "StereoReference", "Occlusion"),
    "servct_reg.dataset": ("read_dataset", "write_dataset", "index_dataset", "Experiment", "Frame",
                           "ReferenceMaps"),
    "servct_reg.baselines": ("compute_disparity", "write_baseline", "SGBMOptions"),
    "servct_reg.evaluate": ("evaluate_dataset", "Evaluation"),
    "servct_reg.scan": ("ScanMesh", "read_scan", "register_scan", "RegistrationOptions", "ScanRegistration",
                        "render_reference_rgb"),
    "servct_reg.align.texture": ("TextureOptions",),
}

_LOCATION = {name: module for module, names in _API.items() for name in names}

__all__ = ["__version__", *_LOCATION]


def __getattr__(name):
    module = _LOCATION.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))

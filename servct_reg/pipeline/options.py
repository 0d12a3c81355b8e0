"""What ``servct-reg build`` can be told: :class:`BuildOptions`, checked when made."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from .. import optioncheck as check
from ..align.consensus import ConsensusOptions
from ..align.optimise import AlignOptions
from ..align.texture import TextureOptions
from ..baselines import METHODS
from ..case import Case
from ..ct.endoscope import EndoscopeOptions
from ..ct.segment import SegmentationOptions
from ..ct.surface import SurfaceOptions
from ..dataset import NAMINGS
from ..errors import InputError
from ..pinhole import MAX_OFFSET_MM, read_pinhole_offset
from ..pose import PoseBounds
from ..reference import ReferenceOptions
from ..scan.reference import BEYOND_CT_MM
from ..scan.register import RegistrationOptions
from ..uncertainty import UncertaintyOptions

_NESTED = {"segmentation": SegmentationOptions, "surface": SurfaceOptions, "endoscope": EndoscopeOptions,
           "bounds": PoseBounds, "align": AlignOptions, "consensus": ConsensusOptions,
           "reference": ReferenceOptions, "registration": RegistrationOptions, "texture_options": TextureOptions,
           "uncertainty": UncertaintyOptions}


@dataclass(frozen=True)
class BuildOptions:
    """Everything ``servct-reg build`` can be told, with the paper's defaults.

    Every value is checked when the options are made (an impossible one raises
    :class:`~servct_reg.errors.InputError` naming it), so a bad setting is
    refused before any CT is read.
    """

    segmentation: SegmentationOptions = field(default_factory=SegmentationOptions)
    surface: SurfaceOptions = field(default_factory=SurfaceOptions)
    endoscope: EndoscopeOptions = field(default_factory=EndoscopeOptions)
    bounds: PoseBounds = field(default_factory=PoseBounds)
    align: AlignOptions = field(default_factory=AlignOptions)
    consensus: ConsensusOptions = field(default_factory=ConsensusOptions)
    uncertainty: UncertaintyOptions = field(default_factory=UncertaintyOptions)
    reference: ReferenceOptions = field(default_factory=ReferenceOptions)
    estimates: tuple = ("sgbm", "quasidense")  # independent disparities for the Bad3 outlier rule (one or more)
    alignment: str = "auto"  # "auto" (multi-start), "manual" (the case's file), or "both" pooled
    camera_centre: str = "tip"  # "tip": pinholes symmetric about the measured tip; "marks": the paper's clicked point
    # The measured depth of the pinholes behind the tip face (the "tip" rule's axial shift, mm;
    # docs/alignment.md): None keeps the shift's origin at the tip face; a case's
    # ``pinhole_offset`` file fills it in (:func:`case_options`). "start": the alignment's
    # shift is searched about it; "hold": the shift is held there.
    pinhole_offset_mm: float | None = None
    pinhole_offset_mode: str = "start"
    surface_level_hu: float | None = None  # iso-level of the surface; None: the tissue threshold (paper)
    naming: str = "reference"
    overlays: bool = True
    # The case's textured scan (docs/scan.md): its registration to each frame's CT surface,
    # whether its texture joins the alignment ("auto": where the view itself lacks texture and
    # the scan's texture holds it), and Reference_RGB's hole rule.
    registration: RegistrationOptions = field(default_factory=RegistrationOptions)
    texture: str = "auto"
    texture_options: TextureOptions = field(default_factory=TextureOptions)
    rgb_beyond_ct_mm: float = BEYOND_CT_MM
    # The confident mask beside the uncertainty maps (docs/dataset.md; paper 2.7 and 3): the
    # black pixels with a reference whose disparity std over the inlier alignments is defined
    # and at most this many px (inclusive). None writes no mask.
    confident_max_std_px: float | None = 1.0

    def __post_init__(self):
        for name, cls in _NESTED.items():
            check.instance(name, getattr(self, name), cls)
        check.choice("alignment", self.alignment, ("auto", "manual", "both"))
        check.choice("camera_centre", self.camera_centre, ("tip", "marks"))
        check.choice("pinhole_offset_mode", self.pinhole_offset_mode, ("start", "hold"))
        if self.pinhole_offset_mm is not None:
            check.number("pinhole_offset_mm", self.pinhole_offset_mm, -MAX_OFFSET_MM, MAX_OFFSET_MM)
            if self.camera_centre != "tip":
                raise InputError("pinhole_offset_mm", "is counted from the measured tip face and applies only with "
                                                      "camera_centre 'tip'")
        check.choice("naming", self.naming, tuple(NAMINGS))
        check.choice("texture", self.texture, ("auto", "on", "off"))
        check.number("rgb_beyond_ct_mm", self.rgb_beyond_ct_mm, 0, strict=True)
        self._check_estimates()
        if self.surface_level_hu is not None:
            check.number("surface_level_hu", self.surface_level_hu)
        if self.confident_max_std_px is not None:
            check.number("confident_max_std_px", self.confident_max_std_px, 0, strict=True)
        if not isinstance(self.overlays, bool):
            raise InputError("overlays", f"must be True or False, got {self.overlays!r}")

    def _check_estimates(self):
        # Paper 2.7: alignments are rejected by their Bad3 against the independent
        # estimates, and a frame no estimate confirms is low-confidence. With none,
        # neither rule could run and every frame would pass unchecked, so an empty
        # tuple is refused rather than read as "skip the rule". A list is stored as
        # a tuple (the options stay hashable and compare equal).
        if not isinstance(self.estimates, (tuple, list)):
            raise InputError("estimates", f"must be a tuple of method names, got {self.estimates!r}")
        names = tuple(self.estimates)
        if not names:
            raise InputError("estimates", "must name at least one independent estimate (the Bad3 outlier rule, "
                                          f"paper section 2.7, needs one): among {', '.join(METHODS)}")
        unknown = [m for m in names if not isinstance(m, str) or m not in METHODS]
        if unknown:
            raise InputError("estimates", f"must be among {', '.join(METHODS)}, got {unknown}")
        twice = sorted({m for m in names if names.count(m) > 1})
        if twice:
            raise InputError("estimates", f"names {', '.join(twice)} more than once")
        object.__setattr__(self, "estimates", names)


def case_options(case: Case, options: BuildOptions) -> BuildOptions:
    """``options`` with what the case file says about its endoscope (scope angle,
    shaft diameter, the measured pinhole offset) filled in where the options leave it open.

    Raises
    ------
    InputError
        The case names a pinhole offset but the options use the "marks" camera-centre
        rule (the offset is counted from the measured tip face, which that rule does
        not use); or the options hold the shift at a pinhole offset that neither they
        nor the case give.
    """
    endo = options.endoscope
    if endo.scope_angle_deg is None and case.scope_angle_deg is not None:
        endo = replace(endo, scope_angle_deg=case.scope_angle_deg)
    if endo.shaft_diameter_mm is None and case.endoscope_diameter_mm is not None:
        endo = replace(endo, shaft_diameter_mm=case.endoscope_diameter_mm)
    offset = options.pinhole_offset_mm
    if case.pinhole_offset is not None:
        if options.camera_centre != "tip":
            raise InputError(case.path, f"pinhole_offset {case.pinhole_offset.name} is the depth of the pinholes "
                                        "behind the measured tip face; it applies only with camera_centre 'tip', "
                                        f"not {options.camera_centre!r} (which keeps the clicked left-camera mark)")
        if offset is None:
            offset = read_pinhole_offset(case.pinhole_offset).offset_mm
    if options.pinhole_offset_mode == "hold" and offset is None:
        raise InputError(case.path, "holding the shift at the pinhole offset needs one: the case names no "
                                    "pinhole_offset file")
    return replace(options, endoscope=endo, pinhole_offset_mm=offset)

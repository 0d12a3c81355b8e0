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
from ..pose import PoseBounds
from ..reference import ReferenceOptions
from ..scan.reference import BEYOND_CT_MM
from ..scan.register import RegistrationOptions

_NESTED = {"segmentation": SegmentationOptions, "surface": SurfaceOptions, "endoscope": EndoscopeOptions,
           "bounds": PoseBounds, "align": AlignOptions, "consensus": ConsensusOptions,
           "reference": ReferenceOptions, "registration": RegistrationOptions, "texture_options": TextureOptions}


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
    reference: ReferenceOptions = field(default_factory=ReferenceOptions)
    estimates: tuple = ("sgbm", "quasidense")  # independent disparities for the Bad3 outlier rule (one or more)
    alignment: str = "auto"  # "auto" (multi-start), "manual" (the case's file), or "both" pooled
    camera_centre: str = "tip"  # "tip": pinholes symmetric about the measured tip; "marks": the paper's clicked point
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

    def __post_init__(self):
        for name, cls in _NESTED.items():
            check.instance(name, getattr(self, name), cls)
        check.choice("alignment", self.alignment, ("auto", "manual", "both"))
        check.choice("camera_centre", self.camera_centre, ("tip", "marks"))
        check.choice("naming", self.naming, tuple(NAMINGS))
        check.choice("texture", self.texture, ("auto", "on", "off"))
        check.number("rgb_beyond_ct_mm", self.rgb_beyond_ct_mm, 0, strict=True)
        self._check_estimates()
        if self.surface_level_hu is not None:
            check.number("surface_level_hu", self.surface_level_hu)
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
    shaft diameter) filled in where the options leave it open."""
    endo = options.endoscope
    if endo.scope_angle_deg is None and case.scope_angle_deg is not None:
        endo = replace(endo, scope_angle_deg=case.scope_angle_deg)
    if endo.shaft_diameter_mm is None and case.endoscope_diameter_mm is not None:
        endo = replace(endo, shaft_diameter_mm=case.endoscope_diameter_mm)
    return replace(options, endoscope=endo)

"""Every options class the build uses refuses an impossible value when it is made,
naming the option (before any CT is read or frame built)."""

from dataclasses import replace

import pytest

from servct_reg.align.consensus import ConsensusOptions
from servct_reg.align.optimise import AlignOptions
from servct_reg.align.photo import PhotoOptions
from servct_reg.align.refine import RefineOptions
from servct_reg.baselines import QuasiDenseOptions, SGBMOptions
from servct_reg.ct.endoscope import EndoscopeOptions
from servct_reg.ct.segment import SegmentationOptions
from servct_reg.ct.surface import SurfaceOptions
from servct_reg.errors import InputError
from servct_reg.pipeline import BuildOptions
from servct_reg.pose import PoseBounds
from servct_reg.reference import ReferenceOptions

NAN, INF = float("nan"), float("inf")

# (class, field, an impossible value): one per field that can be wrong.
BAD = [
    (ConsensusOptions, "bad3_outlier_pct", -1.0),
    (ConsensusOptions, "bad3_outlier_pct", 120.0),
    (ConsensusOptions, "cost_margin", -0.01),
    (ConsensusOptions, "max_spread_px", -1),
    (ConsensusOptions, "max_spread_px", NAN),
    (ConsensusOptions, "min_texture_fraction", 1.5),
    (ConsensusOptions, "min_inliers", 0),
    (ConsensusOptions, "min_inliers", 2.5),
    (AlignOptions, "n_starts", 0),
    (AlignOptions, "levels", (3, -1, 1)),
    (AlignOptions, "steps", (24.0, 0.0, 3.0)),
    (AlignOptions, "max_evals", (160, 0, 90)),
    (AlignOptions, "refine_levels", (1.5, 0)),
    (AlignOptions, "start_spread_deg", -2.0),
    (AlignOptions, "start_spread_mm", INF),
    (AlignOptions, "seed", -1),
    (AlignOptions, "photo", "default"),
    (AlignOptions, "refine", None),
    (PhotoOptions, "window", 8),
    (PhotoOptions, "window", 1),
    (PhotoOptions, "saturation", 300),
    (PhotoOptions, "whiteness", -0.1),
    (PhotoOptions, "min_texture", -1.0),
    (RefineOptions, "iterations", -1),
    (RefineOptions, "huber", 0.0),
    (RefineOptions, "derivative_px", -0.3),
    (RefineOptions, "tolerance_px", NAN),
    (PoseBounds, "rotation_deg", 0.0),
    (PoseBounds, "rotation_deg", INF),
    (PoseBounds, "shift_mm", -1.0),
    (SegmentationOptions, "tissue_threshold_hu", NAN),
    (SegmentationOptions, "endoscope_threshold_hu", -800.0),  # below the tissue threshold
    (SegmentationOptions, "endoscope_margin_mm", -2.0),
    (SurfaceOptions, "step_size", 3),
    (SurfaceOptions, "target_triangles", 0),
    (SurfaceOptions, "min_piece_diameter_mm", -5.0),
    (EndoscopeOptions, "surface_level_hu", NAN),
    (EndoscopeOptions, "tip_near_mm", (1.0, 2.0)),
    (EndoscopeOptions, "tip_near_mm", (1.0, NAN, 2.0)),
    (EndoscopeOptions, "scope_angle_deg", -30.0),
    (EndoscopeOptions, "scope_angle_deg", 90.0),
    (EndoscopeOptions, "tissue_search_mm", 0.0),
    (EndoscopeOptions, "shaft_diameter_mm", -12.0),
    (ReferenceOptions, "visibility", "raycast"),
    (ReferenceOptions, "ray_tolerance_mm", 0.0),
    (ReferenceOptions, "depth_tolerance_mm", -0.5),
    (SGBMOptions, "num_disparities", 100),
    (SGBMOptions, "block_size", 4),
    (SGBMOptions, "mode", "fast"),
    (SGBMOptions, "uniqueness_ratio", -5),
    (SGBMOptions, "speckle_window", -1),
    (SGBMOptions, "speckle_range", 1.5),
    (SGBMOptions, "disp12_max_diff", -2),
    (QuasiDenseOptions, "max_row_offset", -1),
    (QuasiDenseOptions, "correlation_threshold", 1.5),
    (QuasiDenseOptions, "correlation_window", 0),
    (QuasiDenseOptions, "lk_template_size", 2),
    (QuasiDenseOptions, "lk_pyramid_levels", -1),
    (BuildOptions, "naming", "bogus"),
    (BuildOptions, "alignment", "automatic"),
    (BuildOptions, "camera_centre", "pupil"),
    (BuildOptions, "estimates", ("sgbm", "hsm")),
    (BuildOptions, "estimates", "sgbm"),  # a string, not a tuple of names
    (BuildOptions, "estimates", ()),  # no independent estimate: the Bad3 rule could not run
    (BuildOptions, "estimates", []),
    (BuildOptions, "estimates", ("sgbm", "sgbm")),
    (BuildOptions, "estimates", (["sgbm"],)),  # not a name (and unhashable)
    (BuildOptions, "surface_level_hu", NAN),
    (BuildOptions, "overlays", "no"),
    (BuildOptions, "confident_max_std_px", 0.0),  # None (not 0) writes no mask
    (BuildOptions, "confident_max_std_px", NAN),
    (BuildOptions, "segmentation", SurfaceOptions()),
    (BuildOptions, "surface", None),
    (BuildOptions, "endoscope", {}),
    (BuildOptions, "bounds", (20, 10)),
    (BuildOptions, "align", ConsensusOptions()),
    (BuildOptions, "consensus", AlignOptions()),
    (BuildOptions, "reference", "exact"),
]


@pytest.mark.parametrize("cls, name, value", BAD, ids=[f"{c.__name__}.{n}={v!r}" for c, n, v in BAD])
def test_impossible_values_are_refused_when_made(cls, name, value):
    with pytest.raises(InputError) as info:
        cls(**{name: value})
    # The error names the option (one line).
    assert str(info.value).startswith(f"{name}:") or f" {name} " in f" {info.value} ", str(info.value)
    assert "\n" not in str(info.value)
    # dataclasses.replace re-checks too: an option cannot be made bad after the fact.
    with pytest.raises(InputError):
        replace(cls(), **{name: value})


@pytest.mark.parametrize("cls", sorted({c for c, _, _ in BAD}, key=lambda c: c.__name__))
def test_defaults_and_boundary_values_are_accepted(cls):
    cls()


def test_boundary_values_are_accepted():
    ConsensusOptions(bad3_outlier_pct=0, cost_margin=0, max_spread_px=0, min_texture_fraction=1, min_inliers=1)
    AlignOptions(n_starts=1, levels=(), steps=(), max_evals=(), refine_levels=(0,), start_spread_deg=0)
    EndoscopeOptions(scope_angle_deg=0, tip_near_mm=(1, 2, 3), shaft_diameter_mm=12)
    PoseBounds(rotation_deg=180, shift_mm=0)
    BuildOptions(naming="ground_truth", estimates=("sgbm",), surface_level_hu=-500)


def test_estimates_are_stored_as_a_tuple():
    options = BuildOptions(estimates=["quasidense", "sgbm"])
    assert options.estimates == ("quasidense", "sgbm") and isinstance(options.estimates, tuple)
    assert options == BuildOptions(estimates=("quasidense", "sgbm"))
    hash(options.estimates)
    assert replace(options, estimates=["sgbm"]).estimates == ("sgbm",)


@pytest.mark.parametrize("field, value", [("frames", 0), ("preset", "bogus"), ("starts", 0), ("seed", -1),
                                          ("frames", 1.5)])
def test_demo_options_are_checked_when_made(field, value):
    from servct_reg.demo import DemoOptions

    with pytest.raises(InputError, match=field):
        DemoOptions(**{field: value})


def test_demo_refuses_bad_options_before_making_a_phantom(tmp_path, monkeypatch, capsys):
    import servct_reg.demo as demo
    from servct_reg import cli

    def no_phantom(*args, **kwargs):
        raise AssertionError("a phantom was generated before the options were checked")

    monkeypatch.setattr(demo, "generate_phantom", no_phantom)
    assert cli.main(["demo", "--out", str(tmp_path / "d"), "--starts", "0"]) == 2
    assert "starts" in capsys.readouterr().err

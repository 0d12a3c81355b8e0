"""``servct-reg segment``: outputs, their geometry, and bad input. Ground truth: analytic scene."""

import json

import numpy as np
import pytest
import SimpleITK as sitk
import trimesh

import ct_synthetic as S
from servct_reg.cli import main
from servct_reg.ct.endoscope import read_endoscope_json
from servct_reg.markups import Marks, read_marks, write_marks

SHAPE = (60, 80, 96)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    d = tmp_path_factory.mktemp("case")
    c = S.centre_of(SHAPE)
    axis = S.DIRECTION @ np.array([0.5, -0.3, 0.8])
    axis /= np.linalg.norm(axis)
    scope = S.Scope(back=c - 50 * axis, axis=axis, length=50.0, radius=3.0, bevel_deg=30.0)
    tissue = (lambda p: S.sphere_sdf(p, c + 20 * axis, 8.0), S.TISSUE)
    ct = S.ct_volume(S.volume(SHAPE, [(scope.sdf, S.METAL), tissue], sigma=0.5, noise_hu=10))
    sitk.WriteImage(ct.to_sitk(), str(d / "ct.nrrd"))
    return d, ct, scope


def test_segment_writes_masks_surface_and_endoscope(case, tmp_path, capsys):
    d, ct, scope = case
    out = tmp_path / "seg"
    assert main(["segment", str(d / "ct.nrrd"), "--out", str(out), "--propose-marks", "4.0"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["endoscope.json", "endoscope.nii.gz", "proposed_marks.mrk.json", "segmentation.json",
                     "surface.ply", "tissue.nii.gz"]  # fmt: skip
    for name in ("tissue.nii.gz", "endoscope.nii.gz"):
        img = sitk.ReadImage(str(out / name))
        assert img.GetSize() == ct.size
        np.testing.assert_allclose(img.GetDirection(), ct.direction.ravel(), atol=1e-6)
        np.testing.assert_allclose(img.GetOrigin(), ct.origin, atol=1e-4)
    g = read_endoscope_json(out / "endoscope.json")
    assert np.linalg.norm(g.tip_face_centre - scope.face_centre) < 0.25 * S.SPACING.min()
    mesh = trimesh.load(out / "surface.ply", process=False)
    r = np.linalg.norm(mesh.vertices - (scope.face_centre + 20 * scope.axis), axis=1)  # the tissue ball
    assert np.abs(r - 8.0).mean() < 0.1 * S.SPACING.min()  # the true surface: the half-maximum edge
    report = json.loads((out / "segmentation.json").read_text(encoding="utf-8"))  # strict JSON (no NaN)
    assert report["surface"]["triangles"] == len(mesh.faces)
    assert report["segmentation"]["endoscope_voxels"] == int(sitk.GetArrayFromImage(
        sitk.ReadImage(str(out / "endoscope.nii.gz"))).sum())  # fmt: skip
    marks = read_marks(out / "proposed_marks.mrk.json")
    assert np.linalg.norm(marks.right_camera - marks.left_camera) == pytest.approx(4.0)
    # An existing output is refused, with one line and exit status 2.
    assert main(["segment", str(d / "ct.nrrd"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already exists" in err


def test_marks_outside_or_missing_endoscope_fail_cleanly(case, tmp_path, capsys):
    d, ct, scope = case
    far = Marks(scope.face_centre, scope.face_centre + [4.0, 0, 0], scope.face_centre + [0, 0, 500.0])
    write_marks(tmp_path / "far.mrk.json", far)
    out = tmp_path / "seg"
    assert main(["segment", str(d / "ct.nrrd"), "--out", str(out), "--marks", str(tmp_path / "far.mrk.json")]) == 2
    assert "target" in capsys.readouterr().err and not out.exists()
    air = ct.with_array(np.clip(ct.array, None, 100))
    sitk.WriteImage(air.to_sitk(), str(tmp_path / "noscope.nrrd"))
    assert main(["segment", str(tmp_path / "noscope.nrrd"), "--out", str(out)]) == 2
    assert "endoscope threshold" in capsys.readouterr().err and not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_same_inputs_give_the_same_bytes(case, tmp_path):
    d, _, _ = case
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        assert main(["segment", str(d / "ct.nrrd"), "--out", str(out)]) == 0
    for f in sorted(outs[0].iterdir()):
        assert f.read_bytes() == (outs[1] / f.name).read_bytes(), f.name


def test_segment_uses_the_left_mark_as_the_tip_hint(case, tmp_path):
    # The same CT stage as the build (servct_reg.pipeline.ct_stage): with marks, the
    # left camera mark decides the tip end.
    d, ct, scope = case
    across = np.cross(scope.axis, [1.0, 0, 0])
    across *= 2.0 / np.linalg.norm(across)  # 2 mm from the axis, on the face
    marks = Marks(scope.face_centre - across, scope.face_centre + across, scope.face_centre + 20 * scope.axis)
    write_marks(tmp_path / "marks.mrk.json", marks)
    out = tmp_path / "seg"
    assert main(["segment", str(d / "ct.nrrd"), "--out", str(out), "--marks", str(tmp_path / "marks.mrk.json")]) == 0
    g = read_endoscope_json(out / "endoscope.json")
    assert g.tip_rule == "hint"
    assert np.linalg.norm(g.tip_face_centre - scope.face_centre) < 0.25 * S.SPACING.min()
    report = json.loads((out / "segmentation.json").read_text(encoding="utf-8"))
    assert report["marks"]["left_axis_mm"] == pytest.approx(2.0, abs=0.3)


def test_segment_defaults_are_the_options_defaults(capsys):
    # Unset arguments keep the library's defaults, and the help text quotes them.
    from servct_reg.cli import build_parser
    from servct_reg.commands import segment as command
    from servct_reg.ct.endoscope import EndoscopeOptions
    from servct_reg.ct.segment import SegmentationOptions
    from servct_reg.ct.surface import SurfaceOptions

    args = build_parser().parse_args(["segment", "ct.nii.gz", "--out", "o"])
    options = command.options_from_args(args)
    assert options == {"segmentation": SegmentationOptions(), "surface": SurfaceOptions(),
                       "endoscope": EndoscopeOptions()}
    with pytest.raises(SystemExit):
        build_parser().parse_args(["segment", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    seg, surf = SegmentationOptions(), SurfaceOptions()
    for quoted in (f"(default {seg.tissue_threshold_hu:g})", f"(default {seg.endoscope_threshold_hu:g})",
                   f"(default {seg.endoscope_margin_mm:g})", f"default {surf.target_triangles})",
                   f"(default {surf.step_size})"):
        assert quoted in text, quoted

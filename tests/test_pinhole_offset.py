"""The measured pinhole offset in the build (paper 2.5): its file, the case key that names it,
the "marks" rule refusing it, and the alignment's shift started at it or held there."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from servct_reg import frames
from servct_reg.align.optimise import AlignOptions, align_once
from servct_reg.align.photo import build_pyramid
from servct_reg.case import read_case
from servct_reg.errors import InputError
from servct_reg.pinhole import pinhole_offset_document, read_pinhole_offset
from servct_reg.pipeline import BuildOptions, case_options
from servct_reg.pipeline.geometry import tip_pose
from test_alignment import textured  # noqa: F401, F811 - the fixture
from test_case import _case


def _offset_file(path, offset=3.1, **extra):
    doc = {**pinhole_offset_document(offset, 0.05), **extra}
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path


# --------------------------------------------------------------------------
# The file
# --------------------------------------------------------------------------


def test_the_file_reads(tmp_path):
    offset = read_pinhole_offset(_offset_file(tmp_path / "p.json", 3.1, provenance="test"))
    assert (offset.offset_mm, offset.std_mm, offset.rule) == (3.1, 0.05, "tip")
    (tmp_path / "bare.json").write_text('{"pinhole_offset_mm": 2}')
    assert read_pinhole_offset(tmp_path / "bare.json").std_mm is None


@pytest.mark.parametrize("content, problem", [
    ('{"pinhole_offset_std_mm": 0.1}', "needs pinhole_offset_mm"),
    ('[3.0]', "needs pinhole_offset_mm"),
    ('{"pinhole_offset_mm": "3"}', "must be a number"),
    ('{"pinhole_offset_mm": NaN}', "must be a number"),
    ('{"pinhole_offset_mm": 35}', "within"),
    ('{"pinhole_offset_mm": 3, "pinhole_offset_std_mm": -1}', "non-negative"),
    ('{"pinhole_offset_mm": 3, "rule": "marks"}', "rule must be 'tip'"),
    ('{"pinhole_offset_mm": 3,', "not valid JSON"),
])
def test_a_bad_file_is_refused_naming_it(tmp_path, content, problem):
    path = tmp_path / "p.json"
    path.write_text(content)
    with pytest.raises(InputError, match=problem) as err:
        read_pinhole_offset(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


# --------------------------------------------------------------------------
# The case key and the options
# --------------------------------------------------------------------------


def test_the_case_names_the_file(tmp_path):
    _offset_file(tmp_path / "pinhole.json", 3.4)
    path, _ = _case(tmp_path, top='pinhole_offset = "pinhole.json"')
    case = read_case(path)
    assert case.pinhole_offset == (tmp_path / "pinhole.json").resolve()
    assert case_options(case, BuildOptions()).pinhole_offset_mm == 3.4
    # options that say it themselves win, as for the case's other endoscope keys
    assert case_options(case, BuildOptions(pinhole_offset_mm=2.0)).pinhole_offset_mm == 2.0
    (tmp_path / "plain").mkdir()
    plain = read_case(_case(tmp_path / "plain")[0])
    assert plain.pinhole_offset is None and case_options(plain, BuildOptions()).pinhole_offset_mm is None


def test_a_missing_or_bad_file_is_refused_when_the_case_is_read(tmp_path):
    path, _ = _case(tmp_path, top='pinhole_offset = "nowhere.json"')
    with pytest.raises(InputError, match="pinhole_offset file not found: nowhere.json"):
        read_case(path)
    (tmp_path / "bad.json").write_text('{"pinhole_offset_mm": 3, "rule": "marks"}')
    path, _ = _case(tmp_path, top='pinhole_offset = "bad.json"')
    with pytest.raises(InputError, match="bad.json: rule must be 'tip'"):
        read_case(path)


def test_the_key_belongs_to_the_top_level(tmp_path):
    _offset_file(tmp_path / "pinhole.json")
    path, lines = _case(tmp_path, frame2='pinhole_offset = "pinhole.json"')
    with pytest.raises(InputError, match=r"unknown key 'pinhole_offset' in \[\[frames\]\] #2"):
        read_case(path)


def test_the_marks_rule_refuses_an_offset_with_the_reason(tmp_path):
    _offset_file(tmp_path / "pinhole.json")
    case = read_case(_case(tmp_path, top='pinhole_offset = "pinhole.json"')[0])
    with pytest.raises(InputError, match="behind the measured tip face.*only with camera_centre 'tip'") as err:
        case_options(case, BuildOptions(camera_centre="marks"))
    assert str(case.path) in str(err.value) and "pinhole.json" in str(err.value)
    with pytest.raises(InputError, match="pinhole_offset_mm"):
        BuildOptions(camera_centre="marks", pinhole_offset_mm=3.0)


def test_holding_needs_an_offset(tmp_path):
    case = read_case(_case(tmp_path)[0])
    with pytest.raises(InputError, match="names no pinhole_offset file"):
        case_options(case, BuildOptions(pinhole_offset_mode="hold"))
    with pytest.raises(InputError, match="pinhole_offset_mode"):
        BuildOptions(pinhole_offset_mode="fixed")


def test_the_build_flag():
    from servct_reg.cli import build_parser
    from servct_reg.commands import build

    def options(*extra):
        return build.options_from_args(build_parser().parse_args(["build", "c.toml", "--out", "o", *extra]))

    assert options().pinhole_offset_mode == "start"
    assert options("--pinhole-offset", "hold").pinhole_offset_mode == "hold"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["build", "c.toml", "--out", "o", "--pinhole-offset", "fixed"])


# --------------------------------------------------------------------------
# The constrained pose: the shift counted from the offset, started there or held
# --------------------------------------------------------------------------

SHIFT_MM = 3.0  # the true depth of the pinholes behind the tip face


@pytest.fixture(scope="module")
def scope_scene(textured):  # noqa: F811 - test_alignment's fixture
    """The analytic textured terrain (test_alignment's) seen through a 30 degree scope
    whose pinholes sit SHIFT_MM behind its tip face."""
    scene, rig, truth, left, right, _ = textured
    x, y, v = truth[:3, :3]
    axis = np.cos(np.radians(30)) * v - np.sin(np.radians(30)) * y
    tip = frames.camera_centre(truth) + 0.5 * rig.baseline * x + SHIFT_MM * axis
    endoscope = SimpleNamespace(tip_face_centre=tip, axis=axis)
    initial = frames.rigid(Rotation.from_rotvec(np.radians([0.8, -0.6, 1.0])).as_matrix() @ truth[:3, :3],
                           np.zeros(3))
    options = AlignOptions(levels=(2,), steps=(8.0,), max_evals=(60,), refine_levels=(1,))
    pyramid = build_pyramid(left, right, rig, (2, 1), options.photo)
    return SimpleNamespace(scene=scene, rig=rig, truth=truth, endoscope=endoscope, initial=initial,
                           options=options, pyramid=pyramid)


def _along_shaft_error(s, cam_from_ct):
    return float((frames.camera_centre(cam_from_ct) - frames.camera_centre(s.truth)) @ s.endoscope.axis)


def test_tip_pose_counts_the_shift_from_the_offset(scope_scene):
    s = scope_scene
    plain = tip_pose(s.initial, s.endoscope, s.rig.baseline, BuildOptions())
    started = tip_pose(s.initial, s.endoscope, s.rig.baseline, BuildOptions(pinhole_offset_mm=SHIFT_MM))
    held = tip_pose(s.initial, s.endoscope, s.rig.baseline,
                    BuildOptions(pinhole_offset_mm=SHIFT_MM, pinhole_offset_mode="hold"))
    for pose in (started, held):  # zero shift is the offset: the true pinhole (the rotation aside)
        assert np.allclose(pose.cam_from_ct([0, 0, 0, 0]), plain.cam_from_ct([0, 0, 0, SHIFT_MM]), atol=1e-12)
    assert np.allclose(frames.camera_centre(plain.cam_from_ct(np.r_[Rotation.from_matrix(
        s.truth[:3, :3] @ s.initial[:3, :3].T).as_rotvec(), SHIFT_MM])), frames.camera_centre(s.truth))
    assert started.lower_upper()[1][3] == plain.lower_upper()[1][3] == 10.0
    assert held.lower_upper()[0][3] == held.lower_upper()[1][3] == 0.0


def test_the_alignment_starts_at_the_offset_or_holds_it(scope_scene):
    s = scope_scene
    wrong = SHIFT_MM + 1.0  # an offset 1 mm too deep
    started = tip_pose(s.initial, s.endoscope, s.rig.baseline, BuildOptions(pinhole_offset_mm=wrong))
    held = tip_pose(s.initial, s.endoscope, s.rig.baseline,
                    BuildOptions(pinhole_offset_mm=wrong, pinhole_offset_mode="hold"))
    free = align_once(s.scene, s.pyramid, started, np.zeros(4), s.options)
    kept = align_once(s.scene, s.pyramid, held, np.r_[0.0, 0.0, 0.0, 0.7], s.options)  # start clipped to 0
    # started there, the search moves the shift back to the truth; held, it stays 1 mm deep
    assert abs(_along_shaft_error(s, free.cam_from_ct)) < 0.1
    assert free.params[3] == pytest.approx(-1.0, abs=0.15)  # measured -0.94 (the rotation moves the anchor)
    assert kept.params[3] == 0.0 and abs(held.params(kept.cam_from_ct)[3]) < 1e-9
    assert _along_shaft_error(s, kept.cam_from_ct) == pytest.approx(-1.0, abs=0.1)

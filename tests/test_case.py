"""Reading case.toml (docs/case-format.md): unknown keys and values outside the documented set are refused."""

import pytest

from servct_reg.case import parse_board, read_case
from servct_reg.errors import InputError

FILES = ("calib.json", "scan.obj", "ct1.nii.gz", "ct2.nii.gz", "l1.png", "r1.png", "l2.png", "r2.png",
         "marks.mrk.json", "edits.nii.gz")


def _case(tmp_path, top="", calibration='file = "calib.json"', scan='mesh = "scan.obj"', frame2=""):
    for name in FILES:
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "boards").mkdir(exist_ok=True)
    text = f"""# a case
name = "Experiment_1"
experiment = 1
{top}
[calibration]
{calibration}

[scan]
{scan}

[[frames]]
id = 1
ct = "ct1.nii.gz"
left = "l1.png"
right = "r1.png"

[[frames]]
id = 2
ct = "ct2.nii.gz"
left = "l2.png"
right = "r2.png"
marks = "marks.mrk.json"
{frame2}
"""
    path = tmp_path / "case.toml"
    path.write_text(text, encoding="utf-8")
    return path, text.splitlines()


def _line(lines, start):
    return next(i for i, ln in enumerate(lines, 1) if ln.startswith(start))


def _refused(path):
    with pytest.raises(InputError) as err:
        read_case(path)
    assert "\n" not in str(err.value)
    return str(err.value)


def test_a_valid_case_reads(tmp_path):
    path, _ = _case(tmp_path, top="scope_angle_deg = 30\nendoscope_diameter_mm = 12",
                    frame2='segmentation_edits = "edits.nii.gz"\nimages = "rectified"')
    case = read_case(path)
    assert case.scope_angle_deg == 30.0 and case.endoscope_diameter_mm == 12.0
    assert case.scan == tmp_path / "scan.obj" and case.calibration.file == tmp_path / "calib.json"
    assert [f.id for f in case.frames] == [1, 2]
    assert case.frames[1].segmentation_edits == tmp_path / "edits.nii.gz" and case.frames[1].images == "rectified"


def test_misspelled_frame_key_is_refused_with_line_table_and_hint(tmp_path):
    # Unchecked, the misspelled key would drop the hand edits without a word.
    path, lines = _case(tmp_path, frame2='segmentation_edit = "edits.nii.gz"')
    message = _refused(path)
    line = _line(lines, "segmentation_edit ")
    assert message == (f"{path}:{line}: unknown key 'segmentation_edit' in [[frames]] #2; "
                       "did you mean segmentation_edits?")


def test_misspelled_top_level_key_is_refused(tmp_path):
    path, lines = _case(tmp_path, top="scope_angel_deg = 30")
    message = _refused(path)
    assert message == (f"{path}:{_line(lines, 'scope_angel_deg')}: unknown key 'scope_angel_deg' in the top level; "
                       "did you mean scope_angle_deg?")


@pytest.mark.parametrize("where, kwargs, key, table, hint", [
    ("calibration", dict(calibration='file = "calib.json"\nsquares_mm = 2'), "squares_mm", "[calibration]",
     "did you mean square_mm?"),
    ("scan", dict(scan='mesh = "scan.obj"\ntexture = "t.png"'), "texture", "[scan]", "known keys: mesh, landmarks"),
    ("frame", dict(frame2='manual_alignment = "a.json"'), "manual_alignment", "[[frames]] #2",
     "did you mean manual_alignments?"),
])
def test_unknown_keys_in_every_table(tmp_path, where, kwargs, key, table, hint):
    path, lines = _case(tmp_path, **kwargs)
    message = _refused(path)
    assert message == f"{path}:{_line(lines, key)}: unknown key {key!r} in {table}; {hint}"


def test_the_same_key_in_another_table_is_not_mistaken(tmp_path):
    # "mesh" is known in [scan]; misplaced in a frame its line is the frame's, not [scan]'s.
    path, lines = _case(tmp_path, frame2='mesh = "scan.obj"')
    message = _refused(path)
    frame_line = max(i for i, ln in enumerate(lines, 1) if ln.startswith("mesh"))
    assert message.startswith(f"{path}:{frame_line}: unknown key 'mesh' in [[frames]] #2")


def test_unknown_table_and_inline_table_keys_are_found(tmp_path):
    path, lines = _case(tmp_path, top='[scna]\nmesh = "scan.obj"')
    assert _refused(path).startswith(f"{path}:{_line(lines, '[scna]')}: unknown key 'scna' in the top level")
    path, _ = _case(tmp_path)
    text = path.read_text().replace('[calibration]\nfile = "calib.json"',
                                    'calibration = {file = "calib.json", fiel = 1}')
    path.write_text(text)
    line = _line(text.splitlines(), "calibration = {")
    assert _refused(path) == f"{path}:{line}: unknown key 'fiel' in [calibration]; did you mean file?"


@pytest.mark.parametrize("value", ["45", "0", "89", "30.5"])
def test_documented_scope_angles_are_accepted(tmp_path, value):
    # ct/endoscope.py supports any bevel in [0, 89]: 0 forces the face normal onto the axis.
    path, _ = _case(tmp_path, top=f"scope_angle_deg = {value}")
    assert read_case(path).scope_angle_deg == float(value)


@pytest.mark.parametrize("table, text, words", [
    # Values outside the documented set.
    ("top", "scope_angle_deg = 90", "scope_angle_deg must be a number from 0 to 89 degrees, got 90"),
    ("top", "scope_angle_deg = -5", "scope_angle_deg must be a number from 0 to 89"),
    ("top", 'scope_angle_deg = "30"', "scope_angle_deg must be a number"),
    ("top", "scope_angle_deg = true", "scope_angle_deg must be a number"),
    ("top", "scope_angle_deg = nan", "scope_angle_deg must be a number"),
    ("top", "endoscope_diameter_mm = 0", "endoscope_diameter_mm must be a positive number"),
    ("top", "endoscope_diameter_mm = inf", "endoscope_diameter_mm must be a positive number"),
    # [calibration]: one documented form.
    ("calibration", 'file = "calib.json"\nchessboard_dir = "boards"', "file or chessboard_dir, not both"),
    ("calibration", 'file = "calib.json"\nboard = "9x6"', "board apply only with chessboard_dir"),
    ("calibration", 'chessboard_dir = "boards"\nboard = "9x6"', "needs board and square_mm"),
    ("calibration", 'chessboard_dir = "boards"\nboard = "9x6"\nsquare_mm = -1', "square_mm must be a positive number"),
    ("calibration", 'chessboard_dir = "boards"\nboard = "2x6"\nsquare_mm = 2.5', "board must be COLSxROWS"),
])
def test_values_outside_the_documented_forms_are_refused_naming_the_case(tmp_path, table, text, words):
    path, _ = _case(tmp_path, **{table: text})
    message = _refused(path)
    assert words in message and str(path) in message


def test_experiment_and_frame_id_must_be_positive_integers_not_bools(tmp_path):
    path, _ = _case(tmp_path)
    text = path.read_text()
    path.write_text(text.replace("experiment = 1", "experiment = true"))
    assert "experiment must be a positive integer" in _refused(path)
    path.write_text(text.replace("id = 1\n", "id = true\n"))
    assert "[[frames]] #1: id must be a positive integer" in _refused(path)


def test_scan_table_needs_an_existing_mesh(tmp_path):
    path, _ = _case(tmp_path, scan="")
    assert "[scan] must be a table with mesh" in _refused(path)
    path, _ = _case(tmp_path, scan='mesh = "missing.obj"')
    assert "scan mesh not found: missing.obj" in _refused(path)


def test_parse_board():
    assert parse_board("9x6") == (9, 6) and parse_board(" 11 X 8 ") == (11, 8)
    for bad in ("9y6", "2x6", "9x", 96, None):
        with pytest.raises(InputError, match=r"^--board: board must be COLSxROWS"):
            parse_board(bad, "--board")


def test_scan_landmarks_are_read_with_their_table(tmp_path):
    """The [scan] landmarks (picked on the scan) and a frame's scan_landmarks (the same labels
    in its CT) are paths like the others; a frame's without the scan's is refused."""
    from servct_reg.case import read_case

    for name in ("scan.obj", "lm_scan.mrk.json", "lm_ct.mrk.json", "ct.nii.gz", "l.png", "r.png", "cal.json"):
        (tmp_path / name).write_text("x")
    frame = 'id = 1\nct = "ct.nii.gz"\nleft = "l.png"\nright = "r.png"\nscan_landmarks = "lm_ct.mrk.json"\n'
    text = ('name = "Experiment_2"\n[calibration]\nfile = "cal.json"\n[scan]\nmesh = "scan.obj"\n'
            'landmarks = "lm_scan.mrk.json"\n[[frames]]\n' + frame)
    (tmp_path / "case.toml").write_text(text)
    case = read_case(tmp_path / "case.toml")
    assert case.scan_landmarks == tmp_path / "lm_scan.mrk.json"
    assert case.frames[0].scan_landmarks == tmp_path / "lm_ct.mrk.json"
    (tmp_path / "case.toml").write_text(text.replace('landmarks = "lm_scan.mrk.json"\n', ""))
    with pytest.raises(InputError, match="scan_landmarks needs \\[scan\\] landmarks"):
        read_case(tmp_path / "case.toml")

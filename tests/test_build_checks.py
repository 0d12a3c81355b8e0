"""``build_dataset`` checks every frame's inputs, then the calibration, before any CT
work: a bad file in the LAST frame is reported without a CT read or a calibration
computed. Ground truth: the phantom's case files, with one of them broken."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import ct_synthetic as S
from servct_reg import pipeline
from servct_reg.cli import main
from servct_reg.errors import InputError
from servct_reg.pipeline import BuildOptions, build_dataset

KEYS = ("ct", "left", "right", "marks", "segmentation_edits", "manual_alignments")


def _case(tmp_path, phantom, last: dict) -> str:
    """A two-frame case of the phantom's frame 1 twice; the second frame's files
    replaced by ``last`` (key -> path)."""
    f = phantom.case.frames[0]
    files = {k: getattr(f, k) for k in KEYS}
    lines = ['name = "Experiment_1"', "scope_angle_deg = 30.0", "[calibration]",
             f'chessboard_dir = "{phantom.case.calibration.chessboard_dir}"', 'board = "9x6"', "square_mm = 2.5"]
    for fid, frame_files in ((1, files), (2, {**files, **last})):
        lines += ["[[frames]]", f"id = {fid}", 'images = "raw"']
        lines += [f'{k} = "{p}"' for k, p in frame_files.items()]
    path = tmp_path / "case.toml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return str(path)


@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if the build reads a CT or computes a calibration."""
    def forbidden(*args, **kwargs):
        raise AssertionError("work started before the inputs were checked")
    monkeypatch.setattr(pipeline.geometry, "read_ct", forbidden)
    monkeypatch.setattr(pipeline.run, "load_calibration", forbidden)


def _broken(tmp_path, phantom, kind):
    """A broken copy of one of frame 1's files: (case key, path, expected message)."""
    f = phantom.case.frames[0]
    if kind == "marks":
        p = tmp_path / "marks.mrk.json"
        p.write_text('{"markups": [', encoding="utf-8")
        return "marks", p, "JSON"
    if kind == "marks missing a label":
        p = tmp_path / "marks.mrk.json"
        p.write_text(json.dumps({"left_camera": [0, 0, 0], "right_camera": [4, 0, 0]}), encoding="utf-8")
        return "marks", p, "missing mark"
    if kind == "right image size":
        p = tmp_path / "right.png"
        image = cv2.imread(str(f.right))
        cv2.imwrite(str(p), image[:-2])
        return "right", p, "but the left image"
    if kind == "left image not a PNG":
        p = tmp_path / "left.png"
        p.write_bytes(b"GIF89a" + bytes(100))
        return "left", p, "not a PNG"
    if kind == "grey left image":
        p = tmp_path / "left.png"
        cv2.imwrite(str(p), np.zeros((8, 8), np.uint8))
        return "left", p, "8-bit 3-channel"
    if kind == "truncated edits":
        p = tmp_path / "edits.nii.gz"
        data = f.segmentation_edits.read_bytes()
        p.write_bytes(data[: len(data) // 2])
        return "segmentation_edits", p, ""
    if kind == "manual alignments":
        p = tmp_path / "alignments.json"
        p.write_text(json.dumps({"alignments": [{"rotation_deg": [1, 2]}]}), encoding="utf-8")
        return "manual_alignments", p, "alignment #1"
    raise ValueError(kind)


KINDS = ["marks", "marks missing a label", "right image size", "left image not a PNG", "grey left image",
         "truncated edits", "manual alignments"]


@pytest.mark.parametrize("kind", KINDS)
def test_a_bad_file_in_the_last_frame_is_reported_before_any_work(kind, phantom_expt1, tmp_path, no_work):
    key, path, message = _broken(tmp_path, phantom_expt1, kind)
    case = _case(tmp_path, phantom_expt1, {key: path})
    # A bad file the case names is refused whatever the alignment mode (the manual
    # alignments too under the default automatic alignment, which does not use them).
    for options in (BuildOptions(), BuildOptions(alignment="both")):
        with pytest.raises(InputError) as info:
            build_dataset(case, tmp_path / "out", options)
        assert str(info.value).startswith(str(path)), str(info.value)
        assert message in str(info.value) and "\n" not in str(info.value)
        assert not (tmp_path / "out").exists()


def test_mixed_image_sizes_across_frames_are_refused_before_any_work(phantom_expt1, tmp_path, no_work):
    f = phantom_expt1.case.frames[0]
    for side in ("left", "right"):
        cv2.imwrite(str(tmp_path / f"{side}.png"), cv2.imread(str(getattr(f, side)))[:, :-4])
    case = _case(tmp_path, phantom_expt1, {"left": tmp_path / "left.png", "right": tmp_path / "right.png"})
    mismatch = r"left.png: image is \d+x\d+ but frame 1's left.png is \d+x\d+ \(one calibration"
    with pytest.raises(InputError, match=mismatch):
        build_dataset(case, tmp_path / "out")


@pytest.mark.parametrize("how", ["minus8", "half"])
def test_a_dicom_ct_with_a_cut_slice_in_the_last_frame_is_reported_before_any_work(phantom_expt1, tmp_path, no_work,
                                                                                   how):
    folder = tmp_path / "dicom"
    folder.mkdir()
    S.write_dicom_series(folder, np.random.default_rng(0).integers(-1000, 1500, (6, 64, 64)).astype(np.int16))
    victim = folder / "003.dcm"
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2] if how == "half" else data[:-8])
    case = _case(tmp_path, phantom_expt1, {"ct": folder})
    with pytest.raises(InputError) as info:
        build_dataset(case, tmp_path / "out")
    assert str(info.value).startswith(f"{victim}: unreadable DICOM file"), str(info.value)
    assert not (tmp_path / "out").exists()


def test_edits_of_another_size_than_a_dicom_ct_are_refused_before_any_work(phantom_expt1, tmp_path, no_work):
    folder = tmp_path / "dicom"
    folder.mkdir()
    S.write_dicom_series(folder, np.full((6, 16, 24), -1000, np.int16))  # 24 x 16 x 6 voxels
    edits = phantom_expt1.case.frames[0].segmentation_edits
    case = _case(tmp_path, phantom_expt1, {"ct": folder})
    with pytest.raises(InputError) as info:
        build_dataset(case, tmp_path / "out")
    assert str(info.value).startswith(f"{edits}: label map is "), str(info.value)
    assert str(info.value).endswith("but the CT dicom is (24, 16, 6)"), str(info.value)


def test_manual_alignments_asked_for_but_not_listed(phantom_expt1, tmp_path, no_work):
    case = _case(tmp_path, phantom_expt1, {})
    text = (tmp_path / "case.toml").read_text(encoding="utf-8")
    last = text.rindex("manual_alignments")
    (tmp_path / "case.toml").write_text(text[:last] + text[last:].split("\n", 1)[1], encoding="utf-8")
    with pytest.raises(InputError) as err:
        build_dataset(case, tmp_path / "out", BuildOptions(alignment="manual"))
    where = f"{Path(case).resolve()} [[frames]] id 2"  # the case file and the frame, as the case file names it
    assert str(err.value).startswith(f"{where}: manual alignment asked for"), str(err.value)


def test_an_output_inside_an_input_is_refused_before_any_work(phantom_expt1, tmp_path, capsys, no_work):
    case = _case(tmp_path, phantom_expt1, {})
    chessboards = phantom_expt1.case.calibration.chessboard_dir
    before = sorted(p.name for p in chessboards.iterdir())
    assert main(["build", case, "--out", str(chessboards / "dataset"), "--force"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "input" in err
    assert sorted(p.name for p in chessboards.iterdir()) == before



def test_images_of_another_size_than_the_calibration_are_refused_before_any_ct(phantom_expt1, tmp_path,
                                                                                 monkeypatch):
    calibration = pipeline.load_calibration(phantom_expt1.case)
    calibration.write_json(tmp_path / "calibration.json")
    doc = json.loads((tmp_path / "calibration.json").read_text(encoding="utf-8"))
    w, h = doc["image_size"]["data"]
    doc["image_size"]["data"] = [w + 8, h]  # a calibration of another camera mode
    (tmp_path / "calibration.json").write_text(json.dumps(doc), encoding="utf-8")
    case = _case(tmp_path, phantom_expt1, {})
    text = (tmp_path / "case.toml").read_text(encoding="utf-8")
    start, end = text.index("chessboard_dir"), text.index("[[frames]]")
    (tmp_path / "case.toml").write_text(text[:start] + 'file = "calibration.json"\n' + text[end:], encoding="utf-8")

    def forbidden(*args, **kwargs):
        raise AssertionError("a CT was read before the images were checked against the calibration")
    monkeypatch.setattr(pipeline.geometry, "read_ct", forbidden)
    with pytest.raises(InputError, match=rf"left.png: image is {w}x{h} but the calibration is for {w + 8}x{h}"):
        build_dataset(case, tmp_path / "out")


def test_an_impossible_option_is_refused_before_any_work(phantom_expt1, tmp_path, capsys, no_work):
    case = _case(tmp_path, phantom_expt1, {})
    assert main(["build", case, "--out", str(tmp_path / "out"), "--starts", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "n_starts: must be >= 1" in err
    assert not (tmp_path / "out").exists()


def test_scan_landmark_pairs_are_read_and_checked_before_any_work(phantom_expt2, tmp_path, no_work):
    """Landmarks picked on the scan and on the frame's CT (ground truth: the phantom's
    ct_from_scan maps the scan's picks to the CT's)."""
    from servct_reg import frames
    from servct_reg.case import read_case
    from servct_reg.markups import write_mrk_json
    from servct_reg.pipeline import scan_landmark_pairs
    from servct_reg.scan.io import read_scan

    case, truth = phantom_expt2.case, phantom_expt2.truth
    scan = read_scan(case.scan)
    picks = {f"L{k}": scan.vertices[i] for k, i in enumerate(np.linspace(0, scan.n_vertices - 1, 4).astype(int))}
    ct_from_scan = truth.frames[0].ct_from_scan
    write_mrk_json(tmp_path / "on_scan.mrk.json", picks)
    write_mrk_json(tmp_path / "on_ct.mrk.json", {k: frames.apply(ct_from_scan, p) for k, p in picks.items()})
    f = case.frames[0]
    cal = case.calibration
    lines = ['name = "Experiment_2"', "[calibration]", f'chessboard_dir = "{cal.chessboard_dir}"', 'board = "9x6"',
             "square_mm = 2.5", "[scan]", f'mesh = "{case.scan}"', f'landmarks = "{tmp_path / "on_scan.mrk.json"}"',
             "[[frames]]", f"id = {f.id}", 'images = "raw"', f'ct = "{f.ct}"', f'left = "{f.left}"',
             f'right = "{f.right}"', f'marks = "{f.marks}"', f'scan_landmarks = "{tmp_path / "on_ct.mrk.json"}"']
    (tmp_path / "case.toml").write_text("\n".join(lines) + "\n", encoding="utf-8")
    lm_case = read_case(tmp_path / "case.toml")
    scan_points, ct_points = scan_landmark_pairs(lm_case, lm_case.frames[0])
    np.testing.assert_allclose(frames.apply(ct_from_scan, scan_points), ct_points, atol=1e-3)

    # a label picked on the CT only: refused before any CT or calibration work
    write_mrk_json(tmp_path / "on_ct.mrk.json", {**{k: frames.apply(ct_from_scan, p) for k, p in picks.items()},
                                                 "extra": [0.0, 0.0, 0.0]}, force=True)
    with pytest.raises(InputError, match="extra"):
        build_dataset(tmp_path / "case.toml", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def _scan_case(tmp_path, phantom, mesh, scan_landmarks=None) -> Path:
    """The phantom's one-frame Experiment 2 case with its [scan] mesh replaced."""
    case, f = phantom.case, phantom.case.frames[0]
    lines = ['name = "Experiment_2"', "[calibration]", f'chessboard_dir = "{case.calibration.chessboard_dir}"',
             'board = "9x6"', "square_mm = 2.5", "[scan]", f'mesh = "{mesh}"']
    if scan_landmarks is not None:
        lines.append(f'landmarks = "{scan_landmarks}"')
    lines += ["[[frames]]", f"id = {f.id}", 'images = "raw"', f'ct = "{f.ct}"', f'left = "{f.left}"',
              f'right = "{f.right}"', f'marks = "{f.marks}"']
    path = tmp_path / "case.toml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def test_a_scan_in_metres_is_refused_before_any_work(phantom_expt2, tmp_path, no_work):
    """The phantom's vertex-coloured scan written in metres: refused against the CT volume's
    header, before any CT is read or calibration computed."""
    import trimesh

    mesh = trimesh.load(phantom_expt2.case.scan.with_suffix(".ply"), process=False)
    mesh.vertices = mesh.vertices / 1000.0
    mesh.export(tmp_path / "scan_m.ply")
    with pytest.raises(InputError, match=r"scan_m\.ply.*the CT volume ct\.nii\.gz .*metres\? scale by 1000"):
        build_dataset(_scan_case(tmp_path, phantom_expt2, tmp_path / "scan_m.ply"), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_scan_landmarks_no_frame_pairs_are_warned_about(phantom_expt2, tmp_path, no_work, caplog):
    from servct_reg.markups import write_mrk_json

    write_mrk_json(tmp_path / "on_scan.mrk.json", {"a": [0, 0, 0], "b": [1, 0, 0], "c": [0, 1, 0]})
    case = _scan_case(tmp_path, phantom_expt2, phantom_expt2.case.scan, tmp_path / "on_scan.mrk.json")
    with caplog.at_level("WARNING"), pytest.raises(AssertionError, match="work started"):
        build_dataset(case, tmp_path / "out")  # the warning comes with the checks, before the work
    assert any("on_scan.mrk.json are not used" in r.getMessage() for r in caplog.records)

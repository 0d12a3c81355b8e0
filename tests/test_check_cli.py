"""The ``calibration-check`` command line end to end (docs/calibration_check.md).

Bad input at the tool's boundary (a missing photo folder, an unknown key with its line,
a refused output place, a CT without beads, a pair without the board): one line naming
the file and the problem, exit status 2, nothing written. Then the whole check on the
small-preset phantom (the shared fixture ``check_phantom``), run twice: the same
``report.json`` and figures byte for byte, and its figures against the phantom's truth.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibration_check.check_file import format_check, read_check
from calibration_check.cli import main
from calibration_check.run import STAGES

ROOT = Path(__file__).resolve().parents[1]


def _minimal(folder: Path, **changes) -> Path:
    """A CHECK.toml whose every named file exists (content unread until the check runs)."""
    for name in ("ct.nii.gz", "marks.mrk.json", "calib.json", "photos/IMG_0001.jpg", "endoscope/left.png",
                 "endoscope/right.png"):
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(b"")
    doc = {"name": "check", "experiment": 1, "ct": "ct.nii.gz", "photos": "photos", "marks": "marks.mrk.json",
           "calibration": {"file": "calib.json"},
           "endoscope": {"left": "endoscope/left.png", "right": "endoscope/right.png"},
           "board": {"corners": "9x6", "square_mm": 10.0},
           "beads": [{"name": n, "rgb": rgb, "diameter_mm": 4.0}
                     for n, rgb in (("red", [220, 40, 40]), ("green", [40, 200, 60]), ("blue", [40, 70, 220]))]}
    doc.update(changes)
    path = folder / "check.toml"
    path.write_text(format_check(doc), encoding="utf-8")
    return path


def _refused(capsys, argv, *expected):
    """Run the CLI; assert exit 2 and one stderr line holding every ``expected`` text."""
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("calibration-check: error: "), err
    for text in expected:
        assert text in err[0], err[0]
    return err[0]


def test_check_file_round_trip(tmp_path):
    spec = read_check(_minimal(tmp_path))
    assert spec.object.board == (9, 6) and spec.object.square_mm == 10.0
    assert spec.object.bead_names == ["red", "green", "blue"] and spec.n_beads == 3
    assert spec.photo_files == [tmp_path / "photos" / "IMG_0001.jpg"]
    assert np.isnan(spec.object.bead_centres()).all()  # unknown until the photos measure them


def test_missing_photo_folder(tmp_path, capsys):
    check = _minimal(tmp_path, photos="no_such_folder")
    _refused(capsys, ["run", check, "--out", tmp_path / "out"], str(check), "photo folder not found: no_such_folder")
    assert not (tmp_path / "out").exists()


def test_unknown_key_names_its_line_and_the_closest_key(tmp_path, capsys):
    check = _minimal(tmp_path)
    text = check.read_text().replace("diameter_mm = 4.0", "diametre_mm = 4.0", 2)
    check.write_text(text)
    line = text.splitlines().index("diametre_mm = 4.0") + 1
    _refused(capsys, ["run", check, "--out", tmp_path / "out"], f"{check}:{line}:", "'diametre_mm'",
             "[[beads]] #1", "did you mean diameter_mm?")
    text = check.read_text().replace("[board]\n", "[board]\nsquares_mm = 3\n")
    check.write_text(text)
    line = text.splitlines().index("squares_mm = 3") + 1
    _refused(capsys, ["run", check, "--out", tmp_path / "out"], f"{check}:{line}:", "[board]", "square_mm")


def test_too_few_beads_listed(tmp_path, capsys):
    check = _minimal(tmp_path, beads=[{"name": "red", "rgb": [200, 0, 0], "diameter_mm": 4.0}])
    _refused(capsys, ["run", check, "--out", tmp_path / "out"], str(check), "at least 3")


def test_output_refused_before_any_work(tmp_path, capsys):
    check = _minimal(tmp_path)  # its CT is empty: any work would fail on it, not on the output
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    _refused(capsys, ["run", check, "--out", out], str(out), "already exists (use --force")
    assert (out / "keep.txt").read_text() == "mine"
    _refused(capsys, ["run", check, "--out", tmp_path / "photos" / "out", "--force"], "inside the input folder")


def test_a_square_size_the_ct_contradicts(tmp_path):
    from types import SimpleNamespace

    from calibration_check.run import check_square_size
    from servct_reg.errors import InputError

    spec = read_check(_minimal(tmp_path))  # square_mm 10
    check_square_size(SimpleNamespace(similarity_scale=1.015), spec)  # within 2 %: a measurement's noise
    with pytest.raises(InputError, match=r"check.toml: square_mm 10 contradicts the CT.*square_mm = 9.46"):
        check_square_size(SimpleNamespace(similarity_scale=0.946), spec)


def test_help_loads_no_library():
    code = ("import sys; from calibration_check.cli import build_parser; build_parser().format_help(); "
            "print(sorted(m for m in ('cv2', 'numpy', 'pycolmap', 'SimpleITK') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"


# -- on the phantom -------------------------------------------------------------------------------

def _copy_check(check_phantom, tmp_path) -> Path:
    """The phantom's check folder copied (photos linked: they are only read)."""
    src = check_phantom.root / "check"
    dst = tmp_path / "check"
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("photos"))
    os.symlink(src / "photos", dst / "photos")
    return dst


def test_ct_without_beads(check_phantom, tmp_path, capsys):
    from servct_reg.ct.io import read_ct, write_volume

    folder = _copy_check(check_phantom, tmp_path)
    ct = read_ct(folder / "ct.nii.gz")
    # Each bead (and its streaks' core) replaced by air: the board, posts and endoscope stay.
    zyx = np.stack(np.meshgrid(*[np.arange(n) for n in ct.shape], indexing="ij"), axis=-1).reshape(-1, 3)
    lps = ct.zyx_to_physical(zyx)
    gone = np.zeros(len(lps), bool)
    for centre in check_phantom.truth.bead_centres_ct:
        gone |= np.linalg.norm(lps - centre, axis=1) < 2.0 + 2.0
    array = np.where(gone.reshape(ct.shape), -1000, ct.array).astype(ct.array.dtype)
    (folder / "ct.nii.gz").unlink()
    write_volume(array, ct, folder / "ct.nii.gz")
    out = tmp_path / "out"
    line = _refused(capsys, ["run", folder / "check.toml", "--out", out], "ct.nii.gz")
    assert "bead" in line and "photos" not in line  # refused at the CT, before COLMAP ran
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]  # no temporaries left


def test_board_not_in_the_endoscope_pair(check_phantom, tmp_path, capsys):
    import cv2

    folder = _copy_check(check_phantom, tmp_path)
    left = cv2.imread(str(folder / "endoscope" / "left.png"))
    cv2.imwrite(str(folder / "endoscope" / "left.png"), np.full_like(left, 128))
    out = tmp_path / "out"
    _refused(capsys, ["run", folder / "check.toml", "--out", out], "left.png", "chessboard")
    assert not out.exists()


@pytest.fixture(scope="module")
def checked(check_phantom, tmp_path_factory):
    """The whole check through the command line, once per module: (output folder, stdout)."""
    out = tmp_path_factory.mktemp("check_cli") / "out"
    import contextlib
    import io

    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["run", str(check_phantom.spec.path), "--out", str(out)]) == 0
    return out, printed.getvalue()


def test_check_end_to_end_near_the_truth(check_phantom, checked):
    from calibration_check.cli import truth_errors

    out, printed = checked
    assert "pinhole offset" in printed and "photos registered" in printed
    assert {p.name for p in out.iterdir()} == {"report.json", "report.md", "figures", "pinhole_offset.json",
                                              "timings.json"}
    assert sorted(p.name for p in (out / "figures").iterdir()) == ["fig5a_model.png", "fig5b_ct.png",
                                                                  "fig5c_endoscope.png"]
    summary = json.loads((out / "report.json").read_text())
    errors = truth_errors(summary, check_phantom.truth)
    photo, reg, endo = summary["photogrammetry"], summary["registration"], summary["endoscope"]
    # The targets on the phantom (docs/calibration_check.md, "Measured on the phantom").
    assert photo["n_registered"] >= 0.9 * photo["n_photos"]
    assert errors["beads_in_photos_mm"]["max"] <= 0.2
    assert reg["fre_mm"] <= 0.3
    assert summary["chessboard_to_ct_plane_mm"]["rms"] <= 0.2
    assert errors["corners_mapped_to_ct_mm"]["rms"] <= 0.2
    assert abs(errors["pinhole_offset_mm"]["error"]) <= 0.2
    assert endo["rms_after_mm"] <= 0.2 < endo["rms_before_mm"]
    # The offset file a case.toml names reads back through servct_reg's own reader.
    from servct_reg.pinhole import read_pinhole_offset

    assert read_pinhole_offset(out / "pinhole_offset.json").offset_mm == pytest.approx(
        endo["pinhole_offset_mm"], abs=1e-4)
    timings = json.loads((out / "timings.json").read_text())
    assert list(timings["stages"]) == list(STAGES)
    assert sum(timings["stages"].values()) <= timings["total_seconds"] + 0.1
    report_md = (out / "report.md").read_text()
    for figure in ("figures/fig5a_model.png", "figures/fig5b_ct.png", "figures/fig5c_endoscope.png"):
        assert f"]({figure})" in report_md


def test_same_inputs_same_bytes(check_phantom, checked, tmp_path):
    """A second run, COLMAP included (single-threaded), writes the same bytes but for the times."""
    from calibration_check.run import run_check

    out, _ = checked
    again = run_check(check_phantom.spec, tmp_path / "again").out
    for name in ("report.json", "pinhole_offset.json", "figures/fig5a_model.png", "figures/fig5b_ct.png",
                 "figures/fig5c_endoscope.png"):
        assert (out / name).read_bytes() == (again / name).read_bytes(), name

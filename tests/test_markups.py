"""Marks from 3D Slicer markups and plain JSON (paper 2.4). Ground truth: analytic (known LPS
points written by hand in each file format and coordinate system)."""

import json

import numpy as np
import pytest

import ct_synthetic as S
from servct_reg.markups import Marks, read_marks, read_points, write_marks, write_mrk_json
from servct_reg.errors import InputError

LPS = {
    "left_camera": np.array([-12.5, 40.25, 101.0]),
    "right_camera": np.array([-7.0, 40.5, 101.5]),
    "target": np.array([-9.0, 10.0, 140.0]),
}


def ras(p):
    return [-p[0], -p[1], p[2]]


def slicer_json(system, points):
    """As Slicer 5 writes a point list (abridged, but every key we read)."""
    return {
        "@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/"
        "Schema/markups-schema-v1.0.3.json#",
        "markups": [
            {
                "type": "Fiducial",
                "coordinateSystem": system,
                "coordinateUnits": "mm",
                "locked": False,
                "labelFormat": "%N-%d",
                "controlPoints": [
                    {"id": str(i + 1), "label": label, "description": "", "associatedNodeID": "",
                     "position": list(p), "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
                     "selected": True, "locked": False, "visibility": True, "positionStatus": "defined"}
                    for i, (label, p) in enumerate(points.items())
                ],  # fmt: skip
                "measurements": [],
                "display": {"visibility": True, "opacity": 1.0},
            }
        ],
    }


def check(marks):
    for name, p in LPS.items():
        np.testing.assert_allclose(getattr(marks, name), p, atol=1e-12)


@pytest.mark.parametrize("system", ["LPS", "RAS"])
def test_mrk_json_in_lps_or_ras_gives_the_same_lps_points(tmp_path, system):
    points = {k: (v if system == "LPS" else ras(v)) for k, v in LPS.items()}
    path = tmp_path / "marks.mrk.json"
    path.write_text(json.dumps(slicer_json(system, points)), encoding="utf-8")
    check(read_marks(path))


@pytest.mark.parametrize(
    "header, convert",
    [
        ("# CoordinateSystem = LPS\n", False),
        ("# CoordinateSystem = RAS\n", True),
        ("# CoordinateSystem = 1\n", False),  # old numeric code for LPS
        ("# CoordinateSystem = 0\n", True),  # old numeric code for RAS
        ("", True),  # no header line at all: old files are RAS
    ],
)
def test_fcsv_coordinate_system_header(tmp_path, header, convert):
    lines = ["# Markups fiducial file version = 4.11\n", header,
             "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"]  # fmt: skip
    for i, (label, p) in enumerate(LPS.items()):
        q = ras(p) if convert else p
        lines.append(f"vtkMRMLMarkupsFiducialNode_{i},{q[0]},{q[1]},{q[2]},0,0,0,1,1,1,0,{label},,\n")
    path = tmp_path / "marks.fcsv"
    path.write_text("".join(lines), encoding="utf-8")
    check(read_marks(path))


def test_fcsv_columns_line_sets_the_order(tmp_path):
    lines = ["# CoordinateSystem = LPS\n", "# columns = label,z,y,x\n"]
    lines += [f'"{label}",{p[2]},{p[1]},{p[0]}\n' for label, p in LPS.items()]
    path = tmp_path / "reordered.fcsv"
    path.write_text("".join(lines), encoding="utf-8")
    check(read_marks(path))


def test_plain_json_and_label_spelling(tmp_path):
    path = tmp_path / "marks.json"
    path.write_text(json.dumps({"Left camera": list(LPS["left_camera"]), "right-camera": list(LPS["right_camera"]),
                                "TARGET": list(LPS["target"])}))  # fmt: skip
    check(read_marks(path))
    path.write_text(json.dumps({"coordinate_system": "RAS", **{k: ras(v) for k, v in LPS.items()}}), encoding="utf-8")
    check(read_marks(path))


@pytest.mark.parametrize("system", ["LPS", "RAS"])
def test_written_marks_read_back_and_declare_their_system(tmp_path, system):
    marks = Marks(**LPS, source="test")
    path = write_marks(tmp_path / "marks.mrk.json", marks, coordinate_system=system)
    doc = json.loads(path.read_text(encoding="utf-8"))
    assert doc["markups"][0]["coordinateSystem"] == system
    labels = [cp["label"] for cp in doc["markups"][0]["controlPoints"]]
    assert labels == ["left_camera", "right_camera", "target"]
    stored = doc["markups"][0]["controlPoints"][0]["position"]
    np.testing.assert_allclose(stored, LPS["left_camera"] if system == "LPS" else ras(LPS["left_camera"]))
    check(read_marks(path))
    with pytest.raises(InputError, match="exists"):
        write_marks(path, marks)


def test_missing_duplicate_and_undefined_marks_are_named(tmp_path):
    two = {k: v for k, v in LPS.items() if k != "target"}
    path = tmp_path / "two.mrk.json"
    path.write_text(json.dumps(slicer_json("LPS", two)), encoding="utf-8")
    with pytest.raises(InputError) as err:
        read_marks(path)
    assert str(err.value) == f"{path}: missing mark(s) target (labels found: left_camera, right_camera)"
    doc = slicer_json("LPS", LPS)
    doc["markups"][0]["controlPoints"][2]["positionStatus"] = "undefined"
    path.write_text(json.dumps(doc), encoding="utf-8")
    with pytest.raises(InputError, match="missing mark"):
        read_marks(path)
    doc = slicer_json("LPS", LPS)
    doc["markups"][0]["controlPoints"][1]["label"] = "left_camera"
    path.write_text(json.dumps(doc), encoding="utf-8")
    with pytest.raises(InputError, match="more than once"):
        read_marks(path)
    doc = slicer_json("IJK", LPS)
    path.write_text(json.dumps(doc), encoding="utf-8")
    with pytest.raises(InputError, match="coordinate system"):
        read_marks(path)
    (tmp_path / "bad.json").write_text("{not json", encoding="utf-8")
    with pytest.raises(InputError, match="JSON"):
        read_marks(tmp_path / "bad.json")
    with pytest.raises(InputError, match="no such file"):
        read_marks(tmp_path / "none.mrk.json")


def test_micrometre_units_and_extra_points(tmp_path):
    doc = slicer_json("LPS", {**{k: list(v * 1000) for k, v in LPS.items()}, "F-4": [1.0, 2.0, 3.0]})
    doc["markups"][0]["coordinateUnits"] = "um"
    path = tmp_path / "um.mrk.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    check(read_marks(path))
    assert set(read_points(path)) == {"left_camera", "right_camera", "target", "f_4"}
    write_mrk_json(tmp_path / "any.mrk.json", {"bead_1": [1.0, 2.0, 3.0]})
    np.testing.assert_allclose(read_points(tmp_path / "any.mrk.json")["bead_1"], [1, 2, 3])


def test_marks_outside_the_ct_are_refused():
    ct = S.ct_volume(np.zeros((10, 12, 14), np.int16), source="ct.nii.gz")
    centre = S.centre_of((10, 12, 14))
    inside = Marks(centre, centre + [1.0, 0, 0], centre + [0, 0, 2.0], source="marks.mrk.json")
    assert inside.check_inside(ct) is inside
    outside = Marks(centre, centre + [1.0, 0, 0], centre + [0, 0, 200.0], source="marks.mrk.json")
    with pytest.raises(InputError) as err:
        outside.check_inside(ct)
    assert str(err.value).startswith("marks.mrk.json: target") and "ct.nii.gz" in str(err.value)

"""SERV-CT dataset writer/reader and 16-bit PNG I/O.

Ground truth is analytic: hand-made arrays whose quantised values are known.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dataset_helpers import analytic_plane_disparity, make_frame, make_stereo, plane_scene, small_dataset
from servct_reg import cli, pngio
from servct_reg.dataset import Experiment, Frame, ReferenceMaps, index_dataset, read_dataset, write_dataset
from servct_reg.errors import InputError
from servct_reg.reference import Occlusion, occlusion_to_bgr, render_reference


def _leftovers(parent: Path, keep: set) -> list:
    """Anything in ``parent`` beyond ``keep``: temp folders of a failed write."""
    return sorted(p.name for p in parent.iterdir() if p.name not in keep)


# -- fixed point -------------------------------------------------------------
def test_encode_rounds_half_up_and_drops_what_does_not_fit():
    values = np.array([1 / 256, 3 / 512, 5 / 512, 1 / 512, 0.4 / 256, 255.99609375,
                       65535.49 / 256, 65535.5 / 256, 300.0, -2.0, 0.0, np.nan, np.inf, -np.inf])
    encoded, counts = pngio.encode_subpixel(values)
    # 3/512 -> 1.5 -> 2 and 5/512 -> 2.5 -> 3 (half up; numpy rint would give 2 and 2).
    assert encoded.tolist() == [1, 2, 3, 1, 0, 65535, 65535, 0, 0, 0, 0, 0, 0, 0]
    assert counts == pngio.EncodeCounts(too_large=3, negative=2, below_resolution=2)
    decoded = pngio.decode_subpixel(encoded)
    assert decoded[0] == 1 / 256 and decoded[5] == 65535 / 256
    assert np.isnan(decoded[4]) and np.isnan(decoded[8])


# Property tests (hypothesis): the fixed-point rules of docs/conventions.md for any float.
_ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=400, deadline=None)
@given(hnp.arrays(np.float64, st.integers(1, 64), elements=_ANY_FLOAT))
def test_encode_property_nearest_step_half_up_or_zero_and_counted(values):
    encoded, counts = pngio.encode_subpixel(values)
    decoded = pngio.decode_subpixel(encoded)
    # The storable interval, written from the rule and not from pngio's constants.
    fits = (values >= 0.5 / 256) & (values < 65535.5 / 256)
    ok = fits & (encoded > 0)
    # Nearest multiple of 1/256, ties up: v - 1/512 < decoded <= v + 1/512 (1e-12: float rounding).
    assert np.all(decoded[ok] - values[ok] <= 0.5 / 256 + 1e-12)
    assert np.all(decoded[ok] - values[ok] > -0.5 / 256 - 1e-12)
    # What does not fit is 0 (never wrapped) and counted exactly once; NaN is "no reference".
    assert np.all(encoded[~fits] == 0)
    # A value within 1e-12 of a bound may land either side of it (float rounding of v * 256 + 0.5).
    edge = (np.abs(values - 0.5 / 256) < 1e-12) | (np.abs(values - 65535.5 / 256) < 1e-9)
    assert np.all(ok | ~fits | edge)
    finite_or_inf = ~np.isnan(values)
    assert counts.total == np.count_nonzero(finite_or_inf & (encoded == 0))
    assert counts.negative == np.count_nonzero(values < 0)
    assert counts.too_large == np.count_nonzero(encoded[values >= 65535.5 / 256] == 0)


@given(st.integers(0, 65534))
def test_encode_property_ties_go_up(k):
    # (k + 1/2) / 256 is exact in float64: half up stores k + 1 (round-to-even would give k for even k).
    encoded, counts = pngio.encode_subpixel(np.array([(k + 0.5) / 256]))
    assert encoded[0] == k + 1 and counts.total == 0


@settings(max_examples=60, deadline=None)
@given(hnp.arrays(np.uint16, hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=40)))
def test_uint16_png_round_trip_property(tmp_path_factory, array):
    path = tmp_path_factory.mktemp("png") / "map.png"
    pngio.write_uint16(path, array)
    back = pngio.read_uint16(path)
    assert back.dtype == np.uint16 and np.array_equal(back, array)
    assert pngio.png_size(path) == (array.shape[1], array.shape[0])
    # Decoding the stored integers is exact: uint16 / 256, NaN only where 0.
    decoded = pngio.decode_subpixel(back)
    assert np.array_equal(np.isnan(decoded), array == 0)
    assert np.array_equal(pngio.encode_subpixel(decoded)[0], array)


# -- round trip ------------------------------------------------------------
def test_round_trip_equals_quantised_maps(tmp_path):
    experiments = small_dataset(seed=1)
    report = write_dataset(tmp_path / "ds", experiments)
    assert report.n_frames == 3 and report.n_dropped == 0

    back = read_dataset(tmp_path / "ds")
    assert [e.name for e in back] == ["Experiment_1", "Experiment_2"]
    assert [e.frame_ids for e in back] == [[1, 2], [3]]
    for exp_in, exp_out in zip(experiments, back):
        for f_in, f_out in zip(exp_in.frames, exp_out.frames):
            assert np.array_equal(f_in.left_bgr, f_out.left_bgr)
            assert np.array_equal(f_in.right_bgr, f_out.right_bgr)
            for m in ("P1", "P2", "Q"):
                assert np.array_equal(getattr(f_in.stereo, m), getattr(f_out.stereo, m))
            assert sorted(f_out.references) == sorted(f_in.references)
            for mod, maps_in in f_in.references.items():
                maps_out = f_out.references[mod]
                for kind in ("DepthL", "DepthR", "Disparity"):
                    a, b = maps_in.values(kind), maps_out.values(kind)
                    assert np.array_equal(np.isnan(a), np.isnan(b))
                    ok = ~np.isnan(a)
                    # Exactly the quantised value, and within half a step of the input.
                    assert np.array_equal(b[ok], np.floor(a[ok] * 256 + 0.5) / 256)
                    assert np.max(np.abs(b[ok] - a[ok])) <= 0.5 / 256
                for kind in ("OcclusionL", "OcclusionR"):
                    assert np.array_equal(maps_in.occlusion(kind), maps_out.occlusion(kind))


def test_calibration_json_reads_with_json_and_filestorage(tmp_path):
    experiments = small_dataset(seed=2)
    write_dataset(tmp_path / "ds", experiments)
    path = tmp_path / "ds" / "Experiment_1" / "Rectified_calibration" / "001.json"
    doc = json.loads(path.read_text(encoding="utf-8"))
    assert len(doc["P1"]["data"]) == 12 and len(doc["P2"]["data"]) == 12 and len(doc["Q"]["data"]) == 16
    stereo = experiments[0].frames[0].stereo
    assert np.array_equal(np.reshape(doc["P2"]["data"], (3, 4)), stereo.P2)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert np.array_equal(fs.getNode("Q").mat(), stereo.Q)
    fs.release()


def test_write_is_deterministic(tmp_path):
    write_dataset(tmp_path / "a", small_dataset(seed=3))
    write_dataset(tmp_path / "b", small_dataset(seed=3))
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 2 * 3 + 3 + 4 * 5  # images, calibrations, 4 references x 5 maps
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


def test_occlusion_png_colours(tmp_path):
    write_dataset(tmp_path / "ds", small_dataset(seed=4))
    frame = small_dataset(seed=4)[0].frames[0]
    img = cv2.imread(str(tmp_path / "ds/Experiment_1/Reference_CT/OcclusionL/001.png"))
    codes = frame.references["CT"].occlusion_left
    assert np.array_equal(img[codes == Occlusion.NO_REFERENCE][0], [255, 0, 0])
    assert np.array_equal(img[codes == Occlusion.OCCLUDED][0], [0, 0, 255])
    assert np.array_equal(img[codes == Occlusion.OUTSIDE][0], [0, 255, 255])
    img_r = cv2.imread(str(tmp_path / "ds/Experiment_1/Reference_CT/OcclusionR/001.png"))
    codes_r = frame.references["CT"].occlusion_right
    assert np.array_equal(img_r[codes_r == Occlusion.OCCLUDED][0], [0, 255, 0])


# -- naming --------------------------------------------------------------------
@pytest.mark.parametrize("naming,folder", [("reference", "Reference_"), ("ground_truth", "Ground_truth_")])
def test_both_namings_written_and_read(tmp_path, naming, folder):
    experiments = small_dataset(seed=5)
    write_dataset(tmp_path / "ds", experiments, naming=naming)
    exp2 = tmp_path / "ds" / "Experiment_2"
    assert sorted(p.name for p in exp2.iterdir()) == sorted(
        ["Left_rectified", "Right_rectified", "Rectified_calibration", folder + "CT", folder + "RGB"])
    frame = read_dataset(tmp_path / "ds")[1].frames[0]
    assert sorted(frame.references) == ["CT", "RGB"]
    expected = experiments[1].frames[0].references["RGB"].disparity
    ok = ~np.isnan(expected)
    assert np.allclose(frame.references["RGB"].disparity[ok], expected[ok], atol=0.5 / 256)


def test_both_namings_for_one_modality_is_refused(tmp_path):
    write_dataset(tmp_path / "ds", small_dataset(seed=6))
    exp = tmp_path / "ds" / "Experiment_1"
    os.rename(exp / "Reference_CT", exp / "Ground_truth_CT")
    write_dataset(tmp_path / "other", small_dataset(seed=6))
    os.rename(tmp_path / "other" / "Experiment_1" / "Reference_CT", exp / "Reference_CT")
    with pytest.raises(InputError, match="Reference_CT: modality CT also has Ground_truth_CT"):
        index_dataset(tmp_path / "ds")


# -- overflow --------------------------------------------------------------------
def test_overflow_is_zero_and_counted_never_wrapped(tmp_path, caplog):
    stereo = make_stereo()
    frame = make_frame(1, stereo, np.random.default_rng(7))
    maps = frame.references["CT"]
    maps.depth_left[:] = 50.0
    maps.depth_left[2, 3] = 300.0   # 300 * 256 = 76800 would wrap to 11264
    maps.depth_left[4, 5] = 256.0
    maps.disparity[0, 0] = -1.0
    with caplog.at_level(logging.WARNING, logger="servct_reg.dataset"):
        report = write_dataset(tmp_path / "ds", [Experiment("Experiment_1", [frame])])
    raw = cv2.imread(str(tmp_path / "ds/Experiment_1/Reference_CT/DepthL/001.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    assert raw[2, 3] == 0 and raw[4, 5] == 0 and raw[0, 1] == 50 * 256
    assert report.dropped["DepthL"] == pngio.EncodeCounts(too_large=2)
    assert report.dropped["Disparity"].negative == 1
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2  # one per map kind with losses
    assert any("2 DepthL value(s)" in w and "2 above 255.996" in w for w in warnings)
    assert any("Disparity" in w and "1 negative" in w for w in warnings)


# -- bad input ---------------------------------------------------------------------
def test_image_size_mismatch_refused_and_nothing_left(tmp_path):
    experiments = small_dataset(seed=8)
    experiments[1].frames[0].right_bgr = np.zeros((24, 30, 3), np.uint8)
    with pytest.raises(InputError) as err:
        write_dataset(tmp_path / "ds", experiments)
    assert str(err.value) == ("Experiment_2/Right_rectified/003.png: image is 30x24 but the "
                              "calibration is for 32x24")
    assert _leftovers(tmp_path, set()) == []


def test_write_fails_midway_leaves_nothing(tmp_path, monkeypatch):
    """A failure during writing (not caught by validation) leaves no folder."""
    calls = {"n": 0}
    real = pngio.write_uint16

    def failing(path, array, force=True):
        calls["n"] += 1
        if calls["n"] == 5:
            raise InputError(path, "disk full (simulated)")
        real(path, array, force)

    monkeypatch.setattr(pngio, "write_uint16", failing)
    with pytest.raises(InputError, match="simulated"):
        write_dataset(tmp_path / "ds", small_dataset(seed=9))
    assert _leftovers(tmp_path, set()) == []


def test_existing_root_refused_unless_force(tmp_path):
    write_dataset(tmp_path / "ds", small_dataset(seed=10))
    with pytest.raises(InputError, match="already exists"):
        write_dataset(tmp_path / "ds", small_dataset(seed=11))
    write_dataset(tmp_path / "ds", small_dataset(seed=11), force=True)
    frame = read_dataset(tmp_path / "ds")[0].frames[0]
    assert np.array_equal(frame.left_bgr, small_dataset(seed=11)[0].frames[0].left_bgr)
    assert _leftovers(tmp_path, {"ds"}) == []


def test_duplicate_global_id_refused(tmp_path):
    experiments = small_dataset(seed=12)
    experiments[1].frames[0].id = 2
    with pytest.raises(InputError, match="Experiment_2/002: frame id 002 is also in Experiment_1"):
        write_dataset(tmp_path / "ds", experiments)


def test_corrupt_png_named(tmp_path):
    write_dataset(tmp_path / "ds", small_dataset(seed=13))
    bad = tmp_path / "ds/Experiment_1/Reference_CT/Disparity/002.png"
    bad.write_bytes(bad.read_bytes()[:40])
    frames = read_dataset(tmp_path / "ds")[0].frames
    frames[0]  # frame 001 is fine
    with pytest.raises(InputError) as err:
        frames[1]
    assert str(err.value) == f"{bad}: corrupt PNG (cannot be decoded)"


def test_wrong_png_kinds_named(tmp_path):
    write_dataset(tmp_path / "ds", small_dataset(seed=14))
    depth = tmp_path / "ds/Experiment_1/Reference_CT/DepthL/001.png"
    cv2.imwrite(str(depth), np.zeros((24, 32), np.uint8))
    with pytest.raises(InputError, match=f"{depth}: expected a 16-bit single-channel PNG, got 8-bit 1-channel"):
        read_dataset(tmp_path / "ds")[0].frames[0]
    left = tmp_path / "ds/Experiment_1/Left_rectified/002.png"
    cv2.imwrite(str(left), np.zeros((24, 32), np.uint16))
    with pytest.raises(InputError, match=f"{left}: expected an 8-bit 3-channel"):
        read_dataset(tmp_path / "ds")[0].frames[1]
    (tmp_path / "ds/Experiment_1/Left_rectified/003.txt").write_text("x", encoding="utf-8")
    with pytest.raises(InputError, match="003.txt: unexpected entry"):
        read_dataset(tmp_path / "ds")


def test_map_size_and_colour_checked_on_read(tmp_path):
    write_dataset(tmp_path / "ds", small_dataset(seed=15))
    disp = tmp_path / "ds/Experiment_1/Reference_CT/Disparity/001.png"
    cv2.imwrite(str(disp), np.ones((20, 32), np.uint16))
    with pytest.raises(InputError, match=f"{disp}: image is 32x20 but the other files of frame 001 are 32x24"):
        read_dataset(tmp_path / "ds")[0].frames[0]
    occ = tmp_path / "ds/Experiment_1/Reference_CT/OcclusionL/002.png"
    img = occlusion_to_bgr(np.zeros((24, 32), np.uint8), "left")
    img[3, 4] = (10, 20, 30)
    cv2.imwrite(str(occ), img)
    with pytest.raises(InputError, match=r"002.png: pixel \(4, 3\) has colour \(10, 20, 30\)"):
        read_dataset(tmp_path / "ds")[0].frames[1]


def test_missing_files_named(tmp_path):
    write_dataset(tmp_path / "ds", small_dataset(seed=16))
    gone = tmp_path / "ds/Experiment_2/Reference_RGB/OcclusionR/003.png"
    gone.unlink()
    with pytest.raises(InputError, match=f"{gone}: file not found"):
        index_dataset(tmp_path / "ds")
    with pytest.raises(InputError, match="no experiment folders"):
        index_dataset(tmp_path)


def _p1_3x3(path: Path):
    doc = json.loads(path.read_text(encoding="utf-8"))
    doc["P1"].update(rows=3, cols=3, data=doc["P1"]["data"][:9])
    path.write_text(json.dumps(doc), encoding="utf-8")


def test_json_with_3x3_p1_named(tmp_path):
    write_dataset(tmp_path / "ds", small_dataset(seed=17))
    calib = tmp_path / "ds/Experiment_2/Rectified_calibration/003.json"
    _p1_3x3(calib)
    with pytest.raises(InputError, match=f"{calib}: P1 must be 3x4, got 3x3"):
        read_dataset(tmp_path / "ds")[1].frames[0]


def _write_estimates(root: Path, dataset: Path, value=20.0):
    for exp, frames in index_dataset(dataset):
        for f in frames:
            pngio.write_uint16(root / exp / f"{f.name}.png",
                               np.full((24, 32), int(value * 256), np.uint16))


@pytest.mark.parametrize("damage", ["corrupt_png", "p1_3x3", "size"])
def test_cli_bad_input_one_line_exit_2_no_output(tmp_path, capsys, damage):
    write_dataset(tmp_path / "ds", small_dataset(seed=18))
    _write_estimates(tmp_path / "est", tmp_path / "ds")
    if damage == "corrupt_png":
        bad = tmp_path / "ds/Experiment_2/Reference_RGB/OcclusionL/003.png"
        bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 30)
        expected = f"{bad}: corrupt PNG (no IHDR header)"
        argv = ["evaluate", str(tmp_path / "ds"), str(tmp_path / "est"), "--out", str(tmp_path / "out")]
    elif damage == "p1_3x3":
        bad = tmp_path / "ds/Experiment_1/Rectified_calibration/002.json"
        _p1_3x3(bad)
        expected = f"{bad}: P1 must be 3x4, got 3x3"
        argv = ["evaluate", str(tmp_path / "ds"), str(tmp_path / "est"), "--out", str(tmp_path / "out")]
    else:
        bad = tmp_path / "ds/Experiment_2/Left_rectified/003.png"
        cv2.imwrite(str(bad), np.zeros((24, 30, 3), np.uint8))
        expected = f"{bad}: image is 30x24 but the other files of frame 003 are 32x24"
        argv = ["baseline", str(tmp_path / "ds"), "--method", "sgbm", "--out", str(tmp_path / "out")]
    capsys.readouterr()
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err == f"servct-reg: error: {expected}\n"
    assert _leftovers(tmp_path, {"ds", "est"}) == []


def test_reference_maps_from_rendered_reference(tmp_path):
    """render_reference of the analytic slanted plane -> ReferenceMaps -> dataset
    -> back: the disparity matches the analytic one to the 16-bit step."""
    stereo = make_stereo(w=48, h=32, f=80.0)
    ref = render_reference(plane_scene(), np.eye(4), stereo)
    maps = ReferenceMaps.from_reference(ref)
    disparity, depth = analytic_plane_disparity(stereo)
    assert np.max(np.abs(maps.disparity - disparity)) < 1e-4
    frame = Frame(5, np.zeros((32, 48, 3), np.uint8), np.zeros((32, 48, 3), np.uint8), stereo, {"CT": maps})
    write_dataset(tmp_path / "ds", [Experiment("Experiment_1", [frame])])
    back = read_dataset(tmp_path / "ds")[0].frames[0].references["CT"]
    assert np.max(np.abs(back.disparity - disparity)) <= 0.5 / 256 + 1e-4
    assert np.max(np.abs(back.depth_left - depth)) <= 0.5 / 256 + 1e-4
    assert np.array_equal(back.occlusion_left, ref.occlusion_left)

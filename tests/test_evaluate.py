"""Evaluation metrics (servcttk definitions) and the evaluate command.

Ground truth is analytic: a 3x4 hand-made example whose metrics are worked
out by hand below, a hand example for the 3D error through Q, and datasets
whose estimates differ from the reference by known offsets.
"""

from __future__ import annotations

import csv
import io
import logging
import math

import cv2
import numpy as np
import pytest

from dataset_helpers import make_stereo, small_dataset
from servct_reg import cli, pngio
from servct_reg.dataset import ReferenceMaps, index_dataset, write_dataset
from servct_reg.errors import InputError
from servct_reg.evaluate import (
    error_metrics, evaluate_dataset, evaluate_sample, ignored_estimates, valid_mask,
)
from servct_reg.reference import Occlusion, occlusion_from_bgr, occlusion_to_bgr

V, OC, Y, B = Occlusion.VALID, Occlusion.OCCLUDED, Occlusion.OUTSIDE, Occlusion.NO_REFERENCE
NAN = np.nan


def _hand_example():
    ref = np.array([[10, 10, 10, 10], [20, 20, 20, 20], [30, 30, 30, NAN]], dtype=float)
    occ = np.array([[V, V, V, V], [OC, Y, V, V], [B, V, V, B]], dtype=np.uint8)
    est = np.array([[11, 10, 6, 0],          # +1, 0, -4, ignored (0)
                    [20.5, 25, 255, 18],      # red +0.5, yellow +5, ignored (255), -2
                    [99, 31, 30, 7]], dtype=float)  # blue, +1, 0, blue
    stereo = make_stereo(w=4, h=3, f=100.0, b=5.0, cx1=2.0, cx2=1.0, cy=1.0)
    depth = np.full((3, 4), 50.0)
    return est, ReferenceMaps(depth, depth, ref, occ, occ), stereo


def test_metrics_by_hand_occlusions_not_included():
    est, maps, stereo = _hand_example()
    m = evaluate_sample(est, maps, stereo, include_occlusions=False)
    # Black pixels: 8; ignored: est 0 at (0,3) and 255 at (1,2); diffs [1, 0, -4, -2, 1, 0].
    assert m["Coverage"] == 6 / 8
    assert m["RMS"] == pytest.approx(math.sqrt(22 / 6), abs=1e-12)
    assert m["EPE"] == pytest.approx(8 / 6, abs=1e-12)
    assert m["Mean (Absolute)"] == pytest.approx(4 / 3, abs=1e-12)
    assert m["Median (Absolute)"] == 1.0
    assert m["Std (Absolute)"] == pytest.approx(math.sqrt(17) / 3, abs=1e-12)
    assert (m["Min (Absolute)"], m["Max (Absolute)"]) == (0.0, 4.0)
    assert (m["Q1 (Absolute)"], m["Q3 (Absolute)"]) == (0.25, 1.75)  # linear percentiles
    assert m["Mean"] == pytest.approx(-2 / 3, abs=1e-12)
    assert m["Median"] == 0.0
    assert m["Std"] == pytest.approx(math.sqrt(29) / 3, abs=1e-12)
    assert (m["Min"], m["Max"], m["Q1"], m["Q3"]) == (-4.0, 1.0, -1.5, 0.75)
    assert [m[f"Bad{n}"] for n in (0.5, 1, 2, 3, 4, 5)] == pytest.approx(
        [400 / 6, 200 / 6, 100 / 6, 100 / 6, 0.0, 0.0], abs=1e-12)


def test_metrics_by_hand_occlusions_included():
    est, maps, stereo = _hand_example()
    m = evaluate_sample(est, maps, stereo, include_occlusions=True)
    # Red (+0.5) and yellow (+5) join; blue stays out: diffs [1, 0, -4, -2, 1, 0, 0.5, 5].
    assert m["Coverage"] == 8 / 10
    assert m["RMS"] == pytest.approx(math.sqrt(47.25 / 8), abs=1e-12)
    assert m["EPE"] == pytest.approx(13.5 / 8, abs=1e-12)
    # |e| > n is strict: 0.5 is not Bad0.5 and 5 is not Bad5.
    assert [m[f"Bad{n}"] for n in (0.5, 1, 2, 3, 4, 5)] == [62.5, 37.5, 25.0, 25.0, 12.5, 0.0]
    assert (m["Max"], m["Min"]) == (5.0, -4.0)


def test_valid_mask_honours_every_colour():
    codes_l = np.array([[V, OC, Y, B]], dtype=np.uint8)
    left = occlusion_from_bgr(occlusion_to_bgr(codes_l, "left"), "left")  # black, red, yellow, blue
    right = occlusion_from_bgr(np.array([[[0, 0, 0], [0, 255, 0], [0, 255, 255], [255, 0, 0]]], np.uint8),
                               "right")  # black, green, yellow, blue
    for codes in (left, right):
        assert valid_mask(codes, include_occlusions=True).tolist() == [[True, True, True, False]]
        assert valid_mask(codes, include_occlusions=False).tolist() == [[True, False, False, False]]


def test_ignored_estimate_values():
    est = np.array([0.0, 255.0, 254.99609375, 255.00390625, NAN, np.inf, 12.0])
    assert ignored_estimates(est, "disparity").tolist() == [True, True, False, False, True, True, False]
    # servcttk ignores 0 and +-inf for depth, not 255 (a depth of 255 mm is a depth).
    assert ignored_estimates(est, "depth").tolist() == [True, False, False, False, True, True, False]


def test_missing_reference_value_is_not_scored():
    est, maps, stereo = _hand_example()
    maps.disparity[0, 0] = NAN  # a black pixel whose value did not fit the PNG
    m = evaluate_sample(est, maps, stereo, include_occlusions=False)
    assert m["Coverage"] == 5 / 7 and m["EPE"] == pytest.approx(7 / 5, abs=1e-12)


def test_empty_valid_set_gives_nan_not_a_crash():
    m = error_metrics(np.array([]))
    assert all(math.isnan(v) for v in m.values())


def test_rms_3d_through_q_by_hand():
    stereo = make_stereo(w=4, h=3, f=100.0, b=5.0, cx1=2.0, cx2=1.0, cy=1.0)  # doffs = 1
    occ = np.full((3, 4), B, np.uint8)
    occ[1, 1:4] = V
    depth = np.full((3, 4), 50.0)
    ref = stereo.depth_to_disparity(depth)  # 11 px everywhere
    est = np.zeros((3, 4))
    # (u=2, v=1) is on the optical axis: d = 21 -> Z = 500 / 20 = 25, 25 mm short of (0, 0, 50).
    est[1, 2] = 21.0
    # (u=3, v=1): ray (0.01, 0, 1); reference (0.5, 0, 50); d = 6 -> Z = 100 -> (1, 0, 100).
    est[1, 3] = 6.0
    # (u=1, v=1): d = 1 = cx1 - cx2 is a point at infinity: scored in 2D, not in 3D.
    est[1, 1] = 1.0
    m = evaluate_sample(est, ReferenceMaps(depth, depth, ref, occ, occ), stereo, include_occlusions=False)
    assert m["RMS 3D"] == pytest.approx(math.sqrt((25.0 ** 2 + 2500.25) / 2), rel=1e-12)
    assert m["RMS"] == pytest.approx(math.sqrt((10 ** 2 + 5 ** 2 + 10 ** 2) / 3), rel=1e-12)
    # Depth domain: the same pixels as depths 25, 100 and 50 (exact) along their rays.
    est_depth = np.zeros((3, 4))
    est_depth[1, 1:4] = [50.0, 25.0, 100.0]
    m = evaluate_sample(est_depth, ReferenceMaps(depth, depth, ref, occ, occ), stereo, False, domain="depth")
    assert m["RMS"] == pytest.approx(math.sqrt((0 + 625 + 2500) / 3), rel=1e-12)
    assert m["RMS 3D"] == pytest.approx(math.sqrt((0 + 625 + 2500.25) / 3), rel=1e-12)
    assert "Bad3" not in m and "EPE" not in m


# -- whole datasets ----------------------------------------------------------------
def _write_offset_estimates(est_root, ds_root, offsets, domain="disparity", flat=False):
    """Estimates = the stored reference + an exact offset per frame (in 1/256 steps)."""
    kind = "Disparity" if domain == "disparity" else "DepthL"
    for exp, frames in index_dataset(ds_root):
        for f in frames:
            raw = pngio.read_uint16(f.map_path("CT", kind)).astype(np.int64)
            est = np.where(raw > 0, raw + int(offsets[f.id] * 256), 0)
            path = est_root / f"{f.name}.png" if flat else est_root / exp / f"{f.name}.png"
            pngio.write_uint16(path, est.astype(np.uint16))


@pytest.fixture
def dataset(tmp_path):
    write_dataset(tmp_path / "ds", small_dataset(seed=21))
    return tmp_path / "ds"


@pytest.mark.parametrize("flat", [False, True])
def test_dataset_offsets_and_summary(tmp_path, dataset, flat):
    _write_offset_estimates(tmp_path / "est", dataset, {1: 1.0, 2: 4.0, 3: 2.5}, flat=flat)
    ev = evaluate_dataset(dataset, tmp_path / "est")
    by = {(s.experiment, s.modality, s.sample, s.include_occlusions): s.metrics for s in ev.samples}
    assert len(ev.samples) == 2 * (2 + 2)  # (frames 1, 2 CT; frame 3 CT, RGB) x occ/noc
    assert by[("Experiment_1", "CT", "001", True)]["RMS"] == 1.0
    assert by[("Experiment_1", "CT", "002", False)]["Bad3"] == 100.0
    assert by[("Experiment_1", "CT", "001", False)]["Bad0.5"] == 100.0
    assert by[("Experiment_1", "CT", "001", False)]["Bad1"] == 0.0
    # Frame 3's estimate is made from the CT reference; against RGB it is not 2.5.
    assert by[("Experiment_2", "CT", "003", True)]["Mean"] == 2.5
    assert by[("Experiment_2", "RGB", "003", True)]["RMS"] > 10
    summary = {(r.experiment, r.modality, r.include_occlusions): r for r in ev.summary()}
    row = summary[("Experiment_1", "CT", False)]
    assert row.n_samples == 2 and row.mean["RMS"] == 2.5
    assert row.std["RMS"] == pytest.approx(math.sqrt(4.5), abs=1e-12)  # ddof = 1
    assert row.mean["Bad3"] == 50.0
    label, cells = ev.table_rows()[0]
    assert label == "Experiment_1 - CT"
    assert cells[0] == cells[1] == "50.00 (±70.71)"  # Bad3, not included / included
    assert cells[4] == cells[5] == "2.50 (±2.12)"  # RMSE disparity
    # Experiment_2 has one sample: no std.
    assert ev.table_rows()[1][1][4] == "2.50"


def test_depth_domain(tmp_path, dataset):
    _write_offset_estimates(tmp_path / "est", dataset, {1: -1.0, 2: 2.0, 3: 0.5}, domain="depth")
    ev = evaluate_dataset(dataset, tmp_path / "est", domain="depth")
    by = {(s.modality, s.sample, s.include_occlusions): s.metrics for s in ev.samples}
    assert by[("CT", "001", True)]["Mean"] == -1.0
    assert by[("CT", "002", False)]["RMS"] == 2.0
    # The depth error along a ray is at least the z error, and a bit more off-axis.
    assert 2.0 < by[("CT", "002", False)]["RMS 3D"] < 2.0 * 1.2


def test_missing_and_wrong_size_estimates(tmp_path, dataset):
    _write_offset_estimates(tmp_path / "est", dataset, {1: 1.0, 2: 1.0, 3: 1.0})
    (tmp_path / "est/Experiment_1/002.png").unlink()
    (tmp_path / "est/Experiment_2/003.png").unlink()
    with pytest.raises(InputError) as err:
        evaluate_dataset(dataset, tmp_path / "est")
    assert str(err.value) == (f"{tmp_path / 'est'}: no estimate for 2 frame(s): Experiment_1/002.png, "
                              "Experiment_2/003.png (expected <Experiment>/<id>.png or <id>.png)")
    pngio.write_uint16(tmp_path / "est/Experiment_1/002.png", np.zeros((24, 31), np.uint16))
    pngio.write_uint16(tmp_path / "est/003.png", np.zeros((24, 32), np.uint16))
    with pytest.raises(InputError, match="002.png: image is 31x24 but the calibration is for 32x24"):
        evaluate_dataset(dataset, tmp_path / "est")


def _warnings(caplog):
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and r.name == "servct_reg.evaluate"]


def test_extra_estimate_files_are_reported_in_one_warning_line(tmp_path, dataset, caplog):
    est = tmp_path / "est"
    _write_offset_estimates(est, dataset, {1: 1.0, 2: 1.0, 3: 1.0})
    with caplog.at_level(logging.WARNING):
        reference = evaluate_dataset(dataset, est)
    assert _warnings(caplog) == []  # exactly the frames' files: nothing to say
    caplog.clear()
    # A misnamed estimate (frame 9 does not exist), one for an unknown experiment, a note,
    # a flat copy under another id; hidden files are not estimates.
    pngio.write_uint16(est / "Experiment_1/009.png", np.zeros((24, 32), np.uint16))
    pngio.write_uint16(est / "Experiment_3/001.png", np.zeros((24, 32), np.uint16))
    pngio.write_uint16(est / "004.png", np.zeros((24, 32), np.uint16))
    (est / "notes.txt").write_text("run 2", encoding="utf-8")
    (est / ".DS_Store").write_bytes(b"")
    with caplog.at_level(logging.WARNING):
        ev = evaluate_dataset(dataset, est)
    assert _warnings(caplog) == [f"{est}: 4 file(s) match no frame with a reference and are not scored: "
                                 "004.png, Experiment_1/009.png, Experiment_3/001.png and 1 more"]
    assert [s.metrics for s in ev.samples] == [s.metrics for s in reference.samples]  # still scored the same


def test_8bit_estimates_read_unscaled_like_servcttk(tmp_path, dataset, caplog):
    for exp, frames in index_dataset(dataset):
        for f in frames:
            (tmp_path / "est" / exp).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(tmp_path / "est" / exp / f"{f.name}.png"), np.full((24, 32), 100, np.uint8))
    with caplog.at_level(logging.WARNING):
        ev = evaluate_dataset(dataset, tmp_path / "est")
    # Scored, but not silently: one line with the count and the names.
    assert _warnings(caplog) == [
        f"{tmp_path / 'est'}: 3 estimate(s) are 8-bit PNGs, scored as whole px unscaled (as servcttk), "
        "not as 16-bit value/256: Experiment_1/001.png, Experiment_1/002.png, Experiment_2/003.png"]
    ref = pngio.decode_subpixel(pngio.read_uint16(dataset / "Experiment_1/Reference_CT/Disparity/001.png"))
    occ = occlusion_from_bgr(pngio.read_bgr8(dataset / "Experiment_1/Reference_CT/OcclusionL/001.png"), "left")
    keep = (occ != B) & np.isfinite(ref)
    m = next(s.metrics for s in ev.samples if s.sample == "001" and s.include_occlusions)
    assert m["Mean"] == pytest.approx(np.mean(100 - ref[keep]), abs=1e-9)


def test_cli_evaluate_writes_outputs_and_refuses_existing(tmp_path, dataset, capsys):
    _write_offset_estimates(tmp_path / "est", dataset, {1: 1.0, 2: 4.0, 3: 2.5})
    out = tmp_path / "out"
    argv = ["evaluate", str(dataset), str(tmp_path / "est"), "--out", str(out)]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert "Experiment_1 - CT" in printed and "50.00 (±70.71)" in printed and "not included" in printed
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*.csv")) == [
        "Experiment_1/CT/disparity_error_noc.csv", "Experiment_1/CT/disparity_error_occ.csv",
        "Experiment_2/CT/disparity_error_noc.csv", "Experiment_2/CT/disparity_error_occ.csv",
        "Experiment_2/RGB/disparity_error_noc.csv", "Experiment_2/RGB/disparity_error_occ.csv",
        "disparity_error_summary.csv"]
    noc = (out / "Experiment_1/CT/disparity_error_noc.csv").read_text(encoding="utf-8")
    rows = list(csv.DictReader(io.StringIO(noc)))
    assert [r["Sample"] for r in rows] == ["001", "002"] and float(rows[1]["RMS"]) == 4.0
    summary = list(csv.DictReader(io.StringIO((out / "disparity_error_summary.csv").read_text(encoding="utf-8"))))
    assert float(next(r for r in summary if r["Experiment"] == "Experiment_1" and r["occ"] == "True")["RMS"]) == 2.5
    assert "| Experiment_1 - CT | 50.00 (±70.71) |" in (out / "table.md").read_text(encoding="utf-8")

    assert cli.main(argv) == 2
    assert capsys.readouterr().err == f"servct-reg: error: {out}: output already exists (use --force to replace it)\n"
    assert cli.main(argv + ["--force"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "est", "out"]


def test_cli_evaluate_depth(tmp_path, dataset, capsys):
    _write_offset_estimates(tmp_path / "est", dataset, {1: 1.0, 2: 1.0, 3: 1.0}, domain="depth")
    assert cli.main(["evaluate", str(dataset), str(tmp_path / "est"), "--depth"]) == 0
    printed = capsys.readouterr().out
    assert "RMSE depth (mm)" in printed and "1.00 (±0.00)" in printed

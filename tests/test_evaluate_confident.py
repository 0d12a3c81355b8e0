"""The confident evaluation setting (paper section 3, with the build's confident masks
of section 2.7): the black pixels a dataset's ``Uncertainty/<Experiment>/Confident``
mask keeps, scored beside servcttk's occlusions included / not included.

Ground truth: small random datasets (tests/dataset_helpers.py) with hand-made masks,
whose confident scores are recomputed here with NumPy on exactly the pixels kept.
"""

from __future__ import annotations

import csv
import io
import math
import shutil

import numpy as np
import pytest

from dataset_helpers import small_dataset
from servct_reg import cli, pngio
from servct_reg.dataset import index_dataset, write_dataset
from servct_reg.errors import InputError
from servct_reg.evaluate import evaluate_dataset, evaluate_sample, valid_settings
from servct_reg.reference import Occlusion, occlusion_from_bgr

V, B = Occlusion.VALID, Occlusion.NO_REFERENCE


def _offset_estimates(est_root, ds_root, seed=0):
    """Reference + a random offset of up to +-4 px (1/256 steps), some pixels 0 (no estimate)."""
    rng = np.random.default_rng(seed)
    for exp, frames in index_dataset(ds_root):
        for f in frames:
            raw = pngio.read_uint16(f.map_path("CT", "Disparity")).astype(np.int64)
            est = np.where(raw > 0, raw + rng.integers(-1024, 1025, raw.shape), 0).clip(0, 65535)
            est[rng.random(raw.shape) < 0.05] = 0
            pngio.write_uint16(est_root / exp / f"{f.name}.png", est.astype(np.uint16))


def _hand_masks(ds_root, seed=1):
    """A hand-made mask per frame: a random half of the pixels, black or not."""
    rng = np.random.default_rng(seed)
    masks = {}
    for exp, frames in index_dataset(ds_root):
        for f in frames:
            masks[f.id] = rng.random((24, 32)) < 0.5
            path = ds_root / "Uncertainty" / exp / "Confident" / f"{f.name}.png"
            pngio.write_gray8(path, np.where(masks[f.id], 255, 0).astype(np.uint8))
    return masks


@pytest.fixture
def scored(tmp_path):
    ds = tmp_path / "ds"
    write_dataset(ds, small_dataset(seed=21))
    _offset_estimates(tmp_path / "est", ds)
    return ds, tmp_path / "est", _hand_masks(ds)


def _numpy_metrics(est, ref, keep):
    """RMS, EPE, Bad3, Median, Coverage and the counts, straight from the definitions."""
    scored = keep & (est != 0) & (est != 255)
    e = est[scored] - ref[scored]
    return {"n_valid": int(keep.sum()), "n_scored": int(scored.sum()), "RMS": math.sqrt(np.mean(e * e)),
            "EPE": np.mean(np.abs(e)), "Bad3": 100.0 * np.count_nonzero(np.abs(e) > 3) / e.size,
            "Median": np.median(e), "Coverage": scored.sum() / keep.sum()}


def test_confident_scores_are_noc_scores_on_the_masks_pixels(scored):
    ds, est_root, masks = scored
    ev = evaluate_dataset(ds, est_root, valid="confident")
    assert ev.valid == ("confident",)
    by = {(s.modality, s.sample): s.metrics for s in ev.samples}
    assert sorted(by) == [("CT", "001"), ("CT", "002"), ("CT", "003"), ("RGB", "003")]
    assert {s.valid for s in ev.samples} == {"confident"} and not any(s.include_occlusions for s in ev.samples)
    n_black = []
    for exp, frames in index_dataset(ds):
        for f in frames:
            est = pngio.read_uint16(est_root / exp / f"{f.name}.png") / 256.0
            for modality in f.references:
                folder = f.references[modality]
                ref = pngio.decode_subpixel(pngio.read_uint16(folder / "Disparity" / f"{f.name}.png"))
                occ = occlusion_from_bgr(pngio.read_bgr8(folder / "OcclusionL" / f"{f.name}.png"), "left")
                keep = (occ == V) & masks[f.id] & np.isfinite(ref)
                want = _numpy_metrics(est, ref, keep)
                got = by[(modality, f.name)]
                assert got["Coverage"] == want["n_scored"] / want["n_valid"]
                for name in ("RMS", "EPE", "Bad3", "Median"):
                    assert got[name] == pytest.approx(want[name], rel=1e-12, abs=1e-12), name
                # The noc score of a reference whose other pixels are blue is the same, every metric.
                maps = f.read_reference(modality)
                maps.occlusion_left = np.where(masks[f.id], maps.occlusion_left, B).astype(np.uint8)
                assert evaluate_sample(est, maps, f.read_stereo(), include_occlusions=False) == got
                noc = next(s.metrics for s in evaluate_dataset(ds, est_root, valid="noc").samples
                           if (s.modality, s.sample) == (modality, f.name))
                assert noc["Coverage"] != got["Coverage"]  # the mask does change the set
                n_black.append((want["n_valid"], int(((occ == V) & np.isfinite(ref)).sum())))
    # About half of each frame's black pixels with a reference are kept.
    assert all(0.35 * black < kept < 0.65 * black for kept, black in n_black), n_black


def test_confident_with_the_other_settings_rows_table_and_files(scored, tmp_path, capsys):
    ds, est_root, _ = scored
    ev = evaluate_dataset(ds, est_root, valid="all")
    assert ev.valid == ("occ", "noc", "confident") == valid_settings("confident,noc,occ")
    alone = evaluate_dataset(ds, est_root, valid=["confident"])
    default = evaluate_dataset(ds, est_root)
    assert [s for s in ev.samples if s.valid == "confident"] == alone.samples
    assert [s for s in ev.samples if s.valid != "confident"] == default.samples
    assert [s.valid for s in ev.samples[:6]] == ["occ", "occ", "noc", "noc", "confident", "confident"]
    rows = {(r.experiment, r.modality, r.valid): r for r in ev.summary()}
    assert len(rows) == 9 and rows[("Experiment_1", "CT", "confident")].n_samples == 2
    # Table: per metric, not included, included, confident.
    label, cells = ev.table_rows()[0]
    assert label == "Experiment_1 - CT" and len(cells) == 9
    r = rows[("Experiment_1", "CT", "confident")]
    assert cells[2] == f"{r.mean['Bad3']:.2f} (±{r.std['Bad3']:.2f})"
    assert cells[:2] == default.table_rows()[0][1][:2]
    head = ev.markdown_table().splitlines()[0]
    assert head.startswith("| | Bad3 (%), occlusions not included | Bad3 (%), occlusions included | "
                           "Bad3 (%), confident pixels | RMSE 3D (mm), occlusions not included")
    assert ev.text_table().splitlines()[1].split()[:4] == ["Occlusions:", "not", "included", "included"]

    out = tmp_path / "out"
    assert cli.main(["evaluate", str(ds), str(est_root), "--valid", "all", "--out", str(out)]) == 0
    assert "confident" in capsys.readouterr().out
    assert sorted(p.name for p in (out / "Experiment_2/RGB").iterdir()) == [
        "disparity_error_confident.csv", "disparity_error_noc.csv", "disparity_error_occ.csv"]
    summary = list(csv.DictReader(io.StringIO((out / "disparity_error_summary.csv").read_text(encoding="utf-8"))))
    assert [(s["Experiment"], s["Modality"], s["Valid"]) for s in summary][:3] == [
        ("Experiment_1", "CT", "occ"), ("Experiment_1", "CT", "noc"), ("Experiment_1", "CT", "confident")]
    row = next(s for s in summary if s["Valid"] == "confident" and s["Modality"] == "RGB")
    assert float(row["RMS"]) == rows[("Experiment_2", "RGB", "confident")].mean["RMS"]
    assert "occ" not in summary[0]


def test_default_output_is_unchanged_and_reads_no_mask(scored, tmp_path, capsys):
    ds, est_root, _ = scored
    bare = tmp_path / "bare"
    shutil.copytree(ds, bare, ignore=shutil.ignore_patterns("Uncertainty"))
    outputs = []
    for dataset, extra in ((ds, []), (bare, []), (ds, ["--valid", "occ,noc"])):
        out = tmp_path / f"out{len(outputs)}"
        assert cli.main(["evaluate", str(dataset), str(est_root), "--out", str(out), *extra]) == 0
        printed = capsys.readouterr().out
        outputs.append((printed, {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*") if p.is_file()}))
    assert outputs[0] == outputs[1] == outputs[2]
    printed, files = outputs[0]
    assert printed.splitlines()[1].split() == ["Occlusions:"] + ["not", "included", "included"] * 3
    assert "confident" not in printed and not any("confident" in name for name in files)
    summary = files["disparity_error_summary.csv"].decode().splitlines()
    assert summary[0].startswith("Experiment,Modality,occ,Samples,RMS,")
    assert [line.split(",")[2] for line in summary[1:]] == ["True", "False"] * 3


def test_missing_mask_is_one_error_naming_it_before_any_output(scored, tmp_path, capsys):
    ds, est_root, _ = scored
    missing = ds / "Uncertainty/Experiment_1/Confident/002.png"
    missing.unlink()
    with pytest.raises(InputError) as err:
        evaluate_dataset(ds, est_root, valid="confident")
    assert str(err.value) == (f"{missing}: confident mask not found (1 of 3 frame(s) lack one; the confident "
                              "setting reads the masks servct-reg build writes, "
                              "Uncertainty/<Experiment>/Confident/<id>.png)")
    out = tmp_path / "out"
    assert cli.main(["evaluate", str(ds), str(est_root), "--valid", "confident", "--out", str(out)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err == f"servct-reg: error: {err.value}\n"
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["ds", "est"]
    # The default settings do not need it.
    assert cli.main(["evaluate", str(ds), str(est_root)]) == 0


@pytest.mark.parametrize("bad, message", [
    (np.full((24, 32), 7, np.uint8), "confident mask holds 7 at row 0, column 0 (only 0 and 255 are allowed)"),
    (np.zeros((24, 32), np.uint16), "expected an 8-bit single-channel PNG (0 or 255), got 16-bit 1-channel"),
    (np.zeros((24, 31), np.uint8), "image is 31x24 but the calibration is for 32x24"),
])
def test_a_bad_mask_is_an_error_naming_it(scored, bad, message):
    ds, est_root, _ = scored
    path = ds / "Uncertainty/Experiment_2/Confident/003.png"
    (pngio.write_uint16 if bad.dtype == np.uint16 else pngio.write_gray8)(path, bad)
    with pytest.raises(InputError) as err:
        evaluate_dataset(ds, est_root, valid="confident")
    assert str(err.value) == f"{path}: {message}"


def test_settings_are_checked(scored, capsys):
    ds, est_root, _ = scored
    for bad in ("", "noc,bogus", [], "all,noc"):
        with pytest.raises(InputError, match="^valid: must be among occ, noc, confident"):
            valid_settings(bad)
    assert cli.main(["evaluate", str(ds), str(est_root), "--valid", "nocc"]) == 2
    assert capsys.readouterr().err.startswith("servct-reg: error: valid: must be among")
    with pytest.raises(InputError, match="include_occlusions=False"):
        evaluate_sample(np.zeros((24, 32)), small_dataset()[0].frames[0].references["CT"],
                        small_dataset()[0].frames[0].stereo, include_occlusions=True,
                        confident=np.ones((24, 32), bool))

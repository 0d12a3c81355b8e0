"""``servct-reg build`` end to end on the phantom's case folder (ground truth: the
phantom): the layout it writes, byte-identical reruns, and refusals."""

import json

import numpy as np

from servct_reg.cli import main
from servct_reg.dataset import read_dataset
from servct_reg.pngio import decode_subpixel, read_png, read_uint16
from servct_reg.reference import Occlusion


def _files(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_build_writes_the_dataset_and_reruns_identically(phantom_expt1, tmp_path, capsys):
    case = str(phantom_expt1.result.case_path)
    out = tmp_path / "dataset"
    assert main(["build", case, "--out", str(out), "--starts", "2"]) == 0
    printed = capsys.readouterr().out
    assert "Experiment_1 frame 001: 2/2 inliers" in printed

    files = _files(out)
    for name in ("Experiment_1/Left_rectified/001.png", "Experiment_1/Rectified_calibration/001.json",
                 "Experiment_1/Reference_CT/Disparity/001.png", "Experiment_1/Reference_CT/OcclusionR/001.png",
                 "Uncertainty/Experiment_1/DisparityStd/001.png", "Uncertainty/Experiment_1/DepthStd/001.png",
                 "Overlays/Experiment_1/001_blend.png", "Overlays/Experiment_1/001_edges.png",
                 "build_report.json", "manifest.json", "timings.json"):
        assert name in files, name
    frame = read_dataset(out)[0].frames[0]
    assert np.isfinite(frame.references["CT"].disparity).mean() > 0.9
    report = json.loads(files["build_report.json"])
    f = report["cases"][0]["frames"][0]
    assert f["consensus"]["n_alignments"] == 2 and f["alignment_source"] == "auto"
    assert f["endoscope"]["tip_rule"] == "hint"  # the left mark tells the tip end, as in `segment`
    manifest = json.loads(files["manifest.json"])[0]
    assert "frames/001/ct.nii.gz" in manifest["inputs_sha256"] and manifest["options"]["align"]["n_starts"] == 2
    std = decode_subpixel(read_uint16(out / "Uncertainty/Experiment_1/DisparityStd/001.png"))
    assert np.nanmedian(std) < 0.5
    # The confident mask (default 1 px): 8-bit 0/255, black pixels with a reference only, whose
    # stored DisparityStd is at most the threshold (to its 1/512 rounding; 0 = below 1/512).
    confident = read_png(out / "Uncertainty/Experiment_1/Confident/001.png")
    assert confident.dtype == np.uint8 and set(np.unique(confident)) <= {0, 255}
    kept = confident == 255
    ct = frame.references["CT"]
    assert not (kept & ((ct.occlusion_left != Occlusion.VALID) | np.isnan(ct.disparity))).any()
    assert np.all(np.nan_to_num(std[kept]) <= 1.0 + 1 / 512)
    assert f["confident"]["max_std_px"] == 1.0 == manifest["options"]["confident_max_std_px"]
    assert f["confident"]["kept_px"] == kept.sum() and 0.5 < f["confident"]["kept_fraction"] <= 1

    # the same inputs and seed give the same bytes (timings aside)
    again = tmp_path / "again"
    assert main(["build", case, "--out", str(again), "--starts", "2"]) == 0
    second = _files(again)
    assert files.keys() == second.keys()
    assert [k for k in files if k != "timings.json" and files[k] != second[k]] == []

    # an existing output is refused, and left as it was
    capsys.readouterr()
    assert main(["build", case, "--out", str(out), "--starts", "2"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert _files(out) == files

"""``servct-reg build`` with a textured scan (Experiment 2; ground truth: the phantom):
the scan registered to each frame's CT surface, Reference_RGB beside Reference_CT, the
scan's residuals, and both references against the phantom's truth."""

import json

import numpy as np
import pytest

from servct_reg import frames
from servct_reg.cli import main
from servct_reg.dataset import read_dataset
from servct_reg.evaluate import evaluate_dataset
from servct_reg.phantom.scoring import reference_error, true_maps
from servct_reg.pipeline import load_calibration
from servct_reg.reference import Occlusion
from servct_reg.scan.io import read_scan


@pytest.fixture(scope="module")
def built(phantom_expt2, tmp_path_factory):
    out = tmp_path_factory.mktemp("build_scan") / "dataset"
    assert main(["build", str(phantom_expt2.result.case_path), "--out", str(out), "--starts", "2"]) == 0
    return out


def test_layout_and_report(built, phantom_expt2):
    fid = f"{phantom_expt2.case.frames[0].id:03d}"
    for name in (f"Experiment_2/Reference_RGB/Disparity/{fid}.png", f"Experiment_2/Reference_RGB/OcclusionL/{fid}.png",
                 f"Experiment_2/Reference_CT/Disparity/{fid}.png", f"Scan/Experiment_2/{fid}_residual.ply",
                 f"Scan/Experiment_2/{fid}_residual.png"):
        assert (built / name).is_file(), name
    f = json.loads((built / "build_report.json").read_text())["cases"][0]["frames"][0]
    assert f["scan"]["overlap_fraction"] > 0.9 and f["scan"]["inlier_rmse_mm"] < 0.3
    # auto: the bare kidney view lacks texture, but the texture score can use only ~5 % of the small
    # preset's scan (its 0.7 mm vertices blur the vessels), under the 10 % auto asks: not used.
    t = f["texture"]
    assert t["mode"] == "auto" and t["view_texture_fraction"] < 0.25 and t["scan_textured_fraction"] < 0.1
    assert t["used"] is False
    manifest = json.loads((built / "manifest.json").read_text())[0]
    assert {"scan/scan.obj", "scan/scan.mtl", "scan/scan_texture.png"} <= set(manifest["inputs_sha256"])


def test_registration_against_the_truth(built, phantom_expt2):
    """Truth: the phantom's ct_from_scan. The small preset's 1.1 mm voxels put the CT
    surface about 0.3 mm outside the true one, which the registration follows."""
    f = json.loads((built / "build_report.json").read_text())["cases"][0]["frames"][0]
    ct_from_scan = np.asarray(f["scan"]["ct_from_scan"])
    truth = phantom_expt2.truth.frames[0].ct_from_scan
    scan = read_scan(phantom_expt2.case.scan)
    d = frames.apply(ct_from_scan, scan.vertices) - frames.apply(truth, scan.vertices)
    assert np.sqrt(np.mean(np.sum(d**2, axis=1))) < 0.5
    r = ct_from_scan[:3, :3] @ truth[:3, :3].T
    assert np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))) < 0.1


def test_both_references_against_the_truth(built, phantom_expt2):
    """Truth: the phantom's true maps. Every pixel each reference marks valid (black) is scored."""
    case, truth = phantom_expt2.case, phantom_expt2.truth
    frame = read_dataset(built)[0].frames[0]
    tm = true_maps(truth, truth.frame(frame.id), load_calibration(case))
    errors = {}
    for modality, maps in frame.references.items():
        errors[modality] = reference_error(maps.disparity, maps.depth_left, maps.occlusion_left, tm)
    assert set(errors) == {"CT", "RGB"}
    for e in errors.values():
        assert e.median_abs_disparity_px < 0.5 and e.bad3_pct < 2.0
    rgb = frame.references["RGB"]
    valid = rgb.occlusion_left == Occlusion.VALID
    assert 0.3 < valid.mean() < np.mean(frame.references["CT"].occlusion_left == Occlusion.VALID)
    assert np.all(np.isnan(rgb.disparity[rgb.occlusion_left == Occlusion.NO_REFERENCE]))


def test_evaluate_scores_against_both_references(built):
    ds = read_dataset(built)
    est = built.parent / "estimates" / "Experiment_2"
    est.mkdir(parents=True)
    from servct_reg import pngio

    for f in ds[0].frames:  # the CT reference itself as the estimate: exact against CT, not against RGB
        encoded, _ = pngio.encode_subpixel(f.references["CT"].disparity)
        pngio.write_uint16(est / f"{f.name}.png", encoded)
    evaluation = evaluate_dataset(built, est.parent)
    rows = {(r.modality, r.include_occlusions): r for r in evaluation.summary()}
    assert {m for m, _ in rows} == {"CT", "RGB"}
    ct, rgb = rows[("CT", False)], rows[("RGB", False)]
    assert ct.mean["RMS"] < 0.01 and ct.mean["Bad3"] == 0.0  # the estimate is the CT reference (16-bit steps)
    assert rgb.mean["RMS"] > 0.05  # and differs from the scan's reference, as two references do
    assert "Experiment_2 - RGB" in evaluation.text_table()

"""SGBM and quasi-dense (Stereo-UCL) baselines on analytic scenes.

Ground truth is analytic: a textured plane, fronto-parallel or slanted,
rendered by the core ray caster, whose disparity follows from the plane
equation. The rig has cx1 - cx2 = 8 px, so the search range must start there.
"""

from __future__ import annotations

import numpy as np
import pytest

from dataset_helpers import make_stereo, plane_frame
from servct_reg import cli, pngio
from servct_reg.baselines import (
    QuasiDenseOptions, SGBMOptions, quasidense_disparity, sgbm_disparity, write_baseline,
)
from servct_reg.dataset import Experiment, write_dataset
from servct_reg.errors import InputError
from servct_reg.evaluate import evaluate_dataset
from servct_reg.reference import Occlusion

W, H = 160, 128


def _stereo():
    return make_stereo(w=W, h=H, f=200.0, b=5.0, cx1=82.0, cx2=74.0, cy=63.5)


def _errors(estimate, frame):
    maps = frame.references["CT"]
    valid = maps.occlusion_left == Occlusion.VALID
    ok = np.isfinite(estimate) & valid
    return np.abs(estimate - maps.disparity)[ok], ok.sum() / valid.sum()


@pytest.fixture(scope="module")
def slanted():
    return plane_frame(1, _stereo(), tilt_deg=20.0, z0=50.0, seed=3)  # d from 25.2 to 31.0 px


@pytest.fixture(scope="module")
def fronto():
    return plane_frame(2, _stereo(), tilt_deg=0.0, z0=50.0, seed=4)  # d = 200 * 5 / 50 + 8 = 28 px


def test_sgbm_recovers_slanted_plane(slanted):
    est = sgbm_disparity(slanted.left_bgr, slanted.right_bgr, slanted.stereo, SGBMOptions(num_disparities=32))
    err, coverage = _errors(est, slanted)
    assert coverage > 0.8
    assert np.median(err) < 0.2 and np.percentile(err, 95) < 0.5
    assert np.all(np.isnan(est[:, :8]))  # no match left of minDisparity = 8 columns


def test_sgbm_fronto_parallel_exact_disparity(fronto):
    est = sgbm_disparity(fronto.left_bgr, fronto.right_bgr, fronto.stereo, SGBMOptions(num_disparities=32))
    err, coverage = _errors(est, fronto)
    assert coverage > 0.8 and np.median(err) < 0.1


def test_quasidense_recovers_slanted_plane(slanted):
    est = quasidense_disparity(slanted.left_bgr, slanted.right_bgr)
    err, coverage = _errors(est, slanted)
    assert coverage > 0.6
    # Integer matches: rounding alone gives a median near 0.25 and a maximum of 0.5.
    assert np.median(err) < 0.4 and np.mean(err > 1) < 0.01
    assert np.all(est[np.isfinite(est)] == np.round(est[np.isfinite(est)]))


def test_quasidense_sign_and_offset_on_integer_disparity(fronto):
    """On an exact 28 px plane a sign flip, a missed cx1 - cx2 or an off-by-one shows at once."""
    est = quasidense_disparity(fronto.left_bgr, fronto.right_bgr)
    err, coverage = _errors(est, fronto)
    assert coverage > 0.6 and np.mean(err == 0) > 0.95


def test_quasidense_row_offset_filter(fronto):
    # Ground truth: analytic (the 28 px plane). The right image is moved down by 2 rows, so
    # every true match is 2 rows off: a filter at 1 row must drop nearly all of them, one at
    # 3 rows must keep them; ignoring max_row_offset would keep them in both.
    shifted = np.zeros_like(fronto.right_bgr)
    shifted[2:] = fronto.right_bgr[:-2]
    strict = quasidense_disparity(fronto.left_bgr, shifted, QuasiDenseOptions(max_row_offset=1))
    loose = quasidense_disparity(fronto.left_bgr, shifted, QuasiDenseOptions(max_row_offset=3))
    _, coverage_loose = _errors(loose, fronto)
    _, coverage_strict = _errors(strict, fronto)
    assert coverage_loose > 0.5 and coverage_strict < 0.05 * coverage_loose
    assert np.all(np.isfinite(loose)[np.isfinite(strict)])  # the strict set is a subset
    err, _ = _errors(loose, fronto)
    assert np.mean(err == 0) > 0.9  # the kept matches are the true ones, 28 px along the row


def test_bad_options_and_images():
    with pytest.raises(InputError, match="multiple of 16"):
        SGBMOptions(num_disparities=50)
    with pytest.raises(InputError, match="odd"):
        SGBMOptions(block_size=4)
    st = _stereo()
    with pytest.raises(InputError, match="left image: image is 100x128"):
        sgbm_disparity(np.zeros((H, 100, 3), np.uint8), np.zeros((H, 100, 3), np.uint8), st)


def test_cli_baselines_then_evaluate(tmp_path, slanted, fronto, capsys):
    write_dataset(tmp_path / "ds", [Experiment("Experiment_1", [slanted]), Experiment("Experiment_2", [fronto])])
    for method in ("sgbm", "quasidense"):
        out = tmp_path / method
        argv = ["baseline", str(tmp_path / "ds"), "--method", method, "--out", str(out), "--num-disparities", "32"]
        assert cli.main(argv) == 0
        assert sorted(str(p.relative_to(out)) for p in out.rglob("*.png")) == [
            "Experiment_1/001.png", "Experiment_2/002.png"]
        ev = evaluate_dataset(tmp_path / "ds", out)
        for row in ev.summary():
            assert row.mean["Bad3"] < 1.0 and row.mean["RMS"] < 1.0, (method, row)
            assert row.mean["Coverage"] > 0.5
    capsys.readouterr()
    assert cli.main(["baseline", str(tmp_path / "ds"), "--method", "sgbm", "--out", str(tmp_path / "sgbm")]) == 2
    assert "output already exists" in capsys.readouterr().err
    before = (tmp_path / "sgbm/Experiment_1/001.png").read_bytes()
    assert cli.main(["baseline", str(tmp_path / "ds"), "--method", "sgbm", "--out", str(tmp_path / "sgbm"),
                     "--num-disparities", "32", "--force"]) == 0
    assert (tmp_path / "sgbm/Experiment_1/001.png").read_bytes() == before  # deterministic
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "quasidense", "sgbm"]


@pytest.mark.parametrize("flat", [False, True])
def test_write_baseline_encodes_like_the_reference(tmp_path, fronto, flat):
    write_dataset(tmp_path / "ds", [Experiment("Experiment_1", [fronto])])
    report = write_baseline(tmp_path / "ds", tmp_path / "est", "sgbm", flat=flat)
    raw = pngio.read_uint16(tmp_path / ("est/002.png" if flat else "est/Experiment_1/002.png"))
    assert [p.name for p in (tmp_path / "est").iterdir()] == ["002.png" if flat else "Experiment_1"]
    direct = sgbm_disparity(fronto.left_bgr, fronto.right_bgr, fronto.stereo)
    assert np.array_equal(raw, pngio.encode_subpixel(direct)[0])
    assert report.coverage["Experiment_1/002"] == pytest.approx(np.isfinite(direct).mean())

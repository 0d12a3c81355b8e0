"""The confident mask (paper sections 2.7 and 3) that the build writes beside the
uncertainty maps: its pixels, its file, the option and the build command's flags.

Ground truth is hand-made: a 3x5 sigma and occlusion map whose confident pixels are
listed by hand (threshold inclusive, undefined sigma, references beyond the 16-bit
range).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from dataset_helpers import small_dataset
from servct_reg import pngio
from servct_reg.dataset import ReferenceMaps, index_dataset, write_dataset
from servct_reg.errors import InputError
from servct_reg.pipeline import BuildOptions
from servct_reg.pipeline.extras import confident_mask, frame_confident, write_uncertainty
from servct_reg.reference import Occlusion

V, OC, Y, B = Occlusion.VALID, Occlusion.OCCLUDED, Occlusion.OUTSIDE, Occlusion.NO_REFERENCE
NAN = np.nan


# -- the mask and its writer --------------------------------------------------------------
def _hand_maps():
    """Occlusion codes, reference disparity and sigma (px) of a 3x5 frame, and the
    pixels confident at 1 px, by hand."""
    occ = np.array([[V, V, V, V, V],
                    [V, OC, Y, B, V],
                    [V, V, V, V, V]], dtype=np.uint8)
    disparity = np.full((3, 5), 10.0)
    disparity[2, 0] = NAN  # black, no reference
    disparity[2, 1] = 300.0  # black, beyond the 16-bit range: written as 0 (no reference)
    sigma = np.array([
        [0.5, 1.0, np.nextafter(1.0, 2.0), NAN, 0.001],  # kept, kept (boundary), above, undefined, kept
        [0.1, 0.1, 0.1, 0.1, 2.0],                        # kept, red, yellow, blue, above
        [0.1, 0.1, 0.0, 1.0, np.inf]])                    # no ref, no ref, kept (0), kept, undefined
    kept = np.zeros((3, 5), bool)
    for r, c in ((0, 0), (0, 1), (0, 4), (1, 0), (2, 2), (2, 3)):
        kept[r, c] = True
    return occ, disparity, sigma, kept


def test_confident_mask_by_hand_threshold_inclusive():
    occ, disparity, sigma, kept = _hand_maps()
    assert confident_mask(occ, disparity, sigma, 1.0).tolist() == kept.tolist()
    # A larger threshold adds exactly the black pixels with a reference whose sigma it now covers.
    wider = kept.copy()
    wider[0, 2] = wider[1, 4] = True
    assert confident_mask(occ, disparity, sigma, 2.0).tolist() == wider.tolist()
    # Just below 0.5 px drops (0, 0) and (0, 1), (2, 3) too.
    narrower = kept.copy()
    narrower[0, 0] = narrower[0, 1] = narrower[2, 3] = False
    assert confident_mask(occ, disparity, sigma, np.nextafter(0.5, 0.0)).tolist() == narrower.tolist()


def _result(fid, occ, disparity, sigma):
    """The parts of a FrameResult the writers read."""
    maps = ReferenceMaps(disparity, disparity, disparity, occ, occ)
    return SimpleNamespace(id=fid, frame=SimpleNamespace(references={"CT": maps}),
                           uncertainty=SimpleNamespace(disparity_std=sigma, depth_std=2 * sigma), figures={})


def test_writer_writes_the_mask_as_8bit_0_255_beside_the_std_maps(tmp_path):
    occ, disparity, sigma, kept = _hand_maps()
    result = _result(7, occ, disparity, sigma)
    mask = frame_confident(result, 1.0)
    # The report's figures: the threshold and the kept share of the 10 black pixels with a reference.
    assert result.figures["confident"] == {"max_std_px": 1.0, "valid_px": 10, "kept_px": 6, "kept_fraction": 0.6}
    for folder in (tmp_path / "a", tmp_path / "b"):
        write_uncertainty(folder, "Experiment_1", result, mask)
    path = tmp_path / "a/Uncertainty/Experiment_1/Confident/007.png"
    image = pngio.read_png(path)
    assert image.dtype == np.uint8 and image.ndim == 2
    assert image.tolist() == np.where(kept, 255, 0).tolist()
    assert path.read_bytes() == (tmp_path / "b/Uncertainty/Experiment_1/Confident/007.png").read_bytes()
    # The std maps are written as before: DisparityStd x256 with 0 = undefined.
    std = pngio.read_uint16(tmp_path / "a/Uncertainty/Experiment_1/DisparityStd/007.png")
    assert std[0].tolist() == [128, 256, 256, 0, 0] and std[2, 2] == 0  # 0.001 and 0 are "undefined" there
    # No threshold: no mask, and the report says so.
    result = _result(8, occ, disparity, sigma)
    assert frame_confident(result, None) is None
    assert result.figures["confident"] == {"max_std_px": None}
    write_uncertainty(tmp_path / "c", "Experiment_1", result, None)
    assert sorted(p.name for p in (tmp_path / "c/Uncertainty/Experiment_1").iterdir()) == ["DepthStd",
                                                                                          "DisparityStd"]


def test_the_written_mask_reads_back_through_the_dataset_reader(tmp_path):
    """Written through write_dataset's extras (the build's path), read by FrameFiles."""
    experiments = small_dataset(seed=5)
    rng = np.random.default_rng(5)
    results = {}
    for exp in experiments:
        for frame in exp.frames:
            ct = frame.references["CT"]
            sigma = rng.uniform(0, 2, ct.shape)
            results[frame.id] = (exp.name, _result(frame.id, ct.occlusion_left, ct.disparity, sigma))

    masks = {fid: frame_confident(r, 0.75) for fid, (_, r) in results.items()}

    def extras(tmp):
        for fid, (exp_name, r) in results.items():
            write_uncertainty(tmp, exp_name, r, masks[fid])

    write_dataset(tmp_path / "ds", experiments, extras=extras)
    frames = [f for _, fs in index_dataset(tmp_path / "ds") for f in fs]
    assert [f.id for f in frames] == [1, 2, 3]  # Uncertainty/ is not an experiment
    for f in frames:
        read = f.read_confident(f.read_stereo())
        assert read.dtype == bool and np.array_equal(read, masks[f.id])
        _, r = results[f.id]
        ct = r.frame.references["CT"]
        expected = (ct.occlusion_left == V) & np.isfinite(ct.disparity) & (r.uncertainty.disparity_std <= 0.75)
        assert np.array_equal(read, expected) and 0 < read.sum() < (ct.occlusion_left == V).sum()


# -- the option and the build command's flags ------------------------------------------------
def test_build_option_and_flags():
    from servct_reg.cli import build_parser
    from servct_reg.commands import build

    assert BuildOptions().confident_max_std_px == 1.0
    BuildOptions(confident_max_std_px=None)
    BuildOptions(confident_max_std_px=0.25)
    for bad in (0, -1.0, NAN, "1"):
        with pytest.raises(InputError, match="^confident_max_std_px: "):
            BuildOptions(confident_max_std_px=bad)

    def options(*extra):
        return build.options_from_args(build_parser().parse_args(["build", "c.toml", "--out", "o", *extra]))

    assert options().confident_max_std_px == BuildOptions().confident_max_std_px
    assert options("--confident-max-std", "0.5").confident_max_std_px == 0.5
    assert options("--no-confident").confident_max_std_px is None
    with pytest.raises(SystemExit):
        options("--no-confident", "--confident-max-std", "0.5")

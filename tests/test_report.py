"""The QA report (servct_reg.report, docs/report.md), opened in a real headless Chromium.

Ground truth: the dataset built from both small-preset phantom cases (``small_build``,
tests/conftest.py) with the baselines computed by the project's own ``write_baseline``;
the tables are checked against ``evaluate_dataset`` run here, the truth section against
the ``truth_error.json`` written here the way the demo writes it (from
``servct_reg.demo.reference_accuracy``, i.e. from the phantom's truth), the error images
against estimate - reference recomputed with NumPy from the files. The command's input
and output checks use small random datasets (tests/dataset_helpers.py).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from dataset_helpers import small_dataset
from servct_reg import cli, pngio
from servct_reg.dataset import index_dataset, write_dataset
from servct_reg.errors import InputError
from servct_reg.evaluate import VALID_SETTINGS, evaluate_dataset
from servct_reg.jsonio import to_jsonable
from servct_reg.report import write_report
from servct_reg.report.figures import NO_VALUE_BGR, signed_error_bgr

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
#: Set to a folder (docs/figures) to save there the viewport screenshots docs/report.md shows.
FIGURES_ENV = "SERVCT_REPORT_FIGURES"
#: Those screenshots: file name and the element scrolled to the top (None: the page's top).
FIGURES = (("report_page.png", None), ("report_frame.png", "frame-002-reference"),
           ("report_errors.png", "frame-002-errors"))
METHODS = ("sgbm", "quasidense")


def write_truth_error(path, rows) -> None:
    """truth_error.json as ``servct_reg.demo.run_demo`` writes it."""
    from servct_reg.demo import truth_error_document

    path.write_text(json.dumps(to_jsonable(truth_error_document(rows)), indent=2) + "\n", encoding="utf-8")


class Report:
    def __init__(self, dataset, estimates, truth_path, index):
        self.dataset, self.estimates, self.truth_path, self.index = dataset, estimates, truth_path, index
        self.folder = index.parent


@pytest.fixture(scope="module")
def report(small_build, phantom_expt1, phantom_expt2, tmp_path_factory):
    from servct_reg.baselines import write_baseline
    from servct_reg.demo import reference_accuracy

    root = tmp_path_factory.mktemp("report")
    estimates = [root / "estimates" / m for m in METHODS]
    for method, folder in zip(METHODS, estimates):
        write_baseline(small_build.out, folder, method)
    rows = []
    for phantom in (phantom_expt1, phantom_expt2):
        rows += reference_accuracy(phantom.case, small_build.result, phantom.truth)
    truth_path = root / "truth_error.json"
    write_truth_error(truth_path, rows)
    index = write_report(small_build.out, estimates, out=root / "report", truth_error=truth_path)
    return Report(small_build.out, estimates, truth_path, index)


def _open_in_chromium(index: Path, figures: Path | None = None):
    """Load the page; return (console errors, page errors, images' natural widths, full-page PNG bytes, texts)."""
    from playwright.sync_api import sync_playwright

    console, page_errors = [], []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 860})
            page.on("console", lambda m: console.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: page_errors.append(str(e)))
            page.goto(index.resolve().as_uri(), wait_until="load")
            images = page.evaluate("Array.from(document.images).map(i => [i.getAttribute('src'), i.complete, "
                                   "i.naturalWidth, i.naturalHeight])")
            frames = page.eval_on_selector_all("section.frame", "els => els.map(e => [e.dataset.frame, "
                                               "e.dataset.experiment, e.dataset.confidence])")
            tables = page.evaluate("""() => {
                const out = {};
                for (const t of document.querySelectorAll('table.evaluation')) {
                    out[t.dataset.experiment] = Array.from(t.querySelectorAll('tbody tr')).map(
                        r => Array.from(r.children).map(c => c.textContent));
                }
                return out;
            }""")
            truth_rows = page.eval_on_selector_all("table.truth-error tbody tr", "rs => rs.map(r => "
                                                   "Array.from(r.children).map(c => c.textContent))")
            truth_head = page.eval_on_selector_all("table.truth-error thead tr:last-child th",
                                                   "hs => hs.map(h => h.textContent)")
            full = page.screenshot(full_page=True)
            for name, element in FIGURES if figures is not None else ():
                page.evaluate(f"document.getElementById('{element}').scrollIntoView()" if element else
                              "window.scrollTo(0, 0)")
                page.screenshot(path=str(figures / name))
                _save_small(figures / name)
        finally:
            browser.close()
    return console, page_errors, images, full, frames, tables, truth_rows, truth_head


def _save_small(png: Path, width: int = 880) -> None:
    """Downscale a screenshot for docs/figures (kept well under 400 KB)."""
    image = cv2.imread(str(png), cv2.IMREAD_COLOR)
    h, w = image.shape[:2]
    small = cv2.resize(image, (width, round(h * width / w)), interpolation=cv2.INTER_AREA)
    pngio.write_bgr8(png, small)


@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} is not installed "
                    "(scripts/ensure-chromium.sh, run by make setup, installs it)")
def test_report_opens_in_chromium_with_every_image_and_the_evaluations_numbers(report, small_build):
    figures = os.environ.get(FIGURES_ENV)
    console, page_errors, images, full, frames, tables, truth_rows, truth_head = _open_in_chromium(
        report.index, Path(figures).resolve() if figures else None)
    assert console == [] and page_errors == []

    # Every image loads, and the page shows exactly the PNGs written beside it (relative links).
    assert images and all(complete and w > 0 and h > 0 for _, complete, w, h in images), images
    assert {src for src, *_ in images} == {p.name for p in report.folder.glob("*.png")}
    assert all("/" not in src and ":" not in src for src, *_ in images)

    shot = cv2.imdecode(np.frombuffer(full, np.uint8), cv2.IMREAD_COLOR)
    assert shot.shape[0] > 2000 and shot.std() > 30  # a long page of images, not a blank one
    assert np.mean(np.all(shot > 245, axis=-1)) < 0.9  # a blank page is all (near) white

    # One section per frame of the dataset, with the build's own confidence.
    expected = [(f.name, exp, small_build.result.frame(f.id).consensus.confidence)
                for exp, fs in index_dataset(report.dataset) for f in fs]
    assert [tuple(f) for f in frames] == expected

    # The paper-layout tables hold the numbers evaluate computes (every setting: the build wrote masks).
    for folder in report.estimates:
        evaluation = evaluate_dataset(report.dataset, folder, valid=VALID_SETTINGS)
        for label, cells in evaluation.table_rows():
            experiment, modality = label.split(" - ")
            shown = [row for row in tables[experiment] if row[0] == f"{folder.name} - {modality}"]
            assert shown == [[f"{folder.name} - {modality}", *cells]]
    assert sum(len(rows) for rows in tables.values()) == len(METHODS) * 3  # Expt. 1 CT; Expt. 2 CT and RGB

    # The truth section shows truth_error.json's figures, read, not recomputed.
    doc = json.loads(report.truth_path.read_text())["frames"]
    assert [row[0] for row in truth_rows] == sorted(doc)
    rms = 3 + truth_head.index("RMS (px)")  # the first RMS (px): whole image's
    for row in truth_rows:
        assert row[rms] == f"{doc[row[0]]['whole_image']['rms_disparity_px']:.2f}"
        assert row[2] == doc[row[0]]["confidence"]


def test_error_images_are_estimate_minus_reference_grey_where_not_scored(report):
    # Recomputed from the files with NumPy: the estimate PNG / 256 minus the reference.
    for exp, frames in index_dataset(report.dataset):
        for f in frames:
            for i, folder in enumerate(report.estimates, start=1):
                raw = pngio.read_uint16(folder / exp / f"{f.name}.png").astype(np.float64) / 256
                for modality in f.references:
                    ref = pngio.read_uint16(f.map_path(modality, "Disparity")).astype(np.float64) / 256
                    blue = np.all(pngio.read_bgr8(f.map_path(modality, "OcclusionL")) == (255, 0, 0), axis=-1)
                    scored = ~blue & (ref > 0) & (raw > 0) & (raw != 255)
                    err = raw - ref
                    image = pngio.read_bgr8(report.folder / f"{f.name}_error_{i}_{modality}.png")
                    grey = np.all(image == NO_VALUE_BGR, axis=-1)
                    assert np.array_equal(grey, ~scored)
                    b, g, r = (image[..., k].astype(int) for k in range(3))
                    assert np.all(r[scored & (err > 0.1)] == 255) and np.all(b[scored & (err > 0.1)] < 255)
                    assert np.all(b[scored & (err < -0.1)] == 255) and np.all(r[scored & (err < -0.1)] < 255)
                    clipped = scored & (np.abs(err) >= 10)
                    assert np.all(g[clipped] == 0)  # pure red or blue at and beyond 10 px
                    assert np.count_nonzero(scored) > 1000  # not a vacuous comparison


def test_signed_error_colours_on_known_values():
    # Analytic: linear from white at 0 to pure blue (-10) and red (+10), clipped, grey off the mask.
    err = np.array([[-20.0, -10.0, -5.0, 0.0, 5.0, 10.0, 20.0, np.nan]])
    valid = np.array([[True] * 7 + [True]])
    image = signed_error_bgr(err, valid)
    assert image[0].tolist() == [[255, 0, 0], [255, 0, 0], [255, 128, 128], [255, 255, 255], [128, 128, 255],
                                 [0, 0, 255], [0, 0, 255], list(NO_VALUE_BGR)]
    assert signed_error_bgr(np.zeros((1, 2)), np.array([[False, True]]))[0].tolist() == [list(NO_VALUE_BGR),
                                                                                       [255, 255, 255]]


def test_report_command_replaces_only_its_own_report_and_gives_the_same_bytes(report, tmp_path, capsys):
    # Default place, DATASET/report, in a copy of the dataset (the shared build is never written into).
    copy = tmp_path / "dataset"
    shutil.copytree(report.dataset, copy)
    args = ["report", str(copy), *map(str, report.estimates), "--truth-error", str(report.truth_path)]
    assert cli.main(args) == 0
    assert capsys.readouterr().out.strip() == f"report written to {copy / 'report' / 'index.html'}"
    ours = sorted(p.name for p in (copy / "report").iterdir())
    assert ours == sorted(p.name for p in report.folder.iterdir())
    for name in ours:  # same inputs, same bytes (no dates, no paths in the page)
        assert (copy / "report" / name).read_bytes() == (report.folder / name).read_bytes(), name
    assert [e for e, _ in index_dataset(copy)] == [e for e, _ in index_dataset(report.dataset)]  # still a dataset

    assert cli.main(args) == 2  # rerun: refused before any work, the report kept
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"servct-reg: error: {copy / 'report'}: output already exists (use --force to replace a "
                   "previous report)"]


# -- the command's checks, on small random datasets (no build extras) ------------------------
@pytest.fixture
def small(tmp_path):
    ds = tmp_path / "ds"
    write_dataset(ds, small_dataset(seed=3))
    est = tmp_path / "est"
    rng = np.random.default_rng(4)
    for exp, frames in index_dataset(ds):
        for f in frames:
            pngio.write_uint16(est / exp / f"{f.name}.png", rng.integers(256, 40000, (24, 32)).astype(np.uint16))
    return ds, est


def _entries(folder: Path) -> list:
    return sorted(p.name for p in folder.iterdir())


def _one_line(capsys, *phrases) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("servct-reg: error: "), err
    for phrase in phrases:
        assert phrase in err[0], err[0]
    return err[0]


def test_a_dataset_without_build_extras_says_what_is_absent_and_finds_the_truth_beside_it(small, capsys):
    ds, est = small
    truth = {"frames": {"002": {"experiment": "Experiment_1", "confidence": "high",
                                "whole_image": {"rms_disparity_px": 1.25, "median_abs_disparity_px": 0.5}}}}
    (ds.parent / "truth_error.json").write_text(json.dumps(truth), encoding="utf-8")
    assert cli.main(["report", str(ds), str(est)]) == 0
    page = (ds / "report" / "index.html").read_text(encoding="utf-8")
    assert page.count('<section class="frame"') == 3
    assert "No build_report.json entry for this frame" in page and "No overlays" in page
    assert "Uncertainty/Experiment_1/DisparityStd/001.png" in page  # said to be absent
    assert "Read from truth_error.json (beside the dataset)" in page and "<td>1.25</td>" in page
    assert "Not in truth_error.json: frame(s) 001, 003" in page
    # --force replaces a previous report, and only once the new one is complete.
    assert cli.main(["report", str(ds), "--force"]) == 0
    page = (ds / "report" / "index.html").read_text(encoding="utf-8")
    assert "estimates: none given" in page and "No estimates given" in page
    assert not any(p.name.startswith(".") for p in ds.iterdir())  # no temporaries left


def test_bad_inputs_are_one_line_errors_and_nothing_is_written(small, tmp_path, capsys):
    ds, est = small
    before = _entries(ds)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.main(["report", str(empty)]) == 2
    _one_line(capsys, f"{empty}: no experiment folders")
    assert _entries(empty) == []

    (est / "Experiment_2" / "003.png").unlink()  # an estimates folder that does not match the dataset
    assert cli.main(["report", str(ds), str(est)]) == 2
    _one_line(capsys, f"{est}: no estimate for 1 frame(s): Experiment_2/003.png")
    pngio.write_uint16(est / "Experiment_2" / "003.png", np.ones((10, 10), np.uint16))
    assert cli.main(["report", str(ds), str(est)]) == 2
    _one_line(capsys, str(est / "Experiment_2" / "003.png"))
    assert cli.main(["report", str(ds), str(est), str(est)]) == 2
    _one_line(capsys, "given twice")

    other = tmp_path / "other_truth.json"  # not beside the dataset: found only when named
    other.write_text(json.dumps({"frames": {"009": {"experiment": "Experiment_2"}}}), encoding="utf-8")
    assert cli.main(["report", str(ds), "--truth-error", str(other)]) == 2
    _one_line(capsys, f"{other}: frame 009 is not in the dataset")
    assert cli.main(["report", str(ds), "--truth-error", str(tmp_path / "missing.json")]) == 2
    _one_line(capsys, "missing.json: truth error file not found")
    assert _entries(ds) == before  # nothing, not even a temporary, was written

    # Outputs: never over, into or around an input; --force replaces only a report.
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "keep.txt").write_text("mine")
    assert cli.main(["report", str(ds), "--out", str(notes), "--force"]) == 2
    _one_line(capsys, "is not a report written by servct-reg report")
    assert _entries(notes) == ["keep.txt"]
    for out, phrase in ((ds / "Experiment_1" / "report", "directly in it"), (ds, "would replace the dataset"),
                        (tmp_path, "would replace"), (est / "report", "inside the input folder")):
        assert cli.main(["report", str(ds), str(est), "--out", str(out), "--force"]) == 2
        _one_line(capsys, phrase)
    assert _entries(ds) == before and not (est / "report").exists()


def test_text_from_the_inputs_is_escaped(small, tmp_path):
    ds, est = small
    odd = tmp_path / 'a<b>&"c'
    shutil.copytree(est, odd)
    index = write_report(ds, [odd], out=tmp_path / "page")
    page = index.read_text(encoding="utf-8")
    assert 'a<b>&"c' not in page and "a&lt;b&gt;&amp;&quot;c - CT" in page


def test_write_report_refuses_an_estimates_folder_of_another_dataset(small, tmp_path):
    ds, est = small
    shutil.rmtree(est / "Experiment_1")
    with pytest.raises(InputError, match="no estimate for 2 frame"):
        write_report(ds, [est], out=tmp_path / "page")
    assert not (tmp_path / "page").exists()

"""Gathering a dataset's QA page: :func:`write_report` (docs/report.md).

Everything shown is read from the inputs: the SERV-CT folders and what
``servct-reg build`` writes beside them (``Uncertainty/``, ``Overlays/``,
``build_report.json``), the estimate folders (scored by
:func:`servct_reg.evaluate.evaluate_dataset`, the paper's section 3 metrics and
table layout) and, on the phantom, the ``truth_error.json`` the demo writes beside
the dataset. The report computes no metric of its own and never reads truth.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__, pngio
from ..dataset import CONFIDENT_DIR, UNCERTAINTY_DIR, index_dataset
from ..errors import InputError, listed
from ..evaluate import (
    CONFIDENT,
    DEFAULT_VALID,
    DISPARITY,
    NOC,
    OCC,
    VALID_SETTINGS,
    decode_estimate,
    evaluate_dataset,
    find_estimates,
    ignored_estimates,
    setting_mask,
)
from ..jsonio import read_json
from ..outputs import atomic_dir, refuse_overlap
from ..pipeline.extras import OVERLAY_DIR
from . import figures
from .page import (
    GENERATOR,
    absent,
    bullet_list,
    document,
    esc,
    figure,
    number,
    paragraph,
    swatch,
    table,
)

#: Where :func:`write_report` puts the page unless told otherwise: inside the dataset.
DEFAULT_FOLDER = "report"
#: The file the demo writes beside the dataset (``<demo out>/truth_error.json``).
TRUTH_ERROR_FILE = "truth_error.json"
BUILD_REPORT_FILE = "build_report.json"
#: The uncertainty maps and their unit; their colour scale tops at the build's confident
#: threshold (DisparityStd) or at DEFAULT_STD_TOP (1 px when the threshold is not known; 1 mm).
UNCERTAINTY_KINDS = (("DisparityStd", "px"), ("DepthStd", "mm"))
DEFAULT_STD_TOP = 1.0

# The paper's column labels of the valid-pixel settings (as the evaluation's text table).
_SETTING_LABELS = {NOC: "not included", OCC: "included", CONFIDENT: "confident"}
_TABLE_SETTINGS = (NOC, OCC, CONFIDENT)

# The occlusion colours (BGR as stored; docs/dataset.md) and their meaning.
_OCCLUSION_LEGEND = (((0, 0, 0), "valid"), ((0, 0, 255), "OcclusionL: occluded in the right view"),
                     ((0, 255, 0), "OcclusionR: occluded in the left view"),
                     ((0, 255, 255), "outside the other image"), ((255, 0, 0), "no reference"))

# The truth_error.json figures shown: (group, heading, key, field, scale to the shown unit).
_TRUTH_COLUMNS = (
    ("whole image", "median |err| (px)", "whole_image", "median_abs_disparity_px", 1.0),
    ("whole image", "Bad3 (%)", "whole_image", "bad3_pct", 1.0),
    ("whole image", "RMS (px)", "whole_image", "rms_disparity_px", 1.0),
    ("whole image", "RMS depth (mm)", "whole_image", "rms_depth_mm", 1.0),
    ("away from edges", "RMS (px)", "away_from_edges", "rms_disparity_px", 1.0),
    ("away from edges", "Bad3 (%)", "away_from_edges", "bad3_pct", 1.0),
    ("floor", "median |err| (px)", "floor_whole_image", "median_abs_disparity_px", 1.0),
    ("pose only", "RMS (px)", "pose_only", "rms_disparity_px", 1.0),
    ("initial pose", "RMS (px)", "initial_pose", "rms_disparity_px", 1.0),
    ("DisparityStd", "within 1 sigma (%)", "uncertainty", "within_1_sigma", 100.0),
    ("DisparityStd", "within 2 sigma (%)", "uncertainty", "within_2_sigma", 100.0),
    ("confident mask", "kept (%)", "confident", "kept_fraction", 100.0),
    ("confident mask", "Bad3 (%)", "confident", "bad3_pct", 1.0),
    ("Reference_RGB", "median |err| (px)", "rgb_whole_image", "median_abs_disparity_px", 1.0),
    ("Reference_RGB", "RMS (px)", "rgb_whole_image", "rms_disparity_px", 1.0),
    ("scan registration", "RMS (mm)", "scan_registration", "rms_mm", 1.0),
)


@dataclass(frozen=True)
class EstimateSet:
    """One folder of disparity estimates and its evaluation.

    Attributes
    ----------
    label : str
        The name shown (the folder's name; its path as given when two share a name).
    path : Path
    evaluation : servct_reg.evaluate.Evaluation
    files : dict of int to Path
        Each frame's estimate file (:func:`~servct_reg.evaluate.find_estimates`).
    """

    label: str
    path: Path
    evaluation: object
    files: dict


@dataclass(frozen=True)
class TruthError:
    """The reference's own error against the phantom's truth, as the demo wrote it.

    Attributes
    ----------
    path : Path
    frames : dict of str to dict
        ``truth_error.json``'s ``frames`` entry, keyed by frame name.
    beside : bool
        Found beside the dataset (not named by the caller).
    """

    path: Path
    frames: dict
    beside: bool


# --------------------------------------------------------------------------
# Inputs, all checked before anything is written
# --------------------------------------------------------------------------
def _is_report(folder: Path) -> bool:
    """Whether ``folder`` holds a page this package wrote (its generator mark)."""
    index = folder / "index.html"
    try:
        with open(index, encoding="utf-8", errors="replace") as fh:
            head = fh.read(2048)
    except OSError:
        return False
    return f'<meta name="generator" content="{GENERATOR} ' in head


def check_report_place(out, dataset, inputs=(), force: bool = False) -> Path:
    """Refuse a report folder that would harm an input, before any work.

    Parameters
    ----------
    out : path
        The report folder.
    dataset : path
        The dataset. The report may go directly inside it (``DATASET/NAME``, the
        default ``DATASET/report``), never deeper, never over it or around it.
    inputs : iterable of path
        The estimate folders and the truth file: never written over, into or around.
    force : bool
        Replace an existing ``out``, and only when it is a report written by
        :func:`write_report` (anything else is refused, even with ``force``).

    Returns
    -------
    Path
        ``out`` with symlinks resolved.

    Raises
    ------
    InputError
    """
    out = Path(out)
    resolved = refuse_overlap(out, inputs)
    data = Path(os.path.realpath(dataset))
    if resolved == data or resolved in data.parents:
        raise InputError(out, f"output would replace the dataset {dataset} or a folder holding it")
    if data in resolved.parents and resolved.parent != data:
        raise InputError(out, f"a report inside the dataset goes directly in it ({Path(dataset) / resolved.name}), "
                              "never inside its folders")
    if os.path.islink(out):
        raise InputError(out, f"output is a symbolic link (to {os.readlink(out)}); name the place itself")
    if os.path.lexists(out):
        if not force:
            raise InputError(out, "output already exists (use --force to replace a previous report)")
        if not (out.is_dir() and _is_report(out)):
            raise InputError(out, "output exists and is not a report written by servct-reg report "
                                  "(not replaced, even with --force)")
    return resolved


def _labels(paths) -> list:
    names = [p.name or str(p) for p in paths]
    return [str(p) if names.count(n) > 1 else n for p, n in zip(paths, names)]


def _check_estimate_paths(paths) -> list:
    seen = {}
    for p in paths:
        key = os.path.realpath(p)
        if key in seen:
            raise InputError(p, f"estimates folder given twice (also as {seen[key]})")
        seen[key] = p
    return paths


def _truth_path(truth_error, dataset: Path):
    if truth_error is None:
        beside = dataset.parent / TRUTH_ERROR_FILE
        return (beside, True) if beside.is_file() else (None, True)
    path = Path(truth_error)
    if not path.is_file():
        raise InputError(path, "truth error file not found" if not path.exists() else "not a file")
    return path, False


def read_truth_error(path, frames, beside: bool = False) -> TruthError:
    """Read a ``truth_error.json`` (:func:`servct_reg.demo.truth_error_document`) and
    check it against the dataset's frames.

    Parameters
    ----------
    path : path
    frames : sequence of FrameFiles
        The dataset's frames: every frame of the file must be one of them, in the
        same experiment.
    beside : bool
        Recorded in the result (the page says where the file came from).

    Raises
    ------
    InputError
        Not JSON, no ``frames`` object, a frame the dataset does not have or in
        another experiment, or a figure that is not a number.
    """
    path = Path(path)
    doc = read_json(path)
    entries = doc.get("frames") if isinstance(doc, dict) else None
    if not isinstance(entries, dict):
        raise InputError(path, 'expected a JSON object with a "frames" object (as servct-reg demo writes)')
    experiment_of = {f.name: f.experiment for f in frames}
    for name, entry in entries.items():
        if not isinstance(entry, dict):
            raise InputError(path, f"frame {name}: expected an object, got {type(entry).__name__}")
        if name not in experiment_of:
            raise InputError(path, f"frame {name} is not in the dataset (it has {listed(sorted(experiment_of))}); "
                                   "is this the truth of another dataset?")
        if "experiment" in entry and entry["experiment"] != experiment_of[name]:
            raise InputError(path, f"frame {name} is in {entry['experiment']!r} here but in "
                                   f"{experiment_of[name]!r} in the dataset")
        for _, _, key, field, _ in _TRUTH_COLUMNS:
            group = entry.get(key)
            if group is None:
                continue
            value = group.get(field) if isinstance(group, dict) else group
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
                raise InputError(path, f"frames.{name}.{key}.{field}: expected a number, got {value!r}")
    return TruthError(path, entries, beside)


def read_build_report(dataset: Path):
    """Each frame's entry of ``build_report.json`` by frame id, or None when the dataset has none."""
    path = dataset / BUILD_REPORT_FILE
    if not path.is_file():
        return None
    doc = read_json(path)
    out = {}
    cases = doc.get("cases") if isinstance(doc, dict) else None
    if not isinstance(cases, list):
        raise InputError(path, 'expected a "cases" list (as servct-reg build writes)')
    for case in cases:
        for entry in case.get("frames", []) if isinstance(case, dict) else []:
            if isinstance(entry, dict) and isinstance(entry.get("id"), int):
                out[entry["id"]] = {**entry, "case_name": case.get("case"),
                                    "calibration": case.get("calibration")}
    return out


# --------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------
class _Images:
    """Writes the PNGs of the page into the temporary folder and remembers their sizes."""

    def __init__(self, folder: Path):
        self.folder = folder

    def bgr(self, name: str, image) -> tuple:
        pngio.write_bgr8(self.folder / name, image)
        return name, (image.shape[1], image.shape[0])

    def gray(self, name: str, image) -> tuple:
        pngio.write_gray8(self.folder / name, image)
        return name, (image.shape[1], image.shape[0])


def _confidence_block(entry) -> list:
    """The frame's confidence, reasons and notes (``build_report.json``'s consensus entry)."""
    if entry is None:
        return "unknown", [absent("No build_report.json entry for this frame: its confidence is not known "
                                   "(the dataset was not written by servct-reg build, or not this frame).")]
    cons = entry.get("consensus") or {}
    confidence = str(cons.get("confidence", "unknown"))
    parts = []
    reasons = cons.get("low_confidence_reasons") or []
    if reasons:
        parts.append("<p>Low-confidence reasons:</p>" + bullet_list(reasons, class_="reasons"))
    elif confidence == "high":
        parts.append(paragraph("No low-confidence reason."))
    notes = cons.get("notes") or []
    if notes:
        parts.append("<p>Notes:</p>" + bullet_list(notes, class_="reasons"))
    outliers = cons.get("outlier_reasons") or []
    facts = [f"alignment: {entry.get('alignment_source', '-')}",
             f"inliers: {cons.get('n_inliers', '-')} of {cons.get('n_alignments', '-')}",
             f"inlier spread max {number(cons.get('inlier_spread_px_max'), 3)} px"]
    predicted = cons.get("predicted_error") or {}
    if predicted:
        facts.append(f"predicted error: median {number(predicted.get('median_abs_px'), 3)} px, "
                     f"Bad3 {number(predicted.get('bad3_pct'))} %")
    conf = entry.get("confident") or {}
    if conf.get("max_std_px") is not None:
        facts.append(f"confident mask (DisparityStd <= {number(conf.get('max_std_px'))} px) keeps "
                     f"{number(conf.get('kept_fraction'), 1, 100.0)} % of the valid pixels")
    parts.append(paragraph("; ".join(facts) + "."))
    if outliers:
        parts.append("<p>Rejected alignments:</p>" + bullet_list(outliers, class_="reasons"))
    return confidence, parts


def _frame_metrics_table(files, estimate_sets) -> str:
    """Each estimate's metrics on this frame (the evaluation's per-sample rows, not recomputed)."""
    rows, settings = [], None
    for est in estimate_sets:
        ev = est.evaluation
        settings = [s for s in _TABLE_SETTINGS if s in ev.valid]
        by_key = {(s.modality, s.valid): s.metrics for s in ev.samples
                  if s.experiment == files.experiment and s.sample == files.name}
        for modality in sorted(files.references):
            cells = [f"{est.label} - {modality}"]
            for metric, digits, scale in (("Bad3", 2, 1.0), ("RMS", 2, 1.0), ("RMS 3D", 2, 1.0),
                                          ("Coverage", 1, 100.0)):
                for s in settings:
                    m = by_key.get((modality, s))
                    cells.append(number(m[metric], digits, scale) if m else "-")
            rows.append((cells, {"data_estimate": est.label, "data_modality": modality}))
    if not rows:
        return ""
    head = [[("Estimate - reference", 1, 2)] + [(h, len(settings), 1) for h in
                                               ("Bad3 (%)", "RMS disparity (px)", "RMS 3D (mm)", "Coverage (%)")],
            [(_SETTING_LABELS[s], 1, 1) for s in settings] * 4]
    return "<h3>This frame's scores</h3>" + table(head, rows, class_="frame-scores", data_frame=files.name)


def _frame_section(files, images: _Images, estimate_sets, build_entries, truth, ranges) -> str:
    """Everything the page shows about one frame; its PNGs are written on the way."""
    name, exp = files.name, files.experiment
    stereo = files.read_stereo()
    left = pngio.read_bgr8(files.left)
    stereo.check_image_size(left.shape, files.left)
    right = pngio.read_bgr8(files.right)
    stereo.check_image_size(right.shape, files.right)
    entry = None if build_entries is None else build_entries.get(files.id)
    confidence, confidence_parts = _confidence_block(entry)
    badge = confidence if confidence in ("high", "low") else "unknown"
    out = [f'<section class="frame" id="frame-{esc(name)}"{_data(frame=name, experiment=exp, confidence=confidence)}>',
           f'<h2>Frame {esc(name)} <small>({esc(exp)})</small> '
           f'<span class="badge {badge}">confidence: {esc(confidence)}</span></h2>', *confidence_parts]
    if truth is not None and name in truth.frames:
        w = truth.frames[name].get("whole_image") or {}
        out.append(paragraph(f"Against the phantom's truth ({truth.path.name}), whole image: median |error| "
                             f"{number(w.get('median_abs_disparity_px'), 3)} px, Bad3 {number(w.get('bad3_pct'))} %, "
                             f"RMS {number(w.get('rms_disparity_px'))} px."))

    figs = [figure(*images.bgr(f"{name}_left.png", left), caption="Left, rectified"),
            figure(*images.bgr(f"{name}_right.png", right), caption="Right, rectified")]
    root = files.left.parent.parent.parent
    overlays = [(kind, root / OVERLAY_DIR / exp / f"{name}_{kind}.png") for kind in ("edges", "blend")]
    for kind, path in overlays:
        if path.is_file():
            # Side by side, right image then left (cross-eyed), as servct-reg build draws them.
            what = ("its outlines (silhouettes and depth edges) in green" if kind == "edges"
                    else "a shaded rendering blended into the images")
            figs.append(figure(*images.bgr(f"{name}_overlay_{kind}.png", pngio.read_bgr8(path)), wide=True,
                               caption=f"The aligned CT surface: {what}; right image on the left, left image on "
                                       "the right (cross-eyed viewing)"))
    out.append("<h3>Images and the aligned CT surface</h3>")
    if not any(p.is_file() for _, p in overlays):
        out.append(absent(f"No overlays ({OVERLAY_DIR}/{exp}/{name}_edges.png, _blend.png): the dataset was "
                          "not written by servct-reg build, or built with --no-overlays."))
    out.append('<div class="grid">' + "".join(figs) + "</div>")

    out.append(f'<h3 id="frame-{esc(name)}-reference">Reference</h3>')
    if not files.references:
        out.append(absent("This frame has no reference maps."))
    for modality in sorted(files.references):
        disparity = files.read_values(modality, "Disparity", stereo)
        depth = files.read_values(modality, "DepthL", stereo)
        if modality == "CT" or (modality == sorted(files.references)[0] and "CT" not in files.references):
            ranges.setdefault(exp, []).append((modality, figures.range_stats(name, depth),
                                               figures.range_stats(name, disparity)))
        scale = figures.map_scale(disparity, "px")
        figs = [figure(*images.bgr(f"{name}_disparity_{modality}.png",
                                   figures.scalar_map_bgr(disparity, scale, "disparity")),
                       caption=f"Reference_{modality} disparity, {_scale_text(scale)} (grey: no reference)")]
        for kind, side in (("OcclusionL", "left"), ("OcclusionR", "right")):
            path = files.map_path(modality, kind)
            image = pngio.read_bgr8(path)
            stereo.check_image_size(image.shape, path)
            files.read_occlusion(modality, kind, stereo)  # its colours checked, as the evaluation reads it
            figs.append(figure(*images.bgr(f"{name}_{kind}_{modality}.png", image),
                               caption=f"Reference_{modality} {kind} ({side} image)"))
        out.append('<div class="grid">' + "".join(figs) + "</div>")
    if files.references:
        legend = " &nbsp; ".join(swatch(bgr, label) for bgr, label in _OCCLUSION_LEGEND)
        out.append(f"<p>Occlusion colours: {legend}.</p>")

    out.append(_uncertainty_block(files, stereo, images, entry))
    out.append(_error_block(files, stereo, images, estimate_sets))
    out.append(_frame_metrics_table(files, estimate_sets))
    out.append("</section>")
    return "\n".join(part for part in out if part)


def _scale_text(scale) -> str:
    if scale is None:
        return "no values"
    return (f"dark blue {number(scale.low, 3)} to yellow {'>= ' if scale.clipped_high else ''}"
            f"{number(scale.high, 3)} {scale.unit}")


def _data(**values) -> str:
    return "".join(f' data-{k}="{esc(v)}"' for k, v in values.items())


def _uncertainty_block(files, stereo, images: _Images, entry) -> str:
    """DisparityStd, DepthStd and the confident mask (paper section 2.7), as the build wrote them."""
    root = files.left.parent.parent.parent
    base = root / UNCERTAINTY_DIR / files.experiment
    figs, missing = [], []
    conf = (entry or {}).get("confident") or {}
    threshold = conf.get("max_std_px")
    known = isinstance(threshold, (int, float)) and not isinstance(threshold, bool) and threshold > 0
    for kind, unit in UNCERTAINTY_KINDS:
        if kind == "DisparityStd" and known:
            top, note = float(threshold), " (the top: the build's confident threshold)"
        else:
            top, note = DEFAULT_STD_TOP, ""
        path = base / kind / f"{files.name}.png"
        if not path.is_file():
            missing.append(f"{UNCERTAINTY_DIR}/{files.experiment}/{kind}/{files.name}.png")
            continue
        encoded = pngio.read_uint16(path)
        stereo.check_image_size(encoded.shape, path)
        values = pngio.decode_subpixel(encoded)
        # One fixed scale for every frame, topped at the confident threshold: what is yellow is left out.
        scale = figures.MapScale(0.0, top, unit, clipped_high=True)
        figs.append(figure(*images.bgr(f"{files.name}_{kind}.png", figures.scalar_map_bgr(values, scale, kind)),
                           caption=f"{kind}: the reference's standard deviation, {_scale_text(scale)}"
                                   f"{note}; grey: undefined or below 1/512"))
    if files.confident_path.is_file():
        mask = files.read_confident(stereo)
        share = conf.get("kept_fraction")
        caption = "Confident mask (white: kept by evaluate --valid confident)"
        if share is not None:
            caption += f": {number(share, 1, 100.0)} % of the valid pixels"
        figs.append(figure(*images.gray(f"{files.name}_confident.png", np.where(mask, 255, 0).astype(np.uint8)),
                           caption=caption))
    else:
        missing.append(f"{UNCERTAINTY_DIR}/{files.experiment}/{CONFIDENT_DIR}/{files.name}.png")
    parts = [f'<h3 id="frame-{esc(files.name)}-uncertainty">Uncertainty</h3>']
    if missing:
        parts.append(absent(f"Not in the dataset: {', '.join(missing)} (written by servct-reg build; "
                            "no Confident mask with --no-confident)."))
    if figs:
        parts.append('<div class="grid">' + "".join(figs) + "</div>")
    return "\n".join(parts)


def _error_block(files, stereo, images: _Images, estimate_sets) -> str:
    """Each estimate's signed disparity error against each reference (paper Figs. 9-11)."""
    if not estimate_sets or not files.references:
        return ""
    rows = []
    for i, est in enumerate(estimate_sets, start=1):
        path = est.files[files.id]
        raw = pngio.read_gray(path)
        stereo.check_image_size(raw.shape, path)
        estimate = decode_estimate(raw)
        figs = []
        for modality in sorted(files.references):
            reference = files.read_values(modality, "Disparity", stereo)
            occlusion = files.read_occlusion(modality, "OcclusionL", stereo)
            # Where the evaluation scores with occlusions included: a reference and an estimate.
            valid = (setting_mask(occlusion, OCC) & np.isfinite(reference)
                     & ~ignored_estimates(estimate, DISPARITY))
            with np.errstate(invalid="ignore"):
                error = estimate - reference
            image = figures.signed_error_bgr(error, valid)
            figs.append(figure(*images.bgr(f"{files.name}_error_{i}_{modality}.png", image),
                               caption=f"{est.label} - Reference_{modality}: signed disparity error "
                                       f"(estimate - reference, clipped to ±{figures.ERROR_LIMIT_PX:g} px)"))
        rows.append('<div class="grid">' + "".join(figs) + "</div>")  # a row per estimate
    bar = error_colour_bar()
    bar = figure(ERROR_BAR, (bar.shape[1], bar.shape[0]), "The error images' colour scale (px).", link=False,
                 class_="scale")
    return (f'<h3 id="frame-{esc(files.name)}-errors">Disparity error of the estimates</h3>'
            "<p>Grey: not scored with occlusions included (no reference, blue in OcclusionL, or no estimate).</p>"
            + bar + "".join(rows))


ERROR_BAR = "error_colour_bar.png"


@functools.lru_cache(maxsize=1)
def error_colour_bar():
    """The one colour bar of the error images (written once, shown in every frame)."""
    return figures.error_colour_bar(420)


def _evaluation_table(experiment: str, estimate_sets) -> str:
    """The paper-layout table (Tables 2-4) of one experiment: a row per estimate and
    reference, the cells of :meth:`Evaluation.table_rows`."""
    if not estimate_sets:
        return absent("No estimates given: no evaluation table (servct-reg report DATASET ESTIMATES...).")
    first = estimate_sets[0].evaluation
    columns, settings = first.table_columns(), first.table_settings()
    head = [[("Estimate - reference", 1, 2)] + [(h, len(settings), 1) for h, _ in columns],
            [("Occlusions: " + _SETTING_LABELS[s] if s != CONFIDENT else "confident pixels", 1, 1)
             for s in settings] * len(columns)]
    rows = []
    for est in estimate_sets:
        for label, cells in est.evaluation.table_rows():
            exp, modality = label.split(" - ", 1)  # experiment names hold no spaces
            if exp == experiment:
                rows.append(([f"{est.label} - {modality}", *cells],
                             {"data_estimate": est.label, "data_modality": modality}))
    n = {s.sample for e in estimate_sets for s in e.evaluation.samples if s.experiment == experiment}
    note = paragraph(f"Mean (± sample std) over this experiment's {len(n)} frame(s) with a reference, "
                     "as servct-reg evaluate prints it.")
    return table(head, rows, class_="evaluation", data_experiment=experiment) + note


def _range_plots(experiment: str, entries, images: _Images) -> str:
    """Per frame, the range of the reference depth and disparity (the paper's Fig. 3)."""
    if not entries:
        return absent("No frame of this experiment has reference maps.")
    modalities = sorted({m for m, _, _ in entries})
    parts = []
    for kind, unit, index in (("depth", "mm", 1), ("disparity", "px", 2)):
        stats = [e[index] for e in entries if e[index] is not None]
        title = f"{experiment}, Reference_{'/'.join(modalities)}: {'z-depth' if kind == 'depth' else kind}"
        plot = figures.range_plot(stats, title, unit)
        parts.append(figure(*images.bgr(f"{experiment}_{kind}_range.png", plot),
                            caption=f"Reference {kind} range ({unit}): box from the first to the third quartile, "
                                    "orange line at the median, whiskers to the minimum and maximum over the "
                                    "pixels with a reference."))
    return '<div class="grid plots">' + "".join(parts) + "</div>"


def _truth_section(truth: TruthError | None, frames) -> str:
    out = ['<section id="truth">', "<h2>The reference against the phantom's truth</h2>"]
    if truth is None:  # (a file named by the caller is there: its absence is an error)
        out.append(absent(f"No {TRUTH_ERROR_FILE} beside the dataset and none given (--truth-error): this "
                          f"section is filled on the phantom, from the {TRUTH_ERROR_FILE} servct-reg demo "
                          "writes beside the dataset."))
        out.append("</section>")
        return "\n".join(out)
    source = "beside the dataset" if truth.beside else "given with --truth-error"
    out.append(paragraph(f"Read from {truth.path.name} ({source}), as servct-reg demo wrote it; the report "
                         "computes nothing from truth. Whole image: every pixel valid in both the reference and "
                         "the truth; away from edges: more than 2 px from a true depth edge; floor: the true "
                         "surface rendered at the built pose (the pose's share of the error); pose only: where "
                         "the CT surface is within a voxel of the true surface; initial pose: the same at the "
                         "pose from the clicked marks."))
    order = [f.name for f in frames if f.name in truth.frames]
    present = [c for c in _TRUTH_COLUMNS if any(isinstance(truth.frames[n].get(c[2]), dict) for n in order)]
    groups = []
    for group, *_ in present:
        if groups and groups[-1][0] == group:
            groups[-1][1] += 1
        else:
            groups.append([group, 1])
    head = [[("Frame", 1, 2), ("Experiment", 1, 2), ("Confidence", 1, 2)] + [(g, n, 1) for g, n in groups],
            [(h, 1, 1) for _, h, *_ in present]]
    rows = []
    for name in order:
        e = truth.frames[name]
        cells = [name, str(e.get("experiment", "-")), str(e.get("confidence", "-"))]
        for _, _, key, field, scale in present:
            group = e.get(key)
            cells.append(number(group.get(field), 3 if "median" in field else 2, scale)
                         if isinstance(group, dict) else "-")
        rows.append((cells, {"data_frame": name}))
    out.append(table(head, rows, class_="truth-error"))
    missing = [f.name for f in frames if f.name not in truth.frames]
    if missing:
        out.append(absent(f"Not in {truth.path.name}: frame(s) {listed(missing)}."))
    out.append("</section>")
    return "\n".join(out)


def write_report(dataset, estimates=(), out=None, truth_error=None, force: bool = False) -> Path:
    """Write the QA page of a SERV-CT dataset (docs/report.md).

    For each frame: the rectified pair, the aligned CT surface as outlines and as a
    blend (``Overlays/``), each reference's disparity and occlusion maps, the
    uncertainty maps and the confident mask (paper section 2.7), each estimate's
    signed disparity error against each reference (clipped to ±10 px, as the
    paper's Figs. 9-11), and the frame's confidence with its reasons
    (``build_report.json``). For each experiment: the paper-layout evaluation
    table of the estimates (section 3, Tables 2-4, from
    :func:`~servct_reg.evaluate.evaluate_dataset`) and the per-frame depth and
    disparity ranges (Fig. 3). On the phantom: the reference's error against
    the truth, read from ``truth_error.json``.

    Parameters
    ----------
    dataset : str or Path
        A SERV-CT dataset (either reference naming); what ``servct-reg build``
        writes beside the experiments is shown when present, and its absence is said.
    estimates : sequence of str or Path
        Folders of disparity estimates as ``servct-reg evaluate`` reads them
        (16-bit x256 or 8-bit, ``<Experiment>/<NNN>.png`` or ``<NNN>.png``),
        scored with occlusions not included and included, and on the confident
        pixels when every frame has a confident mask.
    out : str or Path, optional
        The report folder; default ``DATASET/report``. Directly inside the dataset
        or anywhere outside it; never over, into or around an input.
    truth_error : str or Path, optional
        The demo's ``truth_error.json``. Default: ``truth_error.json`` beside the
        dataset (``DATASET/../truth_error.json``, where ``servct-reg demo`` puts
        it) if there is one; without one the page says so.
    force : bool
        Replace an existing ``out`` that holds a report written here (anything
        else is refused even with ``force``); the new report replaces it only
        once complete.

    Returns
    -------
    Path
        ``out/index.html``.

    Raises
    ------
    InputError
        Not a dataset, an estimates folder that does not match it (a missing
        frame, a wrong size), a truth file of other frames, or a refused output
        place; raised before anything is written, and nothing is left behind.
    """
    dataset = Path(dataset)
    index = index_dataset(dataset)
    frames = [f for _, fs in index for f in fs]
    out = dataset / DEFAULT_FOLDER if out is None else Path(out)
    estimate_paths = _check_estimate_paths([Path(e) for e in estimates])
    truth_path, beside = _truth_path(truth_error, dataset)
    inputs = (*estimate_paths, *([truth_path] if truth_path is not None else []))
    check_report_place(out, dataset, inputs, force)

    scored = [f for f in frames if f.references]
    settings = DEFAULT_VALID
    if scored and all(f.confident_path.is_file() for f in scored):
        settings = VALID_SETTINGS
    estimate_sets = []
    for label, path in zip(_labels(estimate_paths), estimate_paths):
        evaluation = evaluate_dataset(dataset, path, DISPARITY, settings)
        estimate_sets.append(EstimateSet(label, path, evaluation, find_estimates(path, scored)))
    truth = read_truth_error(truth_path, frames, beside) if truth_path is not None else None
    build_entries = read_build_report(dataset)

    with atomic_dir(out, force=force, inputs=inputs) as tmp:
        images = _Images(tmp)
        ranges = {}
        frame_sections = [_frame_section(f, images, estimate_sets, build_entries, truth, ranges) for f in frames]
        if estimate_sets and scored:
            images.bgr(ERROR_BAR, error_colour_bar())
        body = [_header(dataset, index, estimate_sets, build_entries, truth, settings)]
        for exp, _ in index:
            body.append(f'<section class="experiment" id="experiment-{esc(exp)}"{_data(experiment=exp)}>')
            body.append(f"<h2>{esc(exp)}</h2>")
            body.append("<h3>Evaluation (paper Tables 2-4 layout)</h3>")
            body.append(_evaluation_table(exp, estimate_sets))
            body.append("<h3>Reference depth and disparity ranges (paper Fig. 3)</h3>")
            body.append(_range_plots(exp, ranges.get(exp, []), images))
            body.append("</section>")
        body.append(_truth_section(truth, frames))
        body += frame_sections
        (tmp / "index.html").write_text(document(f"QA report: {dataset.name}", __version__, body), encoding="utf-8")
    return out / "index.html"


def _header(dataset: Path, index, estimate_sets, build_entries, truth, settings) -> str:
    n_frames = sum(len(fs) for _, fs in index)
    nav = ['<a href="#truth">truth</a>'] + [f'<a href="#experiment-{esc(e)}">{esc(e)}</a>' for e, _ in index]
    nav += [f'<a href="#frame-{esc(f.name)}">{esc(f.name)}</a>' for _, fs in index for f in fs]
    facts = [f"{n_frames} frame(s) in {len(index)} experiment(s)",
             "estimates: " + (", ".join(e.label for e in estimate_sets) if estimate_sets else "none given"),
             "valid-pixel settings scored: " + ", ".join(settings),
             "build_report.json: " + ("read" if build_entries is not None else "absent"),
             f"{TRUTH_ERROR_FILE}: " + (truth.path.name if truth is not None else "absent")]
    return (f"<header><h1>QA report: {esc(dataset.name)}</h1>" + paragraph("; ".join(facts) + ".")
            + f"<nav>Sections: {' '.join(nav)}</nav></header>")


__all__ = ["BUILD_REPORT_FILE", "DEFAULT_FOLDER", "EstimateSet", "TRUTH_ERROR_FILE", "TruthError",
           "check_report_place", "read_build_report", "read_truth_error", "write_report"]

"""Scoring disparity or depth estimates against a SERV-CT dataset (paper section 3).

The per-sample metrics follow the published evaluation toolkit servcttk
(``servcttk/analytics.py``, ``scripts/evaluate_disparity.py`` and
``scripts/evaluate_depthmap.py``):

* the valid set of a sample comes from the left occlusion image: every pixel
  that is not blue (occlusions *included*, servcttk's ``occ``) or only the
  black pixels (occlusions *not included*, ``noc``: yellow, red and green are
  dropped too);
* a third setting, ``confident`` (ours), keeps the black pixels that the
  dataset's confident mask keeps (``Uncertainty/<Experiment>/Confident``, written
  by ``servct-reg build``: the inlier alignments' disparity standard deviation
  there is at most a threshold, paper section 2.7);
* estimate pixels equal to 0 are ignored; for disparities so are pixels equal
  to exactly 255 (after the /256 scaling of a 16-bit PNG, i.e. the stored value
  65280; in an 8-bit PNG, which servcttk reads unscaled, the saturated value);
  for depth, non-finite estimates are ignored instead;
* on the remaining pixels the signed error ``estimate - reference`` gives RMS,
  mean/median/std/min/max/quartiles of the signed and the absolute error
  (population std, NumPy's linear percentiles) and, for disparities, EPE (mean
  absolute error) and Bad0.5 ... Bad5 (% of pixels with ``|error| > n``);
* Coverage = pixels scored / pixels in the valid set (a fraction, as servcttk);
* the summary is the mean over samples per experiment, modality and
  valid-pixel setting.

One difference: servcttk compares against a reference of 0 where a non-blue
pixel has no reference value; here such pixels (which only arise when a value
did not fit the 16-bit range) are left out of the valid set.

The paper's tables (Tables 2-4) add the 3D error: the estimate disparity is
reprojected through Q (``RectifiedStereo.disparity_to_points``) and compared
with the reference point at that pixel, the reference z-depth along the
pixel's ray; its RMS is "RMS 3D" (mm). Columns show "mean (± std)" over
samples, with the sample standard deviation (ddof = 1, as pandas computes it).
"""

from __future__ import annotations

import csv
import io
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import pngio
from .dataset import ReferenceMaps, natural_key, index_dataset
from .errors import InputError, listed
from .outputs import atomic_dir
from .reference import Occlusion
from .render import pinhole_directions
from .stereo import RectifiedStereo

log = logging.getLogger(__name__)

DISPARITY = "disparity"
DEPTH = "depth"
BAD_THRESHOLDS = (0.5, 1, 2, 3, 4, 5)
#: Disparity estimates equal to one of these are "no estimate" in servcttk.
IGNORED_DISPARITIES = (0.0, 255.0)

_STATS = ("Mean", "Median", "Std", "Max", "Min", "Q1", "Q3")

OCC, NOC, CONFIDENT = "occ", "noc", "confident"
#: The valid-pixel settings, in the order the samples are listed (servcttk's two first).
VALID_SETTINGS = (OCC, NOC, CONFIDENT)
#: What is scored unless told otherwise: servcttk's two settings.
DEFAULT_VALID = (OCC, NOC)
_TABLE_ORDER = (NOC, OCC, CONFIDENT)  # the paper's tables: not included, then included
_TABLE_LABELS = {NOC: "not included", OCC: "included", CONFIDENT: "confident"}
_HEADINGS = {NOC: "occlusions not included", OCC: "occlusions included", CONFIDENT: "confident pixels"}

def metric_names(domain: str = DISPARITY) -> list:
    """Names of the per-sample metrics, in servcttk's column order, plus ours."""
    _check_domain(domain)
    names = ["RMS"] + [f"{s} (Absolute)" for s in _STATS] + list(_STATS)
    if domain == DISPARITY:
        names += ["EPE"] + [f"Bad{n}" for n in BAD_THRESHOLDS]
    return names + ["Coverage", "RMS 3D"]


def _check_domain(domain):
    if domain not in (DISPARITY, DEPTH):
        raise InputError("domain", f"must be {DISPARITY!r} or {DEPTH!r}, got {domain!r}")


def valid_mask(occlusion, include_occlusions: bool) -> np.ndarray:
    """Pixels that count for a sample, from the left occlusion codes.

    Parameters
    ----------
    occlusion : (H, W) array_like of Occlusion codes
    include_occlusions : bool
        True: everything but NO_REFERENCE (blue); False: VALID (black) only.
    """
    codes = np.asarray(occlusion)
    if include_occlusions:
        return codes != Occlusion.NO_REFERENCE
    return codes == Occlusion.VALID


def valid_settings(valid=DEFAULT_VALID) -> tuple:
    """The valid-pixel settings asked for, checked and in :data:`VALID_SETTINGS` order.

    Parameters
    ----------
    valid : str or iterable of str
        ``"occ"``, ``"noc"``, ``"confident"``, several of them (a sequence, or
        one string separated by commas) or ``"all"``.

    Returns
    -------
    tuple of str

    Raises
    ------
    InputError
        An unknown name, or none.
    """
    names = valid.split(",") if isinstance(valid, str) else list(valid)
    names = [n.strip() if isinstance(n, str) else n for n in names]
    if names == ["all"]:
        return VALID_SETTINGS
    unknown = [n for n in names if n not in VALID_SETTINGS]
    if unknown or not names:
        raise InputError("valid", f"must be among {', '.join(VALID_SETTINGS)} (comma-separated) or all, "
                                  f"got {valid!r}")
    return tuple(n for n in VALID_SETTINGS if n in names)


def setting_mask(occlusion, setting: str, confident=None) -> np.ndarray:
    """The valid set of one setting (before the reference's own holes are removed).

    Parameters
    ----------
    occlusion : (H, W) array_like of Occlusion codes
        The left occlusion codes of the modality scored.
    setting : {"occ", "noc", "confident"}
    confident : (H, W) array_like of bool, optional
        The frame's confident mask; needed by (and only used with) "confident",
        whose set is the black pixels it keeps.
    """
    if setting == CONFIDENT:
        if confident is None:
            raise InputError("confident", "the confident setting needs the frame's confident mask")
        return valid_mask(occlusion, False) & np.asarray(confident, dtype=bool)
    if setting not in (OCC, NOC):
        raise InputError("valid", f"must be one of {', '.join(VALID_SETTINGS)}, got {setting!r}")
    return valid_mask(occlusion, setting == OCC)


def ignored_estimates(estimate, domain: str = DISPARITY) -> np.ndarray:
    """Estimate pixels that are "no estimate": 0, 255 (disparity) or non-finite."""
    _check_domain(domain)
    estimate = np.asarray(estimate, dtype=np.float64)
    ignored = ~np.isfinite(estimate) | (estimate == 0)
    if domain == DISPARITY:
        ignored |= np.isin(estimate, IGNORED_DISPARITIES)
    return ignored


def error_metrics(diff, domain: str = DISPARITY) -> dict:
    """servcttk's error statistics of a vector of signed errors.

    Parameters
    ----------
    diff : (N,) array_like
        ``estimate - reference`` on the scored pixels.
    domain : {"disparity", "depth"}
        Disparity adds EPE and the BadN percentages.

    Returns
    -------
    dict
        Keys as :func:`metric_names` without Coverage and RMS 3D; all NaN when
        ``diff`` is empty (servcttk fails there).
    """
    _check_domain(domain)
    diff = np.asarray(diff, dtype=np.float64).reshape(-1)
    names = [n for n in metric_names(domain) if n not in ("Coverage", "RMS 3D")]
    if diff.size == 0:
        return {n: math.nan for n in names}
    out = {"RMS": float(np.sqrt(np.mean(diff ** 2)))}
    for label, v in ((" (Absolute)", np.abs(diff)), ("", diff)):
        out["Mean" + label] = float(np.mean(v))
        out["Median" + label] = float(np.median(v))
        out["Std" + label] = float(np.std(v))
        out["Max" + label] = float(np.max(v))
        out["Min" + label] = float(np.min(v))
        out["Q1" + label], out["Q3" + label] = (float(q) for q in np.percentile(v, [25, 75]))
    if domain == DISPARITY:
        a = np.abs(diff)
        out["EPE"] = float(np.mean(a))
        for n in BAD_THRESHOLDS:
            out[f"Bad{n}"] = float(np.count_nonzero(a > n) / a.size * 100.0)
    return {n: out[n] for n in names}


def reference_points(depth, stereo: RectifiedStereo) -> np.ndarray:
    """3D points (left camera frame, mm) of a z-depth map along the pixel rays."""
    dirs = pinhole_directions(stereo.K1, stereo.image_size)
    return np.asarray(depth, dtype=np.float64)[..., None] * dirs


def evaluate_sample(estimate, reference: ReferenceMaps, stereo: RectifiedStereo,
                    include_occlusions: bool, domain: str = DISPARITY, confident=None) -> dict:
    """Metrics of one estimate against one reference (servcttk + paper section 3).

    Parameters
    ----------
    estimate : (H, W) array_like of float
        Disparity in px (left-to-right) or z-depth in mm; 0 (and 255 for
        disparity) or non-finite = no estimate.
    reference : ReferenceMaps
    stereo : RectifiedStereo
        For the 3D error through Q.
    include_occlusions : bool
        Valid set "not blue" (True) or "black only" (False).
    domain : {"disparity", "depth"}
    confident : (H, W) array_like of bool, optional
        A confident mask: the black pixels it keeps are the valid set (the
        ``confident`` setting; only with ``include_occlusions=False``).

    Returns
    -------
    dict
        :func:`metric_names` order. "RMS 3D" is over the scored pixels whose
        estimate gives a 3D point (disparity above cx1 - cx2).
    """
    _check_domain(domain)
    values = reference.disparity if domain == DISPARITY else reference.depth_left
    estimate = np.asarray(estimate, dtype=np.float64)
    if estimate.shape != values.shape:
        raise InputError("estimate", f"estimate has shape {estimate.shape}, reference {values.shape}")
    if confident is not None and include_occlusions:
        raise InputError("confident", "the confident setting keeps black pixels only: use include_occlusions=False")
    setting = CONFIDENT if confident is not None else (OCC if include_occlusions else NOC)
    if confident is not None and np.shape(confident) != values.shape:
        raise InputError("confident", f"mask has shape {np.shape(confident)}, reference {values.shape}")
    points = estimate_points(estimate, stereo, domain)
    return _score(estimate, values, error_3d(points, reference.depth_left, stereo),
                  setting_mask(reference.occlusion_left, setting, confident), domain)


def estimate_points(estimate, stereo: RectifiedStereo, domain: str = DISPARITY) -> np.ndarray:
    """3D points of an estimate map (mm, left camera frame): disparities through
    Q, depths along the pixel rays; NaN where there is no estimate or no point."""
    estimate = np.where(ignored_estimates(estimate, domain), np.nan, np.asarray(estimate, dtype=np.float64))
    if domain == DISPARITY:
        return stereo.disparity_to_points(estimate)
    return reference_points(estimate, stereo)


def error_3d(points, ref_depth, stereo: RectifiedStereo) -> np.ndarray:
    """Distance (mm) from each estimated point to the reference point of its pixel."""
    return np.linalg.norm(points - reference_points(ref_depth, stereo), axis=-1)


def _score(estimate, ref, dist3d, valid, domain) -> dict:
    common = valid & np.isfinite(ref)
    scored = common & ~ignored_estimates(estimate, domain)
    metrics = error_metrics(estimate[scored] - ref[scored], domain)
    n_common = int(np.count_nonzero(common))
    metrics["Coverage"] = float(np.count_nonzero(scored) / n_common) if n_common else math.nan
    dist = dist3d[scored]
    dist = dist[np.isfinite(dist)]
    metrics["RMS 3D"] = float(np.sqrt(np.mean(dist ** 2))) if dist.size else math.nan
    return metrics


# --------------------------------------------------------------------------
# Whole datasets
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class SampleResult:
    """Metrics of one frame, modality and valid-pixel setting (``valid``: "occ",
    "noc" or "confident")."""

    experiment: str
    modality: str
    sample: str
    valid: str
    metrics: dict

    @property
    def include_occlusions(self) -> bool:
        """True for servcttk's "occ" setting (the others score black pixels only)."""
        return self.valid == OCC


@dataclass(frozen=True)
class SummaryRow:
    """Mean and sample std over the frames of one experiment/modality/setting."""

    experiment: str
    modality: str
    valid: str
    n_samples: int
    mean: dict
    std: dict

    @property
    def include_occlusions(self) -> bool:
        """True for servcttk's "occ" setting (the others score black pixels only)."""
        return self.valid == OCC


def _nan_stats(values):
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    mean = float(np.mean(v)) if v.size else math.nan
    std = float(np.std(v, ddof=1)) if v.size >= 2 else math.nan
    return mean, std


@dataclass(frozen=True)
class Evaluation:
    """Per-sample results of :func:`evaluate_dataset` and their summaries.

    Attributes
    ----------
    domain : {"disparity", "depth"}
    samples : list of SampleResult
        Ordered by experiment, modality, setting (:data:`VALID_SETTINGS`
        order: included first, as servcttk, then not included, then confident),
        then frame.
    inputs : tuple of Path
        The dataset and estimate folders scored; :meth:`write` never writes
        over, inside or around them.
    valid : tuple of str
        The settings scored (:func:`valid_settings`); they give the table's columns.
    """

    domain: str
    samples: list
    inputs: tuple = ()
    valid: tuple = DEFAULT_VALID

    @property
    def metric_names(self) -> list:
        return metric_names(self.domain)

    def summary(self) -> list:
        """Mean (NaN-skipping, as pandas) and std over samples per group."""
        groups = {}
        for s in self.samples:
            groups.setdefault((s.experiment, s.modality, s.valid), []).append(s)
        rows = []
        for (exp, mod, setting), items in groups.items():
            mean, std = {}, {}
            for name in self.metric_names:
                mean[name], std[name] = _nan_stats([s.metrics[name] for s in items])
            rows.append(SummaryRow(exp, mod, setting, len(items), mean, std))
        return rows

    # -- the paper's tables ------------------------------------------------
    def table_columns(self) -> list:
        """(heading, metric) pairs of the paper-layout table."""
        if self.domain == DISPARITY:
            return [("Bad3 (%)", "Bad3"), ("RMSE 3D (mm)", "RMS 3D"), ("RMSE disparity (px)", "RMS")]
        return [("RMSE depth (mm)", "RMS"), ("RMSE 3D (mm)", "RMS 3D"),
                ("Median abs depth error (mm)", "Median (Absolute)")]

    def table_settings(self) -> list:
        """The settings scored, in the table's order: not included, included, confident."""
        return [s for s in _TABLE_ORDER if s in self.valid]

    def table_rows(self) -> list:
        """Rows of (label, cells): for each column, one cell per setting of
        :meth:`table_settings` ("not included" then "included" by default)."""
        by_key = {(r.experiment, r.modality, r.valid): r for r in self.summary()}
        labels = sorted({(r.experiment, r.modality) for r in by_key.values()},
                        key=lambda k: (natural_key(k[0]), k[1]))
        rows = []
        for exp, mod in labels:
            cells = []
            for _, metric in self.table_columns():
                for setting in self.table_settings():
                    r = by_key.get((exp, mod, setting))
                    cells.append(_cell(r.mean[metric], r.std[metric]) if r else "-")
            rows.append((f"{exp} - {mod}", cells))
        return rows

    def markdown_table(self) -> str:
        """The paper-layout table (Tables 2-4) in Markdown."""
        cols, settings = self.table_columns(), self.table_settings()
        head = "| | " + " | ".join(f"{h}, {_HEADINGS[s]}" for h, _ in cols for s in settings) + " |"
        rule = "|---|" + "---:|" * (len(settings) * len(cols))
        body = ["| " + label + " | " + " | ".join(cells) + " |" for label, cells in self.table_rows()]
        return "\n".join([head, rule] + body) + "\n"

    def text_table(self) -> str:
        """The paper-layout table as aligned plain text (for the terminal)."""
        cols, settings = self.table_columns(), self.table_settings()
        top = [""] + [c for h, _ in cols for c in [h] + [""] * (len(settings) - 1)]
        sub = ["Occlusions:"] + [_TABLE_LABELS[s] for s in settings] * len(cols)
        lines = [top, sub] + [[label] + cells for label, cells in self.table_rows()]
        widths = [max(len(r[i]) for r in lines) for i in range(len(top))]
        out = []
        for r in lines:
            out.append("  ".join(c.ljust(widths[0]) if i == 0 else c.rjust(widths[i]) for i, c in enumerate(r)))
        return "\n".join(out) + "\n"

    # -- files -----------------------------------------------------------
    def sample_csvs(self) -> dict:
        """servcttk's per-sample files: relative path -> CSV text.

        ``<Experiment>/<Modality>/disparity_error_occ.csv``, ``..._noc.csv`` and,
        when scored, ``..._confident.csv`` (``depthmap_error_...`` for depth).
        """
        stem = "disparity_error" if self.domain == DISPARITY else "depthmap_error"
        groups = {}
        for s in self.samples:
            name = f"{s.experiment}/{s.modality}/{stem}_{s.valid}.csv"
            groups.setdefault(name, []).append(s)
        out = {}
        for name, items in groups.items():
            buf = io.StringIO()
            w = csv.writer(buf, lineterminator="\n")
            w.writerow(["Sample"] + self.metric_names)
            for s in items:
                w.writerow([s.sample] + [_num(s.metrics[n]) for n in self.metric_names])
            out[name] = buf.getvalue()
        return out

    def summary_csv(self) -> str:
        """Mean (and std) over samples per Experiment, Modality, setting.

        The setting's column is servcttk's ``occ`` (True / False) while only its
        two settings are scored; with ``confident`` it is ``Valid`` (occ, noc,
        confident), so that no reader takes confident rows for ``occ = False``.
        """
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        names = self.metric_names
        by_name = CONFIDENT in self.valid
        w.writerow(["Experiment", "Modality", "Valid" if by_name else "occ", "Samples"]
                   + names + [f"{n} std" for n in names])
        for r in self.summary():
            w.writerow([r.experiment, r.modality, r.valid if by_name else r.include_occlusions, r.n_samples]
                       + [_num(r.mean[n]) for n in names] + [_num(r.std[n]) for n in names])
        return buf.getvalue()

    def write(self, out_dir, force: bool = False) -> Path:
        """Write the per-sample CSVs, the summary CSV and ``table.md`` (atomic)."""
        out_dir = Path(out_dir)
        stem = "disparity_error" if self.domain == DISPARITY else "depthmap_error"
        with atomic_dir(out_dir, force=force, inputs=self.inputs) as tmp:
            for rel, text in self.sample_csvs().items():
                (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
                (tmp / rel).write_text(text, encoding="utf-8")
            (tmp / f"{stem}_summary.csv").write_text(self.summary_csv(), encoding="utf-8")
            (tmp / "table.md").write_text(self.markdown_table(), encoding="utf-8")
        return out_dir


def _num(x) -> str:
    return "nan" if not math.isfinite(x) else repr(float(x))


def _cell(mean, std) -> str:
    if not math.isfinite(mean):
        return "-"
    return f"{mean:.2f} (±{std:.2f})" if math.isfinite(std) else f"{mean:.2f}"  # as the paper prints


def decode_estimate(raw) -> np.ndarray:
    """Float64 values of an estimate PNG as servcttk reads them.

    16-bit: ``value / 256``; 8-bit: the stored integers, unscaled (whole
    pixels, or whole millimetres for depth; :func:`evaluate_dataset` warns).
    Zeros stay 0 (ignored when scoring).
    """
    raw = np.asarray(raw)
    out = raw.astype(np.float64)
    return out / pngio.SCALE if raw.dtype == np.uint16 else out


def find_estimates(estimates_root, frames) -> dict:
    """Estimate file of each frame: ``<root>/<Experiment>/<id>.png`` or, as
    servcttk, ``<root>/<id>.png``.

    Raises
    ------
    InputError
        Missing estimates (all listed) or a frame with both layouts.
    """
    root = Path(estimates_root)
    if not root.is_dir():
        raise InputError(root, "estimates folder not found" if not root.exists() else "not a folder")
    found, missing = {}, []
    for f in frames:
        nested = root / f.experiment / f"{f.name}.png"
        flat = root / f"{f.name}.png"
        if nested.is_file() and flat.is_file():
            raise InputError(root, f"both {f.experiment}/{f.name}.png and {f.name}.png exist; keep one")
        if nested.is_file() or flat.is_file():
            found[f.id] = nested if nested.is_file() else flat
        else:
            missing.append(f"{f.experiment}/{f.name}.png")
    if missing:
        raise InputError(root, f"no estimate for {len(missing)} frame(s): {listed(missing)} "
                               f"(expected <Experiment>/<id>.png or <id>.png)")
    return found


def unused_estimate_files(estimates_root, used) -> list:
    """Files under ``estimates_root`` that are not among ``used`` (hidden files and folders aside).

    Returns
    -------
    list of str
        Paths relative to the root, naturally sorted.
    """
    root = Path(estimates_root)
    used = {Path(p).resolve() for p in used}
    extra = []
    for path in root.rglob("*"):
        rel = path.relative_to(root)
        if any(part.startswith(".") for part in rel.parts) or not path.is_file():
            continue
        if path.resolve() not in used:
            extra.append(rel.as_posix())
    return sorted(extra, key=natural_key)


def evaluate_dataset(dataset_root, estimates_root, domain: str = DISPARITY, valid=DEFAULT_VALID) -> Evaluation:
    """Score every frame of a dataset that has a reference (paper section 3).

    Parameters
    ----------
    dataset_root : str or Path
        A SERV-CT folder (either reference naming).
    estimates_root : str or Path
        Estimate PNGs named like the reference: ``<Experiment>/<NNN>.png`` or
        flat ``<NNN>.png``; 16-bit x256 (disparity px or depth mm) or 8-bit
        unscaled. The same estimate is scored against every modality.
    domain : {"disparity", "depth"}
        Disparity estimates against ``Disparity``; depth against ``DepthL``.
    valid : str or iterable of str
        The valid-pixel settings to score (:func:`valid_settings`): "occ" and
        "noc" (servcttk's, the default), "confident" (the black pixels of the
        dataset's ``Uncertainty/<Experiment>/Confident/<id>.png`` masks), or "all".

    Returns
    -------
    Evaluation

    Raises
    ------
    InputError
        Besides bad estimates: with "confident", a frame without its mask (the
        first such file named, before any scoring) or a mask that is not 0/255
        8-bit of the frame's size.

    Notes
    -----
    Two things are scored but reported, each with one warning line (count and
    the first few names): files in the estimates folder that no frame with a
    reference reads (a misnamed estimate would otherwise pass unnoticed), and
    8-bit estimates, read unscaled as servcttk does (whole pixels or mm).
    """
    _check_domain(domain)
    settings = valid_settings(valid)
    frames = [f for _, fs in index_dataset(dataset_root) for f in fs if f.references]
    if not frames:
        raise InputError(dataset_root, "no frame has reference maps")
    if CONFIDENT in settings:
        missing = [f.confident_path for f in frames if not f.confident_path.is_file()]
        if missing:
            raise InputError(missing[0], f"confident mask not found ({len(missing)} of {len(frames)} frame(s) "
                                         "lack one; the confident setting reads the masks servct-reg build "
                                         "writes, Uncertainty/<Experiment>/Confident/<id>.png)")
    paths = find_estimates(estimates_root, frames)
    extra = unused_estimate_files(estimates_root, paths.values())
    if extra:
        log.warning("%s: %d file(s) match no frame with a reference and are not scored: %s",
                    estimates_root, len(extra), listed(extra))
    ref_kind = "Disparity" if domain == DISPARITY else "DepthL"
    rows, eight_bit = [], []
    for f in frames:
        stereo = f.read_stereo()
        est_path = paths[f.id]
        raw = pngio.read_gray(est_path)
        stereo.check_image_size(raw.shape, est_path)
        if raw.dtype == np.uint8:
            eight_bit.append(Path(est_path).relative_to(estimates_root).as_posix())
        estimate = decode_estimate(raw)
        points = estimate_points(estimate, stereo, domain)
        confident = f.read_confident(stereo) if CONFIDENT in settings else None
        for modality in f.references:
            values = f.read_values(modality, ref_kind, stereo)
            depth = values if ref_kind == "DepthL" else f.read_values(modality, "DepthL", stereo)
            occ = f.read_occlusion(modality, "OcclusionL", stereo)
            dist3d = error_3d(points, depth, stereo)
            for setting in settings:
                metrics = _score(estimate, values, dist3d, setting_mask(occ, setting, confident), domain)
                rows.append(SampleResult(f.experiment, modality, f.name, setting, metrics))
    if eight_bit:
        unit = "px" if domain == DISPARITY else "mm"
        log.warning("%s: %d estimate(s) are 8-bit PNGs, scored as whole %s unscaled (as servcttk), "
                    "not as 16-bit value/256: %s", estimates_root, len(eight_bit), unit, listed(eight_bit))
    rows.sort(key=lambda s: (natural_key(s.experiment), s.modality, VALID_SETTINGS.index(s.valid), s.sample))
    return Evaluation(domain=domain, samples=rows, inputs=(Path(dataset_root), Path(estimates_root)),
                      valid=settings)


__all__ = [
    "BAD_THRESHOLDS", "CONFIDENT", "DEFAULT_VALID", "DEPTH", "DISPARITY", "Evaluation", "IGNORED_DISPARITIES",
    "NOC", "OCC", "SampleResult", "SummaryRow", "VALID_SETTINGS", "decode_estimate", "error_metrics",
    "evaluate_dataset", "evaluate_sample", "error_3d", "estimate_points", "find_estimates", "ignored_estimates",
    "metric_names", "reference_points", "setting_mask", "unused_estimate_files", "valid_mask", "valid_settings",
]

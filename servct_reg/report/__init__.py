"""The dataset's QA page: ``servct-reg report`` and :func:`write_report` (docs/report.md).

:mod:`.writer` gathers what a page shows from the dataset, the estimates (scored
by :mod:`servct_reg.evaluate`) and the demo's ``truth_error.json``;
:mod:`.figures` draws its images with NumPy and OpenCV; :mod:`.page` holds the
HTML pieces (every text escaped).
"""

from .writer import DEFAULT_FOLDER, TRUTH_ERROR_FILE, check_report_place, write_report

__all__ = ["DEFAULT_FOLDER", "TRUTH_ERROR_FILE", "check_report_place", "write_report"]

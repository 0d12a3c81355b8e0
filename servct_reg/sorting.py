"""Natural name order ("frame_2" before "frame_10"), shared by the dataset reader and the image-pair finder."""

from __future__ import annotations

import re

_DIGITS = re.compile(r"(\d+)")


def natural_key(name: str):
    """Sort key that orders "Experiment_2" before "Experiment_10", ignoring case.

    Parameters
    ----------
    name : str

    Returns
    -------
    tuple
        Compares runs of digits as numbers and the rest case-insensitively;
        names equal but for case are ordered by their exact characters, so the
        order never depends on the order the names came in (a folder listing).
    """
    parts = _DIGITS.split(name)
    return [int(t) if t.isdigit() else t.lower() for t in parts], parts

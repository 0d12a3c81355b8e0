"""Tissue classes of the phantom's anatomy, shared by geometry, CT and imaging."""

from __future__ import annotations

import enum


class Material(enum.IntEnum):
    """Material of a surface triangle (or a CT voxel's tissue class)."""

    CAVITY_WALL = 1  # muscle / peritoneum lining the opened cavity
    LIVER = 2
    KIDNEY = 3  # smooth, featureless, specular
    KIDNEY_FASCIA = 4  # thin layer over the kidney (frames "with fascia")
    BOWEL = 5
    FAT = 6
    MEMBRANE = 7  # thin membranes a single CT threshold misses

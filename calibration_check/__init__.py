"""calibration_check: the calibration-object verification of servct-reg (paper 2.5).

A chessboard with ceramic beads, scanned in CT with the endoscope, photographed from many
viewpoints (COLMAP through pycolmap) and imaged by the stereo endoscope: the beads register
the photogrammetric model to CT, the chessboard checks the endoscope's reconstruction, and
the fit finds the effective pinhole inside the endoscope. Built on ``servct_reg``; never
imported by it.
"""

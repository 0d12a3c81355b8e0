"""Digital-twin phantom: realistic SERV-CT inputs with known ground truth.

It simulates the paper's experiment (sections 2.1-2.4) and writes its outputs as
real inputs arrive (NIfTI, PNG, 3D Slicer markups, JSON, case.toml), plus a
separate ``truth/`` folder that lets tests measure every stage's error.
"""

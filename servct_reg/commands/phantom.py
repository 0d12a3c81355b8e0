"""``servct-reg phantom OUT``: a digital-twin case folder with its ground truth."""

from __future__ import annotations

import argparse

NAME = "phantom"
HELP = "generate a digital-twin phantom: a case folder (CT, images, marks, edits) and its truth"

# Literal copy of sorted(servct_reg.phantom.generate.PRESETS), so that --help imports no
# rendering library; tests/test_cli.py checks that they agree.
PRESETS = ("full", "small")


def add_arguments(p):
    p.add_argument("out", help="output folder; gets case/ (the inputs, with case.toml) and truth/")
    p.add_argument("--experiment", type=int, choices=(1, 2), default=1,
                   help="1: first animal, 30 degree scope; 2: second animal, 0 degree scope (default 1)")
    p.add_argument("--frames", type=int, help="number of frames (default: 8 for full, 1 for small)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0); same seed, same bytes")
    p.add_argument("--preset", choices=PRESETS, default="full",
                   help="small: ~1 mm CT voxels, for tests; full: O-arm-like 0.42 x 0.42 x 0.78 mm (default)")
    p.add_argument("--calibration-pairs", type=int, help="chessboard pairs (default 18 for Expt. 1, 14 for Expt. 2)")
    p.add_argument("--scan", action=argparse.BooleanOptionalAction, default=None,
                   help="write the textured structured-light scan under case/scan/ (default: Experiment 2 only)")
    p.add_argument("--axis-aligned", action="store_true", help="CT direction = identity (default: oblique)")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")


def run(args) -> int:
    from ..outputs import prepare_output
    from ..phantom.generate import PhantomOptions, generate_phantom

    prepare_output(args.out, force=args.force)  # no inputs; place checked before any rendering
    options = PhantomOptions(
        experiment=args.experiment, frames=args.frames, seed=args.seed, preset=args.preset,
        calibration_pairs=args.calibration_pairs, oblique=not args.axis_aligned, scan=args.scan,
    )
    result = generate_phantom(args.out, options, force=args.force)
    print(f"case:  {result.case_path}")
    print(f"truth: {result.truth_dir}")
    return 0

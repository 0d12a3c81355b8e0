"""``servct-reg baseline``: classical stereo disparities for every frame of a dataset."""

from __future__ import annotations

NAME = "baseline"
HELP = "compute SGBM or quasi-dense (Stereo-UCL) disparities for a SERV-CT dataset"

# Literal copies of servct_reg.baselines.METHODS and SGBMOptions().num_disparities, so that
# --help does not import OpenCV; tests/test_cli.py checks that they agree.
METHODS = ("sgbm", "quasidense")
NUM_DISPARITIES = 160


def add_arguments(parser) -> None:
    parser.add_argument("dataset", help="SERV-CT dataset folder")
    parser.add_argument("--method", required=True, choices=METHODS,
                        help="sgbm: OpenCV semi-global matching; quasidense: OpenCV contrib QuasiDenseStereo")
    parser.add_argument("--out", required=True,
                        help="output folder of <Experiment>/<NNN>.png disparities (uint16 = d * 256, 0 = none); "
                             "never the dataset, inside it or around it")
    parser.add_argument("--num-disparities", type=int, default=NUM_DISPARITIES,
                        help="sgbm: search range in px above cx1 - cx2, a multiple of 16 "
                             "(default %(default)s, for 720x576 endoscope images)")
    parser.add_argument("--flat", action="store_true",
                        help="write <out>/<NNN>.png (one folder, as servcttk reads) instead of <Experiment>/<NNN>.png")
    parser.add_argument("--force", action="store_true", help="replace an existing --out folder")


def run(args) -> int:
    from ..baselines import SGBMOptions, write_baseline
    from ..outputs import prepare_output

    prepare_output(args.out, inputs=(args.dataset,), force=args.force)
    options = SGBMOptions(num_disparities=args.num_disparities) if args.method == "sgbm" else None
    report = write_baseline(args.dataset, args.out, args.method, options=options, force=args.force, flat=args.flat)
    n = len(report.coverage)
    mean = sum(report.coverage.values()) / n if n else 0.0
    print(f"{args.method}: {n} frame(s) written to {args.out}, mean coverage {100 * mean:.1f}%")
    return 0

"""``servct-reg demo``: phantom -> dataset -> baselines -> evaluation, end to end."""

from __future__ import annotations

NAME = "demo"
HELP = "run the whole toolkit on the digital-twin phantom and print the reference accuracy and evaluation"

# Literal copies of servct_reg.demo.DemoOptions' defaults, so that --help imports no library
# module; tests/test_cli.py checks that they agree.
FRAMES, PRESET, STARTS, SEED = 2, "small", 3, 0


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="demo-output", help="output folder (default %(default)s)")
    parser.add_argument("--force", action="store_true", help="replace an existing output folder")
    parser.add_argument("--frames", type=int, default=FRAMES, help="frames per experiment (default %(default)s)")
    parser.add_argument("--preset", choices=("small", "full"), default=PRESET,
                        help="phantom CT preset (default %(default)s; full is O-arm-like and slower)")
    parser.add_argument("--starts", type=int, default=STARTS, help="alignments per frame (default %(default)s)")
    parser.add_argument("--seed", type=int, default=SEED)


def run(args) -> int:
    from ..demo import DemoOptions, run_demo
    from ..outputs import prepare_output

    prepare_output(args.out, force=args.force)  # before the phantom, the build and the baselines
    print(run_demo(args.out, DemoOptions(args.frames, args.preset, args.starts, args.seed), force=args.force), end="")
    return 0

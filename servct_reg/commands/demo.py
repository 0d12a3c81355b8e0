"""``servct-reg demo``: phantom -> dataset -> baselines -> evaluation, end to end."""

from __future__ import annotations

from ..demo import DemoOptions, run_demo

NAME = "demo"
HELP = "run the whole toolkit on the digital-twin phantom and print the reference accuracy and evaluation"


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="demo-output", help="output folder (default %(default)s)")
    parser.add_argument("--force", action="store_true", help="replace an existing output folder")
    parser.add_argument("--frames", type=int, default=2, help="frames per experiment (default %(default)s)")
    parser.add_argument("--preset", choices=("small", "full"), default="small",
                        help="phantom CT preset (default %(default)s; full is O-arm-like and slower)")
    parser.add_argument("--starts", type=int, default=3, help="alignments per frame (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0)


def run(args) -> int:
    print(run_demo(args.out, DemoOptions(args.frames, args.preset, args.starts, args.seed), force=args.force), end="")
    return 0

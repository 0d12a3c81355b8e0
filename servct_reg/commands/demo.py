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
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="frames built in parallel on a local Dask cluster of N workers (default 1)")
    cache = parser.add_mutually_exclusive_group()
    cache.add_argument("--cache", default=None, metavar="DIR",
                       help="the build's stage cache (default: as servct-reg build's)")
    cache.add_argument("--no-cache", action="store_true", help="compute every stage of the build")
    parser.add_argument("--progress", choices=("auto", "bars", "log", "off"), default="auto",
                        help="the build's progress bars or log lines (default: bars on a terminal)")


def run(args) -> int:
    from ..cache import StageCache, default_cache_dir
    from ..demo import DemoOptions, run_demo
    from ..outputs import prepare_output

    options = DemoOptions(args.frames, args.preset, args.starts, args.seed, args.jobs)
    prepare_output(args.out, force=args.force)  # before the phantom, the build and the baselines
    cache = None if args.no_cache else StageCache(args.cache if args.cache is not None else default_cache_dir())
    print(run_demo(args.out, options, force=args.force, cache=cache, progress=args.progress), end="")
    return 0

"""``servct-reg build``: case folder(s) -> SERV-CT dataset (paper section 2 end to end).

Only argparse at import time: the library (Open3D, OpenCV, SimpleITK) is imported
when the command runs. Unset arguments keep the library options' defaults.
"""

from __future__ import annotations

NAME = "build"
HELP = "build a SERV-CT dataset from case folders: segment, locate, align, average, render"


def add_arguments(parser) -> None:
    parser.add_argument("cases", nargs="+", metavar="CASE.toml", help="one case file per experiment")
    parser.add_argument("--out", required=True, help="dataset folder to create")
    parser.add_argument("--force", action="store_true", help="replace an existing --out folder")
    parser.add_argument("--starts", type=int, default=None,
                        help="alignments per frame in the multi-start set (default: AlignOptions.n_starts, 6)")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of the multi-start perturbations (default: AlignOptions.seed, 0)")
    parser.add_argument("--naming", choices=("reference", "ground_truth"), default=None,
                        help="reference folder naming: Reference_* (public release, default) or Ground_truth_* "
                             "(servcttk)")
    parser.add_argument("--alignment", choices=("auto", "manual", "both"), default=None,
                        help="automatic multi-start alignment (default), the case's manual alignments, or both pooled")
    parser.add_argument("--no-overlays", action="store_true", help="do not write overlay images")
    parser.add_argument("--visibility", choices=("hybrid", "exact", "depth"), default=None,
                        help="occlusion test: hybrid (default: the exact ray test, cast only where the depth "
                             "comparison is ambiguous), exact (a ray for every pixel) or depth (the paper's "
                             "comparison)")
    parser.add_argument("--texture", choices=("auto", "on", "off"), default=None,
                        help="use the case's textured scan in the alignment: auto (default: where the view "
                             "itself lacks texture and the scan's texture covers it), on, or off")
    confident = parser.add_mutually_exclusive_group()
    confident.add_argument("--confident-max-std", type=float, default=None, metavar="PX", dest="confident_max_std",
                           help="write Uncertainty/<Experiment>/Confident/<id>.png: 255 on the black pixels with a "
                                "reference whose DisparityStd is at most PX (default: "
                                "BuildOptions.confident_max_std_px, 1.0)")
    confident.add_argument("--no-confident", action="store_true", help="write no confident masks")
    scale = parser.add_argument_group("where the frames run (docs/scale.md; none of it changes the dataset's bytes)")
    scale.add_argument("--jobs", type=int, default=1, metavar="N",
                       help="frames in parallel on a local Dask cluster of N worker processes (default 1: in this "
                            "process, one after another)")
    scale.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                       help="run the frames on the workers of this running Dask scheduler (they must see the case "
                            "files at the same paths); --jobs is then ignored")
    scale.add_argument("--threads-per-task", type=int, default=None, metavar="N",
                       help="threads each frame may use (default: the cores divided among the jobs)")
    scale.add_argument("--keep-going", action="store_true",
                       help="when frames fail, still write the dataset of the others (exit status 1, failures "
                            "listed in build_report.json)")
    cache = scale.add_mutually_exclusive_group()
    cache.add_argument("--cache", default=None, metavar="DIR",
                       help="stage cache folder (default: $SERVCT_REG_CACHE, else $XDG_CACHE_HOME/servct-reg or "
                            "~/.cache/servct-reg)")
    cache.add_argument("--no-cache", action="store_true", help="compute every stage, read and write no cache")
    scale.add_argument("--progress", choices=("auto", "bars", "log", "off"), default="auto",
                       help="progress bars (auto: on a terminal), log lines (auto: otherwise) or neither")
    parser.add_argument("--pinhole-offset", choices=("start", "hold"), default=None, dest="pinhole_offset",
                        help="with a case that names a pinhole_offset file (the calibration check's): start the "
                             "shift along the shaft there and search about it (default), or hold it there")


def _given(**values) -> dict:
    """The arguments the user set (None: keep the options' default)."""
    return {k: v for k, v in values.items() if v is not None}


def options_from_args(args):
    """The :class:`~servct_reg.pipeline.BuildOptions` the arguments ask for."""
    from dataclasses import replace

    from ..pipeline import BuildOptions

    options = BuildOptions()
    confident = {"confident_max_std_px": None} if args.no_confident else _given(
        confident_max_std_px=args.confident_max_std)
    return replace(
        options,
        align=replace(options.align, **_given(n_starts=args.starts, seed=args.seed)),
        reference=replace(options.reference, **_given(visibility=args.visibility)),
        **_given(naming=args.naming, alignment=args.alignment, overlays=False if args.no_overlays else None,
                 texture=args.texture, pinhole_offset_mode=args.pinhole_offset),
        **confident,
    )


def _line(case: str, f: dict) -> str:
    c = f["consensus"]
    reasons = f" ({'; '.join(c['low_confidence_reasons'])})" if c["low_confidence_reasons"] else ""
    scan = ""
    if "scan" in f:
        scan = (f", scan RMSE {f['scan']['inlier_rmse_mm']:.3f} mm over {100 * f['scan']['overlap_fraction']:.0f} %"
                f" of it, texture {'on' if f['texture']['used'] else 'off'}")
    return (f"{case} frame {f['id']:03d}: {c['n_inliers']}/{c['n_alignments']} inliers, "
            f"spread {c['inlier_spread_px_max']:.3f} px, shift {f['final_params']['shift_mm']:+.2f} mm{scan}, "
            f"confidence {c['confidence']}{reasons}")


def execution_from_args(args):
    """The :class:`~servct_reg.pipeline.ExecutionOptions` and the stage cache the arguments ask for."""
    from ..cache import StageCache, default_cache_dir
    from ..pipeline import ExecutionOptions

    execution = ExecutionOptions(jobs=args.jobs, scheduler=args.scheduler, keep_going=args.keep_going,
                                 threads_per_task=args.threads_per_task, progress=args.progress)
    cache = None if args.no_cache else StageCache(args.cache if args.cache is not None else default_cache_dir())
    return execution, cache


def run(args) -> int:
    import sys

    from ..pipeline import build_dataset

    execution, cache = execution_from_args(args)
    result = build_dataset(args.cases, args.out, options_from_args(args), force=args.force, execution=execution,
                           cache=cache)
    for case in result.report["cases"]:
        for f in case["frames"]:
            print(_line(case["case"], f))
    print(f"wrote {result.out}")
    for failure in result.failures:
        print(f"servct-reg: error: {failure}", file=sys.stderr)
    if result.failures:
        print(f"servct-reg: {len(result.failures)} frame(s) failed; the dataset holds the others", file=sys.stderr)
        return 1
    return 0

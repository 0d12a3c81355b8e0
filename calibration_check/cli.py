"""The ``calibration-check`` command line (docs/calibration_check.md, "Running the check").

- ``calibration-check phantom OUT --experiment 1|2 [--seed S] [--preset small|full]``:
  the synthetic calibration object (its CT with the endoscope, photos, endoscope pair,
  calibration, marks and ``check.toml``) and its truth;
- ``calibration-check run CHECK.toml --out DIR``: the whole check on a ``CHECK.toml``;
- ``calibration-check demo [--out DIR]``: both, with the check's figures against the
  phantom's truth.

Exit statuses as ``servct-reg``'s (:func:`servct_reg.cli.run_guarded`): 0 done; 2 bad
input, one line naming the file and the problem, nothing written; 130 interrupted;
128 + N terminated by signal N. Only ``argparse`` is imported at the top, so ``--help``
loads no library.
"""

from __future__ import annotations

import argparse
import logging
import sys

PROG = "calibration-check"
#: Literal copies of the phantom's presets and the matching modes (``--help`` imports nothing).
PRESETS = ("full", "small")
MATCHING = ("exhaustive", "sequential", "spatial")


def _check_options(args):
    from .run import CheckOptions

    return CheckOptions(matching=args.matching, threads=args.threads, seed=getattr(args, "colmap_seed", 0))


def _phantom(args) -> int:
    from servct_reg.outputs import prepare_output

    from .phantom import CheckPhantomOptions, generate_check_phantom

    prepare_output(args.out, force=args.force)  # checked before any rendering
    result = generate_check_phantom(args.out, CheckPhantomOptions(experiment=args.experiment, seed=args.seed,
                                                                  preset=args.preset), force=args.force)
    print(f"check: {result.check_path}")
    print(f"truth: {result.truth_dir}")
    return 0


def key_figures(summary: dict) -> list:
    """The report's headline figures as printed lines."""
    p, r, e = summary["photogrammetry"], summary["registration"], summary["endoscope"]
    d, t = summary["chessboard_to_ct_plane_mm"], summary["tre_mm"]
    return [
        f"photos registered        {p['n_registered']} of {p['n_photos']} ({p['registered_fraction']:.0%}, "
        f"{p['matching']} matching)",
        f"FRE                      {r['fre_mm']:.3f} mm over {len(r['pairs'])} beads "
        f"(similarity scale {r['similarity_scale']:.4f})",
        f"TRE at the corners       {t['rms_over_corners']:.3f} mm RMS (max {t['max']:.3f})",
        f"corners to CT plane      {d['rms']:.3f} mm RMS (max {d['max_abs']:.3f})",
        f"endoscope residual       {e['rms_before_mm']:.3f} mm before, {e['rms_after_mm']:.3f} mm after the fit",
        f"scale error              {e['scale_error_before']:+.4f} before, {e['scale_error_after']:+.4f} after",
        f"pinhole offset           {e['pinhole_offset_mm']:.3f} +/- {e['pinhole_offset_std_mm']:.3f} mm",
    ]


def _run(args) -> int:
    from .check_file import read_check
    from .run import run_check

    spec = read_check(args.check)
    options = _check_options(args)  # checked before any work
    report = run_check(spec, args.out, options, force=args.force)
    print("\n".join(key_figures(report.summary)))
    print(f"report: {report.out / 'report.md'}")
    print(f"pinhole offset for case.toml: {report.out / 'pinhole_offset.json'}")
    return 0


def _demo(args) -> int:
    from .demo import run_demo

    print(run_demo(args.out, preset=args.preset, experiment=args.experiment, seed=args.seed,
                   options=_check_options(args), force=args.force), end="")
    return 0


def _add_check_options(p) -> None:
    p.add_argument("--matching", choices=MATCHING, default="exhaustive",
                   help="COLMAP feature matching (default %(default)s)")
    p.add_argument("--threads", type=int, default=1,
                   help="COLMAP threads (default 1: the same report bytes every run; more are only nearly "
                        "reproducible)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG, description="The calibration-object check of servct-reg (paper 2.5, Fig. 5): photogrammetry, "
                               "CT beads, landmark registration, the endoscope's chessboard and its pinhole offset.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug detail")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("phantom", help="generate the synthetic calibration object: check/ (with check.toml) "
                                       "and truth/")
    p.add_argument("out", help="output folder")
    p.add_argument("--experiment", type=int, choices=(1, 2), default=1,
                   help="the endoscope, rig and pinhole offset of servct-reg phantom's experiment (default 1)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0); same seed, same bytes")
    p.add_argument("--preset", choices=PRESETS, default="full",
                   help="full: 24 photos at 1600x1200 (default); small: about 10 at 800x600, for tests")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    p.set_defaults(_run=_phantom)

    p = sub.add_parser("run", help="run the check on a CHECK.toml")
    p.add_argument("check", help="the CHECK.toml (docs/calibration_check.md)")
    p.add_argument("--out", required=True, help="output folder: report.md, report.json, figures/, "
                                                "pinhole_offset.json, timings.json")
    p.add_argument("--force", action="store_true", help="replace an existing output folder (never an input)")
    _add_check_options(p)
    p.set_defaults(_run=_run)

    p = sub.add_parser("demo", help="the phantom and its check, with the figures against the truth")
    p.add_argument("--out", default="demo-output/calibration_check", help="output folder (default %(default)s)")
    p.add_argument("--preset", choices=PRESETS, default="small", help="phantom preset (default %(default)s)")
    p.add_argument("--experiment", type=int, choices=(1, 2), default=1, help="(default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="phantom seed (default %(default)s)")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    _add_check_options(p)
    p.set_defaults(_run=_demo)
    return parser


def main(argv=None) -> int:
    from servct_reg.cli import run_guarded

    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    return run_guarded(PROG, lambda: args._run(args))


if __name__ == "__main__":
    sys.exit(main())

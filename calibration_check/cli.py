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
from pathlib import Path

PROG = "calibration-check"
#: Literal copies of the phantom's presets and the matching modes (``--help`` imports nothing).
PRESETS = ("full", "small")
MATCHING = ("exhaustive", "sequential", "spatial")


def _check_options(args):
    from .run import CheckOptions

    return CheckOptions(matching=args.matching, threads=args.threads, first_octave=args.first_octave,
                        max_features=args.max_features)


def _phantom(args) -> int:
    from servct_reg.outputs import prepare_output

    from .phantom import CheckPhantomOptions, generate_check_phantom

    prepare_output(args.out, force=args.force)  # checked before any rendering
    generate_check_phantom(args.out, CheckPhantomOptions(experiment=args.experiment, seed=args.seed,
                                                         preset=args.preset), force=args.force)
    print(f"check: {Path(args.out) / 'check' / 'check.toml'}")
    print(f"truth: {Path(args.out) / 'truth'}")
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


def truth_errors(summary: dict, truth) -> dict:
    """The check's findings against the phantom's truth (``truth_error.json`` of the demo).

    Parameters
    ----------
    summary : dict
        ``report.json``'s content.
    truth : calibration_check.phantom.CheckTruth
    """
    import numpy as np

    from servct_reg import frames

    true_beads = {b.name: np.asarray(b.centre_mm, float) for b in truth.object.beads}
    measured = summary["photogrammetry"]["beads_board_mm"]
    bead_err = {n: float(np.linalg.norm(np.asarray(v) - true_beads[n])) for n, v in measured.items()}
    corners = truth.object.corner_points()
    ct_from_board = np.asarray(summary["registration"]["ct_from_board"], float)
    mapped = frames.apply(ct_from_board, corners)
    true_ct = frames.apply(np.asarray(truth.ct_from_board, float), corners)
    corner_err = np.linalg.norm(mapped - true_ct, axis=1)
    offset = summary["endoscope"]["pinhole_offset_mm"]
    return {
        "meaning": "the check's findings against the phantom's truth (mm)",
        "beads_in_photos_mm": {"per_bead": bead_err, "max": max(bead_err.values())},
        "corners_mapped_to_ct_mm": {"rms": float(np.sqrt(np.mean(corner_err ** 2))), "max": float(corner_err.max())},
        "pinhole_offset_mm": {"measured": offset, "true": float(truth.pinhole_offset_mm),
                              "error": offset - float(truth.pinhole_offset_mm),
                              "std": summary["endoscope"]["pinhole_offset_std_mm"]},
    }


def truth_lines(errors: dict) -> list:
    b, c, p = errors["beads_in_photos_mm"], errors["corners_mapped_to_ct_mm"], errors["pinhole_offset_mm"]
    return [f"beads vs truth           {b['max']:.3f} mm at most (board coordinates, from the photos)",
            f"corners in CT vs truth   {c['rms']:.3f} mm RMS (max {c['max']:.3f})",
            f"pinhole offset vs truth  {p['measured']:.3f} mm measured, {p['true']:.3f} mm true "
            f"(error {p['error']:+.3f}, std {p['std']:.3f})"]


def run_demo(out, preset: str = "small", experiment: int = 1, seed: int = 0, options=None,
             force: bool = False) -> str:
    """The synthetic calibration object and its check, into ``out``; returns the printed report.

    ``out/phantom/`` holds the phantom (``check/``, ``truth/``), ``out/check/`` the check's
    output, ``out/truth_error.json`` the findings against the truth and
    ``out/demo_report.txt`` what is printed.
    """
    import json

    from servct_reg.jsonio import to_jsonable
    from servct_reg.outputs import atomic_dir, prepare_output

    from .check_file import read_check
    from .phantom import CheckPhantomOptions, generate_check_phantom, load_check_truth
    from .run import CheckOptions, run_check

    out = Path(out)
    prepare_output(out, force=force)
    phantom_options = CheckPhantomOptions(experiment=experiment, seed=seed, preset=preset)
    options = CheckOptions() if options is None else options
    with atomic_dir(out, force=force) as tmp:
        generate_check_phantom(tmp / "phantom", phantom_options)
        report = run_check(read_check(tmp / "phantom" / "check" / "check.toml"), tmp / "check", options)
        errors = truth_errors(report.summary, load_check_truth(tmp / "phantom" / "truth"))
        (tmp / "truth_error.json").write_text(json.dumps(to_jsonable(errors), indent=2) + "\n", encoding="utf-8")
        stages = report.seconds["stages"]
        lines = [f"Calibration check on the phantom (Experiment {experiment}, {preset} preset, seed {seed}):",
                 *key_figures(report.summary), *truth_lines(errors),
                 "seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in stages.items())
                 + f"; total {report.seconds['total_seconds']:.0f}",
                 f"report: {out / 'check' / 'report.md'}"]
        text = "\n".join(lines) + "\n"
        (tmp / "demo_report.txt").write_text(text, encoding="utf-8")
    return text


def _demo(args) -> int:
    print(run_demo(args.out, preset=args.preset, experiment=args.experiment, seed=args.seed,
                   options=_check_options(args), force=args.force), end="")
    return 0


def _add_check_options(p) -> None:
    p.add_argument("--matching", choices=MATCHING, default="exhaustive",
                   help="COLMAP feature matching (default %(default)s)")
    p.add_argument("--first-octave", type=int, choices=(-1, 0), default=0,
                   help="SIFT's first octave (default 0: the photo at full size; -1, COLMAP's own default, doubles "
                        "it first, about twice the check's time)")
    p.add_argument("--max-features", type=int, default=4096,
                   help="SIFT features per photo (default %(default)s; COLMAP's own default is 8192)")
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

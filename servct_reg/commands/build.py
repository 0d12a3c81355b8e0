"""``servct-reg build``: case folder(s) -> SERV-CT dataset (paper section 2 end to end)."""

from __future__ import annotations

import logging
from dataclasses import replace

from ..pipeline import BuildOptions, build_dataset

NAME = "build"
HELP = "build a SERV-CT dataset from case folders: segment, locate, align, average, render"

log = logging.getLogger(__name__)


def add_arguments(parser) -> None:
    parser.add_argument("cases", nargs="+", metavar="CASE.toml", help="one case file per experiment")
    parser.add_argument("--out", required=True, help="dataset folder to create")
    parser.add_argument("--force", action="store_true", help="replace an existing --out folder")
    parser.add_argument("--starts", type=int, default=None,
                        help="alignments per frame in the multi-start set (default 6)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the multi-start perturbations")
    parser.add_argument("--naming", choices=("reference", "ground_truth"), default="reference",
                        help="reference folder naming: Reference_* (public release) or Ground_truth_* (servcttk)")
    parser.add_argument("--alignment", choices=("auto", "manual", "both"), default="auto",
                        help="automatic multi-start alignment (default), the case's manual alignments, or both pooled")
    parser.add_argument("--no-overlays", action="store_true", help="do not write overlay images")
    parser.add_argument("--visibility", choices=("exact", "depth"), default="exact",
                        help="occlusion test: exact ray casting (default) or the paper's depth comparison")


def run(args) -> int:
    options = BuildOptions(naming=args.naming, overlays=not args.no_overlays, alignment=args.alignment)
    align = replace(options.align, seed=args.seed, **({"n_starts": args.starts} if args.starts else {}))
    options = replace(options, align=align, reference=replace(options.reference, visibility=args.visibility))
    report = build_dataset(args.cases, args.out, options, force=args.force)
    for case in report["cases"]:
        for f in case["frames"]:
            c = f["consensus"]
            print(f"{case['case']} frame {f['id']:03d}: {c['n_inliers']}/{c['n_alignments']} inliers, "
                  f"spread {c['inlier_spread_px_max']:.3f} px, shift {f['final_params']['shift_mm']:+.2f} mm, "
                  f"confidence {c['confidence']}" + (f" ({'; '.join(c['low_confidence_reasons'])})"
                                                     if c["low_confidence_reasons"] else ""))
    print(f"wrote {args.out}")
    return 0

"""``servct-reg report``: an HTML QA page of a dataset (docs/report.md)."""

from __future__ import annotations

NAME = "report"
HELP = ("write an HTML QA report of a SERV-CT dataset: images, overlays, reference and uncertainty maps, "
        "the estimates' errors and the paper's tables")


def add_arguments(parser) -> None:
    parser.add_argument("dataset", help="SERV-CT dataset folder (servct-reg build's extras are shown when present)")
    parser.add_argument("estimates", nargs="*",
                        help="folders of disparity estimates, as servct-reg evaluate reads them "
                             "(<Experiment>/<NNN>.png or <NNN>.png, uint16 = d * 256, 0 = none)")
    parser.add_argument("--truth-error", metavar="FILE",
                        help="the truth_error.json servct-reg demo writes (default: truth_error.json beside "
                             "the dataset, if there is one)")
    parser.add_argument("--out", metavar="DIR",
                        help="report folder (default DATASET/report; directly inside the dataset or outside it)")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing report folder (only one this command wrote)")


def run(args) -> int:
    from ..report import write_report

    index = write_report(args.dataset, args.estimates, out=args.out, truth_error=args.truth_error, force=args.force)
    print(f"report written to {index}")
    return 0

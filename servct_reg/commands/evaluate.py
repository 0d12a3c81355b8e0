"""``servct-reg evaluate``: score disparity (or depth) estimates against a dataset."""

from __future__ import annotations

import logging

NAME = "evaluate"
HELP = "score disparity or depth estimates against a SERV-CT dataset (servcttk metrics, paper tables)"

log = logging.getLogger(__name__)


def add_arguments(parser) -> None:
    parser.add_argument("dataset", help="SERV-CT dataset folder (Reference_* or Ground_truth_* naming)")
    parser.add_argument("estimates", help="folder of estimate PNGs: <Experiment>/<NNN>.png or <NNN>.png, "
                                          "uint16 = value * 256, 0 = no estimate")
    parser.add_argument("--depth", action="store_true",
                        help="estimates are depth maps in mm (scored against DepthL), not disparities")
    parser.add_argument("--valid", default="occ,noc", metavar="SETTINGS",
                        help="valid-pixel settings to score, comma-separated: occ (occlusions included), noc (not "
                             "included), confident (the black pixels of the dataset's Uncertainty/<Experiment>/"
                             "Confident masks), or all (default: occ,noc, servcttk's two)")
    parser.add_argument("--out", help="write per-sample CSVs, a summary CSV and table.md to this folder "
                                      "(never one of the inputs, inside one or around one)")
    parser.add_argument("--force", action="store_true", help="replace an existing --out folder")


def run(args) -> int:
    from ..evaluate import DEPTH, DISPARITY, evaluate_dataset, valid_settings
    from ..outputs import prepare_output

    # Checked before the (long) scoring, not after; the output never touches an input.
    settings = valid_settings(args.valid)
    if args.out:
        prepare_output(args.out, inputs=(args.dataset, args.estimates), force=args.force)
    evaluation = evaluate_dataset(args.dataset, args.estimates, DEPTH if args.depth else DISPARITY, settings)
    print(evaluation.text_table(), end="")
    if args.out:
        evaluation.write(args.out, force=args.force)
        log.info("wrote %d per-sample rows to %s", len(evaluation.samples), args.out)
    return 0

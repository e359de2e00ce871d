"""``mergeirl report RUN``: the thesis's figures and the run's tables on one HTML page."""

from __future__ import annotations

import argparse

from mergeirl.errors import InputError

HELP = "write report.html (self-contained) and the figures' PNGs into a run folder"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", metavar="RUN", help="run folder")
    parser.add_argument("--dpi", type=int, default=110, help="figure resolution (default 110)")
    parser.add_argument("--merge-section", type=int, default=None, metavar="M",
                        help="section drawn by gap block (Fig 4.11; default: the one holding 640 ft)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def main(args: argparse.Namespace) -> int:
    from mergeirl.report import report_run

    if args.dpi < 1:
        raise InputError(f"--dpi: must be at least 1, got {args.dpi}")
    path = report_run(args.run, dpi=args.dpi, merge_section=args.merge_section,
                      progress=not args.quiet)
    print(path)
    return 0

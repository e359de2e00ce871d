"""``mergeirl report RUN``: the thesis's figures and the run's tables on one HTML page."""

from __future__ import annotations

import argparse

HELP = "write report.html (self-contained) and the figures' PNGs into a run folder"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mergeirl.report import ReportOptions

    parser.add_argument("run", metavar="RUN", help="run folder")
    ReportOptions.add_arguments(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def main(args: argparse.Namespace) -> int:
    from mergeirl.report import ReportOptions, report_run

    path = report_run(args.run, options=ReportOptions.from_args(args), progress=not args.quiet)
    print(path)
    return 0

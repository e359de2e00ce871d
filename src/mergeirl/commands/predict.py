"""``mergeirl predict RUN --y FT --gap FT --relvel FTPS``: what will car A do now?"""

from __future__ import annotations

import argparse
import json

HELP = "car A's action distribution, expected acceleration and section at one situation"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", metavar="RUN", help="run folder with posterior.npz")
    parser.add_argument("--y", type=float, required=True, metavar="FT",
                        help="car A's road position (ft, 0-1200)")
    parser.add_argument("--gap", type=float, required=True, metavar="FT",
                        help="gap to the leader, front bumper to rear bumper (ft)")
    parser.add_argument("--relvel", type=float, required=True, metavar="FTPS",
                        help="relative velocity v_A - v_leader (ft/s; positive: closing in)")
    parser.add_argument("--json", action="store_true", help="print the answer as JSON")


def main(args: argparse.Namespace) -> int:
    from mergeirl.predict import Predictor, format_prediction

    pred = Predictor.from_run(args.run)
    p = pred.predict(args.y, args.gap, args.relvel)
    if args.json:
        print(json.dumps({"y": args.y, "gap": args.gap, "relvel": args.relvel, **p.to_dict()}, indent=2))
    else:
        print(format_prediction(p, pred.bounds))
    return 0

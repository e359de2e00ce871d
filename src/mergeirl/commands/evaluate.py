"""``mergeirl evaluate RUN``: held-out scores of the fitted model against baselines (and truth)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mergeirl.errors import InputError

HELP = "score the model on held-out vehicles against uniform, empirical and pooled baselines"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", metavar="RUN", help="run folder (after extract, sections, infer)")
    parser.add_argument("--truth", metavar="FILE", default=None,
                        help="truth.json of simulated data: adds policy and section-bound errors")
    parser.add_argument("--fraction", type=float, default=0.2,
                        help="fraction of vehicles held out (default 0.2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the held-out split (default 0)")
    parser.add_argument("--method", choices=("mcmc", "lw"), default=None,
                        help="inference method of the refits (default: the run's, else mcmc)")
    parser.add_argument("--keep-sections", action="store_true",
                        help="score with the run's sections as they are (found on all vehicles, "
                             "held-out ones included) instead of finding them again on the "
                             "training vehicles")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def main(args: argparse.Namespace) -> int:
    from mergeirl.evaluate import evaluate_run

    if not 0.0 < args.fraction < 1.0:
        raise InputError(f"--fraction: must be between 0 and 1, got {args.fraction}")
    if args.truth is not None and not Path(args.truth).is_file():
        raise InputError(f"{args.truth}: truth file not found")
    out = evaluate_run(args.run, truth=args.truth, fraction=args.fraction, seed=args.seed,
                       method=args.method, progress=not args.quiet,
                       keep_sections=args.keep_sections)
    print(json.dumps({"heldout": out["heldout"], "accuracy": out["accuracy"]}, indent=2,
                     default=str))
    if out.get("truth"):
        t = out["truth"]
        print(f"policy error (model): {t['policy_error']['model']:.4f}; "
              f"section-bound error: {t['bound_error_ft']} ft; "
              f"section count difference: {t['count_difference']}")
    print(Path(args.run) / "evaluation.json")
    return 0

"""``mergeirl evaluate RUN``: held-out scores of the fitted model against baselines (and truth)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mergeirl.errors import InputError

HELP = "score the model on held-out vehicles against uniform, empirical and pooled baselines"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mergeirl.evaluate import EvaluateOptions
    from mergeirl.inference.options import METHODS

    parser.add_argument("run", metavar="RUN", help="run folder (after extract, sections, infer)")
    EvaluateOptions.add_arguments(parser)
    parser.add_argument("--method", choices=METHODS, default=None,
                        help="inference method of the refits (default: the run's, else mcmc)")
    parser.add_argument("--keep-sections", action="store_true",
                        help="score with the run's sections as they are (found on all vehicles, "
                             "held-out ones included) instead of finding them again on the "
                             "training vehicles")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def main(args: argparse.Namespace) -> int:
    from mergeirl.evaluate import EvaluateOptions, evaluate_run

    options = EvaluateOptions.from_args(args)
    if options.truth is not None and not Path(options.truth).is_file():
        raise InputError(f"--truth: {options.truth}: file not found")
    out = evaluate_run(args.run, options=options, method=args.method, progress=not args.quiet,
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

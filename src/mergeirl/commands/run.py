"""``mergeirl run INPUT... --run DIR``: extract, sections, infer, evaluate and report in one go."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from mergeirl.errors import InputError

HELP = ("run every stage on NGSIM files with one TOML config (defaults: the thesis's "
        "settings, with the structured reward model; --model thesis for the thesis's); "
        "stages whose inputs and settings are unchanged are skipped, as make would")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mergeirl.inference.options import METHODS, MODELS

    parser.add_argument("inputs", nargs="+", metavar="INPUT",
                        help="NGSIM native text or combined csv files")
    parser.add_argument("--run", required=True, metavar="DIR", help="run folder to write")
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="TOML config ([extract], [sections], [infer], [evaluate], [report]); "
                             "the resolved one is written to DIR/config.toml")
    parser.add_argument("--model", choices=MODELS, default=None,
                        help="reward model (default: the config's, structured)")
    parser.add_argument("--method", choices=METHODS, default=None,
                        help="inference method (default: the config's, mcmc)")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of every stage, at least 0 (default: the config's, 0)")
    parser.add_argument("--road", metavar="LO,HI", default=None,
                        help="car A's road window in ft (default: the config's, 0,1200)")
    parser.add_argument("--truth", metavar="FILE", default=None,
                        help="truth.json of simulated data, for the evaluation")
    parser.add_argument("--quiet", action="store_true", help="no progress output")


def main(args: argparse.Namespace) -> int:
    from mergeirl.config import load_config, set_seed
    from mergeirl.inference.lw import LowESSWarning
    from mergeirl.pipeline import run_pipeline

    # the pipeline prints the infer stage's warning as one line; not the warnings module's copy
    warnings.simplefilter("ignore", LowESSWarning)

    # every option is checked here, before the run folder or its config.toml is written
    if args.truth is not None and not Path(args.truth).is_file():
        raise InputError(f"--truth: {args.truth}: file not found")
    cfg = load_config(args.config, {"infer.model": args.model, "infer.method": args.method,
                                    "evaluate.truth": args.truth, "extract.road": args.road})
    if args.seed is not None:
        set_seed(cfg, args.seed, name="--seed")
    out = run_pipeline(args.inputs, args.run, cfg, progress=not args.quiet)
    print(out["report"])
    return 0

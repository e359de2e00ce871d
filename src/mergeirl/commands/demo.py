"""``mergeirl demo [--run DIR]``: simulate the default data, run every stage, print the report."""

from __future__ import annotations

import argparse
import warnings

HELP = "simulate three-section traffic with known rewards and run the whole pipeline on it"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mergeirl.inference.options import METHODS, MODELS

    parser.add_argument("--run", metavar="DIR", default="runs/demo",
                        help="run folder (default runs/demo); the data go to DIR/data")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of the simulation and every stage, at least 0 (default 0)")
    parser.add_argument("--model", choices=MODELS, default=None,
                        help="reward model (default: the config's, structured)")
    parser.add_argument("--method", choices=METHODS, default=None,
                        help="inference method (default mcmc: NUTS; lw selects the thesis's model)")
    parser.add_argument("--vehicles", type=int, default=None, metavar="N",
                        help="simulated lane-6 vehicles (default: the simulator's)")
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="TOML config, over the demo's own settings (the keys it sets win)")
    parser.add_argument("--quiet", action="store_true", help="no progress output")


def main(args: argparse.Namespace) -> int:
    from mergeirl.config import set_seed
    from mergeirl.inference.lw import LowESSWarning
    from mergeirl.pipeline import demo, demo_config
    from mergeirl.simulate import SimulateOptions

    # the pipeline prints the infer stage's warning as one line; not the warnings module's copy
    warnings.simplefilter("ignore", LowESSWarning)

    if args.vehicles is not None:  # checked here, before anything is written
        SimulateOptions.make({"n_vehicles": args.vehicles}, label=SimulateOptions.flag_of)
    # the demo's own settings (mergeirl.pipeline.DEMO_SETTINGS), with the file's keys over them
    cfg = demo_config(args.config, {"infer.model": args.model})
    if args.seed is not None:
        set_seed(cfg, args.seed, name="--seed")  # checked here, before anything is written
    report = demo(args.run, seed=args.seed, method=args.method, n_vehicles=args.vehicles,
                  config=cfg, progress=not args.quiet)
    print(report)
    return 0

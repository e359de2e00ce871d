"""``mergeirl simulate --out DIR --seed N``: synthetic NGSIM traffic with known rewards."""

from __future__ import annotations

import argparse

HELP = ("simulate lane-6 traffic with on-ramp merges and known per-section rewards; write "
        "trajectories-sim.txt (NGSIM native), truth.json and truth_frames.parquet")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mergeirl.simulate import SimulateOptions

    parser.add_argument("--out", required=True, metavar="DIR", help="folder to write")
    SimulateOptions.add_arguments(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    from mergeirl import statespace
    from mergeirl.io import read_json
    from mergeirl.simulate import SimulateOptions, simulate_to_dir

    options = SimulateOptions.from_args(args)
    ss = statespace.get(options.statespace)
    paths = simulate_to_dir(args.out, options=options, statespace=ss, progress=not args.quiet)
    stats = read_json(paths["truth"])["stats"]
    print(f"{stats['lane6_vehicles']} lane-6 vehicles ({stats['ramp_vehicles']} from the ramp), "
          f"{stats['rows']} rows, {stats['car_a_rows']} car-A frames")
    for role in ("trajectories", "truth", "truth_frames"):
        print(paths[role])
    return 0

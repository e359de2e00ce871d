"""``mergeirl simulate --out DIR --seed N``: synthetic NGSIM traffic with known rewards."""

from __future__ import annotations

import argparse

HELP = ("simulate lane-6 traffic with on-ramp merges and known per-section rewards; write "
        "trajectories-sim.txt (NGSIM native), truth.json and truth_frames.parquet")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="DIR", help="folder to write")
    parser.add_argument("--seed", type=int, default=0, help="seed of every random draw (default 0)")
    parser.add_argument("--vehicles", type=int, default=1500, metavar="N",
                        help="vehicles that drive in lane 6, merged ramp cars included "
                             "(default 1500, about the thesis's data)")
    parser.add_argument("--sections", default="0,440,840,1200", metavar="Y0,Y1,...",
                        help="section edges in ft, increasing (default 0,440,840,1200)")
    parser.add_argument("--single-policy", action="store_true",
                        help="one reward and policy for the whole road")
    parser.add_argument("--statespace", default="thesis", metavar="NAME|FILE.toml",
                        help="thesis (default), fine, or a TOML file of bin edges")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    from mergeirl import statespace
    from mergeirl.io import read_json
    from mergeirl.simulate import parse_sections, simulate_to_dir

    sections = parse_sections(args.sections)
    ss = statespace.get(args.statespace)
    paths = simulate_to_dir(args.out, seed=args.seed, n_vehicles=args.vehicles,
                            sections=sections, single_policy=args.single_policy,
                            statespace=ss, progress=not args.quiet)
    stats = read_json(paths["truth"])["stats"]
    print(f"{stats['lane6_vehicles']} lane-6 vehicles ({stats['ramp_vehicles']} from the ramp), "
          f"{stats['rows']} rows, {stats['car_a_rows']} car-A frames")
    for role in ("trajectories", "truth", "truth_frames"):
        print(paths[role])
    return 0

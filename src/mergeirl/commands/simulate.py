"""``mergeirl simulate --out DIR --seed N``: synthetic NGSIM traffic with known rewards, or
(``--engine sumo``) realistic merge traffic from Eclipse SUMO."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import TYPE_CHECKING

from mergeirl.errors import InputError

if TYPE_CHECKING:
    from mergeirl.sumo import SumoOptions

HELP = ("simulate lane-6 traffic with on-ramp merges and known per-section rewards; write "
        "trajectories-sim.txt (NGSIM native), truth.json and truth_frames.parquet; with "
        "--engine sumo, SUMO merge traffic as trajectories-sumo.txt (docs/sumo.md)")

# options of the own engine that --engine sumo takes too
SHARED = ("seed", "engine")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mergeirl.simulate import SimulateOptions
    from mergeirl.sumo import SumoOptions

    parser.add_argument("--out", required=True, metavar="DIR", help="folder to write")
    SimulateOptions.add_arguments(parser)
    group = parser.add_argument_group("--engine sumo", "the SUMO scenario (positions in ft "
                                                       "along the road, as NGSIM's Local_Y)")
    SumoOptions.add_arguments(group)
    parser.add_argument("--quiet", action="store_true", help="no progress output")


def _refuse(given: dict[str, object], flag_of: Callable[[str], str], engine: str) -> None:
    """Options of the other engine are an error, named by the first flag given."""
    if given:
        flag = flag_of(sorted(given)[0])
        other = "sumo" if engine == "own" else "own"
        raise InputError(f"{flag}: an option of --engine {other}, not of --engine {engine}")


def main(args: argparse.Namespace) -> int:
    from mergeirl.simulate import SimulateOptions
    from mergeirl.sumo import SumoOptions

    options = SimulateOptions.from_args(args)
    sumo_given = SumoOptions.given(args)
    if options.engine == "sumo":
        own = {k: v for k, v in SimulateOptions.given(args).items() if k not in SHARED}
        _refuse(own, SimulateOptions.flag_of, "sumo")
        needs = [k for k in sumo_given if k.startswith("bottleneck_")]
        if needs and not sumo_given.get("bottleneck"):
            raise InputError(f"{SumoOptions.flag_of(sorted(needs)[0])}: only with --bottleneck")
        return _main_sumo(args, options.seed, SumoOptions.from_args(args))
    _refuse(sumo_given, SumoOptions.flag_of, "own")

    from mergeirl import statespace
    from mergeirl.io import read_json
    from mergeirl.simulate import simulate_to_dir

    ss = statespace.get(options.statespace)
    paths = simulate_to_dir(args.out, options=options, statespace=ss, progress=not args.quiet)
    stats = read_json(paths["truth"])["stats"]
    print(f"{stats['lane6_vehicles']} lane-6 vehicles ({stats['ramp_vehicles']} from the ramp), "
          f"{stats['rows']} rows, {stats['car_a_rows']} car-A frames")
    for role in ("trajectories", "truth", "truth_frames"):
        print(paths[role])
    return 0


def _main_sumo(args: argparse.Namespace, seed: int, options: SumoOptions) -> int:
    from mergeirl.io import read_json
    from mergeirl.sumo import MAX_SUMO_SEED, simulate_sumo_to_dir

    if seed > MAX_SUMO_SEED:
        raise InputError(f"--seed: must be at most {MAX_SUMO_SEED} with --engine sumo, got {seed}")
    paths = simulate_sumo_to_dir(args.out, options=options, seed=seed, progress=not args.quiet)
    stats = read_json(paths["scenario"])["stats"]
    print(f"{stats['vehicles_recorded']} vehicles recorded ({stats['lane6_vehicles']} in lane 6, "
          f"{stats['merges_seen']} merges from the ramp), {stats['rows']} rows; SUMO "
          f"{stats['sumo_seconds']:.1f} s, conversion {stats['convert_seconds']:.1f} s")
    for role in ("trajectories", "vehicles", "scenario"):
        print(paths[role])
    return 0

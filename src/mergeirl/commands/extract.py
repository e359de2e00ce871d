"""``mergeirl extract INPUT... --run DIR``: NGSIM files -> trajectories and MDP (thesis Ch. 2)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

HELP = "read NGSIM files; write car A's trajectories, the MDP and extract.json to a run folder"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mergeirl.extract import ExtractOptions

    parser.add_argument("inputs", nargs="+", metavar="INPUT",
                        help="NGSIM native text or combined csv files (.gz allowed)")
    parser.add_argument("--run", required=True, metavar="DIR", help="run folder to write")
    ExtractOptions.add_arguments(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def summary_table(s: dict[str, Any]) -> str:
    """The extract summary as a short aligned table."""
    n_states = len(s["frames_per_state"])
    rows: list[tuple[str, Any]] = [("rows read", s["rows_read"])]
    # What the reader left out, by cause (an older summary has only the duplicates' count).
    dropped = s.get("rows_dropped") or {"duplicates": s["duplicates_dropped"]}
    rows += [(f"rows dropped: {k.replace('_', ' ')}", v) for k, v in dropped.items()]
    if s.get("own_leader_rows"):
        rows.append(("rows naming themselves leader (taken as none)", s["own_leader_rows"]))
    if s["config"].get("location", "") is None:
        rows.append(("location", "not applied (no Location column)"))
    rows += [(f"lane {s['config']['lane']} rows", s["lane_rows"])]
    rows += [(f"dropped: {k}", v) for k, v in s["dropped"].items()]
    rows += [("car-A frames", s["frames"]), ("vehicles", s["vehicles"]),
             ("trajectories", s["trajectories"]),
             ("states visited", f"{s['states_visited']} / {n_states}")]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v:>12,}" if isinstance(v, int) else
                     f"  {k:<{width}}  {v:>12}" for k, v in rows)


def main(args: argparse.Namespace) -> int:
    from mergeirl.extract import ExtractOptions, extract_run
    from mergeirl.runfolder import EXTRACT_JSON

    options = ExtractOptions.from_args(args)
    summary = extract_run(args.inputs, args.run, options=options, progress=not args.no_progress)
    print(summary_table(summary))
    print(Path(args.run) / EXTRACT_JSON)
    return 0

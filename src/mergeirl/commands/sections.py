"""``mergeirl sections RUN``: find car A's task sections along the road (thesis Ch. 3)."""

from __future__ import annotations

import argparse
from typing import Any

from mergeirl.errors import InputError

HELP = "find the task sections (split-merge or optimal segmentation) and write sections.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mergeirl.sections import DELTA, EPSILON, MIN_LENGTH_FT, N_DRAWS, TEST_LEVEL

    parser.add_argument("run", metavar="RUN", help="run folder (with trajectories.parquet, mdp.json)")
    parser.add_argument("--method", choices=("splitmerge", "segment"), default="splitmerge",
                        help="thesis split-merge clustering (default) or optimal segmentation")
    parser.add_argument("--epsilon", type=float, default=EPSILON,
                        help=f"split-merge: split threshold (default {EPSILON})")
    parser.add_argument("--delta", type=float, default=DELTA,
                        help=f"split-merge: merge threshold (default {DELTA})")
    parser.add_argument("--unseen", choices=("drop", "zero", "pairs"), default="drop",
                        help="split-merge: how Eq 3.1 treats states unseen on one side (default drop)")
    parser.add_argument("--min-length", type=float, default=MIN_LENGTH_FT, metavar="FT",
                        help=f"split-merge adjustment: shortest section (default {MIN_LENGTH_FT:g} ft)")
    parser.add_argument("--min-support", type=int, default=None, metavar="N",
                        help="split-merge adjustment: fewest state-action pairs "
                             "(default n_states * n_actions)")
    parser.add_argument("--test-level", type=float, default=TEST_LEVEL, metavar="P",
                        help="split-merge adjustment: merge neighbours whose vehicle-resampling "
                             f"test p-value is above P (default {TEST_LEVEL}; 0: off)")
    parser.add_argument("--draws", type=int, default=N_DRAWS, metavar="B",
                        help=f"split-merge adjustment: null draws per test (default {N_DRAWS})")
    parser.add_argument("--max-sections", type=int, default=8, metavar="K",
                        help="segment: largest number of sections tried (default 8)")
    parser.add_argument("--segment-min-length", type=float, default=0.0, metavar="FT",
                        help="segment: shortest section allowed (default 0: no constraint)")
    parser.add_argument("--criterion", choices=("heldout", "bic"), default="heldout",
                        help="segment: how the number of sections is chosen (default heldout)")
    parser.add_argument("--folds", type=int, default=5,
                        help="segment: vehicle folds for the held-out score (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the fold assignment")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _table(bounds: list[list[float]], support: list[int], max_rows: int = 40) -> list[str]:
    lines = [f"  {'#':>3}  {'lo ft':>8}  {'hi ft':>8}  {'length':>8}  {'support':>9}"]
    rows = list(enumerate(zip(bounds, support, strict=True)))
    shown = rows if len(rows) <= max_rows else rows[:max_rows // 2] + rows[-max_rows // 2:]
    for k, (i, ((lo, hi), n)) in enumerate(shown):
        if len(rows) > max_rows and k == max_rows // 2:
            lines.append(f"  ... {len(rows) - max_rows} more rows in sections.json")
        lines.append(f"  {i:>3}  {lo:>8.1f}  {hi:>8.1f}  {hi - lo:>8.1f}  {n:>9d}")
    return lines


def format_result(res: dict[str, Any]) -> str:
    """The printed summary of a ``sections.json`` dict: raw and final tables, scores."""
    out: list[str] = []
    if res["method"] == "splitmerge":
        cfg = res["config"]
        out.append(f"split-merge (epsilon {cfg['epsilon']}, delta {cfg['delta']}, unseen "
                   f"states: {cfg['unseen']}; stop: {res['scores']['stop']} after "
                   f"{len(res['scores']['rounds'])} rounds)")
        out.append(f"raw clusters (Table 3.1 analogue): {len(res['raw_bounds'])}")
        out += _table(res["raw_bounds"], res["raw_support"])
        adj = cfg["adjust"]
        test = adj.get("test") or {}
        tested = f"; neighbours merged at p > {test['level']:g}" if test.get("level") else ""
        out.append(f"sections after adjustment (Table 3.2 analogue; min length "
                   f"{adj['min_length_ft']:g} ft, min support {adj['min_support']}, into "
                   f"{adj['into']}{tested}): {len(res['bounds'])}")
        out += _table(res["bounds"], res["support"])
        p_next = res["scores"].get("p_next") or []
        if tested and p_next:
            out.append("  p-value of each inner bound: "
                       + ", ".join(f"{b[0]:g} ft {p:.3f}" for b, p in zip(res["bounds"][1:], p_next,
                                                                       strict=True)))
    else:
        cfg = res["config"]
        how = (f"held-out score, {cfg['n_folds']} vehicle folds" if cfg["criterion"] == "heldout"
               else "BIC score")
        out.append(f"optimal segmentation ({how}): {len(res['bounds'])} sections")
        out += _table(res["bounds"], res["support"])
        out.append(f"  {'K':>2}  {'score':>14}  {'log-lik':>14}  inner bounds")
        for k, v in res["scores"].items():
            mark = "*" if int(k) == cfg["k"] else " "
            inner = ", ".join(f"{b[0]:g}" for b in res["bounds_by_k"][k][1:])
            out.append(f"{mark} {k:>2}  {v:>14.1f}  {res['loglik_by_k'][k]:>14.1f}  {inner}")
    return "\n".join(out)


def main(args: argparse.Namespace) -> int:
    from mergeirl.runfolder import SECTIONS_JSON, require_run
    from mergeirl.sections import sections_run

    if args.folds < 2:
        raise InputError(f"--folds: must be at least 2, got {args.folds}")
    run = require_run(args.run)
    res = sections_run(run, method=args.method, epsilon=args.epsilon, delta=args.delta,
                       unseen=args.unseen, min_length_ft=args.min_length,
                       min_support=args.min_support, test_level=args.test_level,
                       n_draws=args.draws, max_sections=args.max_sections,
                       criterion=args.criterion, n_folds=args.folds,
                       segment_min_length_ft=args.segment_min_length, seed=args.seed,
                       progress=not args.quiet)
    print(format_result(res))
    print(run / SECTIONS_JSON)
    return 0

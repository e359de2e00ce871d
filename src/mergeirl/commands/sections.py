"""``mergeirl sections RUN``: find car A's task sections along the road (thesis Ch. 3)."""

from __future__ import annotations

import argparse
from typing import Any

HELP = "find the task sections (split-merge or optimal segmentation) and write sections.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mergeirl.sections import SectionsOptions

    parser.add_argument("run", metavar="RUN", help="run folder (with trajectories.parquet, mdp.json)")
    SectionsOptions.add_arguments(parser)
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
        null = f", {test['null']} null" if test.get("null") else ""
        tested = (f"; neighbours merged at p > {test['level']:g}{null}" if test.get("level")
                  else "")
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
        rule = cfg.get("k_rule")
        if rule == "1se":
            how += f"; K by the one-standard-error rule, best score at K = {res.get('best_k')}"
        minimum = cfg.get("min_length_ft") or 0
        how += f"; sections of at least {minimum:g} ft" if minimum else ""
        out.append(f"optimal segmentation ({how}): {len(res['bounds'])} sections")
        out += _table(res["bounds"], res["support"])
        se = res.get("se_by_k") or {}
        out.append(f"  {'K':>2}  {'score':>14}  {'SE of diff':>10}  {'log-lik':>14}  inner bounds")
        for k, v in res["scores"].items():
            mark = "*" if int(k) == cfg["k"] else " "
            inner = ", ".join(f"{b[0]:g}" for b in res["bounds_by_k"][k][1:])
            err = f"{se[k]:>10.1f}" if k in se else f"{'':>10}"
            out.append(f"{mark} {k:>2}  {v:>14.1f}  {err}  {res['loglik_by_k'][k]:>14.1f}  {inner}")
    view = res.get("change_view")
    if view:
        hits = [f"{c:g}" for c, d, b in zip(view["y"], view["distance"], view["band"], strict=True)
                if d is not None and b is not None and d > b]
        out.append(f"change view ({view['bin_ft']:g} ft bins): distance above the noise band at "
                   + (", ".join(hits) + " ft" if hits else "no bin"))
    return "\n".join(out)


def main(args: argparse.Namespace) -> int:
    from mergeirl.runfolder import SECTIONS_JSON, require_run
    from mergeirl.sections import SectionsOptions, sections_run

    options = SectionsOptions.from_args(args)
    run = require_run(args.run)
    res = sections_run(run, options=options, progress=not args.quiet)
    print(format_result(res))
    print(run / SECTIONS_JSON)
    return 0

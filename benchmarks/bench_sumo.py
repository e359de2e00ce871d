"""Both section methods on SUMO merge traffic (docs/sumo.md); prints one JSON object to stdout.

    python benchmarks/bench_sumo.py [--seeds 0,1,2] [--minutes 15] [--work DIR]

For every seed, with and without the downstream bottleneck, it runs ``mergeirl simulate
--engine sumo`` (default network: acceleration lane 480-900 ft), extracts car A's frames of
lane 6 and finds the sections with ``--method splitmerge`` and ``--method segment`` (each
method's defaults).  Reported per scenario and seed: SUMO's and the conversion's run time,
the bounds of both methods, the shortest section against the method's minimum, and each
interior cut's place on the change view (:func:`mergeirl.sections.change_view`, written in
``sections.json`` as ``change_view``): the 50-ft bins the cut touches, their distance from
their neighbours and the noise band, and how far the nearest bin above its band lies.  Per
scenario and method: the spread of each cut over the seeds (where the seeds agree on the
number of sections) and, always, the seeds' cuts grouped (a cut within 50 ft of a group's
first cut joins it): each group's range and how many seeds have a cut there.
``change_view`` is null where sections.json has none.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from mergeirl.extract import extract_run
from mergeirl.sections import sections_run
from mergeirl.sumo import TRAJECTORIES_FILE, simulate_sumo_to_dir

GROUP_FT = 50.0  # cuts of different seeds this close count as one bound (the minimum length)


def _cuts(bounds: list[list[float]]) -> list[float]:
    return [float(b[1]) for b in bounds[:-1]]


def _r(x: float | None) -> float | None:
    return None if x is None else round(float(x), 4)


def _changes(view: dict[str, Any] | None) -> list[float] | None:
    """Centres of the bins whose distance from their neighbours is above the noise band."""
    if not view:
        return None
    return [yc for yc, d, b in zip(view["y"], view["distance"], view["band"], strict=True)
            if d is not None and b is not None and d > b]


def _place(cut: float, view: dict[str, Any] | None) -> dict[str, Any] | None:
    """Where ``cut`` sits on the change view: the bins whose range holds it (one, or two
    when it lies on a bin edge) and the nearest bin whose distance is above its band."""
    if not view:
        return None
    half = float(view["bin_ft"]) / 2.0
    bins = []
    above = []
    for yc, d, b in zip(view["y"], view["distance"], view["band"], strict=True):
        if d is not None and b is not None and d > b:
            above.append(yc)
        if yc - half - 1e-9 <= cut <= yc + half + 1e-9:
            bins.append({"y": yc, "distance": _r(d), "band": _r(b),
                         "above_band": None if d is None or b is None else d > b})
    nearest = min(above, key=lambda yc: abs(yc - cut)) if above else None
    return {"bins": bins, "at_a_change": any(b["above_band"] for b in bins),
            "nearest_change_bin_ft": nearest,
            "offset_ft": None if nearest is None else round(nearest - cut, 1)}


def _method(run: Path, method: str) -> dict[str, Any]:
    t = time.perf_counter()
    out = sections_run(run, method=method)
    secs = time.perf_counter() - t
    cfg = out["config"]
    minimum = (cfg.get("adjust") or {}).get("min_length_ft") if method == "splitmerge" \
        else cfg.get("min_length_ft")
    lengths = [b[1] - b[0] for b in out["bounds"]]
    view = out.get("change_view")
    return {"bounds": out["bounds"], "n_sections": len(out["bounds"]),
            "shortest_ft": min(lengths), "min_length_ft": minimum,
            "none_shorter_than_min": (None if minimum is None
                                      else bool(min(lengths) >= float(minimum) - 1e-9)),
            "k": cfg.get("k"), "seconds": round(secs, 2), "change_bins_ft": _changes(view),
            "change_view": None if not view else [
                {"cut": c, **(_place(c, view) or {})} for c in _cuts(out["bounds"])]}


def _spread(per_seed: list[dict[str, Any]]) -> dict[str, Any]:
    cuts = [_cuts(r["bounds"]) for r in per_seed]
    n = {len(c) for c in cuts}
    out: dict[str, Any] = {"cuts_by_seed": cuts, "n_sections_by_seed": [len(c) + 1 for c in cuts]}
    if len(n) == 1:
        k = n.pop()
        out["cut_range_ft"] = [[min(c[i] for c in cuts), max(c[i] for c in cuts)]
                               for i in range(k)]
        out["cut_spread_ft"] = [round(hi - lo, 1) for lo, hi in out["cut_range_ft"]]
    else:
        out["cut_range_ft"] = out["cut_spread_ft"] = None
        out["note"] = "the seeds differ in the number of sections; see cut_groups"
    out["cut_groups"] = _groups(cuts)
    return out


def _groups(cuts: list[list[float]], link_ft: float = GROUP_FT) -> list[dict[str, Any]]:
    """The seeds' cuts pooled and grouped (a cut within ``link_ft`` of a group's first cut
    joins it): each group's range, spread and how many seeds have a cut in it."""
    pooled = sorted((c, i) for i, cs in enumerate(cuts) for c in cs)
    groups: list[list[tuple[float, int]]] = []
    for c, i in pooled:
        if groups and c - groups[-1][0][0] <= link_ft:
            groups[-1].append((c, i))
        else:
            groups.append([(c, i)])
    return [{"range_ft": [g[0][0], g[-1][0]], "spread_ft": round(g[-1][0] - g[0][0], 1),
             "seeds": len({i for _, i in g}), "of": len(cuts)} for g in groups]


def scenario(work: Path, seed: int, minutes: float, bottleneck: bool) -> dict[str, Any]:
    folder = work / f"{'bn' if bottleneck else 'plain'}-seed{seed}"
    paths = simulate_sumo_to_dir(folder, seed=seed, minutes=minutes, bottleneck=bottleneck)
    stats = json.loads(paths["scenario"].read_text())["stats"]
    run = folder / "run"
    t = time.perf_counter()
    # the transition model is not used by the section finders: few samples keep this quick
    extract_run([folder / TRAJECTORIES_FILE], run, n_samples=50, seed=seed, progress=False)
    extract_s = time.perf_counter() - t
    traj = json.loads((run / "extract.json").read_text())
    car_a = traj.get("car_a_frames", traj.get("frames"))
    return {"seed": seed, "sumo_seconds": stats["sumo_seconds"],
            "convert_seconds": stats["convert_seconds"], "extract_seconds": round(extract_s, 2),
            "fcd_mb": round(stats["fcd_bytes"] / 1e6, 1), "rows": stats["rows"],
            "vehicles_recorded": stats["vehicles_recorded"],
            "lane6_vehicles": stats["lane6_vehicles"], "merges_seen": stats["merges_seen"],
            "teleports": stats["teleports"], "car_a_frames": car_a,
            "splitmerge": _method(run, "splitmerge"), "segment": _method(run, "segment")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0,1,2", help="comma-separated SUMO / demand seeds")
    p.add_argument("--minutes", type=float, default=15.0, help="recorded minutes per scenario")
    p.add_argument("--work", default=None, help="folder for the scenarios (default: a temp dir)")
    args = p.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.work) if args.work else Path(tmp)
        result: dict[str, Any] = {"minutes": args.minutes, "seeds": seeds, "scenarios": {}}
        for bottleneck in (False, True):
            name = "bottleneck" if bottleneck else "no_bottleneck"
            runs = []
            for seed in seeds:
                sys.stderr.write(f"bench_sumo: {name}, seed {seed}\n")
                runs.append(scenario(work, seed, args.minutes, bottleneck))
            summary = {m: _spread([r[m] for r in runs]) for m in ("splitmerge", "segment")}
            for m in ("splitmerge", "segment"):
                ok = [r[m]["none_shorter_than_min"] for r in runs]
                summary[m]["none_shorter_than_min"] = (None if None in ok else all(ok))
            summary["mean_sumo_seconds"] = round(sum(r["sumo_seconds"] for r in runs) / len(runs), 2)
            summary["mean_convert_seconds"] = round(
                sum(r["convert_seconds"] for r in runs) / len(runs), 2)
            result["scenarios"][name] = {"runs": runs, "summary": summary}
        result["change_view_present"] = any(
            r[m]["change_view"] is not None for s in result["scenarios"].values()
            for r in s["runs"] for m in ("splitmerge", "segment"))
    print(json.dumps(result, indent=1, default=lambda o: None if isinstance(o, float)
                     and math.isnan(o) else o))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

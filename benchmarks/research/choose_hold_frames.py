"""Can the training vehicles alone choose the structured model's ``hold_frames``?

Research check for issue 15 (not part of the package's API).  The Laplace evidence prefers
k = 10 on planning seeds 0 and 1 alike, but on the unseen cells k = 10 wins seed 1 and
loses seed 0 (docs/evaluation.md, "A decision step of several frames").  This asks whether
the unseen-cell design repeated *inside* the training vehicles picks the k that wins
outside.  For one truth and seed: simulate and split as ``diag_unseen_values.py`` (the
benchmark's outer design: a fifth of the vehicles held out, a seeded 10% of the visited
cells removed from training), then, on the outer design's kept training frames only, for
each inner seed of ``--inner-seeds``: hold out a fifth of those vehicles, remove a seeded
10% of their visited cells (``mergeirl.generalise.unseen_design``), fit ``smooth_bc`` and
the structured model with each k of ``--hold-frames`` (2 chains x (100 + 200)) and score
the inner held-out frames in the inner removed cells.  With ``--outer`` the same fits on
the outer design are scored too (what the choice is judged by).

Prints one JSON object: per design (``inner_<seed>``, ``outer``), every fit's score per step
on its removed cells and its paired difference from ``smooth_bc`` (se over held-out
vehicles); and the k each inner design (and their sum) would choose.

    .venv/bin/python benchmarks/research/choose_hold_frames.py --truth planning --seed 0
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from action_prior_thin_data import _fitter, simulated_split  # this folder: the same split

from mergeirl import generalise as gen
from mergeirl import scoring
from mergeirl.tasks import heldout_split


def score_design(design: gen.UnseenDesign, mdp: Any, b: Any, ks: list[int], seed: int,
                 truth: dict[str, np.ndarray] | None) -> dict[str, Any]:
    """Fit smooth_bc and hold_frames = k on the design's kept frames; score its removed cells."""
    nuts = {"chains": 2, "warmup": 100, "draws": 200}
    fits: dict[str, gen.Fitted] = {}
    for name, model, opts in [("smooth_bc", "smooth_bc", {})] + [
            (f"k{k}", "structured", {"hold_frames": k}) for k in ks]:
        t0 = time.perf_counter()
        fits[name] = gen.fit_models(design.kept, mdp, b, [model], fitter=_fitter, seed=seed,
                                    settings={model: {**nuts, **opts}})[model]
        print(f"{name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    vehicles = np.unique(design.scored["vehicle"].to_numpy())
    pv = gen.per_vehicle(fits, design.scored, vehicles, truth)
    out: dict[str, Any] = {"cells_removed": int(design.removed.size),
                           "frames": int(pv["smooth_bc"][1].sum()),
                           "vehicles": int(vehicles.size), "fits": {}}
    for name in fits:
        out["fits"][name] = {"loglik": float(pv[name][0].sum() / pv[name][1].sum()),
                             "vs_smooth_bc": scoring.paired(pv[name][0], pv["smooth_bc"][0],
                                                            pv["smooth_bc"][1])}
    if truth is not None:
        out["truth"] = float(pv["truth"][0].sum() / pv["truth"][1].sum())
    return out


def outer_design(truth: str, seed: int, vehicles: int) -> tuple[dict[str, Any],
                                                                  gen.UnseenDesign]:
    """``simulated_split``'s run and the benchmark's unseen-cell design on it (the outer
    design: seeded as ``mergeirl evaluate`` draws it)."""
    with tempfile.TemporaryDirectory() as d:
        run = simulated_split(Path(d), truth, seed, vehicles)
    design = gen.unseen_design(run["train"], run["test"], run["mdp"], run["truth"]["bounds"],
                               seed=seed)
    return run, design


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--truth", default="planning", choices=("planning", "myopic"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--vehicles", type=int, default=1500)
    ap.add_argument("--hold-frames", default="1,5,10")
    ap.add_argument("--inner-seeds", default="100,101")
    ap.add_argument("--outer", action="store_true", help="score the outer design as well")
    args = ap.parse_args()
    ks = [int(x) for x in args.hold_frames.split(",")]
    run, outer = outer_design(args.truth, args.seed, args.vehicles)
    mdp, truth = run["mdp"], run["truth"]
    b = truth["bounds"]
    out: dict[str, Any] = {"truth": args.truth, "seed": args.seed, "hold_frames": ks,
                           "designs": {}}
    for inner_seed in (int(x) for x in args.inner_seeds.split(",")):
        itrain, itest = heldout_split(outer.kept, 0.2, inner_seed)
        inner = gen.unseen_design(itrain, gen._frames_on(itest, b), mdp, b, seed=inner_seed)
        out["designs"][f"inner_{inner_seed}"] = score_design(inner, mdp, b, ks, args.seed,
                                                             truth)
    if args.outer:
        out["designs"]["outer"] = score_design(outer, mdp, b, ks, args.seed, truth)
    inner_names = [n for n in out["designs"] if n.startswith("inner_")]
    choice: dict[str, Any] = {}
    for n in inner_names:
        fits = out["designs"][n]["fits"]
        choice[n] = max(ks, key=lambda k: fits[f"k{k}"]["loglik"])
    pooled = {k: sum(out["designs"][n]["fits"][f"k{k}"]["loglik"]
                     * out["designs"][n]["frames"] for n in inner_names) for k in ks}
    choice["pooled"] = max(ks, key=lambda k: pooled[k])
    out["choice"] = choice
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

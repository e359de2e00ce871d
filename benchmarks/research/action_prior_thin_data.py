"""Does the ordered action prior close more of behaviour cloning's gap on thin data?

Research comparison for issue 15 (not part of the package's API).  For one truth and seed:
simulate the demo's traffic (1,500 vehicles), hold out a fifth of the vehicles (seeded as
``mergeirl.evaluate``), and on the learning curve's nested subsets of the training vehicles
(``mergeirl.generalise.learning_curve``'s order) fit tuned behaviour cloning and the
structured model with each action prior of ``--priors``
(``StructuredOptions.action_prior``) and each grid anisotropy of ``--anisotropy``
(``StructuredOptions.anisotropy``, ``auto``: empirical Bayes), every NUTS fit 2 chains x
(100 + 200), on the true sections.  Prints one JSON line per fraction: each prior's held-out log-likelihood per step,
its paired difference from bc with the standard error over held-out vehicles, the share of
bc's gap to the true policies it closes (with its standard error over held-out vehicles,
``mergeirl.scoring.gap_closed``), its policy error, and the empirical-Bayes scales.

    .venv/bin/python benchmarks/research/action_prior_thin_data.py --truth planning --seed 0
    .venv/bin/python benchmarks/research/action_prior_thin_data.py --truth myopic \
        --priors ordered --anisotropy 1,auto
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from mergeirl import generalise as gen
from mergeirl import scoring
from mergeirl.extract import extract_run
from mergeirl.runfolder import load_mdp, load_trajectories
from mergeirl.simulate import simulate_to_dir
from mergeirl.tasks import heldout_split


def _fitter(method: str, N: np.ndarray, n_traj: np.ndarray, mdp: Any, **options: Any) -> Any:
    from mergeirl.inference import fit

    return fit(N, n_traj, mdp, method=method, **options)


def simulated_split(work: Path, truth: str, seed: int, vehicles: int) -> dict[str, Any]:
    """Simulate ``vehicles`` with the ``truth`` and ``seed`` into ``work``, extract them and
    hold out a fifth of the vehicles (seeded as ``mergeirl.evaluate``): ``{"traj", "mdp",
    "truth_json", "truth" (bounds, policies), "train", "test" (frames on the true
    sections)}``.  The research scripts of issue 15 share it."""
    data = simulate_to_dir(work / "data", seed=seed, truth=truth, n_vehicles=vehicles)
    extract_run([data["trajectories"]], work / "run", progress=False)
    traj, mdp = load_trajectories(work / "run"), load_mdp(work / "run")
    tj = json.loads(Path(data["truth"]).read_text())
    arrays = {"bounds": np.asarray(tj["bounds"]), "policies": np.asarray(tj["policies"])}
    train, test = heldout_split(traj, 0.2, seed)
    return {"traj": traj, "mdp": mdp, "truth_json": tj, "truth": arrays, "train": train,
            "test": gen._frames_on(test, arrays["bounds"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--truth", default="planning", choices=("planning", "myopic"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fractions", default="0.02,0.05,0.1")
    ap.add_argument("--priors", default="exchangeable,ordered")
    ap.add_argument("--anisotropy", default="auto",
                    help="comma-separated grid anisotropies to fit with each prior "
                         "(StructuredOptions.anisotropy; auto: empirical Bayes, the default)")
    ap.add_argument("--vehicles", type=int, default=1500)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        run = simulated_split(Path(d), args.truth, args.seed, args.vehicles)
    mdp, truth, train, test = run["mdp"], run["truth"], run["train"], run["test"]
    b = truth["bounds"]
    vehicles = np.unique(test["vehicle"].to_numpy())
    ids = np.unique(train["vehicle"].to_numpy())
    order = np.random.default_rng([args.seed, 15]).permutation(ids)  # learning_curve's
    nuts = {"chains": 2, "warmup": 100, "draws": 200}
    for frac in (float(f) for f in args.fractions.split(",")):
        n = int(np.clip(np.ceil(frac * ids.size), 2, ids.size))
        sub = train.loc[np.isin(train["vehicle"].to_numpy(), order[:n])]
        fits = gen.fit_models(sub, mdp, b, ["bc"], fitter=_fitter, settings={}, seed=args.seed)
        line: dict[str, Any] = {"truth": args.truth, "seed": args.seed, "fraction": frac,
                                "vehicles": n}
        seconds, scales = {}, {}
        rhos = args.anisotropy.split(",")
        for prior in args.priors.split(","):
            for rho in rhos:
                key = prior if len(rhos) == 1 else f"{prior}/anisotropy={rho}"
                t0 = time.perf_counter()
                opts = {**nuts, "action_prior": prior,
                        "anisotropy": None if rho == "auto" else float(rho)}
                f = gen.fit_models(sub, mdp, b, ["structured"], fitter=_fitter,
                                   seed=args.seed, settings={"structured": opts})
                fits[key] = f["structured"]
                seconds[key] = time.perf_counter() - t0
                sc = f["structured"].info["scales"]
                scales[key] = {**sc["values"], "anisotropy": sc["anisotropy"]["value"]}
        pv = gen.per_vehicle(fits, test, vehicles, truth)
        score = {k: float(v[0].sum() / v[1].sum()) for k, v in pv.items()}
        pe = gen.policy_errors(fits, truth, sub)
        line.update(bc=score["bc"], truth_score=score["truth"], bc_policy_error=pe["bc"])
        for prior in seconds:
            vs_bc = scoring.paired(pv[prior][0], pv["bc"][0], pv["bc"][1])
            gc = scoring.gap_closed(pv[prior][0], pv["bc"][0], pv["truth"][0])
            line[prior] = {"loglik": score[prior], "diff_vs_bc": vs_bc["diff"],
                           "se": vs_bc["se"],
                           "gap_closed": gc["share"], "gap_closed_se": gc["se"],
                           "policy_error": pe[prior], "seconds": seconds[prior],
                           "scales": scales[prior]}
        print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()

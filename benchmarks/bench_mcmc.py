"""Issue 5 benchmark: does the sampler recover and converge where likelihood weighting cannot?

Simulates thesis-size data with known per-section policies (and a single-policy road),
extracts it, and prints JSON with, per section, the visit-weighted mean Hellinger distance
to the true policy of: the NUTS posterior mean policy (two seeds), likelihood weighting
with the thesis's 500,000 prior samples, and the per-state empirical frequencies; the
sampler's split R-hat / ESS over policy entries of states visited >= 100 times; the
distance between the two seeds' posterior means; and the held-out model comparison on
3-section and on single-policy data.

    .venv/bin/python benchmarks/bench_mcmc.py [--quick] [--chart rewards|logits] > mcmc.json
    .venv/bin/python benchmarks/bench_mcmc.py --convergence-only --max-tree-depth 10

``--convergence-only`` runs seed 0 alone (its fit, diagnostics and distance to the truth).

Defaults: the log-reward chart, 2 chains in 2 processes, 200 warm-up + 150 draws, tree
depth 7 (the old policy-logit figures: ``--chart logits --max-tree-depth 5``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def weighted_hellinger(policy, truth, N):
    from mergeirl.evaluate import hellinger

    w = N.sum(axis=2)
    h = hellinger(policy, truth)
    return ((h * w).sum(axis=1) / np.maximum(w.sum(axis=1), 1)).tolist()


def prepare(tmp: Path, name: str, seed: int, single: bool):
    from mergeirl import runfolder as rf
    from mergeirl.evaluate import load_truth
    from mergeirl.extract import extract_run
    from mergeirl.simulate import simulate_to_dir
    from mergeirl.tasks import task_counts

    paths = simulate_to_dir(tmp / f"{name}-data", seed=seed, single_policy=single)
    run = tmp / name
    extract_run([paths["trajectories"]], run, progress=False)
    truth = load_truth(paths["truth"])
    traj, mdp = rf.load_trajectories(run), rf.load_mdp(run)
    N, n_traj = task_counts(traj, truth["bounds"], mdp.n_states, mdp.n_actions)
    return traj, mdp, truth, N, n_traj


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer draws, no LW (a smoke run)")
    ap.add_argument("--convergence-only", action="store_true",
                    help="one seed's fit and its diagnostics only (for long settings)")
    ap.add_argument("--lw-samples", type=int, default=500_000)
    ap.add_argument("--chains", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--draws", type=int, default=150)
    from mergeirl.inference.options import CHARTS

    ap.add_argument("--chart", choices=CHARTS, default="rewards",
                    help="the NUTS chart (mergeirl.inference.options.CHARTS)")
    ap.add_argument("--max-tree-depth", type=int, default=7)
    ap.add_argument("--workers", type=int, default=2, help="chains in parallel processes")
    args = ap.parse_args()
    from mergeirl.evaluate import empirical_policy
    from mergeirl.inference import lw
    from mergeirl.inference.compare import compare_sections
    from mergeirl.inference.thesis import mcmc

    def compare(traj, mdp):
        """The infer stage's model comparison (1 chain, 60 + 30 draws, the bench's chart)."""
        def fit_policy(Nk, nk):
            return mcmc.fit(Nk, nk, mdp, chains=1, warmup=60, draws=30, chart=args.chart,
                            compare=False, progress=False).policy_mean
        return compare_sections(traj, mdp, fit_policy)

    out: dict = {"command": " ".join(["benchmarks/bench_mcmc.py", *sys.argv[1:]])}
    kw = dict(chains=args.chains, warmup=args.warmup, draws=args.draws, progress=False,
              chart=args.chart, max_tree_depth=args.max_tree_depth, workers=args.workers)
    if args.quick:
        kw.update(warmup=60, draws=40)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        traj, mdp, truth, N, n_traj = prepare(tmp, "three", 0, False)
        out["frames_per_task"] = N.sum(axis=(1, 2)).astype(int).tolist()
        runs = {}
        for seed in (0,) if args.convergence_only else (0, 1):
            t0 = time.perf_counter()
            res = mcmc.fit(N, n_traj, mdp, seed=seed, **kw)
            runs[seed] = res
            out[f"mcmc_seed{seed}"] = {
                "seconds": time.perf_counter() - t0,
                "hellinger_to_truth": weighted_hellinger(res.policy_mean, truth["policies"], N),
                "diagnostics": res.diagnostics,
                "accept_prob": res.sampler["accept_prob"], "step_size": res.sampler["step_size"],
                "num_steps_mean": res.sampler["num_steps_mean"], "c_mean": res.c_mean.tolist(),
            }
        out["empirical_hellinger_to_truth"] = weighted_hellinger(
            empirical_policy(N, smoothing=0.0 + 1e-9), truth["policies"], N)
        if args.convergence_only:
            print(json.dumps(out, indent=2, default=float))
            return 0
        out["mcmc_seed_agreement_hellinger"] = weighted_hellinger(
            runs[0].policy_mean, runs[1].policy_mean, N)
        divided = mcmc.fit(N, n_traj, mdp, seed=0, divide=True, **kw)
        out["mcmc_divided_hellinger_to_truth"] = weighted_hellinger(
            divided.policy_mean, truth["policies"], N)
        if not args.quick:
            t0 = time.perf_counter()
            r = lw.fit(N, n_traj, mdp, samples=args.lw_samples, seed=0, progress=False)
            out["lw"] = {"samples": args.lw_samples, "seconds": time.perf_counter() - t0,
                         "ess": r.ess, "max_weight": r.max_weight,
                         "hellinger_to_truth_policy": weighted_hellinger(r.policy, truth["policies"], N),
                         "hellinger_to_truth_policy_mean": weighted_hellinger(r.policy_mean, truth["policies"], N)}
        t0 = time.perf_counter()
        out["model_comparison_three"] = compare(traj, mdp)
        out["model_comparison_three"]["seconds"] = time.perf_counter() - t0
        traj1, mdp1, _, _, _ = prepare(tmp, "single", 0, True)
        out["model_comparison_single"] = compare(traj1, mdp1)
    print(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

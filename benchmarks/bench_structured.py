"""Issue 14 benchmark: does the structured model's NUTS posterior converge, fast and right?

Simulates thesis-size data (1,500 vehicles, seed 0, 3 sections at the truth's bounds) and
fits the structured model (:func:`mergeirl.inference.structured.fit`: validation,
empirical-Bayes scales, Laplace whitening, 4 NUTS chains through the package's shared
driver, the conditional draws, the diagnostics) once per seed, timed end to end.  Prints
one JSON with: seconds of a whole fit, seconds per gradient (sampling time / leapfrog
steps) and ESS per second, beside the thesis's NUTS on the same counts; rank-normalised
split R-hat, bulk and tail ESS (Vehtari et al. 2021; ``arviz_stats``'s array functions,
through :mod:`mergeirl.inference.diagnostics`) over every policy entry of every visited
state and every sampled scale; divergences; E-BFMI; the visit-weighted mean Hellinger
distance (Eq 3.1) between the two seeds' posterior mean policies and to the truth per
section; and the scales (fixed by empirical Bayes: their values and the approximate sd of
each log-scale).

    .venv/bin/python benchmarks/bench_structured.py [--quick] [--workers 2] > structured.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mergeirl.inference.options import StructuredOptions

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")


def say(msg: str) -> None:
    print(f"[bench_structured {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def simulate(tmp: Path, seed: int, n_vehicles: int):
    from mergeirl import runfolder as rf
    from mergeirl.evaluate import load_truth
    from mergeirl.extract import extract_run
    from mergeirl.simulate import simulate_to_dir
    from mergeirl.tasks import task_counts

    paths = simulate_to_dir(tmp / "data", seed=seed, n_vehicles=n_vehicles)
    run = tmp / "run"
    extract_run([paths["trajectories"]], run, progress=False)
    truth = load_truth(paths["truth"])
    traj, mdp = rf.load_trajectories(run), rf.load_mdp(run)
    N, n_traj = task_counts(traj, truth["bounds"], mdp.n_states, mdp.n_actions)
    return mdp, truth, N, n_traj


def weighted_hellinger(p, q, N) -> list[float]:
    from mergeirl.sections import hellinger

    w = N.sum(axis=2)
    return ((hellinger(p, q) * w).sum(axis=1) / np.maximum(w.sum(axis=1), 1)).tolist()


def fit(N, n_traj, mdp, seed: int, args) -> dict:
    """One fit through the package's path (``structured.fit``: prepare, the shared NUTS
    driver, derive, diagnostics), timed end to end."""
    from mergeirl.inference import structured

    t0 = time.perf_counter()
    res = structured.fit(N, n_traj, mdp, seed=seed, chains=args.chains, warmup=args.warmup,
                         draws=args.draws, max_tree_depth=args.max_tree_depth,
                         target_accept=args.target_accept, scales=args.scales,
                         action_prior=args.action_prior or (
                             "exchangeable" if args.scales == "sample"
                             else StructuredOptions().action_prior),
                         workers=args.workers, progress=False)
    seconds = time.perf_counter() - t0
    d = res.diagnostics
    steps = int(np.asarray(res.draws.stats["num_steps"]).sum())
    say(f"  seed {seed}: {seconds:.0f} s, R-hat max {d['policy_rhat_max']:.4f}, bulk / tail "
        f"ESS min {d['policy_ess_min']:.0f} / {d['policy_ess_tail_min']:.0f}")
    return {"policy_mean": res.policy_mean, "seconds": seconds,
            "seconds_sampling": res.seconds, "leapfrog_steps": steps,
            "seconds_per_gradient_in_sampling": res.seconds / max(steps, 1),
            "mean_steps_per_draw": float(np.asarray(res.draws.stats["num_steps"]).mean()),
            "diagnostics": {k: v for k, v in d.items() if k != "scales"},
            "scale_diagnostics": d["scales"], "scales": res.extra["scales"],
            "converged": d["converged"]}


def thesis_reference(N, n_traj, mdp, args) -> dict:
    """The thesis's NUTS (log-reward chart) on the same counts, for seconds per gradient and
    ESS per second side by side (2 chains x (50 + 50), tree depth 5: its demo setting's
    geometry, shortened)."""
    from mergeirl.inference.thesis import mcmc

    t0 = time.perf_counter()
    res = mcmc.fit(N, n_traj, mdp, seed=0, chains=2, warmup=50, draws=50, max_tree_depth=5,
                   compare=False, progress=False)
    seconds = time.perf_counter() - t0
    steps = int(np.asarray(res.draws.stats["num_steps"]).sum())
    from mergeirl.inference.diagnostics import ess

    pt = res.policy_trace
    return {"seconds": seconds, "leapfrog_steps": steps,
            "seconds_per_gradient_in_sampling": res.seconds / max(steps, 1),
            "policy_ess_bulk_min": float(ess(pt, "bulk").min()),
            "ess_per_second": float(ess(pt, "bulk").min()) / seconds}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="300 vehicles, 2 x (100 + 100) draws")
    ap.add_argument("--vehicles", type=int, default=1500)
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=150)
    ap.add_argument("--draws", type=int, default=1000)
    ap.add_argument("--max-tree-depth", type=int, default=8)
    ap.add_argument("--target-accept", type=float, default=0.8)
    ap.add_argument("--workers", type=int, default=None,
                    help="chains in parallel Dask worker processes (default: in this process)")
    ap.add_argument("--scales", choices=("fixed", "sample"), default="fixed",
                    help="StructuredOptions.scales (sample: every parameter sampled)")
    ap.add_argument("--action-prior", choices=("exchangeable", "ordered"), default=None,
                    help="StructuredOptions.action_prior (default: the model's; exchangeable "
                         "with --scales sample, which samples only that prior)")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--no-thesis", action="store_true", help="skip the thesis NUTS reference")
    args = ap.parse_args()
    if args.quick:
        args.vehicles, args.chains, args.warmup, args.draws = 300, 2, 100, 100

    out: dict = {"command": " ".join(["benchmarks/bench_structured.py", *sys.argv[1:]]),
                 "chains": args.chains, "warmup": args.warmup, "draws": args.draws,
                 "max_tree_depth": args.max_tree_depth, "workers": args.workers}
    with tempfile.TemporaryDirectory() as d:
        say(f"simulating {args.vehicles} vehicles")
        mdp, truth, N, n_traj = simulate(Path(d), 0, args.vehicles)
    out["frames_per_section"] = N.sum(axis=(1, 2)).astype(int).tolist()
    out["visited_states_per_section"] = (N.sum(axis=2) > 0).sum(axis=1).tolist()
    fits = {}
    for seed in range(args.seeds):
        say(f"seed {seed}: {args.chains} chains x ({args.warmup} + {args.draws})")
        fits[seed] = fit(N, n_traj, mdp, seed, args)
    f0 = fits[0]
    out["seconds"] = f0["seconds"]
    out["seconds_per_gradient"] = f0["seconds_per_gradient_in_sampling"]
    out["ess_per_second"] = f0["diagnostics"]["policy_ess_min"] / f0["seconds"]
    out["scales"] = f0["scales"]
    for f in fits.values():
        f["hellinger_to_truth"] = weighted_hellinger(f["policy_mean"], truth["policies"], N)
    out["seed_agreement_hellinger"] = (
        weighted_hellinger(fits[0]["policy_mean"], fits[1]["policy_mean"], N)
        if len(fits) > 1 else [float("nan")] * N.shape[0])
    for f in fits.values():
        f.pop("policy_mean")
    out["fits"] = {f"seed{k}": v for k, v in fits.items()}
    if not args.no_thesis:
        say("the thesis's NUTS on the same counts (reference)")
        out["thesis_mcmc"] = thesis_reference(N, n_traj, mdp, args)
    diag = [f["diagnostics"] for f in fits.values()]
    out["summary"] = {
        "policy_rhat_max": max(d["policy_rhat_max"] for d in diag),
        "policy_ess_bulk_min": min(d["policy_ess_min"] for d in diag),
        "policy_ess_tail_min": min(d["policy_ess_tail_min"] for d in diag),
        "scale_rhat_max": max((d["scale_rhat_max"] or 0.0) for d in diag) or None,
        "divergence_fraction_max": max(d["divergence_share"] for d in diag),
        "ebfmi_min": min(d["ebfmi_min"] for d in diag),
        "seed_agreement_max": max(out["seed_agreement_hellinger"]),
        "truth_hellinger_max": max(max(f["hellinger_to_truth"]) for f in fits.values()),
        "seconds_max": max(f["seconds"] for f in fits.values()),
    }
    s = out["summary"]
    s["targets_met"] = bool(s["policy_rhat_max"] <= 1.01 and s["policy_ess_bulk_min"] >= 400
                            and s["policy_ess_tail_min"] >= 400
                            and s["divergence_fraction_max"] <= 1e-3 and s["ebfmi_min"] >= 0.3
                            and s["seed_agreement_max"] <= 0.01
                            and s["truth_hellinger_max"] <= 0.05 and s["seconds_max"] <= 300)
    print(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

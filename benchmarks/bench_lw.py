"""Issue 4 benchmark: likelihood weighting, the straightforward reference vs the shipped path.

Prints JSON with

* the reference's cost per prior sample: a Python loop over samples, numpy prior draws and,
  per task, the thesis's dense value iteration (``solve.value_iteration``, eps = 0.1) on the
  154 x 7 transition model, softmax and log-likelihood (measured on ``--ref-samples``);
* the shipped path (``lw.fit``: compiled kernel, exact policy iteration, streamed
  statistics, all cores): wall time of a ``--samples`` (500,000) run on 3 tasks, its cost
  per sample, the speed-up, and the process's peak resident memory;
* the effective sample size, largest weight and log evidence of the prior proposal (the
  thesis) and of the data-informed proposal (``--data-samples``);
* the machine's load average before and after (the CPU is shared).

Data: 3 tasks of simulated car-A trajectories on the thesis's state space (Fig 2.5 transition
model sampled uniformly in each cell) under known softmax policies, about as many frames and
trajectory pieces per task as the thesis's sections; or the first 3 tasks of ``--run DIR``.

    .venv/bin/python benchmarks/bench_lw.py [--samples 500000] [--run DIR] > lw.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
import warnings

import numpy as np


def synthetic_data(T: np.ndarray, n_tasks: int, n_traj: int, length: int, seed: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Counts N (M, S, A) of trajectories simulated from softmax(c Q(R_m)) with random R_m."""
    from mergeirl import solve

    rng = np.random.default_rng(seed)
    S, A, _ = T.shape
    cumT = np.cumsum(T, axis=2)
    N = np.zeros((n_tasks, S, A))
    for m in range(n_tasks):
        R = rng.dirichlet(np.full(A, 0.3), size=S)
        pi = solve.softmax_policy(solve.q_exact(T, R, 0.99), 4.0)
        cumpi = np.cumsum(pi, axis=1)
        s = rng.integers(S, size=n_traj)
        for _ in range(length):
            a = np.minimum((rng.random(n_traj)[:, None] > cumpi[s]).sum(1), A - 1)
            np.add.at(N[m], (s, a), 1.0)
            s = np.minimum((rng.random(n_traj)[:, None] > cumT[s, a]).sum(1), S - 1)
    return N, np.full(n_tasks, n_traj)


def reference_per_sample(T: np.ndarray, N: np.ndarray, n_traj: np.ndarray, n: int, seed: int
                         ) -> tuple[float, int]:
    """Seconds per sample of the straightforward loop (Figs 4.4-4.6 as written)."""
    from mergeirl import solve
    from mergeirl.inference.thesis import model

    prior = model.Prior()
    rng = np.random.default_rng(seed)
    M, S, A = N.shape
    sweeps = 0
    t0 = time.perf_counter()
    for _ in range(n):
        ps = model.sample_prior(prior, rng, M, S, A, 1)
        lw = 0.0
        for m in range(M):
            _, Q, it = solve.value_iteration(T, ps.rho[0, m], prior.gamma, eps=0.1)
            sweeps += it
            lw += model.task_loglik(Q, ps.c[0, m], N[m], n_traj[m])
    return (time.perf_counter() - t0) / n, sweeps // (n * M)


def fit_summary(r) -> dict:  # type: ignore[no-untyped-def]
    return {"samples": r.samples, "seconds": round(r.seconds, 2),
            "samples_per_second": round(r.samples_per_second, 1),
            "us_per_sample": round(1e6 * r.seconds / r.samples, 2), "ess": r.ess,
            "max_weight": r.max_weight, "log_evidence": r.log_evidence,
            "c_mean": r.c_mean.round(3).tolist(), "backend": r.backend}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=500_000, help="shipped-path samples (prior)")
    ap.add_argument("--data-samples", type=int, default=None,
                    help="samples of the data-proposal run (default: --samples)")
    ap.add_argument("--ref-samples", type=int, default=5, help="samples of the reference loop")
    ap.add_argument("--run", default=None, help="use the first 3 tasks of this run folder")
    ap.add_argument("--threads", type=int, default=None, help="threads (default: all cores)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    from mergeirl.inference import lw
    from mergeirl.inference.backends import available_cores

    warnings.simplefilter("ignore", lw.LowESSWarning)
    load0 = os.getloadavg()
    if args.run:
        from mergeirl.runfolder import load_bounds, load_mdp, load_trajectories
        from mergeirl.tasks import task_counts

        mdp = load_mdp(args.run)
        T = mdp.T
        N, n_traj = task_counts(load_trajectories(args.run), load_bounds(args.run), mdp.n_states,
                                mdp.n_actions)
        N, n_traj = N[:3], n_traj[:3]
        source = f"run folder {args.run}"
    else:
        from mergeirl.dynamics import transition_model
        from mergeirl.statespace import thesis

        T = transition_model(thesis(), np.zeros(0), np.zeros(0), n_samples=1000, seed=0)
        N, n_traj = synthetic_data(T, 3, 600, 150, seed=1)
        source = "synthetic: 3 tasks x 600 trajectories x 150 frames"
    from mergeirl.solve import SparseT

    Tc = SparseT.from_dense(T)
    ref, sweeps = reference_per_sample(T, N, n_traj, args.ref_samples, args.seed)

    quiet = {"progress": False, "threads": args.threads}
    lw.fit(N, n_traj, Tc, samples=256, block_size=256, **quiet)  # load the compiled kernel
    shipped = lw.fit(N, n_traj, Tc, samples=args.samples, seed=args.seed, **quiet)
    data = lw.fit(N, n_traj, Tc, samples=args.data_samples or args.samples, seed=args.seed,
                  proposal="data", **quiet)
    per_sample = shipped.seconds / shipped.samples
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB -> MiB on Linux
    out = {
        "data": source,
        "tasks": int(N.shape[0]),
        "states": int(T.shape[0]),
        "actions": int(T.shape[1]),
        "frames_per_task": N.sum(axis=(1, 2)).astype(int).tolist(),
        "n_traj": n_traj.tolist(),
        "cores": available_cores(),
        "load_average_before": [round(x, 2) for x in load0],
        "reference": {"samples": args.ref_samples, "ms_per_sample": round(1e3 * ref, 2),
                      "vi_sweeps_per_task": sweeps,
                      "projected_hours_for_500k": round(ref * 500_000 / 3600, 2)},
        "shipped_prior": fit_summary(shipped),
        "shipped_data": fit_summary(data),
        "speedup": round(ref / per_sample, 1),
        "peak_rss_mib": round(peak, 1),
        "targets": {"speedup_at_least_200": ref / per_sample >= 200,
                    "500k_within_120_s": shipped.samples >= 500_000 and shipped.seconds <= 120,
                    "peak_rss_below_1_gib": peak < 1024},
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
    }
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Simulation-based calibration of the structured model (Talts et al. 2018; Modrak et al. 2023).

On the thesis's 14 x 11 grid (or ``--statespace``, e.g. the 7 x 6 grid of
``benchmarks/coarse_statespace.toml``, where 200 replications fit in an hour) with the
transition model and the visit counts (frames per
section and state) of a simulated run (``--vehicles`` vehicles, seed 0, 3 sections at the
truth's bounds), each replication

1. draws ``(V_m, h_m)`` for every section from the model's own prior at fixed scales
   (``--scales``, default: round values near the empirical-Bayes scales of the 1,500-vehicle
   benchmark) and a fixed grid anisotropy (``--anisotropy``, default 10); the default model
   fixes both by empirical Bayes, so they are not drawn and have no rank,
2. draws the counts ``N[m, s, :] ~ Multinomial(visits[m, s], pi_m(s, .))``,
3. fits the model with the same fixed scales (one NUTS chain, ``--warmup`` + ``--draws``,
   thinned to ``--keep`` draws),
4. records the rank of the true value among the kept draws for the log-likelihood, seven
   policy entries (the most and least visited cells and an unvisited cell of each
   section, as available) and two values V.

It prints JSON with the ranks' chi-square uniformity p-values (``--bins`` bins), their
Bonferroni-corrected minimum and the seconds per replication.  ``--workers 2`` runs the
replications in 2 processes (spawned, seeded by replication).

    .venv/bin/python benchmarks/sbc_structured.py --reps 200 --workers 2 > sbc.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")

# round values near the empirical-Bayes scales of the 1,500-vehicle benchmark, per action prior
DEFAULT_SCALES = {"exchangeable": (3.0, 3.0, 0.6, 1.4, 0.5, 0.35),
                  "ordered": (2.6, 2.4, 1.2, 0.5, 1.1, 1.7, 0.4, 1.7, 0.4, 1.5, 0.2, 1.3, 0.2,
                              0.6, 0.6, 0.35)}


def say(msg: str) -> None:
    print(f"[sbc_structured {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def setup(vehicles: int, scales: tuple[float, ...], statespace: str = "thesis",
          action_prior: str = "ordered", anisotropy: float = 10.0) -> dict:
    """The transition model, the visit counts and the fixed-scale prior's pieces, on the
    ``statespace`` (a preset name or a TOML file of bin edges) of a simulated run."""
    from mergeirl import runfolder as rf
    from mergeirl.evaluate import load_truth
    from mergeirl.extract import extract_run
    from mergeirl.inference import structured as st
    from mergeirl.simulate import simulate_to_dir
    from mergeirl.statespace import get
    from mergeirl.tasks import task_counts

    with tempfile.TemporaryDirectory() as d:
        paths = simulate_to_dir(Path(d) / "data", seed=0, n_vehicles=vehicles,
                                statespace=get(statespace))
        extract_run([paths["trajectories"]], Path(d) / "run", progress=False,
                    statespace=statespace)
        truth = load_truth(paths["truth"])
        traj, mdp = rf.load_trajectories(Path(d) / "run"), rf.load_mdp(Path(d) / "run")
    N, n_traj = task_counts(traj, truth["bounds"], mdp.n_states, mdp.n_actions)
    visits = N.sum(axis=2).astype(np.int64)
    opt = st.StructuredOptions(scale_values=tuple(scales), action_prior=action_prior,
                               anisotropy=anisotropy)
    # every visited cell's pattern is fixed by the visits, so the conditional of the
    # unvisited part is the same in every replication: compute it once
    base = st.prepare(np.where(visits[..., None] > 0, 1.0, 0.0) * np.ones(N.shape), n_traj,
                      mdp, opt)
    rest, W, S = st.conditional(base)
    M = N.shape[0]
    Syy = st.joint_covariance(base, np.asarray(scales) ** 2, M)
    w, U = np.linalg.eigh(Syy)
    prior_sqrt = U * np.sqrt(np.clip(w, 0.0, None))
    cells = []
    for m in range(M):
        v = visits[m]
        order = np.argsort(v)
        seen = order[v[order] > 0]
        cells += [(m, int(seen[-1]), 3), (m, int(seen[0]), 3)]
        if np.any(v == 0):
            cells.append((m, int(order[0]), 3))
    cells = cells[:7]
    return {"mdp": mdp, "n_traj": n_traj, "visits": visits, "opt": opt, "rest": rest, "W": W,
            "S": S, "prior_sqrt": prior_sqrt, "cells": cells, "base": base}


def replicate(ctx: dict, r: int, warmup: int, draws: int, keep: int) -> list[int]:
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_platform_name", "cpu")
    from numpyro.infer import MCMC, NUTS

    from mergeirl.inference import structured as st

    rng = np.random.default_rng([2018, r])
    visits, base = ctx["visits"], ctx["base"]
    M, S = visits.shape
    A = base["H"].shape[0]
    y = ctx["prior_sqrt"] @ rng.standard_normal(ctx["prior_sqrt"].shape[1])
    V = y[:M * S].reshape(M, S)
    V = V - V.mean(-1, keepdims=True)
    h = y[M * S:].reshape(M, S, A - 1)
    _, pol, _ = st.policy_and_reward(V[None], h[None], base, True)
    pol = pol[0]
    N = np.zeros((M, S, A))
    for m in range(M):
        for s in np.nonzero(visits[m])[0]:
            N[m, s] = rng.multinomial(visits[m, s], pol[m, s] / pol[m, s].sum())
    data = st.prepare(N, ctx["n_traj"], ctx["mdp"], ctx["opt"])
    data.update(cond_rest=ctx["rest"], cond_W=ctx["W"], cond_S=ctx["S"])
    dens = st.build(data, ctx["opt"])
    mc = MCMC(NUTS(potential_fn=dens.potential, dense_mass=False, max_tree_depth=8),
              num_warmup=warmup, num_samples=draws, num_chains=1, progress_bar=False)
    mc.run(jax.random.PRNGKey(r), init_params=dens.init(np.random.default_rng([7, r])))
    z = np.asarray(mc.get_samples()["z"])
    z = z[np.linspace(0, draws - 1, keep).astype(int)]
    out = dens.derive({"z": z})
    s1, s2 = value_states(S)
    truth = [float((N * np.log(pol)).sum())] + [pol[m, s, a] for m, s, a in ctx["cells"]] + \
        [V[0, s1], V[M - 1, s2]]
    post = [out["loglik"]] + [out["policy"][:, m, s, a] for m, s, a in ctx["cells"]] + \
        [out["value"][:, 0, s1], out["value"][:, M - 1, s2]]
    return [int((np.asarray(p) < t).sum()) for t, p in zip(truth, post, strict=True)]


def value_states(S: int) -> tuple[int, int]:
    """The two states whose values are ranked (60 and 100 of the thesis's 154)."""
    return int(round(S * 60 / 154)), int(round(S * 100 / 154))


_CTX: dict = {}


def _init(vehicles: int, scales: tuple[float, ...], statespace: str = "thesis",
          action_prior: str = "ordered", anisotropy: float = 10.0) -> None:
    _CTX.update(setup(vehicles, scales, statespace, action_prior, anisotropy))


def _work(args: tuple[int, int, int, int]) -> tuple[list[int], list[str]]:
    r, warmup, draws, keep = args
    t = time.perf_counter()
    ranks = replicate(_CTX, r, warmup, draws, keep)
    say(f"replication {r}: {time.perf_counter() - t:.1f} s")
    names = (["loglik"] + [f"policy[m={m},s={s},a={a}]" for m, s, a in _CTX["cells"]]
             + ["V[0,{}]".format(value_states(_CTX["visits"].shape[1])[0]),
                "V[last,{}]".format(value_states(_CTX["visits"].shape[1])[1])])
    return ranks, names


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--vehicles", type=int, default=1500)
    ap.add_argument("--warmup", type=int, default=150)
    ap.add_argument("--draws", type=int, default=200)
    ap.add_argument("--keep", type=int, default=39, help="thinned draws (ranks 0..keep)")
    ap.add_argument("--bins", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--action-prior", choices=tuple(DEFAULT_SCALES), default="ordered",
                    help="StructuredOptions.action_prior")
    ap.add_argument("--anisotropy", type=float, default=10.0,
                    help="the grid field's fixed anisotropy (StructuredOptions.anisotropy; "
                         "default: a round value near the empirical-Bayes choice of the "
                         "benchmark's runs)")
    ap.add_argument("--scales", type=float, nargs="+", default=None,
                    help="the fixed scales in structured.scale_names's order (default: "
                         "DEFAULT_SCALES of the action prior)")
    ap.add_argument("--statespace", default="thesis", metavar="NAME|FILE.toml",
                    help="the grid: thesis (14 x 11) or a TOML file of bin edges, e.g. "
                         "benchmarks/coarse_statespace.toml (7 x 6), where 200 replications "
                         "fit in an hour")
    args = ap.parse_args()
    from scipy import stats

    if args.scales is None:
        args.scales = DEFAULT_SCALES[args.action_prior]

    t0 = time.perf_counter()
    jobs = [(r, args.warmup, args.draws, args.keep) for r in range(args.reps)]
    if args.workers > 1:
        import multiprocessing as mp

        with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn"),
                                 initializer=_init,
                                 initargs=(args.vehicles, tuple(args.scales), args.statespace,
                                           args.action_prior, args.anisotropy)
                                 ) as ex:
            res = list(ex.map(_work, jobs))
    else:
        _init(args.vehicles, tuple(args.scales), args.statespace, args.action_prior,
              args.anisotropy)
        res = [_work(j) for j in jobs]
    ranks = np.asarray([r for r, _ in res])
    names = res[0][1]
    bins = min(args.bins, args.keep + 1)
    pv = {}
    for j, nm in enumerate(names):
        counts = np.bincount(ranks[:, j] * bins // (args.keep + 1), minlength=bins)
        pv[nm] = {"p_chisquare": float(stats.chisquare(counts).pvalue), "counts": counts.tolist()}
    pmin = min(v["p_chisquare"] for v in pv.values())
    out = {"command": " ".join(["benchmarks/sbc_structured.py", *sys.argv[1:]]),
           "grid": args.statespace, "vehicles": args.vehicles,
           "action_prior": args.action_prior, "scales_fixed": list(args.scales),
           "anisotropy": args.anisotropy,
           "reps": args.reps,
           "warmup": args.warmup, "draws": args.draws, "keep": args.keep, "bins": bins,
           "p_values": pv, "p_min": pmin, "p_min_bonferroni": min(1.0, pmin * len(pv)),
           "rejected_at_1pct_after_bonferroni": bool(pmin * len(pv) < 0.01),
           "seconds": time.perf_counter() - t0,
           "seconds_per_rep_per_worker": (time.perf_counter() - t0) * max(1, args.workers) / args.reps}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Choosing ``hold_frames`` from the training counts alone: leave one cell out, or leave cells out.

Research check for issue 15 (not part of the package's API).  For one truth and seed, on
the benchmark's outer unseen-cell design (``diag_unseen_values.py``'s: a fifth of the
vehicles held out, a seeded 10% of the visited cells removed from training), on the kept
training frames only, with the structured model's Laplace posterior (``prepare``; no NUTS):

* ``--method folds`` (the package's :func:`mergeirl.inference.hold_frames.choose_hold_frames`):
  five seeded sets of 10% of the visited cells left out in turn, each candidate k refitted
  without them and scored on their counts;
* ``--method loo``: one fit per k, every visited cell's counts scored under the Laplace
  posterior with that cell's site removed (the cavity: the marginal's precision minus the
  cell's tempered Fisher block, its natural mean minus the site's linear term; Vehtari et
  al. 2016, JMLR 17(103), for leave-one-out in Gaussian latent models).

Prints JSON: per k the score per frame and the k chosen.  What the choice is judged by is
the outer design's scores for each k (``choose_hold_frames.py --outer``, or the table in
docs/evaluation.md, "A decision step of several frames").

    .venv/bin/python benchmarks/research/loo_cells_hold.py --truth planning --seed 0
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np
from choose_hold_frames import outer_design  # this folder: the same outer design

from mergeirl import calibration
from mergeirl.inference import structured
from mergeirl.inference.hold_frames import choose_hold_frames
from mergeirl.inference.options import StructuredOptions
from mergeirl.tasks import task_counts


def loo_cell_loglik(data: dict[str, np.ndarray], draws: int = 256, seed: int = 0
                    ) -> np.ndarray:
    """Per visited cell, ``sum_a n_c(a) log E_cavity[softmax(H h_c)_a]``."""
    n = data["n"]
    C, A = n.shape
    K = A - 1
    hs = data["hstar"].reshape(C, K)
    g = data["g"].reshape(C, K)  # Q h* = the tempered log-likelihood's gradient at the mode
    Ft, Mw, H = data["Ftemp"], data["M_white"], data["H"]
    rng = np.random.default_rng(seed)
    eps = rng.standard_normal((draws // 2, K))
    eps = np.concatenate([eps, -eps])
    out = np.empty(C)
    for c in range(C):
        rows = Mw[c * K:(c + 1) * K]
        Lam = np.linalg.inv(rows @ rows.T)
        Lcav = Lam - Ft[c]
        nu = Lam @ hs[c] - (Ft[c] @ hs[c] + g[c])
        Scav = np.linalg.inv(0.5 * (Lcav + Lcav.T))
        z = Scav @ nu + eps @ np.linalg.cholesky(0.5 * (Scav + Scav.T)).T
        logits = z @ H.T
        logits -= logits.max(axis=1, keepdims=True)
        p = np.exp(logits)
        p /= p.sum(axis=1, keepdims=True)
        out[c] = float(n[c] @ np.log(p.mean(axis=0)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--truth", default="planning", choices=("planning", "myopic"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--vehicles", type=int, default=1500)
    ap.add_argument("--hold-frames", default="1,5,10")
    ap.add_argument("--method", default="folds", choices=("folds", "loo"))
    ap.add_argument("--designs", type=int, default=5)
    args = ap.parse_args()
    run, outer = outer_design(args.truth, args.seed, args.vehicles)
    mdp, b, kept = run["mdp"], run["truth"]["bounds"], outer.kept
    S, A = mdp.n_states, mdp.n_actions
    N, n_traj = task_counts(kept, b, S, A)
    phi = calibration.dispersion(kept, b, S, A)["phi"]
    ks = [int(k) for k in args.hold_frames.split(",")]
    out: dict[str, Any] = {"truth": args.truth, "seed": args.seed, "method": args.method,
                           "phi": phi}
    t0 = time.perf_counter()
    if args.method == "folds":
        choice = choose_hold_frames(N, n_traj, mdp, StructuredOptions(phi=phi), candidates=ks,
                                    designs=args.designs, seed=args.seed, progress=True)
        out.update(choice.to_dict())
    else:
        per = {k: loo_cell_loglik(structured.prepare(
            N, n_traj, mdp, StructuredOptions(phi=phi, hold_frames=k))) for k in ks}
        frames = float(N.sum())
        out["loglik"] = {str(k): float(v.sum() / frames) for k, v in per.items()}
        out["se_vs_k1_over_cells"] = {
            str(k): float((v - per[ks[0]]).std(ddof=1) * np.sqrt(v.size) / frames)
            for k, v in per.items()}
        out["hold_frames"] = max(ks, key=lambda k: out["loglik"][str(k)])
    out["seconds"] = time.perf_counter() - t0
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

"""Where is c?  An exact gradient-free kernel from NUTS's start ends far from NUTS's c.

Research diagnostic for issue 5 (not a shipped sampler).  It targets the same density as
the policy-logit chart, ``mergeirl.inference.thesis.logits`` (policy logits, ``c = c_min(ell) + exp(u)``, the
``|det(I - gamma P_greedy)|`` factor left out) with moves that need no gradients:

* per state row, an independence proposal ``pi ~ Dirichlet(N[s] + 1/2)`` and a random walk
  in centred logits;
* within a row, pairwise moves that keep its maximum and mean (so only two entries of D
  change), one entry moving on the log scale of its scaled reward ``x = c rho``;
* a *floor move*: c and the D of the sparse rows (< 20 visits) whose smallest reward is
  below 0.02 are scaled together by ``r = exp(0.05 N(0,1))``, so those rows' rewards stay
  fixed; the logits follow from one linear solve (greedy actions kept, else rejected) and
  the Jacobian is ``r^(rows (A-1))``;
* slice sampling of ``u`` and of every ``log alpha[s]``; beta from its Gamma conditional.

On the 3-section simulation of ``bench_mcmc.py`` it prints, per chain, c every 500 sweeps
beside NUTS's per-chain mean c and the simulator's true c.  Neither sampler has converged
in c: from the same start this kernel's c is still drifting after 3000 sweeps and ends
far from NUTS's, above it in one task and below in the others, so the posterior means
both report are those of where the chains happen to be, not yet the posterior's.  The
``u`` and ``log alpha`` ranges are truncated at ``U_MIN`` and ``LOG_ALPHA_MIN``, where
``exp`` underflows.

    .venv/bin/python benchmarks/research/diag_c_drift.py [--sweeps 3000] > c_drift.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from math import exp, lgamma, log
from pathlib import Path

import numba as nb
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # benchmarks/: bench_mcmc

# c - c_min >= exp(U_MIN): below it exp(u) underflows (a documented truncation of the u range)
U_MIN = -700.0
LOG_ALPHA_MIN = -50.0  # alpha >= 2e-22, for the same reason
N_LOCAL = 6  # within-row moves per row and sweep


@nb.njit(cache=True)
def logsoftmax_row(e, out):
    m = e.max()
    s = 0.0
    for a in range(e.size):
        s += exp(e[a] - m)
    ls = m + log(s)
    for a in range(e.size):
        out[a] = e[a] - ls


@nb.njit(cache=True)
def prior_terms(D, u, alpha, beta, S, A):
    """c, sum_s (alpha_s - 1) sum_a log rho, log p(c|beta), log Jacobian; for one task."""
    Dmin = D.min()
    eu = exp(u)
    c = -A * Dmin + eu
    lAc = log(A * c)
    tot = 0.0
    for s in range(S):
        r = 0.0
        for a in range(A):
            r += log(eu + A * (D[s, a] - Dmin)) - lAc
        tot += (alpha[s] - 1.0) * r
    return c, tot + log(beta) - beta * c - S * (A - 1) * log(c) + u


@nb.njit(cache=True)
def local_moves(ell_m, D_m, u_m, alpha, N_m, w_m, S, A, n_moves, sig, acc_loc):
    """Pairwise moves within a row that keep its max and mean: only D[s, i], D[s, j] change.
    Entry i moves on the log scale of x_i = D_i - Dmin + e^u / A (its scaled reward)."""
    eu = exp(u_m)
    Dmin = D_m.min()
    lsm_old = np.empty(A)
    lsm_new = np.empty(A)
    e_new = np.empty(A)
    # argmin position
    amin = 0
    for k in range(S * A):
        if D_m.ravel()[k] == Dmin:
            amin = k
            break
    smin, aminr = amin // A, amin % A
    for s in range(S):
        g = 0
        for a in range(A):
            if ell_m[s, a] > ell_m[s, g]:
                g = a
        for _ in range(n_moves):
            i = np.random.randint(A)
            j = np.random.randint(A)
            if i == j or i == g or j == g:
                continue
            if s == smin and (i == aminr or j == aminr):
                continue
            x_i = (eu + A * (D_m[s, i] - Dmin)) / A
            eta = sig[s] * np.random.normal()
            d = x_i * (exp(eta) - 1.0)
            Di = D_m[s, i] + d
            Dj = D_m[s, j] - d
            if Dj <= Dmin or Di <= Dmin:
                continue
            for a in range(A):
                e_new[a] = ell_m[s, a]
            e_new[i] += d
            e_new[j] -= d
            if e_new[i] >= e_new[g] or e_new[j] >= e_new[g]:
                continue
            logsoftmax_row(ell_m[s], lsm_old)
            logsoftmax_row(e_new, lsm_new)
            dlik = 0.0
            for a in range(A):
                dlik += w_m * N_m[s, a] * (lsm_new[a] - lsm_old[a])
            dpr = (alpha[s] - 1.0) * (
                log(eu + A * (Di - Dmin))
                - log(eu + A * (D_m[s, i] - Dmin))
                + log(eu + A * (Dj - Dmin))
                - log(eu + A * (D_m[s, j] - Dmin))
            )
            logr = dlik + dpr + eta  # eta: the log-scale proposal's Jacobian x_i'/x_i
            if log(np.random.random()) < logr:
                ell_m[s, i] = e_new[i]
                ell_m[s, j] = e_new[j]
                D_m[s, i] = Di
                D_m[s, j] = Dj
                acc_loc[s] += 1


@nb.njit(cache=True)
def _alpha_logdens(la, lr, M, A):
    """log density of log alpha[s] given the rows' summed log rewards ``lr`` (Exp(10) prior)."""
    al = exp(la)
    return M * (lgamma(A * al) - A * lgamma(al)) + (al - 1.0) * lr + log(10.0) - 10.0 * al + la


@nb.njit(cache=True)
def sweep(ell, L, D, u, alpha, beta, N, w, Gs, a0, S, A, M, rw_scale, acc, loc_sig, acc_loc):
    """One sweep over every task's rows, then u, log alpha and beta (numba's np.random,
    seeded per chain by :func:`seed`)."""
    lsm_old = np.empty(A)
    lsm_new = np.empty(A)
    e_new = np.empty(A)
    Dn = np.empty((S, A))
    for m in range(M):
        pr_old = prior_terms(D[m], u[m], alpha, beta, S, A)[1]
        for s in range(S):
            for kind in range(2):
                # proposal
                if kind == 0:  # independence: pi ~ Dirichlet(w N + a0)
                    tot = 0.0
                    for a in range(A):
                        g = np.random.gamma(w[m] * N[m, s, a] + a0)
                        e_new[a] = g
                        tot += g
                    mean = 0.0
                    for a in range(A):
                        e_new[a] = log(max(e_new[a] / tot, 1e-300))
                        mean += e_new[a]
                    for a in range(A):
                        e_new[a] -= mean / A
                else:  # random walk in centred logits
                    mean = 0.0
                    for a in range(A):
                        e_new[a] = ell[m, s, a] + rw_scale[m, s] * np.random.normal()
                        mean += e_new[a]
                    for a in range(A):
                        e_new[a] -= mean / A
                Lnew = e_new.max()
                dL = Lnew - L[m, s]
                for t in range(S):
                    for a in range(A):
                        Dn[t, a] = D[m, t, a] + dL * Gs[s, t, a]
                for a in range(A):
                    Dn[s, a] += e_new[a] - ell[m, s, a]
                pr_new = prior_terms(Dn, u[m], alpha, beta, S, A)[1]
                logsoftmax_row(ell[m, s], lsm_old)
                logsoftmax_row(e_new, lsm_new)
                dlik = 0.0
                dq = 0.0
                for a in range(A):
                    dlik += w[m] * N[m, s, a] * (lsm_new[a] - lsm_old[a])
                    if kind == 0:
                        dq += (w[m] * N[m, s, a] + a0) * (lsm_old[a] - lsm_new[a])
                logr = dlik + pr_new - pr_old + dq
                if log(np.random.random()) < logr:
                    for a in range(A):
                        ell[m, s, a] = e_new[a]
                    L[m, s] = Lnew
                    D[m] = Dn
                    pr_old = pr_new
                    acc[kind, m, s] += 1
        local_moves(ell[m], D[m], u[m], alpha, N[m], w[m], S, A, N_LOCAL, loc_sig[m], acc_loc[m])
        # u: slice sampling (stepping out, width 2)
        cur = u[m]
        c0, f0 = prior_terms(D[m], cur, alpha, beta, S, A)
        y = f0 + log(np.random.random())
        wdt = 2.0
        lo = cur - wdt * np.random.random()
        hi = lo + wdt
        while lo > U_MIN and prior_terms(D[m], lo, alpha, beta, S, A)[1] > y:
            lo -= wdt
        lo = max(lo, U_MIN)
        while prior_terms(D[m], hi, alpha, beta, S, A)[1] > y:
            hi += wdt
        while True:
            x = lo + (hi - lo) * np.random.random()
            if prior_terms(D[m], x, alpha, beta, S, A)[1] > y:
                u[m] = x
                break
            if x < cur:
                lo = x
            else:
                hi = x
    # alpha_s: slice on log alpha
    for s in range(S):
        lr = 0.0
        for m in range(M):
            Dm = D[m]
            Dmin = Dm.min()
            eu = exp(u[m])
            c = -A * Dmin + eu
            lAc = log(A * c)
            for a in range(A):
                lr += log(eu + A * (Dm[s, a] - Dmin)) - lAc
        cur = log(alpha[s])
        y = _alpha_logdens(cur, lr, M, A) + log(np.random.random())
        wdt = 1.0
        lo = cur - wdt * np.random.random()
        hi = lo + wdt
        while lo > LOG_ALPHA_MIN and _alpha_logdens(lo, lr, M, A) > y:
            lo -= wdt
        lo = max(lo, LOG_ALPHA_MIN)
        while _alpha_logdens(hi, lr, M, A) > y:
            hi += wdt
        while True:
            x = lo + (hi - lo) * np.random.random()
            if _alpha_logdens(x, lr, M, A) > y:
                alpha[s] = exp(x)
                break
            if x < cur:
                lo = x
            else:
                hi = x
    # beta | c: Gamma(M + 1, eta + sum c)
    sc = 0.0
    for m in range(M):
        sc += -A * D[m].min() + exp(u[m])
    return np.random.gamma(M + 1.0, 1.0 / (5.0 + sc))


@nb.njit(cache=True)
def seed(sd):
    np.random.seed(sd)


def loglik_task(ell_m, N_m, w_m):
    z = ell_m - ell_m.max(1, keepdims=True)
    return w_m * float((N_m * (z - np.log(np.exp(z).sum(1, keepdims=True)))).sum())


def floor_move(m, ell, L, D, u, alpha, beta, model, cand, sig, rng, stats, tau=0.02):
    """Scale c and the sparse rows' D together (their rewards rho = 1/A + D/c stay fixed).

    ``model`` holds the fixed arrays (N, w, T, K0, Pbar, g, IK); ``cand`` the task's sparse
    rows, of which those whose smallest reward is below ``tau`` are scaled.
    """
    N, w, T, K0, Pbar, g, IK = (model[k] for k in ("N", "w", "T", "K0", "Pbar", "g", "IK"))
    M, S, A = N.shape
    r = float(np.exp(sig * rng.normal()))

    def selected(Dm, um):
        Dmin = Dm.min()
        eu = np.exp(um)
        c = -A * Dmin + eu
        rho_min = (eu + A * (Dm - Dmin)).min(1) / (A * c)
        return cand[rho_min[cand] < tau]

    sp = selected(D[m], u[m])
    if sp.size == 0:
        return
    rich = np.setdiff1d(np.arange(S), sp)
    gs = ell[m, sp].argmax(1)
    Dsp = D[m, sp] * r
    Bm = g * (T[sp, gs, :] - Pbar[sp, :]) @ IK
    Lnew = L[m].copy()
    Amat = np.eye(sp.size) - Bm[:, sp]
    rhs = Dsp[np.arange(sp.size), gs] + Bm[:, rich] @ L[m, rich]
    Lnew[sp] = np.linalg.solve(Amat, rhs)
    y = IK @ Lnew
    k0 = K0 @ Lnew
    ell_sp = Dsp - k0[sp, None] + g * np.einsum("sat,t->sa", T[sp], y)
    if not np.array_equal(ell_sp.argmax(1), gs):
        stats[1] += 1
        return
    ell_new = ell[m].copy()
    ell_new[sp] = ell_sp
    Dnew = ell_new + k0[:, None] - g * np.einsum("sat,t->sa", T, Lnew + k0)
    u_new = u[m] + np.log(r)
    if not np.array_equal(selected(Dnew, u_new), sp):
        stats[1] += 1
        return
    _, p_old = prior_terms(D[m], u[m], alpha, beta, S, A)
    _, p_new = prior_terms(Dnew, u_new, alpha, beta, S, A)
    logr = (
        loglik_task(ell_new, N[m], w[m])
        - loglik_task(ell[m], N[m], w[m])
        + p_new
        - p_old
        + sp.size * (A - 1) * np.log(r)
    )
    stats[2] += 1
    if np.log(rng.random()) < logr:
        ell[m] = ell_new
        L[m] = Lnew
        D[m] = Dnew
        u[m] = u_new
        stats[0] += 1


def run_chain(data, chain, sweeps, every, seed0=0, n_sparse=20, floor_sig=0.05, n_floor=5):
    """One chain from the shipped sampler's start (whitened empirical policy, jittered)."""
    N = data["N"]
    M, S, A = N.shape
    T, K0, g = data["T"], data["K0"], float(data["gamma"])
    Gs = np.empty((S, S, A))  # Gs[r] = dD / dL[r]
    TK = np.einsum("sat,tr->rsa", T, K0)
    for r in range(S):
        Gs[r] = K0[:, r][:, None] - g * T[:, :, r] - g * TK[r]
    rng = np.random.default_rng(np.random.SeedSequence(seed0, spawn_key=(chain, 1)))
    ell = data["mu"] + 0.1 * rng.normal(size=data["mu"].shape)
    ell -= ell.mean(2, keepdims=True)
    from mergeirl.inference.thesis.model import inverse_bellman_d

    L = ell.max(2)
    D = inverse_bellman_d(ell, T, K0, g)
    u, alpha, beta = np.zeros(M), np.full(S, 0.1), 0.2
    w = data["weight"].astype(float)
    n_s = N.sum(2)
    rw = np.where(n_s > 0, 1.0 / np.sqrt(n_s + 1.0), 1.0)
    acc = np.zeros((2, M, S))
    loc_sig, acc_loc = np.full((M, S), 1.5), np.zeros((M, S))
    seed(int(np.random.SeedSequence(seed0, spawn_key=(chain,)).generate_state(1)[0] % (2**31)))
    model = {"N": N, "w": w, "T": T, "K0": K0, "Pbar": T.mean(1), "g": g, "IK": np.eye(S) + K0}
    frng = np.random.default_rng(np.random.SeedSequence(seed0, spawn_key=(chain, 2)))
    stats = np.zeros(3)
    sparse = [np.nonzero(n_s[m] < n_sparse)[0] for m in range(M)]
    trace = []
    t0 = time.perf_counter()
    for it in range(sweeps + 1):
        if it % every == 0:
            trace.append(
                {
                    "sweep": it,
                    "c": np.round(-A * D.min(axis=(1, 2)) + np.exp(u), 2).tolist(),
                    "seconds": round(time.perf_counter() - t0, 1),
                }
            )
        if it == sweeps:
            break
        beta = sweep(ell, L, D, u, alpha, beta, N, w, Gs, 0.5, S, A, M, rw, acc, loc_sig, acc_loc)
        for m in range(M):
            for _ in range(n_floor):
                floor_move(m, ell, L, D, u, alpha, beta, model, sparse[m], floor_sig, frng, stats)
    rich = n_s >= 100
    return {
        "c_every": trace,
        "acceptance_rows_visited_100": {
            "independence": float(acc[0][rich].mean() / sweeps),
            "random_walk": float(acc[1][rich].mean() / sweeps),
        },
        "acceptance_within_row_moves": float(acc_loc.sum() / (sweeps * M * S * N_LOCAL)),
        "floor_moves": {
            "accepted": int(stats[0]),
            "evaluated": int(stats[2]),
            "rejected_greedy_or_selection_change": int(stats[1]),
        },
    }


def main() -> int:
    from bench_mcmc import prepare
    from mergeirl.inference.options import MCMCOptions
    from mergeirl.inference.thesis import mcmc

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweeps", type=int, default=3000)
    ap.add_argument("--chains", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        _, mdp, _, N, n_traj = prepare(Path(d), "three", 0, False)
        true_c = json.loads((Path(d) / "three-data" / "truth.json").read_text()).get("c")
    data = mcmc.prepare(N, n_traj, mdp, MCMCOptions())
    out = {"command": " ".join(["benchmarks/research/diag_c_drift.py", *sys.argv[1:]]), "true_c": true_c}
    nuts = mcmc.fit(N, n_traj, mdp, seed=0, progress=False)
    out["nuts_c_mean_per_chain"] = np.round(nuts.c_trace.mean(axis=1), 2).tolist()
    out["mwg"] = [run_chain(data, chain, args.sweeps, 500) for chain in range(args.chains)]
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

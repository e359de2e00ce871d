"""What the log-reward chains disagree on: which rewards sit at the face of their simplex.

    .venv/bin/python benchmarks/research/diag_face_patterns.py [--variants shipped,soft,tail,alpha1] > face.json

Prints one JSON object (about 7 minutes for the four variants on 2 cores).  On the bench's
simulated thesis-size data (3 sections) it runs 2 NUTS chains (2 processes, 200 warm-up +
150 draws, tree depth 7, the shipped start) for each variant of the target:

* ``shipped``: the thesis's posterior in the shipped log-Gamma reward chart
  (:class:`mergeirl.inference.thesis.logreward.Target`);
* ``soft``: the same chart and prior with a *soft* Bellman max, ``V = log sum_a exp(c Q) /
  c`` (the MaxEnt-IRL model; :class:`SoftTarget` below).  Its log density is smooth: no
  greedy action switches, so none of the stiffness changes of ``diag_greedy_stiffness.py``;
* ``tail``: the shipped posterior in a chart whose Gamma left tail is compressed, ``L =
  log Phi(z) / 0.1 + z`` (:class:`TailTarget` below): a reward far into its face ``rho ~ 0``
  is a few units of z away instead of tens of units of L;
* ``alpha1``: the shipped chart with alpha pinned at 1 for every state (Dirichlet(1) rows,
  uniform on the simplex: no pull toward the faces; ``diag_logreward_blocks.pinned_target``).
  Not the thesis's prior: a control for what the faces cost.

For each: step size, policy split R-hat / ESS over the entries of states visited >= 100
times (the issue's criterion), c's R-hat, and the *face pattern*: per draw the number of
rewards with ``rho < 1e-3`` and the mean log10 reward (their split R-hat), and the share of
rewards -- all of them, and those of the monitored entries -- whose median draw is below
1e-3 in one chain and above 1e-2 in the other (``face_split``).  For the shipped chart also
the worst entries (chain means, within-chain sd against the data's binomial sd, and the
chain medians of the entry's own reward) and R-hat by the ratio of within-chain to data sd.

What it shows: none of the four converges (policy R-hat max 2.2-2.6), and what the chains
disagree on is the face pattern -- 5-11% of all rewards below 1e-3 in one chain and above
1e-2 in the other, and the monitored entries whose own reward is split fail R-hat (all but
one in the alpha-1 control).  The
thesis's rewards live on a simplex per state; to make an action rare the likelihood can
push its reward onto the face, where the action's probability is left to the values of the
next states, so the same observed frequency can come from a face or an off-face reward with
the neighbouring values rearranged.  The posterior is a mixture over such patterns, and
moving between them is a coordinated move of many rewards, which a gradient sampler makes
only slowly.  It is not only the prior's pull: with alpha pinned at 1 the chains still
differ in how many rewards sit at the face (R-hat of that count ~4).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.linalg import solve_banded
from scipy.special import log_ndtr

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # benchmarks/: bench_mcmc

from mergeirl.inference import nuts  # noqa: E402
from mergeirl.inference.options import MCMCOptions  # noqa: E402
from mergeirl.inference.thesis.logreward import Target, numpyro_potential  # noqa: E402
from mergeirl.inference.thesis.model import log_softmax  # noqa: E402

FACE = 1e-3  # a reward below this is "at the face"
OFF_FACE = 1e-2  # and one above this is clearly off it
TAIL_A0 = 0.1  # the tail chart's fixed compression (the prior mean of alpha)


class SoftTarget(Target):
    """The log-reward chart with a soft Bellman max: ``Q = rho + gamma T V``, ``V(s) = log
    sum_a exp(c Q(s, a)) / c`` (Ziebart et al. 2008, MaxEnt IRL), policy ``softmax(c Q)``.

    Solved by Newton's method on ``V`` (soft policy iteration; one banded solve a step) from
    the previous call's values.  Gradient: with ``G = c (N - N_s pi)``, ``(I - gamma
    P_pi)^T u = T^T G`` gives ``dL/drho = G + gamma pi u`` and ``dL/dc = sum (N - N_s pi) Q
    - gamma u . H / c^2`` (H the policy's entropy per state).
    """

    def soft_solve(self, rho: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        M, S, A = rho.shape
        V = getattr(self, "_V", None)
        if V is None or V.shape != (M, S):
            V = self.solve(rho)[0].max(axis=2)
        V = V.copy()
        Q = np.empty_like(rho)
        for m in range(M):
            v = V[m]
            for _ in range(100):
                z = c[m] * (rho[m] + self.gamma * (self.T_flat @ v).reshape(S, A))
                zmax = z.max(axis=1)
                r = v - (zmax + np.log(np.exp(z - zmax[:, None]).sum(axis=1))) / c[m]
                if np.max(np.abs(r)) < 1e-10 * max(1.0, np.max(np.abs(v))):
                    break
                ab = self.banded(self.Ts.nxt, np.exp(log_softmax(z))[:, :, None] * self.Ts.prob,
                                 transpose=False)
                v = v - solve_banded((self.band, self.band), ab, r, check_finite=False)
            else:
                raise FloatingPointError("soft Bellman Newton did not converge")
            V[m] = v
            Q[m] = rho[m] + self.gamma * (self.T_flat @ v).reshape(S, A)
        return Q, V

    def likelihood(self, rho: np.ndarray, c: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        try:
            with np.errstate(over="raise", invalid="raise", divide="raise"):
                Q, V = self.soft_solve(rho, c)
        except FloatingPointError:
            return -np.inf, np.zeros_like(rho), np.zeros_like(c)
        self._V = V
        logpi = log_softmax(c[:, None, None] * Q)
        pi = np.exp(logpi)
        resid = self.weight[:, None, None] * (self.N - self.Ns * pi)
        loglik = float(np.sum(self.weight * np.sum(self.N * logpi, axis=(1, 2))))
        GQ = c[:, None, None] * resid
        d_rho = GQ.copy()
        d_c = np.empty(self.layout.M)
        for m in range(self.layout.M):
            ab = self.banded(self.Ts.nxt, pi[m][:, :, None] * self.Ts.prob, transpose=True)
            u = solve_banded((self.band, self.band), ab, GQ[m].reshape(-1) @ self.T_flat,
                             check_finite=False)
            d_rho[m] += self.gamma * pi[m] * u[:, None]
            H = -np.sum(pi[m] * logpi[m], axis=1)
            d_c[m] = np.sum(resid[m] * Q[m]) - self.gamma * np.dot(u, H) / c[m] ** 2
        return loglik, d_rho, d_c

    def policy(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        L, _, _, log_c = self.layout.split(np.asarray(x, dtype=np.float64))
        rho, c = self.rewards(L), np.exp(log_c)
        Q, _ = self.soft_solve(rho, c)
        return np.exp(log_softmax(c[:, None, None] * Q)), c, rho


class TailTarget(Target):
    """The shipped posterior in the chart ``L = h(z) = log Phi(z) / a0 + z`` (a0 = 0.1):
    the Gamma(alpha) left tail, exponential of rate alpha in L, becomes a Gaussian-like tail
    of scale ~sqrt(a0 / alpha) in z.  Density: the shipped one at h(z) times h'(z)."""

    @staticmethod
    def h(z: np.ndarray) -> np.ndarray:
        return log_ndtr(z) / TAIL_A0 + z

    @staticmethod
    def mills(z: np.ndarray) -> np.ndarray:
        return np.exp(-0.5 * z * z - 0.5 * np.log(2 * np.pi) - log_ndtr(z))

    def to_x(self, xz: np.ndarray) -> np.ndarray:
        n = self.layout.M * self.layout.S * self.layout.A
        x = np.array(xz, dtype=np.float64)
        x[:n] = self.h(x[:n])
        return x

    def value_and_grad(self, xz: np.ndarray) -> tuple[float, np.ndarray]:
        xz = np.asarray(xz, dtype=np.float64)
        n = self.layout.M * self.layout.S * self.layout.A
        if not np.all(np.isfinite(xz)):
            return -np.inf, np.zeros(self.layout.size)
        z = xz[:n]
        r = self.mills(z)
        hp = r / TAIL_A0 + 1.0
        lp, g = super().value_and_grad(self.to_x(xz))
        if not np.isfinite(lp):
            return lp, g
        g = g.copy()
        g[:n] = g[:n] * hp - r * (z + r) / TAIL_A0 / hp
        return lp + float(np.sum(np.log(hp))), g

    def policy(self, xz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return super().policy(self.to_x(xz))

    def start(self, rng: np.random.Generator, **kw: float) -> np.ndarray:
        x = super().start(rng, **kw)
        n = self.layout.M * self.layout.S * self.layout.A
        L = x[:n]
        z = np.where(L > -1, L, -np.sqrt(-2 * TAIL_A0 * np.minimum(L, 0)))
        for _ in range(100):  # Newton on h(z) = L; h is increasing and convex-concave
            z = z - (self.h(z) - L) / (self.mills(z) / TAIL_A0 + 1.0)
        x[:n] = z
        return x


VARIANTS = {"shipped": Target, "soft": SoftTarget, "tail": TailTarget, "alpha1": None}


def variant_target(variant: str, N: np.ndarray, mdp: object) -> Target:
    cfg = MCMCOptions()
    if variant == "alpha1":  # alpha pinned at 1: Dirichlet(1) rows, no pull to the faces
        from diag_logreward_blocks import pinned_target

        cls = pinned_target("alpha", np.ones(N.shape[1]))
    else:
        cls = VARIANTS[variant]
    return cls(N, np.ones(N.shape[0]), mdp.T, mdp.gamma,  # type: ignore[attr-defined]
               eta_alpha=cfg.eta_alpha, eta_beta=cfg.eta_beta)


def target_density(target: Target, options: MCMCOptions) -> nuts.Density:
    """``target`` for the shared NUTS driver, with the shipped log-reward chart's potential
    and start (as :func:`mergeirl.inference.thesis.logreward.build`), but a ``derive`` that
    keeps the flat draws themselves: the policy is computed afterwards, outside the timing,
    by the same ``target`` (the soft variant warm-starts its Newton solve from its last call)."""

    def init(rng: np.random.Generator) -> dict:
        return {"x": target.start(rng, jitter=options.init_jitter,
                                  c_factor=options.init_c_factor)}

    return nuts.Density(potential=numpyro_potential(target), init=init,
                        derive=lambda samples: {"x": np.asarray(samples["x"])})


def run_chain(args: tuple) -> dict:
    """One chain of the shipped sampler's NUTS on a variant (same start, settings, seeds)."""
    variant, chain, seed, depth, warmup, draws, data = args

    target = variant_target(variant, data["N"], data["mdp"])
    opts = MCMCOptions(warmup=warmup, draws=draws, max_tree_depth=depth)
    t0 = time.perf_counter()
    res = nuts.run_chain(chain, build=lambda _, options: target_density(target, options),
                         data=None, options=opts, settings=opts.nuts_settings(), seed=seed)
    seconds = time.perf_counter() - t0
    xs, extra = res["values"]["x"], res["stats"]
    pis, cs, rhos = zip(*(target.policy(x) for x in xs), strict=True)
    return {"pi": np.stack(pis), "c": np.stack(cs), "rho": np.stack(rhos), "seconds": seconds,
            "step": float(extra["adapt_state.step_size"][-1])}


def face_summary(rho: np.ndarray, mon: np.ndarray) -> dict:
    """Face-pattern figures of reward draws ``rho`` (chains, draws, M, S, A)."""
    from numpyro.diagnostics import split_gelman_rubin

    count = (rho < FACE).sum(axis=(2, 3, 4)).astype(float)
    mean_log = np.log10(rho).mean(axis=(2, 3, 4))
    med = np.median(rho, axis=1)
    split = (med.min(axis=0) < FACE) & (med.max(axis=0) > OFF_FACE)
    return {"face_count_chain_means": count.mean(axis=1).tolist(),
            "face_count_rhat": float(split_gelman_rubin(count[:, :, None])[0]),
            "mean_log10_reward_rhat": float(split_gelman_rubin(mean_log[:, :, None])[0]),
            "face_split_all_rewards": float(split.mean()),
            "face_split_monitored": split[mon[:, 0], mon[:, 1], mon[:, 2]]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", default="shipped,soft,tail,alpha1")
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--draws", type=int, default=150)
    ap.add_argument("--max-tree-depth", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    variants = args.variants.split(",")
    if any(v not in VARIANTS for v in variants):
        ap.error(f"--variants: choose from {sorted(VARIANTS)}")
    from numpyro.diagnostics import effective_sample_size, split_gelman_rubin

    from bench_mcmc import prepare, weighted_hellinger
    from mergeirl.inference.diagnostics import monitored_entries

    with tempfile.TemporaryDirectory() as tmp:
        _, mdp, truth, N, _ = prepare(Path(tmp), "three", 0, False)
    mon = monitored_entries(N)
    n_s = N.sum(axis=2)[mon[:, 0], mon[:, 1]]
    emp = N[mon[:, 0], mon[:, 1], mon[:, 2]] / n_s
    data_sd = np.sqrt(np.maximum(emp * (1 - emp), 1e-12) / n_s)
    out: dict = {"command": " ".join(["benchmarks/research/diag_face_patterns.py", *sys.argv[1:]]),
                 "monitored_entries": int(len(mon)), "face": FACE, "off_face": OFF_FACE}
    data = {"N": N, "mdp": mdp}
    with mp.get_context("spawn").Pool(2) as pool:
        for v in variants:
            res = pool.map(run_chain, [(v, ch, args.seed, args.max_tree_depth, args.warmup,
                                        args.draws, data) for ch in range(2)])
            pt = np.stack([r["pi"][:, mon[:, 0], mon[:, 1], mon[:, 2]] for r in res])
            rhat = np.asarray(split_gelman_rubin(pt))
            ess = np.asarray(effective_sample_size(pt))
            ok = np.isfinite(rhat)
            c = np.stack([r["c"] for r in res])
            face = face_summary(np.stack([r["rho"] for r in res]), mon)
            split = face.pop("face_split_monitored")
            row = {
                "seconds": [r["seconds"] for r in res], "step_size": [r["step"] for r in res],
                "policy_rhat_max": float(rhat[ok].max()),
                "policy_rhat_frac_below_1.05": float(np.mean(rhat[ok] <= 1.05)),
                "policy_ess_min": float(np.nanmin(ess)),
                "c_rhat": np.asarray(split_gelman_rubin(c)).tolist(),
                "c_chain_means": c.mean(axis=1).tolist(),
                "hellinger_to_truth": weighted_hellinger(
                    np.mean([r["pi"].mean(axis=0) for r in res], axis=0), truth["policies"], N),
                **face,
                "face_split_monitored": float(split.mean()),
                "rhat_frac_below_1.05_split": float(np.mean(rhat[ok & split] <= 1.05))
                if (ok & split).any() else None,
                "rhat_frac_below_1.05_not_split": float(np.mean(rhat[ok & ~split] <= 1.05)),
            }
            if v == "shipped":
                ratio = pt.std(axis=1).mean(axis=0) / np.maximum(data_sd, 1e-12)
                row["rhat_by_within_over_data_sd"] = {
                    f"{lo}-{hi}": {"entries": int(sel.sum()),
                                   "frac_below_1.05": float(np.mean(rhat[sel] <= 1.05))}
                    for lo, hi in ((0, 0.3), (0.3, 0.6), (0.6, 1.2), (1.2, np.inf))
                    if (sel := ok & (ratio >= lo) & (ratio < hi)).any()}
                rho_mon = np.stack([r["rho"][:, mon[:, 0], mon[:, 1], mon[:, 2]] for r in res])
                worst = []
                for k in np.argsort(-np.where(ok, rhat, -np.inf))[:6]:
                    m, s, a = (int(i) for i in mon[k])
                    worst.append({"task": m, "state": s, "action": a, "rhat": float(rhat[k]),
                                  "counts": N[m, s].astype(int).tolist(),
                                  "empirical": float(emp[k]), "data_sd": float(data_sd[k]),
                                  "chain_means": pt[:, :, k].mean(axis=1).tolist(),
                                  "chain_sd": pt[:, :, k].std(axis=1).tolist(),
                                  "reward_chain_medians": np.median(rho_mon[:, :, k], axis=1).tolist()})
                row["worst_entries"] = worst
            out[v] = row
            print(json.dumps({v: {k: row[k] for k in ("policy_rhat_max", "face_count_rhat")}}),
                  file=sys.stderr, flush=True)
    print(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

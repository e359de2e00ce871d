"""Why NUTS in the log-reward chart takes tiny steps: greedy switches at sticky states.

    .venv/bin/python benchmarks/research/diag_greedy_stiffness.py [--pilot 150] [--step 0.02] > stiff.json

Prints one JSON object (about 1.5 minutes).  On the bench's simulated thesis-size data
(3 sections) it measures:

* ``self_loop``: how sticky the states are.  Under greedy action ``a`` a state's value
  carries its own reward with gain ``1 / (1 - gamma T(s|s,a))``; with ``gamma = 0.99`` and
  self-loops up to 0.999 this gain ranges from ~1 to ~100 between a state's actions.  So the
  curvature of the log-likelihood in reward coordinates changes by up to that factor
  squared whenever a state's greedy action changes.
* ``fisher_whitened``: after a short NUTS pilot (the shipped chart), the log posterior is
  whitened at the pilot's end point by its Fisher metric (``J^T F J`` with ``J = d(cQ)/d(L,
  log c)`` per task, plus the prior's curvature ``max(alpha, e^L)``).  At that point the
  whitened curvature is close to 1 in random directions; ``largest_magnitude_eigenvalue``
  (power iteration, with its sign: negative means the log posterior is not concave there).
* ``leapfrog``: a leapfrog trajectory (step ``--step`` in whitened units, unit momentum)
  from that point: the energy error, the number of greedy switches per step, where the
  gradient is largest, and the root-mean-square displacement per whitened coordinate (in
  posterior standard deviations, had the metric held).  If the metric held along the way,
  the energy error would stay near zero at this step size; instead it blows up within a
  tenth of a standard deviation, with the largest gradients at sticky states.

So no fixed metric (diagonal or dense) suits the whole posterior: NUTS must take the step
size of the stiffest greedy configuration it meets (the ~0.005 of ``bench_mcmc.py``).  That
is not, though, what keeps the chains from mixing: a soft Bellman max, with no greedy
switches, mixes no better (``diag_face_patterns.py``, which also shows what the chains
disagree on).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.special import logsumexp

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # benchmarks/: bench_mcmc

from bench_mcmc import prepare  # noqa: E402
from mergeirl.inference import nuts  # noqa: E402
from mergeirl.inference.thesis import logreward  # noqa: E402


def fisher_whitening(target: logreward.Target, x: np.ndarray) -> np.ndarray:
    """A (n, n) matrix W with ``x = x_ref + W z`` and Cov(x) ~ H^{-1} at ``x_ref = x``.

    H per task is the Gauss-Newton/Fisher metric of the likelihood in ``(L_m, log c_m)``
    plus the prior's curvature; alpha and beta keep unit scale.
    """
    lay = target.layout
    M, S, A = lay.M, lay.S, lay.A
    L, log_alpha, log_beta, log_c = lay.split(x)
    alpha, beta, c = np.exp(log_alpha), np.exp(log_beta), np.exp(log_c)
    rho = target.rewards(L)
    Q, pol = target.solve(rho)
    Tf = target.T.reshape(S * A, S)
    n, nL = lay.size, M * S * A
    W = np.eye(n)
    for m in range(M):
        z = c[m] * Q[m]
        pi = np.exp(z - logsumexp(z, axis=1, keepdims=True))
        Pg = target.T[np.arange(S), pol[m]]
        E = np.zeros((S, S * A))
        E[np.arange(S), np.arange(S) * A + pol[m]] = 1.0
        # dQ/drho = (I - gamma T E)^{-1} = I + gamma T (I - gamma P_g)^{-1} E (Woodbury)
        K = np.eye(S * A) + target.gamma * Tf @ np.linalg.solve(np.eye(S) - target.gamma * Pg, E)
        soft = np.zeros((S * A, S * A))  # d rho / d L, block-diagonal per state
        F = np.zeros((S * A, S * A))  # multinomial Fisher of the counts in c Q
        Ns = target.weight[m] * target.N[m].sum(axis=1)
        for s in range(S):
            blk = slice(s * A, (s + 1) * A)
            soft[blk, blk] = np.diag(rho[m, s]) - np.outer(rho[m, s], rho[m, s])
            F[blk, blk] = Ns[s] * (np.diag(pi[s]) - np.outer(pi[s], pi[s]))
        J = np.concatenate([c[m] * K @ soft, z.reshape(-1, 1)], axis=1)
        H = J.T @ F @ J
        H[np.arange(S * A), np.arange(S * A)] += np.maximum(np.repeat(alpha, A), np.exp(L[m]).ravel())
        H[-1, -1] += beta * c[m]
        idx = np.concatenate([np.arange(m * S * A, (m + 1) * S * A), [nL + S + 1 + m]])
        W[np.ix_(idx, idx)] = np.linalg.inv(np.linalg.cholesky(H)).T
    return W


def pilot(target: logreward.Target, warmup: int, seed: int) -> np.ndarray:
    """The last warm-up position of one NUTS chain in the shipped log-reward chart."""
    jax = nuts.jax_cpu()
    from numpyro.infer import MCMC, NUTS

    kernel = NUTS(potential_fn=logreward.numpyro_potential(target), max_tree_depth=6)
    mc = MCMC(kernel, num_warmup=warmup, num_samples=1, progress_bar=False)
    x0 = target.start(np.random.default_rng(seed), jitter=0.1, c_factor=0.1)
    mc.run(jax.random.PRNGKey(seed), init_params={"x": jax.numpy.asarray(x0)})
    return np.asarray(mc.get_samples()["x"][-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pilot", type=int, default=150, help="NUTS warm-up iterations of the pilot")
    ap.add_argument("--step", type=float, default=0.02, help="leapfrog step in whitened units")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        _, mdp, _, N, n_traj = prepare(Path(tmp), "three", 0, False)
    T = np.asarray(mdp.T)
    S = T.shape[0]
    self_loop = T[np.arange(S), :, np.arange(S)]
    gain = 1.0 / (1.0 - mdp.gamma * self_loop)
    ratio = gain.max(axis=1) / gain.min(axis=1)
    visits = N.sum(axis=(0, 2))
    out: dict = {"command": " ".join(["benchmarks/research/diag_greedy_stiffness.py", *sys.argv[1:]]),
                 "self_loop": {
                     "gamma": float(mdp.gamma),
                     "states_with_a_self_loop_above": {str(t): int((self_loop.max(axis=1) > t).sum())
                                                       for t in (0.9, 0.95, 0.99)},
                     "gain_ratio_quantiles_50_90_99_100": np.quantile(ratio, [0.5, 0.9, 0.99, 1.0]).tolist(),
                     "visited_100_states_with_gain_ratio_above_10": int(((ratio > 10) & (visits >= 100)).sum()),
                 }}
    target = logreward.Target(N, np.ones(N.shape[0]), mdp.T, mdp.gamma, eta_alpha=10.0,
                              eta_beta=5.0)
    lay = target.layout
    nL = lay.M * lay.S * lay.A
    x_ref = pilot(target, args.pilot, args.seed)
    W = fisher_whitening(target, x_ref)

    def potential(z: np.ndarray) -> tuple[float, np.ndarray]:
        lp, g = target.value_and_grad(x_ref + W @ z)
        return -lp, -(W.T @ g)

    def greedy(z: np.ndarray) -> np.ndarray:
        L = lay.split(x_ref + W @ z)[0]
        return target.solve(target.rewards(L))[1]

    rng = np.random.default_rng(args.seed)
    n = lay.size
    z0 = np.zeros(n)
    v = rng.normal(size=n)
    v /= np.linalg.norm(v)
    eps = 1e-5
    for _ in range(30):  # power iteration on the whitened Hessian (finite differences)
        hv = (potential(z0 + eps * v)[1] - potential(z0 - eps * v)[1]) / (2 * eps)
        top = float(v @ hv)  # the eigenvalue of largest magnitude, with its sign
        v = hv / np.linalg.norm(hv)
    rand = []
    for _ in range(5):
        u = rng.normal(size=n)
        u /= np.linalg.norm(u)
        rand.append(float(u @ (potential(z0 + eps * u)[1] - potential(z0 - eps * u)[1]) / (2 * eps)))
    out["fisher_whitened"] = {"largest_magnitude_eigenvalue": top, "random_direction_curvature": rand}

    h, z, p = args.step, z0.copy(), rng.normal(size=n)
    u, g = potential(z)
    H0, pol0, steps = u + 0.5 * p @ p, greedy(z), []
    for t in range(args.steps):
        p = p - 0.5 * h * g
        z = z + h * p
        u, g = potential(z)
        p = p - 0.5 * h * g
        pol = greedy(z)
        switched = np.argwhere(pol != pol0)
        dH = u + 0.5 * p @ p - H0
        j = int(np.argmax(np.abs(g[:nL]))) if np.all(np.isfinite(g)) else -1
        m, s, _ = np.unravel_index(max(j, 0), (lay.M, lay.S, lay.A))
        steps.append({"step": t + 1, "rms_displacement": float(np.linalg.norm(z) / np.sqrt(n)),
                      "energy_error": float(dH), "greedy_switches": len(switched),
                      "max_gradient": float(np.abs(g[j])) if j >= 0 else None,
                      "at_task_state": [int(m), int(s)],
                      "greedy_self_loop_there": float(self_loop[s, pol[m, s]]),
                      "self_loop_range_there": [float(self_loop[s].min()), float(self_loop[s].max())]})
        pol0 = pol
        if not np.isfinite(dH) or abs(dH) > 1e6:
            break
    blown = next((st for st in steps if not abs(st["energy_error"]) <= 10), None)
    out["leapfrog"] = {"step": h, "trajectory": steps,
                       "first_step_with_energy_error_above_10": blown and blown["step"],
                       "rms_displacement_there": blown and blown["rms_displacement"]}
    print(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

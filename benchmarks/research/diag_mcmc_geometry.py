"""Why NUTS does not mix on the thesis's posterior (issue 5): three controlled experiments.

Prints one JSON object.  On simulated thesis-size 3-section data (the same as
``bench_mcmc.py``), in the policy-logit chart (:mod:`mergeirl.inference.thesis.logits`),
starting from the whitened empirical policy:

* ``fixed_c``: c held fixed (1.3 x its value at the start) and only the logits of states
  visited >= 100 times sampled (the rest frozen), so neither the funnel in c nor the free
  logits of sparse states can be the cause.  Reports NUTS's divergences, and for five
  leapfrog trajectories from the last draw the first reward entry x = c rho to leave the
  support, with its state's visit count and x along the way: the Dirichlet's integrable spike
  (alpha - 1) log x pulls low-data entries onto the face x = 0.
* ``no_face_terms``: the shipped chart (``c = c_min(ell) + exp(u)``) with every Dirichlet
  face term ``(alpha - 1) log rho`` removed: NUTS still stalls, because the Jacobian's
  ``c^-(S(A-1))`` presses c onto ``c_min(ell) = -A min D(ell)``, a maximum of linear
  functions, so the log density has kinks of ~S(A-1) A / c per unit logit wherever the
  smallest reward changes entry.
* ``collapsed_c``: c integrated out numerically per task (a log-spaced grid in
  c - c_min, with the analytic lower tail), which removes the walls; the marginal then has
  integrable spikes |delta|^(2 alpha - 1) where the two smallest rewards tie (delta their
  gap, alpha < 1/2), and NUTS's step size collapses.

    .venv/bin/python benchmarks/research/diag_mcmc_geometry.py [--skip-collapsed] > geometry.json
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # benchmarks/: bench_mcmc


def main() -> int:
    from bench_mcmc import prepare
    from mergeirl.inference import nuts
    from mergeirl.inference.options import MCMCOptions
    from mergeirl.inference.thesis import logits, mcmc
    from mergeirl.inference.thesis.model import inverse_bellman_d

    jax = nuts.jax_cpu()
    import jax.numpy as jnp
    from jax.scipy.special import gammaln, logsumexp
    from numpyro.diagnostics import split_gelman_rubin
    from numpyro.infer import MCMC, NUTS

    with tempfile.TemporaryDirectory() as d:
        _, mdp, _, N, n_traj = prepare(Path(d), "three", 0, False)
    M, S, A = N.shape
    data = mcmc.prepare(N, n_traj, mdp, MCMCOptions())
    _, derived = logits.target(data, exact_jacobian=False)
    # the logit chart's start before its jitter (logits.build's init with init_jitter = 0)
    start = {k: jnp.asarray(v) for k, v in {
        "z": np.zeros((M, S, A - 1)), "u": np.zeros(M), "log_alpha": np.full(S, np.log(0.1)),
        "log_beta": np.array(np.log(0.2))}.items()}
    _, c0, _ = derived(start)
    Nj, T, K0 = jnp.asarray(N), jnp.asarray(data["T"]), jnp.asarray(data["K0"])
    mu, B, g = jnp.asarray(data["mu"]), jnp.asarray(data["B"]), float(data["gamma"])
    visits = N.sum(axis=2)

    def D_of(ell):
        return inverse_bellman_d(ell, T, K0, g, xp=jnp)

    def dirichlet(log_rho, alpha):
        return jnp.sum(gammaln(A * alpha) - A * gammaln(alpha) + (alpha - 1.0) * log_rho.sum(axis=2))

    out: dict = {"command": "benchmarks/research/diag_mcmc_geometry.py", "visited_100": (visits >= 100).sum(1).tolist()}

    # --- fixed c, monitored rows only -------------------------------------------------
    cfix = 1.3 * c0
    idx = np.nonzero(visits >= 100)

    def ell_of(zh):
        return mu + jnp.einsum("msaj,msj->msa", B, jnp.zeros((M, S, A - 1)).at[idx].set(zh))

    def x_of(zh):
        return D_of(ell_of(zh)) + cfix[:, None, None] / A

    def pot_fixed(p):
        ell, x = ell_of(p["zh"]), x_of(p["zh"])
        log_rho = jnp.log(jnp.where(x > 0, x, 1.0)) - jnp.log(cfix)[:, None, None]
        alpha = jnp.exp(p["log_alpha"])
        val = (jnp.sum(Nj * jax.nn.log_softmax(ell, axis=2)) + dirichlet(log_rho, alpha)
               + jnp.sum(jnp.log(10.0) - 10.0 * alpha + p["log_alpha"]))
        return jnp.where(jnp.all(x > 0), -val, jnp.inf)

    init = {"zh": jnp.zeros((idx[0].size, A - 1)), "log_alpha": jnp.full(S, np.log(0.1))}
    t0 = time.perf_counter()
    mc = MCMC(NUTS(potential_fn=pot_fixed, max_tree_depth=6), num_warmup=150, num_samples=100,
              num_chains=1, progress_bar=False)
    mc.run(jax.random.PRNGKey(0), init_params=init, extra_fields=("diverging", "adapt_state.step_size"))
    e = mc.get_extra_fields()
    last = {k: v[-1] for k, v in mc.get_samples().items()}
    fixed = {"draws": 100, "divergences": int(np.asarray(e["diverging"]).sum()),
             "step_size": float(np.asarray(e["adapt_state.step_size"])[-1]),
             "seconds": time.perf_counter() - t0}
    # Leapfrog trajectories from the last draw (unit mass, NUTS's adapted step): what ends them?
    grad, energy = jax.jit(jax.grad(pot_fixed)), jax.jit(pot_fixed)
    eps, ends = fixed["step_size"], []
    for trial in range(5):
        q = dict(last)
        rng = np.random.default_rng(trial)
        p = {k: jnp.asarray(rng.normal(size=np.shape(v))) for k, v in q.items()}
        h0 = float(energy(q)) + 0.5 * sum(float(jnp.sum(v * v)) for v in p.values())
        path, end = [np.asarray(x_of(q["zh"]))], {"leapfrog_steps": 64, "face_crossing": None}
        for step in range(64):
            gq = grad(q)
            p = {k: p[k] - 0.5 * eps * gq[k] for k in p}
            q = {k: q[k] + eps * p[k] for k in q}
            x = np.asarray(x_of(q["zh"]))
            path.append(x)
            if (x <= 0).any():
                m_, s_, a_ = (int(i) for i in np.argwhere(x <= 0)[0])
                end = {"leapfrog_steps": step + 1, "face_crossing": {
                    "task": m_, "state": s_, "action": a_, "state_visits": int(visits[m_, s_]),
                    "action_count": int(N[m_, s_, a_]),
                    "x_every_5_steps": [round(float(xx[m_, s_, a_]), 3) for xx in path[::5]]}}
                break
            gq = grad(q)
            p = {k: p[k] - 0.5 * eps * gq[k] for k in p}
        if end["face_crossing"] is None:
            h1 = float(energy(q)) + 0.5 * sum(float(jnp.sum(v * v)) for v in p.values())
            end["energy_error"] = h1 - h0
        ends.append(end)
    fixed["trajectories"] = ends
    out["fixed_c"] = fixed

    # --- the shipped chart without the Dirichlet face terms ------------------------------

    def pot_no_faces(p):
        ell, c, _ = derived(p)
        alpha, beta = jnp.exp(p["log_alpha"]), jnp.exp(p["log_beta"])
        val = (jnp.sum(Nj * jax.nn.log_softmax(ell, axis=2))
               + M * jnp.sum(gammaln(A * alpha) - A * gammaln(alpha))
               + jnp.sum(jnp.log(beta) - beta * c) + jnp.sum(-S * (A - 1) * jnp.log(c) + p["u"])
               + jnp.sum(jnp.log(10.0) - 10.0 * alpha + p["log_alpha"])
               + jnp.log(5.0) - 5.0 * beta + p["log_beta"])
        return -val

    traces, steps = [], []
    t0 = time.perf_counter()
    for chain in range(2):
        init = dict(start)
        init["z"] = init["z"] + 0.1 * jnp.asarray(np.random.default_rng(chain).normal(size=init["z"].shape))
        mc = MCMC(NUTS(potential_fn=pot_no_faces, max_tree_depth=6), num_warmup=150,
                  num_samples=100, num_chains=1, progress_bar=False)
        mc.run(jax.random.PRNGKey(chain), init_params=init, extra_fields=("adapt_state.step_size",))
        steps.append(float(np.asarray(mc.get_extra_fields()["adapt_state.step_size"])[-1]))
        draws = mc.get_samples()
        pi = jax.lax.map(lambda q: jax.nn.softmax(derived(q)[0], axis=2), draws)
        traces.append(np.asarray(pi)[:, visits >= 100, :].reshape(100, -1))
        if chain == 0:  # entries pressed onto the floor min D at the last draw: the ridge
            D = np.asarray(D_of(derived({k: v[-1] for k, v in draws.items()})[0]))
            gap = D - D.min(axis=(1, 2), keepdims=True)
            near = [np.nonzero(gap[m] < 1e-2) for m in range(M)]
            ridge = {"entries_within_0.01_of_min_D": [int(n[0].size) for n in near],
                     "their_state_visits": [sorted(visits[m, n[0]].astype(int).tolist())
                                            for m, n in enumerate(near)]}
    rhat = np.asarray(split_gelman_rubin(np.stack(traces)))
    out["no_face_terms"] = {"chains": 2, "draws": 100, "step_size": steps,
                            "policy_rhat_max": float(np.nanmax(rhat)),
                            "policy_rhat_frac_below_1.05": float(np.mean(rhat <= 1.05)),
                            **ridge,
                            "seconds": time.perf_counter() - t0}

    if "--skip-collapsed" in sys.argv:
        print(json.dumps(out, indent=1))
        return 0

    # --- c integrated out numerically ---------------------------------------------------
    tgrid, dt = jnp.arange(-40.0, 14.0 + 1e-9, 0.25), 0.25

    def pot_collapsed(p):
        ell = mu + jnp.einsum("msaj,msj->msa", B, p["z"])
        D = D_of(ell)
        alpha, beta = jnp.exp(p["log_alpha"]), jnp.exp(p["log_beta"])
        Dmin = D.min(axis=(1, 2))
        ee = jnp.exp(tgrid)
        c = -A * Dmin[:, None] + ee[None]
        lr = (jnp.log(ee[None, :, None, None] + A * (D - Dmin[:, None, None])[:, None])
              - jnp.log(A * c)[:, :, None, None])
        f = (jnp.einsum("s,mgs->mg", alpha - 1.0, lr.sum(axis=3)) + jnp.log(beta) - beta * c
             - S * (A - 1) * jnp.log(c) + tgrid[None])
        slope = jnp.maximum((f[:, 1] - f[:, 0]) / dt, 1e-3)
        log_marg = jnp.logaddexp(logsumexp(f, axis=1) + jnp.log(dt), f[:, 0] - jnp.log(slope))
        val = (jnp.sum(Nj * jax.nn.log_softmax(ell, axis=2)) + log_marg.sum()
               + M * jnp.sum(gammaln(A * alpha) - A * gammaln(alpha))
               + jnp.sum(jnp.log(10.0) - 10.0 * alpha + p["log_alpha"])
               + jnp.log(5.0) - 5.0 * beta + p["log_beta"])
        return -val

    init = {"z": jnp.zeros((M, S, A - 1)), "log_alpha": jnp.full(S, np.log(0.1)),
            "log_beta": jnp.array(np.log(0.2))}
    t0 = time.perf_counter()
    mc = MCMC(NUTS(potential_fn=pot_collapsed, max_tree_depth=6), num_warmup=100, num_samples=50,
              num_chains=1, progress_bar=False)
    mc.run(jax.random.PRNGKey(0), init_params=init, extra_fields=("diverging", "adapt_state.step_size", "num_steps"))
    e = mc.get_extra_fields()
    out["collapsed_c"] = {"draws": 50, "divergences": int(np.asarray(e["diverging"]).sum()),
                          "step_size": float(np.asarray(e["adapt_state.step_size"])[-1]),
                          "num_steps_mean": float(np.asarray(e["num_steps"]).mean()),
                          "seconds": time.perf_counter() - t0}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""NUTS beyond likelihood weighting: the driver, diagnostics, and the policy-logit chart.

:func:`fit` runs NUTS chains in one of two charts of the same posterior: log-Gamma rewards
(``chart="rewards"``, the default; :mod:`mergeirl.inference.logreward`) or the policy-logit
chart described here (``chart="logits"``), and computes the diagnostics of both alike.

The thesis's model (Ch. 4; DESIGN.md "Model") puts a Dirichlet prior on each task's
reward rows ``rho_m[s, :]`` and draws ``c_m``; the policy is ``softmax(c_m Q_m)``.  Many
rewards give the same policy, so sampling rewards directly mixes badly (the thesis's
degeneracy).  Here each task is sampled in *policy-logit* coordinates instead, and mapped
back to its reward through the exact inverse Bellman map:

* ``ell[s, :]`` -- centred policy logits (``pi_m = softmax(ell)``), whitened per state
  by the multinomial Fisher information of the observed counts, so the likelihood makes
  them close to standard normal;
* ``u`` -- ``c = c_min(ell) + exp(u)``, where ``c_min`` is the smallest ``c`` for which
  the reward below is non-negative (the support of the Dirichlet prior);
* hyper-parameters ``log alpha[s]`` and ``log beta``.

Inverse Bellman map.  Write ``theta = c Q`` and ``theta = ell + k 1^T``, where the per-state
shift ``k`` is fixed by the prior's constraint ``sum_a rho[s, a] = 1``.  With
``Pbar = mean_a T[:, a, :]`` and ``L[s] = max_a ell[s, a]`` this gives

    k0 = gamma (I - gamma Pbar)^{-1} Pbar L,
    D  = ell + k0 - gamma T (L + k0)            (row sums 0),
    rho = 1/A + D / c,                           c >= c_min = -A min(D),

and ``Q = theta / c`` is the optimal Q of ``(T, rho, gamma)`` with greedy action
``argmax ell`` (Bellman: ``rho = Q - gamma T max Q``).  The change of variables from
``(rho, c)`` to ``(ell, c)`` has log-Jacobian

    log|det d rho / d ell| = -S (A-1) log c + log|det(I - gamma P_greedy)| + const,

(Sylvester's identity on ``I - gamma T E``, with the row-sum block ``A (I - gamma Pbar)``
factored out by a Schur complement), so the target below is exactly the thesis's
posterior, only expressed in other coordinates.

The likelihood is the full one by default (``divide=False``); ``divide=True`` divides
each task's log-likelihood by its number of trajectories, as the thesis does.

Chains run independently (one task each) through :mod:`mergeirl.inference.backends`, so
the same seed gives the same draws in-process, on a local Dask cluster or on a remote one.

What mixes and what does not (measured; see ``benchmarks/bench_mcmc.py``,
``benchmarks/diag_mcmc_geometry.py`` and the README).  In both charts the posterior mean
policy is close to the truth at visited states and two seeds agree, but the chains do not
converge by split R-hat.  This chart stalls: with the prior's small Dirichlet
concentrations (alpha ~ 0.1) the reward of an action never taken at a state has an
integrable spike ``(alpha - 1) log rho`` at its face ``rho = 0`` that the data do not
resist, so leapfrog trajectories slide onto the face (even with c fixed and only
well-visited states sampled).  Even without the face terms the chains stall:
``c^-(S(A-1))`` presses c onto ``c_min(ell)``, a maximum of linear functions, so the log
density has kinks of about ``S (A-1) A / c`` per unit logit where the smallest reward
changes entry; integrating c out instead leaves spikes ``|delta|^(2 alpha - 1)`` where the
two smallest rewards tie.  The log-Gamma reward chart (:mod:`mergeirl.inference.logreward`)
has none of these singularities and comes much closer (43-48% of monitored entries with
R-hat <= 1.05 instead of 0.1-0.2%, c R-hat 1.5-3.8 instead of 2.5-70, seeds agreeing on c
to 1%), but
its chains still mix slowly, and not because of c or alpha: with either pinned the policy
entries mix no better (``benchmarks/diag_logreward_blocks.py``).  Nor because of the
Bellman max: it makes the curvature jump whenever a greedy action switches at a sticky
state (``benchmarks/diag_greedy_stiffness.py``), but a soft (log-sum-exp) max, whose log
density is smooth, mixes no better (``benchmarks/diag_face_patterns.py``).  What the chains
disagree on is which rewards sit at the face ``rho ~ 0`` of their simplex: to make an
action rare the likelihood can push its reward onto the face, where the action's
probability is left to the next states' values, so the posterior is a mixture over such
face patterns and moving between them is a coordinated move of many rewards.  The number
of rewards below :data:`FACE_RHO` per task and draw (``face_trace``; its R-hat in the
diagnostics) tracks this.  Longer trajectories (``max_tree_depth``) help, at a cost linear
in the number of steps.  Treat the R-hat/ESS in ``summary.json`` as the
honest verdict on a run.

References: Hoffman & Gelman (2014), *The No-U-Turn Sampler*; numpyro's NUTS and its
``diagnostics`` (split R-hat, effective sample size; Gelman et al., *BDA3*, 11.4-11.5).
"""

from __future__ import annotations

import functools
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mergeirl.errors import InputError
from mergeirl.mdp import MDP

# Policy entries are monitored (R-hat, ESS) at states visited at least this often (issue 5).
MONITOR_MIN_VISITS = 100
# The charts NUTS can run in: log-Gamma rewards (:mod:`mergeirl.inference.logreward`) or
# policy logits through the inverse Bellman map (this module).
CHARTS = ("rewards", "logits")
# A run has converged when every monitored entry has split R-hat <= RHAT_OK and ESS >= ESS_OK.
RHAT_OK = 1.05
ESS_OK = 100.0
# A reward below this sits at the face of its Dirichlet simplex.  How many do, per draw, is
# the slow variable of the log-reward chains (README; benchmarks/diag_face_patterns.py).
FACE_RHO = 1e-3
# 2^15 - 1 leapfrog steps (~50 s) a draw is already far past any useful run.
MAX_TREE_DEPTH = 15


@dataclass(frozen=True)
class MCMCConfig:
    """Sampler settings; the defaults are what the benchmark and the demo use."""

    chains: int = 2
    chart: str = "rewards"
    warmup: int = 150
    draws: int = 100
    max_tree_depth: int = 5
    target_accept: float = 0.8
    divide: bool = False
    eta_alpha: float = 10.0
    eta_beta: float = 5.0
    # log|det(I - gamma P_greedy)| is piecewise constant: it jumps whenever a state's greedy
    # action changes, which breaks the leapfrog integrator (step sizes collapse to ~1e-100
    # on the demo data).  Off by default; the target then omits that factor (see README).
    exact_jacobian: bool = False
    init_jitter: float = 0.1
    # chart "rewards": the start's c as a multiple of c_min of the smoothed empirical policy
    init_c_factor: float = 0.1
    fisher_pseudo: float = 1.0
    fisher_ridge: float = 0.1


@dataclass(frozen=True)
class MCMCResult:
    """Posterior summaries (tasks x states x actions unless noted) and diagnostics."""

    policy: np.ndarray
    policy_mean: np.ndarray
    reward_mean: np.ndarray
    c_mean: np.ndarray
    policy_chains: np.ndarray  # (chains, M, S, A) per-chain posterior mean policies
    c_trace: np.ndarray  # (chains, draws, M)
    beta_trace: np.ndarray  # (chains, draws)
    alpha_mean: np.ndarray  # (S,)
    policy_trace: np.ndarray  # (chains, draws, K) monitored policy entries
    face_trace: np.ndarray  # (chains, draws, M) rewards below FACE_RHO per task
    monitored: np.ndarray  # (K, 3) task, state, action of each monitored entry
    accept_prob: np.ndarray  # (chains,)
    step_size: np.ndarray  # (chains,)
    num_steps_mean: np.ndarray  # (chains,)
    divergences: np.ndarray  # (chains,)
    diagnostics: dict[str, Any]
    config: MCMCConfig
    seed: int
    seconds: float

    def summary(self) -> dict[str, Any]:
        n = self.c_trace.shape[0] * self.c_trace.shape[1]
        return {
            "method": "mcmc",
            "sampler": "nuts-log-rewards" if self.config.chart == "rewards" else "nuts-policy-logits",
            "chart": self.config.chart,
            "samples": int(n),
            "chains": int(self.config.chains),
            "warmup": int(self.config.warmup),
            "draws": int(self.config.draws),
            "seed": int(self.seed),
            "divide": bool(self.config.divide),
            "ess": float(self.diagnostics["policy_ess_min"]),
            "max_weight": None,
            "log_evidence": None,
            "seconds": float(self.seconds),
            "samples_per_second": float(n / max(self.seconds, 1e-9)),
            "c_mean": self.c_mean.tolist(),
            "accept_prob": self.accept_prob.tolist(),
            "step_size": self.step_size.tolist(),
            "num_steps_mean": self.num_steps_mean.tolist(),
            "max_tree_depth": int(self.config.max_tree_depth),
            "tree_depth_saturation": self.diagnostics["tree_depth_saturation"],
            "divergences": self.divergences.astype(int).tolist(),
            "diagnostics": self.diagnostics,
            **({"warning": w} if (w := convergence_warning(self.diagnostics)) else {}),
        }


# ----------------------------------------------------------------------------------------
# Set-up in numpy: whitening, the constant parts of the inverse Bellman map.


def centred_basis(n_actions: int) -> np.ndarray:
    """Orthonormal basis H (A, A-1) of the logits with zero sum (the softmax gauge)."""
    A = n_actions
    centre = np.eye(A) - 1.0 / A
    u, _, _ = np.linalg.svd(centre)
    return u[:, : A - 1]


def smoothed_empirical(N: np.ndarray) -> np.ndarray:
    """Per-state action frequencies with half a count added to every action (M, S, A): the
    point both charts start from."""
    return (N + 0.5) / (N.sum(axis=2, keepdims=True) + 0.5 * N.shape[2])


def whitening(N: np.ndarray, weight: np.ndarray, cfg: MCMCConfig) -> tuple[np.ndarray, np.ndarray]:
    """Centre ``mu`` (M, S, A) and per-state factors ``B`` (M, S, A, A-1): ``ell = mu + B z``.

    ``B B^T`` is the inverse of the (weighted, lightly regularised) multinomial Fisher
    information at the smoothed empirical frequencies, so that the likelihood makes ``z``
    close to standard normal at every visited state.
    """
    M, S, A = N.shape
    H = centred_basis(A)
    n_s = N.sum(axis=2, keepdims=True)
    p = smoothed_empirical(N)
    logp = np.log(p)
    mu = logp - logp.mean(axis=2, keepdims=True)
    cov = np.einsum("msa,ab->msab", p, np.eye(A)) - np.einsum("msa,msb->msab", p, p)
    scale = weight[:, None] * n_s[..., 0] + cfg.fisher_pseudo
    F = scale[..., None, None] * np.einsum("ai,msab,bj->msij", H, cov, H)
    F = F + cfg.fisher_ridge * np.eye(A - 1)
    Finv = np.linalg.inv(F)
    Lc = np.linalg.cholesky(0.5 * (Finv + np.swapaxes(Finv, -1, -2)))
    B = np.einsum("ai,msij->msaj", H, Lc)
    return mu, B


def bellman_k0(T: np.ndarray, gamma: float) -> np.ndarray:
    """``K0 = gamma (I - gamma Pbar)^{-1} Pbar`` with ``Pbar = mean_a T[:, a, :]`` (module doc):
    the constant part of the per-state shift ``k0 = K0 L`` of the inverse Bellman map."""
    Pbar = np.asarray(T, dtype=np.float64).mean(axis=1)
    return gamma * np.linalg.solve(np.eye(Pbar.shape[0]) - gamma * Pbar, Pbar)


def inverse_bellman_d(ell: Any, T: Any, K0: Any, gamma: float, xp: Any = np) -> Any:
    """``D`` (M, S, A) of the inverse Bellman map for centred logits ``ell`` (module docstring):

    ``D = ell + k0 - gamma T (L + k0)`` with ``L = max_a ell`` and ``k0 = K0 L``; its rows sum
    to 0 and ``rho = 1/A + D/c``.  ``xp`` is the array module (numpy, or jax.numpy inside
    the target).
    """
    L = ell.max(axis=2)
    k0 = xp.einsum("st,mt->ms", K0, L)
    return ell + k0[..., None] - gamma * xp.einsum("sat,mt->msa", T, L + k0)


def _prepare(N: np.ndarray, n_traj: np.ndarray, mdp: MDP, cfg: MCMCConfig) -> dict[str, np.ndarray]:
    N = np.asarray(N, dtype=np.float64)
    if N.ndim != 3 or N.shape[1:] != (mdp.n_states, mdp.n_actions):
        raise InputError(f"counts have shape {N.shape}, expected (tasks, {mdp.n_states}, {mdp.n_actions})")
    n_traj = np.asarray(n_traj, dtype=np.float64)
    if cfg.divide:
        weight = 1.0 / np.maximum(n_traj, 1.0)
    else:
        weight = np.ones(N.shape[0])
    T = np.asarray(mdp.T, dtype=np.float64)
    g = float(mdp.gamma)
    K0 = bellman_k0(T, g)
    mu, B = whitening(N, weight, cfg)
    return {"N": N, "weight": weight, "T": T, "K0": K0, "mu": mu, "B": B,
            "gamma": np.array(g), "eta_alpha": np.array(cfg.eta_alpha),
            "eta_beta": np.array(cfg.eta_beta)}


# ----------------------------------------------------------------------------------------
# The target in JAX.


def _jax():  # type: ignore[no-untyped-def]
    os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_platform_name", "cpu")
    return jax


def _build_target(d: dict[str, np.ndarray], exact_jacobian: bool):  # type: ignore[no-untyped-def]
    """Return ``(potential_fn, derived_fn)`` closed over the data ``d``."""
    jax = _jax()
    import jax.numpy as jnp
    from jax.scipy.special import gammaln

    N = jnp.asarray(d["N"])
    weight = jnp.asarray(d["weight"])
    T = jnp.asarray(d["T"])
    K0 = jnp.asarray(d["K0"])
    mu = jnp.asarray(d["mu"])
    B = jnp.asarray(d["B"])
    gamma = float(d["gamma"])
    eta_a = float(d["eta_alpha"])
    eta_b = float(d["eta_beta"])
    M, S, A = d["N"].shape
    eye = jnp.eye(S)

    def derived(params):  # type: ignore[no-untyped-def]
        ell = mu + jnp.einsum("msaj,msj->msa", B, params["z"])
        D = inverse_bellman_d(ell, T, K0, gamma, xp=jnp)
        Dmin = D.min(axis=(1, 2))
        c_min = -A * Dmin
        eu = jnp.exp(params["u"])
        c = c_min + eu
        # rho = 1/A + D/c written without cancellation at the entry that sets c_min.
        log_rho = (jnp.log(eu[:, None, None] + A * (D - Dmin[:, None, None]))
                   - jnp.log(A * c)[:, None, None])
        return ell, c, log_rho

    def potential(params):  # type: ignore[no-untyped-def]
        ell, c, log_rho = derived(params)
        alpha = jnp.exp(params["log_alpha"])
        beta = jnp.exp(params["log_beta"])
        logpi = jax.nn.log_softmax(ell, axis=2)
        loglik = jnp.sum(weight * jnp.sum(N * logpi, axis=(1, 2)))
        dirichlet = jnp.sum(gammaln(A * alpha) - A * gammaln(alpha)
                            + (alpha - 1.0) * log_rho.sum(axis=2))
        c_prior = jnp.sum(jnp.log(beta) - beta * c)
        log_jac = jnp.sum(-S * (A - 1) * jnp.log(c) + params["u"])
        if exact_jacobian:
            greedy = jnp.argmax(ell, axis=2)
            Pg = jnp.take_along_axis(T[None], greedy[:, :, None, None], axis=2)[:, :, 0, :]
            _, logdet = jnp.linalg.slogdet(eye[None] - gamma * jax.lax.stop_gradient(Pg))
            log_jac = log_jac + jnp.sum(logdet)
        hyper = (jnp.sum(jnp.log(eta_a) - eta_a * alpha + params["log_alpha"])
                 + jnp.log(eta_b) - eta_b * beta + params["log_beta"])
        return -(loglik + dirichlet + c_prior + log_jac + hyper)

    return potential, derived


def _init_params(M: int, S: int, A: int) -> dict[str, np.ndarray]:
    return {"z": np.zeros((M, S, A - 1)), "u": np.zeros(M), "log_alpha": np.full(S, np.log(0.1)),
            "log_beta": np.array(np.log(0.2))}


def chain_seed(seed: int, chain: int) -> int:
    """The chain's PRNG seed: depends only on (seed, chain), not on how chains are run."""
    return int(np.random.SeedSequence(seed, spawn_key=(chain,)).generate_state(1)[0])


def run_chain(chain: int, *, data: dict[str, np.ndarray], cfg: MCMCConfig, seed: int,
              monitored: np.ndarray, progress: bool = False) -> dict[str, np.ndarray]:
    """Run one NUTS chain; returns per-chain summaries and traces as numpy arrays."""
    jax = _jax()
    import jax.numpy as jnp
    from numpyro.infer import MCMC, NUTS

    potential, derived = _build_target(data, cfg.exact_jacobian)
    M, S, A = data["N"].shape
    kernel = NUTS(potential_fn=potential, max_tree_depth=cfg.max_tree_depth,
                  target_accept_prob=cfg.target_accept, dense_mass=False)
    mc = MCMC(kernel, num_warmup=cfg.warmup, num_samples=cfg.draws, num_chains=1,
              progress_bar=progress, chain_method="sequential")
    init = {k: jnp.asarray(v) for k, v in _init_params(M, S, A).items()}
    # Seeded, chain-specific start around the empirical policy: breaks exact ties of the
    # greedy action at unvisited states and gives R-hat over-dispersed starts.
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(chain, 1)))
    init["z"] = init["z"] + cfg.init_jitter * jnp.asarray(rng.normal(size=init["z"].shape))
    mc.run(jax.random.PRNGKey(chain_seed(seed, chain)), init_params=init,
           extra_fields=("accept_prob", "diverging", "num_steps", "adapt_state.step_size"))
    samples = mc.get_samples()
    extra = mc.get_extra_fields()

    @jax.jit
    def summarise(params):  # type: ignore[no-untyped-def]
        ell, c, log_rho = derived(params)
        pi = jax.nn.softmax(ell, axis=2)
        return pi, c, jnp.exp(log_rho)

    pi, c, rho = jax.lax.map(summarise, samples, batch_size=50)
    return chain_summary(np.asarray(pi), np.asarray(c), np.asarray(rho),
                         np.exp(np.asarray(samples["log_beta"])),
                         np.exp(np.asarray(samples["log_alpha"])), extra, monitored,
                         cfg.max_tree_depth)


def chain_summary(pi: np.ndarray, c: np.ndarray, rho: np.ndarray, beta: np.ndarray,
                  alpha: np.ndarray, extra: dict[str, Any],
                  monitored: np.ndarray, max_tree_depth: int) -> dict[str, np.ndarray]:
    """What one chain returns to :func:`fit`, from its draws (draws first) of the policy,
    c, reward, beta and alpha and numpyro's extra fields; the same for both charts."""
    mi = monitored
    return {
        "policy_mean": pi.mean(axis=0),
        "reward_mean": rho.mean(axis=0),
        "c": c,
        "beta": beta,
        "alpha_mean": alpha.mean(axis=0),
        "policy_trace": pi[:, mi[:, 0], mi[:, 1], mi[:, 2]].astype(np.float32),
        "face_count": (rho < FACE_RHO).sum(axis=(2, 3)).astype(np.float64),
        "accept_prob": np.asarray(extra["accept_prob"]).mean(),
        "step_size": np.asarray(extra["adapt_state.step_size"])[-1],
        "num_steps_mean": np.asarray(extra["num_steps"]).mean(),
        # draws whose trajectory stopped at the tree-depth limit, not at a U-turn
        "depth_saturation": np.mean(np.asarray(extra["num_steps"]) >= 2 ** max_tree_depth - 1),
        "divergences": np.asarray(extra["diverging"]).sum(),
    }


def monitored_entries(N: np.ndarray, min_visits: int = MONITOR_MIN_VISITS) -> np.ndarray:
    """(task, state, action) of every policy entry at a state visited >= ``min_visits`` times."""
    visits = N.sum(axis=2)
    m, s = np.nonzero(visits >= min_visits)
    A = N.shape[2]
    return np.stack([np.repeat(m, A), np.repeat(s, A), np.tile(np.arange(A), m.size)], axis=1)


def convergence(policy_trace: np.ndarray, c_trace: np.ndarray,
                entry_counts: np.ndarray | None = None) -> dict[str, Any]:
    """Split R-hat and effective sample size (numpyro's definitions) of policy entries and c.

    ``policy_trace`` is (chains, draws, K) over the monitored entries, ``c_trace`` (chains,
    draws, M).  With ``entry_counts`` (K,), the same figures are also given for the entries
    whose action was observed at least 5 times (``*_observed``), which separates the
    data-pinned entries from those the prior alone places.
    """
    from numpyro.diagnostics import effective_sample_size, split_gelman_rubin

    out: dict[str, Any] = {"monitor_min_visits": MONITOR_MIN_VISITS,
                           "monitored_entries": int(policy_trace.shape[2])}
    pt = np.asarray(policy_trace, dtype=np.float64)
    if pt.shape[2] and pt.shape[0] >= 2:
        rhat = np.asarray(split_gelman_rubin(pt))
        ess = np.asarray(effective_sample_size(pt))
        # An entry that never moves (pi ~ 0 to float precision) has undefined R-hat.
        ok = np.isfinite(rhat)
        out["policy_rhat_max"] = float(np.max(rhat[ok])) if ok.any() else float("nan")
        out["policy_ess_min"] = float(np.min(ess[np.isfinite(ess)])) if ok.any() else float("nan")
        out["policy_rhat_frac_below_1.05"] = float(np.mean(rhat[ok] <= 1.05)) if ok.any() else 0.0
    else:
        out["policy_rhat_max"] = float("nan")
        out["policy_ess_min"] = float(pt.shape[0] * pt.shape[1]) if pt.shape[2] else float("nan")
    if entry_counts is not None and pt.shape[0] >= 2 and pt.shape[2]:
        obs = np.asarray(entry_counts) >= 5
        if obs.any():
            r = np.asarray(split_gelman_rubin(pt[:, :, obs]))
            e = np.asarray(effective_sample_size(pt[:, :, obs]))
            out["policy_rhat_max_observed"] = float(np.nanmax(r))
            out["policy_ess_min_observed"] = float(np.nanmin(e))
            out["observed_entries"] = int(obs.sum())
    ct = np.asarray(c_trace, dtype=np.float64)
    if ct.shape[0] >= 2:
        out["c_rhat"] = np.asarray(split_gelman_rubin(ct)).tolist()
    else:
        out["c_rhat"] = [float("nan")] * ct.shape[2]
    out["c_ess"] = np.asarray(effective_sample_size(ct)).tolist()
    # None: not judged (one chain, or no state visited often enough to monitor)
    r, e = out["policy_rhat_max"], out["policy_ess_min"]
    out["converged"] = (bool(r <= RHAT_OK and e >= ESS_OK)
                        if np.isfinite(r) and np.isfinite(e) else None)
    return out


def face_pattern(face_trace: np.ndarray) -> dict[str, Any]:
    """Per task, the mean number of rewards at the simplex face (``rho < FACE_RHO``) and its
    split R-hat, from ``face_trace`` (chains, draws, M).

    To make an action rare the likelihood can push its reward onto the face (and the
    prior's alpha < 1 pulls toward it too); there the action's probability is left to the
    next states' values, so the posterior is a mixture over which rewards sit at the face,
    and chains that disagree on this disagree on the policy too (README, "What mixes and
    what does not").  R-hat is None with one chain, and infinite when the chains never move
    but hold different counts (null in ``summary.json``).
    """
    from numpyro.diagnostics import split_gelman_rubin

    ft = np.asarray(face_trace, dtype=np.float64)
    rhat: list[float | None] = [None] * ft.shape[2]
    if ft.shape[0] >= 2:
        # a count that never moves in any chain has no spread to compare: R-hat 1 if the
        # chains agree on it, infinite if they do not
        r = np.asarray(split_gelman_rubin(ft))
        same = np.ptp(ft.reshape(-1, ft.shape[2]), axis=0) == 0
        rhat = [1.0 if same[m] else float(r[m]) if np.isfinite(r[m]) else float("inf")
                for m in range(ft.shape[2])]
    return {"face_rho": FACE_RHO, "face_count_mean": ft.mean(axis=(0, 1)).tolist(),
            "face_count_chain_means": ft.mean(axis=1).tolist(), "face_count_rhat": rhat}


def convergence_warning(diagnostics: dict[str, Any]) -> str | None:
    """The one-line warning for a run whose monitored policy entries have not converged."""
    if diagnostics.get("converged") is not False:
        return None
    return (f"mcmc chains have not converged: policy split R-hat max "
            f"{diagnostics.get('policy_rhat_max', float('nan')):.3g} (want <= {RHAT_OK}), "
            f"ESS min {diagnostics.get('policy_ess_min', float('nan')):.3g} (want >= {ESS_OK:g}) "
            f"over states visited >= {MONITOR_MIN_VISITS} times; the posterior means are "
            f"those of where the chains are (README, 'What mixes and what does not')"
            + _face_hint(diagnostics) + _depth_hint(diagnostics))


def _face_hint(diagnostics: dict[str, Any]) -> str:
    """Say so when the chains sit in different face patterns (:func:`face_pattern`)."""
    rhat = [r for r in diagnostics.get("face_count_rhat") or [] if r is not None]
    if not rhat or max(rhat) <= 1.1:
        return ""
    return (f"; the chains hold different numbers of rewards at the simplex face "
            f"(R-hat of that count up to {max(rhat):.3g})")


def _depth_hint(diagnostics: dict[str, Any]) -> str:
    """Stan's advice when most trajectories were cut at the tree-depth limit."""
    sat, depth = diagnostics.get("tree_depth_saturation"), diagnostics.get("max_tree_depth")
    if not sat or depth is None or max(sat) < 0.5 or depth >= MAX_TREE_DEPTH:
        return ""
    deeper = min(depth + 2, MAX_TREE_DEPTH)
    return (f"; {max(sat):.0%} of draws hit the tree depth limit {depth}, so longer "
            f"trajectories may mix better: --max-tree-depth {deeper} (infer.mcmc.max_tree_depth),"
            f" about {2 ** (deeper - depth)}x the time")


def fit(N: np.ndarray, n_traj: np.ndarray, mdp: MDP, *, seed: int = 0, chains: int = 2,
        chart: str = "rewards", warmup: int = 150, draws: int = 100, divide: bool = False,
        max_tree_depth: int = 5, workers: int | None = None, scheduler: str | None = None,
        progress: bool = True, **options: Any) -> MCMCResult:
    """Sample the thesis's posterior with NUTS in log-Gamma reward coordinates
    (``chart="rewards"``, :mod:`mergeirl.inference.logreward`) or in policy-logit
    coordinates (``chart="logits"``, module doc); ``options`` are :class:`MCMCConfig` fields.

    ``N`` (M, S, A) are per-task state-action counts, ``n_traj`` (M,) the trajectory pieces
    per task (used only when ``divide``).  Chains are independent tasks for
    :func:`mergeirl.inference.backends.map_blocks`, so ``workers``/``scheduler`` change
    where they run, not what they return.
    """
    if chains < 1 or warmup < 1 or draws < 4:
        raise InputError(f"mcmc: need chains >= 1, warmup >= 1, draws >= 4 (got {chains}, {warmup}, {draws})")
    cfg = MCMCConfig(chains=chains, chart=chart, warmup=warmup, draws=draws, divide=divide,
                     max_tree_depth=max_tree_depth, **options)
    if cfg.chart not in CHARTS:
        raise InputError(f"mcmc: chart must be one of {list(CHARTS)}, got {cfg.chart!r}")
    if not 1 <= cfg.max_tree_depth <= MAX_TREE_DEPTH:
        raise InputError(f"mcmc: max_tree_depth must be between 1 and {MAX_TREE_DEPTH}, "
                         f"got {cfg.max_tree_depth}")
    t0 = time.perf_counter()
    data = _prepare(N, n_traj, mdp, cfg)
    mon = monitored_entries(data["N"])
    if cfg.chart == "rewards":
        from mergeirl.inference import logreward

        job = functools.partial(logreward.run_chain, data=data, cfg=cfg, seed=seed,
                                monitored=mon, mdp=mdp)
    else:
        job = functools.partial(run_chain, data=data, cfg=cfg, seed=seed, monitored=mon)
    results = [r for _, r in _map_chains(job, chains, workers=workers, scheduler=scheduler,
                                         progress=progress)]
    seconds = time.perf_counter() - t0
    pol_chains = np.stack([r["policy_mean"] for r in results])
    policy_mean = pol_chains.mean(axis=0)
    c_trace = np.stack([r["c"] for r in results])
    ptrace = np.stack([r["policy_trace"] for r in results])
    diag = convergence(ptrace, c_trace, data["N"][mon[:, 0], mon[:, 1], mon[:, 2]])
    face_trace = np.stack([r["face_count"] for r in results])
    diag.update(face_pattern(face_trace))
    diag["max_tree_depth"] = cfg.max_tree_depth
    diag["tree_depth_saturation"] = [float(r["depth_saturation"]) for r in results]
    return MCMCResult(
        policy=policy_mean,
        policy_mean=policy_mean,
        reward_mean=np.stack([r["reward_mean"] for r in results]).mean(axis=0),
        c_mean=c_trace.mean(axis=(0, 1)),
        policy_chains=pol_chains,
        c_trace=c_trace,
        beta_trace=np.stack([r["beta"] for r in results]),
        alpha_mean=np.stack([r["alpha_mean"] for r in results]).mean(axis=0),
        policy_trace=ptrace,
        face_trace=face_trace,
        monitored=mon,
        accept_prob=np.array([r["accept_prob"] for r in results]),
        step_size=np.array([r["step_size"] for r in results]),
        num_steps_mean=np.array([r["num_steps_mean"] for r in results]),
        divergences=np.array([r["divergences"] for r in results]),
        diagnostics=diag,
        config=cfg,
        seed=seed,
        seconds=seconds,
    )


def _map_chains(job: Any, n: int, *, workers: int | None, scheduler: str | None, progress: bool):
    """Run chains through the shared backend (in order); in-process shows numpyro's bar."""
    from mergeirl.inference.backends import map_blocks

    if (workers is None or workers <= 1) and scheduler is None:
        for i in range(n):
            yield i, job(i, progress=progress)
        return
    yield from map_blocks(job, n, workers=workers, scheduler=scheduler, progress=progress,
                          desc="mcmc chains")


# ----------------------------------------------------------------------------------------
# Model comparison: does car A change policy along the road? (the thesis's hypothesis)


def compare_sections(traj: Any, mdp: MDP, *, ks: tuple[int, ...] = (1, 2, 3, 4),
                     extra: dict[int, np.ndarray] | None = None, fraction: float = 0.2,
                     seed: int = 0, chains: int = 1, warmup: int = 60, draws: int = 30,
                     divide: bool = False, progress: bool = True,
                     **options: Any) -> dict[str, Any]:
    """Held-out log-likelihood per step of the model with K sections, for each K in ``ks``.

    Vehicles are split (seeded) into training and held-out sets; for each K the best
    K-section bounds on the *training* data (optimal segmentation,
    :func:`mergeirl.sections.segment`) are fitted with this sampler and the held-out
    frames are scored by the posterior mean policy.  ``extra`` adds named candidate bounds
    (e.g. the run's own sections).  Higher is better; ``preferred`` is the best K.
    """
    from mergeirl import sections as sec
    from mergeirl.tasks import heldout_split, score_policy, task_counts

    train, test = heldout_split(traj, fraction, seed)
    ss = mdp.statespace
    counts = sec.atom_counts(train["y"].to_numpy(), train["state"].to_numpy(),
                             train["action"].to_numpy(), ss.n_states, ss.n_actions)
    # sections of at least 50 ft (20 atoms): no slivers at the sparse ends of the road
    seg = sec.segment(counts, max_sections=max(ks), seed=seed, min_atoms=20)
    candidates = {k: np.asarray(seg.bounds_by_k[k]) for k in ks if k in seg.bounds_by_k}
    for k, b in (extra or {}).items():
        candidates.setdefault(int(k), np.asarray(b))
    scores: dict[str, float] = {}
    bounds_used: dict[str, list[list[float]]] = {}
    steps = 0
    for k, b in sorted(candidates.items()):
        N, n_traj = task_counts(train, b, ss.n_states, ss.n_actions)
        res = fit(N, n_traj, mdp, seed=seed, chains=chains, warmup=warmup, draws=draws,
                  divide=divide, progress=progress, **options)
        scored = score_policy(res.policy_mean, test, b)
        steps = int(scored["steps"])
        scores[str(k)] = float(scored["loglik_per_step"])
        bounds_used[str(k)] = b.tolist()
    preferred = int(max(scores, key=lambda key: scores[key]))
    return {"scores": scores, "preferred": preferred, "score": "heldout_loglik",
            "per": "step", "heldout_steps": steps, "bounds": bounds_used,
            "fraction": fraction, "seed": seed,
            "sampler": {"chains": chains, "warmup": warmup, "draws": draws}}


# ----------------------------------------------------------------------------------------
# Run folder


def mcmc_run(run: Path | str, *, seed: int = 0, chains: int = 2, chart: str = "rewards",
             warmup: int = 150, draws: int = 100, divide: bool = False, max_tree_depth: int = 5,
             workers: int | None = None,
             scheduler: str | None = None, progress: bool = True, compare: bool = True,
             compare_ks: tuple[int, ...] = (1, 2, 3, 4), compare_warmup: int = 60,
             compare_draws: int = 30, **options: Any) -> dict[str, Any]:
    """``mergeirl infer RUN --method mcmc``: fit, compare numbers of sections, write files.

    Writes ``posterior.npz`` (``reward_mean``, ``policy`` = ``policy_mean`` (E[pi]),
    ``c_mean``, ``policy_chains``, traces of c, beta, monitored policy entries and face
    counts) and ``summary.json`` (with ``diagnostics`` and ``model_comparison``).
    """
    from mergeirl import runfolder as rf
    from mergeirl.io import save_npz, write_json
    from mergeirl.tasks import task_counts

    traj = rf.load_trajectories(run)
    mdp = rf.load_mdp(run)
    bounds = rf.load_bounds(run)
    ss = mdp.statespace
    N, n_traj = task_counts(traj, bounds, ss.n_states, ss.n_actions)
    if N.sum() == 0:
        raise InputError(f"{run}: no car-A frames inside the sections {bounds.tolist()}")
    res = fit(N, n_traj, mdp, seed=seed, chains=chains, chart=chart, warmup=warmup,
              draws=draws, divide=divide, max_tree_depth=max_tree_depth, workers=workers,
              scheduler=scheduler, progress=progress, **options)
    summary = res.summary()
    summary.update({"bounds": bounds.tolist(), "n_traj": n_traj.tolist(),
                    "frames_per_task": N.sum(axis=(1, 2)).astype(int).tolist()})
    if compare:
        t0 = time.perf_counter()
        mc = compare_sections(traj, mdp, ks=tuple(compare_ks), extra={len(bounds): bounds},
                              seed=seed, warmup=compare_warmup, draws=compare_draws,
                              divide=divide, progress=progress,
                              exact_jacobian=res.config.exact_jacobian,
                              chart=res.config.chart)
        mc["seconds"] = time.perf_counter() - t0
        summary["model_comparison"] = mc
    run = Path(run)
    save_npz(run / rf.POSTERIOR_NPZ, method=np.array("mcmc"), reward_mean=res.reward_mean,
             policy=res.policy, policy_mean=res.policy_mean, c_mean=res.c_mean,
             bounds=bounds, policy_chains=res.policy_chains, c_trace=res.c_trace,
             beta_trace=res.beta_trace, alpha_mean=res.alpha_mean,
             policy_trace=res.policy_trace, face_trace=res.face_trace,
             monitored=res.monitored, counts=N)
    summary["config"] = {"seed": seed, "chains": chains, "chart": chart, "warmup": warmup,
                         "draws": draws, "max_tree_depth": max_tree_depth,
                         "divide": divide, **{k: v for k, v in options.items()}}
    write_json(run / rf.SUMMARY_JSON, summary)
    return summary

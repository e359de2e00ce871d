"""The thesis's posterior sampled with NUTS (``--model thesis --method mcmc``).

The model is the thesis's (Ch. 4, :mod:`mergeirl.inference.thesis.model`); NUTS runs in one
of two charts of the same posterior: log-Gamma rewards (``chart="rewards"``, the default,
:mod:`mergeirl.inference.thesis.logreward`) or policy logits through the inverse Bellman
map (``chart="logits"``, :mod:`mergeirl.inference.thesis.logits`).  This module is the
model's side of the shared driver (:func:`prepare`, :func:`build`) and its result
(:class:`MCMCResult`: policy and reward draws, c, beta, alpha, the count of rewards at
the simplex face, and the diagnostics of :mod:`mergeirl.inference.diagnostics`).

The likelihood is the full one by default (``divide=False``); ``divide=True`` divides each
task's log-likelihood by its number of trajectories, as the thesis does.  How well the
chains mix, per chart, is measured in docs/inference.md; treat ``diagnostics`` in
``summary.json`` as the verdict on a run.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mergeirl.errors import InputError
from mergeirl.inference import diagnostics as dg
from mergeirl.inference import nuts
from mergeirl.inference.options import MCMCOptions
from mergeirl.inference.thesis import logits, logreward
from mergeirl.inference.thesis.model import bellman_k0
from mergeirl.mdp import MDP


def prepare(N: np.ndarray, n_traj: np.ndarray, mdp: MDP, options: MCMCOptions
            ) -> dict[str, Any]:
    """The arrays both charts need (counts, likelihood weights, T, the logit chart's
    whitening and inverse-Bellman constant), checked."""
    N = np.asarray(N, dtype=np.float64)
    if N.ndim != 3 or N.shape[1:] != (mdp.n_states, mdp.n_actions):
        raise InputError(f"counts have shape {N.shape}, expected (tasks, {mdp.n_states}, {mdp.n_actions})")
    n_traj = np.asarray(n_traj, dtype=np.float64)
    if options.divide:
        weight = 1.0 / np.maximum(n_traj, 1.0)
    else:
        weight = np.ones(N.shape[0])
    T = np.asarray(mdp.T, dtype=np.float64)
    g = float(mdp.gamma)
    mu, B = logits.whitening(N, weight, fisher_pseudo=options.fisher_pseudo,
                             fisher_ridge=options.fisher_ridge)
    return {"N": N, "weight": weight, "T": T, "K0": bellman_k0(T, g), "mu": mu, "B": B,
            "gamma": np.array(g), "eta_alpha": np.array(options.eta_alpha),
            "eta_beta": np.array(options.eta_beta)}


def build(data: dict[str, Any], options: MCMCOptions) -> nuts.Density:
    """The density of the chart ``options.chart`` (module-level: pickled to Dask workers)."""
    return (logreward.build if options.chart == "rewards" else logits.build)(data, options)


@dataclass(frozen=True)
class MCMCResult:
    """Posterior summaries (tasks x states x actions unless noted) and diagnostics."""

    policy: np.ndarray
    policy_mean: np.ndarray
    reward_mean: np.ndarray
    c_mean: np.ndarray
    policy_chains: np.ndarray  # (chains, M, S, A) per-chain posterior mean policies
    policy_draws: np.ndarray  # (chains, draws, M, S, A)
    reward_draws: np.ndarray  # (chains, draws, M, S, A)
    c_trace: np.ndarray  # (chains, draws, M)
    beta_trace: np.ndarray  # (chains, draws)
    alpha_mean: np.ndarray  # (S,)
    policy_trace: np.ndarray  # (chains, draws, K) monitored policy entries
    face_trace: np.ndarray  # (chains, draws, M) rewards below FACE_RHO per task
    monitored: np.ndarray  # (K, 3) task, state, action of each monitored entry
    sampler: dict[str, Any]  # per-chain NUTS statistics (diagnostics.sampler_stats)
    diagnostics: dict[str, Any]
    options: MCMCOptions
    seed: int
    seconds: float
    draws: nuts.Draws | None = None  # the driver's draws (posterior.nc)

    model = "thesis"
    method = "mcmc"

    def summary(self) -> dict[str, Any]:
        o = self.options
        n = self.c_trace.shape[0] * self.c_trace.shape[1]
        return {
            "model": self.model,
            "method": self.method,
            "sampler": "nuts-log-rewards" if o.chart == "rewards" else "nuts-policy-logits",
            "chart": o.chart,
            "samples": int(n),
            "chains": int(o.chains),
            "warmup": int(o.warmup),
            "draws": int(o.draws),
            "seed": int(self.seed),
            "divide": bool(o.divide),
            "ess": float(self.diagnostics["policy_ess_min"]),
            "max_weight": None,
            "log_evidence": None,
            "seconds": float(self.seconds),
            "samples_per_second": float(n / max(self.seconds, 1e-9)),
            "c_mean": self.c_mean.tolist(),
            "accept_prob": self.sampler["accept_prob"],
            "step_size": self.sampler["step_size"],
            "num_steps_mean": self.sampler["num_steps_mean"],
            "max_tree_depth": int(o.max_tree_depth),
            "tree_depth_saturation": self.diagnostics["tree_depth_saturation"],
            "divergences": self.sampler["divergences"],
            "diagnostics": self.diagnostics,
            "settings": {"seed": int(self.seed), **o.to_dict()},
            **({"warning": w} if (w := dg.convergence_warning(self.diagnostics)) else {}),
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of ``posterior.npz``."""
        return {"reward_mean": self.reward_mean, "policy": self.policy,
                "policy_mean": self.policy_mean, "c_mean": self.c_mean,
                "policy_chains": self.policy_chains, "c_trace": self.c_trace,
                "beta_trace": self.beta_trace, "alpha_mean": self.alpha_mean,
                "policy_trace": self.policy_trace, "face_trace": self.face_trace,
                "monitored": self.monitored}


def fit(N: np.ndarray, n_traj: np.ndarray, mdp: MDP, options: MCMCOptions | None = None, *,
        seed: int = 0, workers: int | None = None, scheduler: str | None = None,
        progress: bool = True, **overrides: Any) -> MCMCResult:
    """Sample the thesis's posterior with NUTS in the chart ``options.chart``.

    ``N`` (M, S, A) are per-task state-action counts, ``n_traj`` (M,) the trajectory pieces
    per task (used only when ``divide``); ``options`` (default :class:`MCMCOptions`) with
    ``overrides`` (its field names) replacing some of it.  Chains are independent tasks for
    :mod:`mergeirl.inference.backends`, so ``workers``/``scheduler`` change where they run,
    not what they return.
    """
    opts = MCMCOptions.make(overrides, base=options or MCMCOptions())
    data, draws = nuts.run_model(prepare, build, N, n_traj, mdp, opts, seed=seed,
                                 workers=workers, scheduler=scheduler, progress=progress)
    return result_of(draws, data["N"], opts)


def result_of(draws: nuts.Draws, N: np.ndarray, options: MCMCOptions) -> MCMCResult:
    """Assemble the result and its diagnostics from the driver's draws."""
    mon = dg.monitored_entries(N)
    pi = draws.values["policy"]
    pol_chains = draws.chain_means("policy")
    policy_mean = pol_chains.mean(axis=0)
    c_trace = draws.values["c"]
    ptrace = pi[:, :, mon[:, 0], mon[:, 1], mon[:, 2]].astype(np.float32)
    face_trace = (draws.values["reward"] < dg.FACE_RHO).sum(axis=(3, 4)).astype(np.float64)
    diag = dg.convergence(ptrace, c_trace, N[mon[:, 0], mon[:, 1], mon[:, 2]])
    diag.update(dg.face_pattern(face_trace))
    sampler = dg.sampler_stats(draws.stats, draws.settings.max_tree_depth)
    diag["max_tree_depth"] = options.max_tree_depth
    diag["tree_depth_saturation"] = sampler["tree_depth_saturation"]
    return MCMCResult(
        policy=policy_mean,
        policy_mean=policy_mean,
        reward_mean=draws.chain_means("reward").mean(axis=0),
        c_mean=c_trace.mean(axis=(0, 1)),
        policy_chains=pol_chains,
        policy_draws=pi,
        reward_draws=draws.values["reward"],
        c_trace=c_trace,
        beta_trace=draws.values["beta"],
        alpha_mean=draws.chain_means("alpha").mean(axis=0),
        policy_trace=ptrace,
        face_trace=face_trace,
        monitored=mon,
        sampler=sampler,
        diagnostics=diag,
        options=options,
        seed=draws.seed,
        seconds=draws.seconds,
        draws=draws,
    )

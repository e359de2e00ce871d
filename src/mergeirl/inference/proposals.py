"""Proposals for likelihood weighting: the prior (thesis Fig 4.5) or one built from the data.

The thesis samples from the prior and notes (Ch. 5, "Implicit sampling") that a data-informed
proposal, overlapping the posterior, should give far better weights.  The ``data`` proposal
here keeps beta and alpha from the prior and replaces, for every task m,

* each visited state's reward row by a defensive mixture (Hesterberg 1995)::

      q(rho_m[s, :] | alpha) = mix Dir(alpha[s] 1) + (1 - mix) Dir(alpha[s] 1 + kappa_ms t_ms)

  where ``t_ms`` is the task's smoothed action frequency at s, ``(N + 1/2) / (n + A/2)``, and
  ``kappa_ms = min(n_eff, strength)`` with n_eff the state's count after the likelihood's
  tempering (``N / n_traj`` when the likelihood is divided, as in the thesis).  This is the
  conjugate posterior of a surrogate model in which the policy equals the reward row,
  capped so that it stays broad enough;
* ``c_m`` by ``mix Exp(beta) + (1 - mix) Gamma(c_shape, c_hat_m / c_shape)``, where c_hat_m
  maximises the task's (tempered) likelihood of ``softmax(c Q(mean proposal reward))``.

Unvisited states and tasks without data keep the prior.  The weight of a sample carries
``log p - log q`` of the replaced parts (see :mod:`mergeirl.inference.lw`), so the
estimator stays consistent for the thesis's posterior; the defensive mixture bounds each
factor ``p / q`` by ``1 / mix``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import logsumexp

from mergeirl.model import Prior
from mergeirl.solve import SparseT, q_exact_batch

PROPOSALS = ("prior", "data")

DATA_STRENGTH = 20.0  # cap on the Dirichlet concentration added per state
DATA_MIX = 0.1  # weight of the prior component (defensive mixture)
DATA_C_SHAPE = 4.0  # shape of the Gamma proposal for c (coefficient of variation 1/2)


@dataclass(frozen=True)
class Proposal:
    """What the sampling kernel needs: added concentrations and the c proposal, per task.

    ``extra`` (M, S, A) is added to alpha[s] in the data component of row (m, s), used where
    ``has_extra[m, s]``; ``c_shape``/``c_scale`` (M,) give the Gamma component for c_m (shape 0
    = prior only); ``mix`` is the prior component's weight.
    """

    kind: str
    extra: np.ndarray
    has_extra: np.ndarray
    c_shape: np.ndarray
    c_scale: np.ndarray
    mix: float
    options: dict[str, float]

    @property
    def is_prior(self) -> bool:
        return self.kind == "prior"

    def to_dict(self) -> dict[str, Any]:
        """A summary for summary.json and the configuration hash."""
        return {"kind": self.kind, **self.options,
                "c_hat": (self.c_scale * self.c_shape).tolist(),
                "visited_states": self.has_extra.sum(axis=1).tolist()}


def prior_proposal(n_tasks: int, n_states: int, n_actions: int) -> Proposal:
    """The thesis's proposal: the prior itself (all weights are likelihoods)."""
    M, S, A = n_tasks, n_states, n_actions
    return Proposal(kind="prior", extra=np.zeros((M, S, A)), has_extra=np.zeros((M, S), bool),
                    c_shape=np.zeros(M), c_scale=np.ones(M), mix=1.0, options={})


def effective_counts(N: np.ndarray, n_traj: np.ndarray, divide: bool) -> np.ndarray:
    """The counts as the likelihood sees them: N / n_traj per task when ``divide``."""
    N = np.asarray(N, dtype=np.float64)
    if not divide:
        return N
    n = np.asarray(n_traj, dtype=np.float64)
    scale = np.where(n > 0, 1.0 / np.where(n > 0, n, 1.0), 0.0)
    return N * scale[:, None, None]


def fit_c(Q: np.ndarray, N_eff: np.ndarray, lo: float = 1e-3, hi: float = 1e4) -> float:
    """argmax_c of sum N_eff log softmax(c Q) on [lo, hi] (concave in c: golden section in log c)."""
    mask = N_eff.sum(axis=-1) > 0
    if not mask.any():
        return 1.0
    Qv, Nv = Q[mask], N_eff[mask]

    def ll(logc: float) -> float:
        z = np.exp(logc) * Qv
        return float((Nv * (z - logsumexp(z, axis=-1, keepdims=True))).sum())

    a, b = np.log(lo), np.log(hi)
    g = (np.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = b - g * (b - a), a + g * (b - a)
    f1, f2 = ll(x1), ll(x2)
    for _ in range(80):
        if f1 < f2:
            a, x1, f1 = x1, x2, f2
            x2 = a + g * (b - a)
            f2 = ll(x2)
        else:
            b, x2, f2 = x2, x1, f1
            x1 = b - g * (b - a)
            f1 = ll(x1)
    return float(np.exp((a + b) / 2.0))


def data_proposal(N: np.ndarray, n_traj: np.ndarray, T: SparseT, prior: Prior, *,
                  divide: bool = True, strength: float = DATA_STRENGTH, mix: float = DATA_MIX,
                  c_shape: float = DATA_C_SHAPE) -> Proposal:
    """The data-informed proposal described in the module docstring."""
    if not (strength > 0 and 0.0 < mix < 1.0 and c_shape >= 1.0):
        raise ValueError("data proposal: need strength > 0, 0 < mix < 1 and c_shape >= 1")
    N = np.asarray(N, dtype=np.float64)
    M, S, A = N.shape
    N_eff = effective_counts(N, n_traj, divide)
    n = N.sum(axis=-1)
    kappa = np.minimum(N_eff.sum(axis=-1), strength)
    has = n > 0
    t = (N + 0.5) / (n[..., None] + 0.5 * A)
    extra = np.where(has[..., None], kappa[..., None] * t, 0.0)
    # mean reward of the data component at the prior mean of alpha
    a0 = 1.0 / prior.eta_alpha
    mean_r = np.where(has[..., None], (a0 + extra) / (A * a0 + kappa[..., None]), 1.0 / A)
    Q = q_exact_batch(T, mean_r, prior.gamma)
    c_hat = np.array([fit_c(Q[m], N_eff[m]) for m in range(M)])
    task_has = has.any(axis=1)
    shape = np.where(task_has, c_shape, 0.0)
    scale = np.where(task_has, c_hat / c_shape, 1.0)
    return Proposal(kind="data", extra=extra, has_extra=has, c_shape=shape, c_scale=scale,
                    mix=float(mix),
                    options={"strength": float(strength), "mix": float(mix),
                             "c_shape": float(c_shape)})


def make_proposal(kind: str, N: np.ndarray, n_traj: np.ndarray, T: SparseT, prior: Prior, *,
                  divide: bool = True, **options: float) -> Proposal:
    """``prior`` or ``data`` (options: strength, mix, c_shape)."""
    M, S, A = np.shape(N)
    if kind == "prior":
        if options:
            raise ValueError(f"the prior proposal takes no options, got {sorted(options)}")
        return prior_proposal(M, S, A)
    if kind == "data":
        return data_proposal(N, n_traj, T, prior, divide=divide, **options)
    raise ValueError(f"unknown proposal {kind!r} (choose {', '.join(PROPOSALS)})")

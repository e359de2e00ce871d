"""The hierarchical Bayesian multitask model of thesis Ch. 4 (Fig 4.1, Sections 4.2.1-4.2.4).

Generative model (docs/design.md, "Model"), for M tasks on a CMP with S states and A actions::

    beta        ~ Exp(rate eta_beta)                  softmax hyperprior, eta_beta = 5 (4.2.2)
    alpha[s]    ~ Exp(rate eta_alpha), every state     reward hyperprior, eta_alpha = 10 (4.2.4)
    c_m         ~ Exp(rate beta)                       softmax prior (4.2.1)
    rho_m[s, :] ~ Dirichlet(alpha[s] 1_A)              product-Dirichlet reward prior (4.2.3)
    Q_m         = optimal Q of (T, R = rho_m, gamma)   (Eq 1.4)
    pi_m(a|s)   = softmax_a(c_m Q_m(s, a))             (Eq 4.2)

The log-likelihood of task m is ``sum_{s,a} N_m[s, a] log pi_m(a|s)`` (Eq 4.1 without the
transition terms, a constant), divided by the task's number of trajectories n_traj_m as in
Fig 4.5 (``divide=True``, the default here) or not.  The c-free policy of Eq 5.2 is
``pi(a|s) = sum_s' T(s,a,s') V*(s') / sum_a' sum_s' T(s,a',s') V*(s')``.

Exp(10) gives alpha ~ 1e-4 now and then, and a Dirichlet with such a parameter has
components that underflow to 0 in linear space.  Gamma variates are therefore drawn in log
space, ``log Gamma(a) = log Gamma(a + 1) + log(U) / a`` (U uniform), and normalised with
log-sum-exp, so ``log_rho`` is exact and finite even where ``rho`` underflows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import gammaln, logsumexp

from mergeirl.solve import softmax_policy


@dataclass(frozen=True)
class Prior:
    """Hyperparameters of the model: rates eta_alpha, eta_beta (Sections 4.2.2/4.2.4), discount."""

    eta_alpha: float = 10.0
    eta_beta: float = 5.0
    gamma: float = 0.99

    def __post_init__(self) -> None:
        for name in ("eta_alpha", "eta_beta"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"Prior: {name} must be a positive number, got {v}")
            object.__setattr__(self, name, v)
        g = float(self.gamma)
        if not 0.0 <= g < 1.0:
            raise ValueError(f"Prior: gamma must be in [0, 1), got {g}")
        object.__setattr__(self, "gamma", g)

    def to_dict(self) -> dict[str, float]:
        return {"eta_alpha": self.eta_alpha, "eta_beta": self.eta_beta, "gamma": self.gamma}


@dataclass(frozen=True)
class PriorSample:
    """``size`` joint draws: beta (n,), alpha (n, S), c (n, M), rho and log_rho (n, M, S, A)."""

    beta: np.ndarray
    alpha: np.ndarray
    c: np.ndarray
    rho: np.ndarray
    log_rho: np.ndarray


TINY = 1e-300  # floor for rates drawn as exactly 0 (probability ~2^-53), keeps 1/x finite


def sample_log_gamma(rng: np.random.Generator, shape: np.ndarray) -> np.ndarray:
    """log of Gamma(shape, 1) variates, exact for tiny shapes: log G(a+1) + log(U)/a."""
    shape = np.asarray(shape, dtype=np.float64)
    g = rng.standard_gamma(shape + 1.0)
    e = rng.standard_exponential(shape.shape)  # -log(U)
    return np.log(g) - e / shape


def sample_log_dirichlet(rng: np.random.Generator, alpha: np.ndarray) -> np.ndarray:
    """log of Dirichlet(alpha) draws along the last axis (alpha (..., A)), finite and exact."""
    lg = sample_log_gamma(rng, alpha)
    return lg - logsumexp(lg, axis=-1, keepdims=True)


def log_dirichlet(log_x: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """log Dirichlet(x; alpha) density from log x (last axis), alpha broadcasting against it."""
    log_x = np.asarray(log_x, dtype=np.float64)
    alpha = np.broadcast_to(np.asarray(alpha, dtype=np.float64), log_x.shape)
    return (gammaln(alpha.sum(-1)) - gammaln(alpha).sum(-1)
            + ((alpha - 1.0) * log_x).sum(-1))


def log_exponential(x: np.ndarray, rate: np.ndarray | float) -> np.ndarray:
    """log Exp(x; rate) = log rate - rate x."""
    rate = np.asarray(rate, dtype=np.float64)
    return np.log(rate) - rate * np.asarray(x, dtype=np.float64)


def sample_prior(prior: Prior, rng: np.random.Generator, n_tasks: int, n_states: int,
                 n_actions: int, size: int) -> PriorSample:
    """``size`` draws from the prior of Fig 4.5 (WeightedMCSample), vectorised (numpy)."""
    beta = np.maximum(rng.standard_exponential(size) / prior.eta_beta, TINY)
    alpha = np.maximum(rng.standard_exponential((size, n_states)) / prior.eta_alpha, TINY)
    c = rng.standard_exponential((size, n_tasks)) / beta[:, None]
    shape = np.broadcast_to(alpha[:, None, :, None], (size, n_tasks, n_states, n_actions))
    log_rho = sample_log_dirichlet(rng, shape)
    return PriorSample(beta=beta, alpha=alpha, c=c, rho=np.exp(log_rho), log_rho=log_rho)


def log_prior(prior: Prior, sample: PriorSample) -> np.ndarray:
    """Joint log density of each draw (size,): beta, alpha, c | beta and rho | alpha."""
    A = sample.log_rho.shape[-1]
    lp = log_exponential(sample.beta, prior.eta_beta)
    lp = lp + log_exponential(sample.alpha, prior.eta_alpha).sum(-1)
    lp = lp + log_exponential(sample.c, sample.beta[:, None]).sum(-1)
    alpha = np.repeat(sample.alpha[:, None, :, None], A, axis=-1)
    return lp + log_dirichlet(sample.log_rho, alpha).sum(axis=(-1, -2))


def policy(Q: np.ndarray, c: float | np.ndarray) -> np.ndarray:
    """pi(a|s) = softmax_a(c Q(s, a)) (Eq 4.2); c broadcasts over Q's leading axes."""
    return softmax_policy(Q, c)


def log_softmax(z: np.ndarray) -> np.ndarray:
    """log softmax over the last axis, finite for any finite z.  The max-shifted sum by hand:
    scipy's logsumexp costs 3x more at the sizes of a sampler's inner loop."""
    z = z - z.max(axis=-1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=-1, keepdims=True))


def log_policy(Q: np.ndarray, c: float | np.ndarray) -> np.ndarray:
    """log softmax_a(c Q(s, a)), finite for any finite c and Q (e.g. c = 1e4)."""
    c = np.asarray(c, dtype=np.float64)
    return log_softmax(c[..., None, None] * Q if c.ndim else c * np.asarray(Q, dtype=np.float64))


def c_free_policy(Q: np.ndarray, R: np.ndarray, gamma: float) -> np.ndarray:
    """The c-free policy of Eq 5.2: pi(a|s) proportional to sum_s' T(s,a,s') V*(s').

    ``sum_s' T V* = (Q* - R) / gamma`` (Eq 1.3), so no T is needed.  It is a distribution
    when those values are positive, which holds for every prior reward (rows on the
    simplex make V* >= 1 / (A (1 - gamma)) > 0); non-positive values are an error.
    """
    return np.exp(log_c_free_policy(Q, R, gamma))


def log_c_free_policy(Q: np.ndarray, R: np.ndarray, gamma: float) -> np.ndarray:
    """log of :func:`c_free_policy`."""
    if gamma <= 0:
        raise ValueError("c-free policy (Eq 5.2) needs gamma > 0")
    cont = (np.asarray(Q, dtype=np.float64) - np.asarray(R, dtype=np.float64)) / gamma
    if np.any(cont <= 0):
        raise ValueError("c-free policy (Eq 5.2) needs sum_s' T V* > 0 for every (s, a)")
    lc = np.log(cont)
    return lc - logsumexp(lc, axis=-1, keepdims=True)


def loglik_of_policy(log_pi: np.ndarray, N: np.ndarray, n_traj: np.ndarray | float,
                     divide: bool = True) -> np.ndarray | float:
    """sum_{s,a} N[s,a] log pi(a|s) over the last two axes, over n_traj when ``divide``.

    ``log_pi`` (..., S, A) and ``N`` (..., S, A) broadcast; ``n_traj`` broadcasts against the
    result.  Entries with N = 0 contribute nothing (even if log pi = -inf); a task with no
    trajectories has log-likelihood 0.
    """
    log_pi = np.asarray(log_pi, dtype=np.float64)
    N = np.asarray(N, dtype=np.float64)
    term = np.where(N > 0, N * np.where(N > 0, log_pi, 0.0), 0.0)
    ll = term.sum(axis=(-1, -2))
    if divide:
        n = np.asarray(n_traj, dtype=np.float64)
        ll = np.where(n > 0, ll / np.where(n > 0, n, 1.0), 0.0)
    return float(ll) if np.ndim(ll) == 0 else ll


def task_loglik(Q: np.ndarray, c: float | np.ndarray, N: np.ndarray, n_traj: np.ndarray | float,
                divide: bool = True) -> np.ndarray | float:
    """Per-task log-likelihood of Fig 4.5: ``sum N_m log softmax(c_m Q_m)``, / n_traj_m by default.

    Shapes broadcast: e.g. Q (K, M, S, A), c (K, M), N (M, S, A), n_traj (M,) -> (K, M);
    or one task: Q (S, A), c scalar, N (S, A), n_traj scalar -> scalar.
    """
    return loglik_of_policy(log_policy(Q, c), N, n_traj, divide)


def log_weight(task_logliks: np.ndarray) -> np.ndarray:
    """The sample's log likelihood weight: the sum over tasks (last axis), Fig 4.5."""
    return np.asarray(task_logliks, dtype=np.float64).sum(axis=-1)


# -- the inverse Bellman map (both NUTS charts start from it; mergeirl.inference.thesis.logits)


def smoothed_empirical(N: np.ndarray) -> np.ndarray:
    """Per-state action frequencies with half a count added to every action (M, S, A): the
    point both NUTS charts start from."""
    return (N + 0.5) / (N.sum(axis=2, keepdims=True) + 0.5 * N.shape[2])


def bellman_k0(T: np.ndarray, gamma: float) -> np.ndarray:
    """``K0 = gamma (I - gamma Pbar)^{-1} Pbar`` with ``Pbar = mean_a T[:, a, :]``: the
    constant part of the per-state shift ``k0 = K0 L`` of the inverse Bellman map
    (:mod:`mergeirl.inference.thesis.logits`)."""
    Pbar = np.asarray(T, dtype=np.float64).mean(axis=1)
    return gamma * np.linalg.solve(np.eye(Pbar.shape[0]) - gamma * Pbar, Pbar)


def inverse_bellman_d(ell: Any, T: Any, K0: Any, gamma: float, xp: Any = np) -> Any:
    """``D`` (M, S, A) of the inverse Bellman map for centred logits ``ell``:

    ``D = ell + k0 - gamma T (L + k0)`` with ``L = max_a ell`` and ``k0 = K0 L``; its rows sum
    to 0 and ``rho = 1/A + D/c`` is a reward whose optimal Q gives ``softmax(c Q) =
    softmax(ell)``.  ``xp`` is the array module (numpy, or jax.numpy inside a target).
    """
    L = ell.max(axis=2)
    k0 = xp.einsum("st,mt->ms", K0, L)
    return ell + k0[..., None] - gamma * xp.einsum("sat,mt->msa", T, L + k0)

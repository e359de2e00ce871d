"""The thesis's posterior in log-reward coordinates: a smooth chart for NUTS.

Each Dirichlet reward row is written through its Gamma construction (Ch. 4; docs/design.md
"Model"): ``G[m, s, a] ~ Gamma(alpha[s], 1)`` independently and ``rho[m, s, :] = G / sum_a
G``, so ``rho ~ Dirichlet(alpha[s] 1_A)`` exactly.  The sampled coordinates are

* ``L = log G`` (tasks x states x actions), with prior density ``exp(alpha L - e^L) /
  Gamma(alpha)`` -- smooth everywhere: a reward near the face ``rho = 0`` is a long
  exponential tail (rate alpha) in L, not the integrable spike ``rho^(alpha - 1)`` that
  stops a sampler in reward or policy-logit coordinates (:mod:`mergeirl.inference.thesis.logits`);
* ``log c`` per task, ``log alpha`` per state and ``log beta`` (priors of docs/design.md with
  their log-Jacobians).

The likelihood is ``sum N log softmax(c Q*(rho))`` with ``Q*`` the optimal Q of ``(T, rho,
gamma)`` (exact policy iteration, :func:`mergeirl.solve.solve_exact_batch`).  Its gradient
is exact wherever the greedy policy is unique:

    dL/dQ = G_Q = c (N - N_s pi),   dL/dc = sum (N - N_s pi) Q,
    dL/drho[s, a] = G_Q[s, a] + gamma u[s] 1{a = greedy(s)},   (I - gamma P_g)^T u = T^T G_Q,

(one sparse solve per task with the transposed LU factors that policy iteration has
just computed for the greedy policy; :func:`likelihood_kernel`), then through ``rho =
softmax(L)`` per row.  Nothing here is an approximation of the thesis's model: the target
is its posterior in other coordinates.  ``divide=True`` divides each task's
log-likelihood by its number of trajectories, as the thesis does.

References: Hoffman & Gelman (2014), NUTS; Devroye (1986), *Non-Uniform Random Variate
Generation*, IX.4 (Dirichlet from Gammas); Betancourt & Girolami (2015), *Hamiltonian
Monte Carlo for hierarchical models* (why the scale of a coordinate should not depend on
another).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numba as nb
import numpy as np
from scipy.linalg import solve_banded
from scipy.special import digamma, gammaln

from mergeirl.inference.nuts import Density
from mergeirl.inference.thesis.model import (
    bellman_k0,
    inverse_bellman_d,
    log_policy,
    log_softmax,
    smoothed_empirical,
)
from mergeirl.solve import (
    INIT_SWEEPS,
    MAX_PI_ITER,
    as_sparse,
    lu_solve_t,
    mean_factor,
    policy_iteration_kernel,
    solve_exact_batch,
)


@nb.njit(cache=True, nogil=True)
def likelihood_kernel(tk, rho, c, N, Ns, weight, gamma, lu_nnz, sweeps):  # type: ignore[no-untyped-def]
    """``(loglik, d/d rho, d/dc, ok)`` of :meth:`Target.likelihood`, compiled: per task,
    policy iteration (:func:`mergeirl.solve.policy_iteration_kernel`) leaves the LU factors
    of ``I - gamma P_g`` for the greedy policy g, and the adjoint ``(I - gamma P_g)^T u =
    T^T G_Q`` is one transposed solve with them.  ``ok`` is False where policy iteration did
    not converge."""
    M, S, A = rho.shape
    nxt, prob = tk[0], tk[1]
    K = nxt.shape[2]
    d_rho = np.empty((M, S, A))
    d_c = np.empty(M)
    lu_bar = np.empty(lu_nnz)
    mean_factor(tk, gamma, lu_bar)
    Q = np.empty((S, A))
    V = np.empty(S)
    cont = np.empty((S, A))
    lu = np.empty(lu_nnz)
    rhs = np.empty(S)
    pol = np.empty(S, dtype=np.int64)
    w = np.empty(S)
    u = np.empty(S)
    z = np.empty(A)
    loglik = 0.0
    for m in range(M):
        if policy_iteration_kernel(tk, rho[m], gamma, lu_bar, sweeps, Q, V, cont, lu, rhs,
                                   pol) < 0:
            return 0.0, d_rho, d_c, False
        cm = c[m]
        wm = weight[m]
        ll_m = 0.0
        dc_m = 0.0
        w[:] = 0.0
        for s in range(S):
            zmax = -np.inf
            for a in range(A):
                z[a] = cm * Q[s, a]
                if z[a] > zmax:
                    zmax = z[a]
            tot = 0.0
            for a in range(A):
                z[a] -= zmax
                tot += np.exp(z[a])
            lse = np.log(tot)
            for a in range(A):
                logpi = z[a] - lse
                r = wm * (N[m, s, a] - Ns[m, s] * np.exp(logpi))
                ll_m += N[m, s, a] * logpi
                dc_m += r * Q[s, a]
                g = cm * r
                d_rho[m, s, a] = g
                for k in range(K):  # w = T^T G_Q (padding slots carry probability 0)
                    w[nxt[s, a, k]] += prob[s, a, k] * g
        lu_solve_t(tk, lu, w, u)
        for s in range(S):
            d_rho[m, s, pol[s]] += gamma * u[s]
        loglik += wm * ll_m
        d_c[m] = dc_m
    return loglik, d_rho, d_c, True


@dataclass(frozen=True)
class Layout:
    """Where each block lives in the flat parameter vector."""

    M: int
    S: int
    A: int

    @property
    def size(self) -> int:
        return self.M * self.S * self.A + self.S + 1 + self.M

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
        """``(L (M, S, A), log_alpha (S,), log_beta, log_c (M,))`` of a flat vector."""
        n = self.M * self.S * self.A
        return (x[:n].reshape(self.M, self.S, self.A), x[n:n + self.S], float(x[n + self.S]),
                x[n + self.S + 1:])

    def join(self, L: np.ndarray, log_alpha: np.ndarray, log_beta: float,
             log_c: np.ndarray) -> np.ndarray:
        return np.concatenate([np.ravel(L), np.ravel(log_alpha), [log_beta], np.ravel(log_c)])


class Target:
    """Log posterior and its gradient over the flat log-reward coordinates (module doc)."""

    def __init__(self, N: np.ndarray, weight: np.ndarray, T: np.ndarray, gamma: float, *,
                 eta_alpha: float, eta_beta: float) -> None:
        self.N = np.asarray(N, dtype=np.float64)
        self.weight = np.asarray(weight, dtype=np.float64)
        M, S, A = self.N.shape
        self.layout = Layout(M, S, A)
        self.T = np.asarray(T, dtype=np.float64)
        self.T_flat = self.T.reshape(S * A, S)
        self.Ts = as_sparse(self.T)
        self.gamma = float(gamma)
        self.eta_alpha = float(eta_alpha)
        self.eta_beta = float(eta_beta)
        self.Ns = self.N.sum(axis=2, keepdims=True)
        self.band = max(1, self.Ts.bandwidth)  # T reaches only states this close

    # -- pieces -----------------------------------------------------------------------------
    def rewards(self, L: np.ndarray) -> np.ndarray:
        return np.exp(log_softmax(L))

    def solve(self, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Optimal Q (M, S, A) and greedy policy (M, S) of each task's reward."""
        _, Q, pol, _ = solve_exact_batch(self.Ts, rho, self.gamma)
        return Q, pol

    def policy(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(pi, c, rho)`` at a flat point: pi = softmax(c Q*(rho))."""
        L, _, _, log_c = self.layout.split(np.asarray(x, dtype=np.float64))
        rho = self.rewards(L)
        Q, _ = self.solve(rho)
        c = np.exp(log_c)
        return np.exp(log_policy(Q, c)), c, rho

    def banded(self, nxt: np.ndarray, prob: np.ndarray, transpose: bool) -> np.ndarray:
        """``I - gamma P`` (or its transpose) in :func:`scipy.linalg.solve_banded`'s layout,
        for ``P[s, nxt[s, ...]] += prob[s, ...]`` (next states and probabilities per state,
        any trailing shape: one action's ``(S, width)`` or every action's, weighted)."""
        S, b = self.layout.S, self.band
        rows = np.arange(S).reshape((S,) + (1,) * (nxt.ndim - 1))
        # (I - gamma P)[i, j] sits at ab[b + i - j, j]; the padding slots of SparseT carry
        # (s, 0.0) and add nothing.
        flat = (b + nxt - rows) * S + rows if transpose else (b + rows - nxt) * S + nxt
        ab = np.bincount(flat.ravel(), weights=-self.gamma * prob.ravel(),
                         minlength=(2 * b + 1) * S).reshape(2 * b + 1, S)
        ab[b] += 1.0
        return ab

    def adjoint(self, pol: np.ndarray, w: np.ndarray) -> np.ndarray:
        """u with ``(I - gamma P_pol)^T u = w`` (banded solve; the plain reference of what
        :func:`likelihood_kernel` does with policy iteration's factors)."""
        rows = np.arange(self.layout.S)
        ab = self.banded(self.Ts.nxt[rows, pol], self.Ts.prob[rows, pol], transpose=True)
        return solve_banded((self.band, self.band), ab, w, check_finite=False)

    # -- the density ------------------------------------------------------------------------
    def likelihood(self, rho: np.ndarray, c: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """``(log-likelihood, d/d rho (M, S, A), d/dc (M,))`` of rewards ``rho`` and ``c``
        (module doc): the only place the Bellman equation enters the density (compiled,
        :func:`likelihood_kernel`; :meth:`likelihood_reference` is the same in numpy)."""
        loglik, d_rho, d_c, ok = likelihood_kernel(
            self.Ts.kernel_args(), np.ascontiguousarray(rho, dtype=np.float64),
            np.ascontiguousarray(c, dtype=np.float64), self.N, self.Ns[..., 0], self.weight,
            self.gamma, self.Ts.lu_nnz, INIT_SWEEPS)
        if not ok:
            raise RuntimeError(f"policy iteration did not converge in {MAX_PI_ITER} evaluations")
        return float(loglik), d_rho, d_c

    def likelihood_reference(self, rho: np.ndarray, c: np.ndarray
                             ) -> tuple[float, np.ndarray, np.ndarray]:
        """:meth:`likelihood` in plain numpy (dense ``T^T G_Q``, a banded adjoint solve): the
        reference the compiled kernel is tested against."""
        Q, pol = self.solve(rho)
        logpi = log_policy(Q, c)
        resid = self.weight[:, None, None] * (self.N - self.Ns * np.exp(logpi))
        loglik = float(np.sum(self.weight * np.sum(self.N * logpi, axis=(1, 2))))
        GQ = c[:, None, None] * resid
        d_rho = GQ.copy()
        S = self.layout.S
        for m in range(self.layout.M):
            w = GQ[m].reshape(-1) @ self.T_flat  # T^T G_Q
            d_rho[m, np.arange(S), pol[m]] += self.gamma * self.adjoint(pol[m], w)
        return loglik, d_rho, np.sum(resid * Q, axis=(1, 2))

    def value_and_grad(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """``(log posterior, gradient)`` at a flat point, up to a constant; ``-inf`` off support."""
        x = np.asarray(x, dtype=np.float64)
        lay = self.layout
        if not np.all(np.isfinite(x)):
            return -np.inf, np.zeros(lay.size)
        L, log_alpha, log_beta, log_c = lay.split(x)
        with np.errstate(over="ignore", under="ignore", invalid="ignore"):
            alpha, beta, c = np.exp(log_alpha), np.exp(log_beta), np.exp(log_c)
            eL = np.exp(L)
            rho = self.rewards(L)
        if not (np.all(np.isfinite(rho)) and np.all(np.isfinite(eL)) and np.all(np.isfinite(c))
                and np.all(alpha > 0) and np.isfinite(beta)):
            return -np.inf, np.zeros(lay.size)
        loglik, d_rho, d_c = self.likelihood(rho, c)
        d_L = rho * (d_rho - np.sum(rho * d_rho, axis=2, keepdims=True))
        a = alpha[None, :, None]
        prior_L = float(np.sum(a * L - eL - gammaln(a)))
        d_L += a - eL
        d_log_alpha = (alpha * np.sum(L - digamma(a), axis=(0, 2))
                       + 1.0 - self.eta_alpha * alpha)
        prior_c = float(np.sum(log_beta - beta * c + log_c))
        d_log_c = d_c * c - beta * c + 1.0
        hyper = (float(np.sum(np.log(self.eta_alpha) - self.eta_alpha * alpha + log_alpha))
                 + np.log(self.eta_beta) - self.eta_beta * beta + log_beta)
        d_log_beta = lay.M - beta * float(np.sum(c)) + 1.0 - self.eta_beta * beta
        lp = loglik + prior_L + prior_c + hyper
        grad = lay.join(d_L, d_log_alpha, d_log_beta, d_log_c)
        if not (np.isfinite(lp) and np.all(np.isfinite(grad))):
            return -np.inf, np.zeros(lay.size)
        return float(lp), grad

    # -- a start ----------------------------------------------------------------------------
    def start(self, rng: np.random.Generator, *, jitter: float = 0.1, alpha0: float = 0.1,
              c_factor: float = 1.05, floor: float = 1e-8) -> np.ndarray:
        """A start near the smoothed empirical policy: its rewards through the inverse
        Bellman map (:func:`~mergeirl.inference.thesis.model.inverse_bellman_d`) at ``c =
        c_factor c_min``, clipped at ``floor`` where ``c_factor < 1`` makes them negative, as
        log-Gammas with seeded jitter on L."""
        lay = self.layout
        ell = np.log(smoothed_empirical(self.N))
        ell -= ell.mean(axis=2, keepdims=True)
        D = inverse_bellman_d(ell, self.T, bellman_k0(self.T, self.gamma), self.gamma)
        c = -lay.A * D.min(axis=(1, 2)) * c_factor
        rho = np.maximum(1.0 / lay.A + D / c[:, None, None], floor)
        rho /= rho.sum(axis=2, keepdims=True)
        L = np.log(rho) + jitter * rng.normal(size=rho.shape)
        return lay.join(L, np.full(lay.S, np.log(alpha0)), float(np.log(0.2)), np.log(c))


def numpyro_potential(target: Target):  # type: ignore[no-untyped-def]
    """The potential ``-log posterior`` of ``{"x": flat}`` for numpyro, with its exact gradient
    from :meth:`Target.value_and_grad` (a host callback; NUTS sees a smooth JAX function)."""
    import jax
    import jax.numpy as jnp

    n = target.layout.size
    shapes = (jax.ShapeDtypeStruct((), jnp.float64), jax.ShapeDtypeStruct((n,), jnp.float64))

    def host(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lp, g = target.value_and_grad(np.asarray(x))
        return np.asarray(-lp, dtype=np.float64), np.asarray(-g, dtype=np.float64)

    @jax.custom_vjp
    def potential_x(x):  # type: ignore[no-untyped-def]
        return jax.pure_callback(host, shapes, x)[0]

    def fwd(x):  # type: ignore[no-untyped-def]
        v, g = jax.pure_callback(host, shapes, x)
        return v, g

    def bwd(g, ct):  # type: ignore[no-untyped-def]
        return (ct * g,)

    potential_x.defvjp(fwd, bwd)
    return lambda params: potential_x(params["x"])


def build(data: dict[str, Any], options: Any) -> Density:
    """The log-reward chart's :class:`~mergeirl.inference.nuts.Density` over ``data`` (from
    :func:`mergeirl.inference.thesis.mcmc.prepare`); ``options`` an
    :class:`~mergeirl.inference.options.MCMCOptions`."""
    target = Target(data["N"], data["weight"], data["T"], float(data["gamma"]),
                    eta_alpha=float(data["eta_alpha"]), eta_beta=float(data["eta_beta"]))
    lay = target.layout

    def init(rng: np.random.Generator) -> dict[str, Any]:
        return {"x": target.start(rng, jitter=options.init_jitter,
                                  c_factor=options.init_c_factor)}

    def derive(samples: dict[str, Any]) -> dict[str, np.ndarray]:
        pis, cs, rhos, log_alpha, log_beta = [], [], [], [], []
        for x in np.asarray(samples["x"]):
            pi, c, rho = target.policy(x)
            _, la, lb, _ = lay.split(x)
            pis.append(pi)
            cs.append(c)
            rhos.append(rho)
            log_alpha.append(la)
            log_beta.append(lb)
        return {"policy": np.stack(pis), "reward": np.stack(rhos), "c": np.stack(cs),
                "beta": np.exp(np.asarray(log_beta)), "alpha": np.exp(np.stack(log_alpha))}

    return Density(potential=numpyro_potential(target), init=init, derive=derive,
                   scale_names=("c", "beta"))

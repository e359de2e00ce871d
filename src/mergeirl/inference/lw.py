"""Likelihood weighting for the multitask IRL model (thesis Figs 4.4-4.6), streamed.

Fig 4.4 keeps all K samples (500,000 x 3 x 154 x 7 floats, about 13 GB) and normalises the
weights at the end.  Here the K samples are cut into fixed blocks of ``block_size``; block b
draws its randomness from ``numpy.random.SeedSequence(seed, spawn_key=(b,))`` (the b-th child
of ``SeedSequence(seed).spawn``) and returns sufficient statistics with its own log-sum-exp
shift: the largest log weight, ``sum exp(lw - max)`` and its square, the weighted sums of
rho, rho^2, pi, c, c^2, beta, alpha, and its few heaviest samples.  Blocks are folded into
the running total strictly in block order, so memory does not grow with K and the numbers
are bit-identical whatever the batch size, thread count or Dask cluster.

One sample (Fig 4.5, WeightedMCSample), drawn in a compiled kernel:
beta ~ Exp(eta_beta); alpha[s] ~ Exp(eta_alpha); per task c_m ~ Exp(beta) and
rho_m[s, :] ~ Dir(alpha[s] 1) (gammas in log space: exact for tiny alpha); Q_m exact by
policy iteration (:mod:`mergeirl.solve`; the thesis's value iteration agrees within its
eps); log w = sum_m sum_{s,a} N_m[s,a] log softmax(c_m Q_m)(a|s) / n_traj_m (the division is
Fig 4.5's, optional).  With the ``data`` proposal (:mod:`.proposals`, the thesis's Ch. 5
"implicit sampling") the replaced parts add ``log p - log q`` to log w.  With the prior
proposal the tasks are evaluated lazily, the most informative first: a sample whose partial
log weight is already 750 below the block's running maximum (and below its lightest kept
sample) has weight exactly 0.0 in double precision whatever its other tasks give
(log-likelihoods are <= 0), so they are not solved; every number is the same as with
``lazy=False`` (tests/test_lw.py).

Outputs (Fig 4.4): the weighted means of rho_m and c_m, the thesis's policy
``softmax(mean c_m Q(mean rho_m))``, and the posterior mean policy E[pi_m]; diagnostics:
Kish's effective sample size ``(sum w)^2 / sum w^2``, the largest normalised weight, the
log marginal likelihood estimate ``log mean w`` and the heaviest samples.
"""

from __future__ import annotations

import functools
import math
import signal
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numba as nb
import numpy as np

from mergeirl.errors import InputError
from mergeirl.inference import checkpoint as ckpt
from mergeirl.inference.backends import available_cores, backend_name, map_blocks
from mergeirl.inference.proposals import PROPOSALS, Proposal, make_proposal
from mergeirl.mdp import MDP
from mergeirl.model import TINY, Prior, log_c_free_policy
from mergeirl.solve import (
    INIT_SWEEPS,
    SparseT,
    mean_factor,
    policy_iteration_kernel,
    q_exact_batch,
    softmax_policy,
)

KERNEL_VERSION = 1  # bump when the kernel's numbers change (invalidates checkpoints)
DEFAULT_BLOCK = 1024
DEFAULT_TOP = 5
ESS_WARN = 10.0  # warn when the effective sample size is below this
CHECKPOINT_NAME = "lw_checkpoint.npz"
CHECKPOINT_EVERY = 10.0  # seconds between periodic checkpoints
C2_CAP = 1e300  # c^2 is capped in the second moment so that it stays finite
LAZY_GAP = 750.0  # exp(-750) is 0.0 in double precision (the smallest subnormal is e^-744.4)


class LowESSWarning(UserWarning):
    """The effective sample size is so small that the posterior means rest on a few samples."""


# --------------------------------------------------------------------------------------------
# compiled kernel


@nb.njit(cache=True, nogil=True)
def _gamma_mt(rng, d, cc):  # type: ignore[no-untyped-def]
    """Gamma(d + 1/3, 1) with ``cc = 1 / sqrt(9 d)``: Marsaglia & Tsang (2000), shape >= 1."""
    while True:
        x = rng.standard_normal()
        v = 1.0 + cc * x
        if v <= 0.0:
            continue
        v = v * v * v
        u = rng.random()
        x2 = x * x
        if u < 1.0 - 0.0331 * x2 * x2:
            return d * v
        if math.log(u) < 0.5 * x2 + d * (1.0 - v + math.log(v)):
            return d * v


@nb.njit(cache=True, nogil=True)
def _gamma_ge1(rng, a):  # type: ignore[no-untyped-def]
    """Gamma(a, 1) for a >= 1."""
    d = a - 1.0 / 3.0
    return _gamma_mt(rng, d, 1.0 / math.sqrt(9.0 * d))


@nb.njit(cache=True, nogil=True)
def _dirichlet_sym(rng, alpha, rho, tbuf):  # type: ignore[no-untyped-def]
    """rho ~ Dir(alpha 1) (the prior's rows), in log space as :func:`_dirichlet_row`.

    The Marsaglia-Tsang constants are shared by the row's components (one shape); ``tbuf``
    (A,) is workspace.
    """
    A = rho.shape[0]
    boost = alpha < 1.0
    d = (alpha + 1.0 if boost else alpha) - 1.0 / 3.0
    cc = 1.0 / math.sqrt(9.0 * d)
    inv = 1.0 / alpha
    tmin = np.inf
    for j in range(A):
        g = _gamma_mt(rng, d, cc)
        t = rng.standard_exponential() * inv if boost else 0.0
        rho[j] = g
        tbuf[j] = t
        if t < tmin:
            tmin = t
    tot = 0.0
    for j in range(A):
        x = rho[j] * math.exp(tmin - tbuf[j])
        rho[j] = x
        tot += x
    inv_tot = 1.0 / tot
    for j in range(A):
        rho[j] *= inv_tot


@nb.njit(cache=True, nogil=True)
def _gamma(rng, a):  # type: ignore[no-untyped-def]
    """Gamma(a, 1) for any a > 0 (boost a < 1: G(a) = G(a + 1) U^(1/a))."""
    if a >= 1.0:
        return _gamma_ge1(rng, a)
    return _gamma_ge1(rng, a + 1.0) * math.exp(-rng.standard_exponential() / a)


@nb.njit(cache=True, nogil=True)
def _dirichlet_row(rng, alpha, mult, add, rho, logrho, need_log):  # type: ignore[no-untyped-def]
    """rho ~ Dir(alpha mult + add) in log space: G(a) = G(a + 1) exp(-E / a) for a < 1.

    ``rho`` is normalised without a log: rho_j = G_j exp(-(t_j - min t)) / sum, so nothing
    underflows to NaN; ``logrho`` (exact) is filled when ``need_log``.
    """
    A = rho.shape[0]
    tmin = np.inf
    for j in range(A):
        a = alpha * mult[j] + add[j]
        if a >= 1.0:
            g = _gamma_ge1(rng, a)
            t = 0.0
        else:
            g = _gamma_ge1(rng, a + 1.0)
            t = rng.standard_exponential() / a
        rho[j] = g
        logrho[j] = t
        if t < tmin:
            tmin = t
    tot = 0.0
    for j in range(A):
        x = rho[j] * math.exp(tmin - logrho[j])
        if need_log:
            logrho[j] = math.log(rho[j]) - (logrho[j] - tmin)
        rho[j] = x
        tot += x
    for j in range(A):
        rho[j] /= tot
    if need_log:
        lt = math.log(tot)
        for j in range(A):
            logrho[j] -= lt


@nb.njit(cache=True, nogil=True)
def _log_dirichlet(alpha, mult, add, logrho):  # type: ignore[no-untyped-def]
    """log Dir(x; alpha mult + add) from log x."""
    tot = 0.0
    out = 0.0
    for j in range(logrho.shape[0]):
        a = alpha * mult[j] + add[j]
        tot += a
        out += (a - 1.0) * logrho[j] - math.lgamma(a)
    return out + math.lgamma(tot)


@nb.njit(cache=True, nogil=True)
def _logaddexp(x, y):  # type: ignore[no-untyped-def]
    if x == -np.inf:
        return y
    if y == -np.inf:
        return x
    m = max(x, y)
    return m + math.log(math.exp(x - m) + math.exp(y - m))


@nb.njit(cache=True, nogil=True)
def _c_laplace(Q, m, obs_ptr, obs_s, obs_a, obs_w, ost_ptr, ost_s, ost_w, c_lo, c_hi):  # type: ignore[no-untyped-def]
    """Maximiser c^ of the task's log-likelihood in c given Q, and minus its curvature there.

    f(c) = sum_e w_e c Q[s_e, a_e] - sum_s W_s log sum_a exp(c Q[s, a]) is concave in c;
    Newton's method from c = 1, kept inside [c_lo, c_hi].
    """
    A = Q.shape[1]
    g0 = 0.0
    for e in range(obs_ptr[m], obs_ptr[m + 1]):
        g0 += obs_w[e] * Q[obs_s[e], obs_a[e]]
    c = 1.0
    h = 0.0
    for _ in range(50):
        g = g0
        h = 0.0
        for t in range(ost_ptr[m], ost_ptr[m + 1]):
            s = ost_s[t]
            zmax = -np.inf
            for a in range(A):
                zmax = max(zmax, c * Q[s, a])
            z0 = 0.0
            z1 = 0.0
            z2 = 0.0
            for a in range(A):
                ez = math.exp(c * Q[s, a] - zmax)
                z0 += ez
                z1 += ez * Q[s, a]
                z2 += ez * Q[s, a] * Q[s, a]
            mean = z1 / z0
            var = max(z2 / z0 - mean * mean, 0.0)
            g -= ost_w[t] * mean
            h += ost_w[t] * var
        if h <= 0.0:
            return c, 0.0
        step = g / h
        c_new = c + step
        if c_new <= c_lo:
            c_new = max(0.5 * c, c_lo)
        elif c_new >= c_hi:
            c_new = min(2.0 * c, c_hi)
        if abs(c_new - c) <= 1e-8 * c:
            c = c_new
            break
        c = c_new
    return c, h


@nb.njit(cache=True, nogil=True)
def _log_gamma_pdf(x, k, theta):  # type: ignore[no-untyped-def]
    return -math.lgamma(k) - k * math.log(theta) + (k - 1.0) * math.log(x) - x / theta


@nb.njit(cache=True, nogil=True)
def _task_loglik(Q, cont, cm, pi_m, lnorm, m, obs_ptr, obs_s, obs_a, obs_w, c_free):  # type: ignore[no-untyped-def]
    """Task m's policy into ``pi_m`` and its (weighted) log-likelihood of the observations.

    Eq 4.2: softmax(c Q), shifted by the row maximum; ``c_free``: Eq 5.2, pi proportional to
    ``cont = sum_s' T V*``.
    """
    S, A = Q.shape
    ll = 0.0
    if c_free:
        for s in range(S):
            tot = 0.0
            for a in range(A):
                tot += cont[s, a]
            for a in range(A):
                pi_m[s, a] = cont[s, a] / tot
            lnorm[s] = math.log(tot)
        for e in range(obs_ptr[m], obs_ptr[m + 1]):
            ll += obs_w[e] * (math.log(cont[obs_s[e], obs_a[e]]) - lnorm[obs_s[e]])
        return ll
    for s in range(S):
        zmax = -np.inf
        for a in range(A):
            z = cm * Q[s, a]
            if z > zmax:
                zmax = z
        tot = 0.0
        for a in range(A):
            ez = math.exp(cm * Q[s, a] - zmax)
            pi_m[s, a] = ez
            tot += ez
        inv = 1.0 / tot
        for a in range(A):
            pi_m[s, a] *= inv
        lnorm[s] = zmax + math.log(tot)
    for e in range(obs_ptr[m], obs_ptr[m + 1]):
        ll += obs_w[e] * (cm * Q[obs_s[e], obs_a[e]] - lnorm[obs_s[e]])
    return ll


@nb.njit(cache=True, nogil=True)
def _lw_block(rng, n, start, eta_alpha, eta_beta, gamma, tk, lu_nnz, obs_ptr, obs_s, obs_a,
              obs_w, ost_ptr, ost_s, ost_w, use_data, mult, add, has_rows, row_mix, c_cond,
              c_mix, c_infl, c_free, top_k, order, lazy):  # type: ignore[no-untyped-def]
    """Draw ``n`` samples (global indices start..start+n-1) and return their statistics."""
    M, S, A = mult.shape
    mx = -np.inf
    s1 = 0.0
    s2 = 0.0
    n_bad = 0
    n_lazy = 0
    w_rho = np.zeros((M, S, A))
    w_rho2 = np.zeros((M, S, A))
    w_pi = np.zeros((M, S, A))
    w_c = np.zeros(M)
    w_c2 = np.zeros(M)
    w_beta = 0.0
    w_alpha = np.zeros(S)
    top_lw = np.full(top_k, -np.inf)
    top_idx = np.full(top_k, -1, dtype=np.int64)
    top_c = np.zeros((top_k, M))
    top_beta = np.zeros(top_k)
    top_alpha = np.zeros((top_k, S))
    top_rho = np.zeros((top_k, M, S, A))

    alpha = np.empty(S)
    c = np.empty(M)
    rho = np.empty((M, S, A))
    pi = np.empty((M, S, A))
    logrho = np.empty(A)
    ones = np.ones(A)
    zeros = np.zeros(A)
    Q = np.empty((S, A))
    V = np.empty(S)
    cont = np.empty((S, A))
    lu = np.empty(lu_nnz)
    rhs = np.empty(S)
    pol = np.empty(S, dtype=np.int64)
    lnorm = np.empty(S)
    lu_bar = np.empty(lu_nnz)
    mean_factor(tk, gamma, lu_bar)
    log_rmix = math.log(row_mix) if row_mix > 0.0 else -np.inf
    log_1rmix = math.log1p(-row_mix) if row_mix < 1.0 else -np.inf
    log_cmix = math.log(c_mix) if c_mix > 0.0 else -np.inf
    log_1cmix = math.log1p(-c_mix) if c_mix < 1.0 else -np.inf

    for i in range(n):
        beta = max(rng.standard_exponential() / eta_beta, TINY)
        for s in range(S):
            alpha[s] = max(rng.standard_exponential() / eta_alpha, TINY)
        lw = 0.0
        if not use_data:
            # Draw every task first (the stream is the same whatever is evaluated), then
            # evaluate the tasks, most informative first.  Lazy evaluation: once the partial
            # log weight is 750 below the block's running maximum and below its lightest
            # top sample, the rest can only lower it (log-likelihoods are <= 0), so its
            # weight exp(lw - max) is exactly 0.0 in double precision and it can enter no
            # statistic: the remaining tasks are not solved.  The numbers are bit-identical.
            for m in range(M):
                for s in range(S):
                    _dirichlet_sym(rng, alpha[s], rho[m, s], logrho)
                c[m] = rng.standard_exponential() / beta
            skipped = False
            for t in range(M):
                m = order[t]
                policy_iteration_kernel(tk, rho[m], gamma, lu_bar, INIT_SWEEPS, Q, V, cont, lu,
                                        rhs, pol)
                lw += _task_loglik(Q, cont, c[m], pi[m], lnorm, m, obs_ptr, obs_s, obs_a, obs_w,
                                   c_free)
                if lazy and t < M - 1 and lw < mx - LAZY_GAP:
                    top_min = top_lw[0]
                    for q in range(1, top_k):
                        top_min = min(top_min, top_lw[q])
                    if lw < top_min:
                        skipped = True
                        break
            if skipped:
                n_lazy += 1
                continue
        for m in range(M if use_data else 0):
            for s in range(S):
                if has_rows[m, s]:
                    from_prior = row_mix > 0.0 and rng.random() < row_mix
                    if from_prior:
                        _dirichlet_row(rng, alpha[s], ones, zeros, rho[m, s], logrho, True)
                    else:
                        _dirichlet_row(rng, alpha[s], mult[m, s], add[m, s], rho[m, s], logrho,
                                       True)
                    lp = _log_dirichlet(alpha[s], ones, zeros, logrho)
                    lq = _log_dirichlet(alpha[s], mult[m, s], add[m, s], logrho)
                    if row_mix > 0.0:
                        lq = _logaddexp(log_rmix + lp, log_1rmix + lq)
                    lw += lp - lq
                else:
                    _dirichlet_sym(rng, alpha[s], rho[m, s], logrho)
            policy_iteration_kernel(tk, rho[m], gamma, lu_bar, INIT_SWEEPS, Q, V, cont, lu, rhs,
                                    pol)
            if c_cond and ost_ptr[m + 1] > ost_ptr[m]:
                chat, h = _c_laplace(Q, m, obs_ptr, obs_s, obs_a, obs_w, ost_ptr, ost_s, ost_w,
                                     1e-3, 1e4)
            else:
                chat, h = 1.0, 0.0
            if h > 0.0:
                k = max(chat * chat * h / c_infl, 1.0)
                th = chat / k
                if rng.random() < c_mix:
                    cm = rng.standard_exponential() / beta
                else:
                    cm = _gamma(rng, k) * th
                cm = max(cm, TINY)
                lp = math.log(beta) - beta * cm
                lq = _logaddexp(log_cmix + lp, log_1cmix + _log_gamma_pdf(cm, k, th))
                lw += lp - lq
            else:
                cm = rng.standard_exponential() / beta
            c[m] = cm
            lw += _task_loglik(Q, cont, cm, pi[m], lnorm, m, obs_ptr, obs_s, obs_a, obs_w, c_free)

        if not math.isfinite(lw):
            n_bad += 1
            continue
        if lw > mx:  # new running maximum: rescale what has been summed
            if s1 > 0.0:
                f = math.exp(mx - lw)
                s1 *= f
                s2 *= f * f
                w_beta *= f
                w_rho *= f
                w_rho2 *= f
                w_pi *= f
                w_c *= f
                w_c2 *= f
                w_alpha *= f
            mx = lw
        e = math.exp(lw - mx)
        s1 += e
        s2 += e * e
        w_beta += e * beta
        for s in range(S):
            w_alpha[s] += e * alpha[s]
        for m in range(M):
            w_c[m] += e * c[m]
            w_c2[m] += e * min(c[m] * c[m], C2_CAP)
            for s in range(S):
                for a in range(A):
                    r = rho[m, s, a]
                    w_rho[m, s, a] += e * r
                    w_rho2[m, s, a] += e * r * r
                    w_pi[m, s, a] += e * pi[m, s, a]
        if top_k > 0:
            p = 0
            for t in range(1, top_k):
                if top_lw[t] < top_lw[p]:
                    p = t
            if lw > top_lw[p]:
                top_lw[p] = lw
                top_idx[p] = start + i
                top_beta[p] = beta
                top_c[p] = c
                top_alpha[p] = alpha
                top_rho[p] = rho
    return (mx, s1, s2, n_bad, n_lazy, w_rho, w_rho2, w_pi, w_c, w_c2, w_beta, w_alpha, top_lw,
            top_idx, top_c, top_beta, top_alpha, top_rho)


# --------------------------------------------------------------------------------------------
# sufficient statistics and their fold


@dataclass
class Stats:
    """Sufficient statistics of a set of samples, sums relative to ``exp(max_lw)``."""

    n: int
    n_bad: int
    n_lazy: int
    max_lw: float
    s1: float
    s2: float
    w_rho: np.ndarray
    w_rho2: np.ndarray
    w_pi: np.ndarray
    w_c: np.ndarray
    w_c2: np.ndarray
    w_beta: float
    w_alpha: np.ndarray
    top_lw: np.ndarray
    top_idx: np.ndarray
    top_c: np.ndarray
    top_beta: np.ndarray
    top_alpha: np.ndarray
    top_rho: np.ndarray

    SCALARS = ("n", "n_bad", "n_lazy", "max_lw", "s1", "s2", "w_beta")

    @classmethod
    def empty(cls, M: int, S: int, A: int, top_k: int) -> Stats:
        z = np.zeros
        return cls(0, 0, 0, -np.inf, 0.0, 0.0, z((M, S, A)), z((M, S, A)), z((M, S, A)), z(M),
                   z(M), 0.0, z(S), np.full(top_k, -np.inf), np.full(top_k, -1, np.int64),
                   z((top_k, M)), z(top_k), z((top_k, S)), z((top_k, M, S, A)))

    def to_state(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.__dict__.items()}

    @classmethod
    def from_state(cls, state: dict[str, np.ndarray]) -> Stats:
        kw: dict[str, Any] = {}
        for k in cls.__dataclass_fields__:
            v = np.array(state[k])
            if k in ("n", "n_bad", "n_lazy"):
                kw[k] = int(v)
            elif k in cls.SCALARS:
                kw[k] = float(v)
            else:
                kw[k] = v
        return cls(**kw)


def _sort_top(lw: np.ndarray, idx: np.ndarray, k: int) -> np.ndarray:
    """Positions of the k heaviest, by weight then by sample index (empty slots last)."""
    key_idx = np.where(idx < 0, np.iinfo(np.int64).max, idx)
    order = np.lexsort((key_idx, -lw))
    return order[:k]


def fold(a: Stats, b: Stats) -> Stats:
    """The statistics of the union of two disjoint sets of samples (a first, then b)."""
    m = max(a.max_lw, b.max_lw)
    fa = math.exp(a.max_lw - m) if a.s1 > 0 else 0.0
    fb = math.exp(b.max_lw - m) if b.s1 > 0 else 0.0
    k = a.top_lw.size
    lw = np.concatenate([a.top_lw, b.top_lw])
    idx = np.concatenate([a.top_idx, b.top_idx])
    sel = _sort_top(lw, idx, k)

    def top(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.concatenate([x, y])[sel]

    return Stats(
        n=a.n + b.n, n_bad=a.n_bad + b.n_bad, n_lazy=a.n_lazy + b.n_lazy, max_lw=m if (a.s1 > 0 or b.s1 > 0) else -np.inf,
        s1=fa * a.s1 + fb * b.s1, s2=fa * fa * a.s2 + fb * fb * b.s2,
        w_rho=fa * a.w_rho + fb * b.w_rho, w_rho2=fa * a.w_rho2 + fb * b.w_rho2,
        w_pi=fa * a.w_pi + fb * b.w_pi, w_c=fa * a.w_c + fb * b.w_c,
        w_c2=fa * a.w_c2 + fb * b.w_c2, w_beta=fa * a.w_beta + fb * b.w_beta,
        w_alpha=fa * a.w_alpha + fb * b.w_alpha, top_lw=lw[sel], top_idx=idx[sel],
        top_c=top(a.top_c, b.top_c), top_beta=top(a.top_beta, b.top_beta),
        top_alpha=top(a.top_alpha, b.top_alpha), top_rho=top(a.top_rho, b.top_rho))


# --------------------------------------------------------------------------------------------
# one block, as a picklable job


@dataclass(frozen=True)
class Job:
    """Everything a block needs (picklable: plain values and numpy arrays)."""

    seed: int
    samples: int
    block_size: int
    top_k: int
    prior: Prior
    tk: tuple[np.ndarray, ...]
    lu_nnz: int
    obs_ptr: np.ndarray
    obs_s: np.ndarray
    obs_a: np.ndarray
    obs_w: np.ndarray
    ost_ptr: np.ndarray
    ost_s: np.ndarray
    ost_w: np.ndarray
    proposal: Proposal
    c_free: bool
    order: np.ndarray  # task evaluation order (prior proposal): most informative first
    lazy: bool = True  # skip the solves of samples whose weight is already exactly 0

    @property
    def n_blocks(self) -> int:
        return -(-self.samples // self.block_size)

    def block_range(self, b: int) -> tuple[int, int]:
        lo = b * self.block_size
        return lo, min(lo + self.block_size, self.samples)


def block_rng(seed: int, b: int) -> np.random.Generator:
    """Block b's generator: PCG64 of ``SeedSequence(seed, spawn_key=(b,))`` (= spawn()[b])."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(b,))))


def run_block(job: Job, b: int) -> Stats:
    """The statistics of block b (depends only on the job and b)."""
    lo, hi = job.block_range(b)
    p = job.proposal
    out = _lw_block(block_rng(job.seed, b), hi - lo, lo, job.prior.eta_alpha, job.prior.eta_beta,
                    job.prior.gamma, job.tk, job.lu_nnz, job.obs_ptr, job.obs_s, job.obs_a,
                    job.obs_w, job.ost_ptr, job.ost_s, job.ost_w, not p.is_prior, p.mult, p.add,
                    p.has_rows, p.row_mix, p.c_cond, p.c_mix, p.c_infl, job.c_free, job.top_k,
                    job.order, job.lazy)
    (mx, s1, s2, n_bad, n_lazy, w_rho, w_rho2, w_pi, w_c, w_c2, w_beta, w_alpha, top_lw, top_idx,
     top_c, top_beta, top_alpha, top_rho) = out
    sel = _sort_top(top_lw, top_idx, job.top_k)
    return Stats(n=hi - lo, n_bad=int(n_bad), n_lazy=int(n_lazy), max_lw=float(mx), s1=float(s1), s2=float(s2),
                 w_rho=w_rho, w_rho2=w_rho2, w_pi=w_pi, w_c=w_c, w_c2=w_c2, w_beta=float(w_beta),
                 w_alpha=w_alpha, top_lw=top_lw[sel], top_idx=top_idx[sel], top_c=top_c[sel],
                 top_beta=top_beta[sel], top_alpha=top_alpha[sel], top_rho=top_rho[sel])


def run_batch(i: int, *, job: Job, first: int, per: int) -> list[Stats]:
    """Blocks ``first + i per, ...`` (at most ``per``, not past the last block), in order."""
    lo = first + i * per
    return [run_block(job, b) for b in range(lo, min(lo + per, job.n_blocks))]


# --------------------------------------------------------------------------------------------
# result


@dataclass(frozen=True)
class LWResult:
    """Posterior summaries (tasks x states x actions unless noted) and diagnostics."""

    reward_mean: np.ndarray
    reward_sd: np.ndarray
    c_mean: np.ndarray  # (M,)
    c_sd: np.ndarray  # (M,)
    beta_mean: float
    alpha_mean: np.ndarray  # (S,)
    policy: np.ndarray  # softmax(mean c Q(mean reward)) (Fig 4.4), or Eq 5.2 when c_free
    policy_mean: np.ndarray  # E[pi]
    q_of_mean: np.ndarray  # Q(mean reward)
    ess: float
    max_weight: float
    log_evidence: float
    top: dict[str, np.ndarray]  # heaviest samples: log_weight, index, c, beta, alpha, reward
    samples: int
    seed: int
    proposal: dict[str, Any]
    divide: bool
    c_free: bool
    block_size: int
    prior: Prior
    n_nonfinite: int
    n_lazy: int  # samples whose remaining tasks were not solved (weight exactly 0)
    seconds: float
    samples_per_second: float
    resumed_from_block: int
    backend: str
    warning: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "method": "lw",
            "samples": int(self.samples),
            "seed": int(self.seed),
            "ess": float(self.ess),
            "max_weight": float(self.max_weight),
            "log_evidence": float(self.log_evidence),
            "seconds": float(self.seconds),
            "samples_per_second": float(self.samples_per_second),
            "proposal": self.proposal["kind"],
            "proposal_options": self.proposal,
            "divide": bool(self.divide),
            "c_free": bool(self.c_free),
            "block_size": int(self.block_size),
            "prior": self.prior.to_dict(),
            "c_mean": self.c_mean.tolist(),
            "beta_mean": float(self.beta_mean),
            "n_nonfinite": int(self.n_nonfinite),
            "n_lazy": int(self.n_lazy),
            "resumed_from_block": int(self.resumed_from_block),
            "backend": self.backend,
            "top_log_weights": self.top["log_weight"].tolist(),
            "top_indices": self.top["index"].tolist(),
            "options": {"samples": int(self.samples), "seed": int(self.seed),
                        "proposal": self.proposal["kind"], "divide": bool(self.divide),
                        "c_free": bool(self.c_free), "block_size": int(self.block_size),
                        "eta_alpha": self.prior.eta_alpha, "eta_beta": self.prior.eta_beta},
            **self.extra,
        }
        if self.warning:
            out["warning"] = self.warning
        return out


def _finish(st: Stats, T: SparseT, prior: Prior, c_free: bool) -> dict[str, Any]:
    if st.s1 <= 0.0:
        raise RuntimeError("likelihood weighting: no sample has a finite weight")
    s1 = st.s1
    keep = st.top_idx >= 0  # fewer samples than top_k leave empty slots
    reward_mean = st.w_rho / s1
    c_mean = st.w_c / s1
    Q = q_exact_batch(T, reward_mean, prior.gamma)
    if c_free:
        policy = np.exp(log_c_free_policy(Q, reward_mean, prior.gamma))
    else:
        policy = softmax_policy(Q, c_mean)
    return {
        "reward_mean": reward_mean,
        "reward_sd": np.sqrt(np.maximum(st.w_rho2 / s1 - reward_mean ** 2, 0.0)),
        "c_mean": c_mean,
        "c_sd": np.sqrt(np.maximum(st.w_c2 / s1 - c_mean ** 2, 0.0)),
        "beta_mean": st.w_beta / s1,
        "alpha_mean": st.w_alpha / s1,
        "policy": policy,
        "policy_mean": st.w_pi / s1,
        "q_of_mean": Q,
        "ess": s1 * s1 / st.s2,
        "max_weight": 1.0 / s1,
        "log_evidence": st.max_lw + math.log(s1) - math.log(st.n),
        "top": {"log_weight": st.top_lw[keep], "index": st.top_idx[keep], "c": st.top_c[keep],
                "beta": st.top_beta[keep], "alpha": st.top_alpha[keep],
                "reward": st.top_rho[keep]},
    }


def ess_warning(ess: float, samples: int, max_weight: float, proposal: str = "prior"
                ) -> str | None:
    """The warning text when the effective sample size is below :data:`ESS_WARN`."""
    if ess >= ESS_WARN:
        return None
    hint = ("try --proposal data, more samples, or --method mcmc" if proposal == "prior"
            else "try more samples or --method mcmc")
    return (f"likelihood weighting: effective sample size {ess:.2f} of {samples} samples "
            f"(largest normalised weight {max_weight:.3f}): the posterior means rest on a "
            f"handful of samples; {hint}")


# --------------------------------------------------------------------------------------------
# fit


def observations(N: np.ndarray, n_traj: np.ndarray, divide: bool
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per task, the observed (s, a) and their likelihood weights N (/ n_traj when divided)."""
    M = N.shape[0]
    ptr = [0]
    ss, aa, ww = [], [], []
    for m in range(M):
        s, a = np.nonzero(N[m])
        w = N[m, s, a].astype(np.float64)
        if divide and n_traj[m] > 0:
            w = w / float(n_traj[m])
        ss.append(s)
        aa.append(a)
        ww.append(w)
        ptr.append(ptr[-1] + s.size)
    return (np.asarray(ptr, np.int64), np.concatenate(ss).astype(np.int64),
            np.concatenate(aa).astype(np.int64), np.concatenate(ww).astype(np.float64))


def observed_states(N: np.ndarray, n_traj: np.ndarray, divide: bool
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per task, the visited states and their total likelihood weight (for the c proposal)."""
    ptr = [0]
    ss, ww = [], []
    for m in range(N.shape[0]):
        tot = N[m].sum(axis=1)
        s = np.nonzero(tot)[0]
        w = tot[s].astype(np.float64)
        if divide and n_traj[m] > 0:
            w = w / float(n_traj[m])
        ss.append(s)
        ww.append(w)
        ptr.append(ptr[-1] + s.size)
    return (np.asarray(ptr, np.int64), np.concatenate(ss).astype(np.int64),
            np.concatenate(ww).astype(np.float64))


def _check_inputs(N: Any, n_traj: Any, S: int, A: int) -> tuple[np.ndarray, np.ndarray]:
    N = np.asarray(N, dtype=np.float64)
    if N.ndim != 3 or N.shape[1:] != (S, A):
        raise InputError(f"counts must have shape (tasks, {S}, {A}), got {N.shape}")
    if not np.all(np.isfinite(N)) or np.any(N < 0):
        raise InputError("counts must be finite and non-negative")
    n_traj = np.asarray(n_traj, dtype=np.int64).reshape(-1)
    if n_traj.shape != (N.shape[0],) or np.any(n_traj < 0):
        raise InputError(f"n_traj must be {N.shape[0]} non-negative integers, got {n_traj}")
    if np.any((n_traj == 0) & (N.sum(axis=(1, 2)) > 0)):
        raise InputError("a task with counts has n_traj = 0")
    return N, n_traj


def _as_sparse_mdp(mdp: MDP | np.ndarray | SparseT) -> tuple[SparseT, float | None]:
    if isinstance(mdp, MDP):
        return SparseT.from_dense(mdp.T), float(mdp.gamma)
    return (mdp if isinstance(mdp, SparseT) else SparseT.from_dense(mdp)), None


def build_job(N: np.ndarray, n_traj: np.ndarray, T: SparseT, *, samples: int, seed: int,
              proposal: Proposal, divide: bool, prior: Prior, block_size: int, top_k: int,
              c_free: bool, lazy: bool = True) -> Job:
    """The picklable description of a run (counts already checked)."""
    obs = observations(N, n_traj, divide)
    ost = observed_states(N, n_traj, divide)
    # the task whose likelihood weight is largest first: it rules out most samples
    weight = np.array([obs[3][obs[0][m]:obs[0][m + 1]].sum() for m in range(N.shape[0])])
    order = np.argsort(-weight, kind="stable").astype(np.int64)
    return Job(seed=int(seed), samples=int(samples), block_size=int(block_size),
               top_k=int(top_k), prior=prior, tk=T.kernel_args(), lu_nnz=T.lu_nnz,
               obs_ptr=obs[0], obs_s=obs[1], obs_a=obs[2], obs_w=obs[3], ost_ptr=ost[0],
               ost_s=ost[1], ost_w=ost[2], proposal=proposal, c_free=bool(c_free), order=order,
               lazy=bool(lazy))


def run_job(job: Job, *, start_block: int = 0, state: Stats | None = None,
            workers: int | None = None, scheduler: str | None = None, threads: int = 1,
            batch_blocks: int = 1, progress: bool | str = False,
            on_block: Callable[[int, Stats], None] | None = None) -> Stats:
    """Fold blocks ``start_block, ...`` of a job into ``state`` (strictly in block order).

    ``on_block(blocks_done, state)`` is called after each fold (checkpointing, callbacks);
    whatever it raises stops the run.
    """
    M, S, A = job.proposal.mult.shape
    state = state if state is not None else Stats.empty(M, S, A, job.top_k)
    n_blocks = job.n_blocks
    per = int(batch_blocks)
    n_items = -(-(n_blocks - start_block) // per)

    def size(i: int) -> int:
        lo = start_block + i * per
        return sum(job.block_range(b)[1] - job.block_range(b)[0]
                   for b in range(lo, min(lo + per, n_blocks)))

    fn = functools.partial(run_batch, job=job, first=start_block, per=per)
    done = start_block
    before = sum(job.block_range(b)[1] - job.block_range(b)[0] for b in range(start_block))
    results = map_blocks(fn, n_items, workers=workers, scheduler=scheduler, threads=threads,
                         progress=progress, desc="lw", unit="sample",
                         sizes=[size(i) for i in range(n_items)], initial=before)
    with closing(results):
        for _, block_stats in results:
            for st in block_stats:
                state = fold(state, st)
                done += 1
                if on_block is not None:
                    on_block(done, state)
    return state


def fit(N: np.ndarray, n_traj: np.ndarray, mdp: MDP | np.ndarray | SparseT, *, samples: int,
        seed: int = 0, proposal: str = "prior", divide: bool = True, prior: Prior | None = None,
        block_size: int = DEFAULT_BLOCK, batch_blocks: int | None = None,
        workers: int | None = None, scheduler: str | None = None, threads: int | None = None,
        checkpoint: Path | str | None = None, checkpoint_every: float = CHECKPOINT_EVERY,
        restart: bool = False, progress: bool | str = True, c_free: bool = False,
        top_k: int = DEFAULT_TOP, proposal_options: dict[str, Any] | None = None,
        eta_alpha: float | None = None, eta_beta: float | None = None, lazy: bool = True,
        callback: Callable[[int, int], None] | None = None) -> LWResult:
    """Likelihood weighting over ``samples`` draws (Figs 4.4-4.6), streamed (module doc).

    ``N`` (M, S, A) per-task state-action counts, ``n_traj`` (M,) trajectories per task;
    ``mdp`` an :class:`MDP` (or T itself, dense or :class:`SparseT`).  ``prior`` defaults to
    ``Prior(gamma=mdp.gamma)``; ``eta_alpha``/``eta_beta`` override its rates.  ``proposal``: ``"prior"`` (the thesis) or ``"data"``
    (:mod:`.proposals`, options in ``proposal_options``).  ``divide``: divide each task's
    log-likelihood by n_traj (Fig 4.5).  ``c_free``: the policy of Eq 5.2 (c is still drawn
    and reported but does not enter the likelihood).

    Where it runs: ``threads`` in-process threads (default: all cores), or ``workers`` local
    Dask processes, or the Dask cluster at ``scheduler``; ``batch_blocks`` blocks per
    submitted task.  None of these changes the numbers.  ``checkpoint``: a file where the
    folded state is saved every ``checkpoint_every`` seconds and on interruption; a later
    call with the same configuration resumes from it (``restart`` discards it), and it is
    removed when the run completes.  ``callback(blocks_done, n_blocks)`` is called after each
    folded block.  ``lazy`` (prior proposal): do not solve the remaining tasks of a sample
    whose weight is already exactly 0.0 (see the kernel); the numbers are the same.
    """
    t0 = time.perf_counter()
    T, gamma = _as_sparse_mdp(mdp)
    prior = prior if prior is not None else Prior(gamma=gamma if gamma is not None else 0.99)
    if eta_alpha is not None or eta_beta is not None:
        try:
            prior = Prior(eta_alpha=prior.eta_alpha if eta_alpha is None else eta_alpha,
                          eta_beta=prior.eta_beta if eta_beta is None else eta_beta,
                          gamma=prior.gamma)
        except ValueError as exc:
            raise InputError(str(exc)) from None
    N, n_traj = _check_inputs(N, n_traj, T.n_states, T.n_actions)
    if int(samples) < 1:
        raise InputError(f"--samples must be at least 1, got {samples}")
    if int(block_size) < 1:
        raise InputError(f"block size must be at least 1, got {block_size}")
    if proposal not in PROPOSALS:
        raise InputError(f"--proposal must be one of {', '.join(PROPOSALS)}, got {proposal!r}")
    if int(top_k) < 1:
        raise InputError(f"top_k must be at least 1, got {top_k}")
    if batch_blocks is not None and int(batch_blocks) < 1:
        raise InputError(f"batch_blocks must be at least 1, got {batch_blocks}")
    prop = make_proposal(proposal, N, n_traj, divide=divide, c_free=bool(c_free),
                         **(proposal_options or {}))
    job = build_job(N, n_traj, T, samples=samples, seed=seed, proposal=prop, divide=divide,
                    prior=prior, block_size=block_size, top_k=top_k, c_free=c_free,
                    lazy=lazy)
    config = {"kernel": KERNEL_VERSION, "samples": job.samples, "seed": job.seed,
              "block_size": job.block_size, "top_k": job.top_k, "prior": prior.to_dict(),
              "divide": bool(divide), "c_free": bool(c_free), "proposal": prop.kind,
              "proposal_arrays": [prop.mult, prop.add, prop.has_rows],
              "proposal_options": prop.options, "N": N, "n_traj": n_traj,
              "T": [T.nxt, T.prob]}
    chash = ckpt.config_hash(config)

    state, start_block = None, 0
    if checkpoint is not None:
        loaded = ckpt.load(checkpoint, chash, restart=restart)
        if loaded is not None:
            start_block, saved = loaded
            state = Stats.from_state(saved)
    in_process = not scheduler and (workers is None or workers <= 1)
    n_threads = (threads or available_cores()) if in_process else 1
    per = int(batch_blocks) if batch_blocks else (1 if in_process else 4)
    last = {"done": start_block, "state": state, "saved": time.monotonic()}

    def on_block(done: int, st: Stats) -> None:
        last["done"], last["state"] = done, st
        if callback is not None:
            callback(done, job.n_blocks)
        if checkpoint is not None and time.monotonic() - last["saved"] >= checkpoint_every:
            ckpt.save(checkpoint, chash, done, st.to_state())
            last["saved"] = time.monotonic()

    try:
        final = run_job(job, start_block=start_block, state=state, workers=workers,
                        scheduler=scheduler, threads=n_threads, batch_blocks=per,
                        progress=progress, on_block=on_block)
    except BaseException:
        if checkpoint is not None and last["done"] > start_block and last["state"] is not None:
            ckpt.save(checkpoint, chash, last["done"], last["state"].to_state())
        raise
    seconds = time.perf_counter() - t0
    out = _finish(final, T, prior, bool(c_free))
    if checkpoint is not None:
        ckpt.remove(checkpoint)
    n_new = final.n - sum(job.block_range(b)[1] - job.block_range(b)[0]
                          for b in range(start_block))
    warning = ess_warning(out["ess"], job.samples, out["max_weight"], prop.kind)
    if warning:
        warnings.warn(warning, LowESSWarning, stacklevel=2)
    return LWResult(**out, samples=job.samples, seed=job.seed, proposal=prop.to_dict(),
                    divide=bool(divide), c_free=bool(c_free), block_size=job.block_size,
                    prior=prior, n_nonfinite=final.n_bad, n_lazy=final.n_lazy, seconds=seconds,
                    samples_per_second=n_new / max(seconds, 1e-9),
                    resumed_from_block=start_block,
                    backend=backend_name(workers, scheduler, n_threads), warning=warning)


# --------------------------------------------------------------------------------------------
# run folder


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM (``kill``) into KeyboardInterrupt so the checkpoint is written (main thread)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def lw_run(run: Path | str, *, samples: int = 500_000, seed: int = 0, proposal: str = "prior",
           divide: bool = True, workers: int | None = None, scheduler: str | None = None,
           progress: bool = True, restart: bool = False, c_free: bool = False,
           block_size: int = DEFAULT_BLOCK, threads: int | None = None,
           checkpoint_every: float = CHECKPOINT_EVERY, **options: Any) -> dict[str, Any]:
    """:func:`fit` on a run folder: writes ``posterior.npz`` and ``summary.json``, returns the summary.

    Reads the trajectories, the MDP and the section bounds (the whole road as one task when
    there is no sections.json); the checkpoint is ``RUN/lw_checkpoint.npz``.
    """
    from mergeirl.io import save_npz, write_json
    from mergeirl.runfolder import (
        POSTERIOR_NPZ,
        SUMMARY_JSON,
        load_bounds,
        load_mdp,
        load_trajectories,
        require_run,
    )
    from mergeirl.tasks import task_counts

    run = require_run(run)
    traj = load_trajectories(run)
    mdp = load_mdp(run)
    bounds = load_bounds(run)
    N, n_traj = task_counts(traj, bounds, mdp.n_states, mdp.n_actions)
    res = fit(N, n_traj, mdp, samples=samples, seed=seed, proposal=proposal, divide=divide,
              workers=workers, scheduler=scheduler, progress=progress, restart=restart,
              c_free=c_free, block_size=block_size, threads=threads,
              checkpoint=run / CHECKPOINT_NAME, checkpoint_every=checkpoint_every, **options)
    # The warning reaches Python callers once, as the LowESSWarning raised by ``fit``; the
    # command line prints it as one line (mergeirl.commands.infer).
    summary = res.summary()
    summary.update({"bounds": bounds.tolist(), "n_traj": n_traj.tolist(),
                    "frames_per_task": N.sum(axis=(1, 2)).astype(int).tolist()})
    save_npz(run / POSTERIOR_NPZ, method=np.array("lw"), reward_mean=res.reward_mean,
             reward_sd=res.reward_sd, policy=res.policy, policy_mean=res.policy_mean,
             c_mean=res.c_mean, c_sd=res.c_sd, alpha_mean=res.alpha_mean,
             beta_mean=np.array(res.beta_mean), q_of_mean=res.q_of_mean, bounds=bounds,
             counts=N, n_traj=n_traj, log_weights_top=res.top["log_weight"],
             top_index=res.top["index"], top_c=res.top["c"], top_beta=res.top["beta"],
             top_reward=res.top["reward"], ess=np.array(res.ess),
             max_weight=np.array(res.max_weight), log_evidence=np.array(res.log_evidence),
             seed=np.array(res.seed), samples=np.array(res.samples))
    write_json(run / SUMMARY_JSON, summary)
    summary["posterior"] = str(run / POSTERIOR_NPZ)
    return summary

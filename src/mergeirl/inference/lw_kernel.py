"""The compiled kernel of likelihood weighting (:mod:`mergeirl.inference.lw`): one block.

:func:`lw_block` draws ``n`` samples of the thesis's prior (or of the data proposal,
:mod:`mergeirl.inference.proposals`), solves each task exactly (policy iteration,
:mod:`mergeirl.solve`), and returns the block's sufficient statistics in the order of
:data:`OUTPUTS`, with its own log-sum-exp shift.  Gamma and Dirichlet variates are drawn in
log space so that tiny concentrations stay exact (:mod:`mergeirl.inference.thesis.model`).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from mergeirl.inference.thesis.model import TINY
from mergeirl.solve import INIT_SWEEPS, mean_factor, policy_iteration_kernel

C2_CAP = 1e300  # c^2 is capped in the second moment so that it stays finite
LAZY_GAP = 750.0  # exp(-750) is 0.0 in double precision (the smallest subnormal is e^-744.4)

# What lw_block returns, in order (mergeirl.inference.lw.Stats has these fields and n).
OUTPUTS = ("max_lw", "s1", "s2", "n_bad", "n_lazy", "w_rho", "w_rho2", "w_pi", "w_c", "w_c2",
           "w_beta", "w_alpha", "top_lw", "top_idx", "top_c", "top_beta", "top_alpha",
           "top_rho")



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
def lw_block(rng, n, start, eta_alpha, eta_beta, gamma, tk, lu_nnz, obs_ptr, obs_s, obs_a,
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

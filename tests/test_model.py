"""The hierarchical prior, its density, the policies and the per-task log-likelihood."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from scipy.special import logsumexp

from mergeirl import solve
from mergeirl.inference.thesis import model


def test_prior_checks() -> None:
    p = model.Prior()
    assert (p.eta_alpha, p.eta_beta, p.gamma) == (10.0, 5.0, 0.99)
    for bad in ({"eta_alpha": 0.0}, {"eta_beta": -1.0}, {"gamma": 1.0}, {"eta_alpha": np.inf}):
        with pytest.raises(ValueError):
            model.Prior(**bad)


def test_sample_prior_shapes_and_moments() -> None:
    rng = np.random.default_rng(0)
    ps = model.sample_prior(model.Prior(), rng, n_tasks=3, n_states=20, n_actions=7, size=4000)
    assert ps.beta.shape == (4000,) and ps.alpha.shape == (4000, 20)
    assert ps.c.shape == (4000, 3) and ps.rho.shape == (4000, 3, 20, 7)
    assert np.allclose(ps.rho.sum(-1), 1.0)
    assert np.all(np.isfinite(ps.log_rho))
    assert np.allclose(np.exp(ps.log_rho), ps.rho)
    assert ps.beta.mean() == pytest.approx(0.2, rel=0.06)  # Exp(rate 5)
    assert ps.alpha.mean() == pytest.approx(0.1, rel=0.03)  # Exp(rate 10)
    assert ps.rho.mean() == pytest.approx(1 / 7, rel=0.02)
    # c | beta ~ Exp(beta): P(c > x) = 5 / (5 + x) marginally (median 5)
    assert np.median(ps.c) == pytest.approx(5.0, rel=0.1)
    # alpha is shared by the tasks: rows of the same state are as sparse in every task
    assert ps.alpha.shape[1] == 20


def test_tiny_alpha_rows_are_finite() -> None:
    """Exp(10) gives alpha ~ 1e-4 at times; linear-space gammas would underflow to 0/0."""
    rng = np.random.default_rng(1)
    log_x = model.sample_log_dirichlet(rng, np.full((500, 7), 1e-5))
    assert np.all(np.isfinite(log_x))
    x = np.exp(log_x)
    assert np.allclose(x.sum(-1), 1.0) and not np.any(np.isnan(x))
    assert np.mean(x.max(-1) > 0.999) > 0.95  # essentially vertices
    assert log_x.min() < -1e3  # components far below float range, still exact in log space
    ps = model.sample_prior(model.Prior(eta_alpha=1e4), rng, 2, 10, 7, 200)
    assert np.all(np.isfinite(ps.log_rho)) and np.all(np.isfinite(model.log_prior(model.Prior(
        eta_alpha=1e4), ps)))


def test_log_dirichlet_sampler_has_dirichlet_moments() -> None:
    rng = np.random.default_rng(2)
    alpha = np.array([0.3, 1.0, 2.5, 0.05])
    x = np.exp(model.sample_log_dirichlet(rng, np.broadcast_to(alpha, (40000, 4))))
    a0 = alpha.sum()
    mean = alpha / a0
    var = mean * (1 - mean) / (a0 + 1)
    assert np.allclose(x.mean(0), mean, atol=4 * np.sqrt(var / 40000).max())
    assert np.allclose(x.var(0), var, rtol=0.05)


def test_log_density_matches_scipy() -> None:
    rng = np.random.default_rng(3)
    prior = model.Prior(eta_alpha=0.5, eta_beta=5.0)  # alpha ~ 2: no component underflows
    ps = model.sample_prior(prior, rng, 2, 4, 3, 5)
    lp = model.log_prior(prior, ps)
    for k in range(5):
        ref = stats.expon.logpdf(ps.beta[k], scale=1 / prior.eta_beta)
        ref += stats.expon.logpdf(ps.alpha[k], scale=1 / prior.eta_alpha).sum()
        ref += stats.expon.logpdf(ps.c[k], scale=1 / ps.beta[k]).sum()
        for m in range(2):
            for s in range(4):
                ref += stats.dirichlet.logpdf(ps.rho[k, m, s], np.full(3, ps.alpha[k, s]))
        assert lp[k] == pytest.approx(ref, rel=1e-9, abs=1e-9)


def test_task_loglik_by_hand_and_division() -> None:
    rng = np.random.default_rng(4)
    Q = rng.normal(size=(5, 3))
    N = np.array([[2.0, 0, 1], [0, 0, 0], [0, 4, 0], [1, 1, 1], [0, 0, 3]])
    c = 2.5
    logpi = c * Q - logsumexp(c * Q, axis=1, keepdims=True)
    full = float((N * logpi).sum())
    assert model.task_loglik(Q, c, N, 4, divide=False) == pytest.approx(full)
    assert model.task_loglik(Q, c, N, 4) == pytest.approx(full / 4)  # the thesis's default
    assert model.task_loglik(Q, c, np.zeros_like(N), 0) == 0.0
    # batched over samples and tasks
    Qb = rng.normal(size=(6, 2, 5, 3))
    cb = rng.exponential(size=(6, 2))
    Nb = np.stack([N, 2 * N])
    ll = model.task_loglik(Qb, cb, Nb, np.array([4, 8]))
    assert ll.shape == (6, 2)
    assert ll[3, 1] == pytest.approx(model.task_loglik(Qb[3, 1], cb[3, 1], 2 * N, 8))
    assert model.log_weight(ll).shape == (6,)


def test_large_c_and_tiny_rewards_stay_finite() -> None:
    Q = np.array([[1e-12, 2e-12, 0.0], [50.0, 0.0, 49.0]])
    N = np.array([[1.0, 1.0, 1.0], [0.0, 5.0, 1.0]])
    for c in (1e-6, 1.0, 1e4):
        lp = model.log_policy(Q, c)
        assert np.all(np.isfinite(lp))
        assert np.isfinite(model.task_loglik(Q, c, N, 2))
    # c = 1e4 with a 50-unit gap: log pi ~ -5e5, finite (exp would give 0 and log -inf)
    assert model.log_policy(Q, 1e4)[1, 1] == pytest.approx(-5e5, rel=1e-6)


def test_c_free_policy_is_eq_5_2() -> None:
    rng = np.random.default_rng(5)
    S, A = 8, 3
    T = rng.random((S, A, S))
    T /= T.sum(-1, keepdims=True)
    R = np.exp(model.sample_log_dirichlet(rng, np.full((S, A), 0.5)))
    V, Q, _ = solve.solve_exact(T, R, 0.9)
    pi = model.c_free_policy(Q, R, 0.9)
    TV = np.einsum("sat,t->sa", T, V)
    assert np.allclose(pi, TV / TV.sum(-1, keepdims=True), rtol=1e-10)
    assert np.allclose(pi.sum(-1), 1.0)
    with pytest.raises(ValueError):
        model.c_free_policy(-np.ones((2, 2)), np.zeros((2, 2)), 0.9)

"""Tests of the log-Gamma reward chart for NUTS (mergeirl.inference.thesis.logreward)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from helpers import tiny_counts, tiny_mdp
from mergeirl.inference.options import CHARTS
from mergeirl.inference.thesis import logreward, mcmc


def _target(N, mdp, weight=None):
    w = np.ones(N.shape[0]) if weight is None else weight
    return logreward.Target(N, w, mdp.T, mdp.gamma, eta_alpha=10.0, eta_beta=5.0)


def _point(t, rng):
    lay = t.layout
    return lay.join(rng.normal(size=(lay.M, lay.S, lay.A)) - 1.0, rng.normal(size=lay.S) - 2.0,
                    -1.0, rng.normal(size=lay.M) + 1.0)


def test_without_data_the_target_is_the_thesis_prior_in_log_coordinates():
    mdp = tiny_mdp()
    N, _ = tiny_counts(mdp)
    t = _target(np.zeros_like(N), mdp)
    rng = np.random.default_rng(0)
    x = _point(t, rng)
    L, log_alpha, log_beta, log_c = t.layout.split(x)
    alpha, beta, c = np.exp(log_alpha), np.exp(log_beta), np.exp(log_c)
    # log G ~ log-Gamma(alpha); c ~ Exp(beta), alpha ~ Exp(10), beta ~ Exp(5), each with the
    # log-Jacobian of its log coordinate
    want = (stats.loggamma(np.broadcast_to(alpha[None, :, None], L.shape)).logpdf(L).sum()
            + (stats.expon(scale=1 / beta).logpdf(c) + log_c).sum()
            + (stats.expon(scale=1 / 10.0).logpdf(alpha) + log_alpha).sum()
            + stats.expon(scale=1 / 5.0).logpdf(beta) + log_beta)
    assert t.value_and_grad(x)[0] == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("weight", [None, np.array([0.02, 0.5])])
def test_gradient_matches_finite_differences(weight):
    mdp = tiny_mdp()
    N, _ = tiny_counts(mdp)
    t = _target(N, mdp, weight)
    rng = np.random.default_rng(1)
    x = _point(t, rng)
    _, g = t.value_and_grad(x)
    n = t.layout.size
    for i in [*rng.choice(n - t.layout.S - 1 - t.layout.M, 12, replace=False), n - 1, n - 2,
              n - 3, n - 5]:
        e = np.zeros(n)
        e[i] = 1e-6
        fd = (t.value_and_grad(x + e)[0] - t.value_and_grad(x - e)[0]) / 2e-6
        assert g[i] == pytest.approx(fd, rel=1e-4, abs=1e-4), i


def test_the_start_reproduces_the_smoothed_empirical_policy():
    """Through the inverse Bellman map of the logit chart: the two charts agree on rewards."""
    mdp = tiny_mdp()
    N, _ = tiny_counts(mdp)
    t = _target(N, mdp)
    x = t.start(np.random.default_rng(0), jitter=0.0, c_factor=1.05)
    pi, c, rho = t.policy(x)
    emp = (N + 0.5) / (N.sum(axis=2, keepdims=True) + 0.5 * N.shape[2])
    np.testing.assert_allclose(pi, emp, atol=1e-8)
    np.testing.assert_allclose(rho.sum(axis=2), 1.0)
    assert (rho > 0).all() and (c > 0).all()


def test_off_support_points_have_no_density():
    mdp = tiny_mdp()
    N, _ = tiny_counts(mdp)
    t = _target(N, mdp)
    x = _point(t, np.random.default_rng(2))
    x[0] = np.nan
    lp, g = t.value_and_grad(x)
    assert lp == -np.inf and not g.any()


@pytest.mark.parametrize("chart", CHARTS)
def test_both_charts_fit_and_are_reproducible(chart):
    mdp = tiny_mdp()
    N, pi = tiny_counts(mdp, n=6000)
    kw = dict(seed=3, chains=2, warmup=60, draws=30, max_tree_depth=4, progress=False, chart=chart)
    a = mcmc.fit(N, np.array([50, 50]), mdp, **kw)
    b = mcmc.fit(N, np.array([50, 50]), mdp, **kw)
    np.testing.assert_array_equal(a.policy_mean, b.policy_mean)
    np.testing.assert_array_equal(a.c_trace, b.c_trace)
    h = np.sqrt(np.clip(1 - np.sqrt(a.policy_mean * pi).sum(axis=2), 0, None))
    w = N.sum(axis=2)
    assert (h * w).sum() / w.sum() < 0.05
    s = a.summary()
    assert s["chart"] == chart and s["sampler"] == {"rewards": "nuts-log-rewards",
                                                    "logits": "nuts-policy-logits"}[chart]
    with pytest.raises(Exception, match="chart"):
        mcmc.fit(N, np.array([50, 50]), mdp, chart="polar", progress=False)


@pytest.mark.parametrize("weight", [None, np.array([0.02, 0.5])])
def test_compiled_likelihood_equals_the_numpy_reference(weight):
    """likelihood_kernel (policy iteration's own factors for the adjoint) against the plain
    numpy code (dense T^T G_Q, a banded solve), at points across the prior's range."""
    mdp = tiny_mdp()
    N, _ = tiny_counts(mdp)
    t = _target(N, mdp, weight)
    rng = np.random.default_rng(5)
    for scale in (0.1, 1.0, 4.0):
        x = _point(t, rng)
        L, _, _, log_c = t.layout.split(x)
        rho, c = t.rewards(scale * L), np.exp(log_c)
        ll, d_rho, d_c = t.likelihood(rho, c)
        ll0, d_rho0, d_c0 = t.likelihood_reference(rho, c)
        assert ll == pytest.approx(ll0, rel=1e-12)
        np.testing.assert_allclose(d_rho, d_rho0, rtol=1e-10, atol=1e-10 * np.abs(d_rho0).max())
        np.testing.assert_allclose(d_c, d_c0, rtol=1e-10, atol=1e-12)

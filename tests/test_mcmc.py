"""Tests of the thesis's posterior under NUTS (mergeirl.inference.thesis.mcmc), its policy-logit
chart (mergeirl.inference.thesis.logits) and the diagnostics (mergeirl.inference.diagnostics)."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import tiny_counts, tiny_mdp
from mergeirl.inference import diagnostics as dg
from mergeirl.inference.options import MAX_TREE_DEPTH, MCMCOptions
from mergeirl.inference.thesis import logits, mcmc
from mergeirl.mdp import MDP
from mergeirl.solve import softmax_policy, value_iteration


def _target(mdp: MDP, N: np.ndarray):
    data = mcmc.prepare(N, np.ones(N.shape[0]), mdp, MCMCOptions())
    return data, logits.target(data, exact_jacobian=True)


def _random_params(rng: np.random.Generator, M: int, S: int, A: int) -> dict[str, np.ndarray]:
    return {"z": rng.normal(size=(M, S, A - 1)), "u": rng.normal(size=M),
            "log_alpha": rng.normal(size=S) - 2, "log_beta": np.array(-1.0)}


def test_inverse_bellman_map_gives_rewards_whose_optimal_policy_is_the_logits():
    mdp = tiny_mdp()
    N, _ = tiny_counts(mdp)
    data, (_, derived) = _target(mdp, N)
    rng = np.random.default_rng(3)
    M, S, A = N.shape
    for _ in range(3):
        p = _random_params(rng, M, S, A)
        ell, c, log_rho = (np.asarray(x) for x in derived(p))
        rho = np.exp(log_rho)
        assert np.all(rho > 0)
        np.testing.assert_allclose(rho.sum(axis=2), 1.0, atol=1e-10)
        for m in range(M):
            _, Q, _ = value_iteration(mdp.T, rho[m], mdp.gamma, eps=1e-11)
            np.testing.assert_allclose(softmax_policy(Q, c[m]), softmax_policy(ell[m], 1.0),
                                       atol=1e-6)
        # c is the smallest value that keeps the reward non-negative, plus exp(u)
        np.testing.assert_allclose(rho.min(axis=(1, 2)), np.exp(p["u"]) / (A * c), rtol=1e-8)


def test_log_jacobian_matches_numerical_determinant():
    """log|det d(rho, c)/d(z, u)| varies between points exactly as the closed form says."""
    import jax
    import jax.numpy as jnp

    mdp = tiny_mdp()
    N, _ = tiny_counts(mdp, M=1)
    data, (_, derived) = _target(mdp, N)
    M, S, A = N.shape
    rng = np.random.default_rng(5)

    def rho_free_and_c(x):
        z, u = x[:-M], x[-M:]
        _, c, log_rho = derived({"z": z.reshape(M, S, A - 1), "u": u,
                                 "log_alpha": jnp.zeros(S), "log_beta": jnp.array(0.0)})
        return jnp.concatenate([jnp.exp(log_rho)[..., : A - 1].ravel(), c])

    def closed_form(z, u):
        ell, c, _ = derived({"z": z.reshape(M, S, A - 1), "u": u, "log_alpha": jnp.zeros(S),
                             "log_beta": jnp.array(0.0)})
        g = np.asarray(jnp.argmax(ell[0], axis=1))
        P = mdp.T[np.arange(S), g]
        return (-S * (A - 1) * np.log(float(c[0])) + float(u[0])
                + np.linalg.slogdet(np.eye(S) - mdp.gamma * P)[1])

    vals = []
    for _ in range(3):
        z = jnp.asarray(rng.normal(size=M * S * (A - 1)))
        u = jnp.asarray(rng.normal(size=M))
        J = np.asarray(jax.jacfwd(rho_free_and_c)(jnp.concatenate([z, u])))
        numeric = np.linalg.slogdet(J)[1]
        vals.append(numeric - closed_form(z, u))
    # the difference is the same constant (whitening and basis) at every point
    assert np.ptp(vals) < 1e-6


def test_fit_recovers_policy_and_is_reproducible():
    mdp = tiny_mdp()
    N, pi = tiny_counts(mdp, n=6000)
    kw = dict(seed=11, chains=2, warmup=80, draws=40, max_tree_depth=5, progress=False)
    a = mcmc.fit(N, np.array([50, 50]), mdp, **kw)
    b = mcmc.fit(N, np.array([50, 50]), mdp, **kw)
    np.testing.assert_array_equal(a.policy_mean, b.policy_mean)
    np.testing.assert_array_equal(a.c_trace, b.c_trace)
    assert a.policy_mean.shape == N.shape
    np.testing.assert_allclose(a.policy_mean.sum(axis=2), 1.0, atol=1e-9)
    h = np.sqrt(np.clip(1 - np.sqrt(a.policy_mean * pi).sum(axis=2), 0, None))
    w = N.sum(axis=2)
    assert (h * w).sum() / w.sum() < 0.05
    assert np.isfinite(a.c_mean).all() and (a.c_mean > 0).all()
    assert a.summary()["diagnostics"]["monitored_entries"] == a.monitored.shape[0]
    # share of draws cut at 2^5 - 1 leapfrog steps: all of them exactly when the mean is 31
    sat = np.asarray(a.summary()["tree_depth_saturation"])
    assert a.summary()["max_tree_depth"] == 5 and ((sat >= 0) & (sat <= 1)).all()
    np.testing.assert_array_equal(sat == 1.0, np.asarray(a.sampler["num_steps_mean"]) == 31)
    # the summary warns exactly when the monitored entries have not converged
    assert ("warning" in a.summary()) == (a.diagnostics["converged"] is False)
    # the face pattern: per chain and draw, how many rewards sit below FACE_RHO
    assert a.face_trace.shape == (2, 40, N.shape[0])
    M, S, A = N.shape
    assert ((a.face_trace >= 0) & (a.face_trace <= S * A)).all()
    assert len(a.diagnostics["face_count_rhat"]) == M
    np.testing.assert_allclose(a.diagnostics["face_count_mean"], a.face_trace.mean(axis=(0, 1)))


def test_convergence_diagnostics_detect_stuck_chains():
    rng = np.random.default_rng(0)
    good = rng.normal(size=(4, 300, 5))
    d = dg.convergence(good, rng.normal(size=(4, 300, 2)))
    assert d["policy_rhat_max"] < 1.05 and d["policy_ess_min"] > 300
    assert d["converged"] is True and dg.convergence_warning(d) is None
    bad = good + np.arange(4)[:, None, None]
    d = dg.convergence(bad, rng.normal(size=(4, 300, 2)))
    assert d["policy_rhat_max"] > 1.5 and d["converged"] is False
    msg = dg.convergence_warning(d)
    assert msg.startswith("mcmc chains have not converged") and "\n" not in msg
    assert "tree depth" not in msg
    # trajectories cut at the depth limit: the warning says how to lengthen them
    d.update(max_tree_depth=5, tree_depth_saturation=[0.2, 0.9])
    msg = dg.convergence_warning(d)
    assert "90% of draws hit the tree depth limit 5" in msg and "--max-tree-depth 7" in msg
    assert "4x" in msg and "\n" not in msg
    d.update(tree_depth_saturation=[0.2, 0.3])
    assert "tree depth" not in dg.convergence_warning(d)
    # chains in different face patterns: the warning says so
    d.update(face_count_rhat=[1.02, 1.96, None])
    msg = dg.convergence_warning(d)
    assert "rewards at the simplex face (R-hat of that count up to 1.96)" in msg
    d.update(face_count_rhat=[1.02, 1.04])
    assert "simplex face" not in dg.convergence_warning(d)
    # one chain: R-hat undefined, convergence not judged, no warning
    one = dg.convergence(good[:1], rng.normal(size=(1, 300, 2)))
    assert one["converged"] is None and dg.convergence_warning(one) is None


def test_face_pattern_rhat_separates_chains_that_disagree():
    rng = np.random.default_rng(2)
    agree = rng.poisson(600, size=(2, 200, 3)).astype(float)
    d = dg.face_pattern(agree)
    assert max(d["face_count_rhat"]) < 1.05
    np.testing.assert_allclose(d["face_count_mean"], agree.mean(axis=(0, 1)))
    apart = agree.copy()
    apart[1] += 100  # chain 1 holds 100 more rewards at the face in every task (4 sd)
    assert min(dg.face_pattern(apart)["face_count_rhat"]) > 1.5
    # counts that never move: R-hat 1 when the chains agree, infinite when they do not
    flat = np.full((2, 50, 2), 7.0)
    assert dg.face_pattern(flat)["face_count_rhat"] == [1.0, 1.0]
    flat[1, :, 1] = 8.0
    assert dg.face_pattern(flat)["face_count_rhat"] == [1.0, float("inf")]
    assert dg.face_pattern(agree[:1])["face_count_rhat"] == [None, None, None]


def test_monitored_entries_are_states_visited_often():
    N = np.zeros((2, 4, 3))
    N[0, 1] = [50, 50, 0]
    N[1, 3] = [10, 0, 0]
    mon = dg.monitored_entries(N, min_visits=100)
    assert mon.tolist() == [[0, 1, 0], [0, 1, 1], [0, 1, 2]]


def test_bad_settings_are_input_errors():
    from mergeirl.errors import InputError

    mdp = tiny_mdp()
    N, _ = tiny_counts(mdp)
    with pytest.raises(InputError):
        mcmc.fit(N, np.ones(2), mdp, chains=0)
    with pytest.raises(InputError):
        mcmc.fit(N[:, :3], np.ones(2), mdp)
    for depth in (0, MAX_TREE_DEPTH + 1):
        with pytest.raises(InputError, match="max_tree_depth"):
            mcmc.fit(N, np.ones(2), mdp, max_tree_depth=depth, progress=False)

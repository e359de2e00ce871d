"""Solvers: the exact policy-iteration solver, the compiled value iteration, the compressed T."""

from __future__ import annotations

import numpy as np
import pytest

from mergeirl import solve
from mergeirl.dynamics import transition_model
from mergeirl.inference.thesis.model import sample_log_dirichlet
from mergeirl.statespace import thesis

GAMMA = 0.99


@pytest.fixture(scope="module")
def T_thesis() -> np.ndarray:
    """The thesis's 154 x 7 transition model sampled as in Fig 2.5 (no observed points)."""
    return transition_model(thesis(), np.zeros(0), np.zeros(0), n_samples=300, seed=1)


def banded_T(S: int, A: int, w: int, seed: int) -> np.ndarray:
    """A random stochastic T whose states only reach states within w ids."""
    rng = np.random.default_rng(seed)
    T = np.zeros((S, A, S))
    for s in range(S):
        lo, hi = max(0, s - w), min(S, s + w + 1)
        for a in range(A):
            p = rng.random(hi - lo) * (rng.random(hi - lo) < 0.5)
            p[s - lo] += 1.0
            T[s, a, lo:hi] = p / p.sum()
    return T


@pytest.fixture(scope="module")
def T_band() -> np.ndarray:
    return banded_T(40, 4, 5, seed=3)


def rewards(kind: str, B: int, S: int, A: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if kind == "tiny-alpha":  # Dirichlet(1e-4): rows at a vertex, other entries ~ 0
        return np.exp(sample_log_dirichlet(rng, np.full((B, S, A), 1e-4)))
    if kind == "prior":
        alpha = rng.exponential(0.1, size=(B, S, 1)) * np.ones(A)
        return np.exp(sample_log_dirichlet(rng, alpha))
    if kind == "near-zero":
        return 1e-12 * rng.random((B, S, A))
    if kind == "signed":
        return rng.normal(size=(B, S, A)) * 3.0
    raise ValueError(kind)


def test_sparse_round_trip(T_thesis: np.ndarray) -> None:
    Tc = solve.SparseT.from_dense(T_thesis)
    assert np.array_equal(Tc.to_dense(), T_thesis)
    assert Tc.bandwidth == 12  # one gap bin and one relvel bin: 11 + 1 ids
    assert Tc.nxt.shape[2] <= 2 * Tc.bandwidth + 1
    V = np.random.default_rng(0).random((3, Tc.n_states))
    assert np.allclose(Tc.expect(V), np.einsum("sat,bt->bsa", T_thesis, V), rtol=0, atol=1e-12)
    assert np.array_equal(Tc.self_prob, T_thesis[np.arange(154), :, np.arange(154)])


def test_sparse_rejects_bad_T() -> None:
    with pytest.raises(ValueError):
        solve.SparseT.from_dense(np.zeros((3, 2, 4)))
    with pytest.raises(ValueError):
        solve.SparseT.from_dense(-np.ones((3, 2, 3)))


@pytest.mark.parametrize("kind", ["tiny-alpha", "prior", "near-zero", "signed"])
def test_exact_satisfies_bellman_optimality(T_thesis: np.ndarray, T_band: np.ndarray,
                                            kind: str) -> None:
    for T in (T_thesis, T_band):
        S, A, _ = T.shape
        R = rewards(kind, 16, S, A, seed=len(kind))
        V, Q, pol, its = solve.solve_exact_batch(T, R, GAMMA)
        assert np.all(np.isfinite(Q))
        for b in range(R.shape[0]):
            assert solve.bellman_residual(T, R[b], Q[b], GAMMA) <= 1e-8
            # the policy is greedy for Q up to the switching tolerance, V is its value
            qmax = Q[b].max(axis=1)
            tol = 2 * solve.IMPROVE_TOL * (1 + np.abs(qmax))
            assert np.all(Q[b][np.arange(S), pol[b]] >= qmax - tol)
            assert np.max(np.abs(V[b] - Q[b].max(axis=1))) <= 1e-8
        assert np.all(its >= 1)


def test_exact_matches_converged_value_iteration(T_band: np.ndarray) -> None:
    R = rewards("prior", 4, 40, 4, seed=7)
    for b in range(4):
        _, Q_vi, _ = solve.value_iteration(T_band, R[b], GAMMA, eps=1e-10)
        assert np.max(np.abs(solve.q_exact(T_band, R[b], GAMMA) - Q_vi)) <= 1e-8


def test_single_and_batched_agree_and_start_does_not_matter(T_thesis: np.ndarray) -> None:
    R = rewards("prior", 6, 154, 7, seed=11)
    Q = solve.q_exact_batch(T_thesis, R, GAMMA)
    assert np.max(np.abs(Q[2] - solve.q_exact(T_thesis, R[2], GAMMA))) == 0.0
    _, Q_myopic, _, its_myopic = solve.solve_exact_batch(T_thesis, R, GAMMA, sweeps=0)
    _, _, _, its = solve.solve_exact_batch(T_thesis, R, GAMMA)
    assert np.max(np.abs(Q - Q_myopic)) <= 1e-9
    assert its.mean() < its_myopic.mean()  # the Gauss-Seidel start saves evaluations


def test_vi_batch_is_the_thesis_value_iteration(T_band: np.ndarray) -> None:
    R = rewards("prior", 3, 40, 4, seed=5)
    V, Q, sweeps = solve.vi_batch(T_band, R, GAMMA, eps=0.1)
    for b in range(3):
        V1, Q1, n1 = solve.value_iteration(T_band, R[b], GAMMA, eps=0.1)
        assert sweeps[b] == n1
        assert np.max(np.abs(Q[b] - Q1)) <= 1e-9
        assert np.max(np.abs(V[b] - V1)) <= 1e-9


def test_vi_and_exact_agree_within_the_stated_tolerance(T_thesis: np.ndarray) -> None:
    """|pi_vi - pi*| <= c gamma eps / 4 (solve.py's bound); at c = 10 within 1e-2."""
    eps = 0.1
    R = rewards("prior", 48, 154, 7, seed=2)
    V_x, Q_x, _, _ = solve.solve_exact_batch(T_thesis, R, GAMMA)
    V_v, Q_v, sweeps = solve.vi_batch(T_thesis, R, GAMMA, eps=eps)
    assert np.all(sweeps > 400)  # about 690 sweeps at gamma = 0.99 (the figure)
    gap = V_x - V_v
    assert gap.min() >= -1e-9 and gap.max() < eps  # monotone from V = 0: 0 <= V* - V_vi < eps
    err = Q_x - Q_v
    assert np.max(err.max(-1) - err.min(-1)) < GAMMA * eps
    for c in (1.0, 10.0, 100.0):
        d = np.abs(solve.softmax_policy(Q_x, c) - solve.softmax_policy(Q_v, c))
        assert d.max() <= c * GAMMA * eps / 4
        # per state, the mean-value bound with the actual spread of the error
        assert np.all(d.max(-1) <= c * (err.max(-1) - err.min(-1)) / 4 + 1e-12)
    d10 = np.abs(solve.softmax_policy(Q_x, 10.0) - solve.softmax_policy(Q_v, 10.0)).max()
    assert d10 <= 1e-2


def test_argument_checks(T_band: np.ndarray) -> None:
    R = rewards("prior", 1, 40, 4, seed=1)[0]
    with pytest.raises(ValueError, match="gamma"):
        solve.q_exact(T_band, R, 1.0)
    with pytest.raises(ValueError, match="shape"):
        solve.q_exact(T_band, R[:, :3], GAMMA)
    with pytest.raises(ValueError, match="finite"):
        solve.q_exact(T_band, np.full_like(R, np.nan), GAMMA)


def test_softmax_policy_is_stable_for_large_c() -> None:
    Q = np.array([[30.3, 30.2, 30.4, 31.0, 30.5, 30.8, 30.0]])  # thesis Table 4.1
    for c in (0.1, 20.0, 1e4):
        p = solve.softmax_policy(Q, c)
        assert np.all(np.isfinite(p)) and abs(p.sum() - 1) < 1e-12
    assert solve.softmax_policy(Q, 1e4)[0, 3] == pytest.approx(1.0)
    assert np.argmax(solve.softmax_policy(Q, 20.0)) == 3


@pytest.mark.parametrize("which", ["thesis", "band"])
def test_transposed_lu_solve_solves_the_transposed_policy_system(which: str, T_thesis: np.ndarray,
                                                                 T_band: np.ndarray) -> None:
    """lu_solve_t with lu_factor's packed factors of I - gamma P_pi solves (I - gamma P_pi)^T x
    = b, the adjoint system of the thesis chart's gradient, for random policies."""
    T = T_thesis if which == "thesis" else T_band
    Tc = solve.as_sparse(T)
    tk = Tc.kernel_args()
    S, A = Tc.n_states, Tc.n_actions
    rng = np.random.default_rng(4)
    for _ in range(3):
        pol = rng.integers(0, A, size=S)
        lu = np.zeros(Tc.lu_nnz)
        for s in range(S):
            lu[Tc.diag[s]] += 1.0
            np.subtract.at(lu, Tc.ent[s, pol[s]], GAMMA * Tc.prob[s, pol[s]])
        solve.lu_factor(tk, lu)
        b = rng.normal(size=S)
        x = np.empty(S)
        solve.lu_solve_t(tk, lu, b.copy(), x)
        P = T[np.arange(S), pol]
        np.testing.assert_allclose((np.eye(S) - GAMMA * P).T @ x, b, atol=1e-10)

"""MDP solvers and the softmax policy (thesis Eq 1.2-1.4, Fig 1.2, Fig 4.6; Eq 4.2 policy).

``value_iteration`` is the thesis's reference solver (dense, one reward at a time, Fig 4.6:
from V = 0 until max|V' - V| < eps (1 - gamma) / gamma, eps = 0.1).

The shipped path is exact and compiled:

* :class:`SparseT` holds T in compressed rows (each (s, a) reaches at most ``2 w + 1``
  states, w = 12 for the thesis's state space) and the static fill pattern of the LU
  factors of ``I - gamma P_pi``.  That pattern is the same for every policy pi, because
  ``P_pi``'s nonzeros always lie inside the union over actions of T's nonzeros.
* :func:`solve_exact` / :func:`q_exact` / :func:`q_exact_batch` run Howard's policy
  iteration: evaluate the policy exactly with a sparse LU solve (no pivoting is needed:
  ``I - gamma P_pi`` is strictly diagonally dominant by rows for gamma < 1, and Gaussian
  elimination keeps that property), improve greedily, stop when no state gains more than
  ``1e-12 (1 + |Q|)``.  The result satisfies the Bellman optimality equation to round-off
  (about 1e-13 for rewards in [0, 1] at gamma = 0.99).
* :func:`vi_batch` is the thesis's value iteration, compiled and batched, for agreement
  checks.

Agreement bound (VI vs exact).  VI stops at V_k with ``|V_k - V_{k-1}| < eps (1-gamma)/gamma``,
so ``|V_k - V*| < eps`` and ``Q_vi = R + gamma T V_k`` is within ``gamma eps`` of Q*.  For
rewards >= 0 (every prior reward), VI from V = 0 rises monotonically, so
``0 <= V* - V_k < eps``; the action-to-action spread of the error in Q(s, .) is then below
``gamma eps``, and since softmax ignores a per-state shift and its Jacobian has
infinity-norm at most 1/2, ``max |pi_vi - pi*| <= c gamma eps / 4`` (0.2475 at c = 10,
eps = 0.1).  In practice the error of V is nearly constant over states and the policies agree
far closer (see tests/test_solve.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

IMPROVE_TOL = 1e-12  # relative gain a state must show to switch action (prevents cycling)
MAX_PI_ITER = 500


def value_iteration(T: np.ndarray, R: np.ndarray, gamma: float = 0.99, eps: float = 0.1,
                    max_iter: int = 100_000) -> tuple[np.ndarray, np.ndarray, int]:
    """Value iteration of Fig 1.2 from V = 0 until max|V' - V| < eps (1 - gamma) / gamma.

    ``T`` is (S, A, S), ``R`` is (S, A).  Returns (V, Q, sweeps).
    """
    S, A, _ = T.shape
    V = np.zeros(S)
    tol = eps * (1.0 - gamma) / gamma
    for it in range(1, max_iter + 1):
        Q = R + gamma * (T @ V)
        V_new = Q.max(axis=1)
        delta = np.max(np.abs(V_new - V))
        V = V_new
        if delta < tol:
            return V, R + gamma * (T @ V), it
    raise RuntimeError(f"value iteration did not converge in {max_iter} sweeps")


def softmax_policy(Q: np.ndarray, c: float | np.ndarray) -> np.ndarray:
    """pi(a|s) = softmax_a(c Q(s, a)), stable for large c; broadcasts over leading axes."""
    c = np.asarray(c, dtype=np.float64)
    z = c[..., None, None] * Q if c.ndim else c * Q
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


# --------------------------------------------------------------------------------------------
# compressed transition model


@dataclass(frozen=True)
class SparseT:
    """T[s, a, s'] in compressed rows plus the LU fill pattern of ``I - gamma P_pi``.

    Row ``r = s * A + a`` holds next states ``indices[indptr[r]:indptr[r + 1]]`` with
    probabilities ``data[...]``.  ``bandwidth`` is the largest ``|s' - s|`` reached.
    The LU fields describe a right-looking elimination over the fixed pattern: ``ent[e]`` is
    the position in the packed LU array of entry (s, indices[e]) of row r's state s, ``diag``
    the positions of the diagonal, and for pivot k the ranges ``k_ptr`` (rows i > k with
    L[i, k] != 0: ``l_pos``, ``l_row``), ``u_ptr`` (columns j > k of U's row k: ``u_pos``,
    ``u_col``) and, per (k, i), ``upd_ptr``/``upd_pos`` (positions of (i, j) for those j).
    """

    n_states: int
    n_actions: int
    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray
    bandwidth: int
    lu_nnz: int
    ent: np.ndarray
    diag: np.ndarray
    k_ptr: np.ndarray
    l_pos: np.ndarray
    l_row: np.ndarray
    u_ptr: np.ndarray
    u_pos: np.ndarray
    u_col: np.ndarray
    upd_ptr: np.ndarray
    upd_pos: np.ndarray

    @classmethod
    def from_dense(cls, T: np.ndarray) -> SparseT:
        """Compress a dense (S, A, S) transition model (entries > 0 are kept)."""
        T = np.asarray(T, dtype=np.float64)
        if T.ndim != 3 or T.shape[0] != T.shape[2]:
            raise ValueError(f"SparseT: T must have shape (S, A, S), got {T.shape}")
        if np.any(T < 0) or not np.all(np.isfinite(T)):
            raise ValueError("SparseT: T must be finite and non-negative")
        S, A, _ = T.shape
        flat = T.reshape(S * A, S)
        rows, cols = np.nonzero(flat)
        indptr = np.zeros(S * A + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=S * A), out=indptr[1:])
        data = flat[rows, cols].astype(np.float64)
        indices = cols.astype(np.int64)
        src = rows // A
        bandwidth = int(np.max(np.abs(indices - src))) if indices.size else 0

        # Static fill pattern of the LU of I - gamma P_pi for every pi.
        P = np.zeros((S, S), dtype=bool)
        P[src, indices] = True
        P[np.arange(S), np.arange(S)] = True
        for k in range(S):
            below = np.nonzero(P[k + 1:, k])[0] + k + 1
            right = P[k, k + 1:]
            if below.size and right.any():
                P[below, k + 1:] |= right
        ii, jj = np.nonzero(P)
        posmap = np.full((S, S), -1, dtype=np.int64)
        posmap[ii, jj] = np.arange(ii.size)
        k_ptr, l_pos, l_row, u_ptr, u_pos, u_col, upd_ptr, upd_pos = [0], [], [], [0], [], [], [0], []
        for k in range(S):
            below = np.nonzero(P[k + 1:, k])[0] + k + 1
            right = np.nonzero(P[k, k + 1:])[0] + k + 1
            u_pos.extend(posmap[k, right].tolist())
            u_col.extend(right.tolist())
            u_ptr.append(len(u_pos))
            for i in below:
                l_pos.append(int(posmap[i, k]))
                l_row.append(int(i))
                upd_pos.extend(posmap[i, right].tolist())
                upd_ptr.append(len(upd_pos))
            k_ptr.append(len(l_pos))

        def i64(x: list[int] | np.ndarray) -> np.ndarray:
            return np.asarray(x, dtype=np.int64)

        return cls(n_states=S, n_actions=A, indptr=indptr, indices=indices, data=data,
                   bandwidth=bandwidth, lu_nnz=int(ii.size), ent=posmap[src, indices],
                   diag=posmap[np.arange(S), np.arange(S)], k_ptr=i64(k_ptr), l_pos=i64(l_pos),
                   l_row=i64(l_row), u_ptr=i64(u_ptr), u_pos=i64(u_pos), u_col=i64(u_col),
                   upd_ptr=i64(upd_ptr), upd_pos=i64(upd_pos))

    def kernel_args(self) -> tuple[np.ndarray, ...]:
        """The arrays the compiled kernels take, in their order."""
        return (self.indptr, self.indices, self.data, self.ent, self.diag, self.k_ptr,
                self.l_pos, self.l_row, self.u_ptr, self.u_pos, self.u_col, self.upd_ptr,
                self.upd_pos)

    def to_dense(self) -> np.ndarray:
        S, A = self.n_states, self.n_actions
        T = np.zeros((S * A, S))
        rows = np.repeat(np.arange(S * A), np.diff(self.indptr))
        T[rows, self.indices] = self.data
        return T.reshape(S, A, S)

    def expect(self, V: np.ndarray) -> np.ndarray:
        """``sum_s' T[s, a, s'] V[..., s']`` for V of shape (..., S): shape (..., S, A)."""
        from scipy.sparse import csr_matrix

        V = np.asarray(V, dtype=np.float64)
        S, A = self.n_states, self.n_actions
        M = csr_matrix((self.data, self.indices, self.indptr), shape=(S * A, S))
        out = (M @ V.reshape(-1, S).T).T
        return out.reshape(V.shape[:-1] + (S, A))


def as_sparse(T: np.ndarray | SparseT) -> SparseT:
    return T if isinstance(T, SparseT) else SparseT.from_dense(T)


# --------------------------------------------------------------------------------------------
# compiled kernels


@nb.njit(cache=True, nogil=True)
def expected_next(tk, V, out):  # type: ignore[no-untyped-def]
    """out[s, a] = sum_s' T[s, a, s'] V[s'] (compressed rows)."""
    indptr, indices, data = tk[0], tk[1], tk[2]
    S, A = out.shape
    for s in range(S):
        for a in range(A):
            r = s * A + a
            acc = 0.0
            for e in range(indptr[r], indptr[r + 1]):
                acc += data[e] * V[indices[e]]
            out[s, a] = acc


@nb.njit(cache=True, nogil=True)
def policy_iteration_kernel(tk, R, gamma, Q, V, cont, lu, rhs, pol):  # type: ignore[no-untyped-def]
    """Howard's policy iteration with exact sparse-LU policy evaluation; fills Q, V, pol.

    ``cont`` receives ``sum_s' T V*`` (so ``Q = R + gamma cont``); ``lu`` (lu_nnz,) and
    ``rhs`` (S,) are workspace.  Starts from the myopic policy argmax_a R(s, a).  Returns the
    number of policy evaluations (-1 if MAX_PI_ITER was reached).
    """
    (indptr, indices, data, ent, diag, k_ptr, l_pos, l_row, u_ptr, u_pos, u_col, upd_ptr,
     upd_pos) = tk
    S, A = R.shape
    for s in range(S):
        best = 0
        for a in range(1, A):
            if R[s, a] > R[s, best]:
                best = a
        pol[s] = best
    for it in range(1, MAX_PI_ITER + 1):
        # I - gamma P_pi on the fixed pattern, right-hand side R_pi
        lu[:] = 0.0
        for s in range(S):
            lu[diag[s]] += 1.0
            r = s * A + pol[s]
            for e in range(indptr[r], indptr[r + 1]):
                lu[ent[e]] -= gamma * data[e]
            rhs[s] = R[s, pol[s]]
        # LU (no pivoting) with forward elimination of rhs
        for k in range(S):
            inv = 1.0 / lu[diag[k]]
            u0 = u_ptr[k]
            nu = u_ptr[k + 1] - u0
            for t in range(k_ptr[k], k_ptr[k + 1]):
                lik = lu[l_pos[t]]
                if lik != 0.0:
                    lik *= inv
                    p0 = upd_ptr[t]
                    for q in range(nu):
                        lu[upd_pos[p0 + q]] -= lik * lu[u_pos[u0 + q]]
                    rhs[l_row[t]] -= lik * rhs[k]
        for k in range(S - 1, -1, -1):
            acc = rhs[k]
            for q in range(u_ptr[k], u_ptr[k + 1]):
                acc -= lu[u_pos[q]] * V[u_col[q]]
            V[k] = acc / lu[diag[k]]
        # greedy improvement
        changed = False
        for s in range(S):
            best_q = -np.inf
            best_a = 0
            for a in range(A):
                r = s * A + a
                acc = 0.0
                for e in range(indptr[r], indptr[r + 1]):
                    acc += data[e] * V[indices[e]]
                cont[s, a] = acc
                q = R[s, a] + gamma * acc
                Q[s, a] = q
                if q > best_q:
                    best_q = q
                    best_a = a
            if best_q > Q[s, pol[s]] + IMPROVE_TOL * (1.0 + abs(best_q)):
                pol[s] = best_a
                changed = True
        if not changed:
            return it
    return -1


@nb.njit(cache=True, nogil=True, parallel=True)
def _q_exact_batch(tk, R, gamma, lu_nnz):  # type: ignore[no-untyped-def]
    B, S, A = R.shape
    Q = np.empty((B, S, A))
    V = np.empty((B, S))
    pol = np.empty((B, S), dtype=np.int64)
    its = np.empty(B, dtype=np.int64)
    for b in nb.prange(B):
        cont = np.empty((S, A))
        lu = np.empty(lu_nnz)
        rhs = np.empty(S)
        its[b] = policy_iteration_kernel(tk, R[b], gamma, Q[b], V[b], cont, lu, rhs, pol[b])
    return Q, V, pol, its


@nb.njit(cache=True, nogil=True, parallel=True)
def _vi_batch(tk, R, gamma, eps, max_iter):  # type: ignore[no-untyped-def]
    B, S, A = R.shape
    Q = np.empty((B, S, A))
    Vout = np.empty((B, S))
    sweeps = np.empty(B, dtype=np.int64)
    tol = eps * (1.0 - gamma) / gamma
    for b in nb.prange(B):
        V = np.zeros(S)
        Vn = np.empty(S)
        cont = np.empty((S, A))
        sweeps[b] = -1
        for it in range(1, max_iter + 1):
            expected_next(tk, V, cont)
            delta = 0.0
            for s in range(S):
                m = -np.inf
                for a in range(A):
                    q = R[b, s, a] + gamma * cont[s, a]
                    if q > m:
                        m = q
                Vn[s] = m
                d = abs(m - V[s])
                if d > delta:
                    delta = d
            V[:] = Vn
            if delta < tol:
                sweeps[b] = it
                break
        expected_next(tk, V, cont)
        for s in range(S):
            for a in range(A):
                Q[b, s, a] = R[b, s, a] + gamma * cont[s, a]
        Vout[b] = V
    return Q, Vout, sweeps


# --------------------------------------------------------------------------------------------
# Python API


def _check_reward(R: np.ndarray, T: SparseT, batched: bool) -> np.ndarray:
    R = np.ascontiguousarray(R, dtype=np.float64)
    want = 3 if batched else 2
    if R.ndim != want or R.shape[-2:] != (T.n_states, T.n_actions):
        shape = "(B, S, A)" if batched else "(S, A)"
        raise ValueError(f"reward must have shape {shape} with (S, A) = "
                         f"{(T.n_states, T.n_actions)}, got {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError("reward must be finite")
    return R


def _check_gamma(gamma: float) -> float:
    gamma = float(gamma)
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must be in [0, 1), got {gamma}")
    return gamma


def solve_exact_batch(T: np.ndarray | SparseT, R: np.ndarray, gamma: float = 0.99
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Optimal (V, Q, greedy policy, policy evaluations) for a batch of rewards (B, S, A).

    Compiled, parallel over B (numba prange).  Exact up to round-off (policy iteration).
    """
    Tc = as_sparse(T)
    R = _check_reward(R, Tc, batched=True)
    Q, V, pol, its = _q_exact_batch(Tc.kernel_args(), R, _check_gamma(gamma), Tc.lu_nnz)
    if np.any(its < 0):
        raise RuntimeError(f"policy iteration did not converge in {MAX_PI_ITER} evaluations")
    return V, Q, pol, its


def q_exact_batch(T: np.ndarray | SparseT, R: np.ndarray, gamma: float = 0.99) -> np.ndarray:
    """Optimal Q for each reward of a batch (B, S, A) -> (B, S, A); see :func:`solve_exact_batch`."""
    return solve_exact_batch(T, R, gamma)[1]


def solve_exact(T: np.ndarray | SparseT, R: np.ndarray, gamma: float = 0.99
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Optimal (V, Q, greedy policy) of one reward (S, A) by policy iteration (exact)."""
    Tc = as_sparse(T)
    R = _check_reward(R, Tc, batched=False)
    V, Q, pol, _ = solve_exact_batch(Tc, R[None], gamma)
    return V[0], Q[0], pol[0]


def q_exact(T: np.ndarray | SparseT, R: np.ndarray, gamma: float = 0.99) -> np.ndarray:
    """Optimal Q(s, a) of one reward (S, A), exact (policy iteration with sparse LU solves)."""
    return solve_exact(T, R, gamma)[1]


def vi_batch(T: np.ndarray | SparseT, R: np.ndarray, gamma: float = 0.99, eps: float = 0.1,
             max_iter: int = 100_000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The thesis's value iteration (Fig 1.2/4.6), compiled and batched: (V, Q, sweeps).

    Same stopping rule and outputs as :func:`value_iteration`, one reward per batch row.
    """
    Tc = as_sparse(T)
    R = _check_reward(R, Tc, batched=True)
    Q, V, sweeps = _vi_batch(Tc.kernel_args(), R, _check_gamma(gamma), float(eps), int(max_iter))
    if np.any(sweeps < 0):
        raise RuntimeError(f"value iteration did not converge in {max_iter} sweeps")
    return V, Q, sweeps


def bellman_residual(T: np.ndarray | SparseT, R: np.ndarray, Q: np.ndarray,
                     gamma: float = 0.99) -> float:
    """max |Q - (R + gamma T max_a Q)| (the Bellman optimality equation, Eq 1.4)."""
    Tc = as_sparse(T)
    Q = np.asarray(Q, dtype=np.float64)
    V = Q.max(axis=-1)
    return float(np.max(np.abs(Q - (np.asarray(R) + gamma * Tc.expect(V)))))

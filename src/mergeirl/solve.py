"""MDP solvers and the softmax policy (thesis Eq 1.2-1.4, Fig 1.2, Fig 4.6; Eq 4.2 policy).

``value_iteration`` is the thesis's reference solver (dense, one reward at a time, Fig 4.6:
from V = 0 until max|V' - V| < eps (1 - gamma) / gamma, eps = 0.1).

The shipped path is exact and compiled:

* :class:`SparseT` holds, for each (s, a), its few reachable next states (the band: at most
  ``2 w + 1`` ids, w = 12 for the thesis's state space, and at most 6 nonzeros in practice)
  and the static fill pattern of the LU factors of ``I - gamma P_pi``.  That pattern is the same for every policy pi, because
  ``P_pi``'s nonzeros always lie inside the union over actions of T's nonzeros.
* :func:`solve_exact` / :func:`q_exact` / :func:`q_exact_batch` run Howard's policy
  iteration from a near-optimal start (one solve of the action-averaged model, then two
  Gauss-Seidel Bellman passes): evaluate the policy exactly with a sparse LU solve (no
  pivoting is needed:
  ``I - gamma P_pi`` is strictly diagonally dominant by rows for gamma < 1, and Gaussian
  elimination keeps that property), improve greedily, stop when no state gains more than
  ``1e-12 (1 + |Q|)``.  The result satisfies the Bellman optimality equation to round-off
  (about 1e-13 for rewards in [0, 1] at gamma = 0.99).
* :func:`vi_batch` is the thesis's value iteration, compiled and batched, for agreement
  checks.

Agreement bound (VI vs exact).  VI stops at V_k with ``|V_k - V_{k-1}| < eps (1-gamma)/gamma``,
so ``|V_k - V*| < eps``.  For rewards >= 0 (every prior reward) VI from V = 0 rises
monotonically, so ``0 <= V* - V_k < eps`` and the error of ``Q_vi = R + gamma T V_k``,
``e(s, a) = gamma sum_s' T (V* - V_k)``, lies in ``[0, gamma eps)``: its spread over the actions
of a state is below ``gamma eps``.  Softmax ignores a per-state shift, and by the mean value
theorem ``|softmax(x) - softmax(y)|_i <= p_i (1 - p_i) span(x - y) <= span(x - y) / 4``, so
``max |pi_vi - pi*| <= c gamma eps / 4`` (0.2475 at c = 10, eps = 0.1).  In practice V*'s
error is nearly constant over states and the policies agree far closer (max 0.008 at c = 10
over 300 prior rewards on the thesis's T; tests/test_solve.py checks 1e-2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

IMPROVE_TOL = 1e-12  # relative gain a state must show to switch action (prevents cycling)
MAX_PI_ITER = 500
INIT_SWEEPS = 2  # Gauss-Seidel passes that build the starting policy (0: myopic)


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
    """T[s, a, s'] as, for each (s, a), its ``width`` reachable next states, plus LU structure.

    ``nxt[s, a, k]`` / ``prob[s, a, k]`` are the next states and their probabilities, padded
    with (s, 0.0); ``self_prob[s, a] = T[s, a, s]``; ``bandwidth`` is the largest ``|s' - s|``.
    The LU fields describe a right-looking elimination of ``I - gamma P`` over the fixed fill
    pattern of the union over actions of T's nonzeros: ``ent[s, a, k]`` is the position in the
    packed LU array of entry (s, nxt[s, a, k]), ``diag`` the positions of the diagonal, and
    for pivot k, ``k_ptr`` delimits the rows i > k with L[i, k] != 0 (positions ``l_pos``, rows
    ``l_row``), ``u_ptr`` the columns j > k of U's row k (``u_pos``, ``u_col``), and per (k, i)
    ``upd_ptr``/``upd_pos`` the positions of (i, j) for those j.
    """

    n_states: int
    n_actions: int
    nxt: np.ndarray
    prob: np.ndarray
    self_prob: np.ndarray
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
    offsets: np.ndarray
    toff: np.ndarray

    @classmethod
    def from_dense(cls, T: np.ndarray) -> SparseT:
        """Compress a dense (S, A, S) transition model (entries > 0 are kept)."""
        T = np.asarray(T, dtype=np.float64)
        if T.ndim != 3 or T.shape[0] != T.shape[2]:
            raise ValueError(f"SparseT: T must have shape (S, A, S), got {T.shape}")
        if np.any(T < 0) or not np.all(np.isfinite(T)):
            raise ValueError("SparseT: T must be finite and non-negative")
        S, A, _ = T.shape
        nz = T > 0
        width = max(1, int(nz.sum(axis=2).max()))
        nxt = np.repeat(np.arange(S)[:, None, None], A, axis=1).repeat(width, axis=2)
        prob = np.zeros((S, A, width))
        src, act, dst = np.nonzero(nz)
        slot = np.zeros(S * A, dtype=np.int64)
        k = np.empty(src.size, dtype=np.int64)
        for e, r in enumerate(src * A + act):  # slot of each nonzero within its row
            k[e] = slot[r]
            slot[r] += 1
        nxt[src, act, k] = dst
        prob[src, act, k] = T[src, act, dst]
        bandwidth = int(np.max(np.abs(dst - src))) if dst.size else 0

        # Static fill pattern of the LU of I - gamma P_pi, the same for every pi.
        P = nz.any(axis=1) | np.eye(S, dtype=bool)
        for j in range(S):
            below = np.nonzero(P[j + 1:, j])[0] + j + 1
            right = P[j, j + 1:]
            if below.size and right.any():
                P[below, j + 1:] |= right
        ii, jj = np.nonzero(P)
        posmap = np.full((S, S), -1, dtype=np.int64)
        posmap[ii, jj] = np.arange(ii.size)
        k_ptr, l_pos, l_row, u_ptr, u_pos, u_col, upd_ptr, upd_pos = [0], [], [], [0], [], [], [0], []
        for j in range(S):
            below = np.nonzero(P[j + 1:, j])[0] + j + 1
            right = np.nonzero(P[j, j + 1:])[0] + j + 1  # type: ignore[assignment]
            u_pos.extend(posmap[j, right].tolist())
            u_col.extend(right.tolist())
            u_ptr.append(len(u_pos))
            for i in below:
                l_pos.append(int(posmap[i, j]))
                l_row.append(int(i))
                upd_pos.extend(posmap[i, right].tolist())
                upd_ptr.append(len(upd_pos))
            k_ptr.append(len(l_pos))

        def i64(x: list[int] | np.ndarray) -> np.ndarray:
            return np.asarray(x, dtype=np.int64)

        # the same T by offset: toff[o, a, s] = T[s, a, s + offsets[o]] (for vectorised sums)
        offsets = np.unique(dst - src) if dst.size else np.zeros(1, dtype=np.int64)
        toff = np.zeros((offsets.size, A, S))
        toff[np.searchsorted(offsets, dst - src), act, src] = T[src, act, dst]
        rows = np.arange(S)[:, None, None]
        return cls(n_states=S, n_actions=A, nxt=nxt, prob=prob,
                   self_prob=T[np.arange(S), :, np.arange(S)].copy(), bandwidth=bandwidth,
                   lu_nnz=int(ii.size), ent=posmap[rows, nxt],
                   diag=posmap[np.arange(S), np.arange(S)], k_ptr=i64(k_ptr), l_pos=i64(l_pos),
                   l_row=i64(l_row), u_ptr=i64(u_ptr), u_pos=i64(u_pos), u_col=i64(u_col),
                   upd_ptr=i64(upd_ptr), upd_pos=i64(upd_pos), offsets=offsets.astype(np.int64),
                   toff=toff)

    def kernel_args(self) -> tuple[np.ndarray, ...]:
        """The arrays the compiled kernels take, in their order."""
        return (self.nxt, self.prob, self.self_prob, self.ent, self.diag, self.k_ptr, self.l_pos,
                self.l_row, self.u_ptr, self.u_pos, self.u_col, self.upd_ptr, self.upd_pos,
                self.offsets, self.toff)

    def to_dense(self) -> np.ndarray:
        S, A = self.n_states, self.n_actions
        T = np.zeros((S, A, S))
        s, a, _ = np.indices(self.nxt.shape)
        np.add.at(T, (s, a, self.nxt), self.prob)
        return T

    def expect(self, V: np.ndarray) -> np.ndarray:
        """``sum_s' T[s, a, s'] V[..., s']`` for V of shape (..., S): shape (..., S, A)."""
        V = np.asarray(V, dtype=np.float64)
        return (self.prob * V[..., self.nxt]).sum(axis=-1)


def as_sparse(T: np.ndarray | SparseT) -> SparseT:
    return T if isinstance(T, SparseT) else SparseT.from_dense(T)


# --------------------------------------------------------------------------------------------
# compiled kernels


@nb.njit(cache=True, nogil=True)
def expected_next(tk, V, out):  # type: ignore[no-untyped-def]
    """out[s, a] = sum_s' T[s, a, s'] V[s']."""
    nxt, prob = tk[0], tk[1]
    S, A, K = nxt.shape
    for s in range(S):
        for a in range(A):
            acc = 0.0
            for k in range(K):
                acc += prob[s, a, k] * V[nxt[s, a, k]]
            out[s, a] = acc


@nb.njit(cache=True, nogil=True)
def expected_next_t(tk, V, Vp, contT):  # type: ignore[no-untyped-def]
    """contT[a, s] = sum_s' T[s, a, s'] V[s'] by offset: contiguous loops that vectorise.

    ``Vp`` (S + 2 W) is workspace, W the largest |offset|; it holds V with W zeros each side,
    so every index below is non-negative (which lets the compiler vectorise).
    """
    offs, toff = tk[13], tk[14]
    K, A, S = toff.shape
    W = (Vp.shape[0] - S) // 2
    for s in range(S):
        Vp[W + s] = V[s]
    contT[:] = 0.0
    for oi in range(K):
        Vo = Vp[W + offs[oi]: W + offs[oi] + S]
        for a in range(A):
            row = toff[oi, a]
            out = contT[a]
            for s in range(S):
                out[s] += row[s] * Vo[s]


@nb.njit(cache=True, nogil=True)
def band_halfwidth(tk):  # type: ignore[no-untyped-def]
    offs = tk[13]
    W = 0
    for o in offs:
        W = max(W, abs(o))
    return W


@nb.njit(cache=True, nogil=True)
def lu_factor(tk, lu):  # type: ignore[no-untyped-def]
    """Factor the packed matrix in ``lu`` in place (no pivoting); L's multipliers are kept."""
    diag, k_ptr, l_pos, u_ptr, u_pos, upd_ptr, upd_pos = (tk[4], tk[5], tk[6], tk[8], tk[9],
                                                         tk[11], tk[12])
    S = diag.shape[0]
    for k in range(S):
        inv = 1.0 / lu[diag[k]]
        u0 = u_ptr[k]
        nu = u_ptr[k + 1] - u0
        for t in range(k_ptr[k], k_ptr[k + 1]):
            lik = lu[l_pos[t]]
            if lik != 0.0:
                lik *= inv
                lu[l_pos[t]] = lik
                p0 = upd_ptr[t]
                for q in range(nu):
                    lu[upd_pos[p0 + q]] -= lik * lu[u_pos[u0 + q]]


@nb.njit(cache=True, nogil=True)
def lu_solve(tk, lu, b, x):  # type: ignore[no-untyped-def]
    """Solve with the factors of :func:`lu_factor`; ``b`` is overwritten, ``x`` receives the solution."""
    diag, k_ptr, l_pos, l_row, u_ptr, u_pos, u_col = (tk[4], tk[5], tk[6], tk[7], tk[8], tk[9],
                                                     tk[10])
    S = diag.shape[0]
    for k in range(S):
        bk = b[k]
        if bk != 0.0:
            for t in range(k_ptr[k], k_ptr[k + 1]):
                b[l_row[t]] -= lu[l_pos[t]] * bk
    for k in range(S - 1, -1, -1):
        acc = b[k]
        for q in range(u_ptr[k], u_ptr[k + 1]):
            acc -= lu[u_pos[q]] * x[u_col[q]]
        x[k] = acc / lu[diag[k]]


@nb.njit(cache=True, nogil=True)
def lu_solve_t(tk, lu, b, x):  # type: ignore[no-untyped-def]
    """Solve the transposed system ``(L U)^T x = b`` with the factors of :func:`lu_factor`
    (``U^T y = b`` forward, then ``L^T x = y`` backward); ``b`` is overwritten."""
    diag, k_ptr, l_pos, l_row, u_ptr, u_pos, u_col = (tk[4], tk[5], tk[6], tk[7], tk[8], tk[9],
                                                     tk[10])
    S = diag.shape[0]
    for k in range(S):  # row k of U^T is U's column k: U's row k feeds the later rows
        yk = b[k] / lu[diag[k]]
        b[k] = yk
        if yk != 0.0:
            for q in range(u_ptr[k], u_ptr[k + 1]):
                b[u_col[q]] -= lu[u_pos[q]] * yk
    for k in range(S - 1, -1, -1):  # L^T is unit upper triangular; L's column k is its row k
        acc = b[k]
        for t in range(k_ptr[k], k_ptr[k + 1]):
            acc -= lu[l_pos[t]] * x[l_row[t]]
        x[k] = acc


@nb.njit(cache=True, nogil=True)
def mean_factor(tk, gamma, lu_bar):  # type: ignore[no-untyped-def]
    """LU of ``I - gamma Pbar`` with ``Pbar = mean_a T(., a, .)`` (the initial guess's model)."""
    prob, ent, diag = tk[1], tk[3], tk[4]
    S, A, K = prob.shape
    lu_bar[:] = 0.0
    for s in range(S):
        lu_bar[diag[s]] += 1.0
        for a in range(A):
            for k in range(K):
                lu_bar[ent[s, a, k]] -= gamma * prob[s, a, k] / A
    lu_factor(tk, lu_bar)


@nb.njit(cache=True, nogil=True)
def _initial_policy(tk, R, gamma, lu_bar, sweeps, V, rhs, pol, inv):  # type: ignore[no-untyped-def]
    """A near-optimal starting policy for policy iteration.

    V0 solves ``V = max_a R + gamma Pbar V`` (one solve with the prebuilt ``lu_bar``), then
    ``sweeps`` Gauss-Seidel Bellman passes, alternating direction, each with the self-loop
    eliminated (for fixed neighbours, ``V(s) = max_a (R + gamma sum_{s' != s} T V) /
    (1 - gamma T(s, a, s))`` is the exact fixed point at s), whose argmax is the policy.
    With ``sweeps = 0`` the policy is myopic, argmax_a R(s, a).  ``inv`` (S, A) is workspace.
    """
    nxt, prob, self_prob = tk[0], tk[1], tk[2]
    S, A, K = nxt.shape
    for s in range(S):
        best = 0
        for a in range(1, A):
            if R[s, a] > R[s, best]:
                best = a
        pol[s] = best
        rhs[s] = R[s, best]
    if sweeps <= 0:
        return
    lu_solve(tk, lu_bar, rhs, V)
    for s in range(S):  # divisions once, not once per sweep
        for a in range(A):
            inv[s, a] = 1.0 / (1.0 - gamma * self_prob[s, a])
    for sweep in range(sweeps):
        for step in range(S):
            s = step if sweep % 2 == 0 else S - 1 - step
            best_v = -np.inf
            best_a = 0
            vs = V[s]
            for a in range(A):
                acc = 0.0
                for k in range(K):
                    acc += prob[s, a, k] * V[nxt[s, a, k]]
                v = (R[s, a] + gamma * (acc - self_prob[s, a] * vs)) * inv[s, a]
                if v > best_v:
                    best_v = v
                    best_a = a
            V[s] = best_v
            pol[s] = best_a


@nb.njit(cache=True, nogil=True)
def policy_iteration_kernel(tk, R, gamma, lu_bar, sweeps, Q, V, cont, lu, rhs, pol):  # type: ignore[no-untyped-def]
    """Howard's policy iteration with exact sparse-LU policy evaluation; fills Q, V, pol.

    Starts from :func:`_initial_policy`.  ``cont`` receives ``sum_s' T V*`` (so ``Q = R +
    gamma cont``); ``lu`` (lu_nnz,) and ``rhs`` (S,) are workspace.  Returns the number of
    policy evaluations (-1 if MAX_PI_ITER was reached).
    """
    nxt, prob, ent, diag = tk[0], tk[1], tk[3], tk[4]
    S, A, K = nxt.shape
    Vp = np.zeros(S + 2 * band_halfwidth(tk))
    contT = np.empty((A, S))
    _initial_policy(tk, R, gamma, lu_bar, sweeps, V, rhs, pol, cont)
    for it in range(1, MAX_PI_ITER + 1):
        lu[:] = 0.0  # I - gamma P_pi on the fixed pattern, right-hand side R_pi
        for s in range(S):
            a = pol[s]
            lu[diag[s]] += 1.0
            for k in range(K):
                lu[ent[s, a, k]] -= gamma * prob[s, a, k]
            rhs[s] = R[s, a]
        lu_factor(tk, lu)
        lu_solve(tk, lu, rhs, V)
        expected_next_t(tk, V, Vp, contT)
        changed = False
        for s in range(S):  # greedy improvement
            best_q = -np.inf
            best_a = 0
            for a in range(A):
                acc = contT[a, s]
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


# serial: every caller solves a handful of rewards (a run's tasks, one posterior draw's), where
# numba's parallel loop gained nothing and cost 5 s of compilation on a fresh install
@nb.njit(cache=True, nogil=True)
def _q_exact_batch(tk, R, gamma, lu_nnz, sweeps):  # type: ignore[no-untyped-def]
    B, S, A = R.shape
    Q = np.empty((B, S, A))
    V = np.empty((B, S))
    pol = np.empty((B, S), dtype=np.int64)
    its = np.empty(B, dtype=np.int64)
    lu_bar = np.empty(lu_nnz)
    mean_factor(tk, gamma, lu_bar)
    for b in range(B):
        cont = np.empty((S, A))
        lu = np.empty(lu_nnz)
        rhs = np.empty(S)
        its[b] = policy_iteration_kernel(tk, R[b], gamma, lu_bar, sweeps, Q[b], V[b], cont, lu,
                                         rhs, pol[b])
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


def solve_exact_batch(T: np.ndarray | SparseT, R: np.ndarray, gamma: float = 0.99, *,
                      sweeps: int | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Optimal (V, Q, greedy policy, policy evaluations) for a batch of rewards (B, S, A).

    Compiled (one reward after another).  Exact up to round-off (policy iteration).
    """
    Tc = as_sparse(T)
    R = _check_reward(R, Tc, batched=True)
    Q, V, pol, its = _q_exact_batch(Tc.kernel_args(), R, _check_gamma(gamma), Tc.lu_nnz,
                                    int(INIT_SWEEPS if sweeps is None else sweeps))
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

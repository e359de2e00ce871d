"""MDP solvers and the softmax policy (thesis Eq 1.2-1.4, Fig 1.2; Eq 4.x policy).

``value_iteration`` is the thesis's reference solver (dense, one reward at a time).
"""

from __future__ import annotations

import numpy as np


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

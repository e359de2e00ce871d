"""The structured reward model: hierarchical value-space IRL, sampled by NUTS (beyond the thesis).

Model (per section m = 1..M; Bajgar et al. 2024, "Walking the values in Bayesian inverse
reinforcement learning", for sampling in value space instead of reward space)
----------------------------------------------------------------------------------------
* ``V_m`` -- one value per state, mean zero over states;
* ``kappa_m(a)`` -- a per-action cost, centred over actions;
* ``eta_m(s, a)`` -- state-dependent action preferences, centred over actions in every
  state, one smooth field over the (gap, relvel) grid per component (polynomial degree in
  the acceleration, by default);
* logits ``l_m(s, a) = kappa_m(a) + eta_m(s, a) + gamma sum_s' T(s'|s, a) V_m(s')``,
  policy ``pi_m = softmax_a l_m``, log-likelihood ``temper * sum N_m log pi_m``.
  With ``hold_frames = k`` > 1 the model is that of ``mergeirl.mdp.held(mdp, k)``: an
  action held for k frames, ``gamma^k T_a^k`` in place of ``gamma T`` everywhere below.

Gauges.  Softmax ignores a per-state constant, so (i) the action-mean of ``eta_m(s, .)``
and of ``kappa_m`` are not identified by the likelihood: both are centred over actions,
written in an orthonormal basis ``H`` (A x (A-1), columns orthogonal to 1; :func:`action_basis`)
as ``eta_m(s, .) = H e_m(s)``, ``kappa_m = H k_m``; (ii) a constant added to ``V_m`` shifts
every logit of a state equally (rows of T sum to 1): ``V_m`` is projected to mean zero.
What the data identify is the policy, i.e. the centred logits
``h_m(s) = H^T l_m(s, .) = k_m + e_m(s) + gamma H^T (T V_m)(s, .)`` at the visited cells.
``V_m`` itself (the reward-shaping direction: ``V -> V + phi`` with ``eta -> eta - gamma
T phi`` leaves every logit unchanged) is pinned only by the prior.

Prior.  Each field (``V`` and each component of ``eta`` in the basis H) is a Gaussian
Markov random field over the n_gap x n_relvel grid with precision ``R + ridge I`` (R: the
first-order random walk over 4-neighbour cells, Rue & Held 2005 Sec. 3.3.2, its pairs
along gap weighted ``rho^(1/2)`` and along relvel ``rho^(-1/2)``; the ridge makes it
proper).  The anisotropy rho is shared by every field and chosen by empirical Bayes with
the scales (``anisotropy = None``, the default; prior log rho ~ N(0, 2^2)): a driver's
preferences change faster from one relvel bin to the next (10 ft/s) than from one gap bin
to the next (14 ft), and one isotropic smoothness would have to follow the rougher
direction.  Sections share strength by ``X_m = Xbar + tau_X Z_m``, ``Xbar =
sigma_X Zbar`` (Zbar, Z_m standard GMRF draws), i.e. ``Cov(X_m, X_m') = (sigma_X^2 +
tau_X^2 [m = m']) (R + ridge I)^-1``; likewise ``k_m = kbar + tau_kappa z_m``, ``kbar =
sigma_kappa zbar`` with iid normal components.  Scales are half-normal(``scale_prior``).
The action basis (:func:`action_basis`): with ``action_prior="ordered"`` (the default) H
holds the orthogonal polynomials of degree d = 1..A-1 in the actions' accelerations and
component d of ``eta`` has its own pair (``sigma_eta_d``, ``tau_eta_d``); empirical Bayes
shrinks the degrees the data do not need, so a preference smooth in the acceleration is
learnt from few frames (a per-degree variance is the discrete analogue of a smoothness
prior across actions).  ``"exchangeable"``: Helmert's basis with one pair for every
component (the prior is then the same in any orthonormal basis).

The reward is derived exactly per draw, ``r_m = u_m(s) + kappa_m(a) + eta_m(s, a)`` with
``u_m = V_m - logsumexp_a l_m`` (``soft=True``, MaxEnt, the default) or ``V_m - max_a
l_m`` (``soft=False``).  Then ``r + gamma T V = u + l``, so ``V = logsumexp_a(r + gamma T
V)`` (soft value iteration's fixed point) and ``pi = softmax(r + gamma T V)``; in the
max form ``V = max_a(r + gamma T V)``: V is the optimal value of r and ``Q* = u + l``,
whose softmax with c = 1 is the policy (both checked in tests/test_structured.py).

Coordinates NUTS sees (what measurement changed, and why)
---------------------------------------------------------
On thesis-size data (about 470,000 frames, 3 sections, 277 visited (section, state) cells)
the likelihood pins the visited cells' centred logits to 0.01-0.5 while the prior leaves
V, the unvisited cells and the shaping direction at the prior's scale: in prior-whitened
coordinates the posterior is thin and tilted, so a diagonal mass matrix cannot fit it (the
``scales="sample"`` chart below).  Two exact steps remove that:

1. Marginalisation.  Everything but the likelihood is Gaussian, and the likelihood
   depends only on ``h_vis`` (the centred logits of the visited cells).  So the
   posterior factorises exactly as ``p(h_vis | N) p(rest | h_vis)``, where ``p(h_vis |
   N) ~ exp(temper loglik(h_vis)) N(h_vis; 0, Sigma_h)`` with ``Sigma_h`` the prior's
   marginal covariance of ``h_vis`` (linear in the variances), and ``rest = (V_m,
   h_m at unvisited cells)`` given ``h_vis`` is Gaussian with a covariance that does not
   depend on ``h_vis``.  NUTS samples ``h_vis`` (1,662 numbers on the benchmark);
   :func:`build`'s ``derive`` draws the rest exactly from its Gaussian conditional, once
   per draw (seeded by the draws).
2. Laplace whitening.  ``h_vis = h* + L^-T z`` with ``h*`` the posterior mode and ``L L^T
   = temper F(h*) + Sigma_h^-1`` (F the multinomial Fisher information, block-diagonal per
   cell).  The potential in z is ``1/2 |z|^2`` plus the likelihood's Taylor remainder
   beyond second order at ``h*``: close to standard normal.  The map is affine (constant
   Jacobian), so the target is exactly the posterior.

3. Rao-Blackwellised predictive.  A cell's policy depends on its centred logits alone,
   and an unvisited cell's given ``h_vis`` is Gaussian (:func:`unvisited_marginals`);
   ``derive`` keeps one conditional draw per NUTS draw as the posterior draw, and adds
   ``policy_predictive``, the mean of the policy over ``predictive_draws`` more, in
   antithetic pairs (:func:`predictive_policy`), whose average is the posterior mean
   policy of the fit: the same expectation with far less Monte Carlo error where no frame
   informs the cell.

The price is one dense triangular product per gradient (``L^-T z`` and its transpose), not
a sparse one; per effective draw it is still far cheaper than the sparse chart (below).
What this gives on thesis-size data, and why the default runs 1,000 draws a chain, is
measured in docs/inference.md ("The structured model").

Scales.  With the scales sampled, the whitening above would change with every draw (and
the prior-only directions form Neal's funnel in them; Betancourt & Girolami 2015); the
default ``scales="fixed"`` sets them by empirical Bayes: the MAP of the log-scales under
their half-normal prior of the Laplace approximation of ``log p(N | scales)``, with the
field integrated out (gradient by the envelope theorem, ignoring the third derivative of
the log-likelihood in ``log|F + Q|``; L-BFGS-B with its first step one unit of log-variance,
each inner Newton solve warm-started from the previous mode, ``eb_maxiter`` iterations: the
policy at visited cells hardly moves with the scales).  ``scale_values`` sets them by hand (SBC, tests); the anisotropy is then still chosen
by empirical Bayes, alone, unless ``anisotropy`` fixes it.  Its gradient is the scales'
formula with the patterns' derivatives in log rho (:func:`base_blocks` with
``derivative=True``).
The scales are then constants (``Density.scale_names`` is empty, ``derive`` still
returns them per draw); ``prepare`` reports them with an approximate sd of each
log-scale (L-BFGS's inverse-Hessian estimate; indicative only).  A large ``tau_eta``
against ``sigma_eta`` is the sections differing (the thesis's hypothesis); a large
``sigma_V`` says only that the prior does not forbid values: V is identified only through
the shaping direction's prior.

``scales="sample"`` samples everything (non-centred: standard normal GMRF coordinates
through the eigenbasis of ``R + ridge I``, all cells, ``Xbar`` and the log-scales, 4,342
numbers on the benchmark) with sparse ``T V`` products; it is the chart the issue
proposed, kept for comparison and for small problems.  On thesis-size data it does not
mix, as the argument above predicts (docs/inference.md).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import linalg as sla
from scipy import optimize

from mergeirl.errors import InputError
from mergeirl.inference import nuts
from mergeirl.inference.nuts import Density
from mergeirl.inference.options import SCALE_MODES, StructuredOptions
from mergeirl.mdp import MDP, held

__all__ = ["SCALE_MODES", "SCALE_NAMES", "Density", "StructuredOptions", "action_basis", "build",
           "fit", "prepare", "scale_names"]

SCALE_NAMES = ("sigma_V", "tau_V", "sigma_eta", "tau_eta", "sigma_kappa", "tau_kappa")
EB_FTOL = 0.05  # nats of the Laplace log marginal: smaller gains do not move the policy
EB_PATIENCE = 2  # iterations
JITTER = 1e-10  # relative, added to diagonals whose Cholesky would be singular to round-off
# BLAS threads of prepare (empirical Bayes, the whitening): one, as in the chains.  The
# scales are then the same bits whatever the machine's cores (more threads round the
# factorisations differently, and NUTS turns that into other draws); and on two cores it
# is faster: numpy's and scipy's OpenBLAS each spin their idle threads for a while after a
# call, and two libraries taking turns with two threads each fought for the cores (the
# demo's prepare took 11.8 s, 9.4 s on one thread)
PREPARE_BLAS_THREADS = 1
# the grid's anisotropy rho (neighbours along gap agree rho times more than along relvel):
# log rho ~ N(0, 2^2) when empirical Bayes chooses it, within [1/ANISOTROPY_MAX, ANISOTROPY_MAX]
ANISOTROPY_PRIOR_SD = 2.0
ANISOTROPY_MAX = 1000.0


# ------------------------------------------------------------------------------------------
# prior building blocks


def rw1_parts(n_gap: int, n_relvel: int) -> tuple[np.ndarray, np.ndarray]:
    """The first-order random walk's structure matrices along gap and along relvel (Rue &
    Held 2005, Eq 3.30): ``x^T R_gap x`` sums ``(x_s - x_t)^2`` over the neighbour pairs that
    differ in the gap bin, ``x^T R_relvel x`` over those that differ in the relvel bin;
    state ``s = g * n_relvel + v``."""
    S = n_gap * n_relvel
    Rg, Rv = np.zeros((S, S)), np.zeros((S, S))
    for g in range(n_gap):
        for v in range(n_relvel):
            s = g * n_relvel + v
            for R, t in ((Rg, (s + n_relvel) if g + 1 < n_gap else None),
                         (Rv, (s + 1) if v + 1 < n_relvel else None)):
                if t is not None:
                    R[s, s] += 1.0
                    R[t, t] += 1.0
                    R[s, t] = R[t, s] = -1.0
    return Rg, Rv


def rw1_structure(n_gap: int, n_relvel: int, anisotropy: float = 1.0) -> np.ndarray:
    """Structure matrix of the first-order random walk on the grid,
    ``R = rho^(1/2) R_gap + rho^(-1/2) R_relvel`` (:func:`rw1_parts`) with ``rho =
    anisotropy``: rho > 1 asks neighbours along gap to agree more than neighbours along
    relvel (the weights' geometric mean stays 1, so the field's overall scale is the
    variances' alone).  ``rho = 1``: ``R[s, s]`` = number of 4-neighbours, ``R[s, t] = -1``
    for neighbours (Rue & Held 2005, Eq 3.30).
    """
    Rg, Rv = rw1_parts(n_gap, n_relvel)
    w = float(np.sqrt(anisotropy))
    return w * Rg + Rv / w


def helmert(n: int) -> np.ndarray:
    """An orthonormal basis (n x (n-1)) of the vectors that sum to zero (Helmert's)."""
    H = np.zeros((n, n - 1))
    for j in range(1, n):
        H[:j, j - 1] = 1.0 / np.sqrt(j * (j + 1))
        H[j, j - 1] = -j / np.sqrt(j * (j + 1))
    return H


def action_basis(centres: np.ndarray, ordered: bool) -> np.ndarray:
    """Orthonormal basis (A x (A-1)) of the action-centred vectors.

    ``ordered=False``: Helmert's (:func:`helmert`); with iid components the prior is the
    same in any orthonormal basis (exchangeable actions).  ``ordered=True``: the discrete
    orthogonal polynomials of degrees 1..A-1 in the actions' accelerations ``centres``
    (Gram polynomials; Forsythe 1957), column d-1 of degree d with a positive leading
    coefficient, so that each degree can have its own scale: a driver's preference over
    accelerations is smooth when the low degrees carry it.
    """
    c = np.asarray(centres, dtype=np.float64)
    A = c.size
    if not ordered:
        return helmert(A)
    if A < 2 or np.unique(c).size != A:
        raise InputError(f"structured model: the action prior \"ordered\" needs {A} distinct "
                         f"action accelerations, got {c.tolist()}")
    x = (c - c.mean()) / c.std()
    Q, Rq = np.linalg.qr(np.vander(x, A, increasing=True))
    Q = Q * np.sign(np.diag(Rq))  # leading coefficient of every degree positive
    return Q[:, 1:]


def scale_names(n_eta: int = 1) -> tuple[str, ...]:
    """The scales' names: :data:`SCALE_NAMES` for one action-preference pair, else
    ``sigma_eta_d``, ``tau_eta_d`` for each polynomial degree d = 1..n_eta."""
    if n_eta == 1:
        return SCALE_NAMES
    eta = tuple(f"{w}_eta_{d}" for d in range(1, n_eta + 1) for w in ("sigma", "tau"))
    return ("sigma_V", "tau_V", *eta, "sigma_kappa", "tau_kappa")


def pooling(sigma: float, tau: float, M: int) -> np.ndarray:
    """Between-section covariance of ``X_m = sigma Zbar + tau Z_m``: sigma^2 11^T + tau^2 I."""
    return sigma**2 * np.ones((M, M)) + tau**2 * np.eye(M)


def grid_covariance(n_gap: int, n_relvel: int, ridge: float, anisotropy: float = 1.0
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``Sigma = (R + ridge I)^-1`` (R: :func:`rw1_structure` with ``anisotropy`` rho) and
    its derivative in log rho, ``-Sigma R' Sigma`` with ``R' = (rho^(1/2) R_gap -
    rho^(-1/2) R_relvel) / 2``."""
    Rg, Rv = rw1_parts(n_gap, n_relvel)
    w = float(np.sqrt(anisotropy))
    Sig = np.linalg.inv(w * Rg + Rv / w + ridge * np.eye(Rg.shape[0]))
    Sig = 0.5 * (Sig + Sig.T)
    dSig = -Sig @ (0.5 * (w * Rg - Rv / w)) @ Sig
    return Sig, 0.5 * (dSig + dSig.T)


def base_blocks(T: np.ndarray, gamma: float, n_gap: int, n_relvel: int, ridge: float,
                centres: np.ndarray | None = None, ordered: bool = False,
                anisotropy: float = 1.0, derivative: bool = False
                ) -> dict[str, np.ndarray]:
    """Unit-scale prior covariances of (V, h) within one section pair.

    With ``Sigma = (R + ridge I)^-1`` (:func:`grid_covariance`), ``Sigma_V = P Sigma P``
    (P centres over states), H the action basis (:func:`action_basis`) and ``G[(s, i), s']
    = sum_a H[a, i] T[s, a, s']`` (so ``H^T (T V)(s) = (G V)(s, .)``): ``KV = Sigma_V``,
    ``KhV = gamma G Sigma_V``, ``KhhV = gamma^2 G Sigma_V G^T`` (V's share of Cov(h)),
    ``Sig`` and ``Eeta`` (n_eta, K, K), eta's shares being ``Sigma (x) Eeta[j]``
    (:func:`eta_block`): ``Eeta = [I]`` (exchangeable) or ``[e_d e_d^T for each degree d]``
    (ordered), and ``Kk = 11^T (x) I`` (kappa's share).  ``derivative=True``: the same
    blocks' derivatives in log ``anisotropy`` (each block is linear in Sigma; ``Kk`` does
    not depend on it: zeros).
    """
    S, A, _ = T.shape
    K = A - 1
    Sig, dSig = grid_covariance(n_gap, n_relvel, ridge, anisotropy)
    if derivative:
        Sig = dSig
    P = np.eye(S) - 1.0 / S
    SigV = P @ Sig @ P
    H = action_basis(np.arange(A, dtype=np.float64) if centres is None else centres, ordered)
    G = np.einsum("ai,sat->sit", H, T).reshape(S * K, S)
    KhV = gamma * G @ SigV
    eye = np.eye(K)
    Eeta = np.stack([np.outer(e, e) for e in eye]) if ordered else eye[None]
    Kk = np.zeros((S * K, S * K)) if derivative else np.kron(np.ones((S, S)), np.eye(K))
    return {"KV": SigV, "KhV": KhV, "KhhV": gamma * KhV @ G.T, "Sig": Sig, "Eeta": Eeta,
            "Kk": Kk, "H": H}


@dataclass(frozen=True)
class Pattern:
    """One unit covariance pattern of the visited cells' centred logits (C K entries, cell
    major): ``dense`` (C K, C K), or the Kronecker product of ``G`` (C, C) over the cells
    and ``E`` (K, K) over the action basis's components, ``X[(c, i), (c', j)] = G[c, c']
    E[i, j]`` (every pattern but V's is one: eta's are the grid covariance times a
    component group, kappa's all ones times the identity)."""

    dense: np.ndarray | None = None
    G: np.ndarray | None = None
    E: np.ndarray | None = None

    def nonzero(self) -> list[tuple[int, int, float]]:
        assert self.E is not None
        i, j = np.nonzero(self.E)
        return [(int(x), int(y), float(self.E[x, y])) for x, y in zip(i, j, strict=True)]

    def add_to(self, Sig: np.ndarray, coef: float, K: int) -> None:
        """``Sig += coef X`` in place."""
        if self.dense is not None:
            Sig += coef * self.dense
            return
        assert self.G is not None
        C = self.G.shape[0]
        S4 = Sig.reshape(C, K, C, K)
        for i, j, e in self.nonzero():
            S4[:, i, :, j] += (coef * e) * self.G

    def quad(self, a: np.ndarray) -> float:
        """``a^T X a``."""
        if self.dense is not None:
            return float(a @ self.dense @ a)
        assert self.G is not None and self.E is not None
        A = a.reshape(self.G.shape[0], -1)
        return float(np.sum((self.G @ A) * (A @ self.E)))

    def inner(self, W: np.ndarray) -> float:
        """``<X, W>`` (Frobenius)."""
        if self.dense is not None:
            return float(np.vdot(self.dense, W))
        assert self.G is not None
        C = self.G.shape[0]
        W4 = W.reshape(C, W.shape[0] // C, C, W.shape[0] // C)
        return float(sum(e * np.vdot(self.G, W4[:, i, :, j]) for i, j, e in self.nonzero()))


def pattern_sum(patterns: list[Pattern], coefs: np.ndarray, size: int, K: int) -> np.ndarray:
    """``sum_j coefs_j X_j`` as a dense (size, size) matrix."""
    Sig = np.zeros((size, size))
    for p, c in zip(patterns, coefs, strict=True):
        p.add_to(Sig, float(c), K)
    return Sig


def visited_patterns(blocks: dict[str, np.ndarray], vis_m: np.ndarray, vis_s: np.ndarray,
                     values: bool = True) -> list[Pattern]:
    """The unit covariance patterns of the visited cells' centred logits ``h_vis``, two per
    scale pair (the pair's block over all visited cells, and over pairs in one section), in
    the order of :func:`scale_names` (V's two dropped with ``values=False``): ``Cov(h_vis)
    = sum_j scale_j^2 X_j``.  Of :func:`base_blocks`'s derivatives, kappa's patterns (which
    do not depend on the grid) are zero, as their ``Kk``."""
    K = blocks["H"].shape[1]
    C = vis_s.size
    si = (vis_s[:, None] * K + np.arange(K)).ravel()
    same_c = (vis_m[:, None] == vis_m[None, :]).astype(np.float64)
    out: list[Pattern] = []
    if values:
        same = np.repeat(np.repeat(same_c, K, axis=0), K, axis=1)
        X = blocks["KhhV"][np.ix_(si, si)]
        out += [Pattern(dense=X), Pattern(dense=X * same)]
    Sig_c = blocks["Sig"][np.ix_(vis_s, vis_s)]
    for E in blocks["Eeta"]:
        out += [Pattern(G=Sig_c, E=E), Pattern(G=Sig_c * same_c, E=E)]
    ones = np.full((C, C), 1.0 if blocks["Kk"].any() else 0.0)
    out += [Pattern(G=ones, E=np.eye(K)), Pattern(G=ones * same_c, E=np.eye(K))]
    return out


def eta_block(blocks: dict[str, np.ndarray], j: int, idx: np.ndarray | None = None
              ) -> np.ndarray:
    """Unit-scale covariance ``Sigma (x) Eeta[j]`` of eta's component group j over h's
    entries (state-major, s K + i), or over the entries ``idx`` only (without forming the
    rest)."""
    Sig, E = blocks["Sig"], blocks["Eeta"][j]
    if idx is None:
        return np.kron(Sig, E)
    K = E.shape[0]
    return Sig[np.ix_(idx // K, idx // K)] * E[np.ix_(idx % K, idx % K)]


def joint_covariance(blocks: dict[str, np.ndarray], var: np.ndarray, M: int) -> np.ndarray:
    """Prior covariance of ``y = (V_1..V_M, h_1..h_M)`` (h_m flattened state-major) for the
    variances ``var`` = squares of the scales in the order of :func:`scale_names`."""
    s = np.sqrt(np.asarray(var, dtype=np.float64))
    n_eta = blocks["Eeta"].shape[0]
    if s.size != 2 * (n_eta + 2):
        raise ValueError(f"joint_covariance: {s.size} variances for {n_eta} "
                         f"action-preference blocks (want {2 * (n_eta + 2)})")
    CV, Ck = pooling(s[0], s[1], M), pooling(s[-2], s[-1], M)
    VV = np.kron(CV, blocks["KV"])
    hV = np.kron(CV, blocks["KhV"])
    hh = np.kron(CV, blocks["KhhV"]) + np.kron(Ck, blocks["Kk"])
    for j in range(n_eta):
        hh += np.kron(pooling(s[2 + 2 * j], s[3 + 2 * j], M), eta_block(blocks, j))
    return np.block([[VV, hV.T], [hV, hh]])


# ------------------------------------------------------------------------------------------
# likelihood in centred-logit coordinates (numpy; the JAX copy is in build)


def loglik_parts(h: np.ndarray, n: np.ndarray, H: np.ndarray
                 ) -> tuple[float, np.ndarray, np.ndarray]:
    """Log-likelihood ``sum_c n_c . log softmax(H h_c)``, its gradient in h and the Fisher
    information ``n_c H^T (diag p - p p^T) H`` per cell (C, K, K); h is (C, K), n is (C, A)."""
    logits = h @ H.T
    lse = np.logaddexp.reduce(logits, axis=1, keepdims=True)
    logp = logits - lse
    p = np.exp(logp)
    tot = n.sum(axis=1)
    ll = float((n * logp).sum())
    grad = (n - tot[:, None] * p) @ H
    Hp = p[:, :, None] * H[None]  # (C, A, K)
    F = tot[:, None, None] * (np.einsum("ak,cal->ckl", H, Hp)
                              - np.einsum("ck,cl->ckl", Hp.sum(1), Hp.sum(1)))
    return ll, grad, F


def _blockdiag(F: np.ndarray) -> np.ndarray:
    C, K, _ = F.shape
    out = np.zeros((C * K, C * K))
    for c in range(C):
        out[c * K:(c + 1) * K, c * K:(c + 1) * K] = F[c]
    return out


def _potrf(A: np.ndarray) -> tuple[np.ndarray, int]:
    # LAPACK on the Fortran-ordered view: A is symmetric, so A.T is A without the copy
    # (numpy's cholesky, and scipy's on a C-ordered array, transpose a copy first: half
    # or more of their time at the sizes of empirical Bayes)
    At = A.T if A.flags.c_contiguous else A
    return sla.lapack.dpotrf(At, lower=1, clean=1, overwrite_a=0)


def _chol(A: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of the symmetric positive-definite ``A`` (Fortran-ordered),
    retried with a relative :data:`JITTER` on the diagonal where round-off makes it
    singular."""
    L, info = _potrf(A)
    if info == 0:
        return L
    L, info = _potrf(A + JITTER * np.mean(np.diag(A)) * np.eye(A.shape[0]))
    if info != 0:
        raise np.linalg.LinAlgError("matrix is not positive definite")
    return L


def _chol_inverse(L: np.ndarray) -> np.ndarray:
    """``(L L^T)^-1`` from the lower Cholesky factor (LAPACK potri: a third of the work of
    solving against the identity)."""
    inv, info = sla.lapack.dpotri(L, lower=1)
    if info != 0:
        return sla.cho_solve((L, True), np.eye(L.shape[0]))
    return np.tril(inv) + np.tril(inv, -1).T


def _sqrt_blocks(F: np.ndarray) -> np.ndarray:
    """Symmetric square roots of the PSD blocks F (C, K, K)."""
    w, U = np.linalg.eigh(F)
    return np.einsum("cij,cj,ckj->cik", U, np.sqrt(np.clip(w, 0.0, None)), U)


def _sandwich(Fh: np.ndarray, Sig: np.ndarray) -> np.ndarray:
    """``I + Fh Sig Fh`` for block-diagonal Fh (C, K, K) (symmetric blocks) and symmetric
    dense Sig (CK, CK)."""
    C, K, _ = Fh.shape
    n = C * K
    # two stacked products of the K-row blocks: P = Fh Sig, then Fh P^T = Fh Sig Fh (Sig and
    # Fh symmetric); half the time of one four-index einsum, which copies its operands
    P = np.matmul(Fh, Sig.reshape(C, K, n)).reshape(n, n)
    B = np.matmul(Fh, P.T.reshape(C, K, n)).reshape(n, n)
    B[np.diag_indices_from(B)] += 1.0
    return B


def _bd_apply(F: np.ndarray, x: np.ndarray) -> np.ndarray:
    C, K, _ = F.shape
    return np.einsum("ckl,cl->ck", F, x.reshape(C, K)).ravel()


def posterior_mode(n: np.ndarray, H: np.ndarray, Sig: np.ndarray, temper: float,
                   a0: np.ndarray | None = None, tol: float = 1e-8, max_iter: int = 100
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mode of ``temper loglik(h) - h^T Sigma^-1 h / 2`` by damped Newton (concave target).

    Works with Sigma, never its inverse: with ``h = Sigma a``, ``Fh = (temper F)^(1/2)``
    (block-diagonal) and ``B = I + Fh Sigma Fh``, the Newton point is ``a' = b - Fh B^-1 Fh
    Sigma b`` with ``b = temper (F h + grad loglik)`` (Woodbury on ``(Sigma^-1 + tF)^-1``).
    The start is ``a0`` (``h = Sigma a0``: a warm start needs no solve).
    Returns ``(h*, a* = Sigma^-1 h*, chol(B) at h*, Fh at h*)``.
    """
    C, A = n.shape
    K = A - 1
    a = np.zeros(C * K) if a0 is None else a0.copy()
    h = Sig @ a

    def f(hh: np.ndarray, aa: np.ndarray) -> float:
        return temper * loglik_parts(hh.reshape(C, K), n, H)[0] - 0.5 * aa @ hh

    fx = f(h, a)
    for _ in range(max_iter):
        _, g, F = loglik_parts(h.reshape(C, K), n, H)
        Fh = _sqrt_blocks(temper * F)
        LB = _chol(_sandwich(Fh, Sig))
        b = temper * (_bd_apply(F, h) + g.ravel())
        a_new = b - _bd_apply(Fh, sla.cho_solve((LB, True), _bd_apply(Fh, Sig @ b)))
        h_new = Sig @ a_new
        dec = (temper * g.ravel() - a) @ (h_new - h)  # Newton decrement^2
        t = 1.0
        while True:
            ht, at = h + t * (h_new - h), a + t * (a_new - a)
            ft = f(ht, at)
            if ft >= fx - 1e-12 * abs(fx) or t < 1e-8:
                break
            t *= 0.5
        h, a, fx = ht, at, ft
        if dec < tol:
            break
    _, _, F = loglik_parts(h.reshape(C, K), n, H)
    Fh = _sqrt_blocks(temper * F)
    return h, a, _chol(_sandwich(Fh, Sig)), Fh


# ------------------------------------------------------------------------------------------
# empirical Bayes for the scales


def _eb_terms(omega: np.ndarray, B: list[Pattern], n: np.ndarray, H: np.ndarray,
              temper: float, scale_prior: float, h0: np.ndarray | None,
              dB: list[Pattern] | None = None, log_rho: float = 0.0
              ) -> tuple[float, np.ndarray, float, np.ndarray, np.ndarray]:
    """Laplace log marginal posterior of the log-variances ``omega`` and its gradient.

    ``J(omega) = temper loglik(h*) - h*^T Q h*/2 - log|I + Fh Sigma Fh|/2 + sum_j
    (-s_j^2 / (2 scale_prior^2) + log s_j)`` with ``Sigma = sum_j exp(omega_j) B_j``, ``Q =
    Sigma^-1``, ``Fh = (temper F*)^(1/2)``, ``s_j = exp(omega_j / 2)`` (half-normal prior and
    the Jacobian of s -> omega, up to a constant); ``log|I + Fh Sigma Fh| = log|Sigma| +
    log|tF + Q|`` (Sylvester).  Gradient (envelope theorem at h*, F held fixed):
    ``dJ/dv_j = (a^T B_j a - <B_j, Fh B^-1 Fh>) / 2`` with ``a = Q h*`` (since ``Q - Q (tF +
    Q)^-1 Q = Fh B^-1 Fh``).  With ``dB`` (the patterns' derivatives in the log anisotropy
    ``log_rho``, whose prior is N(0, ANISOTROPY_PRIOR_SD^2)) the same formula with ``sum_j
    v_j dB_j`` in place of B_j gives dJ/dlog rho.  The patterns are :class:`Pattern` (their
    Kronecker structure keeps the products at O(C^2 K) where it applies).  Returns (J,
    dJ/domega, dJ/dlog rho (0 without dB), h*, a).
    """
    v = np.exp(omega)
    C, K = n.shape[0], H.shape[1]
    Sig = pattern_sum(B, v, C * K, K)
    # warm start from the previous mode h0 (the policy at the visited cells hardly moves
    # with the scales): a0 = Sigma^-1 h0, one Cholesky instead of several Newton steps
    a0 = None if h0 is None else sla.cho_solve((_chol(Sig), True), h0)
    h, a, LB, Fh = posterior_mode(n, H, Sig, temper, a0, tol=1e-4)
    del Sig
    ll = loglik_parts(h.reshape(C, K), n, H)[0]
    s = np.sqrt(v)
    J = (temper * ll - 0.5 * a @ h - np.log(np.diag(LB)).sum()
         + float((-(s**2) / (2 * scale_prior**2) + np.log(s)).sum()))
    Binv = _chol_inverse(LB)
    W = _sandwich(Fh, Binv)  # Fh B^-1 Fh + I: the I is removed below
    W[np.diag_indices_from(W)] -= 1.0
    dv = 0.5 * np.array([p.quad(a) - p.inner(W) for p in B])
    dprior = -v / (2 * scale_prior**2) + 0.5  # d/domega of -s^2/(2 sp^2) + omega/2
    drho = 0.0
    if dB is not None:
        J -= log_rho**2 / (2 * ANISOTROPY_PRIOR_SD**2)
        drho = (0.5 * sum(float(vj) * (p.quad(a) - p.inner(W)) for vj, p in zip(v, dB, strict=True))
                - log_rho / ANISOTROPY_PRIOR_SD**2)
    return J, dv * v + dprior, drho, h, a


Patterns = Callable[[float], tuple[list[Pattern], list[Pattern]]]


def empirical_bayes(B: list[Pattern] | Patterns, n: np.ndarray, H: np.ndarray, temper: float,
                    scale_prior: float, maxiter: int, scales: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """MAP log-variances of :func:`_eb_terms` by L-BFGS-B.

    ``B``: the visited patterns (:func:`visited_patterns`) at a fixed anisotropy, or a function
    ``log rho -> (patterns, their derivatives in log rho)`` to choose the anisotropy too
    (:func:`visited_patterns` of :func:`base_blocks`).  ``scales`` given: only the
    anisotropy is chosen.  Returns (scales, approximate sd of each log-scale from L-BFGS's
    inverse-Hessian estimate, for reporting only, mode h*, anisotropy, approximate sd of
    its logarithm); the anisotropy is 1 and its sd NaN when it is fixed.
    """
    free_rho = callable(B)
    fixed: np.ndarray | None = None if scales is None else 2 * np.log(np.asarray(scales))
    cache: dict[bytes, tuple[float, np.ndarray, float, np.ndarray, np.ndarray]] = {}
    n_omega = 0 if fixed is not None else len(B(0.0)[0] if callable(B) else B)
    state: dict[str, np.ndarray | None] = {"h": None}

    def split(x: np.ndarray) -> tuple[np.ndarray, float]:
        if fixed is not None:
            return fixed, float(x[0])
        return (x[:-1], float(x[-1])) if free_rho else (x, 0.0)

    def fg(x: np.ndarray) -> tuple[float, np.ndarray]:
        key = x.tobytes()
        if key not in cache:
            omega, log_rho = split(x)
            if callable(B):
                Bx, dB = B(log_rho)
                cache[key] = _eb_terms(omega, Bx, n, H, temper, scale_prior, state["h"],
                                       dB, log_rho)
                del Bx, dB
            else:
                cache[key] = _eb_terms(omega, B, n, H, temper, scale_prior, state["h"])
            state["h"] = cache[key][3]
        J, g, drho = cache[key][:3]
        if fixed is not None:
            return -J, -np.array([drho])
        return -J, -(np.append(g, drho) if free_rho else g)

    # every scale at the prior sd 1 and the anisotropy at 1 (a start, not a result)
    x0 = np.zeros(n_omega + (1 if free_rho else 0))
    bounds = [(2 * np.log(1e-3), 2 * np.log(30.0))] * n_omega
    if free_rho:
        bounds.append((-np.log(ANISOTROPY_MAX), np.log(ANISOTROPY_MAX)))
    # With every variable bounded, L-BFGS-B's first step is the whole gradient (lnsrlb:
    # stp = 1 when "boxed"), which throws the log-variances to their bounds, where the
    # inner Newton needs its 100 iterations; dividing J by its gradient's norm at the start
    # makes that first step one unit of log-variance (gtol is scaled to match).
    scale = max(1.0, float(np.linalg.norm(fg(x0)[1])))
    # The gradient ignores the third derivative, so near the optimum the line searches stall
    # on gains of a few hundredths of a nat; stop when EB_PATIENCE iterations in a row gained
    # less than EB_FTOL nats (a relative ftol on |J| ~ 1e5 would stop far too early).
    seen: list[float] = []

    def stalled(intermediate_result: optimize.OptimizeResult) -> None:
        seen.append(float(intermediate_result.fun) * scale)
        if len(seen) > EB_PATIENCE and seen[-1 - EB_PATIENCE] - seen[-1] < EB_FTOL:
            raise StopIteration

    res = optimize.minimize(lambda w: tuple(x / scale for x in fg(w)), x0, jac=True,
                            method="L-BFGS-B", callback=stalled, bounds=bounds,
                            options={"maxiter": maxiter, "gtol": 0.5 / scale, "ftol": 1e-12,
                                     "maxls": 5})
    fg(res.x)
    h = cache[res.x.tobytes()][3]
    var = np.diag(res.hess_inv.todense()) / scale
    sd = np.sqrt(np.clip(var, 0.0, None))
    omega, log_rho = split(res.x)
    if fixed is not None:
        return np.exp(omega / 2), np.full(omega.size, np.nan), h, float(np.exp(log_rho)), \
            float(sd[0])
    rho_sd = float(sd[-1]) if free_rho else float("nan")
    return (np.exp(omega / 2), 0.5 * sd[:n_omega], h, float(np.exp(log_rho)) if free_rho
            else 1.0, rho_sd)


# ------------------------------------------------------------------------------------------
# the contract


def _fail(msg: str) -> None:
    raise InputError(f"structured model: {msg}")


def _check(N: np.ndarray, n_traj: np.ndarray, mdp: MDP, options: StructuredOptions
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # the record validated its own values when it was made (mergeirl.options)
    if not isinstance(options, StructuredOptions):
        _fail(f"options must be StructuredOptions, got {type(options).__name__}")
    T = np.asarray(mdp.T, dtype=np.float64)
    if T.ndim != 3 or T.shape[0] != T.shape[2]:
        _fail(f"the MDP's T must have shape (S, A, S), got {T.shape}")
    S, A, _ = T.shape
    ss = mdp.statespace
    if ss.n_gap * ss.n_relvel != S:
        _fail(f"the state space's grid {ss.n_gap} x {ss.n_relvel} does not match T's {S} states")
    if A < 2:
        _fail(f"need at least 2 actions, T has {A}")
    if not np.allclose(T.sum(axis=2), 1.0, atol=1e-8) or np.any(T < 0):
        _fail("the MDP's T must be non-negative with rows summing to 1")
    if not 0.0 <= float(mdp.gamma) < 1.0:
        _fail(f"gamma must be in [0, 1), got {mdp.gamma}")
    N = np.asarray(N, dtype=np.float64)
    if N.ndim != 3 or N.shape[1:] != (S, A):
        _fail(f"counts N must have shape (M, {S}, {A}), got {N.shape}")
    if N.shape[0] < 1:
        _fail("counts N need at least one section")
    if not np.all(np.isfinite(N)) or np.any(N < 0):
        _fail("counts N must be finite and non-negative")
    if N.sum() == 0:
        _fail("counts N are all zero: no data to fit")
    n_traj = np.asarray(n_traj)
    if n_traj.shape != (N.shape[0],):
        _fail(f"n_traj must have shape ({N.shape[0]},), got {n_traj.shape}")
    return N, n_traj, T


def prepare(N: np.ndarray, n_traj: np.ndarray, mdp: MDP, options: StructuredOptions
            ) -> dict[str, np.ndarray]:
    """Validate the inputs, set the scales and the whitening; all arrays, picklable.

    Keys: ``N``, ``T``, ``gamma``, the unit prior blocks (:func:`base_blocks`), the visited
    cells ``vis_m``, ``vis_s`` and their counts ``n``, the visited index set ``vis`` of y's
    h part, ``scales`` (and ``scales_sd`` of the log-scales where estimated), ``hstar``,
    ``M_white`` (``L^-T``), ``g`` (``Q h*``), ``Ftemp`` (tempered Fisher blocks at h*) and
    ``ll_star`` (the tempered log-likelihood at h*).  With ``scales="sample"`` it returns
    the GMRF eigenbasis and T's sparse form instead (:func:`_prepare_sampled`).
    """
    with nuts.blas_threads(PREPARE_BLAS_THREADS):
        _check(N, n_traj, mdp, options)
        return _prepare(N, n_traj, held(mdp, options.hold_frames), options)


def _prepare(N: np.ndarray, n_traj: np.ndarray, mdp: MDP, options: StructuredOptions
             ) -> dict[str, np.ndarray]:
    N, n_traj, T = _check(N, n_traj, mdp, options)
    M, S, A = N.shape
    K = A - 1
    ss = mdp.statespace
    if options.scales == "sample":
        return _prepare_sampled(N, n_traj, mdp, options)
    ordered = options.action_prior == "ordered"
    centres = (np.asarray(ss.action_center(np.arange(A)), dtype=np.float64) if ordered
               else None)

    def blocks_at(rho: float, derivative: bool = False) -> dict[str, np.ndarray]:
        return base_blocks(T, float(mdp.gamma), ss.n_gap, ss.n_relvel, options.ridge,
                           centres, ordered, rho, derivative)

    n_eta = 1 if not ordered else K
    names = scale_names(n_eta)
    if options.scale_values is not None and len(options.scale_values) != len(names):
        # only the ordered prior's count depends on A (the options record checked the six)
        _fail(f"scale_values: {len(options.scale_values)} numbers, this model has "
              f"{len(names)} scales ({', '.join(names)}; action_prior = \"exchangeable\" "
              "has 6)")
    vis_m, vis_s = np.nonzero(N.sum(axis=2) > 0)
    n = N[vis_m, vis_s]
    si = (vis_s[:, None] * K + np.arange(K)).ravel()
    mi = np.repeat(vis_m, K)
    H = action_basis(np.arange(A, dtype=np.float64) if centres is None else centres, ordered)
    # values off (smooth_bc): sigma_V = tau_V = 0, V's two variance patterns drop out
    first = 0 if options.values else 2
    given = (None if options.scale_values is None
             else np.asarray(options.scale_values, dtype=np.float64)[first:])
    rho, rho_sd = (1.0 if options.anisotropy is None else float(options.anisotropy)), np.nan
    if options.anisotropy is None:  # empirical Bayes chooses it (with the scales, or alone)
        memo: dict[float, tuple[list[Pattern], list[Pattern]]] = {}

        def patterns(log_rho: float) -> tuple[list[Pattern], list[Pattern]]:
            if log_rho not in memo:
                memo.clear()  # one pair at a time: V's are two dense (C K)^2 each
                r = float(np.exp(log_rho))
                memo[log_rho] = (visited_patterns(blocks_at(r), vis_m, vis_s, options.values),
                                 visited_patterns(blocks_at(r, True), vis_m, vis_s,
                                                  options.values))
            return memo[log_rho]

        scales, scales_sd, hstar, rho, rho_sd = empirical_bayes(
            patterns, n, H, options.power, options.scale_prior, options.eb_maxiter, given)
        memo.clear()
        if given is not None:
            scales = given
    blocks = blocks_at(rho)
    B = visited_patterns(blocks, vis_m, vis_s, options.values)
    if given is not None and options.anisotropy is not None:
        scales = given
        scales_sd = np.full(scales.size, np.nan)
        hstar = posterior_mode(n, H, pattern_sum(B, scales**2, si.size, K), options.power)[0]
    elif options.anisotropy is not None:
        scales, scales_sd, hstar, _, _ = empirical_bayes(B, n, H, options.power,
                                                         options.scale_prior,
                                                         options.eb_maxiter)
    scales = np.concatenate([np.zeros(first), scales])
    scales_sd = np.concatenate([np.full(first, np.nan), scales_sd])
    Sig = pattern_sum(B, scales[first:] ** 2, si.size, K)
    del B
    Q = sla.cho_solve((_chol(Sig), True), np.eye(si.size))
    Q = 0.5 * (Q + Q.T)
    ll, _, F = loglik_parts(hstar.reshape(-1, K), n, H)
    Ft = options.power * F
    L = _chol(_blockdiag(Ft) + Q)
    M_white = sla.solve_triangular(L, np.eye(si.size), lower=True).T
    vis = mi * (S * K) + si
    out = {"N": N, "n_traj": n_traj.astype(np.float64), "T": T, "gamma": np.float64(mdp.gamma),
           "n_gap": np.int64(ss.n_gap), "n_relvel": np.int64(ss.n_relvel),
           "vis_m": vis_m, "vis_s": vis_s, "n": n, "vis": vis,
           "scales": scales, "scales_sd": scales_sd, "hstar": hstar, "M_white": M_white,
           "g": Q @ hstar, "Ftemp": Ft, "ll_star": np.float64(options.power * ll),
           "quad_star": np.float64(0.5 * hstar @ Q @ hstar),
           "anisotropy": np.float64(rho), "anisotropy_log_sd": np.float64(rho_sd)}
    out.update({k: v for k, v in blocks.items()})
    return out


def conditional(data: dict[str, np.ndarray], mean_only: bool = False
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rest indices, W, S) with ``y_rest | h_vis ~ N(W h_vis, S S^T)`` (exact Gaussian
    conditioning of the prior; the likelihood does not involve y_rest).  ``mean_only``
    skips S (an empty array): the conditional mean needs only W."""
    M, S, A = data["N"].shape
    Syy = joint_covariance(data, data["scales"] ** 2, M)
    vis_y = M * S + data["vis"]
    rest = np.setdiff1d(np.arange(Syy.shape[0]), vis_y)
    Svv = Syy[np.ix_(vis_y, vis_y)]
    Srv = Syy[np.ix_(rest, vis_y)]
    Lv = _chol(Svv)
    W = sla.cho_solve((Lv, True), Srv.T).T
    if mean_only:
        return rest, W, np.empty((rest.size, 0))
    Crr = Syy[np.ix_(rest, rest)] - W @ Srv.T
    w, U = np.linalg.eigh(0.5 * (Crr + Crr.T))
    return rest, W, U * np.sqrt(np.clip(w, 0.0, None))


def policy_and_reward(V: np.ndarray, h: np.ndarray, data: dict[str, np.ndarray], soft: bool
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Logits, policy and reward per draw from V (D, M, S) and h (D, M, S, K).

    ``l = H h + gamma (TV - C TV)`` (the centred part of l is H h; its action-mean is that of
    gamma TV), ``r = u + l - gamma T V`` with ``u = V - logsumexp l`` (soft) or ``V - max l``.
    """
    T, gamma, H = data["T"], float(data["gamma"]), data["H"]
    TV = np.einsum("sat,dmt->dmsa", T, V)
    logits = h @ H.T + gamma * TV.mean(axis=-1, keepdims=True)
    top = logits.max(axis=-1, keepdims=True)
    lse = top + np.log(np.exp(logits - top).sum(axis=-1, keepdims=True))
    policy = np.exp(logits - lse)
    u = V[..., None] - (lse if soft else top)
    return logits, policy, u + logits - gamma * TV


def _prepare_sampled(N: np.ndarray, n_traj: np.ndarray, mdp: MDP, options: StructuredOptions
                     ) -> dict[str, np.ndarray]:
    """``scales="sample"``: the eigenbasis of the GMRF precision (for the non-centred
    whitening ``X = U diag(lambda^-1/2) z``) and T's sparse form; nothing is marginalised."""
    from mergeirl.solve import as_sparse

    ss = mdp.statespace
    lam, U = np.linalg.eigh(rw1_structure(ss.n_gap, ss.n_relvel, options.anisotropy or 1.0)
                            + options.ridge * np.eye(N.shape[1]))
    sp = as_sparse(np.asarray(mdp.T, dtype=np.float64))
    vis_m, vis_s = np.nonzero(N.sum(axis=2) > 0)
    return {"N": N, "n_traj": n_traj.astype(np.float64), "T": np.asarray(mdp.T, np.float64),
            "gamma": np.float64(mdp.gamma), "eig_U": U, "eig_scale": 1.0 / np.sqrt(lam),
            "nxt": sp.nxt, "prob": sp.prob, "vis_m": vis_m, "vis_s": vis_s,
            "n": N[vis_m, vis_s], "H": helmert(N.shape[2])}


def _build_sampled(data: dict[str, np.ndarray], options: StructuredOptions) -> Density:
    """Every parameter sampled, non-centred (Betancourt & Girolami 2015): standard normal
    ``zV (M+1, S)``, ``ze (M+1, S, K)``, ``zk (M+1, K)`` (row 0 the shared mean, rows 1..M
    the sections) and ``log_scale`` (6, half-normal scales with the log-Jacobian)."""
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    M, S, A = data["N"].shape
    K = A - 1
    U, es = jnp.asarray(data["eig_U"]), jnp.asarray(data["eig_scale"])
    nxt, prob = jnp.asarray(data["nxt"]), jnp.asarray(data["prob"])
    Hj, n = jnp.asarray(data["H"]), jnp.asarray(data["n"])
    vm, vs = jnp.asarray(data["vis_m"]), jnp.asarray(data["vis_s"])
    gamma, temper, sp = float(data["gamma"]), float(options.power), float(options.scale_prior)

    def fields(p: Any) -> tuple[Any, Any]:
        sc = jnp.exp(p["log_scale"])
        XV = U @ (es[:, None] * p["zV"].T)  # (S, M+1): GMRF draws, Cov = (R + ridge I)^-1
        V = (sc[0] * XV[:, :1] + sc[1] * XV[:, 1:]).T
        V = V - V.mean(axis=1, keepdims=True)
        Xe = jnp.einsum("st,jtk->jsk", U, es[None, :, None] * p["ze"])
        e = sc[2] * Xe[:1] + sc[3] * Xe[1:]
        k = sc[4] * p["zk"][:1] + sc[5] * p["zk"][1:]
        TV = (prob[None] * V[:, nxt]).sum(-1)  # sparse T V: (M, S, A)
        return V, k[:, None, :] + e + gamma * TV @ Hj

    def potential(p: Any) -> Any:
        _, h = fields(p)
        logits = h[vm, vs] @ Hj.T
        logp = logits - jax.nn.logsumexp(logits, axis=1, keepdims=True)
        sc = jnp.exp(p["log_scale"])
        prior = 0.5 * (jnp.sum(p["zV"] ** 2) + jnp.sum(p["ze"] ** 2) + jnp.sum(p["zk"] ** 2))
        return (-temper * jnp.sum(n * logp) + prior
                + jnp.sum(sc**2 / (2 * sp**2) - p["log_scale"]))

    def init(rng: np.random.Generator) -> dict[str, np.ndarray]:
        return {"zV": 0.5 * rng.standard_normal((M + 1, S)),
                "ze": 0.5 * rng.standard_normal((M + 1, S, K)),
                "zk": 0.5 * rng.standard_normal((M + 1, K)),
                "log_scale": np.log(0.5) + 0.3 * rng.standard_normal(len(SCALE_NAMES))}

    batched = jax.jit(jax.vmap(fields))

    def derive(draws: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        V, h = (np.asarray(x) for x in batched({k: jnp.asarray(v) for k, v in draws.items()}))
        _, policy, reward = policy_and_reward(V, h, data, options.soft)
        ll = np.einsum("msa,dmsa->dm", data["N"], np.log(np.clip(policy, 1e-300, None)))
        out = {"policy": policy, "reward": reward, "value": V, "loglik": ll.sum(1),
               "loglik_section": ll}
        sc = np.exp(np.asarray(draws["log_scale"]))
        out.update({nm: sc[:, j] for j, nm in enumerate(SCALE_NAMES)})
        return out

    return Density(potential=potential, init=init, derive=derive, scale_names=SCALE_NAMES)


#: row blocks of the whitening product in :func:`build`.  ``L^-T`` is upper triangular: in
#: row blocks the zero blocks below the diagonal are skipped (measured on the demo's 1,644
#: dimensions: the potential's value and gradient 0.48 ms dense, 0.30 ms in 8 blocks; the
#: sampler's wall time hardly moves, its CPU time drops by about a third, which is what
#: matters when two fits share the 2 cores)
WHITEN_BLOCKS = 8


def upper_row_blocks(M: np.ndarray, n_blocks: int, dtype: Any) -> list[tuple[int, Any]]:
    """``[(r0, M[r0:r1, r0:]), ...]``: ``n_blocks`` row blocks of the upper-triangular ``M``
    from their diagonal block on (as JAX arrays of ``dtype``), for :func:`upper_matvec`."""
    import jax.numpy as jnp

    edges = np.linspace(0, M.shape[0], max(1, min(n_blocks, M.shape[0])) + 1).astype(int)
    return [(int(r0), jnp.asarray(M[r0:r1, r0:], dtype=dtype))
            for r0, r1 in zip(edges[:-1], edges[1:], strict=True)]


def upper_matvec(blocks: list[tuple[int, Any]], z: Any) -> Any:
    """``M @ z`` for the upper-triangular ``M`` held as :func:`upper_row_blocks` (the same
    products as the dense one, the zeros left out)."""
    import jax.numpy as jnp

    return jnp.concatenate([B @ z[r0:] for r0, B in blocks])


def build(data: dict[str, np.ndarray], options: StructuredOptions) -> Density:
    """The density NUTS samples (in Laplace-whitened coordinates ``z``), a seeded start, and
    ``derive``, which maps draws of z to policies, rewards, values and the log-likelihood."""
    import jax
    import jax.numpy as jnp

    if options.scales == "sample":
        return _build_sampled(data, options)
    jax.config.update("jax_enable_x64", True)
    M, S, A = data["N"].shape
    K = A - 1
    n = jnp.asarray(data["n"])
    Hj = jnp.asarray(data["H"])
    wdt = jnp.float32 if options.whiten_dtype == "float32" else jnp.float64
    Mw = upper_row_blocks(data["M_white"], WHITEN_BLOCKS, wdt)
    hstar = jnp.asarray(data["hstar"])
    g = jnp.asarray(data["g"])
    Ft = jnp.asarray(data["Ftemp"])
    temper = float(options.power)
    C = int(data["n"].shape[0])
    const = float(data["quad_star"])

    def potential(params: Any) -> Any:
        """-(temper loglik(h) + log N(h; 0, Sigma_h)) + const, h = h* + L^-T z.

        ``h^T Q h / 2 = h*^T Q h*/2 + g^T d + (|z|^2 - d^T (tF) d) / 2`` with ``d = L^-T z``,
        because ``d^T (tF + Q) d = |z|^2``.
        """
        z = params["z"]
        d = upper_matvec(Mw, z.astype(wdt)).astype(jnp.float64)
        hc = (hstar + d).reshape(C, K)
        logits = hc @ Hj.T
        logp = logits - jax.nn.logsumexp(logits, axis=1, keepdims=True)
        dc = d.reshape(C, K)
        quad = const + g @ d + 0.5 * (z @ z - jnp.einsum("ck,ckl,cl->", dc, Ft, dc))
        return -temper * jnp.sum(n * logp) + quad

    def init(rng: np.random.Generator) -> dict[str, np.ndarray]:
        # the whitened posterior is close to N(0, I): start from a draw of it
        return {"z": rng.standard_normal(C * K)}

    cond: dict[str, Any] = {}

    def derive(draws: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        z = np.asarray(draws["z"], dtype=np.float64)
        z = z.reshape(-1, C * K)
        D = z.shape[0]
        if not cond:  # once per density; data may carry it (it depends only on the visits)
            cond["rest"], cond["W"], cond["S"] = (
                (data["cond_rest"], data["cond_W"], data["cond_S"]) if "cond_W" in data
                else conditional(data))
        Mnp = data["M_white"].astype(options.whiten_dtype).astype(np.float64)
        hv = data["hstar"] + (z.astype(options.whiten_dtype) @ Mnp.T)
        # the seed of the conditional draws is a function of the draws themselves, so derive
        # is deterministic and every chain gets its own stream
        seed = np.frombuffer(hashlib.sha256(z.tobytes()).digest(), dtype=np.uint32)
        rng = np.random.default_rng([options.derive_seed, *seed.tolist()])
        eps = rng.standard_normal((D, cond["S"].shape[1]))
        y = np.empty((D, M * S + M * S * K))
        y[:, M * S + data["vis"]] = hv
        y[:, cond["rest"]] = hv @ cond["W"].T + eps @ cond["S"].T
        # V's prior lives on the mean-zero plane; remove the round-off the conditioning leaves
        # off it (a constant in V changes no logit: H^T kills it and T's rows sum to 1)
        V = y[:, :M * S].reshape(D, M, S)
        V = V - V.mean(axis=-1, keepdims=True)
        h = y[:, M * S:].reshape(D, M, S, K)
        _, policy, reward = policy_and_reward(V, h, data, options.soft)
        logpol = np.log(np.clip(policy, 1e-300, None))
        loglik_obs = np.einsum("msa,dmsa->dm", data["N"], logpol)
        out = {"policy": policy, "reward": reward, "value": V, "loglik": loglik_obs.sum(1),
               "loglik_section": loglik_obs}
        if options.predictive_draws > 0:
            if "unvisited" not in cond:
                cond["unvisited"] = unvisited_marginals(data, cond["rest"], cond["W"],
                                                        cond["S"])
            out["policy_predictive"] = predictive_policy(
                policy, hv, data["H"], cond["unvisited"], options.predictive_draws, rng)
        for name, val in zip(scale_names(data["Eeta"].shape[0]), data["scales"], strict=True):
            out[name] = np.full(D, float(val))
        return out

    return Density(potential=potential, init=init, derive=derive, scale_names=())


def unvisited_marginals(data: dict[str, np.ndarray], rest: np.ndarray, W: np.ndarray,
                        Sf: np.ndarray) -> dict[str, np.ndarray]:
    """Each unvisited cell's conditional law given ``h_vis`` (:func:`conditional`'s
    ``y_rest ~ N(W h_vis, Sf Sf^T)``), marginally: ``h_c | h_vis ~ N(W_c h_vis, L_c L_c^T)``.

    Keys ``m``, ``s`` (the cells, section and state), ``W`` (rows of W, cell-major, K per
    cell) and ``L`` (cells, K, K; lower Cholesky factors of the K x K diagonal blocks of
    the conditional covariance, which does not depend on ``h_vis``).  A cell's policy
    depends on its centred logits ``h_c`` alone, so these marginals are all that the
    posterior predictive at the cell needs.
    """
    M, S, A = data["N"].shape
    K = A - 1
    seen = np.zeros(M * S, dtype=bool)
    seen[data["vis_m"] * S + data["vis_s"]] = True
    cells = np.nonzero(~seen)[0]
    want = M * S + (cells[:, None] * K + np.arange(K)).ravel()  # their logits' places in y
    pos = np.searchsorted(rest, want)
    if not np.array_equal(rest[pos], want):
        raise AssertionError("unvisited cells' logits are missing from the conditioned set")
    Sc = Sf[pos].reshape(cells.size, K, -1)
    C = np.einsum("ckj,clj->ckl", Sc, Sc)
    jit = JITTER * np.maximum(np.einsum("ckk->c", C) / K, 1e-300)
    L = np.linalg.cholesky(C + jit[:, None, None] * np.eye(K))
    return {"m": cells // S, "s": cells % S, "W": W[pos], "L": L}


PREDICTIVE_CHUNK = 64  # NUTS draws at a time (memory: chunk x R x cells x A)


def predictive_policy(policy: np.ndarray, hv: np.ndarray, H: np.ndarray,
                      marg: dict[str, np.ndarray], R: int, rng: np.random.Generator
                      ) -> np.ndarray:
    """Rao-Blackwellised policy draws (D, M, S, A): at every unvisited cell the mean of
    ``softmax(H h_c)`` over ``R`` conditional draws of ``h_c`` given the draw's ``h_vis``
    (``hv``, (D, C K)), in antithetic pairs (``R`` rounded up to even), i.e. a Monte Carlo
    estimate of ``E[pi_c | h_vis]``; the visited cells' policy is a function of ``h_vis``
    and stays as drawn.

    Their mean over the posterior draws is the same posterior predictive as the mean of
    ``policy`` but with the conditional draws' share of the Monte Carlo error mostly gone
    (Rao-Blackwellisation, Robert & Casella 2004, Sec. 4.2; antithetic variates, Hammersley
    & Morton 1956): where no frame informs a cell (unseen cells) that share is most of it.  Not
    posterior draws: intervals and coverage use ``policy``.
    """
    out = np.array(policy, copy=True)
    if marg["m"].size == 0:
        return out
    D = hv.shape[0]
    n_u, K = marg["L"].shape[:2]
    A = H.shape[0]
    # logits H h_c = H mu_c + (H L_c) eps: the mean logits once, the noise by batched BLAS
    mean = (hv @ marg["W"].T).reshape(D, n_u, K) @ H.T  # (D, cells, A)
    G = np.swapaxes(H @ marg["L"], 1, 2)  # (cells, K, A): (H L_c)^T
    half = (R + 1) // 2
    for lo in range(0, D, PREDICTIVE_CHUNK):
        mu = mean[lo:lo + PREDICTIVE_CHUNK]
        d = mu.shape[0]
        eps = rng.standard_normal((n_u, d * half, K))
        noise = np.matmul(eps, G).reshape(n_u, d, half, A)
        # antithetic pairs (eps, -eps): the conditional law is symmetric about its mean, and
        # the pair cancels the noise's odd-order terms in the average
        logits = np.concatenate([noise, -noise], axis=2) + mu.transpose(1, 0, 2)[:, :, None]
        logits -= logits.max(axis=-1, keepdims=True)
        np.exp(logits, out=logits)
        logits /= logits.sum(axis=-1, keepdims=True)
        out[lo:lo + d, marg["m"], marg["s"]] = logits.mean(axis=2).transpose(1, 0, 2)
    return out


def laplace_policy(data: dict[str, np.ndarray], soft: bool = True) -> np.ndarray:
    """The policy (M, S, A) at the Laplace mode: ``h_vis = h*`` and the rest at its
    conditional mean ``W h*`` -- no sampling (the model comparison's cheap fit)."""
    M, S, A = data["N"].shape
    K = A - 1
    with nuts.blas_threads(PREPARE_BLAS_THREADS):  # as prepare's
        rest, W, _ = conditional(data, mean_only=True)
    y = np.empty(M * S + M * S * K)
    y[M * S + data["vis"]] = data["hstar"]
    y[rest] = W @ data["hstar"]
    V = y[:M * S].reshape(1, M, S)
    h = y[M * S:].reshape(1, M, S, K)
    return policy_and_reward(V - V.mean(axis=-1, keepdims=True), h, data, soft)[1][0]


# ------------------------------------------------------------------------------------------
# the fit: the shared NUTS driver over this model


def fit(N: np.ndarray, n_traj: np.ndarray, mdp: MDP, options: StructuredOptions | None = None,
        *, seed: int = 0, workers: int | None = None, scheduler: str | None = None,
        progress: bool = True, **overrides: Any) -> Any:
    """Sample the structured model's posterior with NUTS (:mod:`mergeirl.inference.nuts`);
    ``options`` (default :class:`StructuredOptions`) with ``overrides`` (its field names).

    Returns a :class:`~mergeirl.inference.result.SamplerResult` whose ``diagnostics`` judge
    every policy entry of every visited state (rank-normalised R-hat, bulk and tail ESS,
    divergences, E-BFMI) and whose summary reports the scales (empirical-Bayes values and
    the approximate sd of their logarithms, or their posterior when sampled).
    """
    from mergeirl.inference.result import sampler_result

    opts = StructuredOptions.make(overrides, base=options or StructuredOptions())
    data, draws = nuts.run_model(prepare, build, N, n_traj, mdp, opts, seed=seed,
                                 workers=workers, scheduler=scheduler, progress=progress)
    names = scale_names(data["Eeta"].shape[0]) if "Eeta" in data else SCALE_NAMES
    if "scales" in data:
        scales = np.asarray(data["scales"], dtype=np.float64)
    else:  # scales="sample": their posterior means (the diagnostics hold their draws' R-hat)
        scales = np.array([float(np.mean(draws.values[k])) for k in names])
    sd = np.asarray(data.get("scales_sd", np.full(scales.size, np.nan)), dtype=np.float64)
    extra = {"scales": {
        "how": "empirical Bayes (fixed)" if opts.scales == "fixed" and opts.scale_values is None
        else "given" if opts.scales == "fixed" else "sampled (posterior mean)",
        "values": dict(zip(names, scales.tolist(), strict=True)),
        "log_sd": {k: (float(v) if np.isfinite(v) else None)
                   for k, v in zip(names, sd.tolist(), strict=True)}}}
    rho = float(data.get("anisotropy", opts.anisotropy or 1.0))
    rho_sd = float(data.get("anisotropy_log_sd", np.nan))
    extra["scales"]["anisotropy"] = {
        "value": rho, "log_sd": rho_sd if np.isfinite(rho_sd) else None,
        "how": "empirical Bayes" if opts.anisotropy is None and opts.scales == "fixed"
        else "given"}
    settings = {"model": "structured", "seed": int(seed), **opts.to_dict()}
    return sampler_result("structured", draws, np.asarray(N, dtype=np.float64),
                          settings=settings, extra=extra)

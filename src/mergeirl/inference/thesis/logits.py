"""The thesis's posterior in policy-logit coordinates (``chart="logits"``), for NUTS.

The thesis's model (Ch. 4; :mod:`mergeirl.inference.thesis.model`) puts a Dirichlet prior
on each task's reward rows ``rho_m[s, :]`` and draws ``c_m``; the policy is
``softmax(c_m Q_m)``.  Here each task is sampled in *policy-logit* coordinates and mapped
back to its reward through the exact inverse Bellman map:

* ``ell[s, :]`` -- centred policy logits (``pi_m = softmax(ell)``), whitened per state
  by the multinomial Fisher information of the observed counts, so the likelihood makes
  them close to standard normal;
* ``u`` -- ``c = c_min(ell) + exp(u)``, where ``c_min`` is the smallest ``c`` for which
  the reward below is non-negative (the support of the Dirichlet prior);
* hyper-parameters ``log alpha[s]`` and ``log beta``.

Inverse Bellman map.  Write ``theta = c Q`` and ``theta = ell + k 1^T``, where the per-state
shift ``k`` is fixed by the prior's constraint ``sum_a rho[s, a] = 1``.  With
``Pbar = mean_a T[:, a, :]`` and ``L[s] = max_a ell[s, a]`` this gives

    k0 = gamma (I - gamma Pbar)^{-1} Pbar L,
    D  = ell + k0 - gamma T (L + k0)            (row sums 0),
    rho = 1/A + D / c,                           c >= c_min = -A min(D),

and ``Q = theta / c`` is the optimal Q of ``(T, rho, gamma)`` with greedy action
``argmax ell`` (Bellman: ``rho = Q - gamma T max Q``).  The change of variables from
``(rho, c)`` to ``(ell, c)`` has log-Jacobian

    log|det d rho / d ell| = -S (A-1) log c + log|det(I - gamma P_greedy)| + const,

(Sylvester's identity on ``I - gamma T E``, with the row-sum block ``A (I - gamma Pbar)``
factored out by a Schur complement).  The second term is piecewise constant (it jumps
whenever a greedy action changes, which breaks the leapfrog integrator) and is left out
unless ``exact_jacobian``: without it the target is not exactly the thesis's posterior.
Why this chart's chains stall is measured in docs/inference.md.

References: Hoffman & Gelman (2014), NUTS; Ng & Russell (2000) and Ziebart et al. (2008) for
the policy-to-reward map's gauge (reward shaping).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mergeirl.inference.nuts import Density, jax_cpu
from mergeirl.inference.thesis.model import inverse_bellman_d, smoothed_empirical


def centred_basis(n_actions: int) -> np.ndarray:
    """Orthonormal basis H (A, A-1) of the logits with zero sum (the softmax gauge)."""
    A = n_actions
    centre = np.eye(A) - 1.0 / A
    u, _, _ = np.linalg.svd(centre)
    return u[:, : A - 1]


def whitening(N: np.ndarray, weight: np.ndarray, *, fisher_pseudo: float,
              fisher_ridge: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre ``mu`` (M, S, A) and per-state factors ``B`` (M, S, A, A-1): ``ell = mu + B z``.

    ``B B^T`` is the inverse of the (weighted, lightly regularised) multinomial Fisher
    information at the smoothed empirical frequencies, so that the likelihood makes ``z``
    close to standard normal at every visited state.
    """
    M, S, A = N.shape
    H = centred_basis(A)
    n_s = N.sum(axis=2, keepdims=True)
    p = smoothed_empirical(N)
    logp = np.log(p)
    mu = logp - logp.mean(axis=2, keepdims=True)
    cov = np.einsum("msa,ab->msab", p, np.eye(A)) - np.einsum("msa,msb->msab", p, p)
    scale = weight[:, None] * n_s[..., 0] + fisher_pseudo
    F = scale[..., None, None] * np.einsum("ai,msab,bj->msij", H, cov, H)
    F = F + fisher_ridge * np.eye(A - 1)
    Finv = np.linalg.inv(F)
    Lc = np.linalg.cholesky(0.5 * (Finv + np.swapaxes(Finv, -1, -2)))
    B = np.einsum("ai,msij->msaj", H, Lc)
    return mu, B


def target(data: dict[str, Any], *, exact_jacobian: bool = False) -> tuple[Any, Any]:
    """``(potential, derived)`` over ``data`` (from
    :func:`mergeirl.inference.thesis.mcmc.prepare`): minus the log posterior of the
    parameters ``{z, u, log_alpha, log_beta}``, and their map to ``(ell, c, log_rho)``
    (module doc)."""
    jax = jax_cpu()
    import jax.numpy as jnp
    from jax.scipy.special import gammaln

    N = jnp.asarray(data["N"])
    weight = jnp.asarray(data["weight"])
    T = jnp.asarray(data["T"])
    K0 = jnp.asarray(data["K0"])
    mu = jnp.asarray(data["mu"])
    B = jnp.asarray(data["B"])
    gamma = float(data["gamma"])
    eta_a = float(data["eta_alpha"])
    eta_b = float(data["eta_beta"])
    M, S, A = data["N"].shape
    eye = jnp.eye(S)

    def derived(params):  # type: ignore[no-untyped-def]
        ell = mu + jnp.einsum("msaj,msj->msa", B, params["z"])
        D = inverse_bellman_d(ell, T, K0, gamma, xp=jnp)
        Dmin = D.min(axis=(1, 2))
        c_min = -A * Dmin
        eu = jnp.exp(params["u"])
        c = c_min + eu
        # rho = 1/A + D/c written without cancellation at the entry that sets c_min.
        log_rho = (jnp.log(eu[:, None, None] + A * (D - Dmin[:, None, None]))
                   - jnp.log(A * c)[:, None, None])
        return ell, c, log_rho

    def potential(params):  # type: ignore[no-untyped-def]
        ell, c, log_rho = derived(params)
        alpha = jnp.exp(params["log_alpha"])
        beta = jnp.exp(params["log_beta"])
        logpi = jax.nn.log_softmax(ell, axis=2)
        loglik = jnp.sum(weight * jnp.sum(N * logpi, axis=(1, 2)))
        dirichlet = jnp.sum(gammaln(A * alpha) - A * gammaln(alpha)
                            + (alpha - 1.0) * log_rho.sum(axis=2))
        c_prior = jnp.sum(jnp.log(beta) - beta * c)
        log_jac = jnp.sum(-S * (A - 1) * jnp.log(c) + params["u"])
        if exact_jacobian:
            greedy = jnp.argmax(ell, axis=2)
            Pg = jnp.take_along_axis(T[None], greedy[:, :, None, None], axis=2)[:, :, 0, :]
            _, logdet = jnp.linalg.slogdet(eye[None] - gamma * jax.lax.stop_gradient(Pg))
            log_jac = log_jac + jnp.sum(logdet)
        hyper = (jnp.sum(jnp.log(eta_a) - eta_a * alpha + params["log_alpha"])
                 + jnp.log(eta_b) - eta_b * beta + params["log_beta"])
        return -(loglik + dirichlet + c_prior + log_jac + hyper)

    return potential, derived


def build(data: dict[str, Any], options: Any) -> Density:
    """The logit chart's :class:`~mergeirl.inference.nuts.Density` over ``data`` (from
    :func:`mergeirl.inference.thesis.mcmc.prepare`); ``options`` an
    :class:`~mergeirl.inference.options.MCMCOptions`."""
    jax = jax_cpu()
    import jax.numpy as jnp

    potential, derived = target(data, exact_jacobian=bool(options.exact_jacobian))
    M, S, A = data["N"].shape

    def init(rng: np.random.Generator) -> dict[str, Any]:
        # Seeded start around the empirical policy: breaks exact ties of the greedy action
        # at unvisited states and gives R-hat over-dispersed starts.
        z = np.zeros((M, S, A - 1))
        return {"z": jnp.asarray(z) + options.init_jitter * jnp.asarray(rng.normal(size=z.shape)),
                "u": np.zeros(M), "log_alpha": np.full(S, np.log(0.1)),
                "log_beta": np.array(np.log(0.2))}

    @jax.jit
    def summarise(params):  # type: ignore[no-untyped-def]
        ell, c, log_rho = derived(params)
        return jax.nn.softmax(ell, axis=2), c, jnp.exp(log_rho)

    def derive(samples: dict[str, Any]) -> dict[str, np.ndarray]:
        pi, c, rho = jax.lax.map(summarise, samples, batch_size=50)
        return {"policy": np.asarray(pi), "reward": np.asarray(rho), "c": np.asarray(c),
                "beta": np.exp(np.asarray(samples["log_beta"])),
                "alpha": np.exp(np.asarray(samples["log_alpha"]))}

    return Density(potential=potential, init=init, derive=derive, scale_names=("c", "beta"))

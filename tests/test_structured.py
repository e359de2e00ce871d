"""Tests of the structured reward model (mergeirl.inference.structured, issue 14)."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import blas_thread_counts, scattered_mdp
from mergeirl.errors import InputError
from mergeirl.inference import structured as st
from mergeirl.mdp import MDP, held
from mergeirl.solve import solve_exact
from mergeirl.statespace import StateSpace

jax = pytest.importorskip("jax")
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_platform_name", "cpu")

SCALES = (1.0, 0.5, 0.8, 0.4, 0.6, 0.3)  # sigma_V, tau_V, sigma_eta, tau_eta, sigma_kappa, tau_kappa
# ordered (3 actions: degrees 1 and 2): sigma_V, tau_V, sigma_eta_1, tau_eta_1, sigma_eta_2,
# tau_eta_2, sigma_kappa, tau_kappa
ORDERED_SCALES = (1.0, 0.5, 0.9, 0.45, 0.3, 0.15, 0.6, 0.3)
PRIORS = ("exchangeable", "ordered")


def tiny_mdp(seed: int = 0, gamma: float = 0.9) -> MDP:
    """3 x 3 grid (9 states), 3 actions, about 3 next states per (s, a)."""
    return scattered_mdp([-5.0, 5.0], seed=seed, gamma=gamma)


def tiny_counts(mdp: MDP, M: int = 2, seed: int = 1, per_state: int = 30,
                unvisited: tuple[int, ...] = (4,)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    S, A = mdp.n_states, mdp.n_actions
    N = rng.multinomial(per_state, np.ones(A) / A, size=(M, S)).astype(np.float64)
    N[0, list(unvisited)] = 0.0  # a state unseen in section 0 (the prior must carry it)
    return N


def options(prior: str = "exchangeable", **kw) -> st.StructuredOptions:
    kw.setdefault("whiten_dtype", "float64")  # exact identities; float32 has its own test
    kw.setdefault("scale_values", SCALES if prior == "exchangeable" else ORDERED_SCALES)
    kw.setdefault("anisotropy", 1.0)  # fixed: the default chooses it by empirical Bayes
    return st.StructuredOptions(action_prior=prior, **kw)


def density(N: np.ndarray, mdp: MDP, opt: st.StructuredOptions) -> tuple[dict, st.Density]:
    """``prepare`` and ``build`` of the counts (two sections, one trajectory each)."""
    data = st.prepare(N, np.ones(2), mdp, opt)
    return data, st.build(data, opt)


# ------------------------------------------------------------------------------------------
# an independent construction of the prior of the visited cells' centred logits


def _grid_precision(n_gap: int, n_relvel: int, ridge: float, rho: float = 1.0) -> np.ndarray:
    """RW1 precision from the grid coordinates (neighbours: city-block distance 1), the
    pairs one gap bin apart weighted rho^(1/2), one relvel bin apart rho^(-1/2)."""
    g, v = np.divmod(np.arange(n_gap * n_relvel), n_relvel)
    dg, dv = np.abs(g[:, None] - g[None]), np.abs(v[:, None] - v[None])
    adj = np.sqrt(rho) * ((dg == 1) & (dv == 0)) + ((dg == 0) & (dv == 1)) / np.sqrt(rho)
    return np.diag(adj.sum(1)) - adj + ridge * np.eye(g.size)


def _h_map(mdp: MDP, M: int, ridge: float, prior: str = "exchangeable", rho: float = 1.0
           ) -> np.ndarray:
    """The linear map from standard normals (Vbar, V_m, ebar, e_m, kbar, k_m) to all
    sections' centred logits h_m(s, i), written out from the model's definition (ordered:
    component i of eta, the degree-(i+1) polynomial's, has its own pair of scales)."""
    T, gamma = mdp.T, mdp.gamma
    S, A, _ = T.shape
    K = A - 1
    if prior == "exchangeable":
        H = st.helmert(A)
        sV, tV, se, te, sk, tk = SCALES
        se, te = np.full(K, se), np.full(K, te)
    else:  # polynomials in the action centres, orthonormalised by Gram-Schmidt here
        x = mdp.statespace.action_center(np.arange(A))
        Vd = np.vander(x, A, increasing=True)
        H = np.zeros((A, K))
        basis = [np.ones(A) / np.sqrt(A)]
        for d in range(1, A):
            v = Vd[:, d] - sum((Vd[:, d] @ b) * b for b in basis)
            basis.append(v / np.linalg.norm(v))
            H[:, d - 1] = basis[-1]
        sc = ORDERED_SCALES
        sV, tV, sk, tk = sc[0], sc[1], sc[-2], sc[-1]
        se, te = np.asarray(sc[2:-2:2]), np.asarray(sc[3:-2:2])
    Lc = np.linalg.cholesky(np.linalg.inv(_grid_precision(mdp.statespace.n_gap,
                                                          mdp.statespace.n_relvel, ridge,
                                                          rho)))
    P = np.eye(S) - 1.0 / S
    n_in = (1 + M) * S + (1 + M) * S * K + (1 + M) * K
    cols = []
    for j in range(n_in):
        x = np.zeros(n_in)
        x[j] = 1.0
        Vb, Vm = x[:S], x[S:(1 + M) * S].reshape(M, S)
        o = (1 + M) * S
        eb = x[o:o + S * K].reshape(S, K)
        em = x[o + S * K:o + (1 + M) * S * K].reshape(M, S, K)
        o += (1 + M) * S * K
        kb, km = x[o:o + K], x[o + K:].reshape(M, K)
        h = []
        for m in range(M):
            V = P @ (sV * Lc @ Vb + tV * Lc @ Vm[m])
            e = (Lc @ eb) * se + (Lc @ em[m]) * te
            k = sk * kb + tk * km[m]
            TV = np.einsum("sat,t->sa", T, V)
            h.append(k[None] + e + gamma * TV @ H)
        cols.append(np.stack(h).ravel())
    return np.stack(cols, axis=1)


def _numpy_log_density(h_vis: np.ndarray, Sig: np.ndarray, N: np.ndarray, data) -> float:
    """log-likelihood + log N(h_vis; 0, Sig) in plain numpy (h in the model's action basis)."""
    H = data["H"]
    logits = h_vis.reshape(-1, H.shape[1]) @ H.T
    logp = logits - np.log(np.exp(logits).sum(1, keepdims=True))
    ll = float((N[data["vis_m"], data["vis_s"]] * logp).sum())
    _, logdet = np.linalg.slogdet(2 * np.pi * Sig)
    return ll - 0.5 * h_vis @ np.linalg.solve(Sig, h_vis) - 0.5 * logdet


def test_helmert_basis_is_orthonormal_and_centred():
    for A in (2, 3, 7):
        H = st.helmert(A)
        np.testing.assert_allclose(H.T @ H, np.eye(A - 1), atol=1e-12)
        np.testing.assert_allclose(H.sum(0), 0.0, atol=1e-12)


def test_ordered_basis_is_orthonormal_polynomials_of_the_accelerations():
    ss = StateSpace(gap_edges=np.array([10.0]), relvel_edges=np.array([0.0]),
                    accel_edges=np.array([-9.0, -4.8, -0.6, 0.6, 4.8, 9.0]))
    x = ss.action_center(np.arange(7))
    H = st.action_basis(x, ordered=True)
    np.testing.assert_allclose(H.T @ H, np.eye(6), atol=1e-12)
    np.testing.assert_allclose(H.sum(0), 0.0, atol=1e-12)
    for d in range(1, 7):  # column d-1 is a polynomial of degree exactly d, rising
        c = np.polynomial.polynomial.polyfit(x, H[:, d - 1], d)
        np.testing.assert_allclose(np.polynomial.polynomial.polyval(x, c), H[:, d - 1],
                                   atol=1e-10)
        assert c[d] > 0
        if d > 1:
            low = np.polynomial.polynomial.polyfit(x, H[:, d - 1], d - 1)
            assert np.abs(np.polynomial.polynomial.polyval(x, low) - H[:, d - 1]).max() > 1e-3
    np.testing.assert_array_equal(st.action_basis(x, ordered=False), st.helmert(7))
    with pytest.raises(InputError, match="distinct"):
        st.action_basis(np.array([0.0, 0.0, 1.0]), ordered=True)
    assert st.scale_names(1) == st.SCALE_NAMES
    assert st.scale_names(2) == ("sigma_V", "tau_V", "sigma_eta_1", "tau_eta_1", "sigma_eta_2",
                                 "tau_eta_2", "sigma_kappa", "tau_kappa")


def test_the_default_prior_is_ordered_with_the_anisotropy_left_to_empirical_bayes():
    assert st.StructuredOptions().action_prior == "ordered"
    assert st.StructuredOptions().anisotropy is None
    # the config's spelling: "auto" (TOML has no null) or a number
    assert st.StructuredOptions.from_table({"anisotropy": "auto"}).anisotropy is None
    assert st.StructuredOptions.from_table({"anisotropy": 12}).anisotropy == 12.0


@pytest.mark.parametrize("prior, rho", [("exchangeable", 1.0), ("ordered", 1.0),
                                        ("ordered", 6.0), ("exchangeable", 0.2)])
def test_potential_is_minus_log_posterior_up_to_a_constant(prior, rho):
    mdp = tiny_mdp()
    N = tiny_counts(mdp)
    opt = options(prior, anisotropy=rho)
    data, dens = density(N, mdp, opt)
    A_map = _h_map(mdp, 2, opt.ridge, prior, rho)
    Sig = (A_map @ A_map.T)[np.ix_(data["vis"], data["vis"])]
    rng = np.random.default_rng(5)
    vals = []
    for _ in range(4):
        z = rng.standard_normal(data["hstar"].size)
        h = data["hstar"] + data["M_white"] @ z
        vals.append(float(dens.potential({"z": jax.numpy.asarray(z)}))
                    + _numpy_log_density(h, Sig, N, data))
    # potential = -log density + c, the same c (log|L^-T| and the normaliser) for every z
    np.testing.assert_allclose(vals, vals[0], atol=1e-7)


def test_float32_whitening_changes_the_potential_only_by_round_off():
    mdp = tiny_mdp()
    N = tiny_counts(mdp, per_state=3000)
    data = st.prepare(N, np.ones(2), mdp, options())
    d64 = st.build(data, options())
    d32 = st.build(data, options(whiten_dtype="float32"))
    rng = np.random.default_rng(4)
    for _ in range(3):
        z = {"z": jax.numpy.asarray(rng.standard_normal(data["hstar"].size))}
        u64, u32 = float(d64.potential(z)), float(d32.potential(z))
        assert abs(u64 - u32) < 1e-3 and abs(u64 - u32) < 1e-7 * abs(u64) + 1e-4


def test_tempering_scales_the_likelihood():
    mdp = tiny_mdp()
    N = tiny_counts(mdp)
    d1 = st.prepare(N, np.ones(2), mdp, options(temper=0.5))
    d2 = st.prepare(N / 2, np.ones(2), mdp, options(temper=1.0))
    np.testing.assert_allclose(d1["hstar"], d2["hstar"], atol=1e-8)
    np.testing.assert_allclose(d1["M_white"], d2["M_white"], atol=1e-8)


@pytest.mark.parametrize("scales, prior", [("fixed", "exchangeable"), ("sample", "exchangeable"),
                                           ("fixed", "ordered")])
def test_gradient_matches_finite_differences(scales, prior):
    mdp = tiny_mdp()
    N = tiny_counts(mdp)
    opt = options(prior, scales=scales)
    data, dens = density(N, mdp, opt)
    p0 = dens.init(np.random.default_rng(2))
    keys = sorted(p0)
    shapes = [np.shape(p0[k]) for k in keys]
    cuts = np.cumsum([int(np.prod(s)) for s in shapes])[:-1]

    def unflat(x):
        return {k: x_.reshape(sh) for k, x_, sh in zip(keys, jax.numpy.split(x, cuts), shapes,
                                                       strict=True)}

    f = jax.jit(lambda x: dens.potential(unflat(x)))
    g = jax.jit(jax.grad(lambda x: dens.potential(unflat(x))))
    z = np.concatenate([np.ravel(p0[k]) for k in keys])
    grad = np.asarray(g(jax.numpy.asarray(z)))
    eps = 1e-5
    fd = np.empty_like(z)
    for j in range(z.size):
        e = np.zeros_like(z)
        e[j] = eps
        fd[j] = (float(f(z + e)) - float(f(z - e))) / (2 * eps)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6)


def _draws(dens, rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    starts = [dens.init(rng) for _ in range(n)]
    return {k: np.stack([s[k] for s in starts]) for k in starts[0]}


@pytest.mark.parametrize("soft, scales, prior", [
    (True, "fixed", "exchangeable"), (False, "fixed", "exchangeable"),
    (True, "sample", "exchangeable"), (False, "sample", "exchangeable"),
    (True, "fixed", "ordered"), (False, "fixed", "ordered")])
def test_forward_solve_of_derived_reward_gives_back_values_and_policy(soft, scales, prior):
    mdp = tiny_mdp()
    N = tiny_counts(mdp)
    opt = options(prior, soft=soft, scales=scales)
    data, dens = density(N, mdp, opt)
    draws = _draws(dens, np.random.default_rng(7), 3)
    out = dens.derive(draws)
    T, gamma = mdp.T, mdp.gamma
    for d in range(3):
        for m in range(2):
            r, V, pol = out["reward"][d, m], out["value"][d, m], out["policy"][d, m]
            if soft:  # soft value iteration V <- logsumexp_a(r + gamma T V), from V = 0
                W = np.zeros(mdp.n_states)
                for _ in range(2000):
                    q = r + gamma * np.einsum("sat,t->sa", T, W)
                    W = np.log(np.exp(q - q.max(1, keepdims=True)).sum(1)) + q.max(1)
                q = r + gamma * np.einsum("sat,t->sa", T, W)
                np.testing.assert_allclose(W, V, atol=1e-9)
                np.testing.assert_allclose(np.exp(q - W[:, None]), pol, atol=1e-9)
            else:  # the Bellman optimality equation: V* = V, and softmax(1 * Q*) = policy
                Vs, Q, _ = solve_exact(T, r, gamma)
                np.testing.assert_allclose(Vs, V, atol=1e-9)
                e = np.exp(Q - Q.max(1, keepdims=True))
                np.testing.assert_allclose(e / e.sum(1, keepdims=True), pol, atol=1e-9)
    # the values are centred, the policy at visited cells is softmax(H h_vis)
    np.testing.assert_allclose(out["value"].sum(-1), 0.0, atol=1e-9)
    if scales == "fixed":
        H = data["H"]
        hv = (data["hstar"] + draws["z"] @ data["M_white"].T).reshape(3, -1, H.shape[1]) @ H.T
        pv = np.exp(hv) / np.exp(hv).sum(-1, keepdims=True)
        np.testing.assert_allclose(out["policy"][:, data["vis_m"], data["vis_s"]], pv,
                                   atol=1e-12)
    np.testing.assert_allclose(out["loglik"],
                               np.einsum("msa,dmsa->d", N, np.log(out["policy"])), rtol=1e-12)


def test_held_actions_are_the_model_on_the_held_mdp():
    """hold_frames = k fits the model of mergeirl.mdp.held(mdp, k): T^k and gamma^k in the
    look-ahead, and the derived reward solves that MDP's soft Bellman equation."""
    mdp, k = tiny_mdp(), 3
    N = tiny_counts(mdp)
    data, dens = density(N, mdp, options(hold_frames=k))
    ref, _ = density(N, held(mdp, k), options())
    one, _ = density(N, mdp, options())
    np.testing.assert_array_equal(data["T"], ref["T"])
    assert float(data["gamma"]) == pytest.approx(mdp.gamma**k)
    np.testing.assert_allclose(data["hstar"], ref["hstar"], rtol=1e-12, atol=1e-12)
    assert not np.allclose(data["hstar"], one["hstar"], atol=1e-6)  # the step matters
    out = dens.derive(_draws(dens, np.random.default_rng(5), 2))
    Tk, gk = held(mdp, k).T, mdp.gamma**k
    for d in range(2):
        for m in range(2):
            r, V = out["reward"][d, m], out["value"][d, m]
            W = np.zeros(mdp.n_states)
            for _ in range(3000):
                q = r + gk * np.einsum("sat,t->sa", Tk, W)
                W = np.log(np.exp(q - q.max(1, keepdims=True)).sum(1)) + q.max(1)
            np.testing.assert_allclose(W, V, atol=1e-9)


def test_derive_is_deterministic_in_the_draws():
    mdp = tiny_mdp()
    N = tiny_counts(mdp)
    opt = options()
    data, dens = density(N, mdp, opt)
    z = np.random.default_rng(8).standard_normal((2, data["hstar"].size))
    a, b = dens.derive({"z": z}), dens.derive({"z": z})
    np.testing.assert_array_equal(a["reward"], b["reward"])
    assert dens.scale_names == ()
    np.testing.assert_allclose(a["tau_eta"], SCALES[3])
    # ordered: one pair per degree, named so in the draws
    data, dens = density(N, mdp, options("ordered"))
    a = dens.derive({"z": z})
    np.testing.assert_allclose(a["tau_eta_2"], ORDERED_SCALES[5])
    assert "tau_eta" not in a


@pytest.mark.parametrize("bad, match", [
    (dict(N=np.ones((2, 8, 3))), r"counts N must have shape \(M, 9, 3\)"),
    (dict(N=-np.ones((2, 9, 3))), "non-negative"),
    (dict(N=np.zeros((2, 9, 3))), "all zero"),
    (dict(n_traj=np.ones(3)), r"n_traj must have shape \(2,\)"),
    (dict(options="soft"), "options must be StructuredOptions"),
])
def test_prepare_rejects_bad_input_with_one_line(bad, match):
    mdp = tiny_mdp()
    args = {"N": tiny_counts(mdp), "n_traj": np.ones(2), "mdp": mdp, "options": options()}
    args.update(bad)
    with pytest.raises(InputError, match=match) as e:
        st.prepare(**args)
    assert "\n" not in str(e.value) and str(e.value).startswith("structured model: ")


@pytest.mark.parametrize("bad, match", [
    (dict(scales="bogus"), "scales: must be one of fixed, sample"),
    (dict(scale_values=(1.0, 2.0), action_prior="exchangeable"),
     "scale_values: must be 6 positive numbers"),
    (dict(scale_values=(1.0,) * 7), r"scale_values: must be 2 \(A \+ 1\) positive numbers"),
    (dict(action_prior="smooth"), "action_prior: must be one of exchangeable, ordered"),
    (dict(action_prior="ordered", scales="sample"), "action_prior: \"ordered\" needs scales"),
    (dict(temper=0.0), "temper: must be greater than 0"),
    (dict(whiten_dtype="float16"), "whiten_dtype: must be one of"),
    (dict(anisotropy=0.0), "anisotropy: must be greater than 0"),
    (dict(anisotropy="wide"), "anisotropy: must be a number"),
    (dict(hold_frames=0), "hold_frames: must be at least 1"),
    (dict(hold_frames=2.5), "hold_frames: must be an integer"),
])
def test_bad_options_are_refused_with_one_line_naming_the_option(bad, match):
    with pytest.raises(InputError, match=match) as e:
        st.StructuredOptions(**bad)
    assert "\n" not in str(e.value)
    # through the Python API's keyword overrides, named as the config key
    mdp = tiny_mdp()
    with pytest.raises(InputError, match="infer.structured." + match):
        st.fit(tiny_counts(mdp), np.ones(2), mdp, **bad)


def test_prepare_rejects_a_grid_that_does_not_match_T():
    mdp = tiny_mdp()
    T = mdp.T[:8, :, :8] / mdp.T[:8, :, :8].sum(-1, keepdims=True).clip(1e-12)
    T[T.sum(-1) == 0] = 1.0 / 8
    bad = MDP(T=T, statespace=mdp.statespace, gamma=mdp.gamma)
    with pytest.raises(InputError, match="grid 3 x 3 does not match"):
        st.prepare(np.ones((1, 8, 3)), np.ones(1), bad, options())


def _nuts(dens, seed: int, warmup: int, draws: int) -> np.ndarray:
    from numpyro.infer import MCMC, NUTS

    mc = MCMC(NUTS(potential_fn=dens.potential, dense_mass=False, max_tree_depth=6),
              num_warmup=warmup, num_samples=draws, num_chains=1, progress_bar=False)
    mc.run(jax.random.PRNGKey(seed), init_params=dens.init(np.random.default_rng(seed)))
    return np.asarray(mc.get_samples()["z"])


def _prior_draw(data, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(V, h) of every section from the model's prior at the fixed scales."""
    M, S, A = data["N"].shape
    Syy = st.joint_covariance(data, np.asarray(data["scales"]) ** 2, M)
    w, U = np.linalg.eigh(Syy)
    y = U @ (np.sqrt(np.clip(w, 0, None)) * rng.standard_normal(w.size))
    return y[:M * S].reshape(M, S), y[M * S:].reshape(M, S, A - 1)


@pytest.mark.parametrize("prior", PRIORS)
def test_nuts_recovers_a_known_policy(prior):
    mdp = tiny_mdp()
    rng = np.random.default_rng(11)
    data0 = st.prepare(tiny_counts(mdp), np.ones(2), mdp, options(prior))
    V, h = _prior_draw(data0, rng)
    _, pol, _ = st.policy_and_reward(V[None], h[None], data0, True)
    pol = pol[0]
    N = np.stack([[rng.multinomial(3000, pol[m, s]) for s in range(9)] for m in range(2)])
    N = N.astype(np.float64)
    N[0, 4] = 0.0
    opt = options(prior)
    data, dens = density(N, mdp, opt)
    out = dens.derive({"z": _nuts(dens, 0, 200, 300)})
    pm = out["policy"].mean(0)
    vis = N.sum(-1) > 0
    assert np.max(np.abs(pm - pol)[vis]) < 0.03
    # the unvisited state is predicted from its neighbours and the other section: the truth
    # lies within the posterior's spread there
    sd = out["policy"][:, 0, 4].std(0)
    assert np.all(np.abs(pm[0, 4] - pol[0, 4]) < 4 * sd + 1e-3)


@pytest.mark.slow
def test_simulation_based_calibration_on_a_tiny_mdp():
    """SBC (Talts et al. 2018): prior draw -> data -> fit; ranks of the truth among thinned
    posterior draws are uniform for the log-likelihood, values and policy entries (visited
    and unvisited cells), chi-square over 5 bins, Bonferroni over the quantities tested.
    The default (ordered) prior with an anisotropic grid field (fixed: the prior's draws
    need it); the exchangeable one shares every step but the basis and the scale patterns,
    which test_potential_is_minus_log_posterior_up_to_a_constant checks for both."""
    from scipy import stats

    mdp = tiny_mdp(seed=3)
    rng = np.random.default_rng(2024)
    visits = np.full((2, 9), 25)
    visits[0, 4] = 0
    visits[1, :3] = 2
    opt = options("ordered", anisotropy=4.0)
    base = st.prepare(np.ones((2, 9, 3)), np.ones(2), mdp, opt)
    reps, L = 40, 19
    ranks = []
    for r in range(reps):
        V, h = _prior_draw(base, rng)
        _, pol, _ = st.policy_and_reward(V[None], h[None], base, True)
        pol = pol[0]
        N = np.stack([[rng.multinomial(visits[m, s], pol[m, s]) for s in range(9)]
                      for m in range(2)]).astype(np.float64)
        data, dens = density(N, mdp, opt)
        z = _nuts(dens, r, 150, 190)[::10]
        out = dens.derive({"z": z})
        true_ll = float((N * np.log(pol)).sum())
        q_true = [true_ll, pol[0, 4, 0], pol[0, 0, 1], pol[1, 1, 2], pol[1, 8, 0], pol[0, 6, 2],
                  V[0, 2], V[1, 7]]
        q_post = [out["loglik"], out["policy"][:, 0, 4, 0], out["policy"][:, 0, 0, 1],
                  out["policy"][:, 1, 1, 2], out["policy"][:, 1, 8, 0],
                  out["policy"][:, 0, 6, 2], out["value"][:, 0, 2], out["value"][:, 1, 7]]
        ranks.append([int((np.asarray(p) < t).sum()) for t, p in zip(q_true, q_post, strict=True)])
    ranks = np.asarray(ranks)
    p = [stats.chisquare(np.bincount(ranks[:, j] * 5 // (L + 1), minlength=5)).pvalue
         for j in range(ranks.shape[1])]
    assert min(p) > 0.001 / len(p), p


@pytest.mark.parametrize("degree", [1, 2])
def test_empirical_bayes_keeps_the_degree_the_data_need_and_shrinks_the_other(degree):
    """Logits ``beta_m(s) x_a^degree`` (x: the action's acceleration, beta_m smooth over the
    grid, the sections differing by a field of mean zero, which the per-action costs cannot
    absorb): the ordered prior's scales for that degree stay large, the other's shrink."""
    mdp = tiny_mdp()
    rng = np.random.default_rng(degree)
    x = mdp.statespace.action_center(np.arange(3)) / 6.1
    g, v = np.divmod(np.arange(9), 3)
    beta = 1.8 + 0.9 * g - 0.6 * v
    N = np.stack([[rng.multinomial(400, np.exp(b * x**degree) / np.exp(b * x**degree).sum())
                   for b in beta + 0.9 * m * (g - 1)] for m in range(2)]).astype(np.float64)
    data = st.prepare(N, np.ones(2), mdp, st.StructuredOptions())
    sc = dict(zip(st.scale_names(2), data["scales"], strict=True))
    kept, other = (1, 2) if degree == 1 else (2, 1)
    assert sc[f"sigma_eta_{kept}"] > 4 * sc[f"sigma_eta_{other}"], sc
    assert sc[f"tau_eta_{kept}"] > 2 * sc[f"tau_eta_{other}"], sc


def test_prepare_gives_the_same_bits_whatever_blas_threads_the_process_has():
    """Empirical Bayes and the whitening run with BLAS held to one thread
    (``PREPARE_BLAS_THREADS``): on the thesis's 14 x 11 grid with 164 visited cells, a
    process with two BLAS threads and one with one get the same scales, mode and whitening
    to the last bit (without the limit the anisotropy differs in its 15th digit, and NUTS
    would turn that into other draws; a one-core machine cannot tell the two apart)."""
    from threadpoolctl import threadpool_limits

    from mergeirl.statespace import thesis

    ss = thesis()
    S, A = ss.n_states, ss.n_actions
    rng = np.random.default_rng(0)
    T = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            T[s, a, rng.choice(S, size=4, replace=False)] = rng.dirichlet(np.ones(4))
    mdp = MDP(T=T, statespace=ss, gamma=0.9)
    N = rng.multinomial(20, np.ones(A) / A, size=(2, S)).astype(np.float64)
    N[rng.random((2, S)) > 0.5] = 0.0

    out = []
    for threads in (2, 1):
        with threadpool_limits(limits=threads, user_api="blas"):
            before = blas_thread_counts()
            out.append(st.prepare(N, np.ones(2), mdp, st.StructuredOptions()))
            assert blas_thread_counts() == before  # the caller's threads come back
    for key in ("scales", "anisotropy", "hstar", "M_white", "g", "Ftemp"):
        np.testing.assert_array_equal(out[0][key], out[1][key], err_msg=key)
    assert st.PREPARE_BLAS_THREADS == 1


def test_prepare_refuses_scale_values_that_do_not_match_the_actions():
    mdp = tiny_mdp()
    with pytest.raises(InputError, match=r"scale_values: 6 numbers, this model has 8 scales "
                                         r"\(sigma_V, .*tau_kappa; action_prior = "
                                         r"\"exchangeable\" has 6\)") as e:
        st.prepare(tiny_counts(mdp), np.ones(2), mdp, options("ordered", scale_values=SCALES))
    assert "\n" not in str(e.value)


def test_fit_with_every_parameter_sampled_reports_the_scales_posterior_mean():
    mdp = tiny_mdp()
    res = st.fit(tiny_counts(mdp), np.ones(2), mdp, scales="sample",
                 action_prior="exchangeable", chains=2, warmup=30, draws=20, max_tree_depth=4,
                 progress=False)
    sc = res.summary()["scales"]
    assert sc["how"] == "sampled (posterior mean)" and list(sc["values"]) == list(st.SCALE_NAMES)
    np.testing.assert_allclose(sc["values"]["tau_eta"],
                               np.mean(res.draws.values["tau_eta"]), rtol=1e-12)
    assert all(v > 0 for v in sc["values"].values())
    with pytest.raises(InputError, match="set action_prior = \"exchangeable\""):
        st.fit(tiny_counts(mdp), np.ones(2), mdp, scales="sample")


def test_grid_covariance_and_its_derivative_in_the_log_anisotropy():
    for rho in (1.0, 0.3, 8.0):
        Sig, dSig = st.grid_covariance(4, 3, 0.01, rho)
        np.testing.assert_allclose(Sig, np.linalg.inv(_grid_precision(4, 3, 0.01, rho)),
                                   rtol=1e-10, atol=1e-10)
        e = 1e-5
        up = st.grid_covariance(4, 3, 0.01, rho * np.exp(e))[0]
        down = st.grid_covariance(4, 3, 0.01, rho * np.exp(-e))[0]
        np.testing.assert_allclose(dSig, (up - down) / (2 * e), rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(st.rw1_structure(4, 3), st.rw1_structure(4, 3, 1.0))
    Rg, Rv = st.rw1_parts(4, 3)
    np.testing.assert_allclose(st.rw1_structure(4, 3, 4.0), 2.0 * Rg + 0.5 * Rv)


def _field_counts(mdp: MDP, along: str, seed: int = 1) -> np.ndarray:
    """Two sections' counts whose degree-1 preference varies along one grid axis only."""
    rng = np.random.default_rng(seed)
    x = mdp.statespace.action_center(np.arange(3)) / 6.1
    g, v = np.divmod(np.arange(9), 3)
    a, b = (v, g) if along == "relvel" else (g, v)
    beta = 2.5 * (a - 1) ** 2 - 1 + 0.3 * b
    return np.stack([[rng.multinomial(400, np.exp(bb * x) / np.exp(bb * x).sum())
                      for bb in beta + 0.5 * m] for m in range(2)]).astype(np.float64)


def _eb_at(mdp: MDP, data: dict, log_rho: float, omega: np.ndarray) -> tuple:
    """``_eb_terms`` of the prepared counts at the log anisotropy and log-variances given."""
    c = mdp.statespace.action_center(np.arange(3))
    pat = [st.visited_patterns(st.base_blocks(mdp.T, mdp.gamma, 3, 3, 0.01, c, True,
                                              float(np.exp(log_rho)), d),
                               data["vis_m"], data["vis_s"]) for d in (False, True)]
    return st._eb_terms(omega, pat[0], data["n"], data["H"], 1.0, 1.0, None, pat[1], log_rho)


def test_empirical_bayes_chooses_the_anisotropy_the_field_has():
    """A preference that changes fast along relvel and slowly along gap: rho well above 1;
    the transposed field: well below 1.  The gradient in log rho (envelope theorem, as for
    the scales) agrees with finite differences of the Laplace log marginal to 3%."""
    mdp = tiny_mdp()
    rhos = {}
    for along in ("relvel", "gap"):
        N = _field_counts(mdp, along)
        data = st.prepare(N, np.ones(2), mdp, st.StructuredOptions())
        rhos[along] = float(data["anisotropy"])
        assert np.isfinite(data["anisotropy_log_sd"])
        omega = 2 * np.log(data["scales"])
        for lr in (0.0, 1.0):
            drho = _eb_at(mdp, data, lr, omega)[2]
            fd = (_eb_at(mdp, data, lr + 1e-4, omega)[0]
                  - _eb_at(mdp, data, lr - 1e-4, omega)[0]) / 2e-4
            assert abs(drho - fd) < 0.03 * abs(fd), (along, lr, drho, fd)
    assert rhos["relvel"] > 5 and rhos["gap"] < 0.2, rhos


def test_given_scales_with_the_anisotropy_left_to_empirical_bayes():
    """scale_values fix the scales; anisotropy = None still chooses rho (alone), and a
    fixed anisotropy is used as given."""
    mdp = tiny_mdp()
    N = _field_counts(mdp, "relvel")
    free = st.prepare(N, np.ones(2), mdp, options("ordered", anisotropy=None))
    np.testing.assert_array_equal(free["scales"], ORDERED_SCALES)
    assert free["anisotropy"] > 3
    fixed = st.prepare(N, np.ones(2), mdp, options("ordered", anisotropy=2.5))
    assert fixed["anisotropy"] == 2.5 and np.isnan(fixed["anisotropy_log_sd"])
    np.testing.assert_allclose(fixed["Sig"], st.grid_covariance(3, 3, 0.01, 2.5)[0])


@pytest.mark.parametrize("n_blocks", [1, 3, 8, 40])
def test_the_blocked_whitening_product_is_the_dense_one(n_blocks):
    """upper_matvec over upper_row_blocks equals M @ z for an upper-triangular M (the zero
    blocks it leaves out are exact zeros), with more blocks than rows too."""
    import jax.numpy as jnp

    st.nuts.jax_cpu()
    rng = np.random.default_rng(0)
    for n in (1, 7, 33):
        M = np.triu(rng.normal(size=(n, n)))
        z = rng.normal(size=n)
        got = np.asarray(st.upper_matvec(
            st.upper_row_blocks(M, n_blocks, jnp.float64), jnp.asarray(z)))
        np.testing.assert_allclose(got, M @ z, rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------------------------
# the Rao-Blackwellised posterior predictive at unvisited cells


def test_unvisited_marginals_are_the_blocks_of_the_exact_conditional():
    mdp = tiny_mdp()
    N = tiny_counts(mdp, unvisited=(2, 4))
    data, _ = density(N, mdp, options("ordered"))
    rest, W, Sf = st.conditional(data)
    marg = st.unvisited_marginals(data, rest, W, Sf)
    K = mdp.n_actions - 1
    assert marg["m"].tolist() == [0, 0] and marg["s"].tolist() == [2, 4]
    M, S = N.shape[:2]
    # the same blocks from the joint prior covariance, conditioned by hand
    Syy = st.joint_covariance(data, data["scales"] ** 2, M)
    vis_y = M * S + data["vis"]
    for j, s in enumerate((2, 4)):
        idx = M * S + s * K + np.arange(K)  # section 0
        Svv = Syy[np.ix_(vis_y, vis_y)]
        Wc = np.linalg.solve(Svv, Syy[np.ix_(vis_y, idx)]).T
        Cc = Syy[np.ix_(idx, idx)] - Wc @ Syy[np.ix_(vis_y, idx)]
        np.testing.assert_allclose(marg["W"][j * K:(j + 1) * K], Wc, atol=1e-8)
        np.testing.assert_allclose(marg["L"][j] @ marg["L"][j].T, Cc, atol=1e-8)


def test_predictive_policy_is_the_conditional_mean_of_the_policy():
    """At an unvisited cell, the mean over R conditional draws estimates E[pi_c | h_vis];
    compared with a brute-force estimate from 200,000 draws of the Gaussian conditional."""
    mdp = tiny_mdp()
    N = tiny_counts(mdp, unvisited=(4,))
    data, dens = density(N, mdp, options("ordered"))
    rest, W, Sf = st.conditional(data)
    marg = st.unvisited_marginals(data, rest, W, Sf)
    rng = np.random.default_rng(3)
    hv = data["hstar"][None] + 0.1 * rng.standard_normal((2, data["hstar"].size))
    pol = np.full((2, *N.shape), np.nan)
    out = st.predictive_policy(pol, hv, data["H"], marg, 4000, np.random.default_rng(5))
    # visited cells keep the draw's own policy (here NaN), the unvisited one is filled
    assert np.isnan(out[:, 0, 0]).all() and np.isfinite(out[:, 0, 4]).all()
    np.testing.assert_allclose(out[:, 0, 4].sum(-1), 1.0)
    for d in range(2):
        mu = marg["W"] @ hv[d]
        h = mu + rng.standard_normal((200_000, mu.size)) @ marg["L"][0].T
        lg = h @ data["H"].T
        p = np.exp(lg - lg.max(1, keepdims=True))
        ref = (p / p.sum(1, keepdims=True)).mean(0)
        np.testing.assert_allclose(out[d, 0, 4], ref, atol=0.01)


def test_rao_blackwellised_mean_leaves_the_draws_and_cuts_the_monte_carlo_error():
    mdp = tiny_mdp()
    N = tiny_counts(mdp, unvisited=(4,))
    z = np.random.default_rng(8).standard_normal((400, tiny_counts(mdp).sum(-1).astype(bool)
                                                  .sum() * (mdp.n_actions - 1)))
    outs = {}
    for R in (0, 32):
        _, dens = density(N, mdp, options("ordered", predictive_draws=R))
        outs[R] = dens.derive({"z": z})
    assert "policy_predictive" not in outs[0]
    # the posterior draws (intervals, coverage, posterior.nc) are the same with and without
    np.testing.assert_array_equal(outs[0]["policy"], outs[32]["policy"])
    pred = outs[32]["policy_predictive"]
    vis = N.sum(-1) > 0
    np.testing.assert_array_equal(pred[:, vis], outs[0]["policy"][:, vis])
    # at the unvisited cell: the same mean within Monte Carlo error, a smaller spread (the
    # law of total variance: the conditional draws' share, about half here, is gone)
    plain, rb = outs[0]["policy"][:, 0, 4], pred[:, 0, 4]
    se = plain.std(0) / np.sqrt(len(z))
    assert np.all(np.abs(plain.mean(0) - rb.mean(0)) < 4 * se + 1e-4)
    assert np.all(rb.std(0) < 0.8 * plain.std(0))

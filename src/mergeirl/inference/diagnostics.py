"""Convergence diagnostics of MCMC draws: plain array-in / array-out functions.

Every function takes draws shaped ``(chains, draws, ...)`` (numpy arrays) and returns
numbers or small dicts of JSON-ready values; none knows which model made the draws.

* :func:`monitored_entries`, :func:`convergence` -- split R-hat and effective sample size
  (numpyro's definitions: Gelman et al., *BDA3*, 11.4-11.5) of policy entries and of the
  thesis's c, and the verdict ``converged``;
* :func:`face_pattern` -- how many of the thesis's rewards sit at the face of their
  Dirichlet simplex, per chain (the slow variable of its chains; docs/inference.md);
* :func:`convergence_warning` -- the one line a user sees when a run has not converged.

References: Gelman et al. (2013), *Bayesian Data Analysis*, 3rd ed., 11.4-11.5; numpyro's
``diagnostics`` module; Stan's tree-depth advice (Hoffman & Gelman 2014).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mergeirl.inference.options import MAX_TREE_DEPTH

# Policy entries are monitored (R-hat, ESS) at states visited at least this often.
MONITOR_MIN_VISITS = 100
# A run has converged when every monitored entry has split R-hat <= RHAT_OK and ESS >= ESS_OK.
RHAT_OK = 1.05
ESS_OK = 100.0
# A reward below this sits at the face of its Dirichlet simplex (docs/inference.md).
FACE_RHO = 1e-3


def monitored_entries(N: np.ndarray, min_visits: int = MONITOR_MIN_VISITS) -> np.ndarray:
    """(task, state, action) of every policy entry at a state visited >= ``min_visits`` times."""
    visits = N.sum(axis=2)
    m, s = np.nonzero(visits >= min_visits)
    A = N.shape[2]
    return np.stack([np.repeat(m, A), np.repeat(s, A), np.tile(np.arange(A), m.size)], axis=1)


def convergence(policy_trace: np.ndarray, c_trace: np.ndarray,
                entry_counts: np.ndarray | None = None) -> dict[str, Any]:
    """Split R-hat and effective sample size (numpyro's definitions) of policy entries and c.

    ``policy_trace`` is (chains, draws, K) over the monitored entries, ``c_trace`` (chains,
    draws, M).  With ``entry_counts`` (K,), the same figures are also given for the entries
    whose action was observed at least 5 times (``*_observed``), which separates the
    data-pinned entries from those the prior alone places.
    """
    from numpyro.diagnostics import effective_sample_size, split_gelman_rubin

    out: dict[str, Any] = {"monitor_min_visits": MONITOR_MIN_VISITS,
                           "monitored_entries": int(policy_trace.shape[2])}
    pt = np.asarray(policy_trace, dtype=np.float64)
    if pt.shape[2] and pt.shape[0] >= 2:
        rhat = np.asarray(split_gelman_rubin(pt))
        ess = np.asarray(effective_sample_size(pt))
        # An entry that never moves (pi ~ 0 to float precision) has undefined R-hat.
        ok = np.isfinite(rhat)
        out["policy_rhat_max"] = float(np.max(rhat[ok])) if ok.any() else float("nan")
        out["policy_ess_min"] = float(np.min(ess[np.isfinite(ess)])) if ok.any() else float("nan")
        out["policy_rhat_frac_below_1.05"] = float(np.mean(rhat[ok] <= 1.05)) if ok.any() else 0.0
    else:
        out["policy_rhat_max"] = float("nan")
        out["policy_ess_min"] = float(pt.shape[0] * pt.shape[1]) if pt.shape[2] else float("nan")
    if entry_counts is not None and pt.shape[0] >= 2 and pt.shape[2]:
        obs = np.asarray(entry_counts) >= 5
        if obs.any():
            r = np.asarray(split_gelman_rubin(pt[:, :, obs]))
            e = np.asarray(effective_sample_size(pt[:, :, obs]))
            out["policy_rhat_max_observed"] = float(np.nanmax(r))
            out["policy_ess_min_observed"] = float(np.nanmin(e))
            out["observed_entries"] = int(obs.sum())
    ct = np.asarray(c_trace, dtype=np.float64)
    if ct.shape[0] >= 2:
        out["c_rhat"] = np.asarray(split_gelman_rubin(ct)).tolist()
    else:
        out["c_rhat"] = [float("nan")] * ct.shape[2]
    out["c_ess"] = np.asarray(effective_sample_size(ct)).tolist()
    # None: not judged (one chain, or no state visited often enough to monitor)
    r, e = out["policy_rhat_max"], out["policy_ess_min"]
    out["converged"] = (bool(r <= RHAT_OK and e >= ESS_OK)
                        if np.isfinite(r) and np.isfinite(e) else None)
    return out


def face_pattern(face_trace: np.ndarray) -> dict[str, Any]:
    """Per task, the mean number of rewards at the simplex face (``rho < FACE_RHO``) and its
    split R-hat, from ``face_trace`` (chains, draws, M).

    To make an action rare the likelihood can push its reward onto the face (and the
    prior's alpha < 1 pulls toward it too); there the action's probability is left to the
    next states' values, so the posterior is a mixture over which rewards sit at the face,
    and chains that disagree on this disagree on the policy too (docs/inference.md).  R-hat is None with one chain, and infinite when the chains never move
    but hold different counts (null in ``summary.json``).
    """
    from numpyro.diagnostics import split_gelman_rubin

    ft = np.asarray(face_trace, dtype=np.float64)
    rhat: list[float | None] = [None] * ft.shape[2]
    if ft.shape[0] >= 2:
        # a count that never moves in any chain has no spread to compare: R-hat 1 if the
        # chains agree on it, infinite if they do not
        r = np.asarray(split_gelman_rubin(ft))
        same = np.ptp(ft.reshape(-1, ft.shape[2]), axis=0) == 0
        rhat = [1.0 if same[m] else float(r[m]) if np.isfinite(r[m]) else float("inf")
                for m in range(ft.shape[2])]
    return {"face_rho": FACE_RHO, "face_count_mean": ft.mean(axis=(0, 1)).tolist(),
            "face_count_chain_means": ft.mean(axis=1).tolist(), "face_count_rhat": rhat}


def convergence_warning(diagnostics: dict[str, Any]) -> str | None:
    """The one-line warning for a run whose monitored policy entries have not converged."""
    if diagnostics.get("converged") is not False:
        return None
    return (f"mcmc chains have not converged: policy split R-hat max "
            f"{diagnostics.get('policy_rhat_max', float('nan')):.3g} (want <= {RHAT_OK}), "
            f"ESS min {diagnostics.get('policy_ess_min', float('nan')):.3g} (want >= {ESS_OK:g}) "
            f"over states visited >= {MONITOR_MIN_VISITS} times; the posterior means are "
            f"those of where the chains are (docs/inference.md)"
            + _face_hint(diagnostics) + _depth_hint(diagnostics))


def _face_hint(diagnostics: dict[str, Any]) -> str:
    """Say so when the chains sit in different face patterns (:func:`face_pattern`)."""
    rhat = [r for r in diagnostics.get("face_count_rhat") or [] if r is not None]
    if not rhat or max(rhat) <= 1.1:
        return ""
    return (f"; the chains hold different numbers of rewards at the simplex face "
            f"(R-hat of that count up to {max(rhat):.3g})")


def _depth_hint(diagnostics: dict[str, Any]) -> str:
    """Stan's advice when most trajectories were cut at the tree-depth limit."""
    sat, depth = diagnostics.get("tree_depth_saturation"), diagnostics.get("max_tree_depth")
    if not sat or depth is None or max(sat) < 0.5 or depth >= MAX_TREE_DEPTH:
        return ""
    deeper = min(depth + 2, MAX_TREE_DEPTH)
    return (f"; {max(sat):.0%} of draws hit the tree depth limit {depth}, so longer "
            f"trajectories may mix better: --max-tree-depth {deeper} (infer.mcmc.max_tree_depth),"
            f" about {2 ** (deeper - depth)}x the time")




def ebfmi(energy: np.ndarray) -> np.ndarray:
    """Energy Bayesian fraction of missing information per chain (Betancourt 2016, Eq 15):
    ``sum_n (E_n - E_{n-1})^2 / sum_n (E_n - mean E)^2`` of the Hamiltonian's energy
    (chains, draws).  Below about 0.3, the momentum resampling cannot explore the energy
    distribution (heavy tails, funnels)."""
    e = np.asarray(energy, dtype=np.float64)
    num = np.sum(np.diff(e, axis=1) ** 2, axis=1)
    den = np.sum((e - e.mean(axis=1, keepdims=True)) ** 2, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, num / den, np.nan)


# -- rank-normalised diagnostics (Vehtari et al. 2021), vectorised over quantities -----------
#
# ArviZ's array functions (arviz_stats.base.array_stats.rhat / .ess) loop over quantities in
# Python, about 1 ms each: 9 s for the 1,918 policy entries of one 4 x 1,000 fit.  The
# functions below do the same arithmetic on every quantity at once (the same split, ranks,
# Blom offsets, FFT autocovariance and Geyer truncation); tests/test_nuts.py checks them
# against ArviZ's to round-off.

# Vehtari et al. (2021), Sec. 4: R-hat below 1.01 and bulk and tail ESS above 400 (100 a
# chain for 4 chains) before the draws' summaries are trusted.
RHAT_STRICT = 1.01
ESS_STRICT = 400.0
DIVERGENCE_SHARE_OK = 0.001
EBFMI_OK = 0.3
_MIN_DRAWS = 4  # ArviZ's minimum draws a chain (fewer: nan)


def _chains_first(draws: np.ndarray) -> np.ndarray:
    """(chains, draws, K) float64 with the quantity flattened (K >= 1)."""
    x = np.asarray(draws, dtype=np.float64)
    return x.reshape(x.shape[0], x.shape[1], -1)


def _quantities_first(draws: np.ndarray) -> np.ndarray:
    """(K, chains, draws) float64 with the quantity flattened (K >= 1)."""
    return np.ascontiguousarray(np.moveaxis(_chains_first(draws), 2, 0))


def _split(x: np.ndarray) -> np.ndarray:
    """Split each chain in halves (the middle draw of an odd count dropped): (K, 2C, n // 2)."""
    half = x.shape[2] // 2
    return np.concatenate([x[:, :, :half], x[:, :, x.shape[2] - half:]], axis=1)


def _ranks(flat: np.ndarray) -> np.ndarray:
    """Ranks 1..M along each row of ``flat`` (K, M), ties averaged (scipy's "average")."""
    K, M = flat.shape
    order = np.argsort(flat, axis=1)
    v = np.take_along_axis(flat, order, axis=1)
    first = np.ones((K, M), dtype=bool)  # where a run of equal sorted values starts
    first[:, 1:] = v[:, 1:] != v[:, :-1]
    starts = np.flatnonzero(first)  # flat positions; every row starts a run
    ends = np.append(starts[1:], K * M) - 1
    run = np.cumsum(first.ravel()) - 1
    avg = ((starts + ends) / 2.0 - np.repeat(np.arange(K) * M, first.sum(axis=1)) + 1.0)[run]
    ranks = np.empty_like(flat)
    np.put_along_axis(ranks, order, avg.reshape(K, M), axis=1)
    return ranks


def _z_scale(x: np.ndarray) -> np.ndarray:
    """Normal scores of the pooled ranks of each quantity (Vehtari et al. 2021, Eq. 14; ties
    averaged, Blom's offset 3/8)."""
    from scipy import special

    flat = x.reshape(x.shape[0], -1)
    n = flat.shape[1]
    return special.ndtri((_ranks(flat) - 0.375) / (n + 0.25)).reshape(x.shape)


def _split_rhat(x: np.ndarray) -> np.ndarray:
    """Potential scale reduction of each quantity of ``x`` (K, chains, n) (BDA3 Eq. 11.4)."""
    n = x.shape[2]
    between = n * np.var(x.mean(axis=2), axis=1, ddof=1)
    within = np.var(x, axis=2, ddof=1).mean(axis=1)
    return np.sqrt((between / within + n - 1) / n)


def _autocov(x: np.ndarray) -> np.ndarray:
    """Autocovariance at every lag along the last axis (FFT; divided by n, as ArviZ)."""
    from scipy.fft import irfft, next_fast_len, rfft

    n = x.shape[-1]
    m = next_fast_len(2 * n)
    f = rfft(x - x.mean(axis=-1, keepdims=True), n=m, axis=-1)
    return irfft(f * np.conjugate(f), n=m, axis=-1)[..., :n] / n


def _geyer_ess(x: np.ndarray) -> np.ndarray:
    """Effective sample size of each quantity of ``x`` (K, chains, n), Geyer's initial
    monotone sequence estimator as in Stan and ArviZ (Vehtari et al. 2021, Eqs. 10-11)."""
    K, C, n = x.shape
    acov = _autocov(x)
    mean_var = acov[:, :, 0].mean(axis=1) * n / (n - 1.0)
    var_plus = mean_var * (n - 1.0) / n
    if C > 1:
        var_plus = var_plus + np.var(x.mean(axis=2), axis=1, ddof=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = 1.0 - (mean_var[:, None] - acov.mean(axis=1)) / var_plus[:, None]  # (K, n)
    rho[:, 0] = 1.0
    # pairs P_j = rho[2j] + rho[2j+1]; pair j >= 1 is formed while 2j + 2 < n and the sum of
    # pair j - 1 is positive; J is the first pair not formed
    n_pairs = max((n - 1) // 2, 1)  # pairs 0 .. n_pairs - 1 may be formed
    pairs = rho[:, 0:2 * n_pairs:2] + rho[:, 1:2 * n_pairs:2]
    stop = np.ones((K, n_pairs + 1), dtype=bool)
    stop[:, 1:n_pairs] = ~(pairs[:, :n_pairs - 1] > 0)
    stop[:, n_pairs] = True
    stop[:, 0] = False
    J = np.argmax(stop, axis=1)  # >= 1
    j = np.arange(n_pairs)[None, :]
    # pairs 0 .. J - 2 kept, made monotone (a cumulative minimum of their sums)
    kept = np.where(j <= (J - 2)[:, None], pairs, np.inf)
    mono = np.minimum.accumulate(kept, axis=1)
    total = np.where(j <= (J - 2)[:, None], mono, 0.0).sum(axis=1)
    # the last formed pair's first member (pair J - 1; for J = 1 the 1 at lag 0)
    last_even = rho[np.arange(K), 2 * (J - 1)]
    last_sum = pairs[np.arange(K), J - 1]
    extra = np.where(last_even > 0, last_even,
                     np.where((J > 1) & (last_sum >= 0), last_even, 0.0))
    size = float(C * n)
    tau = np.maximum(-1.0 + 2.0 * total + extra, 1.0 / np.log10(size))
    finite = np.isfinite(rho).all(axis=1) & np.isfinite(var_plus)
    const = np.ptp(x.reshape(K, -1), axis=1) < np.finfo(np.float64).resolution
    return np.where(const, size, np.where(finite, size / tau, np.nan))


def _valid(x: np.ndarray, min_chains: int) -> np.ndarray:
    """Which quantities ArviZ would compute: no nan, enough chains and draws."""
    ok = ~np.isnan(x).any(axis=(1, 2))
    return ok & (x.shape[1] >= min_chains) & (x.shape[2] >= _MIN_DRAWS)


def rank_diagnostics(draws: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rank-normalised split R-hat, bulk ESS and tail ESS of each quantity of ``draws``
    (chains, draws, ...), each (K,), in one pass (R-hat and bulk ESS share the ranks).

    R-hat is the larger of the bulk and the folded version (Vehtari et al. 2021, Eq. 14; inf
    with one chain); the tail ESS the smaller of the 5% and 95% quantiles' (Sec. 4.3).  A
    quantity that never moves gets R-hat 1 if the chains agree on it (inf if not) and ESS the
    number of draws; one with a nan gets R-hat inf and ESS 0."""
    x = _quantities_first(draws)
    K = x.shape[0]
    flat = np.ptp(x.reshape(K, -1), axis=1) == 0
    r, e_bulk, e_tail = np.full(K, np.nan), np.full(K, np.nan), np.full(K, np.nan)
    valid = _valid(x, 1)
    if valid.any():
        xv = x[valid]
        s = _split(xv)
        z = _z_scale(s)
        with np.errstate(invalid="ignore", divide="ignore"):
            e_bulk[valid] = _geyer_ess(z)
            q = np.quantile(xv.reshape(xv.shape[0], -1), [0.05, 0.95], axis=1)  # (2, K)
            e_tail[valid] = np.minimum(
                *(_geyer_ess(_split((xv <= qk[:, None, None]).astype(np.float64))) for qk in q))
            if x.shape[1] >= 2:
                folded = np.abs(s - np.median(s.reshape(s.shape[0], -1), axis=1)[:, None, None])
                r[valid] = np.maximum(_split_rhat(z), _split_rhat(_z_scale(folded)))
    n = float(x.shape[1] * x.shape[2])

    def ess_of(e: np.ndarray) -> np.ndarray:
        return np.where(flat, n, np.where(np.isfinite(e), e, 0.0))

    return np.where(flat, 1.0, np.where(np.isfinite(r), r, np.inf)), ess_of(e_bulk), ess_of(e_tail)


def rank_rhat(draws: np.ndarray) -> np.ndarray:
    """Rank-normalised split R-hat of each quantity of ``draws`` (chains, draws, ...) -> (K,);
    see :func:`rank_diagnostics`."""
    return rank_diagnostics(draws)[0]


def ess(draws: np.ndarray, method: str = "bulk") -> np.ndarray:
    """Bulk or tail effective sample size of each quantity of ``draws`` (chains, draws, ...)
    -> (K,); see :func:`rank_diagnostics`."""
    if method not in ("bulk", "tail"):
        raise ValueError(f"method: must be bulk or tail, got {method!r}")
    return rank_diagnostics(draws)[1 if method == "bulk" else 2]


def nuts_convergence(policy: np.ndarray, scales: dict[str, np.ndarray],
                     stats: dict[str, np.ndarray], max_tree_depth: int) -> dict[str, Any]:
    """The diagnostics users of Stan and ArviZ expect, over the monitored policy entries
    ``policy`` (chains, draws, K) and every scale parameter (name -> (chains, draws, ...)):
    rank-normalised R-hat, bulk and tail ESS, divergences, E-BFMI and tree depth, and the
    verdict ``converged`` (R-hat <= 1.01, bulk and tail ESS >= 400, divergences <= 0.1% of
    draws, E-BFMI >= 0.3 in every chain)."""
    out: dict[str, Any] = {"monitored_entries": int(np.asarray(policy).shape[2])}
    n_chains, n_draws = np.asarray(policy).shape[:2]
    if out["monitored_entries"]:
        r, e_bulk, e_tail = rank_diagnostics(policy)
        out["policy_rhat_max"] = float(r.max())
        out["policy_ess_min"] = float(e_bulk.min())
        out["policy_ess_tail_min"] = float(e_tail.min())
    else:
        out.update(policy_rhat_max=float("nan"), policy_ess_min=float("nan"),
                   policy_ess_tail_min=float("nan"))
    per_scale = {}
    for name, d in scales.items():
        r, e_bulk, e_tail = rank_diagnostics(d)
        per_scale[name] = {"rhat": r.tolist(), "ess_bulk": e_bulk.tolist(),
                           "ess_tail": e_tail.tolist(),
                           "mean": _chains_first(d).mean(axis=(0, 1)).tolist(),
                           "sd": _chains_first(d).std(axis=(0, 1)).tolist()}
    out["scales"] = per_scale
    allr = [r for s in per_scale.values() for r in s["rhat"]]
    alle = [e for s in per_scale.values() for e in (*s["ess_bulk"], *s["ess_tail"])]
    out["scale_rhat_max"] = float(max(allr)) if allr else None
    out["scale_ess_min"] = float(min(alle)) if alle else None
    per_chain = sampler_stats(stats, max_tree_depth)
    div = int(sum(per_chain["divergences"]))
    out["divergences"] = div
    out["divergence_share"] = div / float(n_chains * n_draws)
    eb = np.asarray(per_chain.get("ebfmi", [np.nan]), dtype=np.float64)
    out["ebfmi"] = eb.tolist()
    out["ebfmi_min"] = float(np.nanmin(eb)) if np.isfinite(eb).any() else None
    out["max_tree_depth"] = int(max_tree_depth)
    out["tree_depth_saturation"] = per_chain["tree_depth_saturation"]
    checks = [out["policy_rhat_max"] <= RHAT_STRICT, out["policy_ess_min"] >= ESS_STRICT,
              out["policy_ess_tail_min"] >= ESS_STRICT,
              out["divergence_share"] <= DIVERGENCE_SHARE_OK,
              out["ebfmi_min"] is not None and out["ebfmi_min"] >= EBFMI_OK]
    if allr:
        checks += [out["scale_rhat_max"] <= RHAT_STRICT, out["scale_ess_min"] >= ESS_STRICT]
    out["thresholds"] = {"rhat": RHAT_STRICT, "ess": ESS_STRICT,
                         "divergence_share": DIVERGENCE_SHARE_OK, "ebfmi": EBFMI_OK}
    out["converged"] = bool(all(checks)) if n_chains >= 2 else None
    return out


def strict_warning(diagnostics: dict[str, Any]) -> str | None:
    """The one-line warning when :func:`nuts_convergence` says the run has not converged."""
    if diagnostics.get("converged") is not False:
        return None

    def f(key: str) -> str:
        v = diagnostics.get(key)
        return "-" if v is None else f"{v:.4g}"

    return (f"NUTS chains have not converged: policy R-hat max {f('policy_rhat_max')}, bulk / "
            f"tail ESS min {f('policy_ess_min')} / {f('policy_ess_tail_min')}; scales R-hat "
            f"max {f('scale_rhat_max')}, ESS min {f('scale_ess_min')}; "
            f"{diagnostics.get('divergences')} divergences, E-BFMI min {f('ebfmi_min')} (want "
            f"R-hat <= {RHAT_STRICT}, ESS >= {ESS_STRICT:g}, E-BFMI >= {EBFMI_OK})")


def sampler_stats(stats: dict[str, np.ndarray], max_tree_depth: int) -> dict[str, Any]:
    """Per-chain NUTS statistics for ``summary.json`` from numpyro's extra fields (chains,
    draws): acceptance, final step size, mean steps, divergences, the share of draws cut at
    the tree depth (Stan's ``treedepth__`` warning), and E-BFMI where the energy is kept."""
    steps = np.asarray(stats["num_steps"])
    out = {
        "accept_prob": np.asarray(stats["accept_prob"]).mean(axis=1).tolist(),
        "step_size": np.asarray(stats["adapt_state.step_size"])[:, -1].tolist(),
        "num_steps_mean": steps.mean(axis=1).tolist(),
        "divergences": np.asarray(stats["diverging"]).sum(axis=1).astype(int).tolist(),
        # draws whose trajectory stopped at the tree-depth limit, not at a U-turn
        "tree_depth_saturation": np.mean(steps >= 2 ** max_tree_depth - 1,
                                         axis=1).astype(float).tolist(),
    }
    if "energy" in stats:
        out["ebfmi"] = ebfmi(np.asarray(stats["energy"])).tolist()
    return out

"""Held-out scores by vehicle, their standard errors, and tuned behaviour cloning.

A held-out vehicle is the unit of replication: its frames are strongly correlated (10 Hz,
actions held for many frames), so a score's uncertainty is estimated over vehicles, not
frames.  A model's score is the log-likelihood per step ``sum_v l_v / sum_v n_v`` (``l_v``
the vehicle's summed log-probability of its observed actions, ``n_v`` its scored frames),
a ratio estimator; its standard error is the linearised (delta-method) one over vehicles,
``sqrt(V / (V - 1) sum_v (l_v - r n_v)^2) / sum_v n_v`` (Cochran 1977, Sec. 6.3).  Two
models scored on the same vehicles are compared by the same estimator on the per-vehicle
differences ``d_v = l_v^A - l_v^B`` (a paired standard error: the vehicles' shared
difficulty cancels).

Behaviour cloning (``bc``) is the posterior mean of each (section, state)'s action
distribution under a symmetric Dirichlet(alpha) prior; alpha is chosen by K-fold
cross-validation by vehicle on the training vehicles alone (:func:`tune_smoothing`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from mergeirl.errors import InputError
from mergeirl.sections import hellinger  # Eq 3.1, the one definition
from mergeirl.tasks import PROB_FLOOR, check_bounds, policy_rows, section_of, task_counts

#: the Dirichlet smoothings behaviour cloning chooses among (log-spaced)
SMOOTHING_GRID = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)


def bc_policy(N: np.ndarray, smoothing: float) -> np.ndarray:
    """``(N + alpha) / (N_s + A alpha)``: the Dirichlet(alpha) posterior mean per row."""
    if not smoothing > 0:
        raise InputError(f"smoothing: must be positive, got {smoothing}")
    N = np.asarray(N, dtype=np.float64)
    return (N + smoothing) / (N.sum(axis=-1, keepdims=True) + N.shape[-1] * smoothing)


def frame_logprob(policy: np.ndarray, frames: pd.DataFrame, bounds: Any) -> tuple[np.ndarray,
                                                                                    np.ndarray]:
    """``log pi(a | s)`` of each frame on the road of ``bounds`` (policy (M, S, A)), and the
    mask of those frames (frames off every section are not scored)."""
    rows, a, keep = policy_rows(policy, frames, bounds)
    return np.log(np.maximum(rows[np.arange(a.size), a], PROB_FLOOR)), keep


def by_vehicle(policy: np.ndarray, frames: pd.DataFrame, bounds: Any,
               vehicles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-vehicle summed log-likelihood ``l_v`` and scored frames ``n_v`` for the vehicle
    ids ``vehicles`` (sorted; a vehicle with no scored frame has 0 and 0)."""
    lp, keep = frame_logprob(policy, frames, bounds)
    idx = np.searchsorted(vehicles, frames["vehicle"].to_numpy()[keep])
    ll = np.bincount(idx, weights=lp, minlength=vehicles.size)
    n = np.bincount(idx, minlength=vehicles.size).astype(np.float64)
    return ll, n


def predictive_mcse(draws: np.ndarray, counts: np.ndarray) -> float:
    """Monte Carlo standard error of the per-step log score of the posterior predictive
    policy, estimated by the mean of ``draws`` (chains, draws, M, S, A), on frames with the
    per-cell action counts ``counts`` (M, S, A).

    Delta method: with ``pbar`` the draws' mean and ``F = sum counts``, ``sum counts log
    pbar / F`` is to first order a constant plus the mean over draws of ``L_d = sum counts
    p_d / pbar / F``, so its MCSE is ``sd(L) / sqrt(ESS(L))`` (bulk ESS of
    :func:`mergeirl.inference.diagnostics.ess`; Vehtari et al. 2021).  It is what the
    scores' standard errors over vehicles leave out: where the prior, not the data, sets a
    cell's policy (unseen cells) the draws spread widely and a few hundred of them move the
    score by several thousandths.  NaN without frames.
    """
    from mergeirl.inference.diagnostics import ess

    d = np.asarray(draws, dtype=np.float64)
    n = np.asarray(counts, dtype=np.float64)
    if d.ndim != 5 or d.shape[2:] != n.shape:
        raise ValueError(f"draws {d.shape} and counts {n.shape}: want (chains, draws) + "
                         "the counts' shape")
    F = n.sum()
    if F <= 0:
        return float("nan")
    cells = n.sum(axis=-1) > 0  # only the cells with frames enter the score
    dc = np.clip(d[:, :, cells], PROB_FLOOR, None)  # (chains, draws, cells, A)
    pbar = dc.mean(axis=(0, 1))
    L = np.einsum("cdka,ka->cd", dc, n[cells] / pbar) / F
    if np.ptp(L) == 0:
        return 0.0
    e = float(ess(L[:, :, None])[0])
    return float(np.sqrt(L.var(ddof=1) / max(e, 1.0)))


def _ratio(num: np.ndarray, den: np.ndarray) -> tuple[float, float]:
    """``sum num / sum den`` over V >= 1 units and its delta-method standard error
    ``sqrt(V / (V - 1) sum_i (num_i - r den_i)^2) / |sum den|`` (NaN with one unit)."""
    r = float(num.sum() / den.sum())
    V = num.size
    if V < 2:
        return r, float("nan")
    return r, float(np.sqrt(V / (V - 1) * np.sum((num - r * den) ** 2)) / abs(den.sum()))


def ratio_score(ll: np.ndarray, n: np.ndarray) -> dict[str, float]:
    """``{"loglik": sum l / sum n, "se": its standard error over vehicles}`` (module doc);
    vehicles with no frame count for nothing; NaN with no frame, se NaN with one vehicle."""
    ll, n = np.asarray(ll, dtype=np.float64), np.asarray(n, dtype=np.float64)
    use = n > 0
    ll, n = ll[use], n[use]
    V = int(use.sum())
    if V == 0:
        return {"loglik": float("nan"), "se": float("nan"), "vehicles": 0, "steps": 0}
    r, se = _ratio(ll, n)
    return {"loglik": r, "se": se, "vehicles": V, "steps": int(n.sum())}


def paired(ll_a: np.ndarray, ll_b: np.ndarray, n: np.ndarray) -> dict[str, float]:
    """The per-step difference of two models' scores on the same vehicles, with its paired
    standard error (:func:`ratio_score` of ``l^A - l^B``)."""
    out = ratio_score(np.asarray(ll_a) - np.asarray(ll_b), n)
    return {"diff": out["loglik"], "se": out["se"]}


def gap_closed(ll_model: np.ndarray, ll_base: np.ndarray, ll_target: np.ndarray
               ) -> dict[str, float]:
    """The share of a baseline's gap to a target that a model closes, with its standard error
    over vehicles: ``{"share": sum (l^M - l^B) / sum (l^T - l^B), "se": ...}``.

    ``l^X`` are the three models' summed log-likelihoods per held-out vehicle (the same
    vehicles and frames), so the share is ``(S_M - S_B) / (S_T - S_B)`` of the per-step
    scores.  It is a ratio estimator over vehicles; its standard error is the delta
    method's (Cochran 1977, Sampling Techniques, Sec. 6.3), as :func:`ratio_score`'s:
    ``sqrt(V / (V - 1) sum_i (d_i - share e_i)^2) / |sum_i e_i|`` with ``d = l^M - l^B``,
    ``e = l^T - l^B``.  NaN where the target does not beat the baseline in total or there
    is no vehicle; se NaN with one vehicle.
    """
    lm, lb, lt = (np.asarray(x, dtype=np.float64) for x in (ll_model, ll_base, ll_target))
    if not lm.shape == lb.shape == lt.shape or lm.ndim != 1:
        raise ValueError(f"gap_closed: need three vectors of one length, got shapes "
                         f"{lm.shape}, {lb.shape}, {lt.shape}")
    d, e = lm - lb, lt - lb
    if d.size == 0 or not e.sum() > 0:
        return {"share": float("nan"), "se": float("nan")}
    share, se = _ratio(d, e)
    return {"share": share, "se": se}


def score_table(per_vehicle: dict[str, tuple[np.ndarray, np.ndarray]],
                baselines: Sequence[str] = ("bc", "bc_pooled"), focus: str = "structured"
                ) -> dict[str, Any]:
    """``{"scores": {MODEL: {loglik, se}}, "paired": {MODEL: {vs, diff, se}}}``: every model
    against the best of ``baselines`` present (the one with the highest score); and
    ``"focus"``: the ``focus`` model against every other (``{OTHER: {diff, se}}``)."""
    scores = {name: ratio_score(ll, n) for name, (ll, n) in per_vehicle.items()}
    present = [b for b in baselines if b in scores and np.isfinite(scores[b]["loglik"])]
    out: dict[str, Any] = {"scores": scores, "paired": {}}
    if present:
        best = max(present, key=lambda b: scores[b]["loglik"])
        out["best_baseline"] = best
        ll_b, n_b = per_vehicle[best]
        for name, (ll, n) in per_vehicle.items():
            if name != best and np.array_equal(n, n_b):
                out["paired"][name] = {"vs": best, **paired(ll, ll_b, n)}
    if focus in per_vehicle:
        ll_f, n_f = per_vehicle[focus]
        out["focus"] = {"model": focus, "vs": {
            name: paired(ll_f, ll, n) for name, (ll, n) in per_vehicle.items()
            if name != focus and np.array_equal(n, n_f)}}
    return out


def vehicle_folds(vehicles: np.ndarray, k: int, seed: int) -> np.ndarray:
    """Fold index (0..k-1) of each vehicle id, balanced, seeded."""
    if k < 2:
        raise InputError(f"folds: need at least 2, got {k}")
    if vehicles.size < k:
        raise InputError(f"folds: {k} folds need at least {k} vehicles, the data has "
                         f"{vehicles.size}")
    rng = np.random.default_rng(seed)
    fold = np.arange(vehicles.size) % k
    rng.shuffle(fold)
    return fold


def tune_smoothing(train: pd.DataFrame, bounds: Any, n_states: int, n_actions: int, *,
                   k: int = 5, seed: int = 0, grid: Sequence[float] = SMOOTHING_GRID
                   ) -> dict[str, Any]:
    """The Dirichlet smoothing of behaviour cloning with the best K-fold (by vehicle)
    held-out log-likelihood on ``train``; ``{"smoothing", "grid", "cv_loglik"}``."""
    vehicles = np.unique(train["vehicle"].to_numpy())
    if vehicles.size < 2:
        return {"smoothing": 1.0, "grid": list(grid), "cv_loglik": None, "folds": 0}
    k = int(min(k, vehicles.size))
    fold_of = vehicle_folds(vehicles, k, seed)
    fold = fold_of[np.searchsorted(vehicles, train["vehicle"].to_numpy())]
    total = np.zeros(len(grid))
    steps = 0
    for f in range(k):
        fit_part, score_part = train.loc[fold != f], train.loc[fold == f]
        N, _ = task_counts(fit_part, bounds, n_states, n_actions)
        for j, alpha in enumerate(grid):
            lp, _ = frame_logprob(bc_policy(N, alpha), score_part, bounds)
            total[j] += lp.sum()
            if j == 0:
                steps += lp.size
    best = int(np.argmax(total))
    return {"smoothing": float(grid[best]), "grid": [float(g) for g in grid],
            "cv_loglik": (total / max(steps, 1)).tolist(), "folds": k}


def policy_error(policy: np.ndarray, bounds: Any, true_policy: np.ndarray, true_bounds: Any,
                 traj: pd.DataFrame) -> float:
    """Visit-weighted mean Hellinger distance between fitted and true policies.

    Each frame of ``traj`` on the road is one visit at (y, state): it compares the fitted
    policy of the section holding y with the true policy of the true section holding y at
    that state, so sections are matched by position, frame-weighted, whatever their number.
    """
    b, tb = check_bounds(bounds), check_bounds(true_bounds)
    y = traj["y"].to_numpy()
    m, mt = section_of(y, b), section_of(y, tb)
    keep = (m >= 0) & (mt >= 0)
    if not keep.any():
        return float("nan")
    policy, true_policy = np.asarray(policy), np.asarray(true_policy)
    M, Mt, S = policy.shape[0], true_policy.shape[0], policy.shape[1]
    s = traj["state"].to_numpy()[keep].astype(np.int64)
    # Visits per (fitted section, true section, state), and the distance at each.
    key = (m[keep] * Mt + mt[keep]) * S + s
    weight = np.bincount(key, minlength=M * Mt * S).reshape(M, Mt, S)
    d = hellinger(policy[:, None], true_policy[None, :])
    return float(np.sum(weight * d) / np.sum(weight))

"""Is the posterior honest?  Overdispersion of the frames, predictive coverage, persistence, LOO.

Car A's frames come at 10 Hz and a driver holds an action for many frames, so the frames
of one vehicle in one cell are not independent draws of ``pi(. | s)``.  A likelihood that
treats them as independent counts each vehicle many times over and its posterior is too
sure.  :func:`dispersion` measures by how much: the Pearson quasi-likelihood dispersion of
the per-vehicle action counts within each (section, state) cell (McCullagh & Nelder 1989,
Sec. 4.5 and 5.5: ``X^2 / dof``; for Dirichlet-multinomial clusters it estimates the mean
variance inflation ``1 + (n_v - 1) rho``).  The structured model divides its likelihood's
power by it (``infer.structured.dispersion = "estimate"``: a power likelihood with the
effective sample size, frames / phi).

:func:`coverage` checks the result on held-out vehicles: for every cell with at least
``min_frames`` held-out frames, the posterior predictive distribution of the cell's action
frequencies (and of P(car A brakes)) is drawn from the posterior draws of the policy with
``n / phi`` effective frames, and the observed frequencies' randomised PIT values (Czado,
Gneiting & Held 2009: exact for discrete predictives) are checked against central 50% and
90% intervals.  Calibrated intervals cover about 50% and 90%.

:func:`persistence` compares how often a driver keeps its action from one frame to the
next with what the fitted policy (independent draws per frame) implies; :func:`loo` is
PSIS-LOO by vehicle (Vehtari, Gelman & Gabry 2017) with its Pareto k values, through
arviz-stats.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from mergeirl.tasks import check_bounds, section_of

MIN_FRAMES = 20  # held-out frames a cell needs to be checked (issue 15)
LEVELS = (0.5, 0.9)
PIT_DRAWS = 400  # posterior predictive draws per cell


def _cells(frames: pd.DataFrame, bounds: Any, n_states: int) -> tuple[np.ndarray, np.ndarray]:
    """(cell index m * S + s of each frame on the road, mask of those frames)."""
    m = section_of(frames["y"].to_numpy(), check_bounds(bounds))
    keep = m >= 0
    return m[keep] * n_states + frames["state"].to_numpy()[keep].astype(np.int64), keep


def dispersion(frames: pd.DataFrame, bounds: Any, n_states: int, n_actions: int) -> dict[str, Any]:
    """Pearson dispersion ``phi = sum X^2 / sum dof`` of the per-vehicle action counts
    within cells (module doc), floored at 1; ``{"phi", "cells", "dof"}``.

    In a cell with vehicles v and pooled action shares ``p``, ``X^2 = sum_v sum_a (n_va -
    n_v p_a)^2 / (n_v p_a)`` over the actions seen there, with ``(V - 1)(A_seen - 1)``
    degrees of freedom; cells with one vehicle or one action seen carry none.
    """
    cell, keep = _cells(frames, bounds, n_states)
    if cell.size == 0:
        return {"phi": 1.0, "cells": 0, "dof": 0}
    veh = frames["vehicle"].to_numpy()[keep]
    act = frames["action"].to_numpy()[keep].astype(np.int64)
    df = pd.DataFrame({"c": cell, "v": veh, "a": act})
    cv = df.groupby(["c", "v", "a"]).size().unstack("a", fill_value=0)
    cv = cv.reindex(columns=range(n_actions), fill_value=0)
    counts = cv.to_numpy(dtype=np.float64)
    cells = cv.index.get_level_values("c").to_numpy()
    uniq, inv = np.unique(cells, return_inverse=True)
    tot = np.zeros((uniq.size, n_actions))
    np.add.at(tot, inv, counts)
    p = tot / tot.sum(axis=1, keepdims=True)
    n_v = counts.sum(axis=1)
    expect = n_v[:, None] * p[inv]
    seen = p[inv] > 0
    x2_rows = np.where(seen, (counts - expect) ** 2 / np.where(seen, expect, 1.0), 0.0).sum(1)
    x2 = np.bincount(inv, weights=x2_rows, minlength=uniq.size)
    n_veh = np.bincount(inv, minlength=uniq.size)
    dof = (n_veh - 1) * ((p > 0).sum(axis=1) - 1)
    use = dof > 0
    if not use.any():
        return {"phi": 1.0, "cells": 0, "dof": 0}
    phi = float(x2[use].sum() / dof[use].sum())
    return {"phi": max(phi, 1.0), "phi_raw": phi, "cells": int(use.sum()),
            "dof": int(dof[use].sum())}


def _rpit(draws: np.ndarray, obs: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Randomised PIT ``P(X < x) + u P(X = x)`` of ``obs`` (C, ...) under ``draws`` (D, C, ...)."""
    less = (draws < obs[None] - 1e-12).mean(axis=0)
    equal = (np.abs(draws - obs[None]) <= 1e-12).mean(axis=0)
    return less + u * equal


def coverage(policy_draws: np.ndarray, bounds: Any, test: pd.DataFrame, *, phi: float = 1.0,
             brake_actions: np.ndarray, min_frames: int = MIN_FRAMES, seed: int = 0,
             n_draws: int = PIT_DRAWS) -> dict[str, Any]:
    """Coverage of central 50% and 90% posterior predictive intervals on held-out cells.

    ``policy_draws`` (D, M, S, A) are posterior draws; ``brake_actions`` the indices of the
    braking actions.  A cell (section, state) with at least ``min_frames`` frames of
    ``test`` has ``n`` frames and observed action frequencies ``f``; its predictive is
    ``Multinomial(max(1, round(n / phi)), pi_d) / that`` over draws d.  Returns the share of
    (cell, action) entries -- and of cells for P(brake) -- whose randomised PIT lies in the
    central interval of each level, and the PIT values' histogram (10 bins).
    """
    D, M, S, A = policy_draws.shape
    cell, keep = _cells(test, bounds, S)
    act = test["action"].to_numpy()[keep].astype(np.int64)
    counts = np.zeros((M * S, A))
    np.add.at(counts, (cell, act), 1.0)
    n = counts.sum(axis=1)
    use = np.nonzero(n >= min_frames)[0]
    out: dict[str, Any] = {"cells": int(use.size), "phi": float(phi), "min_frames": min_frames}
    if use.size == 0:
        out.update({"coverage_50": None, "coverage_90": None, "brake_coverage_50": None,
                    "brake_coverage_90": None, "pit_histogram": None})
        return out
    rng = np.random.default_rng(seed)
    pick = rng.choice(D, size=min(n_draws, D), replace=D < n_draws)
    pol = policy_draws.reshape(D, M * S, A)[pick][:, use]  # (d, C, A)
    n_eff = np.maximum(1, np.round(n[use] / phi)).astype(np.int64)
    pol = pol / pol.sum(axis=-1, keepdims=True)
    sim = rng.multinomial(n_eff[None, :], pol) / n_eff[None, :, None]  # (d, C, A)
    f = counts[use] / n[use][:, None]
    pit = _rpit(sim, f, rng.uniform(size=f.shape))
    brake = np.asarray(brake_actions, dtype=np.int64)
    pit_b = _rpit(sim[..., brake].sum(-1), f[:, brake].sum(-1), rng.uniform(size=use.size))
    for level in LEVELS:
        lo, hi = 0.5 - level / 2, 0.5 + level / 2
        tag = f"{round(100 * level)}"
        out[f"coverage_{tag}"] = float(np.mean((pit >= lo) & (pit <= hi)))
        out[f"brake_coverage_{tag}"] = float(np.mean((pit_b >= lo) & (pit_b <= hi)))
    out["pit_histogram"] = np.histogram(pit, bins=10, range=(0, 1))[0].tolist()
    return out


def persistence(policy: np.ndarray, bounds: Any, test: pd.DataFrame) -> dict[str, Any]:
    """How often a held-out driver keeps its action from one frame to the next, against the
    share the policy implies with independent draws, ``sum_a pi(a|s_t) pi(a|s_t+1)``; and
    the mean run length of an action, observed and implied (``1 / (1 - share)``)."""
    S = policy.shape[1]
    t = test.sort_values(["trajectory", "frame"]) if "trajectory" in test else test.sort_values(
        ["vehicle", "frame"])
    cell, keep = _cells(t, bounds, S)
    group = t["trajectory" if "trajectory" in t else "vehicle"].to_numpy()[keep]
    frame = t["frame"].to_numpy()[keep]
    act = t["action"].to_numpy()[keep]
    nxt = (group[1:] == group[:-1]) & (frame[1:] == frame[:-1] + 1)
    if not nxt.any():
        return {"pairs": 0, "observed": None, "implied": None, "run_observed": None,
                "run_implied": None}
    flat = np.asarray(policy, dtype=np.float64).reshape(-1, policy.shape[2])
    same_obs = float(np.mean(act[1:][nxt] == act[:-1][nxt]))
    same_mod = float(np.mean(np.sum(flat[cell[:-1][nxt]] * flat[cell[1:][nxt]], axis=1)))

    def run(p: float) -> float | None:
        return None if p >= 1 else 1.0 / (1.0 - p)

    return {"pairs": int(nxt.sum()), "observed": same_obs, "implied": same_mod,
            "run_observed": run(same_obs), "run_implied": run(same_mod)}


def loo(loglik_vehicle: np.ndarray) -> dict[str, Any]:
    """PSIS-LOO by vehicle from per-draw, per-vehicle log-likelihoods (chains, draws, V):
    ``elpd_loo`` with its standard error, ``p_loo``, and the Pareto k values' summary
    (k > 0.7: the importance weights of that vehicle are unreliable)."""
    from arviz_stats.base.array import array_stats

    ll = np.moveaxis(np.asarray(loglik_vehicle, dtype=np.float64), -1, 0)  # (V, chains, draws)
    V = ll.shape[0]
    # a vehicle whose log-likelihood is the same in every draw needs no weighting (and PSIS
    # cannot fit a tail to it): its LOO term is that value, k = 0
    flat = ll.reshape(V, -1)
    varies = np.ptp(flat, axis=1) > 1e-12
    elpd_i, k, p_i = flat[:, 0].copy(), np.zeros(V), np.zeros(V)
    if varies.any():
        e, kk, pp = array_stats.loo(ll[varies], chain_axis=-2, draw_axis=-1)
        elpd_i[varies], k[varies], p_i[varies] = e, kk, pp
    return {"elpd_loo": float(elpd_i.sum()), "se": float(np.sqrt(V * np.var(elpd_i))),
            "p_loo": float(p_i.sum()), "vehicles": int(V),
            "pareto_k_max": float(np.max(k)), "pareto_k_over_0.7": int(np.sum(k > 0.7)),
            "pareto_k": np.round(k, 3).tolist()}

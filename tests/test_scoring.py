"""Held-out scores by vehicle, paired standard errors and tuned behaviour cloning."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from mergeirl import scoring
from mergeirl.errors import InputError


def test_ratio_score_and_its_standard_error_by_hand():
    ll = np.array([-10.0, -30.0, -5.0, 0.0])
    n = np.array([10.0, 20.0, 10.0, 0.0])  # the last vehicle has no frame: it counts for nothing
    out = scoring.ratio_score(ll, n)
    r = -45.0 / 40.0
    resid = np.array([-10 - r * 10, -30 - r * 20, -5 - r * 10])
    assert out["loglik"] == pytest.approx(r)
    assert out["se"] == pytest.approx(np.sqrt(3 / 2 * np.sum(resid**2)) / 40.0)
    assert out["vehicles"] == 3 and out["steps"] == 40
    assert np.isnan(scoring.ratio_score(np.array([-1.0]), np.array([2.0]))["se"])


def test_paired_difference_cancels_shared_vehicle_difficulty():
    rng = np.random.default_rng(0)
    n = rng.integers(50, 200, size=100).astype(float)
    difficulty = rng.normal(-1.0, 0.5, size=100) * n  # varies a lot between vehicles
    a = difficulty + 0.01 * n + rng.normal(0, 0.5, size=100)
    b = difficulty
    p = scoring.paired(a, b, n)
    assert p["diff"] == pytest.approx((a - b).sum() / n.sum())
    # the paired se is far below the se of either score alone
    assert p["se"] < 0.1 * scoring.ratio_score(a, n)["se"]
    assert scoring.paired(b, b, n) == {"diff": 0.0, "se": 0.0}


def test_gap_closed_by_hand_and_at_its_ends():
    base = np.array([-12.0, -20.0, -9.0])
    target = np.array([-10.0, -16.0, -8.0])  # the target is 7 nats ahead in total
    model = np.array([-11.0, -17.0, -9.0])  # 4 of them
    out = scoring.gap_closed(model, base, target)
    d, e = model - base, target - base
    share = 4.0 / 7.0
    assert out["share"] == pytest.approx(share)
    assert out["se"] == pytest.approx(np.sqrt(3 / 2 * np.sum((d - share * e) ** 2)) / 7.0)
    assert scoring.gap_closed(base, base, target)["share"] == 0.0
    assert scoring.gap_closed(target, base, target) == {"share": 1.0, "se": 0.0}
    # no gap to close (the target not ahead of the baseline): no share
    assert np.isnan(scoring.gap_closed(model, target, base)["share"])
    assert np.isnan(scoring.gap_closed(model[:1], base[:1], target[:1])["se"])
    with pytest.raises(ValueError, match="one length"):
        scoring.gap_closed(model, base, target[:2])


def test_gap_closed_se_matches_the_spread_over_replications():
    # vehicles of varied length and difficulty; the model closes 60% of each vehicle's gap
    # on average, with noise: the se from one replication must match the share's spread
    rng = np.random.default_rng(3)
    V, reps = 150, 400
    shares, ses = [], []
    for _ in range(reps):
        n = rng.integers(30, 300, size=V).astype(float)
        base = rng.normal(-1.3, 0.2, size=V) * n
        gap = rng.gamma(2.0, 0.02, size=V) * n
        target = base + gap
        model = base + 0.6 * gap + rng.normal(0.0, 0.4, size=V) * np.sqrt(n)
        out = scoring.gap_closed(model, base, target)
        shares.append(out["share"])
        ses.append(out["se"])
    spread = float(np.std(shares, ddof=1))
    assert np.mean(shares) == pytest.approx(0.6, abs=0.01)
    assert np.median(ses) == pytest.approx(spread, rel=0.15)


def test_score_table_pairs_every_model_with_the_best_baseline():
    n = np.array([10.0, 10.0, 10.0])
    per = {"bc": (np.array([-12.0, -11, -13]), n), "bc_pooled": (np.array([-15.0, -14, -16]), n),
           "structured": (np.array([-10.0, -10, -12]), n)}
    t = scoring.score_table(per)
    assert t["best_baseline"] == "bc"
    assert set(t["paired"]) == {"bc_pooled", "structured"}
    assert t["paired"]["structured"]["vs"] == "bc"
    assert t["paired"]["structured"]["diff"] == pytest.approx((-32 + 36) / 30)


def _frames(rng, pol, n_vehicles, frames_per, S):
    rows = []
    for v in range(n_vehicles):
        s = rng.integers(0, S, size=frames_per)
        a = np.array([rng.choice(pol.shape[1], p=pol[si]) for si in s])
        rows.append(pd.DataFrame({"vehicle": v, "trajectory": v, "frame": np.arange(frames_per),
                                  "y": rng.uniform(0, 100, frames_per), "state": s, "action": a}))
    return pd.concat(rows, ignore_index=True)


def test_tune_smoothing_follows_the_data():
    rng = np.random.default_rng(1)
    S, A = 30, 5
    bounds = [[0.0, 100.0]]
    # deterministic actions, many frames: little smoothing wins
    sharp = np.eye(A)[rng.integers(0, A, size=S)] * 0.999 + 0.001 / A
    sharp /= sharp.sum(1, keepdims=True)
    t_sharp = scoring.tune_smoothing(_frames(rng, sharp, 30, 60, S), bounds, S, A, k=3)
    # near-uniform actions, few frames per cell: heavy smoothing wins
    flat = np.full((S, A), 1.0 / A)
    t_flat = scoring.tune_smoothing(_frames(rng, flat, 10, 8, S), bounds, S, A, k=3)
    assert t_sharp["smoothing"] < 0.1 < 3.0 <= t_flat["smoothing"]
    assert len(t_sharp["cv_loglik"]) == len(scoring.SMOOTHING_GRID)


def test_vehicle_folds_are_balanced_and_seeded():
    v = np.arange(23)
    f = scoring.vehicle_folds(v, 5, seed=3)
    assert np.array_equal(f, scoring.vehicle_folds(v, 5, seed=3))
    assert sorted(np.bincount(f).tolist()) == [4, 4, 5, 5, 5]
    with pytest.raises(InputError, match="folds"):
        scoring.vehicle_folds(v[:3], 5, seed=0)


def test_predictive_mcse_matches_the_spread_of_the_score_over_draw_sets():
    """The delta-method MCSE of the posterior predictive's log score against the actual
    spread of that score over 300 independent sets of 100 iid draws (2 chains x 50), with
    wide per-cell draws (a prior-dominated, unseen cell's)."""
    rng = np.random.default_rng(0)
    M, S, A = 1, 6, 4
    alpha = rng.uniform(0.5, 3.0, size=(M, S, A))
    counts = rng.integers(0, 40, size=(M, S, A)).astype(float)
    counts[0, 5] = 0.0  # a cell without frames counts for nothing
    scores, mcses = [], []
    for _ in range(300):
        draws = rng.dirichlet(np.ones(A), size=(2, 50, M, S)) * 0.0
        for s in range(S):
            draws[:, :, 0, s] = rng.dirichlet(alpha[0, s], size=(2, 50))
        pbar = draws.mean(axis=(0, 1))
        scores.append(float((counts * np.log(pbar)).sum() / counts.sum()))
        mcses.append(scoring.predictive_mcse(draws, counts))
    assert np.mean(mcses) == pytest.approx(np.std(scores), rel=0.2)
    same = np.broadcast_to(draws[:1, :1], draws.shape)
    assert scoring.predictive_mcse(same, counts) == 0.0
    assert np.isnan(scoring.predictive_mcse(draws, np.zeros_like(counts)))
    with pytest.raises(ValueError, match="counts"):
        scoring.predictive_mcse(draws[0], counts)

"""Overdispersion of correlated frames, predictive coverage, persistence and PSIS-LOO."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from mergeirl import calibration


def _traffic(rng, pol, n_vehicles, frames_per, hold):
    """Vehicles in random cells; each action is held for ``hold`` frames (1: independent)."""
    S, A = pol.shape
    rows = []
    for v in range(n_vehicles):
        s = np.repeat(rng.integers(0, S, size=frames_per // 40 + 1), 40)[:frames_per]
        a = np.empty(frames_per, dtype=np.int64)
        for t in range(0, frames_per, hold):
            a[t:t + hold] = rng.choice(A, p=pol[s[t]])
        rows.append(pd.DataFrame({"vehicle": v, "trajectory": v, "frame": np.arange(frames_per),
                                  "y": 50.0, "state": s, "action": a}))
    return pd.concat(rows, ignore_index=True)


@pytest.fixture(scope="module")
def pol():
    rng = np.random.default_rng(0)
    return rng.dirichlet(np.full(4, 2.0), size=6)


def test_dispersion_is_one_for_independent_frames_and_grows_with_holding(pol):
    rng = np.random.default_rng(1)
    bounds = [[0.0, 100.0]]
    iid = calibration.dispersion(_traffic(rng, pol, 60, 120, 1), bounds, 6, 4)
    held = calibration.dispersion(_traffic(rng, pol, 60, 120, 10), bounds, 6, 4)
    assert iid["phi_raw"] == pytest.approx(1.0, abs=0.15)
    # an action held for 10 frames inflates the variance about tenfold
    assert 6.0 < held["phi"] < 12.0


def test_coverage_is_nominal_only_when_the_dispersion_is_accounted_for(pol):
    rng = np.random.default_rng(2)
    bounds = [[0.0, 100.0]]
    draws = np.broadcast_to(pol, (200, 1, *pol.shape))  # a posterior sure of the truth
    brake = np.array([0, 1])
    iid = _traffic(rng, pol, 200, 80, 1)
    held = _traffic(rng, pol, 200, 80, 10)
    c_iid = calibration.coverage(draws, bounds, iid, phi=1.0, brake_actions=brake, seed=0)
    c_naive = calibration.coverage(draws, bounds, held, phi=1.0, brake_actions=brake, seed=0)
    phi = calibration.dispersion(held, bounds, 6, 4)["phi"]
    c_fixed = calibration.coverage(draws, bounds, held, phi=phi, brake_actions=brake, seed=0)
    assert c_iid["cells"] == 6
    assert 0.75 <= c_iid["coverage_90"] <= 1.0 and 0.25 <= c_iid["coverage_50"] <= 0.75
    assert c_naive["coverage_90"] < 0.6  # frames treated as independent: far too sure
    assert 0.75 <= c_fixed["coverage_90"] <= 1.0
    assert sum(c_fixed["pit_histogram"]) == 24


def test_persistence_sees_held_actions(pol):
    rng = np.random.default_rng(3)
    held = _traffic(rng, pol, 20, 100, 10)
    out = calibration.persistence(pol[None], [[0.0, 100.0]], held)
    assert out["observed"] > 0.85 and out["implied"] < 0.6
    assert out["run_observed"] > out["run_implied"]


def test_loo_by_vehicle():
    rng = np.random.default_rng(4)
    ll = rng.normal(-50.0, 1.0, size=(2, 100, 30))
    out = calibration.loo(ll)
    assert out["vehicles"] == 30 and np.isfinite(out["elpd_loo"]) and out["se"] > 0
    # leave-one-out is below the in-sample log predictive density, by about p_loo
    flat = ll.reshape(-1, 30)
    lppd = float(np.sum(np.log(np.mean(np.exp(flat - flat.max(0)), axis=0)) + flat.max(0)))
    assert out["elpd_loo"] < lppd
    # each vehicle's log-likelihood varies over draws with variance 1: p_loo is about 30
    assert 22 < out["p_loo"] < 38
    assert out["p_loo"] == pytest.approx(lppd - out["elpd_loo"], rel=1e-6)
    assert len(out["pareto_k"]) == 30

"""Transition model by sampling (thesis Fig 2.5) and the motion model it shares with the simulator."""

from __future__ import annotations

import numpy as np
import pytest

from mergeirl import statespace
from mergeirl.dynamics import (
    band_width,
    kinematic_step,
    kinematic_step_scalar,
    motion_step,
    transition_model,
)

SS = statespace.thesis()
DT = 0.1


def _state(gap_bin: int, relvel_bin: int) -> int:
    return gap_bin * SS.n_relvel + relvel_bin


def _binomial_tol(p: float, n: int) -> float:
    return 4.0 * np.sqrt(max(p * (1.0 - p), 1.0 / n) / n)


@pytest.fixture(scope="module")
def T_uniform() -> np.ndarray:
    return transition_model(SS, [], [], seed=3)


def test_shape_dtype_and_rows_sum_to_one(T_uniform: np.ndarray) -> None:
    assert T_uniform.shape == (154, 7, 154)
    assert T_uniform.dtype == np.float64
    np.testing.assert_allclose(T_uniform.sum(axis=2), 1.0, atol=1e-12)
    assert (T_uniform >= 0).all()


def test_rows_sum_to_one_with_observed_points() -> None:
    rng = np.random.default_rng(5)
    gap = rng.uniform(-20, 260, 5000)
    relvel = rng.normal(0, 15, 5000)
    T = transition_model(SS, gap, relvel, n_samples=200, seed=1)
    np.testing.assert_allclose(T.sum(axis=2), 1.0, atol=1e-12)


def test_motion_step_is_the_relative_kinematic_step() -> None:
    gap, relvel, a = 60.0, 4.0, 2.0
    g1, r1 = motion_step(gap, relvel, a, DT)
    assert r1 == pytest.approx(4.2)
    assert g1 == pytest.approx(60.0 - 0.4 - 0.01)
    # leader at constant speed, follower accelerating: the gap step of two kinematic steps
    yA, vA = 0.0, 40.0
    yC, vC = yA + gap, vA - relvel
    yA1, vA1 = kinematic_step(yA, vA, a, DT)
    yC1, vC1 = kinematic_step(yC, vC, 0.0, DT)
    assert g1 == pytest.approx(float(yC1 - yA1))
    assert r1 == pytest.approx(float(vA1 - vC1))


def test_compiled_step_is_the_same_model() -> None:
    rng = np.random.default_rng(4)
    y, v, a = rng.uniform(0, 1600, 200), rng.uniform(0, 70, 200), rng.uniform(-11.2, 11.2, 200)
    y1, v1 = kinematic_step(y, v, a, DT)
    for k in range(200):
        assert kinematic_step_scalar(y[k], v[k], a[k], DT) == (y1[k], v1[k])


def test_hand_worked_single_start_point() -> None:
    """One observed point at gap 56.4925, relvel 4.75 (gap bin 56-70, relvel bin -5..5), action
    "low accel" a ~ U(0.6, 4.8).  relvel' = 4.75 + 0.1 a crosses 5 iff a >= 2.5; gap' =
    56.4925 - 0.475 - 0.005 a falls below 56 iff a > 3.5.  So the next state is
    (56-70, -5..5) w.p. 1.9/4.2, (56-70, 5..15) w.p. 1.0/4.2 and (42-56, 5..15) w.p. 1.3/4.2."""
    gap0, rel0 = 56.4925, 4.75
    s = int(SS.state_of(gap0, rel0))
    assert s == _state(5, 5)
    low_accel = 4
    assert SS.action_interval(low_accel) == (0.6, 4.8)
    n = 4000
    T = transition_model(SS, [gap0], [rel0], n_samples=n, seed=11)
    row = T[s, low_accel]
    exact = {_state(5, 5): 1.9 / 4.2, _state(5, 4): 1.0 / 4.2, _state(4, 4): 1.3 / 4.2}
    assert set(np.nonzero(row)[0]) == set(exact)
    for s_next, p in exact.items():
        assert abs(row[s_next] - p) < _binomial_tol(p, n), (s_next, row[s_next], p)
    # the same point, action "zero" U(-0.6, 0.6): relvel' < 5 always, gap' > 56 always
    zero = 3
    assert T[s, zero, s] == 1.0


def _uniform_cell_exact(gap_bin: int, relvel_bin: int, action: int, m: int = 1500
                        ) -> dict[int, float]:
    """Exact next-state probabilities from a start uniform in the cell, by quadrature.

    The gap is uniform over its cell and enters only through a shift, so the gap part is
    integrated analytically; relvel and accel are integrated on a midpoint grid.
    """
    glo, ghi = (float(x) for x in SS.gap_interval(gap_bin))
    rlo, rhi = (float(x) for x in SS.relvel_interval(relvel_bin))
    alo, ahi = (float(x) for x in SS.action_interval(action))
    r = rlo + (np.arange(m) + 0.5) / m * (rhi - rlo)
    a = alo + (np.arange(m) + 0.5) / m * (ahi - alo)
    R, Aa = np.meshgrid(r, a, indexing="ij")
    r1 = R + Aa * DT
    shift = -R * DT - Aa * DT * DT / 2  # gap' - gap
    width = ghi - glo
    p_down = np.clip(-shift, 0, None) / width
    p_up = np.clip(shift, 0, None) / width
    rb1 = SS.relvel_bin(r1)
    out: dict[int, float] = {}
    for dg, p in ((-1, p_down), (0, 1 - p_down - p_up), (1, p_up)):
        for rb in np.unique(rb1):
            mass = float(np.mean(p * (rb1 == rb)))
            if mass > 0:
                key = _state(gap_bin + dg, int(rb))
                out[key] = out.get(key, 0.0) + mass
    return out


@pytest.mark.parametrize(("gap_bin", "relvel_bin", "action"), [(5, 5, 6), (3, 3, 0), (8, 6, 5)])
def test_unseen_state_uses_uniform_cell_start(T_uniform: np.ndarray, gap_bin: int,
                                              relvel_bin: int, action: int) -> None:
    s = _state(gap_bin, relvel_bin)
    exact = _uniform_cell_exact(gap_bin, relvel_bin, action)
    assert sum(exact.values()) == pytest.approx(1.0)
    row = T_uniform[s, action]
    assert row[[k for k in range(SS.n_states) if k not in exact]].sum() == 0.0
    for s_next, p in exact.items():
        assert abs(row[s_next] - p) < _binomial_tol(p, 1000), (s_next, row[s_next], p)


def test_unseen_rows_do_not_depend_on_other_states_points(T_uniform: np.ndarray) -> None:
    gap = np.array([60.0, 61.0, 20.0])
    relvel = np.array([0.0, 1.0, -10.0])
    T = transition_model(SS, gap, relvel, seed=3)
    seen = set(SS.state_of(gap, relvel).tolist())
    unseen = [s for s in range(SS.n_states) if s not in seen]
    np.testing.assert_array_equal(T[unseen], T_uniform[unseen])
    assert not np.array_equal(T[sorted(seen)], T_uniform[sorted(seen)])


def test_seeded_and_order_free() -> None:
    rng = np.random.default_rng(0)
    gap = rng.uniform(0, 200, 300)
    relvel = rng.normal(0, 10, 300)
    a = transition_model(SS, gap, relvel, n_samples=300, seed=7)
    b = transition_model(SS, gap, relvel, n_samples=300, seed=7)
    np.testing.assert_array_equal(a, b)
    perm = rng.permutation(gap.size)
    np.testing.assert_array_equal(a, transition_model(SS, gap[perm], relvel[perm], n_samples=300,
                                                      seed=7))
    assert not np.array_equal(a, transition_model(SS, gap, relvel, n_samples=300, seed=8))


def test_non_finite_points_are_left_out() -> None:
    gap = np.array([60.0, np.nan, 30.0])
    relvel = np.array([0.0, 2.0, np.inf])
    a = transition_model(SS, gap, relvel, n_samples=100, seed=2)
    b = transition_model(SS, gap[:1], relvel[:1], n_samples=100, seed=2)
    np.testing.assert_array_equal(a, b)


def test_banded(T_uniform: np.ndarray) -> None:
    assert band_width(T_uniform) == SS.n_relvel + 1  # 12: one gap bin and one relvel bin
    s, _, s_next = np.nonzero(T_uniform)
    assert np.abs(s_next - s).max() <= 12
    T_fine = transition_model(statespace.fine(), [], [], n_samples=200)
    assert band_width(T_fine) <= statespace.fine().n_relvel + 1
    eye = np.zeros((3, 2, 3))
    eye[:, :, :] = np.eye(3)[:, None, :]
    assert band_width(eye) == 0


def test_bad_arguments() -> None:
    with pytest.raises(ValueError):
        transition_model(SS, [1.0, 2.0], [1.0])
    with pytest.raises(ValueError):
        transition_model(SS, [], [], n_samples=0)

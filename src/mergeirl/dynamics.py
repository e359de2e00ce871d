"""Car A's motion model and the transition model built from it by sampling (thesis Fig 2.5).

The motion model is constant acceleration over one frame (dt = 0.1 s).  For one car,
``y' = y + v dt + a dt^2/2`` and ``v' = v + a dt`` (:func:`kinematic_step`).  For car A
relative to its leader C, with C's acceleration taken as zero, the same step applied to
A's position relative to C (``-gap``) and A's relative velocity gives Fig 2.5's update
(:func:`motion_step`)::

    relvel' = relvel + a dt
    gap'    = gap - relvel dt - a dt^2 / 2

:func:`transition_model` samples that update (docs/design.md, "Transition model"): for every
state s and action a, ``n_samples`` start points are drawn with replacement from the
observed continuous (gap, relvel) points that fall in s (uniformly in s's cell when s was
never observed, the open bins closed by the state space's ranges), an acceleration is
drawn from U(action interval), each point is moved one step, and the next states are
counted and normalised.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np

from mergeirl.mdp import DT
from mergeirl.statespace import StateSpace

DEFAULT_SAMPLES = 1000  # thesis Fig 2.5: "for 1000 iterations"


@numba.njit(cache=True, nogil=True)
def kinematic_step_scalar(y: float, v: float, accel: float, dt: float) -> tuple[float, float]:
    """One constant-acceleration step of one car, compiled: the simulator's motion model."""
    return y + v * dt + 0.5 * accel * dt * dt, v + accel * dt


def kinematic_step(y: Any, v: Any, accel: Any, dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """One constant-acceleration step of a car: ``(y + v dt + a dt^2/2, v + a dt)``.

    The same expression as :func:`kinematic_step_scalar`, on arrays.
    """
    y = np.asarray(y, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    a = np.asarray(accel, dtype=np.float64)
    return y + v * dt + 0.5 * a * dt * dt, v + a * dt


def motion_step(gap: Any, relvel: Any, accel: Any, dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """Fig 2.5's step of (gap, relvel) under car A's acceleration, the leader's taken as zero.

    It is :func:`kinematic_step` of A's position relative to C (which is ``-gap``):
    returns ``(gap - relvel dt - a dt^2/2, relvel + a dt)``.
    """
    rel_y, relvel_next = kinematic_step(-np.asarray(gap, dtype=np.float64), relvel, accel, dt)
    return -rel_y, relvel_next


def _start_points(ss: StateSpace, gap: np.ndarray, relvel: np.ndarray, s_idx: np.ndarray,
                  u_pick: np.ndarray, u_gap: np.ndarray, u_rel: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Start points of the samples whose start state is ``s_idx``.

    Observed states draw (with replacement) one of their observed points; unobserved
    states take a point uniform in their (closed) cell.  The observed points are sorted
    by (state, gap, relvel) first, so the result does not depend on their order.
    """
    S = ss.n_states
    glo, ghi, rlo, rhi = (edge[s_idx] for edge in ss.cell(np.arange(S)))
    g0 = glo + u_gap * (ghi - glo)
    r0 = rlo + u_rel * (rhi - rlo)
    if gap.size == 0:
        return g0, r0
    st = ss.state_of(gap, relvel)
    order = np.lexsort((relvel, gap, st))
    gap, relvel, st = gap[order], relvel[order], st[order]
    count = np.bincount(st, minlength=S)
    first = np.concatenate([[0], np.cumsum(count)[:-1]])
    n_in = count[s_idx]
    seen = n_in > 0
    pick = first[s_idx] + np.minimum((u_pick * n_in).astype(np.int64), np.maximum(n_in - 1, 0))
    pick = np.where(seen, pick, 0)  # index 0 exists; unseen samples ignore it
    return np.where(seen, gap[pick], g0), np.where(seen, relvel[pick], r0)


def transition_model(ss: StateSpace, gap: np.ndarray, relvel: np.ndarray, *,
                     n_samples: int = DEFAULT_SAMPLES, seed: int = 0, dt: float = DT) -> np.ndarray:
    """Transition model ``T[s, a, s']`` by sampling the motion model (thesis Fig 2.5).

    ``gap``/``relvel`` are the observed continuous points (ft, ft/s) of car-A frames; points
    that are not finite are left out.  All S x A x ``n_samples`` samples are drawn at once
    from one ``numpy.random.Generator(seed)``, so the result depends only on
    (ss, the set of points, n_samples, seed, dt).  Returns float64 of shape (S, A, S) whose
    rows sum to 1.
    """
    if n_samples < 1:
        raise ValueError("transition_model: n_samples must be at least 1")
    gap = np.asarray(gap, dtype=np.float64).ravel()
    relvel = np.asarray(relvel, dtype=np.float64).ravel()
    if gap.shape != relvel.shape:
        raise ValueError("transition_model: gap and relvel must have the same length")
    finite = np.isfinite(gap) & np.isfinite(relvel)
    gap, relvel = gap[finite], relvel[finite]

    S, A = ss.n_states, ss.n_actions
    s_idx = np.repeat(np.arange(S), A * n_samples)
    a_idx = np.tile(np.repeat(np.arange(A), n_samples), S)
    rng = np.random.default_rng(seed)
    # Every draw is made for every sample, seen state or not, so an unseen state's row is
    # the same whatever points the other states have.
    u_pick, u_gap, u_rel, u_acc = rng.random((4, s_idx.size))

    g0, r0 = _start_points(ss, gap, relvel, s_idx, u_pick, u_gap, u_rel)
    alo, ahi = (edge[a_idx] for edge in ss.action_interval(np.arange(A)))
    accel = alo + u_acc * (ahi - alo)
    g1, r1 = motion_step(g0, r0, accel, dt)
    s_next = ss.state_of(g1, r1)

    flat = (s_idx * A + a_idx) * S + s_next
    counts = np.bincount(flat, minlength=S * A * S).reshape(S, A, S)
    return counts / float(n_samples)


def band_width(T: np.ndarray) -> int:
    """Largest ``|s' - s|`` with ``T[s, a, s'] > 0`` for some a (thesis state space: at most 12).

    One frame moves relvel by at most 1.12 ft/s and the gap by at most a few feet, so a
    state moves at most one relvel bin and one gap bin: ``n_relvel + 1`` state ids.
    """
    reach = np.asarray(T).any(axis=1)
    s, s_next = np.nonzero(reach)
    if s.size == 0:
        return 0
    return int(np.max(np.abs(s_next - s)))

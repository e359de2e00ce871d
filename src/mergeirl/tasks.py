"""Tasks and their data: which car-A frames feed which section's reward (docs/design.md, "Tasks").

A frame belongs to the section ``[lo, hi)`` that holds its road position y; frames
outside every section feed no task.  A trajectory that crosses a section bound is cut
there, so a task's trajectories are the pieces that lie in its section and ``n_traj[m]``
counts those pieces (the thesis's N_m).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from mergeirl.errors import InputError
from mergeirl.options import OptionError

ROAD = (0.0, 1200.0)  # ft: the thesis's road window (Sec. 3.1), the default of extract's `road`


def parse_road(text: object, *, name: str = "road") -> tuple[float, float]:
    """``"LO,HI"`` (or a pair of numbers) -> the road window ``(lo, hi)`` in ft, ``lo < hi``,
    both finite; anything else raises :class:`~mergeirl.options.OptionError` (an InputError)
    naming ``name``, so that an options record names the option as the user wrote it."""
    parts: Any = text.split(",") if isinstance(text, str) else text
    try:
        lo, hi = (float(v) for v in parts)
    except (TypeError, ValueError):
        raise OptionError(name, f"must be LO,HI in ft (e.g. 0,1200), got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise OptionError(name, f"must be two finite numbers LO < HI in ft, got {text!r}")
    return lo, hi


def format_road(road: tuple[float, float]) -> str:
    """``(0.0, 1200.0)`` -> ``"0,1200"`` (the form of extract's ``road`` option)."""
    return f"{road[0]:.12g},{road[1]:.12g}"


def check_bounds(bounds: object) -> np.ndarray:
    """Bounds as a float array (M, 2) of contiguous, increasing [lo, hi) sections."""
    b = np.asarray(bounds, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 2 or b.shape[0] < 1:
        raise InputError(f"section bounds must be a list of [lo, hi] pairs, got {bounds!r}")
    if np.any(b[:, 1] <= b[:, 0]) or np.any(np.abs(b[1:, 0] - b[:-1, 1]) > 1e-9):
        raise InputError(f"section bounds must be increasing and contiguous, got {b.tolist()}")
    return b


def section_of(y: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Section index of each position, -1 outside ``[bounds[0,0], bounds[-1,1])``."""
    b = check_bounds(bounds)
    y = np.asarray(y, dtype=np.float64)
    idx = np.searchsorted(b[:, 1], y, side="right")
    inside = (y >= b[0, 0]) & (y < b[-1, 1])
    return np.where(inside, idx, -1).astype(np.int64)


def task_counts(traj: pd.DataFrame, bounds: object, n_states: int, n_actions: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Per-task state-action counts ``N[m, s, a]`` and trajectory-piece counts ``n_traj[m]``.

    ``traj`` needs columns ``trajectory``, ``y``, ``state``, ``action``.
    """
    b = check_bounds(bounds)
    m = section_of(traj["y"].to_numpy(), b)
    keep = m >= 0
    mk = m[keep]
    s = traj["state"].to_numpy()[keep].astype(np.int64)
    a = traj["action"].to_numpy()[keep].astype(np.int64)
    M = b.shape[0]
    flat = (mk * n_states + s) * n_actions + a
    N = np.bincount(flat, minlength=M * n_states * n_actions).reshape(M, n_states, n_actions)
    pieces = pd.DataFrame({"t": traj["trajectory"].to_numpy()[keep], "m": mk}).drop_duplicates()
    n_traj = np.bincount(pieces["m"].to_numpy(), minlength=M).astype(np.int64)
    return N.astype(np.float64), n_traj


def whole_road(road: tuple[float, float] = ROAD) -> np.ndarray:
    """The whole road window as one task (1, 2), used when a run has no ``sections.json``
    and for the pooled model."""
    return np.array([[float(road[0]), float(road[1])]])


# Probabilities are floored here before the log so that a policy that gives an observed
# action probability 0 scores a large finite penalty instead of -inf (JSON has no -inf).
PROB_FLOOR = 1e-300


def heldout_split(traj: pd.DataFrame, fraction: float = 0.2, seed: int = 0
                  ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(train, test) frames, split by vehicle: ``fraction`` of the vehicles (at least one,
    at most all but one) drawn without replacement with ``numpy.random.default_rng(seed)``."""
    if not 0.0 < fraction < 1.0:
        raise InputError(f"fraction: must be between 0 and 1, got {fraction}")
    vehicles = np.unique(traj["vehicle"].to_numpy())
    if vehicles.size < 2:
        raise InputError(f"held-out split needs at least 2 vehicles, the data has {vehicles.size}")
    n_test = int(np.clip(round(fraction * vehicles.size), 1, vehicles.size - 1))
    rng = np.random.default_rng(seed)
    test_ids = rng.choice(vehicles, size=n_test, replace=False)
    is_test = np.isin(traj["vehicle"].to_numpy(), test_ids)
    return traj.loc[~is_test].reset_index(drop=True), traj.loc[is_test].reset_index(drop=True)


def policy_rows(policy: np.ndarray, frames: pd.DataFrame, bounds: Any
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(rows, actions, keep)``: the policy row ``pi_m(. | s)`` (n, A) and the observed
    action of each frame on the road of ``bounds`` (``keep`` masks those frames)."""
    b = check_bounds(bounds)
    policy = np.asarray(policy, dtype=np.float64)
    if policy.ndim != 3 or policy.shape[0] != b.shape[0]:
        raise InputError(f"policy has shape {policy.shape}, expected ({b.shape[0]}, S, A)")
    m = section_of(frames["y"].to_numpy(), b)
    keep = m >= 0
    s = frames["state"].to_numpy()[keep].astype(np.int64)
    a = frames["action"].to_numpy()[keep].astype(np.int64)
    return policy[m[keep], s], a, keep


def score_policy(policy: np.ndarray, test: pd.DataFrame, bounds: Any) -> dict[str, float | int]:
    """Log-likelihood per step and action accuracy of ``policy`` (M, S, A) over the frames
    of ``test`` that lie in one of ``bounds``' sections (frames off the road feed no task).

    Ties in the argmax go to the lowest action index.  With no scored frame both scores
    are NaN and ``steps`` is 0.
    """
    rows, a, _ = policy_rows(policy, test, bounds)
    steps = int(a.size)
    if steps == 0:
        return {"loglik_per_step": float("nan"), "accuracy": float("nan"), "steps": 0}
    p = rows[np.arange(steps), a]
    return {
        "loglik_per_step": float(np.mean(np.log(np.maximum(p, PROB_FLOOR)))),
        "accuracy": float(np.mean(rows.argmax(axis=1) == a)),
        "steps": steps,
    }

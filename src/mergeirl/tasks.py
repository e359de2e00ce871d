"""Tasks and their data: which car-A frames feed which section's reward (DESIGN.md, "Tasks").

A frame belongs to the section ``[lo, hi)`` that holds its road position y; frames
outside every section feed no task.  A trajectory that crosses a section bound is cut
there, so a task's trajectories are the pieces that lie in its section and ``n_traj[m]``
counts those pieces (the thesis's N_m).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from mergeirl.errors import InputError

ROAD = (0.0, 1200.0)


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


def whole_road() -> np.ndarray:
    """The whole road as one task, used when a run has no ``sections.json``."""
    return np.array([ROAD])
